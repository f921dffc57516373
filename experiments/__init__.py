"""Benchmarks and experiment scripts (importable, so that benchmark modules can share rows)."""
