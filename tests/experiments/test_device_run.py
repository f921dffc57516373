"""experiments/device_run.py: a preset's jobs run side by side, logs, the packed results and the summary."""

import os
import subprocess
import sys
import tarfile

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, REPO)

from experiments import device_run  # noqa: E402

pytestmark = pytest.mark.children_compile_fast  # tests/conftest.py: their children at LLVM level 0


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


def test_algos_replace_a_bench_jobs_methods_and_leave_jobs_without_the_option_alone():
    preset = device_run.with_options(device_run.PRESETS["speed"], {"--algos": "hatd3,cpig", "--seeds": None})
    run, bench = (job.argv for job in preset.jobs)
    assert bench.count("--algos") == 1 and bench[bench.index("--algos") + 1] == "hatd3,cpig"
    assert "--envs" in bench and bench[bench.index("--envs") + 1] == "navigation,halfcheetah_2x3"
    assert run == device_run.PRESETS["speed"].jobs[0].argv  # the training command takes no --algos
    bench = device_run.with_options(device_run.PRESETS["speed"], {"--envs": "halfcheetah_2x3"}).jobs[1].argv
    assert bench.count("--envs") == 1 and bench[bench.index("--envs") + 1] == "halfcheetah_2x3"


def test_presets_that_time_run_their_jobs_one_after_the_other():
    """A timing beside another job on the card measures both: the timing presets are sequential, also after
    their options are replaced."""
    for name in ("speed", "speed-flags", "chunk", "mjx-flags"):
        assert device_run.PRESETS[name].sequential, name
        assert device_run.with_options(device_run.PRESETS[name], {"--envs": "navigation"}).sequential, name


def test_algos_replace_the_reproduction_jobs_methods_and_isolated_jobs_write_outside_the_repo(tmp_path):
    preset = device_run.with_options(device_run.PRESETS["table1-cpu-mpe"], {"--algos": "cmae,cpig"})
    for job in preset.jobs:
        assert job.argv.count("--algos") == 1 and job.argv[job.argv.index("--algos") + 1] == "cmae,cpig"
    moved = device_run.isolated(preset, tmp_path / "run")
    cells = tmp_path / "run" / "cells" / "reproduce_cpu"
    for job in moved.jobs:
        assert job.argv[-2:] == ("--out", str(cells))
    # the committed cells were copied, so that the reproduction skips them there as in the repository
    assert (cells / "table1" / "navigation-sparse-cpig" / "metrics.csv").exists()


def test_detached_smoke_run_outlives_its_command_and_is_collected(tmp_path):
    run_dir, out = tmp_path / "run", tmp_path / "out"
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    start = [sys.executable, "experiments/device_run.py", "smoke", "--detach", "--budget-s", "400"]
    start += ["--run-dir", str(run_dir), "--wheels", str(tmp_path / "no_wheels")]
    started = subprocess.run(start, cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert started.returncode == 0 and "detached: pid" in started.stdout, started.stdout + started.stderr
    again = subprocess.run(start, cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert again.returncode != 0 and "unfinished run" in again.stderr  # one run per folder
    collect = [sys.executable, "experiments/device_run.py", "--collect", str(run_dir), "--out", str(out)]
    done = subprocess.run([*collect, "--wait-s", "500"], cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr + (run_dir / "driver.log").read_text()
    assert "| cells | 0 |" in done.stdout and (out / "summary.md").exists()
    with tarfile.open(out / "results.tgz") as tar:
        assert "cells/table1/navigation-sparse-hatd3/metrics.csv" in tar.getnames()
    with tarfile.open(out / "logs.tgz") as tar:
        assert "logs/run.log" in tar.getnames()
    missing = subprocess.run([*collect[:3], str(tmp_path / "none")], cwd=REPO, capture_output=True, text=True)
    assert missing.returncode != 0 and "no detached run" in missing.stderr


def test_collect_of_a_run_still_going_packs_only_its_own_new_files(tmp_path):
    run_dir, out = tmp_path / "run", tmp_path / "out"
    (run_dir / "logs").mkdir(parents=True)
    (run_dir / "cells" / "reproduce" / "table1" / "old").mkdir(parents=True)
    committed = run_dir / "cells" / "reproduce" / "table1" / "old" / "metrics.csv"
    committed.write_text("a copy of a committed cell\n")
    os.utime(committed, (1.0e9, 1.0e9))  # older than the run
    (run_dir / "driver.log").write_text("$ ...\n")
    new = run_dir / "cells" / "reproduce" / "table1" / "new"
    (new / "checkpoints").mkdir(parents=True)
    (new / "metrics.csv").write_text("step,seed\n")
    (new / "checkpoints" / "state").write_text("big")
    (run_dir / "logs" / "navigation.log").write_text("[fresh] navigation-sparse-cmae\n")
    assert device_run.collect(run_dir, out, wait_s=0.0) == 3
    with tarfile.open(out / "results_partial.tgz") as tar:
        names = tar.getnames()
    assert "cells/reproduce/table1/new/metrics.csv" in names
    assert not any(n.endswith("old/metrics.csv") or "checkpoints" in n for n in names)
    assert (out / "driver.log").exists() and (out / "logs.tgz").exists() and not (out / "summary.md").exists()


def test_a_seed_part_of_one_job_reaches_only_that_reproduction_job():
    cmd = [
        sys.executable,
        "experiments/device_run.py",
        "table1-sparse-mpe",
        "--dry-run",
        "--jobs",
        "navigation",
    ]
    cmd += ["--algos", "cpig", "--seeds", "2", "--first-seed", "0"]
    out = (
        subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, check=True).stdout.strip().splitlines()
    )
    assert len(out) == 1 and "--envs navigation" in out[0]
    assert out[0].endswith("--algos cpig --seeds 2 --first-seed 0")
    bad = subprocess.run([*cmd[:3], "--jobs", "navigaton"], cwd=REPO, capture_output=True, text=True)
    assert (
        bad.returncode == 1
        and "navigaton: not a job of this preset; its jobs: navigation, reference" in bad.stderr
    )


def test_a_dry_run_of_detach_shows_the_child_commands_and_starts_nothing(tmp_path):
    run_dir = tmp_path / "run"
    cmd = [sys.executable, "experiments/device_run.py", "table1-sparse-mpe", "--dry-run", "--detach"]
    cmd += ["--jobs", "reference", "--algos", "cpig", "--seeds", "1", "--first-seed", "1"]
    cmd += ["--run-dir", str(run_dir)]
    out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, check=True).stdout.strip()
    assert "detached" not in out and len(out.splitlines()) == 1
    assert out.endswith(f"--first-seed 1 --out {run_dir / 'cells' / 'reproduce'}")
    assert not run_dir.exists()


def test_the_precision_preset_times_every_matmul_precision_one_after_the_other():
    from cpig_jax.core.settings import MATMUL_PRECISIONS

    preset = device_run.PRESETS["precision"]
    assert device_run.MATMUL_PRECISIONS == MATMUL_PRECISIONS and preset.sequential
    assert [j.name for j in preset.jobs] == [f"train-{p}" for p in MATMUL_PRECISIONS]
    for job, precision in zip(preset.jobs, MATMUL_PRECISIONS, strict=True):
        assert f"matmul_precision={precision}" in job.argv and f"{{out}}/train-{precision}.md" in job.argv


def test_the_update_unroll_preset_times_each_unroll_at_five_seeds_then_the_real_run_unrolled():
    preset = device_run.PRESETS["update-unroll"]
    assert preset.sequential
    assert [j.name for j in preset.jobs] == ["train-1", "train-2", "train-10", "run-10"]
    for job, unroll in zip(preset.jobs[:3], ("1", "2", "10"), strict=True):
        argv = " ".join(job.argv)
        assert f"--set update_unroll={unroll}" in argv and "--seeds 5 " in argv
        assert "--updates-per-step 10" in argv
    run = " ".join(preset.jobs[3].argv)
    assert "-m cpig_jax.run --env navigation --reward sparse --seeds 5" in run and "update_unroll=10" in run


def test_the_update_metrics_preset_times_both_choices_one_after_the_other():
    from cpig_jax.core.settings import UPDATE_METRICS

    preset = device_run.PRESETS["update-metrics"]
    assert preset.sequential and [j.name for j in preset.jobs] == [f"train-{m}" for m in ("mean", "last")]
    assert set(UPDATE_METRICS) == {"mean", "last"}
    for job in preset.jobs:
        argv, choice = " ".join(job.argv), job.name.removeprefix("train-")
        assert f"--set update_metrics={choice}" in argv and "--updates-per-step 10" in argv


def test_the_repeat_preset_runs_one_command_twice_then_compares_them_under_each_schedule():
    preset = device_run.PRESETS["repeat"]
    assert preset.sequential and [j.name for j in preset.jobs] == ["repeat-default", "repeat-lhs"]
    assert preset.jobs[0].env == () and preset.jobs[1].env == (("XLA_FLAGS", device_run.XLA_VARIANTS["lhs"]),)
    for job in preset.jobs:
        assert job.argv[:2] == ("bash", "-c")
        first, second, compare = job.argv[2].split(" && ")
        assert first.replace("{scratch}/a", "{scratch}/b") == second and "-m cpig_jax.run" in first
        assert compare.endswith("experiments/compare_runs.py {scratch}/a {scratch}/b")


def test_a_baseline_tree_alternates_with_this_one_and_runs_from_its_own_directory(tmp_path):
    base = tmp_path / "base"
    run = [sys.executable, "experiments/device_run.py"]
    made = subprocess.run([*run, "--make-baseline", "HEAD", "--baseline", str(base)], cwd=REPO, text=True,
                          capture_output=True)  # fmt: skip
    assert made.returncode == 0, made.stderr
    assert (base / "cpig_jax" / "run.py").is_file() and (base / "experiments" / "bench.py").is_file()
    assert not (base / "tests").exists() and not (base / "experiments" / "results").exists()
    again = subprocess.run([*run, "--make-baseline", "HEAD", "--baseline", str(base)], cwd=REPO, text=True,
                           capture_output=True)  # fmt: skip
    assert again.returncode == 1 and "is not empty" in again.stderr
    out = tmp_path / "out"
    argv = [*run, "smoke", "--jobs", "run", "--baseline", str(base), "--rounds", "2", "--out", str(out)]
    argv += ["--wheels", str(tmp_path / "none")]
    done = subprocess.run(argv, cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    rows = [line.split(" | ")[0] for line in done.stdout.strip().splitlines()[-4:]]
    assert rows == ["| run.tree1", "| run.base1", "| run.base2", "| run.tree2"]
    for name, where in [("run.tree1", REPO), ("run.base2", str(base.resolve()))]:
        log = (out / "logs" / f"{name}.log").read_text()
        assert f"hello from the device in {where}" in log, log
        assert ("# code tree" in log) == (where != REPO)
    # `{scratch}`: a fresh empty folder per job, outside <out> (a run's outputs that do not go back), removed
    # when the preset's jobs are done
    fresh = [(out / "logs" / f"run.{k}.log").read_text().split("with the fresh folder ")[1].split()
             for k in ("tree1", "base1", "base2", "tree2")]  # fmt: skip
    assert all(rest == "[]" for _, rest in fresh) and len({folder for folder, _ in fresh}) == 4
    assert not any(folder.startswith(str(out)) for folder, _ in fresh)
    assert not any(os.path.exists(folder) for folder, _ in fresh)


def test_a_baseline_is_refused_for_reproduction_jobs_and_for_a_tree_without_the_package(tmp_path):
    preset = device_run.PRESETS["smoke"]
    with pytest.raises(SystemExit, match="timing jobs only; this preset's cells run reproduction cells"):
        device_run.with_baseline(preset, tmp_path, 2)
    timing = device_run.only_jobs(preset, "run")
    with pytest.raises(SystemExit, match="no cpig_jax/ there"):
        device_run.with_baseline(timing, tmp_path, 2)
    (tmp_path / "cpig_jax").mkdir()
    with pytest.raises(SystemExit, match="--rounds=0: must be >= 1"):
        device_run.with_baseline(timing, tmp_path, 0)
    jobs = device_run.with_baseline(device_run.PRESETS["chunk"], tmp_path, 1).jobs
    assert [j.name for j in jobs][:2] == ["train.tree1", "train.base1"]
    assert "{out}/base1/train.md" in jobs[1].argv and jobs[1].tree == str(tmp_path.resolve())
