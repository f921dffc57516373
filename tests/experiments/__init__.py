"""Tests of the experiment scripts: reproduction driver, device runner, benchmarks, calibration."""
