"""How far capped MJX solvers move each MuJoCo task from MuJoCo's C stepping with the asset's own solver.

For each env and each (solver_iterations, ls_iterations) cap: the env (float32 MJX, capped) is rolled out
from the reset state and random actions of tests/envs/test_mamujoco_parity.py, against `mujoco.mj_step`
(float64 C) of the asset's uncapped model; reported are the max qpos / qvel error over the parity test's
horizon, the max one-env-step error from each C state of that trajectory (C's warm start given to MJX), and
the median wall time of one jitted batch-1 env step on this machine (for ranking only; `experiments/bench.py
envs-mjx` times throughput). "asset" is the asset's own solver (solver_iterations=0).

Usage: python experiments/solver_caps.py [--envs halfcheetah_2x3,...] [--caps 1x4,2x4,...] [--steps 100]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

if __package__ in (None, ""):  # run as a file: make `envs` importable from the repository root
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import envs  # noqa: E402
from envs.mamujoco import base  # noqa: E402

ENVS = ("halfcheetah_2x3", "hopper_3x1", "humanoid_17x1", "reacher4_2x1")
CAPS = tuple(f"{i}x{ls}" for i in (1, 2, 4, 8) for ls in (2, 4, 8))


def reference_model(e) -> mujoco.MjModel:
    """The asset's MjModel with its own (uncapped) solver settings."""
    return base.load_model(e.asset, e.timestep)


def c_trajectory(e, model, state, actions):
    d = mujoco.MjData(model)
    d.qpos[:], d.qvel[:] = np.asarray(state.data.qpos, np.float64), np.asarray(state.data.qvel, np.float64)
    mujoco.mj_forward(model, d)
    before, qpos, qvel = [], [], []
    for a in actions:
        before.append((d.qpos.copy(), d.qvel.copy(), d.qacc_warmstart.copy()))
        d.ctrl[:] = np.asarray(e.ctrl_from_actions(jnp.asarray(a)), np.float64)
        mujoco.mj_step(model, d, nstep=e.frame_skip)
        qpos.append(d.qpos.copy())
        qvel.append(d.qvel.copy())
    return before, np.array(qpos), np.array(qvel)


def measure(name: str, cap: str, n_steps: int) -> dict:
    if cap == "asset":
        options = {"solver_iterations": 0}
    else:
        iterations, ls = (int(v) for v in cap.split("x"))
        options = {"solver_iterations": iterations, "ls_iterations": ls}
    e = envs.make(name, **options)
    step = jax.jit(e.step_state)
    state = jax.jit(e.reset_state)(jax.random.PRNGKey(7))
    actions = (
        np.asarray(
            jax.random.uniform(jax.random.PRNGKey(8), (n_steps, e.n_agents, e.act_dim), minval=-1, maxval=1)
        )
        * e.action_mask
    )
    before, c_qpos, c_qvel = c_trajectory(e, reference_model(e), state, actions)
    s = state
    jax.block_until_ready(step(s, jnp.asarray(actions[0])))  # compile
    mjx_qpos, mjx_qvel, times = [], [], []
    for a in actions:
        a = jnp.asarray(a)
        start = time.perf_counter()
        s, _, _ = jax.block_until_ready(step(s, a))
        times.append(time.perf_counter() - start)
        mjx_qpos.append(np.asarray(s.data.qpos))
        mjx_qvel.append(np.asarray(s.data.qvel))
    qpos_err = np.abs(np.array(mjx_qpos) - c_qpos).max(axis=1)
    qvel_err = np.abs(np.array(mjx_qvel) - c_qvel).max(axis=1)
    one_qpos, one_qvel = [], []
    for (qpos, qvel, warmstart), a, cq, cv in zip(before, actions, c_qpos, c_qvel, strict=True):
        s = state.replace(
            data=e.initial_data(qpos, qvel).replace(qacc_warmstart=jnp.asarray(warmstart, jnp.float32))
        )
        s, _, _ = step(s, jnp.asarray(a))
        one_qpos.append(np.abs(np.asarray(s.data.qpos) - cq).max())
        one_qvel.append(np.abs(np.asarray(s.data.qvel) - cv).max())
    horizon = 25 if name.startswith("halfcheetah") else n_steps
    return {
        "env": name,
        "cap": cap,
        "qpos_err": float(qpos_err[:horizon].max()),
        "qvel_err": float(qvel_err[:horizon].max()),
        "horizon": horizon,
        "one_qpos": float(max(one_qpos)),
        "one_qvel": float(max(one_qvel)),
        "ms_per_step": 1e3 * statistics.median(times),
    }


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", default=",".join(ENVS), help="comma-separated MJX env names")
    parser.add_argument(
        "--caps", default="asset," + ",".join(CAPS), help="asset or ITERATIONSxLS, comma-separated"
    )
    parser.add_argument("--steps", type=int, default=100, help="rollout length (the parity test's: 100)")
    args = parser.parse_args(argv)
    rows = []
    for name in args.envs.split(","):
        for cap in args.caps.split(","):
            r = measure(name, cap, args.steps)
            rows.append(r)
            print(
                f"| {r['env']} | {r['cap']} | {r['qpos_err']:.2e} / {r['qvel_err']:.2e} ({r['horizon']}) "
                f"| {r['one_qpos']:.2e} / {r['one_qvel']:.2e} | {r['ms_per_step']:.2f} |",
                flush=True,
            )
    return rows


if __name__ == "__main__":
    main()
