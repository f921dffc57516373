"""`python -m cpig_jax.run`: train, evaluate, write outputs, checkpoint, resume. See `--help` and README.

The host loop around the trainer: parse and validate everything first (exit 2, one line, no traceback),
check the replay buffers fit the device, then run `config.n_chunks` jitted chunks of `eval_every` env
steps for all (sweep point, seed) runs at once. After each chunk its metrics rows are appended to
metrics.csv (fsynced), then, when due, the full state is checkpointed. SIGINT/SIGTERM only set a flag:
the current chunk finishes, is recorded and checkpointed, and the process exits 130/143.

The replay buffer is never larger than the run can fill: it holds min(buffer_size, the transitions the
run adds per seed + one slot per env) (`Config.replay_capacity`; at least 2 episodes per env), so a
2,000-step run allocates 2,000-odd transitions, not the default 1M. config.json keeps the given
buffer_size; the cap is derived from it and the run's length, and the start line states it. A capped
buffer never fills, so it samples exactly what the full-size one would: results do not change. `--resume
DIR --steps N` past the cap grows the buffer to the longer run's cap (exactly: the restored buffer never
wrapped), up to buffer_size.

One process writes a run directory at a time: it holds an exclusive lock (flock) on the directory while
it runs, and a second `--out` or `--resume` of the same directory is refused (exit 2) before it writes.

Exit status (each with one line on stderr, no traceback):
  0    done;
  1    non-finite loss or parameters: stopped without saving that state, the last good checkpoint kept;
  2    bad flag or config, --out not empty, a checkpoint refused (corrupt, another run's) or the run
       directory in use by another process; nothing was written;
  3    an output or checkpoint could not be written (disk full, permissions, I/O error): the line names
       the file, what was being written, about how much space it needs and how much is free; a partial
       checkpoint is removed, the last complete one and metrics.csv/config.json are kept, so
       `--resume DIR` continues from that checkpoint once there is space;
  130 / 143  stopped by SIGINT / SIGTERM after saving a checkpoint.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import fcntl
import math
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import envs
from cpig_jax.algos import registry
from cpig_jax.core.config import ConfigError, make_hparams
from cpig_jax.core.sharding import check_runs_divisible, run_mesh, shard_runs, sharded_trainer
from cpig_jax.core.trainer import make_trainer, seed_keys, stack_hparams
from cpig_jax.runs import checkpoint, outputs
from cpig_jax.runs import spec as run_spec
from cpig_jax.runs.checkpoint import CheckpointError
from cpig_jax.runs.outputs import WriteError
from cpig_jax.runs.progress import Progress
from cpig_jax.runs.spec import RunSpec, identity_of
from cpig_jax.runs.tensorboard import TensorBoardLog

DEFAULT_CHECKPOINT_EVERY = 100_000  # env steps per seed
# The only flags a resumed run may change: none of them changes what a chunk computes.
RESUME_FLAGS = ("steps", "checkpoint_every", "devices", "tensorboard")
CPU_MEMORY_FRACTION = 0.5  # the state plus its host copy while checkpointing must fit the free RAM
DEVICE_MEMORY_FRACTION = 0.9  # leave room on an accelerator for parameters, activations and XLA


class UsageError(Exception):
    """A user error that is not about one config field (out dir, resume, memory); exit status 2."""


class NonFinite(Exception):
    """A loss, metric or parameter became NaN or infinite; exit status 1 (the state is not saved)."""


def build_parser() -> argparse.ArgumentParser:
    """The command line (long only because it declares every flag with its help text, one call each)."""
    p = run_spec.OneLineParser(
        prog="python -m cpig_jax.run",
        description="Train CPIG (or a variant or baseline) on one env; seeds and a hyperparameter grid run "
        "in one vmapped program. With only --env, the paper's settings for that env are used.",
        epilog=(
            "Outputs (in --out): config.json, metrics.csv (one row per eval point per run), summary.json, "
            "curve.png, checkpoints/ (with --tensorboard also tensorboard/<run>/). Exit status: 0 done; "
            "1 non-finite loss or parameters (last good checkpoint kept); 2 bad flag, config or checkpoint, "
            "or the run directory in use by another process; 3 an output or checkpoint could not be written "
            "(disk full, permissions: the line says what, how much it needs and how much is free; the "
            "partial checkpoint is removed, --resume continues from the last complete one); "
            "130/143 stopped by SIGINT/SIGTERM after a checkpoint."
        ),
        allow_abbrev=False,
    )
    a = p.add_argument
    a("--env", help=f"environment: {', '.join(envs.registered())}")
    a("--reward", help="reward type: dense (default) or sparse")
    a("--algo", help=f"algorithm (default cpig): {', '.join(registry.names())}")
    a("--seeds", type=int, metavar="N", help="number of seeds, run side by side (default 1)")
    a("--seed", type=int, metavar="S", help="first seed; the seeds are S, S+1, ..., S+N-1 (default 0)")
    a(
        "--steps",
        type=int,
        metavar="N",
        help="env steps per seed (config total_steps); rounded up to a "
        "multiple of --eval-every. With --resume: continue (or extend) the run to N steps; the replay "
        "buffer, capped at what the run adds (at most buffer_size), grows with it",
    )
    a("--n-envs", type=int, metavar="N", help="parallel training envs per seed (must divide --eval-every)")
    a("--eval-every", type=int, metavar="N", help="env steps between evaluations; one jitted chunk each")
    a("--eval-episodes", type=int, metavar="N", help="episodes per evaluation")
    a(
        "--out",
        metavar="DIR",
        help="output directory (default runs/<env>-<algo>-<timestamp>/); must be new or empty",
    )
    a(
        "--config",
        metavar="FILE",
        help="TOML (.toml) or JSON (.json) mapping of config keys, with an optional "
        "'sweep' table of key -> list; flags and --set override it",
    )
    a(
        "--set",
        action="append",
        default=None,
        metavar="KEY=VALUE",
        help="set any config field, e.g. --set "
        "actor_lr=3e-4 --set critic_hidden=256,256 (repeatable; unknown keys are errors)",
    )
    a(
        "--sweep",
        action="append",
        default=None,
        metavar="KEY=V1,V2",
        help="grid over a traced float setting of the algorithm "
        f"(repeatable; grid x seeds run in one program): {run_spec.sweep_help()}",
    )
    a(
        "--resume",
        metavar="DIR",
        help="continue the run in DIR from its latest checkpoint (its config.json "
        "gives every setting; only --steps and --checkpoint-every may be added)",
    )
    a(
        "--checkpoint-every",
        type=int,
        metavar="N",
        help=f"env steps between checkpoints, rounded up to whole "
        f"chunks (default {DEFAULT_CHECKPOINT_EVERY}); one is always saved at the end and on SIGINT/SIGTERM",
    )
    a(
        "--devices",
        type=int,
        metavar="N",
        help="split the (sweep point, seed) runs evenly over N local devices (default 1; N must divide the "
        "number of runs); results match a 1-device run to float rounding. May be changed on --resume",
    )
    a(
        "--tensorboard",
        action="store_true",
        default=None,
        help="also write TensorBoard event files (DIR/tensorboard/<seed and sweep point>/, every metric, "
        "after each chunk); off by default. Kept on by --resume once given",
    )
    return p


@dataclasses.dataclass(frozen=True)
class Plan:
    spec: RunSpec
    out: Path
    resume: bool
    checkpoint_every: int  # env steps per seed
    devices: int = 1  # local devices the runs are split over: placement only, not part of the run identity
    tensorboard: bool = False  # also write TensorBoard event files (an output, not part of the run identity)


def given(args: argparse.Namespace) -> dict[str, Any]:
    return {k: v for k, v in vars(args).items() if v is not None}


def plan_fresh(args: argparse.Namespace, now: datetime.datetime) -> Plan:
    flags = {k: v for k, v in given(args).items() if k in ("env", "reward", *run_spec.FLAG_FIELDS)}
    spec = run_spec.resolve(flags, args.set or [], args.sweep or [], args.config)
    cfg = spec.config
    out = Path(args.out) if args.out else Path("runs") / f"{cfg.env}-{cfg.algo}-{now:%Y%m%d-%H%M%S}"
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UsageError(
            f"--out {out}: exists and is not empty; continue it with --resume {out} or pick another --out"
        )
    return Plan(
        spec,
        out,
        resume=False,
        checkpoint_every=_checkpoint_every(args),
        devices=_devices(args),
        tensorboard=bool(args.tensorboard),
    )


def plan_resume(args: argparse.Namespace) -> Plan:
    extra = sorted(set(given(args)) - {"resume", *RESUME_FLAGS})
    if extra:
        flags = ", ".join("--" + k.replace("_", "-") for k in extra)
        raise UsageError(
            f"--resume: {flags} cannot be changed on resume (settings come from the run's config.json); "
            "only --steps, --checkpoint-every, --devices and --tensorboard may be given"
        )
    out = Path(args.resume)
    saved = _read_json(out / "config.json", "--resume")
    try:
        spec = run_spec.spec_from_json(saved)
    except (KeyError, TypeError) as err:
        raise UsageError(f"--resume {out}: config.json is incomplete ({err})") from None
    if args.steps is not None:
        run_spec.check_flag_ranges({"steps": args.steps})
        spec = dataclasses.replace(
            spec, config=run_spec.round_total_steps(spec.config.replace(total_steps=args.steps))
        )
    every = args.checkpoint_every if args.checkpoint_every is not None else saved.get("checkpoint_every")
    return Plan(
        spec,
        out,
        resume=True,
        checkpoint_every=_checkpoint_every(args, every),
        devices=_devices(args),
        tensorboard=bool(args.tensorboard or saved.get("tensorboard", False)),
    )


def _checkpoint_every(args: argparse.Namespace, fallback: int | None = None) -> int:
    every = (
        args.checkpoint_every if args.checkpoint_every is not None else (fallback or DEFAULT_CHECKPOINT_EVERY)
    )
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise UsageError(f"--checkpoint-every={every!r}: must be an integer >= 1 (env steps)")
    return every


def _devices(args: argparse.Namespace) -> int:
    if args.devices is not None and args.devices < 1:
        raise UsageError(f"--devices={args.devices}: must be an integer >= 1 (local devices)")
    return 1 if args.devices is None else args.devices


def _read_json(path: Path, flag: str) -> dict[str, Any]:
    import json

    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(
            f"{flag} {path.parent}: no config.json there (not a cpig_jax run directory)"
        ) from None
    except (OSError, ValueError) as err:
        raise UsageError(f"{flag} {path.parent}: config.json is unreadable ({err})") from None
    if not isinstance(data, dict):
        raise UsageError(f"{flag} {path.parent}: config.json is not a JSON object")
    return data


def lock_run_dir(out: Path) -> int:
    """An exclusive lock on the run directory for this process's lifetime (the returned fd holds it).

    UsageError when another process holds it. Where the filesystem has no flock (some network ones) the
    run goes on unlocked."""
    try:
        fd = os.open(out, os.O_RDONLY | os.O_DIRECTORY)
    except OSError as err:
        raise UsageError(f"{out}: cannot open the run directory ({outputs.os_reason(err)})") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise UsageError(
            f"{out}: another cpig_jax.run process is writing this run directory; wait for it to finish "
            "(or stop it) before resuming it, or pick another --out"
        ) from None
    except OSError:
        pass
    return fd


def make_out_dir(out: Path) -> int:
    """Create --out and lock it; refuse (UsageError) where another run got there first."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise outputs.write_error(out, "the run directory", err, None) from None
    fd = lock_run_dir(out)
    if any(out.iterdir()):  # another run wrote it between plan_fresh's check and the lock
        os.close(fd)
        raise UsageError(
            f"--out {out}: exists and is not empty; continue it with --resume {out} or pick another --out"
        )
    return fd


def memory_budget(device: jax.Device) -> tuple[int | None, str]:
    """Bytes the replay buffers may take on `device`, and how that was decided."""
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    if stats and stats.get("bytes_limit"):
        limit = int(stats["bytes_limit"])
        return int(
            limit * DEVICE_MEMORY_FRACTION
        ), f"{DEVICE_MEMORY_FRACTION:.0%} of {outputs.human_bytes(limit)} device memory"
    try:
        free = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None, "unknown memory size"
    return int(
        free * CPU_MEMORY_FRACTION
    ), f"{CPU_MEMORY_FRACTION:.0%} of {outputs.human_bytes(free)} free RAM"


def describe_device(device: jax.Device) -> str:
    return f"{device.platform}:{device.id} ({device.device_kind})"


def run_label(point: dict[str, float], seed: int) -> str:
    return ", ".join([f"seed={seed}", *(f"{k}={v:g}" for k, v in point.items())])


def first_non_finite(
    metrics: dict[str, np.ndarray], params_finite: np.ndarray
) -> tuple[str, int, float] | None:
    """(metric, run index, value) of the first non-finite loss/metric or parameter set, else None.

    train_* metrics are NaN by design when no training episode ended in the chunk, so they are skipped.
    """
    names = sorted(
        (k for k in metrics if not k.startswith("train_") and k != "env_steps"),
        key=lambda k: (not k.endswith("_loss"), k),
    )
    for name in names:
        values = np.asarray(metrics[name])
        if np.issubdtype(values.dtype, np.floating):
            bad = np.flatnonzero(~np.isfinite(values))
            if bad.size:
                return name, int(bad[0]), float(values[bad[0]])
    bad = np.flatnonzero(~np.asarray(params_finite))
    return ("parameters", int(bad[0]), math.nan) if bad.size else None


@jax.jit
def _params_finite(learner: Any) -> jax.Array:
    """Per run: are all float leaves of the learner (parameters, optimiser and EMA state) finite?"""
    leaves = [x for x in jax.tree.leaves(learner) if jnp.issubdtype(x.dtype, jnp.inexact)]
    flags = [jnp.all(jnp.isfinite(x.reshape(x.shape[0], -1)), axis=1) for x in leaves]
    return jnp.all(jnp.stack(flags), axis=0)


class StopSignals:
    """SIGINT/SIGTERM set `signum`; the loop saves a checkpoint after the current chunk and exits.

    A second signal gets the default behaviour (KeyboardInterrupt / termination): the last complete
    checkpoint stays valid because saves are atomic.
    """

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame: Any) -> None:
        self.signum = signum
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        name = signal.Signals(signum).name
        message = f"\n{name}: finishing the current chunk, then saving a checkpoint (again to abort)\n"
        try:  # os.write, not sys.stderr: the handler may run while the progress bar is mid-write to it
            os.write(sys.stderr.fileno(), message.encode())
        except (OSError, ValueError):
            pass

    def __enter__(self) -> StopSignals:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: Any) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def prepare(plan: Plan) -> tuple[Any, Any, Any, dict]:
    """Build the trainer and check the replay buffers fit: before anything is compiled or written."""
    cfg, runs = plan.spec.config, plan.spec.runs
    env = envs.make(cfg.env, cfg.reward, **cfg.env_kwargs)
    built = cfg if cfg.on_policy else cfg.replace(buffer_size=cfg.replay_buffer_size(env.episode_length))
    try:
        trainer = make_trainer(built, env)
    except ValueError as err:  # e.g. an algorithm not implemented yet
        raise UsageError(f"algo={cfg.algo!r}: {err}") from None
    mesh = device_mesh(plan, len(runs))
    if mesh is not None:
        trainer = sharded_trainer(trainer, mesh)
    device = jax.devices()[0]
    per_run, (budget, how) = trainer.buffer_bytes_per_seed, memory_budget(device)
    runs_here = len(runs) // plan.devices  # each device holds an equal share of the runs
    need = per_run * runs_here
    sizes = f"{_count(runs_here, 'run')} x {outputs.human_bytes(per_run)} = {outputs.human_bytes(need)}"
    buffers = f"replay buffers: {sizes}" if per_run else "no replay buffer (on-policy)"
    where = describe_device(device) if mesh is None else f"each of {plan.devices} {device.platform} devices"
    print(f"{buffers} on {where}{buffer_cap_text(cfg, built)}", flush=True)
    if budget is not None and need > budget:
        raise UsageError(
            f"buffer_size={cfg.buffer_size}: the replay buffers need {outputs.human_bytes(need)} for "
            f"{runs_here} runs per device, more than {how}; lower buffer_size, --steps, --seeds or the sweep"
            + ("" if mesh is None else f", or split them over more than {plan.devices} --devices")
        )
    keys = seed_keys([seed for _, seed in runs])
    hparams = stack_hparams([make_hparams(cfg, **point) for point, _ in runs])
    template = jax.eval_shape(trainer.init_batch, keys, hparams)
    described = ", ".join(map(describe_device, [device] if mesh is None else mesh.devices.flat))
    return trainer, keys, hparams, {"template": template, "device": described}


def buffer_cap_text(cfg: Any, built: Any) -> str:
    """What the start line adds when the replay buffer is cut to the run's length (Config.replay_capacity)."""
    if cfg.on_policy or built.buffer_size >= cfg.buffer_size // cfg.n_envs * cfg.n_envs:
        return ""
    steps = cfg.n_chunks * cfg.eval_every
    return (
        f"; buffer capped at {built.buffer_size:,} transitions per seed, as the run adds {steps:,} "
        f"(buffer_size={cfg.buffer_size}; a larger --steps on --resume grows it)"
    )


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def device_mesh(plan: Plan, n_runs: int) -> Any:
    """The mesh the runs are split over, or None for one device (make_trainer's own program, unchanged)."""
    if plan.devices == 1:
        return None
    try:
        mesh = run_mesh(plan.devices)
        check_runs_divisible(n_runs, plan.devices)  # here, before anything is compiled or written
    except ValueError as err:
        raise UsageError(f"--devices {plan.devices}: {err}") from None
    return mesh


def start_fresh(plan: Plan, trainer: Any, keys: Any, hparams: Any, device: str, argv: list[str]) -> dict:
    """config.json in the (created, locked) run directory, and the initial state."""
    outputs.write_json(
        plan.out / "config.json",
        {
            **run_spec.spec_to_json(plan.spec),
            "checkpoint_every": plan.checkpoint_every,
            "tensorboard": plan.tensorboard,
            "command": ["python", "-m", "cpig_jax.run", *argv],
            "created": datetime.datetime.now().isoformat(timespec="seconds"),
            "device": device,
            "versions": outputs.versions(),
        },
    )
    return {"state": trainer.init_batch(keys, hparams), "chunk": 0, "wall": 0.0, "rows": [], "header": None}


def start_resumed(plan: Plan, template: Any, argv: list[str]) -> dict:
    """Restore the latest checkpoint and the metrics rows up to it; refuse (nothing written) on a mismatch.

    A replay buffer capped at the checkpointed run's length (Config.replay_capacity) comes back resized to
    this run's, exactly (checkpoint.restore)."""
    cfg, n_runs = plan.spec.config, len(plan.spec.runs)
    ckpt = checkpoint.latest(plan.out / "checkpoints")
    if ckpt is None:
        raise UsageError(f"--resume {plan.out}: no complete checkpoint in {plan.out / 'checkpoints'}")
    state, meta = checkpoint.restore(ckpt, template, identity_of(plan.spec))
    grown = ""
    if meta.get("buffer_resized"):
        stored, capacity = meta["buffer_resized"]
        grown = f"; replay buffer {stored * cfg.n_envs:,} -> {capacity * cfg.n_envs:,} transitions per seed"
    step = meta["step"]
    if step % cfg.eval_every:
        raise CheckpointError(f"{ckpt}: step {step} is not a whole number of chunks of {cfg.eval_every}")
    chunk = step // cfg.eval_every
    try:
        header, rows = outputs.read_rows(plan.out / "metrics.csv")
    except (OSError, ValueError, KeyError) as err:
        raise UsageError(f"--resume {plan.out}: metrics.csv is missing or unreadable ({err})") from None
    kept = [r for r in rows if r["step"] <= step]
    if len(kept) != chunk * n_runs:
        raise UsageError(
            f"--resume {plan.out}: metrics.csv has {len(kept)} rows up to step {step}, expected "
            f"{chunk * n_runs} ({chunk} evals x {n_runs} runs)"
        )
    # Everything checked: from here on the run directory is changed.
    outputs.MetricsCSV(plan.out / "metrics.csv", header).rewrite(kept)
    saved = _read_json(plan.out / "config.json", "--resume")
    saved["config"]["total_steps"] = cfg.total_steps
    saved["checkpoint_every"] = plan.checkpoint_every
    saved["tensorboard"] = plan.tensorboard
    saved.setdefault("resumed", []).append(
        {
            "from_step": step,
            "command": ["python", "-m", "cpig_jax.run", *argv],
            "time": datetime.datetime.now().isoformat(timespec="seconds"),
        }
    )
    outputs.write_json(plan.out / "config.json", saved)
    print(f"resuming {plan.out} from {ckpt.name} (env step {step} of {cfg.total_steps}){grown}", flush=True)
    return {
        "state": state,
        "chunk": chunk,
        "wall": float(meta.get("wall_time", 0.0)),
        "rows": kept,
        "header": header,
    }


def eval_text(rows: list[dict[str, Any]], sweep_keys: tuple[str, ...]) -> str:
    """Latest eval return, mean over seeds; with a sweep, the best point's."""
    means = {
        p: float(np.mean([r["eval_return"] for r in g]))
        for p, g in outputs.group_by_point(rows, sweep_keys).items()
    }
    if not means:
        return ""
    point = max(means, key=lambda p: means[p] if math.isfinite(means[p]) else -math.inf)
    if not sweep_keys:
        return f"eval {means[point]:.3g}"
    return f"best eval {means[point]:.3g} ({outputs.point_label(sweep_keys, point)})"


class ChunkLog:
    """metrics.csv rows, the progress bar and the run's clock (wall_time sums over resumes)."""

    def __init__(self, plan: Plan, start: dict):
        self.plan, self.first_chunk = plan, start["chunk"]
        self.rows, self.wall0, self.t0 = list(start["rows"]), start["wall"], time.monotonic()
        self.writer = (
            outputs.MetricsCSV(plan.out / "metrics.csv", start["header"]) if start["header"] else None
        )
        self.progress = Progress(plan.spec.config.n_chunks * plan.spec.config.eval_every)
        self.closed = False
        self.tensorboard = None
        if plan.tensorboard:  # events after the checkpoint resumed from are purged (written again)
            purge = start["chunk"] * plan.spec.config.eval_every + 1 if plan.resume else None
            self.tensorboard = TensorBoardLog(plan.out, plan.spec.runs, purge_step=purge)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self.progress.close()
        if self.tensorboard is not None:
            self.tensorboard.close()

    def record(self, chunk: int, metrics: dict[str, np.ndarray]) -> tuple[int, float]:
        """Append the chunk's rows (fsynced) and update the bar; returns (env step, wall time)."""
        spec, cfg = self.plan.spec, self.plan.spec.config
        wall = self.wall0 + time.monotonic() - self.t0
        new_rows = outputs.chunk_rows(metrics, spec.runs, wall)
        if self.writer is None:
            header = outputs.columns(spec.sweep_keys, list(metrics))
            self.writer = outputs.MetricsCSV(self.plan.out / "metrics.csv", header)
        self.writer.append(new_rows)
        if self.tensorboard is not None:
            try:
                self.tensorboard.write(new_rows)
            except OSError as err:
                raise outputs.write_error(
                    self.plan.out / "tensorboard", "TensorBoard events", err, None
                ) from None
        self.rows += new_rows
        step = int(metrics["env_steps"][0])
        compiled = chunk == self.first_chunk  # warm-up and learning chunks are one program
        last = chunk == cfg.n_chunks - 1
        self.progress.update(step, eval_text(new_rows, spec.sweep_keys), force=last, compiled=compiled)
        return step, wall


def train(plan: Plan, trainer: Any, start: dict, stop: StopSignals) -> int:
    """The chunk loop; returns the exit status (a failed write raises WriteError, saying what is kept)."""
    ckpt_dir = plan.out / "checkpoints"
    # Restored arrays are committed to a device and a fresh state is not; committing both the same way
    # gives a resumed run the very program (and persistent-cache entry) that the uninterrupted one ran.
    if plan.devices == 1:
        state = jax.device_put(start["state"], jax.devices()[0])
    else:
        state = shard_runs(start["state"], run_mesh(plan.devices))
    log, saved = ChunkLog(plan, start), {"last": checkpoint.latest(ckpt_dir)}
    try:
        status = _chunks(plan, trainer, state, start["chunk"], log, stop, saved)
        log.close()
        finish(plan, log.rows)
    except WriteError as err:
        last = saved["last"]
        if last is None:
            kept = "no checkpoint was saved yet: start the run again once there is space"
        else:
            kept = (
                f"kept: config.json, metrics.csv and the last complete checkpoint {last}; once there is "
                f"space, continue with: python -m cpig_jax.run --resume {plan.out}"
            )
        raise WriteError(f"{err}; {kept}") from None
    finally:
        log.close()  # the progress bar's line ends before any message
    if status is None:
        return 0
    resume = f"python -m cpig_jax.run --resume {plan.out}"
    print(f"stopped at env step {status[1]}; checkpoint {saved['last']}; continue with: {resume}", flush=True)
    return status[0]


def _chunks(
    plan: Plan, trainer: Any, state: Any, first: int, log: ChunkLog, stop: StopSignals, saved: dict
) -> tuple[int, int] | None:
    """Train chunks `first`.. and checkpoint them (`saved["last"]`: the latest complete checkpoint).

    None when all are done; (exit status, env step) when stopped by a signal. A non-finite value raises
    NonFinite."""
    spec, cfg, ckpt_dir = plan.spec, plan.spec.config, plan.out / "checkpoints"
    every_chunks = max(1, math.ceil(plan.checkpoint_every / cfg.eval_every))
    identity = identity_of(spec)
    for chunk in range(first, cfg.n_chunks):
        state, metrics = trainer.train_chunk_batch(state, chunk >= cfg.warmup_chunks)
        metrics = jax.device_get(metrics)
        step, wall = log.record(chunk, metrics)
        bad = first_non_finite(metrics, np.asarray(_params_finite(state.learner)))
        if bad:
            name, run, value = bad
            last = saved["last"]
            kept = f"last good checkpoint: {last}" if last else "no checkpoint was saved yet"
            raise NonFinite(
                f"non-finite {name} ({value}) in run {run_label(*spec.runs[run])} at env step {step}; "
                f"stopped without saving this state; {kept}"
            )
        if chunk == cfg.n_chunks - 1 or (chunk + 1) % every_chunks == 0 or stop.signum:
            extra = {"wall_time": wall, "chunk": chunk + 1}
            saved["last"] = checkpoint.save(ckpt_dir, step, state, identity, extra)
        if stop.signum:
            return 128 + stop.signum, step
    return None


def finish(plan: Plan, rows: list[dict[str, Any]]) -> None:
    """summary.json and curve.png from the metrics rows; a one-line summary per sweep point."""
    if not rows:
        return
    spec = plan.spec
    summary = outputs.summarize(rows, spec.sweep_keys)
    outputs.write_json(plan.out / "summary.json", summary)
    title = f"{spec.config.env} ({spec.config.reward}), {spec.config.algo}"
    outputs.plot_curve(rows, spec.sweep_keys, plan.out / "curve.png", title)
    for entry in summary["points"]:
        point = outputs.point_label(spec.sweep_keys, tuple(entry[k] for k in spec.sweep_keys))
        label = ", ".join(filter(None, [point, _count(len(entry["seeds"]), "seed")]))
        mean, std = (_return_text(entry[f"final_eval_return_{k}"]) for k in ("mean", "std"))
        print(f"eval return at step {entry['final_step']} ({label}): {mean} +- {std}")
    print(f"outputs in {plan.out}", flush=True)


def _return_text(x: float | None) -> str:
    """A summary's return for the final line: 3 decimals; None (a non-finite value in summary.json) as nan."""
    return "nan" if x is None else f"{x:.3f}"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser().parse_args(argv)
    lock = None
    try:
        plan = plan_resume(args) if args.resume else plan_fresh(args, datetime.datetime.now())
        if plan.resume:
            lock = lock_run_dir(plan.out)
        trainer, keys, hparams, info = prepare(plan)
        with StopSignals() as stop:
            if plan.resume:
                start = start_resumed(plan, info["template"], argv)
            else:
                lock = make_out_dir(plan.out)
                start = start_fresh(plan, trainer, keys, hparams, info["device"], argv)
            done_steps = start["chunk"] * plan.spec.config.eval_every
            if start["chunk"] >= plan.spec.config.n_chunks:
                print(f"{plan.out}: already at env step {done_steps}; nothing to run")
                finish(plan, start["rows"])
                return 0
            return train(plan, trainer, start, stop)
    except (ConfigError, UsageError, CheckpointError) as err:
        return _fail(err, 2)
    except NonFinite as err:
        sys.stderr.write(f"{' '.join(str(err).split())}\n")
        return 1
    except WriteError as err:
        return _fail(err, 3)
    except KeyboardInterrupt:
        sys.stderr.write("cpig_jax.run: aborted; the last complete checkpoint (if any) is unchanged\n")
        return 130
    finally:
        if lock is not None:
            os.close(lock)


def _fail(err: Exception, status: int) -> int:
    sys.stderr.write(f"cpig_jax.run: error: {' '.join(str(err).split())}\n")  # always one line
    return status


if __name__ == "__main__":
    sys.exit(main())
