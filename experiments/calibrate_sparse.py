"""Calibrate the sparse rewards: what a scripted oracle and uniform random play earn, through the envs.

    python experiments/calibrate_sparse.py     # every task; writes experiments/results/calibration/
    python experiments/calibrate_sparse.py --tasks navigation,reference --no-write

For each sparse reward variant and threshold of the two MPE tasks (Navigation: `sparse_credit` "all" |
"landmark" x `cover_radius`; Reference: "all" | "agent" x `goal_radius`, each over the fixed grid `GRID`),
and as sanity rows for Reacher4 2x1 and the sparse locomotion tasks at their defaults, it rolls out
episodes of

- a scripted oracle that reads the true state: Navigation, each step the agent-to-landmark assignment of
  least total distance, then PD control toward the assigned landmark; Reference, each agent PD-controlled
  toward its own target (the landmark only the other agent sees); Reacher4, PD control in joint space
  toward the inverse-kinematics angles of the nearest untouched target. The locomotion tasks have none;
- uniform random actions in [-1, 1],

through the env's own `reset_state` / `step_state` (the same dynamics and rewards training uses), with the
same keys for every variant. Each row gives the mean episode return on two scales, this project's team
reward (the mean over agents) and HARL's sum over agents (HARL's MPE wrapper gives every agent the sum of
the agents' rewards, and the paper's baselines and numbers come from HARL; HARL's MaMuJoCo reward is one
shared reward, so there the paper's scale is the team reward), and the fraction of episodes in which the
sparse reward's positive term (the success bonus, collision penalties left out) is earned at least once.

`choose_default` is the rule that picked the MPE tasks' defaults, fixed before any learner ran on them:
the "all targets" credit at the smallest radius of `GRID` at which (a) random play earns the success term
in at least 1% of episodes and (b) the oracle's return on the paper's scale is at least the paper's best
number for the task; if no radius meets both, per-target credit at radius 0.1.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import sys
import time
from collections.abc import Callable
from pathlib import Path

if __package__ in (None, ""):  # `python experiments/calibrate_sparse.py`: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import envs  # noqa: E402
from envs import returns  # noqa: E402

OUT = Path(__file__).resolve().parents[1] / "experiments" / "results" / "calibration" / "sparse.md"
GRID = tuple(round(0.05 * i, 2) for i in range(1, 11))  # 0.05 .. 0.50: the radii the rule may choose from
RANDOM_FRACTION = 0.01  # rule (a): random play earns the success term in >= 1% of episodes
FALLBACK_RADIUS = 0.1  # the rule's fallback: per-target credit at this radius
# The paper's best Table I number per task (CPIG's; docs/reference.md §5), on the paper's scale.
PAPER_BEST = {
    "navigation": 19.3,
    "reference": 18.1,
    "reacher4_2x1": 50.0,
    "halfcheetah_2x3": 965.0,
    "hopper_3x1": -4.8,
    "halfcheetah_6x1": 704.3,
}
SEED = 0
# PD gains of the scripted oracles (chosen for the oracles' own returns; no learner is involved).
MPE_GAIN = 0.7  # fraction of the remaining distance the MPE oracles aim to close per step
REACHER_KP, REACHER_KD = 5.0, 0.3  # action per radian / per radian per second


@dataclasses.dataclass(frozen=True)
class Task:
    """One env's calibration: the variants to measure, episode counts, oracle and success term."""

    env: str
    variants: tuple[dict, ...]  # env options of each row (reward="sparse" always)
    oracle_episodes: int
    random_episodes: int
    oracle: Callable | None  # (env, state, key) -> [n_agents, act_dim] actions in [-1, 1]
    success: Callable  # (env, reached state, reward) -> [] bool: the sparse reward's positive term earned


# ----- oracles -----
def mpe_move(force: jax.Array, act_dim: int) -> jax.Array:
    """[n, 2] desired control force -> [n, act_dim] actions in [-1, 1] (the inverse of mpe2's
    u = 5 * [a2 - a1, a4 - a3] on the [0, 1] action; the other entries at -1, i.e. 0 in mpe2's units)."""
    unit = jnp.clip(force / envs.mpe.world.SENSITIVITY, -1.0, 1.0)
    move = jnp.stack([jnp.zeros_like(unit[:, 0]), -unit[:, 0], unit[:, 0], -unit[:, 1], unit[:, 1]], axis=-1)
    move = jnp.maximum(move, 0.0) * 2.0 - 1.0
    rest = -jnp.ones((force.shape[0], act_dim - move.shape[1]))
    return jnp.concatenate([move, rest], axis=-1)


def pd_force(pos: jax.Array, vel: jax.Array, target: jax.Array) -> jax.Array:
    """The control force that would put the agent a fraction MPE_GAIN of the way to `target` at the step
    after next (mpe2 v3 integration: p1 = p + v dt, v1 = v (1 - damping) + u dt, then p2 = p1 + v1 dt),
    before the clip to the force limit."""
    world = envs.mpe.world
    p1 = pos + vel * world.DT
    v1 = MPE_GAIN * (target - p1) / world.DT
    return (v1 - vel * (1.0 - world.DAMPING)) / world.DT


def navigation_oracle(env, state, key):
    n = env.n_agents
    perms = np.array(list(itertools.permutations(range(n))))  # [n!, n]: agent i -> landmark perms[p, i]
    dist = jnp.linalg.norm(state.agent_pos[:, None, :] - state.landmark_pos[None, :, :], axis=-1)
    cost = jnp.sum(dist[np.arange(n)[None, :], perms], axis=-1)
    target = state.landmark_pos[jnp.asarray(perms)[jnp.argmin(cost)]]
    return mpe_move(pd_force(state.agent_pos, state.agent_vel, target), env.act_dim)


def reference_oracle(env, state, key):
    from envs.mpe.reference import OTHER

    target = state.landmark_pos[state.goal_landmark[OTHER]]  # agent i's target: the other agent's goal_b
    return mpe_move(pd_force(state.agent_pos, state.agent_vel, target), env.act_dim)


def reacher_oracle(env, state, key):
    """PD in joint space toward the elbow-up inverse kinematics of the untouched target nearest in joint0."""
    from envs.mamujoco.reacher4 import TARGET_ANGLES_DEG

    l0, l1 = 0.1, 0.11  # link0, and link1 to the fingertip (reacher.xml)
    r = env.target_radius
    elbow = np.arccos((r**2 - l0**2 - l1**2) / (2 * l0 * l1))
    phi = np.deg2rad(np.asarray(TARGET_ANGLES_DEG))
    shoulder = phi - np.arctan2(l1 * np.sin(elbow), l0 + l1 * np.cos(elbow))  # [4]
    q, qd = state.data.qpos[:2], state.data.qvel[:2]
    wrapped = jnp.angle(jnp.exp(1j * (jnp.asarray(shoulder) - q[0])))  # shoulder error to each target
    pick = jnp.argmin(jnp.where(state.touched, jnp.inf, jnp.abs(wrapped)))
    error = jnp.stack([wrapped[pick], elbow - q[1]])
    return jnp.clip(REACHER_KP * error - REACHER_KD * qd, -1.0, 1.0)[:, None]


# ----- success terms -----
def navigation_success(env, state, reward):
    return env.sparse_success(state) > 0


def reward_positive(env, state, reward):
    """Reference and Reacher4: the sparse reward has no penalty term, so its positive part is itself."""
    return reward > 0


def locomotion_success(env, state, reward):
    return env.progress(state) > env.forward_distance


def rollout(env_variants: list, policy: Callable | None, key: jax.Array, n_episodes: int, success: Callable):
    """Per variant and episode: (team return, whether the success term was earned, steps with it), each
    [n_variants, n_episodes]. policy None: uniform random.

    The variants differ only in their sparse reward's options, not in their dynamics, and the policies do not
    read those options, so every variant sees the same episodes: one rollout follows the first variant's
    next states and terminals and scores each step with every variant's reward (each variant's
    `step_state` gives its reward; there is no reward-only hook across env families). The same numbers as
    one rollout per variant, from one compiled program and one policy call per step instead of one each
    per variant."""
    first = env_variants[0]
    mask = jnp.asarray(first.action_mask)

    def episode(key):
        reset_key, key = jax.random.split(key)
        state = first.reset_state(reset_key)

        def step(carry, step_key):
            state, alive = carry
            actions = first.random_actions(step_key) if policy is None else policy(first, state, step_key)
            actions = jnp.clip(actions, -1.0, 1.0) * mask
            stepped = [env.step_state(state, actions) for env in env_variants]
            next_state, _, terminal = stepped[0]
            rewards, earned = [], []
            for env, (_, reward, _) in zip(env_variants, stepped, strict=True):
                rewards.append(alive * reward)
                earned.append(alive * success(env, next_state, reward).astype(jnp.float32))
            out = (jnp.stack(rewards), jnp.stack(earned))
            return (next_state, alive * (1.0 - jnp.asarray(terminal, jnp.float32))), out

        _, (rewards, earned) = jax.lax.scan(
            step, (state, jnp.ones(())), jax.random.split(key, first.episode_length)
        )
        return jnp.sum(rewards, 0), jnp.max(earned, 0) > 0, jnp.sum(earned, 0)

    out = jax.jit(jax.vmap(episode, out_axes=1))(jax.random.split(key, n_episodes))
    ret, any_success, success_steps = out
    return np.asarray(ret, np.float64), np.asarray(any_success), np.asarray(success_steps, np.float64)


@dataclasses.dataclass(frozen=True)
class Row:
    env: str
    options: dict
    factor: float  # the sum over agents = factor x team mean
    paper_factor: float  # the paper's (HARL's) scale = paper_factor x team mean (envs.returns)
    oracle_return: float | None  # team mean
    oracle_success_steps: float | None
    random_return: float
    random_success_fraction: float


def measure(task: Task) -> list[Row]:
    env_variants = [envs.make(task.env, reward="sparse", **options) for options in task.variants]
    key = jax.random.PRNGKey(SEED)
    oracle_key, random_key = jax.random.split(key)
    oracle_ret = oracle_steps = None
    if task.oracle is not None:
        oracle_ret, _, oracle_steps = rollout(
            env_variants, task.oracle, oracle_key, task.oracle_episodes, task.success
        )
    random_ret, random_success, _ = rollout(
        env_variants, None, random_key, task.random_episodes, task.success
    )
    rows = []
    for i, (options, env) in enumerate(zip(task.variants, env_variants, strict=True)):
        rows.append(
            Row(
                task.env,
                options,
                returns.return_factor(task.env, env.n_agents, "agent_sum"),
                returns.return_factor(task.env, env.n_agents, "paper"),
                None if oracle_ret is None else float(oracle_ret[i].mean()),
                None if oracle_steps is None else float(oracle_steps[i].mean()),
                float(random_ret[i].mean()),
                float(random_success[i].mean()),
            )
        )
    return rows


def tasks() -> dict[str, Task]:
    nav = tuple({"sparse_credit": c, "cover_radius": r} for c in ("all", "landmark") for r in GRID)
    ref = tuple({"sparse_credit": c, "goal_radius": r} for c in ("all", "agent") for r in GRID)
    loco = dict(oracle_episodes=0, random_episodes=100, oracle=None, success=locomotion_success)
    return {
        "navigation": Task("navigation", nav, 2000, 20000, navigation_oracle, navigation_success),
        "reference": Task("reference", ref, 2000, 20000, reference_oracle, reward_positive),
        "reacher4_2x1": Task("reacher4_2x1", ({},), 200, 2000, reacher_oracle, reward_positive),
        "halfcheetah_2x3": Task("halfcheetah_2x3", ({},), **loco),
        "hopper_3x1": Task("hopper_3x1", ({},), **loco),
        "halfcheetah_6x1": Task("halfcheetah_6x1", ({},), **loco),
    }


# ----- the rule -----
def choose_default(rows: list[Row], paper_best: float) -> tuple[dict, str]:
    """The MPE defaults' rule: "all" credit at the smallest radius meeting (a) and (b), else the fallback.

    (a) random play earns the success term in >= RANDOM_FRACTION of episodes; (b) the oracle's return on
    the paper's scale >= the paper's best number (every number in the paper is reachable)."""
    for row in sorted((r for r in rows if r.options["sparse_credit"] == "all"), key=radius):
        if (
            row.random_success_fraction >= RANDOM_FRACTION
            and row.oracle_return * row.paper_factor >= paper_best
        ):
            return row.options, f"all targets, smallest radius meeting (a) and (b): {radius(row):g}"
    per_target = next(r for r in rows if r.options["sparse_credit"] != "all" and radius(r) == FALLBACK_RADIUS)
    return per_target.options, f"no radius meets (a) and (b): per-target credit at radius {FALLBACK_RADIUS:g}"


def radius(row: Row) -> float:
    return row.options.get("cover_radius", row.options.get("goal_radius", 0.0))


# ----- tables -----
def fmt(x: float | None, digits: int = 2) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def table(task: Task, rows: list[Row]) -> list[str]:
    lines = [f"### {task.env}", ""]
    if task.oracle is None:
        lines.append(f"No scripted oracle; {task.random_episodes:,} random episodes.")
    else:
        lines.append(
            f"{task.oracle_episodes:,} oracle and {task.random_episodes:,} random episodes, seed {SEED}. "
            f"Returns per episode: team = this project's team reward (mean over agents); sum = the sum "
            f"over agents (x{rows[0].factor:g}). The paper's (HARL's) scale here: "
            f"{returns.scale_label(task.env, 'paper')}."
        )
    lines += [
        "",
        "| options | oracle return (team) | oracle return (sum) | oracle steps with success | "
        "random return (team) | random return (sum) | random episodes with a success |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for row in rows:
        opts = ", ".join(f"{k}={v}" for k, v in row.options.items()) or "defaults"
        oracle_sum = None if row.oracle_return is None else row.oracle_return * row.factor
        lines.append(
            f"| {opts} | {fmt(row.oracle_return)} | {fmt(oracle_sum)} | {fmt(row.oracle_success_steps)} | "
            f"{fmt(row.random_return, 3)} | {fmt(row.random_return * row.factor, 3)} | "
            f"{row.random_success_fraction:.5f} |"
        )
    if task.env in ("navigation", "reference"):
        options, why = choose_default(rows, PAPER_BEST[task.env])
        chosen = ", ".join(f"{k}={v}" for k, v in options.items())
        lines += [
            "",
            f"Rule's choice for {task.env} (paper's best {PAPER_BEST[task.env]:g}): **{chosen}** ({why}).",
        ]
    return lines + [""]


def main(argv: list[str] | None = None) -> int:
    all_tasks = tasks()
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", default=",".join(all_tasks), help="comma-separated; default: all")
    parser.add_argument("--out", type=Path, default=OUT, help="markdown file written (default: %(default)s)")
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args(argv)
    names = args.tasks.split(",")
    unknown = sorted(set(names) - set(all_tasks))
    if unknown:
        parser.error(f"unknown task(s) {', '.join(unknown)}; allowed: {', '.join(all_tasks)}")
    lines = []
    for name in names:
        start = time.perf_counter()
        lines += table(all_tasks[name], measure(all_tasks[name]))
        print(f"[{name}: {time.perf_counter() - start:.0f} s]", file=sys.stderr)
    head = [
        "# Sparse reward calibration",
        "",
        "Written by `python experiments/calibrate_sparse.py` (the rule and the method: its docstring and",
        'README, "Sparse MPE calibration"). Seeded, so a rerun prints the same table.',
        "",
    ]
    text = "\n".join(head + lines)
    print(text)
    if not args.no_write:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
