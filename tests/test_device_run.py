"""experiments/device_run.py: a preset's jobs run side by side, logs, the packed results and the summary."""

import os
import subprocess
import sys
import tarfile

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from experiments import device_run  # noqa: E402


def test_every_preset_names_existing_scripts_and_valid_reproduce_flags():
    from experiments import reproduce

    parser = reproduce.build_parser()
    for name, preset in device_run.PRESETS.items():
        for job in preset.jobs:
            script = next((a for a in job.argv if a.endswith(".py")), None)
            assert script is None or os.path.exists(os.path.join(REPO, script)), (name, script)
            if script == "experiments/reproduce.py":
                args = parser.parse_args([a for a in job.argv[2:]])  # argparse exits on a bad flag
                assert args.no_results_md


def test_smoke_preset_runs_its_jobs_and_packs_the_cells(tmp_path):
    out = tmp_path / "out"
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    argv = [sys.executable, "experiments/device_run.py", "smoke", "--out", str(out), "--budget-s", "400"]
    argv += ["--wheels", str(tmp_path / "no_wheels")]
    done = subprocess.run(argv, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    last = done.stdout.strip().splitlines()
    assert last[-2].startswith("| cells | 0 |") and last[-1].startswith("| run | 0 |")
    assert "hello from the device" in (out / "logs" / "run.log").read_text()
    assert (out / "summary.md").read_text().count("| 0 |") == 2
    with tarfile.open(out / "results.tgz") as tar:
        names = tar.getnames()
    assert "cells/table1/navigation-sparse-hatd3/metrics.csv" in names
    assert not any("checkpoints" in n for n in names)


def test_unknown_preset_and_bad_budget_are_refused():
    run = [sys.executable, "experiments/device_run.py"]
    bad = subprocess.run([*run, "nope"], cwd=REPO, capture_output=True, text=True)
    assert bad.returncode == 2 and "invalid choice: 'nope'" in bad.stderr
    bad = subprocess.run([*run, "smoke", "--budget-s", "0"], cwd=REPO, capture_output=True, text=True)
    assert bad.returncode == 2 and "--budget-s=0.0: must be > 0" in bad.stderr
