"""Every experiments/*.py script starts as README shows it: `python experiments/NAME.py` from the repository
root, without PYTHONPATH and without relying on an installed copy of the project."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# Scripts are the files with a main guard; library modules (reproduce_report.py) are imported by them.
SCRIPTS = sorted(
    p.name for p in (REPO / "experiments").glob("*.py") if 'if __name__ == "__main__":' in p.read_text()
)


def test_the_scripts_are_found():
    assert {"bench_time.py", "bench_train.py", "bench_envs.py", "reproduce.py", "hlo_update.py"} <= set(
        SCRIPTS
    )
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
