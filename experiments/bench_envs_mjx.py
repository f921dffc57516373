"""Throughput of the MJX multi-agent MuJoCo envs, and the env wrapper's overhead over bare `mjx.step`.

For each env and batch size: `jit(lax.scan(vmap(env.step)))` with random actions drawn inside the scan
(auto-reset, observations, rewards included), against the same scan over `vmap` of the bare physics, i.e.
`frame_skip` `mjx.step` calls on the same mjx.Model under a random ctrl. Compilation and one warm-up call are
excluded; each timed call starts from the same reset states and ends with `block_until_ready`; env and bare
calls alternate (so that load from other processes hits both alike); the median of `repeats` calls of each
is reported.
overhead_pct = (bare steps/s / env steps/s - 1) * 100: the extra time per env step the wrapper costs
(observations, rewards, the per-step reset candidate and the auto-reset select; Reacher4 adds one
`mjx.kinematics` per step for the reached tip, Humanoid one `mjx.rne_postconstraint` for cfrc_ext).

`mjx_rows` is also the hook that experiments/bench_envs.py calls.

--solver picks the MJX solver caps: "default" (each env's default caps), "asset" (the asset's own solver,
the envs' default before 2026-12-15) or ITERATIONSxLS_ITERATIONS.

Usage: python experiments/bench_envs_mjx.py [--envs halfcheetah_2x3,...] [--batches 1,256] [--repeats 3]
       [--steps N] [--solver default|asset|4x4] [--out BENCH.md] [--smoke]
"""

from __future__ import annotations

import argparse
import datetime
import faulthandler
import os
import platform
import signal
import statistics
import sys
import time
from pathlib import Path

import jax
import mujoco
from mujoco import mjx

if __package__ in (None, ""):  # run as a script: make `envs` importable from the repository root
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import envs as registry  # noqa: E402

MJX_ENVS = ("halfcheetah_2x3", "halfcheetah_6x1", "hopper_3x1", "humanoid_17x1", "reacher4_2x1")


# Scan length per timed call: short of most episode ends from a reset state (see `measure`).
DEFAULT_STEPS = 16


def env_rollout(env, batch: int, n_steps: int):
    """jit((states, key) -> (states, key)): n_steps of vmapped env.step under uniform random actions."""

    def body(states, key):
        act_key, reset_key = jax.random.split(key)
        actions = jax.vmap(env.random_actions)(jax.random.split(act_key, batch))
        states, timestep = jax.vmap(env.step)(states, actions, jax.random.split(reset_key, batch))
        return states, timestep.reward.sum()  # a reduced output, so the scan stacks no timesteps

    def rollout(states, key):
        key, scan_key = jax.random.split(key)
        states, _ = jax.lax.scan(body, states, jax.random.split(scan_key, n_steps))
        return states, key

    return jax.jit(rollout)


def bare_rollout(env, batch: int, n_steps: int):
    """The same loop over the bare physics: frame_skip mjx.step calls under a uniform random ctrl."""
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


def solver_options(text: str) -> dict[str, int]:
    """ "default" -> {} (the env's defaults), "asset" -> the asset's own solver, "4x2" -> caps 4 and 2."""
    if text == "default":
        return {}
    if text == "asset":
        return {"solver_iterations": 0, "ls_iterations": 0}
    try:
        iterations, ls = (int(v) for v in text.split("x"))
    except ValueError:
        raise ValueError(f"solver {text!r}: expected default, asset or ITERATIONSxLS_ITERATIONS") from None
    return {"solver_iterations": iterations, "ls_iterations": ls}


def measure(name: str, batch: int, n_steps: int, repeats: int, solver: str = "default") -> dict:
    """Env and bare loops from the same reset states, the same number of steps, the same action law.

    Every timed call restarts from those states: the physics cost depends on the state (a fallen Humanoid or
    Hopper has fewer active contacts than a standing one), and only the env resets fallen bodies, so threading
    the carry through the calls would compare different state distributions, not the wrapper's cost.
    """
    env = registry.make(name, **solver_options(solver))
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
    per timed call (None: DEFAULT_STEPS). `smoke`: a quick check that it runs: halfcheetah_2x3 only
    (unless `envs` names MJX envs), batch 2, 2 steps, 1 repeat.
    """
    names = MJX_ENVS if envs is None else tuple(n for n in envs if n in MJX_ENVS)
    if smoke:
        names = names if envs is not None else ("halfcheetah_2x3",)
        batches, repeats, n_steps = (2,), 1, 2
    rows = []
    for name in names:
        for batch in batches:
            rows.append(measure(name, int(batch), n_steps or DEFAULT_STEPS, repeats, solver))
            r = rows[-1]
            print(
                f"{name} solver {r['solver']} batch {batch}: {r['steps_per_s']:,.0f} env steps/s, "
                f"bare mjx {r['bare_mjx_steps_per_s']:,.0f}, overhead {r['overhead_pct']:.1f}%",
                file=sys.stderr,
                flush=True,
            )
    return rows


def cpu_model() -> str:
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown"


def markdown(rows: list[dict], command: str, load: str) -> str:
    cpu = cpu_model()
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    devices = ", ".join(sorted({d.device_kind for d in jax.devices()}))
    lines = [
        f"- date: {datetime.date.today().isoformat()}",
        f"- machine: {cpu}, {cores} cores; jax devices: {devices}",
        f"- load average before the run: {load}",
        f"- jax {jax.__version__}, mujoco {mujoco.__version__}, mujoco-mjx {mujoco.__version__}, "
        f"python {platform.python_version()}",
        f"- command: `{command}`",
        "",
        "| env | solver (iterations x ls) | batch | env steps/s | bare mjx.step steps/s | wrapper overhead |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['env']} | {r['solver']} | {r['batch']} | {r['steps_per_s']:,.0f} "
            f"| {r['bare_mjx_steps_per_s']:,.0f} "
            f"| {r['overhead_pct']:.1f}% |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", default=",".join(MJX_ENVS), help="comma-separated MJX env names")
    parser.add_argument("--batches", default="1,256,4096", help="comma-separated batch sizes")
    parser.add_argument("--repeats", type=int, default=3, help="timed repeats; the median is reported")
    parser.add_argument(
        "--steps", type=int, default=None, help="scan length per timed call (default by batch)"
    )
    parser.add_argument("--solver", default="default", help="default, asset or ITERATIONSxLS_ITERATIONS")
    parser.add_argument("--out", default=None, help="also write the markdown report to this path")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, to check that the script runs")
    args = parser.parse_args(argv)
    names = [n for n in args.envs.split(",") if n]
    unknown = [n for n in names if n not in MJX_ENVS]
    if unknown:
        parser.error(f"not MJX envs: {', '.join(unknown)}; choose from {', '.join(MJX_ENVS)}")
    batches = [int(b) for b in args.batches.split(",") if b]
    try:
        solver_options(args.solver)
    except ValueError as err:
        parser.error(str(err))
    if min(batches) < 1 or args.repeats < 1 or (args.steps is not None and args.steps < 1):
        parser.error(f"batches, repeats, steps must be >= 1: {batches}, {args.repeats}, {args.steps}")
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "unknown"
    command = "python experiments/bench_envs_mjx.py " + " ".join(sys.argv[1:] if argv is None else argv)
    rows = mjx_rows(batches, args.repeats, args.smoke, envs=names, n_steps=args.steps, solver=args.solver)
    report = markdown(rows, command, load)
    print(report)
    if args.out:
        Path(args.out).write_text(report)
    return rows


if __name__ == "__main__":
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # `kill -USR1 <pid>` prints where a run hangs
    main()
