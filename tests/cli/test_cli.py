"""`python -m cpig_jax.run` end to end, as a subprocess, on tiny configs.

Every training run here has 4 (sweep point, seed) runs and the same shapes, so all of them share the
compiled chunks; a persistent compilation cache shared by the subprocesses pays for compiling once.
The pure pieces (coercion, precedence, columns, summaries, progress text) are unit-tested at the end.
"""

import csv
import datetime
import fcntl
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cpig_jax.cli.run import (
    StopSignals,
    _return_text,
    build_parser,
    first_non_finite,
    main,
    plan_fresh,
    prepare,
)
from cpig_jax.core.config import ConfigError
from cpig_jax.runs import checkpoint, outputs, progress
from cpig_jax.runs import spec as run_spec
from tests import fast_compile
from tests.tiny_cli import TINY

pytestmark = pytest.mark.children_compile_fast  # tests/conftest.py: their children at LLVM level 0

ROOT = Path(__file__).resolve().parents[2]
FOUR_SEEDS = [*TINY, "--seeds", "4"]


@pytest.fixture(scope="module")
def cache_dir():
    """The session's persistent compilation cache (tests/conftest.py), shared with the other tests and
    both xdist workers."""
    return os.environ["JAX_COMPILATION_CACHE_DIR"]


def cli(args, cache_dir, **popen):
    """Start the CLI; JAX_COMPILATION_CACHE_DIR lets later runs load what the first one compiled."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "JAX_COMPILATION_CACHE_DIR": str(cache_dir)}
    cmd = [sys.executable, "-m", "cpig_jax.run", *map(str, args)]
    pipes = dict(stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return subprocess.Popen(cmd, cwd=ROOT, env=env, **pipes, **popen)


def run_cli(args, cache_dir, timeout=400):
    proc = cli(args, cache_dir)
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


def ok(args, cache_dir):
    rc, out, err = run_cli(args, cache_dir)
    assert rc == 0, err[-3000:]
    return out


def run_main(args, capsys):
    """The CLI in this process (cheaper than a subprocess where nothing is trained)."""
    try:
        rc = main([str(a) for a in args])
    except SystemExit as exit_:  # argparse's --help and usage errors
        rc = exit_.code
    out, err = capsys.readouterr()
    return rc, out, err


def csv_rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def without_wall_time(rows):
    return [{k: v for k, v in r.items() if k != "wall_time"} for r in rows]


def snapshot(directory):
    """Every file under `directory` with a hash of its bytes: to show nothing was touched."""
    return {
        str(p.relative_to(directory)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(directory.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def reference(tmp_path_factory, cache_dir):
    """4 chunks (1 warm-up, 3 learning) x 4 seeds, uninterrupted, a checkpoint after every chunk."""
    out = tmp_path_factory.mktemp("runs") / "reference"
    ok([*FOUR_SEEDS, "--steps", 400, "--checkpoint-every", 100, "--out", out], cache_dir)
    return out


@pytest.mark.slow
def test_tiny_run_writes_every_output(reference):
    assert sorted(p.name for p in reference.iterdir()) == [
        "checkpoints", "config.json", "curve.png", "metrics.csv", "summary.json",
    ]  # fmt: skip
    header, *_ = list(csv.reader(open(reference / "metrics.csv")))
    assert header[:5] == ["step", "seed", "wall_time", "eval_return", "eval_return_std"]
    rest = header[5:]
    assert rest == sorted(rest) and {"critic_loss", "actor_loss", "train_return", "perplexity"} <= set(rest)
    rows = csv_rows(reference / "metrics.csv")
    expected = [(step, seed) for step in (100, 200, 300, 400) for seed in range(4)]
    assert [(int(r["step"]), int(r["seed"])) for r in rows] == expected
    assert all(np.isfinite(float(r["eval_return"])) for r in rows)
    config = json.loads((reference / "config.json").read_text())
    assert config["config"]["total_steps"] == 400 and config["config"]["actor_hidden"] == 16
    assert config["config"]["buffer_size"] == 2000  # as given; the run's buffer is capped at 402 (below)
    assert config["seeds"] == [0, 1, 2, 3] and config["sweep"] == {}
    assert {"jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "mujoco", "python"} <= config[
        "versions"
    ].keys()
    assert config["device"].startswith("cpu")
    summary = json.loads((reference / "summary.json").read_text())
    final = [float(r["eval_return"]) for r in rows if r["step"] == "400"]
    assert summary["points"][0]["final_eval_return_mean"] == pytest.approx(np.mean(final))
    assert summary["points"][0]["final_eval_return_std"] == pytest.approx(np.std(final))
    assert (reference / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # Only the latest checkpoint is kept once it is complete.
    assert [p.name for p in (reference / "checkpoints").iterdir()] == ["step_400"]
    # 400 steps of 2 envs: 200 slots per env and a spare, not buffer_size // n_envs = 1000.
    arrays = checkpoint.read_arrays(reference / "checkpoints" / "step_400")
    assert arrays[".buffer.reward"].shape == (4, 201, 2)


@pytest.mark.slow
def test_sweep_two_seeds_by_two_learning_rates_in_one_program(tmp_path, cache_dir):
    out = tmp_path / "sweep"
    sweep = ["--seeds", 2, "--seed", 5, "--sweep", "actor_lr=1e-3,1e-2"]
    stdout = ok([*TINY, *sweep, "--steps", 200, "--out", out], cache_dir)
    header = next(csv.reader(open(out / "metrics.csv")))
    assert header[:6] == ["step", "seed", "actor_lr", "wall_time", "eval_return", "eval_return_std"]
    rows = csv_rows(out / "metrics.csv")
    assert len(rows) == 2 * 4
    runs = [(int(r["seed"]), float(r["actor_lr"])) for r in rows if r["step"] == "200"]
    assert runs == [(5, 1e-3), (6, 1e-3), (5, 1e-2), (6, 1e-2)]
    config = json.loads((out / "config.json").read_text())
    assert config["sweep"] == {"actor_lr": [1e-3, 1e-2]}
    assert config["runs"] == [{"seed": s, "actor_lr": lr} for s, lr in runs]
    summary = json.loads((out / "summary.json").read_text())
    assert [p["actor_lr"] for p in summary["points"]] == [1e-3, 1e-2]
    assert all(p["seeds"] == [5, 6] for p in summary["points"])
    assert "actor_lr=0.01" in stdout


@pytest.mark.slow
def test_interrupted_and_resumed_equals_uninterrupted(reference, tmp_path, cache_dir):
    out = tmp_path / "halves"
    ok([*FOUR_SEEDS, "--steps", 200, "--checkpoint-every", 100, "--out", out], cache_dir)
    assert checkpoint.latest(out / "checkpoints").name == "step_200"
    assert checkpoint.read_arrays(out / "checkpoints" / "step_200")[".buffer.reward"].shape == (4, 101, 2)
    stdout = ok(["--resume", out, "--steps", 400], cache_dir)
    assert "resuming" in stdout and "step 200" in stdout
    assert "replay buffer 202 -> 402 transitions per seed" in stdout  # capped at 200 steps, grown to 400
    rows, reference_rows = csv_rows(out / "metrics.csv"), csv_rows(reference / "metrics.csv")
    assert without_wall_time(rows) == without_wall_time(reference_rows)
    resumed = checkpoint.read_arrays(out / "checkpoints" / "step_400")
    uninterrupted = checkpoint.read_arrays(reference / "checkpoints" / "step_400")
    assert resumed.keys() == uninterrupted.keys()
    assert any("learner" in k for k in resumed) and any("buffer" in k for k in resumed)
    for name, array in uninterrupted.items():
        np.testing.assert_array_equal(resumed[name], array, err_msg=name)  # bit-exact, keys and buffer too
    config = json.loads((out / "config.json").read_text())
    assert config["config"]["total_steps"] == 400 and config["resumed"][0]["from_step"] == 200


@pytest.mark.slow
def test_sigint_saves_a_resumable_checkpoint(reference, tmp_path, cache_dir):
    out = tmp_path / "interrupted"
    # buffer_size 402: the 201 slots per env that the reference's 400 steps cap its buffer at, so this run's
    # chunks have the reference's shapes and load from the session's compilation cache
    capped = [{"buffer_size=2000": "buffer_size=402"}.get(a, a) for a in FOUR_SEEDS]
    assert capped != FOUR_SEEDS, "TINY's buffer_size changed: update the capped one here"
    run = [*capped, "--steps", 3000, "--checkpoint-every", 100, "--out", out]
    proc = cli(run, cache_dir)
    deadline = time.monotonic() + 300
    while checkpoint.latest(out / "checkpoints") is None:
        assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()[-3000:]
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err[-3000:]
    assert "SIGINT" in err
    stopped = checkpoint.step_of(checkpoint.latest(out / "checkpoints"))
    assert 100 <= stopped < 3000
    rows = csv_rows(out / "metrics.csv")
    assert max(int(r["step"]) for r in rows) == stopped  # every recorded chunk is in the checkpoint
    # resumed to the reference's 400 steps: its buffer is capped as the reference's (302 slots for a shorter
    # --steps 300 would be another program, equal at LLVM level 1 but not at the children's level 0)
    ok(["--resume", out, "--steps", 400], cache_dir)
    rows = csv_rows(out / "metrics.csv")
    assert [int(r["step"]) for r in rows[::4]] == list(range(100, 500, 100))
    assert without_wall_time(rows) == without_wall_time(csv_rows(reference / "metrics.csv"))


@pytest.mark.slow
@pytest.mark.parametrize("damaged", ["largest file", "manifest.ocdbt"])
def test_corrupt_checkpoint_is_refused_and_nothing_is_touched(reference, tmp_path, cache_dir, damaged):
    """Damaged array bytes fail the checksum or the read, depending on where they land in orbax's files
    (their layout varies from save to save); a damaged manifest fails the read. Either way: one line."""
    out = tmp_path / "corrupt"
    shutil.copytree(reference, out)
    state_dir = out / "checkpoints" / "step_400" / "state"
    data = max((p for p in state_dir.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    data = state_dir / damaged if damaged != "largest file" else data
    blob = bytearray(data.read_bytes())
    blob[len(blob) // 2 : len(blob) // 2 + 64] = bytes(range(64))  # damage that keeps the file's size
    data.write_bytes(bytes(blob))
    before = snapshot(out)
    rc, _, err = run_cli(["--resume", out, "--steps", 500], cache_dir)
    assert rc == 2, err[-3000:]
    assert len(err.strip().splitlines()) == 1 and "refusing to resume" in err
    assert snapshot(out) == before


@pytest.mark.slow
def test_non_finite_loss_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path, cache_dir):
    out = tmp_path / "diverged"
    sweep = ["--seeds", 2, "--sweep", "critic_lr=1e-3,1e30"]  # 4 runs: the compiled chunks are reused
    rc, _, err = run_cli([*TINY, *sweep, "--steps", 400, "--checkpoint-every", 100, "--out", out], cache_dir)
    assert rc == 1, err[-3000:]
    message = err.strip().splitlines()[-1]
    assert message.startswith("non-finite") and "critic_lr=1e+30" in message and "env step 200" in message
    assert "step_100" in message
    assert [p.name for p in (out / "checkpoints").iterdir()] == ["step_100"]  # the bad state was not saved
    assert max(int(r["step"]) for r in csv_rows(out / "metrics.csv")) == 200


@pytest.mark.slow
@pytest.mark.parametrize("key, value", [("algo", "cpig_wo_sr"), ("actor_hidden", 32), ("env", "reference")])
def test_checkpoint_of_another_run_is_refused(reference, tmp_path, capsys, key, value):
    out = tmp_path / "other"
    shutil.copytree(reference, out)
    config = json.loads((out / "config.json").read_text())
    config["config"][key] = value
    (out / "config.json").write_text(json.dumps(config))
    before = snapshot(out)
    rc, _, err = run_main(["--resume", out, "--steps", 500], capsys)
    assert rc == 2, err[-3000:]
    assert len(err.strip().splitlines()) == 1 and key in err and "refusing to resume" in err
    assert snapshot(out) == before


def assert_refused_in_one_line(rc, err, words, never):
    """Exit status 2, one line on stderr naming every word, no traceback, nothing written at `never`."""
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for word in words:
        assert word in lines[0], (word, lines[0])
    assert not never.exists()


def test_a_bad_value_exits_2_with_one_line_from_the_process(tmp_path, cache_dir):
    """The real process (the other bad values below go through the same `main` in this process)."""
    rc, _, err = run_cli(["--env", "nope", "--out", tmp_path / "never"], cache_dir, timeout=120)
    assert_refused_in_one_line(rc, err, ["env", "nope", "navigation"], tmp_path / "never")


@pytest.mark.parametrize(
    "args, words",
    [
        (["--env", "navigation", "--steps", "-5"], ["--steps", "-5", ">= 1"]),
        (["--env", "navigation", "--set", "lr=abc"], ["lr", "actor_lr", "critic_lr"]),
        (["--env", "navigation", "--set", "actor_lr=abc"], ["actor_lr", "abc", "number"]),
        (["--env", "navigation", "--set", "no_such_key=1"], ["no_such_key", "allowed keys", "batch_size"]),
        (["--env", "navigation", "--sweep", "n_envs=1,2"], ["n_envs", "sweepable", "actor_lr"]),
        (["--env", "navigation", "--sweep", "gamma=0.9,1.5"], ["gamma", "1.5", "(0, 1)"]),
        (["--env", "navigation", "--seeds", "two"], ["--seeds", "two"]),
        (["--env", "navigation", "--set", "critic_hidden=16,a"], ["critic_hidden", "integer"]),
        (
            ["--env", "navigation", "--steps", "10000000000000", "--set", "buffer_size=10000000000000"],
            ["buffer_size", "RAM", "--steps"],
        ),
        (["--env", "navigation", "--steps", "100", "--set", "total_steps=100"], ["total_steps", "--steps"]),
        (["--resume", "."], ["config.json"]),
    ],
)
def test_bad_values_exit_2_with_one_line(tmp_path, capsys, args, words):
    rc, _, err = run_main([*args, "--out", tmp_path / "never"] if "--env" in args else args, capsys)
    assert_refused_in_one_line(rc, err, words, tmp_path / "never")


def test_out_dir_in_use_and_resume_with_other_flags_are_refused(tmp_path, capsys):
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "metrics.csv").write_text("step\n")
    rc, _, err = run_main(["--env", "navigation", "--out", tmp_path / "old"], capsys)
    assert rc == 2 and "--resume" in err and len(err.strip().splitlines()) == 1
    rc, _, err = run_main(["--resume", tmp_path, "--set", "actor_lr=1e-3"], capsys)
    assert rc == 2 and "--set" in err and len(err.strip().splitlines()) == 1


def test_help_documents_every_flag(capsys):
    rc, out, _ = run_main(["--help"], capsys)
    assert rc == 0
    flags = (
        "--env --reward --algo --seeds --seed --steps --n-envs --eval-every --eval-episodes --out --config "
    )
    for flag in (flags + "--set --sweep --resume --checkpoint-every").split():
        assert f"  {flag} " in out


def in_ci() -> bool:
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


def mount_tmpfs(where: Path, size: str, remount: bool = False) -> str | None:
    """Mount (or resize) a tmpfs of `size` at `where`; None when done, else why it cannot be."""
    if os.geteuid() != 0:
        return "mounting a small tmpfs needs root"
    if shutil.which("mount") is None:
        return "no mount command"
    options = f"remount,size={size}" if remount else f"size={size}"
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)], capture_output=True)
    return None if proc.returncode == 0 else f"mount -t tmpfs failed: {proc.stderr.decode().strip()}"


@pytest.fixture
def small_fs(tmp_path):
    """A tmpfs of its own (64 MiB until a test shrinks it), unmounted afterwards. Without root or mount it
    is skipped, naming why; under CI=true as root it fails instead (CI can mount one)."""
    where = tmp_path / "small_fs"
    where.mkdir()
    why = mount_tmpfs(where, "64m")
    if why:
        if in_ci() and os.geteuid() == 0:
            pytest.fail(f"CI runs as root, so a tmpfs must be mountable: {why}")
        pytest.skip(why)
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


def error_lines(err: str) -> list[str]:
    """stderr without the progress bar's lines."""
    return [line for line in err.strip().splitlines() if line.strip() and not line.startswith("[")]


@pytest.mark.slow
def test_full_disk_while_checkpointing_exits_3_with_one_line_and_resume_continues(
    reference, small_fs, cache_dir
):
    """A real full filesystem (a small tmpfs): the checkpoint at step 300 cannot be written. One line says
    what, where, how much it needs and how much is free (exit 3); its partial directory is removed;
    config.json, metrics.csv and step_200 stay; with space again, --resume ends where an uninterrupted
    run does (bit-exact, the buffer grown from 200 steps' cap to 400's on the way)."""
    out = small_fs / "run"
    ok([*FOUR_SEEDS, "--steps", 200, "--checkpoint-every", 100, "--out", out], cache_dir)
    used = shutil.disk_usage(small_fs).used
    assert mount_tmpfs(small_fs, f"{(used + 96 * 1024) // 1024}k", remount=True) is None  # ~96 KiB free
    rc, _, err = run_cli(["--resume", out, "--steps", 400], cache_dir)
    assert rc == 3, err[-3000:]
    assert "Traceback" not in err and "ERROR" not in err, err[-3000:]
    lines = error_lines(err)
    assert len(lines) == 1, lines
    line = lines[0]
    for words in (
        "cannot write the checkpoint at env step 300",
        str(out / "checkpoints" / "step_300"),
        "No space left on device",
        "needs about",
        "free there",
        "the partial checkpoint was removed",
        str(out / "checkpoints" / "step_200"),
        f"--resume {out}",
    ):
        assert words in line, (words, line)
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["step_200"]  # no *-tmp left
    assert {"config.json", "metrics.csv"} <= {p.name for p in out.iterdir()}
    assert max(int(r["step"]) for r in csv_rows(out / "metrics.csv")) == 300  # recorded before the save
    assert mount_tmpfs(small_fs, "64m", remount=True) is None  # space freed
    stdout = ok(["--resume", out], cache_dir)
    assert "from step_200" in stdout
    assert without_wall_time(csv_rows(out / "metrics.csv")) == without_wall_time(
        csv_rows(reference / "metrics.csv")
    )
    resumed = checkpoint.read_arrays(out / "checkpoints" / "step_400")
    for name, array in checkpoint.read_arrays(reference / "checkpoints" / "step_400").items():
        np.testing.assert_array_equal(resumed[name], array, err_msg=name)


def test_a_metrics_append_that_fails_leaves_no_half_row(small_fs):
    header = outputs.columns((), ["eval_return", "eval_return_std", "env_steps"])
    metrics = {"env_steps": np.full(1, 100), "eval_return": np.float32([1.5]), "eval_return_std": np.ones(1)}
    writer = outputs.MetricsCSV(small_fs / "metrics.csv", header)
    writer.append(outputs.chunk_rows(metrics, [({}, 0)], wall_time=0.5))
    before = (small_fs / "metrics.csv").read_bytes()
    assert mount_tmpfs(small_fs, "1m", remount=True) is None
    with open(small_fs / "filler", "wb", buffering=0) as f:  # fill the filesystem to the last byte
        try:
            while True:
                f.write(b"x" * 4096)
        except OSError:
            pass
    rows = outputs.chunk_rows({**metrics, "env_steps": np.full(1, 200)}, [({}, 0)], wall_time=0.5) * 2000
    with pytest.raises(outputs.WriteError, match=r"metrics.csv \(the rows of env step 200\).*No space left"):
        writer.append(rows)
    assert (small_fs / "metrics.csv").read_bytes() == before
    with pytest.raises(outputs.WriteError, match=r"cannot write summary.json to .*free there"):
        outputs.write_json(small_fs / "summary.json", {"x": "y" * 100_000})
    assert sorted(p.name for p in small_fs.iterdir()) == ["filler", "metrics.csv"]  # no temporary left


def test_a_second_writer_of_a_run_directory_is_refused(reference, tmp_path, capsys):
    out = tmp_path / "busy"
    shutil.copytree(reference, out)
    before = snapshot(out)
    fd = os.open(out, os.O_RDONLY | os.O_DIRECTORY)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as the run writing it holds it
    try:
        rc, _, err = run_main(["--resume", out, "--steps", 500], capsys)
        assert rc == 2 and len(err.strip().splitlines()) == 1, err
        assert "another cpig_jax.run process is writing" in err and str(out) in err
        empty = tmp_path / "empty"
        empty.mkdir()
        other = os.open(empty, os.O_RDONLY | os.O_DIRECTORY)
        fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
        rc, _, err = run_main([*TINY, "--steps", 100, "--out", empty], capsys)
        os.close(other)
        assert rc == 2 and "another cpig_jax.run process is writing" in err.strip().splitlines()[-1]
        assert not any(empty.iterdir())
    finally:
        os.close(fd)
    assert snapshot(out) == before


def test_start_line_states_the_buffer_cap(tmp_path, capsys):
    args = build_parser().parse_args(["--env", "navigation", "--steps", "2000", "--out", str(tmp_path / "r")])
    plan = plan_fresh(args, datetime.datetime.now())
    trainer, *_ = prepare(plan)
    out = capsys.readouterr().out
    assert re.search(r"replay buffers: 1 run x \d+\.\d KiB = ", out), out
    assert "buffer capped at 2,010 transitions per seed, as the run adds 2,000 (buffer_size=1000000" in out
    assert trainer.buffer_bytes_per_seed < 1 << 20  # not the 1M-transition default's 292 MiB
    assert plan.spec.config.buffer_size == 1_000_000  # what config.json records
    assert not (tmp_path / "r").exists()


# --- pure pieces ---


def test_coercion_follows_the_field_types():
    types = run_spec.field_types()
    assert run_spec.coerce("16,16", types["critic_hidden"], "critic_hidden") == (16, 16)
    assert run_spec.coerce([8], types["decoder_hidden"], "decoder_hidden") == (8,)
    assert run_spec.coerce("1e5", types["total_steps"], "total_steps") == 100_000
    assert run_spec.coerce("off", types["q_normalize"], "q_normalize") is False
    options = run_spec.coerce('{"b": 2, "a": [1]}', types["env_options"], "env_options")
    assert options == (("a", (1,)), ("b", 2))
    for value, name in (("abc", "actor_lr"), ("1.5", "n_envs"), ("maybe", "q_normalize"), ("nan", "gamma")):
        with pytest.raises(ConfigError, match=name):
            run_spec.coerce(value, types[name], name)


def test_precedence_config_file_then_flags_then_set(tmp_path):
    file = tmp_path / "c.toml"
    file.write_text('env = "navigation"\nn_envs = 5\nactor_lr = 1e-3\n[sweep]\nalpha = [0.05, 0.2]\n')
    spec = run_spec.resolve({"n_envs": 2, "steps": 150}, ["actor_lr=2e-3"], ["gamma=0.9,0.95"], str(file))
    assert spec.config.n_envs == 2 and spec.config.actor_lr == 2e-3
    assert spec.config.total_steps == 1000  # rounded up to whole chunks of the paper's eval_every
    assert spec.sweep == (("alpha", (0.05, 0.2)), ("gamma", (0.9, 0.95)))
    assert spec.runs[:2] == [({"alpha": 0.05, "gamma": 0.9}, 0), ({"alpha": 0.05, "gamma": 0.95}, 0)]
    with pytest.raises(ConfigError, match="also given by --steps"):
        run_spec.resolve({"env": "navigation", "steps": 100}, ["total_steps=200"], [], None)
    assert run_spec.spec_from_json(json.loads(json.dumps(run_spec.spec_to_json(spec)))) == spec


def test_each_algorithm_gets_its_own_settings_under_the_users():
    """The run command resolves the baselines' paper settings (their AlgorithmSpec.defaults), not CPIG's."""
    hatd3 = run_spec.resolve({"env": "navigation", "algo": "hatd3"}, [], [], None).config
    assert (hatd3.batch_size, hatd3.n_envs, hatd3.updates_per_step) == (1000, 20, 1)
    mappo = run_spec.resolve({"env": "navigation", "algo": "mappo"}, [], [], None).config
    assert (mappo.n_envs, mappo.mappo_rollout_length) == (40, 25)
    cpig = run_spec.resolve({"env": "navigation"}, [], [], None).config
    assert (cpig.batch_size, cpig.n_envs, cpig.updates_per_step) == (256, 10, 10)
    user = run_spec.resolve({"env": "navigation", "algo": "hatd3", "n_envs": 4}, ["batch_size=64"], [], None)
    assert (user.config.n_envs, user.config.batch_size) == (4, 64)


def test_columns_rows_and_summary():
    header = outputs.columns(
        ("actor_lr",), ["q_mean", "eval_return", "actor_loss", "env_steps", "eval_return_std"]
    )
    assert header[:6] == ["step", "seed", "actor_lr", "wall_time", "eval_return", "eval_return_std"]
    assert header[6:] == ["actor_loss", "q_mean"]
    runs = [({"actor_lr": 0.1}, 0), ({"actor_lr": 0.1}, 1), ({"actor_lr": 0.2}, 0), ({"actor_lr": 0.2}, 1)]
    metrics = {"env_steps": np.full(4, 100), "eval_return": np.float32([1, 3, 5, np.nan]),
               "eval_return_std": np.zeros(4), "actor_loss": np.ones(4), "q_mean": np.ones(4)}  # fmt: skip
    rows = outputs.chunk_rows(metrics, runs, wall_time=1.5)
    summary = outputs.summarize(rows, ("actor_lr",))
    assert summary["points"][0]["final_eval_return_mean"] == 2.0 and summary["points"][0]["seeds"] == [0, 1]
    assert summary["points"][1]["final_eval_return_mean"] is None  # NaN -> null in JSON
    assert summary["best"] == {"actor_lr": 0.1, "step": 100, "eval_return_mean": 2.0}
    text = outputs.format_rows(rows, header, with_header=True)
    assert text.splitlines()[1] == "100,0,0.1,1.5,1.0,0.0,1.0,1.0"


def test_metrics_csv_round_trips_bit_exactly_and_drops_a_cut_short_line(tmp_path):
    header = outputs.columns((), ["eval_return", "eval_return_std", "env_steps"])
    metrics = {
        "env_steps": np.full(2, 100),
        "eval_return": np.float32([1 / 3, -2e-9]),
        "eval_return_std": np.ones(2),
    }
    rows = outputs.chunk_rows(metrics, [({}, 7), ({}, 8)], wall_time=0.5)
    writer = outputs.MetricsCSV(tmp_path / "metrics.csv", header)
    writer.append(rows)
    with open(tmp_path / "metrics.csv", "a") as f:
        f.write("200,7,0.9,-1.2")  # a crash mid-write
    read_header, read = outputs.read_rows(tmp_path / "metrics.csv")
    assert read_header == header and read == rows
    assert np.float32(read[0]["eval_return"]) == np.float32(1 / 3)


def test_first_non_finite_names_losses_first_and_skips_train_metrics():
    metrics = {"eval_return": np.float32([1, np.nan]), "critic_loss": np.float32([np.inf, 0]),
               "train_return": np.float32([np.nan, np.nan]), "env_steps": np.int32([5, 5])}  # fmt: skip
    assert first_non_finite(metrics, np.array([True, True])) == ("critic_loss", 0, np.inf)
    assert first_non_finite({"train_return": metrics["train_return"]}, np.array([True, False]))[:2] == (
        "parameters", 1,
    )  # fmt: skip
    assert first_non_finite({"eval_return": np.float32([1, 2])}, np.array([True, True])) is None


def test_progress_line():
    line = progress.format_line(3000, 20000, 850.0, "eval -12.3")
    assert "3000/20000 env steps" in line and "15%" in line and "850 steps/s" in line
    assert "ETA 0:00:20" in line and line.endswith("eval -12.3")
    assert "compiling" in progress.format_line(0, 100, None, "")


def test_stop_signals_record_the_first_signal_and_restore_the_handlers():
    before = signal.getsignal(signal.SIGTERM)
    with StopSignals() as stop:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.01)  # the handler runs between bytecodes of the main thread
        assert stop.signum == signal.SIGTERM
        assert signal.getsignal(signal.SIGTERM) == before  # a second signal gets the default behaviour
    assert signal.getsignal(signal.SIGTERM) == before and 128 + stop.signum == 143


def test_metrics_csv_cells_keep_float32_values_exactly_in_fewer_digits(tmp_path):
    """chunk_rows turns float32 metrics into float32's shortest round-trip digits: each cell read back and
    cast to float32 has the same bits as the metric, the rows read back equal the rows written, and the
    cells take fewer characters than the float32 values' exact float64 repr; NaN stays NaN."""
    rng = np.random.default_rng(0)
    values = (rng.normal(size=200) * 10.0 ** rng.integers(-8, 8, size=200)).astype(np.float32)
    values[-1] = np.nan
    metrics = {"env_steps": np.full(200, 10), "eval_return": values, "eval_return_std": values * 0}
    rows = outputs.chunk_rows(metrics, [({}, seed) for seed in range(200)], wall_time=0.5)
    path = tmp_path / "metrics.csv"
    header = outputs.columns((), list(metrics))
    outputs.MetricsCSV(path, header).append(rows)
    _, back = outputs.read_rows(path)
    assert back[:-1] == rows[:-1] and np.isnan(back[-1]["eval_return"])
    got = np.array([r["eval_return"] for r in back], dtype=np.float32)
    np.testing.assert_array_equal(got[:-1].view(np.uint32), values[:-1].view(np.uint32))
    column = header.index("eval_return")
    cells = [line.split(",")[column] for line in path.read_text().splitlines()[1:-1]]
    assert sum(map(len, cells)) < 0.7 * sum(len(repr(float(v))) for v in values[:-1])


def test_final_line_rounds_returns_and_names_a_non_finite_one():
    assert _return_text(-19.3338335) == "-19.334" and _return_text(0.4405114999999995) == "0.441"
    assert _return_text(None) == "nan"  # summary.json's null for a diverged run


def test_children_of_this_module_compile_at_llvm_level_0():
    """tests/conftest.py's `children_compile_fast`: a child of this module inherits LLVM level 0 (unless the
    suite was started with a level of its own)."""
    code = "import os; print(os.environ['XLA_FLAGS'])"
    child = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    level = [flag for flag in child.split() if flag.startswith("--xla_backend_optimization_level=")]
    assert fast_compile.level_given() or level == ["--xla_backend_optimization_level=0"]
