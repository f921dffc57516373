"""Every experiments/*.py script starts as README shows it: `python experiments/NAME.py` from the repository
root, without PYTHONPATH and without relying on an installed copy of the project."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
# Scripts are the files with a main guard; library modules (reproduce_report.py) are imported by them.
SCRIPTS = sorted(
    p.name for p in (REPO / "experiments").glob("*.py") if 'if __name__ == "__main__":' in p.read_text()
)


def test_the_scripts_are_found():
    assert {"bench.py", "profile_chunk.py", "reproduce.py"} <= set(SCRIPTS)
    assert "reproduce_report.py" not in SCRIPTS


@pytest.mark.parametrize("script", SCRIPTS)
def test_script_help_runs_from_the_repository_root_without_pythonpath(script):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run(
        [sys.executable, f"experiments/{script}", "--help"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "usage:" in proc.stdout


def test_sweep_learning_test_runs_traced_points_side_by_side():
    """Two chunks of the HATD3 learning test's run at three points: the warm-up chunk (no update yet) is
    the same for the two seed-0 points and differs for seed 1; after one learning chunk the actor lr
    matters."""
    from experiments import sweep_learning_test

    points = [{}, {"seed": 1}, {"actor_lr": 3e-3}]
    evals = sweep_learning_test.run("hatd3", {"total_steps": 3200}, points, [])
    assert evals.shape == (2, 3) and np.all(np.isfinite(evals))
    assert evals[0, 0] == evals[0, 2] and evals[0, 0] != evals[0, 1]
    assert evals[1, 0] != evals[1, 2]
    with pytest.raises(SystemExit, match="not JSON"):
        sweep_learning_test.main(["hatd3", "--points", "[{"])
    with pytest.raises(SystemExit, match="not sweepable"):
        sweep_learning_test.main(["hatd3", "--set", '{"total_steps": 3200}', "--points", '[{"alpha": 1.0}]'])


def test_coverage_counts_the_distinct_cells_of_the_written_rows_only():
    """cells_visited against a direct count (a Python set of SimHash codes) on a hand-made buffer whose last
    rows are unwritten (they hold states of new cells that must not count); on-policy methods are refused
    before anything compiles."""
    import jax
    import jax.numpy as jnp

    from cpig_jax.algos.cmae import simhash
    from experiments import coverage

    hasher = simhash.make_simhash(((0,), (0, 1)), 2, 4, jax.random.key(0))
    rng = np.random.default_rng(0)
    states = rng.normal(size=(6, 3, 2)).astype(np.float32)  # [C=6, E=3, S=2]
    states[4:] = 6.0 * np.sign(states[4:])  # far out: cells the first rows do not reach
    codes = np.asarray(simhash.codes(hasher, jnp.asarray(states)))  # [6, 3, P]
    direct = lambda n: [len(set(codes[:n, :, p].ravel().tolist())) for p in range(2)]
    assert sum(direct(6)) > sum(direct(4))  # the unwritten rows would add cells
    for size in (4, 6):
        got = np.asarray(coverage.cells_visited(hasher, jnp.asarray(states), jnp.asarray(size)))
        assert got.tolist() == direct(size)
    with pytest.raises(SystemExit, match="mappo: on-policy"):
        coverage.main(["--algos", "mappo", "--out", "unused"])
    with pytest.raises(SystemExit, match="algo='nope': unknown; allowed: cpig"):
        coverage.main(["--algos", "nope", "--out", "unused"])
