"""Hand-checked behaviour of envs.mpe: sparse and dense rewards on hand-built states, action and comm mapping,
contact physics, observation index table, spec, option validation, registry, batching and auto-reset."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.mpe import Navigation, NavigationState, Reference, ReferenceState, world

pytestmark = pytest.mark.compile_fast  # tests/conftest.py: most XLA optimisations off


def nav_state(agent_pos, landmark_pos, agent_vel=None) -> NavigationState:
    agent_pos = jnp.asarray(agent_pos, jnp.float32)
    n = agent_pos.shape[0]
    return NavigationState(
        agent_pos=agent_pos,
        agent_vel=jnp.zeros((n, 2)) if agent_vel is None else jnp.asarray(agent_vel, jnp.float32),
        landmark_pos=jnp.asarray(landmark_pos, jnp.float32),
        comm=jnp.zeros((n, 2)),
        step=jnp.zeros((), jnp.int32),
    )


def ref_state(agent_pos, landmark_pos, goal_landmark, comm=None) -> ReferenceState:
    return ReferenceState(
        agent_pos=jnp.asarray(agent_pos, jnp.float32),
        agent_vel=jnp.zeros((2, 2)),
        landmark_pos=jnp.asarray(landmark_pos, jnp.float32),
        comm=jnp.zeros((2, 10)) if comm is None else jnp.asarray(comm, jnp.float32),
        goal_landmark=jnp.asarray(goal_landmark, jnp.int32),
        step=jnp.zeros((), jnp.int32),
    )


def still_actions(env) -> jax.Array:
    """Zero in [-1, 1] is 0.5 on every mpe2 entry: no control force."""
    return jnp.zeros((env.n_agents, env.act_dim))


LANDMARKS = [[-0.8, 0.0], [0.0, 0.0], [0.8, 0.0]]


# ----- Navigation sparse reward -----
@pytest.mark.parametrize(
    "agent_pos,expected,covered,pairs",
    [
        ([[-0.75, 0.0], [0.0, 0.05], [0.8, -0.09]], 1.0, 3, 0),  # every landmark covered, no contact
        ([[-0.75, 0.0], [0.0, 0.05], [0.8, -0.11]], 0.0, 2, 0),  # third agent just outside the radius
        ([[-0.75, 0.0], [-0.5, 0.0], [0.5, 0.5]], -1.0, 1, 1),  # agents 0 and 1 0.25 apart: one pair
        ([[0.0, 0.0], [0.1, 0.0], [0.0, 0.1]], -3.0, 1, 3),  # all three overlap: three pairs
    ],
)
def test_navigation_sparse_reward(agent_pos, expected, covered, pairs):
    env = Navigation(reward="sparse", cover_radius=0.1)
    state = nav_state(agent_pos, LANDMARKS)
    assert float(env.sparse_reward(state)) == expected
    assert int(env.covered_landmarks(state)) == covered and int(env.colliding_pairs(state)) == pairs
    # through step: with zero velocity the positions do not move during the first step (v3 order)
    _, ts = env.step(state, still_actions(env), jax.random.key(0))
    assert float(ts.reward) == expected
    np.testing.assert_array_equal(ts.info["agent_rewards"], np.full(3, expected, np.float32))


def test_navigation_sparse_covered_and_colliding():
    landmarks = [[0.0, 0.0], [0.2, 0.0], [0.9, 0.9]]
    state = nav_state([[0.0, 0.0], [0.2, 0.0], [0.9, 0.9]], landmarks)
    assert float(Navigation(reward="sparse", cover_radius=0.1).sparse_reward(state)) == 0.0  # +1 - 1 pair


def test_navigation_cover_radius_option():
    state = nav_state([[-0.8, 0.15], [0.0, 0.0], [0.8, 0.0]], LANDMARKS)
    assert float(Navigation(reward="sparse", cover_radius=0.1).sparse_reward(state)) == 0.0
    assert float(Navigation(reward="sparse", cover_radius=0.2).sparse_reward(state)) == 1.0


def test_navigation_calibrated_default_is_all_landmarks_within_0_3():
    """The calibrated default (experiments/calibrate_sparse.py's rule): every landmark within 0.3."""
    env = Navigation(reward="sparse")
    assert (env.sparse_credit, env.cover_radius) == ("all", 0.3)
    # first agent 0.29 from its landmark: covered at 0.3; 0.31: not
    assert float(env.sparse_reward(nav_state([[-0.8, 0.29], [0.0, 0.0], [0.8, 0.0]], LANDMARKS))) == 1.0
    assert float(env.sparse_reward(nav_state([[-0.8, 0.31], [0.0, 0.0], [0.8, 0.0]], LANDMARKS))) == 0.0


@pytest.mark.parametrize(
    "agent_pos,expected",
    [
        ([[-0.75, 0.0], [0.0, 0.05], [0.8, -0.09]], 3.0),  # three landmarks covered
        ([[-0.75, 0.0], [0.0, 0.05], [0.8, -0.11]], 2.0),  # the third just outside 0.1
        ([[-0.75, 0.0], [-0.5, 0.0], [0.5, 0.5]], 0.0),  # one covered, agents 0 and 1 collide: 1 - 1
        ([[0.0, 0.0], [0.1, 0.0], [0.0, 0.1]], -2.0),  # one covered (the middle one), three pairs
    ],
)
def test_navigation_per_landmark_credit(agent_pos, expected):
    """sparse_credit="landmark": +1 per covered landmark per step, minus 1 per colliding pair."""
    env = Navigation(reward="sparse", sparse_credit="landmark", cover_radius=0.1)
    state = nav_state(agent_pos, LANDMARKS)
    assert float(env.sparse_reward(state)) == expected
    _, ts = env.step(state, still_actions(env), jax.random.key(0))
    assert float(ts.reward) == expected


# ----- dense rewards, worked out by hand -----
def test_navigation_dense_reward():
    env = Navigation()
    landmarks = [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]
    # nearest-agent distances 0, 0, 0.5 -> global -0.5; no contact -> each agent 0.5 * -0.5
    state = nav_state([[0.0, 0.0], [1.0, 0.0], [0.0, 0.5]], landmarks)
    np.testing.assert_allclose(env.dense_agent_rewards(state), [-0.25, -0.25, -0.25], atol=1e-6)
    # agent 1 at (0.2, 0) overlaps agent 0: global -(0 + 0.8 + 0.5) = -1.3; local -1 for agents 0 and 1
    state = nav_state([[0.0, 0.0], [0.2, 0.0], [0.0, 0.5]], landmarks)
    np.testing.assert_allclose(env.dense_agent_rewards(state), [-1.15, -1.15, -0.65], atol=1e-6)
    np.testing.assert_allclose(env.reward(state), np.mean([-1.15, -1.15, -0.65]), atol=1e-6)
    np.testing.assert_allclose(Navigation(local_ratio=0.0).dense_agent_rewards(state), [-1.3] * 3, atol=1e-6)


def test_reference_dense_reward():
    env = Reference()
    landmarks = [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]
    # agent 0's goal_b is landmark 1: agent 1 (at (1, 0.3)) is 0.3 from it; agent 1's goal_b is landmark 2:
    # agent 0 (at (0, 0)) is 1.0 from it.  L = [-0.3, -1.0], mean -0.65.
    state = ref_state([[0.0, 0.0], [1.0, 0.3]], landmarks, [1, 2])
    np.testing.assert_allclose(env.dense_agent_rewards(state), [-0.475, -0.825], atol=1e-6)
    np.testing.assert_allclose(env.reward(state), -0.65, atol=1e-6)


# ----- Reference sparse reward: each agent's target is the landmark only the other agent sees -----
@pytest.mark.parametrize(
    "agent_pos,expected",
    [
        (
            [[0.8, 0.05], [-0.8, -0.05]],
            1.0,
        ),  # agent 0 at landmark 2 (agent 1's goal_b), agent 1 at landmark 0
        ([[-0.8, 0.0], [0.8, 0.0]], 0.0),  # each at the landmark whose colour it sees itself: wrong reading
        ([[0.8, 0.0], [0.0, 0.0]], 0.0),  # only agent 0 at its target
        ([[0.8, 0.09], [-0.8, 0.0]], 1.0),  # just inside the radius
        ([[0.8, 0.11], [-0.8, 0.0]], 0.0),  # just outside
    ],
)
def test_reference_sparse_reward(agent_pos, expected):
    env = Reference(reward="sparse", goal_radius=0.1)
    state = ref_state(agent_pos, LANDMARKS, goal_landmark=[0, 2])
    assert float(env.sparse_reward(state)) == expected
    _, ts = env.step(state, still_actions(env), jax.random.key(0))
    assert float(ts.reward) == expected


def test_reference_goal_radius_option():
    state = ref_state([[0.8, 0.15], [-0.8, 0.0]], LANDMARKS, goal_landmark=[0, 2])
    assert float(Reference(reward="sparse", goal_radius=0.1).sparse_reward(state)) == 0.0
    assert float(Reference(reward="sparse", goal_radius=0.2).sparse_reward(state)) == 1.0


def test_reference_calibrated_default_and_per_agent_credit():
    """Default: both agents within 0.3 of their targets; "agent": +1 per agent at its target."""
    env = Reference(reward="sparse")
    assert (env.sparse_credit, env.goal_radius) == ("all", 0.3)
    both = ref_state([[0.8, 0.29], [-0.8, 0.0]], LANDMARKS, goal_landmark=[0, 2])
    one = ref_state([[0.8, 0.31], [-0.8, 0.0]], LANDMARKS, goal_landmark=[0, 2])
    assert float(env.sparse_reward(both)) == 1.0 and float(env.sparse_reward(one)) == 0.0
    per_agent = Reference(reward="sparse", sparse_credit="agent")
    assert float(per_agent.sparse_reward(both)) == 2.0 and float(per_agent.sparse_reward(one)) == 1.0
    _, ts = per_agent.step(one, still_actions(per_agent), jax.random.key(0))
    assert float(ts.reward) == 1.0


# ----- actions, comm, physics -----
def test_action_mapping_and_integration_order():
    env = Navigation()
    state = nav_state([[-0.5, -0.5], [0.5, 0.5], [0.5, -0.5]], LANDMARKS)
    actions = jnp.zeros((3, 5)).at[0, 2].set(1.0).at[0, 1].set(-1.0)  # mpe2 [_, 0, 1, .5, .5]: +x
    actions = actions.at[1, 3].set(1.0)  # mpe2 -y entry 1 -> u_y = 5 * (0.5 - 1) = -2.5
    state, _ = env.step(state, actions, jax.random.key(0))
    np.testing.assert_allclose(state.agent_vel, [[0.5, 0.0], [0.0, -0.25], [0.0, 0.0]], atol=1e-6)
    np.testing.assert_allclose(state.agent_pos[0], [-0.5, -0.5], atol=1e-6)  # moved with the old velocity 0
    state, _ = env.step(state, still_actions(env), jax.random.key(0))
    np.testing.assert_allclose(state.agent_pos[0], [-0.45, -0.5], atol=1e-6)
    np.testing.assert_allclose(state.agent_vel[0], [0.375, 0.0], atol=1e-6)  # damping 0.25


def test_contact_force():
    # 0.2 apart with d_min 0.3: penetration ~ 0.1, force 100 * 0.1 = 10 pushing them apart
    pos = jnp.array([[0.0, 0.0], [0.2, 0.0], [5.0, 5.0]])
    force = world.contact_force(pos, np.full(3, 0.15), np.ones(3, bool))
    np.testing.assert_allclose(force, [[-10.0, 0.0], [10.0, 0.0], [0.0, 0.0]], atol=1e-4)
    assert np.all(np.asarray(world.contact_force(pos, np.full(3, 0.15), np.zeros(3, bool))) == 0.0)


def test_reference_comm_visible_next_step():
    env = Reference()
    state = ref_state([[0.0, 0.0], [0.5, 0.5]], LANDMARKS, [0, 1])
    comm0 = jnp.linspace(-1.0, 1.0, 10)
    actions = jnp.zeros((2, 15)).at[0, 5:].set(comm0)
    state, ts = env.step(state, actions, jax.random.key(0))
    np.testing.assert_allclose(ts.obs[1, 11:21], (comm0 + 1.0) / 2.0, atol=1e-6)  # agent 1 hears agent 0
    np.testing.assert_allclose(ts.obs[0, 11:21], np.full(10, 0.5), atol=1e-6)  # agent 1 said 0 -> 0.5
    np.testing.assert_allclose(ts.obs[0, 8:11], [0.75, 0.25, 0.25], atol=1e-6)  # own goal_b colour
    np.testing.assert_allclose(ts.obs[1, 8:11], [0.25, 0.75, 0.25], atol=1e-6)


# ----- spec, observation index table, options, registry -----
def test_spec_attributes():
    nav, ref = Navigation(), Reference()
    assert (nav.name, nav.reward_type, nav.n_agents, nav.obs_sizes, nav.act_sizes, nav.state_dim) == (
        "navigation",
        "dense",
        3,
        (18, 18, 18),
        (5, 5, 5),
        54,
    )
    assert (ref.name, ref.n_agents, ref.obs_sizes, ref.act_sizes, ref.state_dim) == (
        "reference",
        2,
        (21, 21),
        (15, 15),
        42,
    )
    assert nav.episode_length == ref.episode_length == 25
    assert nav.obs_dim == 21 and nav.act_dim == 5 and ref.obs_dim == 23 and ref.act_dim == 15
    assert nav.obs_index.shape == (3, 18) and ref.obs_index.shape == (2, 21)
    n4 = Navigation(n_agents=4)
    assert n4.obs_sizes == (24,) * 4 and n4.state_dim == 96


def random_states(env, key, n=64):
    """Fresh states with random velocities and comm added, so that every observation entry is nonzero."""
    reset_key, vel_key, comm_key = jax.random.split(key, 3)
    state = jax.vmap(env.reset_state)(jax.random.split(reset_key, n))
    vel = jax.random.normal(vel_key, state.agent_vel.shape)
    return state.replace(agent_vel=vel, comm=jax.random.uniform(comm_key, state.comm.shape))


@pytest.mark.parametrize(
    "env", [Navigation(), Navigation(n_agents=5), Reference()], ids=["nav3", "nav5", "ref"]
)
def test_obs_from_global_matches_observe(env):
    state = random_states(env, jax.random.key(3))
    obs = jax.vmap(env.observe)(state)
    gstate = jax.vmap(env.global_state)(state)
    assert gstate.shape == (64, env.state_dim)
    np.testing.assert_array_equal(env.obs_from_global(gstate), obs)
    assert np.abs(np.asarray(state.agent_vel)).max() > 0


@pytest.mark.parametrize(
    "cls,options,name",
    [
        (Navigation, dict(n_agents=1), "n_agents"),
        (Navigation, dict(n_agents=2.5), "n_agents"),
        (Navigation, dict(cover_radius=0.0), "cover_radius"),
        (Navigation, dict(cover_radius=float("nan")), "cover_radius"),
        (Navigation, dict(local_ratio=1.5), "local_ratio"),
        (Navigation, dict(episode_length=0), "episode_length"),
        (Navigation, dict(reward="shaped"), "reward"),
        (Reference, dict(goal_radius=-0.1), "goal_radius"),
        (Reference, dict(local_ratio=-0.1), "local_ratio"),
        (Reference, dict(episode_length=True), "episode_length"),
    ],
)
def test_bad_options_raise(cls, options, name):
    with pytest.raises(ValueError, match=name):
        cls(**options)


def test_bad_sparse_credit_names_the_allowed_values():
    with pytest.raises(ValueError, match=r"^navigation: sparse_credit='half' must be one of: all, landmark$"):
        envs.make("navigation", reward="sparse", sparse_credit="half")
    with pytest.raises(ValueError, match=r"^reference: sparse_credit='landmark' must be one of: all, agent$"):
        envs.make("reference", reward="sparse", sparse_credit="landmark")


def test_registry():
    env = envs.make("navigation", reward="sparse")
    assert isinstance(env, Navigation) and env.reward_type == "sparse"
    env = envs.make("reference", reward="sparse", goal_radius=0.2)
    assert isinstance(env, Reference) and env.goal_radius == 0.2
    assert set(envs.env_options("navigation")) == {
        "n_agents",
        "cover_radius",
        "sparse_credit",
        "local_ratio",
        "episode_length",
    }
    with pytest.raises(ValueError, match="cover_radius"):
        envs.make("reference", cover_radius=0.1)


# ----- batching, reset distribution, episodes -----
@pytest.mark.parametrize("name", ["navigation", "reference"])
def test_jit_vmap_batch(name):
    env = envs.make(name)
    keys = jax.random.split(jax.random.key(0), 8)
    state, ts = jax.jit(jax.vmap(env.reset))(keys)
    actions = jax.vmap(env.random_actions)(keys)
    state, ts2 = jax.jit(jax.vmap(env.step))(state, actions, keys)
    assert ts2.obs.shape == (8, env.n_agents, env.obs_dim) and ts2.global_state.shape == (8, env.state_dim)
    assert ts2.reward.shape == (8,) and ts2.info["agent_rewards"].shape == (8, env.n_agents)
    assert jax.tree.map(jnp.shape, ts.info).keys() == ts2.info.keys()
    np.testing.assert_allclose(ts2.reward, ts2.info["agent_rewards"].mean(-1), atol=1e-6)
    assert (np.asarray(state.step) == 1).all()


def test_reset_distribution():
    state = jax.vmap(Reference().reset_state)(jax.random.split(jax.random.key(1), 3000))
    for pos in (state.agent_pos, state.landmark_pos):
        assert np.abs(np.asarray(pos)).max() <= 1.0 and abs(float(pos.mean())) < 0.05
        assert abs(float(jnp.abs(pos).mean()) - 0.5) < 0.02  # uniform on [-1, 1]
    assert not np.asarray(state.agent_vel).any() and not np.asarray(state.comm).any()
    counts = np.bincount(np.asarray(state.goal_landmark).ravel(), minlength=3)
    assert counts.shape == (3,) and (np.abs(counts / counts.sum() - 1 / 3) < 0.03).all()
    assert (np.asarray(state.goal_landmark[:, 0]) != np.asarray(state.goal_landmark[:, 1])).mean() > 0.6


@pytest.mark.parametrize(
    "env", [Navigation(), Reference(), Navigation(episode_length=5)], ids=["nav", "ref", "nav5"]
)
def test_auto_reset_keeps_final_obs(env):
    """`step` auto-resets at the time limit and keeps the reached state's observation as `final_obs`;
    `step_with_final` is the same step and also returns that reached state."""

    def body(state, key):
        act_key, step_key = jax.random.split(key)
        actions = env.random_actions(act_key)
        reached, _, _ = env.step_state(state, actions)
        next_state, ts = env.step(state, actions, step_key)
        same = env.step_with_final(state, actions, step_key)
        reached_obs, next_obs = env.observe(reached), env.observe(next_state)
        out = (ts, reached_obs, next_obs, next_state.step, (next_state, ts), same)
        return next_state, out

    state, _ = env.reset(jax.random.key(0))
    n_steps = 2 * env.episode_length
    _, (ts, reached_obs, next_obs, steps, stepped, (*same, final)) = jax.jit(
        lambda s: jax.lax.scan(body, s, jax.random.split(jax.random.key(1), n_steps))
    )(state)
    done = np.zeros(n_steps, bool)
    done[env.episode_length - 1 :: env.episode_length] = True
    np.testing.assert_array_equal(ts.truncated, done)
    assert not np.asarray(ts.terminal).any()
    # equal up to float rounding: XLA may fuse the two traced copies of the physics differently
    np.testing.assert_allclose(ts.final_obs, reached_obs, atol=1e-6)
    chex.assert_trees_all_equal(tuple(same), stepped)  # step_with_final's step is step's
    np.testing.assert_allclose(jax.vmap(env.observe)(final), ts.final_obs, atol=1e-6)
    np.testing.assert_array_equal(final.step, np.arange(n_steps) % env.episode_length + 1)
    np.testing.assert_allclose(ts.obs, next_obs, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(steps)[done], 0)
    assert not np.allclose(ts.obs[done], ts.final_obs[done])
    np.testing.assert_array_equal(ts.obs[~done], ts.final_obs[~done])
