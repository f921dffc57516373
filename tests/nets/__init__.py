"""Tests of network building blocks: Mish, orthogonal init, feature normalisation."""
