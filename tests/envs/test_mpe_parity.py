"""Step-by-step parity of envs.mpe against mpe2 1.1.1 (parallel_env, continuous actions, max_cycles=25).

Each mpe2 episode is reset with its own seed; its start state is copied into a hand-built JAX state, then both
envs get the same random actions (a in [-1, 1] for JAX, (a + 1) / 2 for mpe2) for a whole episode. The JAX
side runs all episodes at once (vmap over episodes, lax.scan over steps); mpe2 loops in Python.
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.mpe import Navigation, NavigationState, Reference, ReferenceState

mpe2 = pytest.importorskip("mpe2")
from mpe2 import simple_reference_v3, simple_spread_v3  # noqa: E402

pytestmark = pytest.mark.compile_fast  # tests/conftest.py: most XLA optimisations off

ATOL = 1e-4
EPISODE_LENGTH = 25


def start_state(world, task: str):
    """Copy an mpe2 world's reset state into the matching JAX state (float32)."""
    agents, landmarks = world.agents, world.landmarks
    fields = dict(
        agent_pos=jnp.asarray(np.stack([a.state.p_pos for a in agents]), jnp.float32),
        agent_vel=jnp.asarray(np.stack([a.state.p_vel for a in agents]), jnp.float32),
        landmark_pos=jnp.asarray(np.stack([lm.state.p_pos for lm in landmarks]), jnp.float32),
        comm=jnp.asarray(np.stack([a.state.c for a in agents]), jnp.float32),
        step=jnp.zeros((), jnp.int32),
    )
    if task == "navigation":
        return NavigationState(**fields)
    # landmarks have no __eq__, so list.index finds the goal object itself
    goals = [next(k for k, lm in enumerate(landmarks) if lm is a.goal_b) for a in agents]
    return ReferenceState(**fields, goal_landmark=jnp.asarray(goals, jnp.int32))


def run_mpe2(par_env, n_episodes: int, act_size: int, seed: int):
    """Roll mpe2 out; returns the start states and per-step arrays (episode, step, ...)."""
    world = par_env.unwrapped.world
    rng = np.random.default_rng(seed)
    names = par_env.possible_agents
    n = len(names)
    out = {
        k: [] for k in ("start", "obs0", "actions", "obs", "state", "rewards", "pos", "vel", "trunc", "term")
    }
    for episode in range(n_episodes):
        obs0, _ = par_env.reset(seed=10_000 * seed + episode)
        out["start"].append(start_state(world, par_env.task))
        out["obs0"].append(np.stack([obs0[a] for a in names]))
        actions = rng.uniform(-1.0, 1.0, (EPISODE_LENGTH, n, act_size)).astype(np.float32)
        out["actions"].append(actions)
        per_step = {k: [] for k in ("obs", "state", "rewards", "pos", "vel", "trunc", "term")}
        for t in range(EPISODE_LENGTH):
            assert par_env.agents == names, f"mpe2 episode ended early at step {t}"
            unit = ((actions[t] + 1.0) / 2.0).astype(np.float32)
            obs, rewards, term, trunc, _ = par_env.step({a: unit[i] for i, a in enumerate(names)})
            per_step["obs"].append(np.stack([obs[a] for a in names]))
            per_step["state"].append(par_env.unwrapped.state())
            per_step["rewards"].append(np.array([rewards[a] for a in names]))
            per_step["pos"].append(np.stack([a.state.p_pos for a in world.agents]))
            per_step["vel"].append(np.stack([a.state.p_vel for a in world.agents]))
            per_step["trunc"].append(np.array([trunc[a] for a in names]))
            per_step["term"].append(np.array([term[a] for a in names]))
        assert par_env.agents == [], "mpe2 episode did not end after max_cycles steps"
        for k, v in per_step.items():
            out[k].append(np.stack(v))
    start = jax.tree.map(lambda *xs: jnp.stack(xs), *out.pop("start"))
    return start, {k: np.stack(v) for k, v in out.items()}


def run_jax(env, start, actions: np.ndarray, seed: int):
    """vmap over episodes, scan over steps; records env.step's timestep and the pre-reset next state."""

    def episode(state, episode_actions, key):
        def body(state, inputs):
            action, step_key = inputs
            reached, _, _ = env.step_state(state, action)
            state, ts = env.step(state, action, step_key)
            return state, (ts, reached, state.step)

        keys = jax.random.split(key, EPISODE_LENGTH)
        return jax.lax.scan(body, state, (episode_actions, keys))[1]

    keys = jax.random.split(jax.random.key(seed), actions.shape[0])
    return jax.jit(jax.vmap(episode))(start, jnp.asarray(actions), keys)


def make_pair(task: str, **options):
    kwargs = dict(
        continuous_actions=True, max_cycles=EPISODE_LENGTH, local_ratio=options.get("local_ratio", 0.5)
    )
    if task == "navigation":
        env = Navigation(**options)
        par_env = simple_spread_v3.parallel_env(N=env.n_agents, **kwargs)
    else:
        env = Reference(**options)
        par_env = simple_reference_v3.parallel_env(**kwargs)
    par_env.task = task
    return env, par_env


def check_parity(task: str, n_episodes: int, seed: int, **options):
    env, par_env = make_pair(task, **options)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        start, ref = run_mpe2(par_env, n_episodes, env.act_dim, seed)
    ts, reached, state_step = run_jax(env, start, ref["actions"], seed)
    obs_size = env.obs_sizes[0]

    np.testing.assert_allclose(
        np.asarray(jax.vmap(env.observe)(start))[..., :obs_size], ref["obs0"], atol=ATOL
    )
    np.testing.assert_allclose(np.asarray(ts.final_obs)[..., :obs_size], ref["obs"], atol=ATOL)
    np.testing.assert_allclose(np.asarray(ts.final_global_state), ref["state"], atol=ATOL)
    np.testing.assert_allclose(np.asarray(ts.info["agent_rewards"]), ref["rewards"], atol=ATOL)
    np.testing.assert_allclose(np.asarray(ts.reward), ref["rewards"].mean(-1), atol=ATOL)
    np.testing.assert_allclose(np.asarray(reached.agent_pos), ref["pos"], atol=ATOL)
    np.testing.assert_allclose(np.asarray(reached.agent_vel), ref["vel"], atol=ATOL)

    # Episodes end after exactly 25 steps in both: truncation (never termination) at the last step only,
    # and the JAX env auto-resets there while keeping the reached observation in final_obs.
    expected_trunc = np.zeros((n_episodes, EPISODE_LENGTH), bool)
    expected_trunc[:, -1] = True
    assert (ref["trunc"] == expected_trunc[..., None]).all() and not ref["term"].any()
    np.testing.assert_array_equal(np.asarray(ts.truncated), expected_trunc)
    assert not np.asarray(ts.terminal).any()
    np.testing.assert_array_equal(np.asarray(state_step)[:, -1], 0)
    steps = np.broadcast_to(np.arange(1, EPISODE_LENGTH), (n_episodes, EPISODE_LENGTH - 1))
    np.testing.assert_array_equal(np.asarray(state_step)[:, :-1], steps)
    assert not np.allclose(np.asarray(ts.obs)[:, -1], np.asarray(ts.final_obs)[:, -1])
    np.testing.assert_array_equal(np.asarray(ts.obs)[:, :-1], np.asarray(ts.final_obs)[:, :-1])
    return ref


def test_navigation_parity_200_episodes():
    ref = check_parity("navigation", 200, seed=1)
    # the collision term must actually be exercised, or the contact physics went untested
    assert (ref["rewards"] != ref["rewards"][..., :1]).any()


def test_reference_parity_200_episodes():
    ref = check_parity("reference", 200, seed=2)
    # comm is visible to the other agent one step later
    assert np.abs(ref["obs"][:, :, :, -10:]).sum() > 0


@pytest.mark.parametrize(
    "task,options", [("navigation", dict(n_agents=4, local_ratio=0.2)), ("reference", dict(local_ratio=0.9))]
)
def test_parity_other_options(task, options):
    check_parity(task, 20, seed=3, **options)
