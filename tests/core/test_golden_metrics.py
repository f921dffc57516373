"""Training results unchanged by refactoring: fixed-seed tiny runs reproduce the committed metrics.csv.

tests/data/golden_metrics/<name>.csv were written by the code before the algorithm-registry redesign (commit
9c1b1b8) and rewritten when Adam moved to flat parameter vectors (see the README there). Every column but
wall_time must match: text columns exactly, numbers to a relative 2e-3. The programs are deterministic on one
machine, but XLA's CPU code depends on the host's vector units: on this project's AMD EPYC machine (no
AVX-512, 2026-12-18) the runs differed from the 9c1b1b8 files, written on another machine, in the last float32
digits at first and by up to 2.7e-4 relative after 2,000 training steps (HATD3's evaluation reward), so an
exact match would test the CPU, not the code. A change of the algorithm moves these numbers by far more. The
off-policy runs cover warm-up and learning chunks with evaluation; the MAPPO run covers the on-policy path.
"""

import csv
from pathlib import Path

import numpy as np
import pytest

from cpig_jax.cli.run import main
from cpig_jax.rl.stochasticity import STD_METRICS

DATA = Path(__file__).resolve().parents[1] / "data" / "golden_metrics"
# The files log dense Navigation's sparse-reward metrics (eval_sparse_reward, ...) at the radius of their
# day, 0.1; the calibrated default is 0.3 (experiments/calibrate_sparse.py), and it changes no training.
OLD_SPARSE = ["--set", 'env_options={"cover_radius": 0.1}']
OFF_POLICY = [
    "--env", "navigation", "--steps", "3000", "--seeds", "1", "--eval-every", "1000", "--eval-episodes", "2",
    "--n-envs", "10", "--set", "warmup_steps=1000", "--set", "batch_size=32", "--set", "buffer_size=10000",
    "--set", "updates_per_step=2", "--checkpoint-every", "100000", *OLD_SPARSE,
    # the files' losses are the mean over an iteration's updates (the default since: the last update's,
    # the same learning, tests/core/test_trainer.py)
    "--set", "update_metrics=mean",
]  # fmt: skip
RUNS = {
    "cpig": [
        *OFF_POLICY, "--set", "actor_hidden=32", "--set", "actor_layers=2", "--set", "critic_hidden=32,32",
        "--set", "code_dim=8", "--set", "encoder_hidden=16", "--set", "decoder_hidden=16,16",
        "--set", "eval_candidates=4", "--set", "n_boundaries=10",
    ],
    "hatd3": [*OFF_POLICY, "--algo", "hatd3", "--set", "harl_hidden=32,32", "--set", "n_step=3"],
    "mappo": [
        "--env", "navigation", "--steps", "2000", "--seeds", "1", "--eval-every", "1000",
        "--eval-episodes", "2", "--n-envs", "8", "--algo", "mappo", "--set", "mappo_hidden=16,16",
        "--set", "mappo_rollout_length=25",
        "--set", "mappo_epochs=2", "--checkpoint-every", "100000", *OLD_SPARSE,
        # The pre-redesign run bootstrapped at time limits (MPE's default since commit ed72ad3: no bootstrap).
        "--set", "mappo_truncation_bootstrap=true",
    ],
}  # fmt: skip


# Columns the files predate: the behaviour-policy stds (cpig_jax.rl.stochasticity.action_std), computed with
# a key folded from the update key, so the learning keys, and every number in the files, are unchanged.
NEW_COLUMNS = STD_METRICS


def read_rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return [{k: v for k, v in row.items() if k != "wall_time"} for row in csv.DictReader(f)]


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(RUNS))
def test_fixed_seed_run_reproduces_the_pre_redesign_metrics(name, tmp_path, capsys):
    out = tmp_path / name
    assert main([*RUNS[name], "--out", str(out)]) == 0, capsys.readouterr().err
    golden, now = read_rows(DATA / f"{name}.csv"), read_rows(out / "metrics.csv")
    assert [r["step"] for r in now] == [r["step"] for r in golden]
    # the same columns in the same order, plus only the diagnostics logged since the files were written
    assert [c for c in now[0] if c not in NEW_COLUMNS] == list(golden[0])
    for before, after in zip(golden, now, strict=True):
        changed = {k: (before[k], after[k]) for k in before if not same(before[k], after[k])}
        assert not changed, f"step {before['step']}: {changed}"


RTOL = 2e-3  # see the module docstring: host-dependent float32 rounding, amplified by training


def same(before: str, after: str) -> bool:
    """Equal CSV fields: numbers within RTOL (or both non-finite alike), anything else as text."""
    try:
        x, y = float(before), float(after)
    except ValueError:
        return before == after
    return bool(np.isclose(x, y, rtol=RTOL, atol=1e-6, equal_nan=True))


def test_same_allows_float32_rounding_but_not_a_changed_number():
    assert same("5.76371431350708", "5.763713836669922") and same("nan", "nan") and same("cpig", "cpig")
    assert not same("-0.9424", "-0.9624") and not same("1.0", "nan") and not same("cpig", "hatd3")
