"""Tests of the trainer, replay buffer, configuration and registry, seed sharding, golden metrics."""
