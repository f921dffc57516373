"""Environment throughput: env steps per second of this project's JAX envs and of their reference simulators.

JAX rows: `jit(lax.scan(vmap(env.step)))` over `--steps` steps for each batch size, random actions drawn
inside the scan, auto-reset included; compilation and one warm-up call excluded; `block_until_ready`; the
median of `--repeats` timed calls. Reference rows: the reference simulator's own Python loop stepping one env
(mpe2's parallel_env with continuous actions, resetting when the episode ends).

Other env families add rows through a hook: if `experiments.bench_envs_mjx` exists, its `mjx_rows(**kwargs)`
is called with those of (envs, batches, repeats, n_steps, smoke) that its signature names, and must return a
list of `Row`s or of dicts with `Row`'s keys (env, impl, batch, steps_per_s, optionally baseline). Speed-ups
are relative to the baseline row of the same env.

Usage: python experiments/bench_envs.py --envs navigation,reference --batches 1,1024,16384 --repeats 3
       [--steps 100] [--out BENCH.md] [--smoke]
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import inspect
import os
import platform
import statistics
import sys
import time
import warnings
from pathlib import Path

import jax
import numpy as np

if __package__ in (None, ""):  # run as a file: import this checkout's `envs`, `cpig_jax`, `experiments`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import envs  # noqa: E402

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


def median_seconds(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def make_rollout(env, batch: int, n_steps: int):
    """jit(scan over n_steps of a vmapped env.step with random actions) -> (state, key) -> (state, key)."""

    def body(state, key):
        act_key, step_key = jax.random.split(key)
        actions = jax.vmap(env.random_actions)(jax.random.split(act_key, batch))
        state, timestep = jax.vmap(env.step)(state, actions, jax.random.split(step_key, batch))
        return state, timestep.reward.sum()  # a reduced output keeps the scan from stacking timesteps

    def rollout(state, key):
        key, scan_key = jax.random.split(key)
        state, _ = jax.lax.scan(body, state, jax.random.split(scan_key, n_steps))
        return state, key

    return jax.jit(rollout)


def jax_row(name: str, batch: int, n_steps: int, repeats: int) -> Row:
    env = envs.make(name)
    reset_key, key = jax.random.split(jax.random.key(0))
    state, _ = jax.jit(jax.vmap(env.reset))(jax.random.split(reset_key, batch))
    rollout = make_rollout(env, batch, n_steps)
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


def extra_rows(**kwargs) -> list[Row]:
    """Rows from other env families' benchmark modules (absent modules are skipped)."""
    try:
        from experiments.bench_envs_mjx import mjx_rows
    except ImportError:
        return []
    accepted = inspect.signature(mjx_rows).parameters
    rows = mjx_rows(**{k: v for k, v in kwargs.items() if k in accepted})
    # mjx_rows gives dicts with more columns than Row holds: keep the ones Row has
    return [
        r
        if isinstance(r, Row)
        else Row(
            r["env"],
            f"mjx {jax.default_backend()} solver {r.get('solver', '-')}",
            r["batch"],
            r["steps_per_s"],
        )
        for r in rows
    ]


def speedup(row: Row, rows: list[Row]) -> str:
    base = [r for r in rows if r.env == row.env and r.baseline]
    return f"{row.steps_per_s / base[0].steps_per_s:.1f}x" if base else "-"


def markdown_table(rows: list[Row]) -> str:
    lines = ["| env | implementation | batch | env steps/s | vs baseline |", "|---|---|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r.env} | {r.impl} | {r.batch} | {r.steps_per_s:,.0f} | {speedup(r, rows)} |")
    return "\n".join(lines)


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def header(command: str, load: str) -> str:
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    devices = ", ".join(sorted({d.device_kind for d in jax.devices()}))
    return "\n".join(
        [
            f"- date: {datetime.date.today().isoformat()}",
            f"- machine: {cpu_model()}, {cores} cores available; jax devices: {devices}",
            f"- load average before the run: {load}",
            f"- jax {jax.__version__}, python {platform.python_version()}",
            f"- command: `{command}`",
        ]
    )


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", default="navigation,reference", help="comma-separated env names")
    parser.add_argument("--batches", default=None, help="comma-separated batch sizes (default 1,1024,16384)")
    parser.add_argument("--repeats", type=int, default=3, help="timed repeats; the median is reported")
    parser.add_argument("--steps", type=int, default=None, help="scan length per timed call (default 100)")
    parser.add_argument("--out", default=None, help="also write the markdown report to this path")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, to check that the script runs")
    args = parser.parse_args(argv)
    default_batches, default_steps = (SMOKE_BATCHES, SMOKE_STEPS) if args.smoke else ((1, 1024, 16384), 100)
    args.envs = [e for e in args.envs.split(",") if e]
    args.batches = [int(b) for b in args.batches.split(",")] if args.batches else list(default_batches)
    args.steps = args.steps or default_steps
    args.repeats = 1 if args.smoke else args.repeats
    for name in args.envs:
        if name not in envs.registered():
            parser.error(f"unknown env {name!r}; registered: {', '.join(envs.registered())}")
    if min(args.batches) < 1 or args.steps < 1 or args.repeats < 1:
        parser.error(f"batches, steps, repeats must be >= 1: {args.batches}, {args.steps}, {args.repeats}")
    return args


def main(argv=None) -> list[Row]:
    args = parse_args(argv)
    # other processes on a shared machine skew the numbers; the report says how busy it was
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "unknown"
    command = "python experiments/bench_envs.py " + " ".join(sys.argv[1:] if argv is None else argv)
    rows: list[Row] = []
    for name in (e for e in args.envs if e in MPE2_SCENARIOS):
        rows.append(mpe2_row(name, 20 if args.smoke else MPE2_STEPS, args.repeats))
        for batch in args.batches:
            rows.append(jax_row(name, batch, args.steps, args.repeats))
            print(f"{name} batch {batch}: {rows[-1].steps_per_s:,.0f} steps/s", file=sys.stderr, flush=True)
    rows += extra_rows(
        envs=args.envs, batches=args.batches, repeats=args.repeats, n_steps=args.steps, smoke=args.smoke
    )
    report = f"{header(command, load)}\n\n{markdown_table(rows)}\n"
    print(report)
    if args.out:
        Path(args.out).write_text(report)
    return rows


if __name__ == "__main__":
    main()
