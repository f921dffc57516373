"""The environment benchmark script runs end to end (--smoke: tiny sizes) and writes its markdown table."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_bench_envs_smoke(tmp_path):
    out = tmp_path / "bench.md"
    result = subprocess.run(
        [sys.executable, "experiments/bench_envs.py", "--smoke", "--out", str(out)],
        cwd=ROOT,
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    table = out.read_text()
    for name in ("navigation", "reference"):
        assert f"| {name} | mpe2 python | 1 |" in table
        assert f"| {name} | jax cpu | 2 |" in table
    assert "jax 0." in table and "command:" in table
