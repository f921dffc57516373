"""The main entry point on MJX: `python -m cpig_jax.run --env halfcheetah_6x1 --seeds 5`, shortened."""

import csv
import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.children_compile_fast  # tests/conftest.py: their children at LLVM level 0

TINY = [
    "--steps", "40", "--eval-every", "20", "--eval-episodes", "1", "--n-envs", "2",
    "--set", "updates_per_step=1", "--set", "warmup_steps=20", "--set", "batch_size=8",
    "--set", "buffer_size=200", "--set", 'env_options={"episode_length": 20}',
    "--set", "actor_hidden=16", "--set", "actor_layers=2", "--set", "critic_hidden=16,16",
    "--set", "code_dim=4", "--set", "encoder_hidden=8", "--set", "decoder_hidden=8",
]  # fmt: skip


@pytest.mark.slow
def test_halfcheetah_6x1_five_seeds_short_run(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "cpig_jax.run", "--env", "halfcheetah_6x1", "--seeds", "5"]
    cmd += ["--out", str(out)]
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run(cmd + TINY, capture_output=True, text=True, env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert sorted({int(r["seed"]) for r in rows}) == [0, 1, 2, 3, 4]
    assert sorted({int(r["step"]) for r in rows}) == [20, 40]
    assert all(r["eval_return"] not in ("", "nan") for r in rows)
    assert (out / "summary.json").exists() and (out / "curve.png").exists()
