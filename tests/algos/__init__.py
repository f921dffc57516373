"""Tests of the baselines' learners (HATD3, HASAC, MAPPO, MAT, CMAVEN, CMAE) and their learning tests."""
