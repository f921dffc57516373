"""Tests of a run folder's checkpoints."""
