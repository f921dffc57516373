"""experiments/bench_time.py --smoke runs end to end on CPU and prints its table."""

import os
import subprocess
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.slow
def test_bench_time_smoke():
    cmd = [sys.executable, "experiments/bench_time.py", "--smoke", "--algos", "cpig", "--sections", "1,4"]
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": REPO}
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "| navigation | cpig | 1 |" in proc.stdout and "| navigation | cpig | 2 |" in proc.stdout
    assert "memory halfcheetah_6x1 x 2 seeds: replay buffer" in proc.stdout
    assert "memory humanoid_17x1 x 2 seeds" in proc.stdout
