"""Tests of the training command end to end (outputs, bad input, resume, signals)."""
