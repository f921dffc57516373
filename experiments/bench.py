"""Benchmarks, one command: `python experiments/bench.py SUBCOMMAND [options]` (`SUBCOMMAND --help` for each).

  envs           env steps/s of the JAX envs (random actions, auto-reset) and of mpe2's own Python loop
  envs-mjx       throughput of the MJX MuJoCo envs and the env wrapper's overhead over bare `mjx.step`
  init           compile and run time of the on-policy init program with either orthogonal init
  time           in one program: the paper's Table II timings, env overhead, end to end, memory, scaling
  train          ms per training iteration and env steps/s, per algorithm and seed count
  census-chunk   kernel census of one training iteration, by part and by loop of the compiled chunk
  census-update  kernel census of one learner update (ops in the compiled HLO of `algo.update`, and the
                 longest chain of dependent launches in it)

Every subcommand prints one markdown report, a header (date, machine, jax devices, load average before the
run, versions, the command) and its table(s), and writes it to `--out FILE` when given (`train` appends).
Timing everywhere: compilation and a warm-up call excluded, `block_until_ready`, median of `--repeats` calls.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import faulthandler
import gc
import math
import os
import platform
import re
import signal
import statistics
import subprocess
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if __package__ in (None, ""):  # run as a file: import this checkout's `envs`, `cpig_jax`, `experiments`
    sys.path.insert(0, str(ROOT))

import envs  # noqa: E402
from cpig_jax.algos import make_algorithm, registry  # noqa: E402
from cpig_jax.algos.base import run_vmap  # noqa: E402
from cpig_jax.core.config import Config, ConfigError, make_hparams, paper_config, validate  # noqa: E402
from cpig_jax.core.trainer import make_trainer, seed_keys, stack_hparams, update_unroll  # noqa: E402
from cpig_jax.runs import spec as run_spec  # noqa: E402

# ---------------------------------------------------------------------------------------------------------
# Shared: timing, solver settings, the report's header, writing the report
# ---------------------------------------------------------------------------------------------------------

MPE = ("navigation", "reference")
MJX_ENVS = ("halfcheetah_2x3", "halfcheetah_6x1", "hopper_3x1", "humanoid_17x1", "reacher4_2x1")


def median_seconds(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of `repeats` calls of `fn`, each waited on (`block_until_ready` of its result)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def parse_solver(text: str) -> tuple[tuple[str, int], ...]:
    """MJX solver caps as env options, sorted by name (as Config.env_options keeps them): "default" -> ()
    (each env's default caps); "asset" -> both 0 (the asset's own solver, the envs' default before
    2026-12-15); "4x2" -> solver_iterations 4, ls_iterations 2. ValueError naming the setting otherwise."""
    if text == "default":
        return ()
    if text == "asset":
        return (("ls_iterations", 0), ("solver_iterations", 0))
    try:
        iterations, ls = (int(v) for v in text.split("x"))
    except ValueError:
        raise ValueError(
            f"solver {text!r}: expected 'default', 'asset' or ITERATIONSxLS_ITERATIONS, e.g. 4x4"
        ) from None
    return (("ls_iterations", ls), ("solver_iterations", iterations))


def env_rollout(env, batch: int, n_steps: int):
    """jit((states, key) -> (states, key)): n_steps of vmapped env.step under uniform random actions drawn
    inside the scan (auto-reset, observations, rewards included)."""

    def body(states, key):
        act_key, step_key = jax.random.split(key)
        actions = jax.vmap(env.random_actions)(jax.random.split(act_key, batch))
        states, timestep = jax.vmap(env.step)(states, actions, jax.random.split(step_key, batch))
        return states, timestep.reward.sum()  # a reduced output, so the scan stacks no timesteps

    def rollout(states, key):
        key, scan_key = jax.random.split(key)
        states, _ = jax.lax.scan(body, states, jax.random.split(scan_key, n_steps))
        return states, key

    return jax.jit(rollout)


def load_average() -> str:
    """Other processes on a shared machine skew the numbers: the report says how busy it was."""
    return ", ".join(f"{x:.1f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "unknown"


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def header(command: str, load: str, devices: bool = True) -> str:
    """The report's header. `devices=False` leaves the jax devices out (and the backend uninitialised)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    machine = f"{cpu_model()}, {cores} cores available"
    if devices:
        kinds = sorted({f"{d.device_kind} ({d.platform})" for d in jax.devices()})
        machine += f"; jax devices: {', '.join(kinds)}"
    versions = [f"jax {jax.__version__}"]
    if "mujoco" in sys.modules:  # the MJX envs ran
        versions.append(f"mujoco {sys.modules['mujoco'].__version__}")
    versions.append(f"python {platform.python_version()}")
    return "\n".join(
        [
            f"- date: {datetime.date.today().isoformat()}",
            f"- machine: {machine}",
            f"- load average before the run: {load}",
            f"- {', '.join(versions)}",
            f"- command: `{command}`",
        ]
    )


def report(args: argparse.Namespace, body: str, devices: bool = True) -> str:
    """Header + `body`, printed, and written to `args.out` (appended where `args.append_out`)."""
    text = f"{header(args.command, args.load, devices)}\n\n{body.rstrip()}\n"
    print(text)
    if args.out:
        with Path(args.out).open("a" if getattr(args, "append_out", False) else "w") as f:
            f.write(text)
    return text


def csv(text: str) -> list[str]:
    return [item for item in text.split(",") if item]


def ints(text: str) -> list[int]:
    return [int(item) for item in csv(text)]


# ---------------------------------------------------------------------------------------------------------
# envs: the JAX envs against mpe2's Python loop
# ---------------------------------------------------------------------------------------------------------

SMOKE_BATCHES = (2,)
SMOKE_STEPS = 5
MPE2_STEPS = 2000  # steps per timed repeat of the mpe2 loop (one env)
MPE2_SCENARIOS = {"navigation": "simple_spread_v3", "reference": "simple_reference_v3"}


@dataclasses.dataclass(frozen=True)
class Row:
    env: str
    impl: str  # e.g. "jax cpu" or "mpe2 python"
    batch: int  # parallel envs stepped together
    steps_per_s: float  # env steps per second: batch * steps / seconds (median over repeats)
    baseline: bool = False  # the reference implementation that speed-ups are measured against


def jax_row(name: str, batch: int, n_steps: int, repeats: int) -> Row:
    env = envs.make(name)
    reset_key, key = jax.random.split(jax.random.key(0))
    state, _ = jax.jit(jax.vmap(env.reset))(jax.random.split(reset_key, batch))
    rollout = env_rollout(env, batch, n_steps)
    carry = jax.block_until_ready(rollout(state, key))  # compile + warm-up

    def timed():
        nonlocal carry
        carry = jax.block_until_ready(rollout(*carry))

    seconds = median_seconds(timed, repeats)
    return Row(name, f"jax {jax.default_backend()}", batch, batch * n_steps / seconds)


def mpe2_row(name: str, n_steps: int, repeats: int) -> Row:
    """One mpe2 env stepped by its own Python loop with uniform random continuous actions."""
    import importlib

    module = importlib.import_module(f"mpe2.{MPE2_SCENARIOS[name]}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        par_env = module.parallel_env(continuous_actions=True, max_cycles=25)
        par_env.reset(seed=0)
    rng = np.random.default_rng(0)
    sizes = {a: par_env.action_space(a).shape for a in par_env.possible_agents}

    def loop():
        for _ in range(n_steps):
            if not par_env.agents:
                par_env.reset()
            par_env.step({a: rng.uniform(0.0, 1.0, s).astype(np.float32) for a, s in sizes.items()})

    loop()  # warm-up
    return Row(name, "mpe2 python", 1, n_steps / median_seconds(loop, repeats), baseline=True)


def mjx_env_rows(names: list[str], batches: list[int], repeats: int, n_steps: int, smoke: bool) -> list[Row]:
    """The MJX envs among `names` as `Row`s (none where mujoco is not installed)."""
    try:
        import mujoco  # noqa: F401
    except ImportError:
        return []
    rows = mjx_rows(batches=batches, repeats=repeats, smoke=smoke, envs=names, n_steps=n_steps)
    solver = lambda r: f"mjx {jax.default_backend()} solver {r.get('solver', '-')}"
    return [Row(r["env"], solver(r), r["batch"], r["steps_per_s"]) for r in rows]


def speedup(row: Row, rows: list[Row]) -> str:
    base = [r for r in rows if r.env == row.env and r.baseline]
    return f"{row.steps_per_s / base[0].steps_per_s:.1f}x" if base else "-"


def envs_table(rows: list[Row]) -> str:
    lines = ["| env | implementation | batch | env steps/s | vs baseline |", "|---|---|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r.env} | {r.impl} | {r.batch} | {r.steps_per_s:,.0f} | {speedup(r, rows)} |")
    return "\n".join(lines)


def run_envs(args: argparse.Namespace) -> list[Row]:
    """Env steps per second of this project's JAX envs and of their reference simulators.

    JAX rows: `jit(lax.scan(vmap(env.step)))` over `--steps` steps for each batch size, random actions drawn
    inside the scan, auto-reset included; compilation and one warm-up call excluded; `block_until_ready`;
    the median of `--repeats` timed calls. Reference rows: the reference simulator's own Python loop
    stepping one env (mpe2's parallel_env with continuous actions, resetting when the episode ends). MJX
    envs named in --envs add `envs-mjx` rows (default solver). Speed-ups are relative to the baseline row of
    the same env."""
    rows: list[Row] = []
    for name in (e for e in args.envs if e in MPE2_SCENARIOS):
        rows.append(mpe2_row(name, 20 if args.smoke else MPE2_STEPS, args.repeats))
        for batch in args.batches:
            rows.append(jax_row(name, batch, args.steps, args.repeats))
            print(f"{name} batch {batch}: {rows[-1].steps_per_s:,.0f} steps/s", file=sys.stderr, flush=True)
    rows += mjx_env_rows(args.envs, args.batches, args.repeats, args.steps, args.smoke)
    report(args, envs_table(rows))
    return rows


def check_envs(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    default_batches, default_steps = (SMOKE_BATCHES, SMOKE_STEPS) if args.smoke else ((1, 1024, 16384), 100)
    args.envs = csv(args.envs)
    args.batches = ints(args.batches) if args.batches else list(default_batches)
    args.steps = args.steps or default_steps
    args.repeats = 1 if args.smoke else args.repeats
    for name in args.envs:
        if name not in envs.registered():
            parser.error(f"unknown env {name!r}; registered: {', '.join(envs.registered())}")
    if min(args.batches) < 1 or args.steps < 1 or args.repeats < 1:
        parser.error(f"batches, steps, repeats must be >= 1: {args.batches}, {args.steps}, {args.repeats}")


# ---------------------------------------------------------------------------------------------------------
# envs-mjx: the MJX envs against bare mjx.step
# ---------------------------------------------------------------------------------------------------------

MJX_STEPS = 16  # scan length per timed call: short of most episode ends from a reset state (see `measure`)


def bare_rollout(env, batch: int, n_steps: int):
    """The same loop over the bare physics: frame_skip mjx.step calls under a uniform random ctrl."""
    from mujoco import mjx

    model, frame_skip = env.model, env.frame_skip
    low, high = env.mj_model.actuator_ctrlrange[:, 0], env.mj_model.actuator_ctrlrange[:, 1]

    def physics(data, ctrl):
        data = data.replace(ctrl=ctrl)
        return jax.lax.fori_loop(0, frame_skip, lambda _, d: mjx.step(model, d), data)

    def body(data, key):
        ctrl = jax.random.uniform(key, (batch, model.nu), minval=low, maxval=high)
        data = jax.vmap(physics)(data, ctrl)
        return data, data.qpos[:, 0].sum()

    def rollout(data, key):
        key, scan_key = jax.random.split(key)
        data, _ = jax.lax.scan(body, data, jax.random.split(scan_key, n_steps))
        return data, key

    return jax.jit(rollout)


def timed_call(rollout, carry) -> float:
    start = time.perf_counter()
    jax.block_until_ready(rollout(*carry))
    return time.perf_counter() - start


def measure(name: str, batch: int, n_steps: int, repeats: int, solver: str = "default") -> dict:
    """Env and bare loops from the same reset states, the same number of steps, the same action law.

    Every timed call restarts from those states: the physics cost depends on the state (a fallen Humanoid or
    Hopper has fewer active contacts than a standing one), and only the env resets fallen bodies, so threading
    the carry through the calls would compare different state distributions, not the wrapper's cost.
    """
    env = envs.make(name, **dict(parse_solver(solver)))
    reset_key, env_key, bare_key = jax.random.split(jax.random.key(0), 3)
    states, _ = jax.jit(jax.vmap(env.reset))(jax.random.split(reset_key, batch))
    env_run, bare_run = env_rollout(env, batch, n_steps), bare_rollout(env, batch, n_steps)
    env_carry, bare_carry = (states, env_key), (states.data, bare_key)
    timed_call(env_run, env_carry)  # compile + warm-up
    timed_call(bare_run, bare_carry)
    env_times, bare_times = [], []
    for _ in range(repeats):  # interleaved, so that load from other processes hits both alike
        env_times.append(timed_call(env_run, env_carry))
        bare_times.append(timed_call(bare_run, bare_carry))
    env_sps = batch * n_steps / statistics.median(env_times)
    bare_sps = batch * n_steps / statistics.median(bare_times)
    return {
        "env": name,
        "solver": "x".join(
            str(int(v)) for v in (env.mj_model.opt.iterations, env.mj_model.opt.ls_iterations)
        ),
        "batch": batch,
        "steps_per_s": env_sps,
        "bare_mjx_steps_per_s": bare_sps,
        "overhead_pct": (bare_sps / env_sps - 1.0) * 100.0,
    }


def mjx_rows(
    batches=(1, 256, 4096),
    repeats: int = 3,
    smoke: bool = False,
    envs: list[str] | tuple[str, ...] | None = None,
    n_steps: int | None = None,
    solver: str = "default",
) -> list[dict]:
    """One row per (MJX env, batch): env steps/s, bare mjx.step steps/s and the wrapper overhead in %.

    `envs`: names to measure (names that are not MJX envs are ignored; None: all five). `n_steps`: scan length
    per timed call (None: MJX_STEPS). `smoke`: a quick check that it runs: halfcheetah_2x3 only
    (unless `envs` names MJX envs), batch 2, 2 steps, 1 repeat.
    """
    names = MJX_ENVS if envs is None else tuple(n for n in envs if n in MJX_ENVS)
    if smoke:
        names = names if envs is not None else ("halfcheetah_2x3",)
        batches, repeats, n_steps = (2,), 1, 2
    rows = []
    for name in names:
        for batch in batches:
            rows.append(measure(name, int(batch), n_steps or MJX_STEPS, repeats, solver))
            r = rows[-1]
            print(
                f"{name} solver {r['solver']} batch {batch}: {r['steps_per_s']:,.0f} env steps/s, "
                f"bare mjx {r['bare_mjx_steps_per_s']:,.0f}, overhead {r['overhead_pct']:.1f}%",
                file=sys.stderr,
                flush=True,
            )
    return rows


def run_envs_mjx(args: argparse.Namespace) -> list[dict]:
    """Throughput of the MJX multi-agent MuJoCo envs, and the env wrapper's overhead over bare `mjx.step`.

    For each env and batch size: `jit(lax.scan(vmap(env.step)))` with random actions drawn inside the scan
    (auto-reset, observations, rewards included), against the same scan over `vmap` of the bare physics,
    i.e. `frame_skip` `mjx.step` calls on the same mjx.Model under a random ctrl. Compilation and one
    warm-up call are excluded; each timed call starts from the same reset states and ends with
    `block_until_ready`; env and bare calls alternate (so that load from other processes hits both alike);
    the median of `repeats` calls of each is reported.
    overhead_pct = (bare steps/s / env steps/s - 1) * 100: the extra time per env step the wrapper costs
    (observations, rewards, the per-step reset candidate and the auto-reset select; Reacher4 adds one
    `mjx.kinematics` per step for the reached tip, Humanoid one `mjx.rne_postconstraint` for cfrc_ext).
    --solver picks the MJX solver caps: "default" (each env's default caps), "asset" (the asset's own
    solver, the envs' default before 2026-12-15) or ITERATIONSxLS_ITERATIONS."""
    rows = mjx_rows(
        args.batches, args.repeats, args.smoke, envs=args.envs, n_steps=args.steps, solver=args.solver
    )
    lines = [
        "| env | solver (iterations x ls) | batch | env steps/s | bare mjx.step steps/s | wrapper overhead |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['env']} | {r['solver']} | {r['batch']} | {r['steps_per_s']:,.0f} "
            f"| {r['bare_mjx_steps_per_s']:,.0f} | {r['overhead_pct']:.1f}% |"
        )
    report(args, "\n".join(lines))
    return rows


def check_envs_mjx(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    args.envs = csv(args.envs)
    unknown = [n for n in args.envs if n not in MJX_ENVS]
    if unknown:
        parser.error(f"not MJX envs: {', '.join(unknown)}; choose from {', '.join(MJX_ENVS)}")
    args.batches = ints(args.batches)
    try:
        parse_solver(args.solver)
    except ValueError as err:
        parser.error(str(err))
    if min(args.batches) < 1 or args.repeats < 1 or (args.steps is not None and args.steps < 1):
        parser.error(f"batches, repeats, steps must be >= 1: {args.batches}, {args.repeats}, {args.steps}")


# ---------------------------------------------------------------------------------------------------------
# init: the on-policy init program with either orthogonal init, each measurement in a child process
# ---------------------------------------------------------------------------------------------------------

INITS = ("ours", "flax")
ON_POLICY = ("mappo", "mat")


def init_child(algo: str, env_name: str, init: str, seeds: int, repeats: int) -> None:
    """Time one init program in this process and print one table row."""
    from cpig_jax.algos import mappo, mat

    if init == "flax":  # both modules look the initializer up at module level when a net is built
        mat.orthogonal = mappo.orthogonal = jax.nn.initializers.orthogonal
    trainer = make_trainer(paper_config(env_name, algo=algo), envs.make(env_name))
    hparams = stack_hparams([make_hparams(trainer.config)] * seeds)
    start = time.perf_counter()
    keys = seed_keys(list(range(seeds)))
    compiled = trainer.init_batch.lower(keys, hparams).compile()
    compile_s = time.perf_counter() - start
    jax.block_until_ready(compiled(keys, hparams))
    start = time.perf_counter()
    for i in range(repeats):
        jax.block_until_ready(compiled(seed_keys(list(range(i, i + seeds))), hparams))
    run_ms = (time.perf_counter() - start) / repeats * 1e3
    print(f"| {algo} | {env_name} | {init} | {seeds} | {compile_s:.2f} | {run_ms:.1f} |", flush=True)


def init_measure(algo: str, env_name: str, init: str, args: argparse.Namespace) -> str:
    """One table row, from a child process that is killed (SIGKILL) once it outlives --timeout-s."""
    cmd = [sys.executable, __file__, "init", "--child", algo, env_name, init]
    cmd += ["--seeds", str(args.seeds), "--repeats", str(args.repeats)]
    head = f"| {algo} | {env_name} | {init} | {args.seeds} |"
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout_s)
    except subprocess.TimeoutExpired:
        return f"{head} hung: killed after {args.timeout_s:.0f} s | - |"
    rows = [line for line in proc.stdout.splitlines() if line.startswith("|")]
    if proc.returncode == 0 and rows:
        return rows[-1]
    err = proc.stderr.strip().splitlines()
    return f"{head} failed: {err[-1] if err else proc.returncode} | - |"


def run_init(args: argparse.Namespace) -> list[str]:
    """Compile and run time of the on-policy init program (`trainer.init_batch`) with either orthogonal init.

    MAPPO and MAT initialise their layers orthogonally. flax's initializer runs a batched LAPACK QR per
    layer, which on a 2-core CPU can deadlock XLA's intra-op thread pool (docs/running.md, "Fixed
    problem"); `cpig_jax.nets.mlp.orthogonal`, which they use now, orthonormalises by Gram-Schmidt instead.
    Each
    measurement runs in its own child process with a time limit, so a hung init is reported as such
    instead of stopping the benchmark (this process never starts a jax backend). Settings:
    `paper_config(env, algo)`, all seeds vmapped in one init."""
    if args.child:
        init_child(*args.child, args.seeds, args.repeats)
        return []
    rows = ["| algo | env | init | seeds | compile (s) | ms per init |", "|---|---|---|---:|---:|---:|"]
    for algo in args.algos:
        for env_name in args.envs:
            for init in args.inits:
                rows.append(init_measure(algo, env_name, init, args))
                print(rows[-1], file=sys.stderr, flush=True)
    report(args, "\n".join(rows), devices=False)
    return rows[2:]


def check_init(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    args.algos, args.envs, args.inits = csv(args.algos), csv(args.envs), csv(args.inits)
    if args.child:
        return
    bad = [a for a in args.algos if a not in ON_POLICY] + [i for i in args.inits if i not in INITS]
    if bad or args.seeds < 1 or args.repeats < 1 or args.timeout_s <= 0:
        parser.error(f"allowed: --algos from {ON_POLICY}, --inits from {INITS}, positive numbers; got {bad}")


# ---------------------------------------------------------------------------------------------------------
# train: ms per training iteration (also the timing that `time` builds on)
# ---------------------------------------------------------------------------------------------------------

SMOKE = dict(
    actor_hidden=16,
    actor_layers=2,
    critic_hidden=(16, 16),
    code_dim=4,
    encoder_hidden=8,
    decoder_hidden=(8,),
    cmaven_hidden=(16, 16),
    cmaven_cem_samples=8,
    cmaven_cem_elites=2,
    batch_size=16,
    buffer_size=400,
    eval_episodes=2,
)


@dataclasses.dataclass(frozen=True)
class Timing:
    env: str
    algo: str
    seeds: int
    ms_per_iter: float  # median wall time of one training iteration (all seeds together)
    env_steps_per_s: float  # env steps of all seeds per second
    compile_s: float  # first call of the learning chunk (compilation + one run)
    eval_share: float = float("nan")  # evaluation seconds over the seconds of the chunk that includes it


def available_algos() -> list[str]:
    """Algorithms the registry can build right now."""
    env = envs.make("navigation")
    ok = []
    for algo in registry.names():
        try:
            make_algorithm(Config(algo=algo), env)
        except ValueError:
            continue
        ok.append(algo)
    return ok


def warmed_up(config: Config, n_seeds: int, devices: int = 1):
    """The trainer for `config` and the state of seeds 0..n_seeds-1 after the random warm-up chunks.

    The buffer then holds at least one batch, so the next chunk can learn. `devices` > 1 shards the seeds
    over that many local devices (cpig_jax.core.sharding, as `run.py --devices`).
    """
    env = envs.make(config.env, config.reward, **config.env_kwargs)
    trainer = make_trainer(config, env)
    hparams = stack_hparams([make_hparams(config)] * n_seeds)
    keys = seed_keys(list(range(n_seeds)))
    if devices > 1:
        from cpig_jax.core import sharding

        mesh = sharding.run_mesh(devices)
        trainer = sharding.sharded_trainer(trainer, mesh)
        keys, hparams = sharding.shard_runs((keys, hparams), mesh)
    state = trainer.init_batch(keys, hparams)
    for _ in range(max(config.warmup_chunks, 1)):
        state, _ = trainer.train_chunk_batch(state, False)
    return trainer, state


def time_training(config: Config, n_seeds: int, repeats: int, devices: int = 1) -> Timing:
    """Time one learning chunk of `config.iters_per_chunk` iterations for `n_seeds` vmapped seeds.

    `devices` > 1 shards the seeds over that many local devices (cpig_jax.core.sharding, as `--devices`).
    """
    trainer, state = warmed_up(config, n_seeds, devices)
    start = time.perf_counter()
    state, metrics = trainer.train_chunk_batch(state, True)
    jax.block_until_ready(metrics)
    compile_s = time.perf_counter() - start

    holder = {"state": state}

    def chunk():
        holder["state"], m = trainer.train_chunk_batch(holder["state"], True)
        return m

    evaluate = jax.jit(run_vmap(trainer.evaluate))
    eval_keys = jax.vmap(jax.random.key)(np.arange(n_seeds))
    jax.block_until_ready(evaluate(holder["state"], eval_keys))
    chunk_s = median_seconds(chunk, repeats)
    eval_s = median_seconds(lambda: evaluate(holder["state"], eval_keys), repeats)
    # On-policy iterations hold a whole rollout: report per vector env step, as for off-policy ones.
    vector_steps = config.iters_per_chunk * config.steps_per_iteration // config.n_envs
    iter_s = max(chunk_s - eval_s, 0.0) / vector_steps
    steps = config.n_envs * n_seeds
    return Timing(
        config.env,
        config.algo,
        n_seeds,
        1e3 * iter_s,
        steps / iter_s if iter_s else float("inf"),
        compile_s,
        eval_s / chunk_s if chunk_s else float("nan"),
    )


def parse_set(items: list[str]) -> dict:
    """KEY=VALUE items, coerced to the type of the shared field or algorithm setting KEY declares."""
    out = {}
    for item in items:
        key, _, value = item.partition("=")
        declared = registry.setting(key)
        tp = run_spec.shared_types().get(key, declared.type if declared else None)
        if tp is None:
            raise SystemExit(f"--set {item}: unknown config key {key!r}")
        out[key] = run_spec.coerce(value, tp, key)
    return out


def run_train(args: argparse.Namespace) -> list[Timing]:
    """Milliseconds per training iteration and env steps per second, per algorithm and seed count.

    An iteration is the paper's Table II unit by default: one env step of each of `--n-envs` envs plus
    `--updates-per-step` gradient updates of all agents (defaults 1 and 1), the paper's network sizes, each
    algorithm's batch size (pass `--set batch_size=256` for Table II's). For an on-policy algorithm (MAPPO)
    an iteration is a whole rollout; its time is reported per env step of the rollout (update included).
    Timing: the jitted, seed-vmapped chunk (`Trainer.train_chunk_batch`, learning on, after a warm-up chunk
    that fills the buffer), compiled and run once before timing, `block_until_ready`, median of `--repeats`
    calls; the chunk's evaluation is timed on its own (jit(vmap(evaluate))) and subtracted, so the number is
    the training iteration alone. The evaluation's share of the chunk (its time over the whole chunk's) is
    the real run's when `--iters` x `--n-envs` is the run's `eval_every` (1,000 env steps on MPE, e.g.
    `--iters 100 --n-envs 10`: one evaluation of `eval_episodes` episodes per chunk, as training runs it).
    --out appends the report to the file."""
    algos = available_algos() if args.algos == "all" else csv(args.algos)
    seeds = ints(args.seeds)
    overrides = parse_set(args.set)
    if args.smoke:
        overrides = {**SMOKE, **overrides}
        args.iters, args.repeats, seeds = 5, 1, [1]
    rows = []
    for algo in algos:
        eval_every = args.iters * args.n_envs
        config = paper_config(
            args.env,
            algo=algo,
            n_envs=args.n_envs,
            updates_per_step=args.updates_per_step,
            eval_every=eval_every,
            total_steps=10 * eval_every,
            **run_spec.own_keys(algo, overrides),
        )
        if "warmup_steps" not in overrides:  # fill the buffer past one batch of this algorithm's size
            config = config.replace(warmup_steps=max(eval_every, config.batch_size))
        config = validate(config)
        for n in seeds:
            row = time_training(config, n, args.repeats)
            rows.append(row)
            print(
                f"{row.env:>14} {row.algo:>10} seeds={row.seeds}: {row.ms_per_iter:8.2f} ms/iter "
                f"{row.env_steps_per_s:12,.0f} env steps/s (compile {row.compile_s:.1f}s, "
                f"evaluation {100 * row.eval_share:.1f}% of the chunk)",
                flush=True,
            )
    lines = [
        f"One chunk: {args.iters} iterations of {args.n_envs} env step(s) and {args.updates_per_step} "
        f"update(s) each, then one evaluation.",
        "",
        "| env | algo | seeds | ms / iteration | env steps / s | evaluation share of the chunk "
        "| compile + first chunk (s) |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r.env} | {r.algo} | {r.seeds} | {r.ms_per_iter:.2f} | {r.env_steps_per_s:,.0f} "
            f"| {100 * r.eval_share:.1f}% | {r.compile_s:.1f} |"
        )
    args.append_out = True
    report(args, "\n".join(lines))
    return rows


# ---------------------------------------------------------------------------------------------------------
# time: Table II timings, env overhead, end to end, memory, scaling over devices
# ---------------------------------------------------------------------------------------------------------

PAPER_MS = {  # Table II, RTX A6000: ms per training iteration
    "navigation": {"hatd3": 21, "cpig": 48, "cpig_dm": 316, "cpig_dpm": 166},
    "halfcheetah_2x3": {"hatd3": 12, "cpig": 37, "cpig_dm": 247, "cpig_dpm": 129},
    "humanoid_17x1": {"hatd3": 155, "cpig": 249, "cpig_dm": 2133, "cpig_dpm": 1645},
}


def human_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if n < 1024 or unit == "TB":
            return f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TB"


def iteration_config(env, algo, solver, n_dm, iters, smoke):
    """Section 1's config of `algo` on `env`: batch 256, one env step + one update per iteration."""
    # Section 1 times every algorithm at batch 256 (HATD3's HARL default would be 1000).
    smoke_sizes = run_spec.own_keys(algo, SMOKE) if smoke else {}
    overrides = {"buffer_size": 100_000, "batch_size": 256, **smoke_sizes, "eval_episodes": 1}
    env_options = parse_solver(solver)
    if env not in MPE:
        # The subtracted evaluation runs whole episodes: 200-step episodes keep it short (20 in the smoke
        # test, whose buffer holds 400 steps). The per-iteration cost does not depend on the episode length
        # (auto-reset runs every step).
        env_options = (("episode_length", 20 if smoke else 200), *env_options)
    if env_options:
        overrides["env_options"] = tuple(sorted(env_options))
    if n_dm is not None:
        overrides["diffusion_steps"] = n_dm
    loop = dict(
        n_envs=1, updates_per_step=1, eval_every=iters, warmup_steps=max(iters, overrides["batch_size"])
    )
    if registry.get(algo).on_policy:
        # On-policy (MAPPO, MAT): the algorithm's own envs, rollout and minibatches (its paper settings), a
        # chunk of whole rollouts covering at least `iters` vector env steps; `time_training` reports ms per
        # vector env step, the rollout's update amortised over the rollout's steps.
        paper = paper_config(env, algo=algo)
        loop = dict(eval_every=math.ceil(iters / paper.rollout_length) * paper.steps_per_iteration)
    return validate(paper_config(env, algo=algo, **loop, total_steps=10 * loop["eval_every"], **overrides))


def iteration_rows(env_names, algos, seeds, iters, repeats, smoke, solvers=("default",), dm_steps=(10,)):
    rows = []
    variants = [
        (env, algo, solver, n_dm)
        for env in env_names
        for solver in (("default",) if env in MPE else solvers)
        for algo in algos
        for n_dm in (dm_steps if algo == "cpig_dm" else (None,))
    ]
    for env, algo, solver, n_dm in variants:
        config = iteration_config(env, algo, solver, n_dm, iters, smoke)
        for n in seeds if algo == "cpig" else seeds[:1]:
            t = time_training(config, n, repeats)
            paper = PAPER_MS.get(env, {}).get(algo)
            rows.append(
                {
                    "section": "iteration",
                    "env": env,
                    "algo": algo if n_dm is None else f"{algo} (N={n_dm})",
                    "solver": "-" if env in MPE else solver,
                    "seeds": n,
                    "ms": t.ms_per_iter,
                    "paper_ms": paper,
                    "speedup": paper / t.ms_per_iter if paper else None,
                }
            )
            print(
                f"[iter] {env} {algo} solver={solver} dm={n_dm} seeds={n}: {t.ms_per_iter:.3f} ms "
                f"(paper {paper}; compile + first chunk {t.compile_s:.0f} s)",
                flush=True,
            )
            gc.collect()
    return rows


def scaling_rows(env, seed_counts, device_counts, iters, repeats, smoke, solver="default"):
    """Section 5: CPIG seed-iterations/s with the seeds sharded over 1, 2, 4, ... devices."""
    rows = []
    config = iteration_config(env, "cpig", solver, None, iters, smoke)
    for n_dev in device_counts:
        for n in seed_counts:
            if n % n_dev:
                print(f"[scale] skip {n} seeds on {n_dev} devices (not divisible)", flush=True)
                continue
            t = time_training(config, n, repeats, devices=n_dev)
            rate = n / (t.ms_per_iter / 1e3)
            rows.append(
                {
                    "section": "scale",
                    "env": env,
                    "devices": n_dev,
                    "seeds": n,
                    "ms": t.ms_per_iter,
                    "rate": rate,
                }
            )
            print(
                f"[scale] {env} devices={n_dev} seeds={n}: {t.ms_per_iter:.3f} ms, {rate:,.0f} seed-it/s",
                flush=True,
            )
            gc.collect()
    return rows


def env_rows(smoke, batches=(4096,)):
    rows = mjx_rows(
        batches=(2,) if smoke else tuple(batches),
        repeats=1 if smoke else 3,
        smoke=smoke,
        envs=["halfcheetah_2x3"],
    )
    return [{"section": "env", **r} for r in rows]


def e2e_rows(n_seeds, chunks, smoke, solver="default"):
    solver_options = parse_solver(solver)
    overrides = {"total_steps": 1_000_000}
    if solver_options:
        overrides["env_options"] = solver_options
    if smoke:
        overrides = dict(
            run_spec.own_keys("cpig", SMOKE),
            eval_every=20,
            total_steps=40,
            warmup_steps=20,
            n_envs=2,
            updates_per_step=2,
            buffer_size=4000,
            env_options=tuple(sorted((("episode_length", 20), *solver_options))),
        )
    config = validate(paper_config("halfcheetah_6x1", **overrides))
    trainer, state = warmed_up(config, n_seeds)
    state, m = trainer.train_chunk_batch(state, True)  # compile the learning chunk
    jax.block_until_ready(m)
    start = time.perf_counter()
    for _ in range(chunks):
        state, m = trainer.train_chunk_batch(state, True)
    jax.block_until_ready(m)
    per_chunk = (time.perf_counter() - start) / chunks
    projected = per_chunk * config.n_chunks
    print(
        f"[e2e] {per_chunk:.2f} s per {config.eval_every}-step chunk -> {projected / 60:.1f} min for "
        f"{config.total_steps} steps x {n_seeds} seeds",
        flush=True,
    )
    return [
        {
            "section": "e2e",
            "env": config.env,
            "seeds": n_seeds,
            "solver": solver,
            "chunk_s": per_chunk,
            "projected_min": projected / 60,
            "chunks_timed": chunks,
        }
    ]


def memory_rows(n_seeds, transitions, smoke):
    rows = []
    for env_name in ("halfcheetah_6x1", "humanoid_17x1"):
        over = {
            **(run_spec.own_keys("cpig", SMOKE) if smoke else {}),
            "buffer_size": 2000 if smoke else transitions,
        }
        if smoke:
            over.update(n_envs=1, updates_per_step=1)
        config = validate(paper_config(env_name, **over))
        env = envs.make(env_name)
        trainer = make_trainer(config, env)
        computed = trainer.buffer_bytes_per_seed * n_seeds
        dev = jax.devices()[0]
        if dev.memory_stats() is not None:  # a device that reports no memory (CPU) has no peak to measure
            state = trainer.init_batch(
                seed_keys(list(range(n_seeds))), stack_hparams([make_hparams(config)] * n_seeds)
            )
            jax.block_until_ready(state)
            del state
            gc.collect()
        stats = dev.memory_stats() or {}
        peak = stats.get("peak_bytes_in_use")
        limit = stats.get("bytes_limit")
        print(
            f"[mem] {env_name}: buffer {human_bytes(computed)} for {n_seeds} seeds; device peak "
            f"{human_bytes(peak) if peak else 'n/a'} of {human_bytes(limit) if limit else 'n/a'}",
            flush=True,
        )
        rows.append(
            {
                "section": "memory",
                "env": env_name,
                "seeds": n_seeds,
                "buffer_bytes": computed,
                "peak_bytes": peak,
                "limit_bytes": limit,
            }
        )
    return rows


def time_tables(rows) -> str:
    out = []
    it = [r for r in rows if r["section"] == "iteration"]
    if it:
        out += [
            "| env | algo | MJX solver | seeds | ms / iteration | paper (A6000) ms | speed-up |",
            "|---|---|---|---:|---:|---:|---:|",
        ]
        for r in it:
            paper = f"{r['paper_ms']}" if r["paper_ms"] else "-"
            speed = f"{r['speedup']:.1f}x" if r["speedup"] else "-"
            name = f"| {r['env']} | {r['algo']} | {r['solver']} | {r['seeds']} |"
            out.append(f"{name} {r['ms']:.3f} | {paper} | {speed} |")
        out.append("")
    scale = [r for r in rows if r["section"] == "scale"]
    if scale:
        out += [
            "| env | devices | seeds | ms / iteration | seed-iterations / s |",
            "|---|---:|---:|---:|---:|",
        ]
        out += [
            f"| {r['env']} | {r['devices']} | {r['seeds']} | {r['ms']:.3f} | {r['rate']:,.0f} |"
            for r in scale
        ]
        out.append("")
    for r in rows:
        if r["section"] == "env":
            out.append(
                f"- env {r['env']} batch {r['batch']}: {r['steps_per_s']:,.0f} env steps/s, bare mjx.step "
                f"{r['bare_mjx_steps_per_s']:,.0f}, overhead {r['overhead_pct']:.1f}%"
            )
        if r["section"] == "e2e":
            out.append(
                f"- end to end {r['env']} x {r['seeds']} seeds, MJX solver {r['solver']}: "
                f"{r['chunk_s']:.2f} s per 10k-step chunk "
                f"(median of {r['chunks_timed']}), projected {r['projected_min']:.1f} min for 1M steps"
            )
        if r["section"] == "memory":
            peak = human_bytes(r["peak_bytes"]) if r["peak_bytes"] else "n/a"
            out.append(
                f"- memory {r['env']} x {r['seeds']} seeds: replay buffer {human_bytes(r['buffer_bytes'])}, "
                f"device peak after init {peak}"
            )
    return "\n".join(out)


def run_time(args: argparse.Namespace) -> list[dict]:
    """In one program: the paper's Table II timings, seed scaling, env overhead, end to end, memory.

    Sections (each prints its rows as it goes; one markdown report is printed last and written to --out):
    1. ms per training iteration (one env step + one update of all agents, batch 256, the paper's network
       sizes, 1 seed) for HATD3 / CPIG / CPIG-DM / CPIG-DPM / MAT on navigation, halfcheetah_2x3,
       humanoid_17x1, next to the paper's RTX A6000 numbers (on-policy MAPPO / MAT: their own envs and
       rollouts, ms per vector env step with the rollout's update amortised); CPIG with 5 vmapped seeds as
       well (targets: <= 1/20 of the paper, 5 seeds <= 1.5x one seed, CPIG >= 6.6x faster than CPIG-DM,
       CPIG within 2x of HATD3).
    2. MJX env throughput at batch 4096 against bare `mjx.step` with the same frame skip (target: < 15%
       overhead).
    3. End to end: halfcheetah_6x1, 5 seeds, default loop (10 envs x 10 updates per iteration = one update
       per env step, Algorithm 1), eval every 10k steps x 40 episodes: one full 10k-step chunk is timed and
       the 1M-step wall clock is projected from it (x100) unless --e2e-chunks asks for more chunks to be
       run for real.
    4. Memory: replay-buffer bytes (computed) and the device's peak bytes in use after allocating the full
       5 seeds x 1M transitions for halfcheetah_6x1 and humanoid_17x1.
    5. Scaling over devices: seed-iterations/s of CPIG for each device count in --scale-devices
       (default 1, 2, 4, ... up to the local device count) and each seed count in --scale-seeds, the seeds
       sharded over the devices (cpig_jax.core.sharding, as `run.py --devices N`).

    MuJoCo rows can be repeated per MJX solver setting (--solvers default,asset,4x4:
    ITERATIONSxLS_ITERATIONS, the envs' solver_iterations / ls_iterations options; "default" keeps each
    env's default caps, "asset" the asset's own solver, the envs' default before 2026-12-15), CPIG-DM rows
    per denoising step count (--dm-steps 10,20). Timing as the `train` subcommand's."""
    rows = []
    if "1" in args.sections:
        rows += iteration_rows(
            args.envs,
            args.algos,
            args.seeds,
            args.iters,
            args.repeats,
            args.smoke,
            args.solvers,
            args.dm_steps,
        )
    if "2" in args.sections:
        rows += env_rows(args.smoke, ints(args.env_batches))
    if "3" in args.sections:
        rows += e2e_rows(2 if args.smoke else args.e2e_seeds, args.e2e_chunks, args.smoke, args.e2e_solver)
    if "4" in args.sections:
        rows += memory_rows(2 if args.smoke else 5, args.mem_transitions, args.smoke)
    if "5" in args.sections:
        rows += scaling_rows(
            args.scale_env, args.scale_seeds, args.scale_devices, args.iters, args.repeats, args.smoke,
            args.e2e_solver,
        )  # fmt: skip
    report(args, time_tables(rows))
    return rows


def check_time(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    args.sections = set(csv(args.sections))
    args.seeds = ints(args.seeds)
    args.envs, args.algos, args.solvers = csv(args.envs), csv(args.algos), csv(args.solvers)
    for solver in [*args.solvers, args.e2e_solver]:
        try:
            parse_solver(solver)  # bad settings fail before anything is compiled
        except ValueError as err:
            parser.error(str(err))
    args.dm_steps = ints(args.dm_steps)
    n_local = jax.local_device_count()
    if args.scale_devices:
        devices = ints(args.scale_devices)
        if max(devices) > n_local:
            parser.error(f"--scale-devices {args.scale_devices}: only {n_local} local device(s)")
        args.scale_devices = devices
    else:
        args.scale_devices = [1 << k for k in range(n_local.bit_length()) if 1 << k <= n_local]
    args.scale_seeds = ints(args.scale_seeds)
    if args.smoke:
        args.envs, args.seeds, args.iters, args.repeats = args.envs[:1], [1], 5, 1
        args.scale_seeds = [4]


# ---------------------------------------------------------------------------------------------------------
# census-update, census-chunk: ops in compiled HLO, a device-free proxy of kernel launches
# ---------------------------------------------------------------------------------------------------------

# An instruction's line: `%name = TYPE op(operands), attributes`. TYPE may be a tuple whose long forms carry
# `/*index=5*/` comments, so the op is found by its `op(` after the `=` (lazily), not by excluding `=`.
PATTERNS = {
    name: rf"^\s*(?:ROOT )?%[^\s=]+ = .*?\b{op}\("
    for name, op in (
        ("fusion", "fusion"),
        ("dot", "(?:dot|convolution)"),
        ("custom-call", "custom-call"),
        ("while", "while"),
        ("gather", "gather"),
    )
}


def count_ops(hlo_text: str) -> dict[str, int]:
    """Op counts of a compiled HLO module's text: fusions, matmuls, custom calls and loops where they launch,
    i.e. outside fused computations (a fusion's body runs inside its one launch, so a matmul the CPU fuses
    with its bias and activation is the fusion's launch, not a second one); gathers anywhere, fused or not;
    every instruction for `instructions`."""
    comps, _ = hlo_computations(hlo_text)
    bodies = fused_bodies(comps)
    text = "\n".join(ln for name, lines in comps.items() if name not in bodies for ln in lines)
    counts = {name: len(re.findall(pattern, text, re.MULTILINE)) for name, pattern in PATTERNS.items()}
    counts["gather"] = len(re.findall(PATTERNS["gather"], hlo_text, re.MULTILINE))
    counts["instructions"] = sum(1 for ln in hlo_text.splitlines() if " = " in ln)
    return counts


def fused_bodies(comps: dict[str, list[str]]) -> set[str]:
    """The computations that fusions call (`calls=` of a `fusion(` line): code that runs inside a launch."""
    return {c for lines in comps.values() for ln in lines if " fusion(" in ln for c in _CALLS.findall(ln)}


def update_config(env_name: str, algo_name: str, overrides: dict | None = None) -> Config:
    """`time`'s section-1 config with `overrides` (config fields or algorithm settings, e.g.
    {"critic_layer_norm": True}) on top; an override that is not a key of `algo_name` is left out."""
    config = iteration_config(env_name, algo_name, "default", None, 100, False)
    if overrides:
        config = validate(config.replace(**run_spec.own_keys(algo_name, overrides)))
    return config


def update_inputs(env_name: str, algo_name: str, overrides: dict | None = None):
    """(algo, learner, batch, hparams) of ONE seed's update at `update_config`'s config, the last three as
    shapes (`jax.eval_shape`)."""
    from cpig_jax.core.buffer import make_replay_buffer
    from cpig_jax.core.trainer import latent_shapes

    config = update_config(env_name, algo_name, overrides)
    env = envs.make(config.env, config.reward, **config.env_kwargs)
    algo = make_algorithm(config, env)
    latent = latent_shapes(algo, env, config)  # the episode latent CMAVEN / CMAE store with each step
    buffer = make_replay_buffer(
        env, config.buffer_size, config.n_envs, config.history_len, config.n_step, latent
    )
    hp = make_hparams(config)
    batch = jax.eval_shape(
        lambda: buffer.sample(buffer.init(), jax.random.key(0), config.batch_size, hp.gamma)
    )
    learner = jax.eval_shape(lambda: algo.init(jax.random.key(0), hp))
    return algo, learner, batch, jax.eval_shape(lambda: hp)


def compiled_update(env_name: str, algo_name: str, n_seeds: int = 1, overrides: dict | None = None):
    """The compiled `jax.jit(run_vmap(algo.update))` over `n_seeds` at `update_config`'s config."""
    algo, learner, batch, hp = update_inputs(env_name, algo_name, overrides)
    keys = jax.eval_shape(lambda: jax.random.split(jax.random.key(0), n_seeds))
    stack = lambda tree: jax.tree.map(lambda x: jax.ShapeDtypeStruct((n_seeds, *x.shape), x.dtype), tree)
    lowered = jax.jit(run_vmap(algo.update)).lower(stack(learner), stack(batch), keys, stack(hp))
    return lowered.compile()


def network_of(name_stack: str) -> tuple[str, str]:
    """(network, pass) of an op from its name stack, e.g. `transpose(jvp(vmap(ConsistencyNet)))/MLP_0/
    Dense_1` -> ("ConsistencyNet", "backward"): the outermost flax module, with the transformations around
    it stripped; "backward" where it is inside a `transpose` (the gradient's matmuls), else "forward"."""
    top = name_stack.split("/")[0]
    module = re.sub(r"^(?:\w+\()*|\)*$", "", top)
    return module or "-", "backward" if "transpose(" in name_stack else "forward"


def caller_of(traceback, package: str, entry: str) -> str:
    """The function that the outermost frame of `package` named `entry` (an algorithm's `update`) called on
    the way to an op: the learner step it belongs to (`update_actors`, `update_critics`, ...). JAX keeps
    only the innermost few dozen frames of an op's traceback; where they stop short of `entry`, the
    outermost frame of `package` that is kept; "-" when none is."""
    names = [f.function_name for f in traceback.frames if f"/{package}/" in f.file_name]
    outer = max((i for i, name in enumerate(names) if name.rsplit(".", 1)[-1] == entry), default=None)
    if outer is None:
        return names[-1] if names else "-"
    return names[outer - 1] if outer > 0 else names[0]


def dot_flops(
    closed_jaxpr, package: str = "cpig_jax/algos", entry: str = "update"
) -> dict[tuple[str, str, str], float]:
    """Matmul FLOPs of a jaxpr (2 x output elements x contracted size per `dot_general`; a scan's body
    counts `length` times) by (learner step, network, pass): where the work of an update is, which XLA's
    cost model gives only as one total. A `while` loop's trip count is not in the jaxpr, so its body counts
    once and its rows' step gets a " (per loop trip)" suffix (HATD3's sequential agent update runs its
    body once per agent)."""
    from jax.extend import core as jex_core

    flops: dict[tuple[str, str, str], float] = {}

    def walk(jaxpr, times: int, suffix: str) -> None:
        for eqn in jaxpr.eqns:
            if eqn.primitive.name == "dot_general":
                (lhs_contract, _), _ = eqn.params["dimension_numbers"]
                lhs = eqn.invars[0].aval.shape
                n = 2 * math.prod(eqn.outvars[0].aval.shape) * math.prod(lhs[d] for d in lhs_contract)
                step = caller_of(eqn.source_info.traceback, package, entry) + suffix
                where = (step, *network_of(str(eqn.source_info.name_stack)))
                flops[where] = flops.get(where, 0.0) + n * times
            name = eqn.primitive.name
            inner = times * (eqn.params["length"] if name == "scan" else 1)
            for sub in jex_core.jaxprs_in_params(eqn.params):
                walk(sub, inner, " (per loop trip)" if name == "while" else suffix)

    walk(closed_jaxpr.jaxpr, 1, "")
    return flops


def flops_table(env_name: str, algo_name: str, overrides: dict | None = None) -> str:
    """`dot_flops` of one seed's update as a markdown table, largest first, with each row's share."""
    algo, learner, batch, hp = update_inputs(env_name, algo_name, overrides)
    key = jax.eval_shape(lambda: jax.random.key(0))
    flops = dot_flops(jax.make_jaxpr(algo.update)(learner, batch, key, hp))
    total = sum(flops.values())
    lines = [
        f"{env_name} {algo_name}: {total / 1e9:.3f} GFLOP of matmuls per seed and update",
        "",
        "| learner step | network | pass | MFLOP | share |",
        "|---|---|---|---:|---:|",
    ]
    for (step, net, pass_), n in sorted(flops.items(), key=lambda kv: -kv[1]):
        lines.append(f"| {step} | {net} | {pass_} | {n / 1e6:.1f} | {n / total:.1%} |")
    return "\n".join(lines)


# What each launch of a compiled program moves: its operands' and its result's bytes, from the shapes in the
# HLO text (an instruction's line `%name = TYPE op(%a, %b), ...`; TYPE may be a tuple).
_DTYPE_BYTES = {"pred": 1, "s8": 1, "u8": 1, "f16": 2, "bf16": 2, "s16": 2, "u16": 2, "f32": 4, "s32": 4,
                "u32": 4, "f64": 8, "s64": 8, "u64": 8}  # fmt: skip
_ARRAY_TYPE = re.compile(r"\b(" + "|".join(_DTYPE_BYTES) + r")\[([0-9,]*)\]")
_DEF = re.compile(r"^\s*(?:ROOT )?(%[^\s=]+) = (.*?) ([a-z][\w-]*)\((.*)$")
_LAUNCH = ("fusion", "dot", "convolution", "copy", "transpose", "custom-call")
TRAFFIC_KINDS = (
    "matmuls",
    "elementwise in the networks, forward",
    "elementwise in the networks' gradients",
    "outside the networks (optimiser, EMA and target averages, losses)",
    "random draws",
    "unnamed",
)
_RANDOM = re.compile(r"threefry|_normal|_randint|_bernoulli|_uniform|random_")
_CALLS = re.compile(r"calls=(%[^\s,]+)")
_GATHERING = re.compile(r"\b(reduce|reduce-window|gather|scatter|dot|convolution|sort)\(")
_MODULE = re.compile(r"(?:^|[(/])[A-Z]\w*(?:_\d+)?(?=[/)]|$)")  # a flax module in a name stack


def type_bytes(hlo_type: str) -> int:
    """Bytes of an HLO type: an array `f32[3,256]{1,0}` or a tuple of them."""
    return sum(_DTYPE_BYTES[dt] * math.prod(int(d) for d in dims.split(",") if d)
               for dt, dims in _ARRAY_TYPE.findall(hlo_type))  # fmt: skip


def type_elements(hlo_type: str) -> int:
    """Elements of an HLO type, summed over a tuple's arrays."""
    return sum(math.prod(int(d) for d in dims.split(",") if d) for _, dims in _ARRAY_TYPE.findall(hlo_type))


def itemsize(hlo_type: str) -> int:
    """Bytes per element of an array type (its first array's, for a tuple); 0 when it has none."""
    found = _ARRAY_TYPE.search(hlo_type)
    return _DTYPE_BYTES[found.group(1)] if found else 0


def traffic_kind(op: str, op_name: str, callee: list[str]) -> str:
    """Which TRAFFIC_KINDS a launch belongs to, from its opcode, its metadata's op_name (JAX's name stack:
    the transformations and flax modules around the op) and the lines of the computation it calls."""
    if op in ("dot", "convolution") or any(re.search(r"\b(dot|convolution)\(", ln) for ln in callee):
        return TRAFFIC_KINDS[0]
    if not op_name:
        return TRAFFIC_KINDS[5]
    if _RANDOM.search(op_name):
        return TRAFFIC_KINDS[4]
    if _MODULE.search(op_name):
        return TRAFFIC_KINDS[2] if "transpose(" in op_name else TRAFFIC_KINDS[1]
    return TRAFFIC_KINDS[3]


def operand_names(args: str) -> list[str]:
    """The `%name` operands of an instruction, from the text after its opcode's `(` (attributes left out)."""
    return re.findall(r"%[\w.-]+", args.split("), ")[0])


def sliced_reads(callee: list[str]) -> dict[int, int]:
    """Of a fused computation's parameters that it only slices (every use a `slice` or `dynamic-slice`),
    parameter index -> the bytes of those slices: what the fusion reads of such an operand (a network's
    layer reading its weights out of a flat parameter vector)."""
    params, uses = {}, {}
    for line in callee:
        m = _DEF.match(line)
        if not m:
            continue
        if m.group(3) == "parameter":
            params[m.group(1)] = int(m.group(4).split(")")[0])
        for operand in operand_names(m.group(4)):
            uses.setdefault(operand, []).append((m.group(3), type_bytes(m.group(2))))
    return {
        index: sum(b for _, b in uses[name])
        for name, index in params.items()
        if uses.get(name) and all(op in ("slice", "dynamic-slice") for op, _ in uses[name])
    }


def traffic(hlo_text: str) -> dict[str, tuple[int, int]]:
    """Bytes moved (operands + result, from their types) and launches per TRAFFIC_KINDS of a compiled
    module: every fusion, matmul, copy, transpose and custom call outside fused computations, each counted
    once however often a loop runs it: what each launch writes and reads, where a fusion reads of an operand
    it only slices just the slices (`sliced_reads`), an elementwise loop fusion (no reduction, gather or
    matmul inside) at most one element of each operand per element it writes (a fusion writing one
    parameter leaf from a flat vector reads that leaf's slice), and any other launch its operands whole.
    XLA's `cost_analysis` "bytes accessed" is its own count of the same program (it can differ: it knows
    what each fused op reads; this counts per launch)."""
    comps, _ = hlo_computations(hlo_text)
    types = {}
    for lines in comps.values():
        for line in lines:
            m = _DEF.match(line)
            if m:
                types[m.group(1)] = m.group(2)
    fused = fused_bodies(comps)
    out = {kind: (0, 0) for kind in TRAFFIC_KINDS}
    for name, lines in comps.items():
        if name in fused:
            continue  # a fusion's body: its call site is what launches
        for line in lines:
            m = _DEF.match(line)
            if not m or m.group(3) not in _LAUNCH:
                continue
            operands = [types.get(a, "") for a in operand_names(m.group(4))]
            callee = comps.get(next(iter(_CALLS.findall(line)), ""), [])
            sliced = sliced_reads(callee)
            reads = [sliced.get(i, type_bytes(t)) for i, t in enumerate(operands)]
            if "kind=kLoop" in line and not any(_GATHERING.search(ln) for ln in callee):
                # an elementwise loop reads at most one element of an operand per element it writes (of a
                # slice, only the slice), in the operand's dtype
                limit = type_elements(m.group(2))
                reads = [min(b, limit * itemsize(t)) for b, t in zip(reads, operands, strict=True)]
            moved = type_bytes(m.group(2)) + sum(reads)
            op_name = re.search(r'op_name="([^"]*)"', line)
            kind = traffic_kind(m.group(3), op_name.group(1) if op_name else "", callee)
            moved_sum, launches = out[kind]
            out[kind] = (moved_sum + moved, launches + 1)
    return out


def traffic_table(hlo_text: str, label: str) -> str:
    """`traffic` as a markdown table with each kind's share."""
    rows = traffic(hlo_text)
    total = sum(b for b, _ in rows.values()) or 1
    lines = [
        f"{label}: {total / 2**20:.1f} MB moved by the update's launches (operands + results)",
        "",
        "| kind | MB | share | launches |",
        "|---|---:|---:|---:|",
    ]
    for kind, (moved, n) in sorted(rows.items(), key=lambda kv: -kv[1][0]):
        lines.append(f"| {kind} | {moved / 2**20:.1f} | {moved / total:.1%} | {n} |")
    return "\n".join(lines)


def cost_columns(compiled) -> dict[str, float]:
    """XLA's own cost model of a compiled program (`cost_analysis()`): GFLOP and MB of memory traffic.
    With several seeds vmapped the GPU iteration is busy running kernels, not waiting on launches (the
    profile in BENCHMARKS.md), so arithmetic and bytes matter beside the kernel count."""
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list | tuple) else cost
    return {
        "GFLOP": round(float(cost.get("flops", 0.0)) / 1e9, 2),
        "MB accessed": round(float(cost.get("bytes accessed", 0.0)) / 2**20, 1),
    }


THREEFRY_LOWERINGS = ("gpu", "cpu")


@contextlib.contextmanager
def threefry_lowering(which: str):
    """Within the block, lower `jax.random`'s threefry hash on this backend as the GPU does (`gpu`, the
    censuses' default) or as JAX's CPU backend does (`cpu`); the CPU rule is back afterwards.

    JAX lowers threefry2x32 for CPU as a rolled `while` loop over its five rounds (to compile faster), but
    for CUDA and ROCm as the unrolled rounds, which XLA fuses with their neighbours. Counted on the CPU
    lowering, every random draw and key split of an update is a loop with three body fusions, a condition
    and its set-up fusions, kernels no GPU launches (a CPIG update: 437 fusions on the CPU lowering, 318 on
    the GPU's). The censuses stand in for the GPU's kernel count, so they lower threefry as the GPU does;
    the random numbers are the same. JAX has no public switch for this: the registration uses JAX's
    internal lowering rules, and a JAX without them is refused by name."""
    if which == "cpu":
        yield
        return
    try:
        from jax._src.interpreters import mlir
        from jax._src.random import threefry2x32 as threefry

        gpu_rule, cpu_rule = threefry._threefry2x32_lowering_rule, threefry._threefry2x32_cpu_lowering_rule
    except (ImportError, AttributeError) as err:  # moved in this JAX version
        raise SystemExit(f"--threefry-lowering gpu: this JAX lacks threefry's lowering rules: {err}") from err
    mlir.register_lowering(threefry.threefry2x32_p, gpu_rule, platform="cpu")
    try:
        yield
    finally:
        mlir.register_lowering(threefry.threefry2x32_p, cpu_rule, platform="cpu")


def off_policy_only(command: str, algos: list[str]) -> None:
    """Refuse on-policy algorithms before anything compiles: the censuses count one replay-batch update."""
    on_policy = [a for a in algos if registry.get(a).on_policy]
    if on_policy:
        allowed = ", ".join(n for n in registry.names() if not registry.get(n).on_policy)
        raise SystemExit(
            f"{command}: --algos {','.join(on_policy)}: on-policy (no replay-batch update to count); "
            f"allowed: {allowed}"
        )


def run_census_update(args: argparse.Namespace) -> list[dict]:
    """Launch-count proxy of one learner update: ops in the compiled HLO of `jax.jit(algo.update)`.

    With one seed the GPU update is bound by kernel count and launch latency, so the number of fusions,
    matmuls (dot / cuBLAS custom calls) and loops XLA leaves in one update's compiled program is a
    device-free proxy for its cost: fewer kernels, fewer launches. With five seeds vmapped the card is busy
    running kernels for the whole iteration (GPU profile, BENCHMARKS.md), so XLA's cost model of the same
    program (GFLOP, MB accessed: `cost_columns`) is the second proxy. Built with the paper's sizes (batch
    256, `time`'s section-1 config) on whatever backend JAX has, CPU included."""
    off_policy_only("census-update", args.algos)
    overrides = parse_set(args.set)
    rows, lines, traffic_tables = [], [], []
    for env_name in args.envs:
        for algo_name in args.algos:
            with threefry_lowering(args.threefry_lowering):
                compiled = compiled_update(env_name, algo_name, args.seeds, overrides)
            hlo_text = compiled.as_text()
            counts = {
                **count_ops(hlo_text),
                "critical path": critical_path(hlo_text),
                **cost_columns(compiled),
            }
            rows.append({"env": env_name, "algo": algo_name, "seeds": args.seeds, **counts})
            if args.traffic:
                traffic_tables.append(traffic_table(hlo_text, f"{env_name} {algo_name}"))
            print(f"[census] {env_name} {algo_name}: {counts}", file=sys.stderr, flush=True)
            if not lines:
                lines = ["| env | algo | seeds | " + " | ".join(counts) + " |"]
                lines.append("|---|---|---:|" + "---:|" * len(counts))
            values = " | ".join(str(v) for v in counts.values())
            lines.append(f"| {env_name} | {algo_name} | {args.seeds} | {values} |")
    backend = f"backend: {jax.default_backend()}, threefry lowered as on {args.threefry_lowering}"
    body = backend + "\n\n" + "\n".join(lines)
    if args.flops:
        tables = [flops_table(e, a, overrides) for e in args.envs for a in args.algos]
        body += "\n\n" + "\n\n".join(tables)
    if traffic_tables:
        body += "\n\n" + "\n\n".join(traffic_tables)
    report(args, body)
    return rows


# What a loop body launches: its own top-level instructions (fused computations are separate computations,
# so a copy or transpose counted here is one XLA left unfused in this backend's program; whether another
# backend keeps it needs that backend's compiled text).
LOOP_OPS = ("fusion", "dot", "copy", "transpose", "custom-call")
_LOOP_OP = re.compile(
    r"^\s*(?:ROOT )?%[^\s=]+ = .*?"
    r"\b(fusion|dot|convolution|copy|transpose|custom-call|while|call|conditional)\("
)


def hlo_computations(hlo_text: str) -> tuple[dict[str, list[str]], str]:
    """(computation name `%name` -> its instruction lines, the entry computation's name) of a compiled
    module's text."""
    comps: dict[str, list[str]] = {}
    entry, lines = "", None
    for line in hlo_text.splitlines():
        if line and not line[0].isspace() and line.rstrip().endswith("{"):
            words = line.split()
            name = words[1] if words[0] == "ENTRY" else words[0]
            entry = name if words[0] == "ENTRY" else entry
            lines = comps.setdefault(name, [])
        elif lines is not None and line.startswith("  "):
            lines.append(line)
    return comps, entry


def callee(line: str, attr: str) -> str:
    """The computation an instruction's line names in `attr=` (a while's `body` or `condition`, a call's
    `to_apply`)."""
    return re.search(rf"\b{attr}=(%[^\s,]+)", line).group(1)


def branches(line: str) -> list[str]:
    """A conditional's branch computations (`branch_computations={...}`, or its true and false ones)."""
    found = re.search(r"branch_computations=\{([^}]*)\}", line)
    if found:
        return [name.strip() for name in found.group(1).split(", ")]
    return re.findall(r"(?:true|false)_computation=(%[^\s,]+)", line)


def known_trips(line: str) -> int | None:
    """A while loop's trip count where XLA knows it (`known_trip_count` in its backend config)."""
    found = re.search(r'known_trip_count"?[:=]\{"n":"(\d+)"', line)
    return int(found.group(1)) if found else None


def critical_path(hlo_text: str) -> int:
    """The longest chain of dependent launches (`_LAUNCH` ops: fusions, matmuls, unfused copies and
    transposes, custom calls) through a compiled module's entry computation, each instruction after the
    deepest of its operands. A `while` adds its condition's and its body's chains once per trip where XLA
    knows its trip count (`known_trip_count`: HATD3's loop over the agents, a scan), once where it does not;
    a `conditional` adds its deepest branch's, a `call` its callee's; every other op (parameters, tuples,
    bitcasts, constants) adds none.

    Under XLA's concurrent graph schedule (cpig_jax/__init__.py) the card may run independent kernels at
    once, so an update of many small kernels takes about this many launch latencies rather than one per
    kernel: the census's proxy for that schedule, beside the kernel count."""
    comps, entry = hlo_computations(hlo_text)
    memo: dict[str, int] = {}

    def chain(comp: str) -> int:
        if comp in memo:
            return memo[comp]
        memo[comp] = 0  # a computation that calls itself (none in XLA's output) counts once
        depth: dict[str, int] = {}
        for line in comps.get(comp, []):
            m = _DEF.match(line)
            if not m:
                continue
            op = m.group(3)
            own = 1 if op in _LAUNCH else 0
            if op == "while":
                own = (chain(callee(line, "condition")) + chain(callee(line, "body"))) * (
                    known_trips(line) or 1
                )
            elif op == "conditional":
                own = max((chain(c) for c in branches(line)), default=0)
            elif op == "call":
                own = chain(callee(line, "to_apply"))
            depth[m.group(1)] = own + max((depth.get(a, 0) for a in operand_names(m.group(4))), default=0)
        memo[comp] = max(depth.values(), default=0)
        return memo[comp]

    return chain(entry)


def loop_census(hlo_text: str) -> list[dict]:
    """Per `while` loop of a compiled program, nested loops below their parent ("1", "1.1", ...): its trip
    count (XLA's `known_trip_count`, None if not known) and the LOOP_OPS its body launches per trip, the
    nested loops' bodies left out. The entry computation comes first as loop "-" (once per call). A `call`
    (the CPU backend wraps some loops in one) counts as its callee's code in place; a `conditional` counts
    every branch, an upper bound of one pass."""
    comps, entry = hlo_computations(hlo_text)
    rows: list[dict] = []

    def scan(comp: str, counts: dict[str, int], children: list) -> None:
        for line in comps[comp]:
            m = _LOOP_OP.match(line)
            if not m:
                continue
            op = "dot" if m.group(1) == "convolution" else m.group(1)
            if op == "while":
                children.append((callee(line, "body"), known_trips(line)))
            elif op == "call":
                scan(callee(line, "to_apply"), counts, children)
            elif op == "conditional":
                for name in branches(line):
                    scan(name, counts, children)
            else:
                counts[op] += 1

    def visit(comp: str, label: str, trips: int | None) -> None:
        counts, children = dict.fromkeys(LOOP_OPS, 0), []
        scan(comp, counts, children)
        rows.append({"loop": label, "trips": trips, **counts})
        for i, (body, n) in enumerate(children, 1):
            visit(body, f"{label}.{i}" if label != "-" else str(i), n)

    visit(entry, "-", None)
    return rows


def compiled_ops(fn, *args) -> dict[str, int]:
    """`count_ops` and `critical_path` of `jax.jit(fn)` compiled for `args`."""
    text = jax.jit(fn).lower(*args).compile().as_text()
    return {**count_ops(text), "critical path": critical_path(text)}


@dataclasses.dataclass(frozen=True)
class CensusSetup:
    """What both chunk censuses read: an env's paper config for an algorithm (sparse reward), its trainer,
    the seeds' keys and the seed-vmapped TrainState's shapes."""

    config: Config
    trainer: Any
    keys: jax.Array
    state: Any


def census_setup(env_name: str, algo_name: str, n_seeds: int, overrides: dict | None = None) -> CensusSetup:
    config = paper_config(env_name, "sparse", algo=algo_name)
    if overrides:  # e.g. {"update_unroll": 1}; keys the algorithm lacks are left out, as in census-update
        config = validate(config.replace(**run_spec.own_keys(algo_name, overrides)))
    # the update loop as the GPU runs it (like threefry's lowering): the default unrolls it there
    config = config.replace(update_unroll=update_unroll(config, "gpu"))
    env = envs.make(config.env, config.reward, **config.env_kwargs)
    trainer = make_trainer(config, env)
    keys = jax.random.split(jax.random.key(0), n_seeds)
    hp = jax.vmap(lambda _: make_hparams(config))(keys)
    return CensusSetup(config, trainer, keys, jax.eval_shape(run_vmap(trainer.init), keys, hp))


def chunk_census(setup: CensusSetup) -> tuple[dict[str, dict[str, int]], int]:
    """Op counts of every part of one iteration of the setup's env x algorithm (off-policy algorithms), and
    the iteration's number of updates."""
    from cpig_jax.core.types import Transition

    config, trainer, keys, state = setup.config, setup.trainer, setup.keys, setup.state
    algo, algo_acting, buffer, trainer_iteration = trainer.parts
    vm = run_vmap  # over the seeds, as the trainer
    key = jax.eval_shape(lambda: keys)
    act = lambda s, k: vm(lambda s, k: algo_acting.act(s.learner, s.rollout, k, s.hparams, True))(s, k)
    actions = jax.eval_shape(act, state, key)

    def env_step(s, a, k):
        return vm(lambda s, a, k: algo_acting.step(s.learner, s.rollout, a, k, s.hparams)[:2])(s, a, k)

    _, ts = jax.eval_shape(env_step, state, actions, key)

    def write(s, a, ts):
        def one(s, a, ts):
            ro = s.rollout
            tr = Transition(ro.global_state, ro.obs_history[:, :, -1], ro.env_state.step, a, ts, ro.latent)
            return buffer.add(s.buffer, tr, s.hparams.gamma)

        return vm(one)(s, a, ts)

    def sample(s, k):
        def one(s, k):
            draw = lambda k: buffer.sample(s.buffer, k, config.batch_size, s.hparams.gamma)
            return jax.vmap(draw)(jax.random.split(k, config.updates_per_step))

        return vm(one)(s, k)

    batch = jax.eval_shape(
        lambda s, k: vm(lambda s, k: buffer.sample(s.buffer, k, config.batch_size, s.hparams.gamma))(s, k),
        state,
        key,
    )
    update = lambda s, b, k: vm(lambda s, b, k: algo.update(s.learner, b, k, s.hparams))(s, b, k)
    iteration = lambda s: vm(lambda s: trainer_iteration(s, True))(s)
    evaluate = lambda s, k: vm(trainer.evaluate)(s, k)
    counts = {
        "act": compiled_ops(act, state, key),
        "env step": compiled_ops(env_step, state, actions, key),
        "buffer write": compiled_ops(write, state, actions, ts),
        "sample": compiled_ops(sample, state, key),
        "update": compiled_ops(update, state, batch, key),
        "iteration": compiled_ops(iteration, state),
        "evaluate": compiled_ops(evaluate, state, key),
    }
    if config.update_metrics == "last" and config.updates_per_step > 1:
        # what the update loop runs for all but the last update: the learner only, the metric code dropped
        counts["update, no metrics"] = compiled_ops(lambda s, b, k: update(s, b, k)[0], state, batch, key)
    return counts, config.updates_per_step


def chunk_loops(setup: CensusSetup) -> list[dict]:
    """`loop_census` of the learning chunk as training compiles it (`Trainer.train_chunk_batch`, the state
    donated), at the setup's config and seeds."""
    return loop_census(setup.trainer.train_chunk_batch.lower(setup.state, True).compile().as_text())


def derived_parts(
    counts: dict[str, dict], n: int, unroll: int, metrics: str = "mean"
) -> list[tuple[str, dict]]:
    """census-chunk's derived rows from its parts' counts (`chunk_census`): `outside update` and `per
    iteration`, for an iteration of `n` updates run `unroll` per trip of its update loop, whose train metrics
    are every update's (`metrics` "mean") or the last update's ("last": the loop runs the first n - 1
    updates without their metric code, `update, no metrics`, and the last one after it). Counts add up; a
    critical path does not (the iteration's own covers its updates), so the derived rows have none.

    Rolled (`unroll` 1), the iteration's program holds the update once as its loop's body ("mean"; outside
    update = iteration - update, per iteration = outside update + n x update), or the metric-free update as
    the loop's body and the full one after the loop ("last"; outside update = iteration - both, per
    iteration = outside update + (n - 1) x the metric-free one + the full one). Unrolled, XLA fuses across the
    updates' boundaries (and into the parts around them), so what is outside the updates cannot be told
    apart: `outside update` is `-` (`--set update_unroll=1` gives it), and `per iteration` is the iteration's
    own counts where all n updates are in one straight line (`unroll` = n), else `-` (the loop table has
    the launches per trip)."""
    update, iteration = counts["update"], counts["iteration"]
    keys = [k for k in update if k != "critical path"]
    unknown = dict.fromkeys(keys, "-")
    last = metrics == "last" and n > 1
    looped = counts["update, no metrics"] if last else update
    if unroll == 1:
        outside = {k: iteration[k] - looped[k] - (update[k] if last else 0) for k in keys}
        per_iteration = {k: outside[k] + (n - 1) * looped[k] + update[k] for k in keys}
    else:
        outside = unknown
        per_iteration = {k: iteration[k] for k in keys} if unroll == n else unknown
    return [("outside update", outside), (f"per iteration ({n} updates)", per_iteration)]


def run_census_chunk(args: argparse.Namespace) -> list[dict]:
    """Kernel census of one training iteration, by part: ops in the compiled HLO of each part of the chunk.

    On a GPU a training iteration is bound by kernel launches (BENCHMARKS.md), so the fusions and matmuls
    XLA leaves in each part's compiled program are a device-free proxy for its cost. The parts of one
    off-policy iteration, each compiled alone at the run's shapes (`--seeds` vmapped, as the trainer does):
    `act` (the behaviour policy's actions in every training env, `Acting.act`, exploring); `env step`
    (stepping every env with auto-reset, histories and running returns, `Acting.step`); `buffer write`
    (storing the iteration's transitions, `ReplayBuffer.add`, returns-to-go included); `sample` (the
    `updates_per_step` batches drawn up front, `ReplayBuffer.sample`, vmapped); `update` (ONE gradient
    update, `algo.update`; an iteration runs `updates_per_step` of them in a scan, `update_unroll` per trip:
    as on a GPU, whose default puts all of them in one straight-line program; `--set update_unroll=1` for
    the rolled loop); `update, no metrics` (where the loop runs it: under the default `update_metrics=last`
    with more than one update per iteration, the same update returning only the learner, XLA dropping the
    code of its metrics, which all but the last update run); `iteration` (the whole iteration as the
    chunk's scan body runs it); `evaluate` (the evaluation at the end of each chunk, per chunk, not per
    iteration).

    Counts come from `count_ops` (`fusion(` call sites, dots, custom calls, loops, gathers; the census-update
    subcommand's), which counts a loop body once. With the update loop rolled (`--set update_unroll=1`)
    `outside update` = the iteration less its updates' code is what an iteration launches besides its
    updates (parts fused across their boundaries by XLA, so not the sum of the parts), and `per iteration`
    = outside update + the updates is the kernel count one iteration launches; unrolled, the two are told
    apart no longer (`derived_parts`).
    Each compiled part also gets its `critical_path` (the longest chain of dependent launches; the iteration's
    covers its scan of updates; the derived rows have none). A second table reads the learning chunk as
    training compiles it (`chunk_loops`, `loop_census`): per loop, what its body launches per trip, unfused
    copies and transposes included. Each env's paper config for the algorithm, as `python -m cpig_jax.run
    --env ENV --algo ALGO` gives it (sparse reward)."""
    off_policy_only("census-chunk", args.algos)
    rows = []
    lines = [
        "| env | algo | part | fusions | dots | custom calls | loops | gathers | critical path |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    loops = [
        "The learning chunk as training compiles it: per loop (nested loops below their parent; `-`: the "
        "chunk's own code, once per chunk), its trips per chunk's pass and what its body launches per trip, "
        "nested loops aside (copies and transposes: ones XLA left unfused).",
        "",
        "| env | algo | loop | trips | " + " | ".join(LOOP_OPS) + " |",
        "|---|---|---|---:|" + "---:|" * len(LOOP_OPS),
    ]
    for env_name in args.envs:
        for algo_name in args.algos:
            with threefry_lowering(args.threefry_lowering):
                setup = census_setup(env_name, algo_name, args.seeds, parse_set(args.set))
                (counts, n), program = chunk_census(setup), chunk_loops(setup)
            derived = derived_parts(counts, n, setup.config.update_unroll, setup.config.update_metrics)
            for part, c in [*counts.items(), *derived]:
                rows.append({"env": env_name, "algo": algo_name, "part": part, **c})
                row = f"| {env_name} | {algo_name} | {part} | {c['fusion']} | {c['dot']} | {c['custom-call']}"
                lines.append(f"{row} | {c['while']} | {c['gather']} | {c.get('critical path', '-')} |")
                print(lines[-1], file=sys.stderr, flush=True)
            for r in program:
                rows.append({"env": env_name, "algo": algo_name, "part": f"loop {r['loop']}", **r})
                trips = "-" if r["trips"] is None else str(r["trips"])
                values = " | ".join(str(r[k]) for k in LOOP_OPS)
                loops.append(f"| {env_name} | {algo_name} | {r['loop']} | {trips} | {values} |")
                print(loops[-1], file=sys.stderr, flush=True)
    backend = f"backend: {jax.default_backend()}, threefry lowered as on {args.threefry_lowering}"
    report(args, f"{backend}, {args.seeds} seeds vmapped\n\n" + "\n".join(lines) + "\n\n" + "\n".join(loops))
    return rows


# ---------------------------------------------------------------------------------------------------------
# The command line
# ---------------------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(prog="bench.py", description=__doc__, formatter_class=fmt)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--out", type=Path, default=None, help="also write the markdown report to this path")
    subs = parser.add_subparsers(dest="subcommand", required=True, metavar="SUBCOMMAND")

    def sub(name: str, run, check=None) -> argparse.ArgumentParser:
        doc = run.__doc__
        first = doc.split("\n")[0]
        p = subs.add_parser(name, parents=[common], help=first, description=doc, formatter_class=fmt)
        p.set_defaults(run=run, check=check, parser=p)
        return p

    p = sub("envs", run_envs, check_envs)
    p.add_argument("--envs", default="navigation,reference", help="comma-separated env names")
    p.add_argument("--batches", default=None, help="comma-separated batch sizes (default 1,1024,16384)")
    p.add_argument("--repeats", type=int, default=3, help="timed repeats; the median is reported")
    p.add_argument("--steps", type=int, default=None, help="scan length per timed call (default 100)")
    p.add_argument("--smoke", action="store_true", help="tiny sizes, to check that the script runs")

    p = sub("envs-mjx", run_envs_mjx, check_envs_mjx)
    p.add_argument("--envs", default=",".join(MJX_ENVS), help="comma-separated MJX env names")
    p.add_argument("--batches", default="1,256,4096", help="comma-separated batch sizes")
    p.add_argument("--repeats", type=int, default=3, help="timed repeats; the median is reported")
    p.add_argument(
        "--steps", type=int, default=None, help=f"scan length per timed call (default {MJX_STEPS})"
    )
    p.add_argument("--solver", default="default", help="default, asset or ITERATIONSxLS_ITERATIONS")
    p.add_argument("--smoke", action="store_true", help="tiny sizes, to check that the script runs")

    p = sub("init", run_init, check_init)
    p.add_argument("--algos", default="mappo,mat")
    p.add_argument("--envs", default="navigation,halfcheetah_2x3")
    p.add_argument("--inits", default="ours,flax")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--timeout-s", type=float, default=120.0)
    p.add_argument("--child", nargs=3, metavar=("ALGO", "ENV", "INIT"), help=argparse.SUPPRESS)

    p = sub("time", run_time, check_time)
    p.add_argument("--sections", default="1,2,3,4")
    p.add_argument("--envs", default="navigation,halfcheetah_2x3,humanoid_17x1")
    p.add_argument("--algos", default="hatd3,cpig,cpig_dm,cpig_dpm,mat")
    p.add_argument("--seeds", default="1,5")
    p.add_argument("--iters", type=int, default=200)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument(
        "--e2e-chunks", type=int, default=1, help="learning chunks of 10k steps timed for section 3"
    )
    p.add_argument("--mem-transitions", type=int, default=1_000_000)
    p.add_argument("--solvers", default="default", help="MJX solver settings of section 1: default,4x4,...")
    p.add_argument("--dm-steps", default="10", help="CPIG-DM denoising step counts of section 1")
    p.add_argument("--env-batches", default="4096", help="batch sizes of section 2")
    p.add_argument("--e2e-solver", default="default", help="MJX solver setting of section 3")
    p.add_argument("--e2e-seeds", type=int, default=5)
    p.add_argument("--scale-env", default="navigation")
    p.add_argument("--scale-seeds", default="5,10,20,40")
    p.add_argument("--scale-devices", default=None, help="default: 1, 2, 4, ... up to the local device count")
    p.add_argument("--smoke", action="store_true", help="tiny sizes on CPU (tested)")

    p = sub("train", run_train)
    p.add_argument("--env", default="navigation")
    p.add_argument("--algos", default="cpig", help="comma list, or 'all' (every algorithm implemented)")
    p.add_argument("--seeds", default="1,5")
    p.add_argument("--iters", type=int, default=100, help="iterations per timed chunk")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--n-envs", type=int, default=1)
    p.add_argument("--updates-per-step", type=int, default=1)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--smoke", action="store_true", help="tiny sizes (used by the tests)")

    censuses = (
        ("census-chunk", run_census_chunk, "navigation", 5),
        ("census-update", run_census_update, "navigation,halfcheetah_2x3", 1),
    )
    for name, run, default_envs, default_seeds in censuses:
        p = sub(name, run)
        p.add_argument("--envs", default=default_envs)
        p.add_argument("--algos", default="cpig,hatd3")
        p.add_argument("--seeds", type=int, default=default_seeds)
        p.add_argument(
            "--threefry-lowering",
            choices=THREEFRY_LOWERINGS,
            default="gpu",
            help="lower jax.random's threefry as the GPU does (unrolled, default) or as JAX's CPU backend "
            "does (a rolled loop per draw)",
        )
        p.add_argument(
            "--set",
            action="append",
            default=[],
            metavar="KEY=VALUE",
            help="config overrides, each given to the algorithms that have the key",
        )
        if name == "census-update":
            p.add_argument(
                "--flops",
                action="store_true",
                help="also a table of one seed's update matmul FLOPs by learner step, network and pass",
            )
            p.add_argument(
                "--traffic",
                action="store_true",
                help="also a table of the bytes the update's launches move, by kind (matmuls, the networks' "
                "elementwise work forward and in their gradients, optimiser and averages, random draws)",
            )
    return parser


def main(argv: list[str] | None = None):
    """Run one subcommand; returns its rows (the tests and `reproduce.py table2` read them)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    args.load = load_average()  # before anything runs
    args.command = "python experiments/bench.py " + " ".join(argv)
    if args.subcommand.startswith("census-"):
        args.envs, args.algos = csv(args.envs), csv(args.algos)
    if args.check is not None:  # usage errors before anything is compiled, naming the subcommand
        args.check(args.parser, args)
    try:
        return args.run(args)
    except ConfigError as error:  # a --set value out of range: one line naming it and what is allowed
        args.parser.error(str(error))


if __name__ == "__main__":
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # `kill -USR1 <pid>` prints where a run hangs
    main()
