"""Behaviour of the MJX multi-agent MuJoCo envs: spec, options, rewards, termination, truncation, vmap.

Rewards and terminations are checked by hand at placed states. Each env's jitted function is built once
(module-level cache), since MJX compilation on CPU takes 10-35 s per env.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.mamujoco import envs as mamujoco_envs
from envs.mamujoco import graph
from tests import fast_compile

NAMES = ["halfcheetah_2x3", "halfcheetah_6x1", "hopper_3x1", "humanoid_17x1", "reacher4_2x1"]
LOCOMOTION = NAMES[:4]
# name -> (obs_sizes (None: checked elsewhere), act_sizes, state_dim, episode_length, env dt)
SPEC = {
    "halfcheetah_2x3": ((12, 12), (3, 3), 17, 1000, 0.05),
    "halfcheetah_6x1": ((9, 9, 8, 9, 9, 8), (1,) * 6, 17, 1000, 0.05),
    "hopper_3x1": ((8, 9, 8), (1, 1, 1), 11, 1000, 0.008),
    "humanoid_17x1": (None, (1,) * 17, 348, 1000, 0.015),
    "reacher4_2x1": ((19, 19), (1, 1), 20, 50, 0.02),
}


# (solver_iterations, ls_iterations) each env gets by default (envs/mamujoco/README.md, "Solver options")
DEFAULT_SOLVER = {
    "halfcheetah_2x3": (4, 2),
    "halfcheetah_6x1": (4, 2),
    "hopper_3x1": (4, 2),
    "humanoid_17x1": (8, 2),
    "reacher4_2x1": (2, 2),
}


@functools.cache
def env(name: str, reward: str = "dense", **options):
    return envs.make(name, reward, **options)


@functools.cache
def jitted(name: str, reward: str, method: str, vmapped: bool = False, **options):
    fn = getattr(env(name, reward, **options), method)
    return fast_compile.jit(jax.vmap(fn) if vmapped else fn)


# ----- spec and options -----
@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("reward", ["dense", "sparse"])
def test_make_builds_every_env_with_the_spec_sizes(name, reward):
    e = env(name, reward)
    obs_sizes, act_sizes, state_dim, episode_length, dt = SPEC[name]
    assert e.name == name and e.reward_type == reward
    if obs_sizes is not None:
        assert e.obs_sizes == obs_sizes
    assert e.act_sizes == act_sizes and e.n_agents == len(act_sizes)
    # sparse locomotion appends the progress x - x_init to the global state (Reacher4's touched flags are in)
    state_dim += reward == "sparse" and name in LOCOMOTION
    assert e.state_dim == state_dim and e.episode_length == episode_length
    assert math.isclose(e.dt, dt)
    assert e.obs_index.shape == (e.n_agents, max(e.obs_sizes))
    # every index points into the global state (JAX gathers would silently clamp an off-by-one)
    for i, size in enumerate(e.obs_sizes):
        assert np.all((e.obs_index[i, :size] >= 0) & (e.obs_index[i, :size] < e.state_dim))
        assert np.all(e.obs_index[i, size:] == -1)


def test_humanoid_agents_see_their_body_and_kinematic_neighbours():
    e = env("humanoid_17x1")
    sizes = dict(zip((part[0] for part in e.partition), e.obs_sizes, strict=True))
    # own qpos, qvel, qfrc_actuator (3) + body cinert, cvel, cfrc_ext (22) + neighbour qpos + root 11
    assert sizes["abdomen_x"] == 25 + 8 + 11  # abdomen_y, abdomen_z and the six hip joints
    assert sizes["right_knee"] == 25 + 3 + 11  # the three right hip joints
    assert sizes["right_elbow"] == 25 + 2 + 11  # the two right shoulder joints
    assert sizes["right_hip_x"] == 25 + 4 + 11  # two other hip joints, abdomen_x, knee


@pytest.mark.parametrize(
    "name,options,match",
    [
        ("halfcheetah_2x3", {"episode_length": 0}, "episode_length=0"),
        ("halfcheetah_6x1", {"forward_distance": -1.0}, "forward_distance=-1.0"),
        ("hopper_3x1", {"healthy_z_range": (1.0, 0.5)}, r"healthy_z_range=\(1.0, 0.5\)"),
        ("hopper_3x1", {"terminate_when_unhealthy": "yes"}, "terminate_when_unhealthy='yes'"),
        ("humanoid_17x1", {"ctrl_cost_weight": -0.1}, "ctrl_cost_weight=-0.1"),
        ("reacher4_2x1", {"touch_radius": 0.0}, "touch_radius=0.0"),
        ("reacher4_2x1", {"target_radius": 0.5}, r"target_radius=0.5 must be a number in \(0.0, 0.21\]"),
        ("reacher4_2x1", {"colour": "red"}, "unknown option"),
        ("halfcheetah_2x3", {"solver_iterations": -1}, "solver_iterations=-1 must be an integer >= 0"),
        ("humanoid_17x1", {"ls_iterations": 2.5}, "ls_iterations=2.5 must be an integer >= 0"),
        ("hopper_3x1", {"solver_iterations": None}, "solver_iterations=None must be an integer >= 0"),
    ],
)
def test_options_are_validated_eagerly(name, options, match):
    with pytest.raises(ValueError, match=match):
        envs.make(name, **options)


@pytest.mark.parametrize("name", ["halfcheetah_6x1", "hopper_3x1", "humanoid_17x1", "reacher4_2x1"])
def test_solver_options_reach_the_mj_model_and_the_mjx_model(name):
    capped = envs.make(name, solver_iterations=3, ls_iterations=2)
    for m in (capped.mj_model.opt, capped.model.opt):
        assert (m.iterations, m.ls_iterations) == (3, 2)
    # the defaults are each task's measured caps (DEFAULT_SOLVER, tests/envs/test_mamujoco_parity.py holds
    # them to C stepping of the asset's own solver) and are what env_options lists
    default, options = envs.make(name), envs.env_options(name)
    assert (options["solver_iterations"], options["ls_iterations"]) == DEFAULT_SOLVER[name]
    for m in (default.mj_model.opt, default.model.opt):
        assert (m.iterations, m.ls_iterations) == DEFAULT_SOLVER[name]
    # 0 (ASSET_SOLVER) keeps the asset's values (humanoid's asset sets 8 iterations; MuJoCo's: 100 / 50)
    asset = envs.make(name, solver_iterations=0, ls_iterations=0)
    expected = (8, 50) if name == "humanoid_17x1" else (100, 50)
    for m in (asset.mj_model.opt, asset.model.opt):
        assert (m.iterations, m.ls_iterations) == expected


def test_bad_reward_type_is_rejected_by_the_class_too():
    with pytest.raises(ValueError, match="reward='shaped'"):
        mamujoco_envs.Hopper3x1(reward="shaped")


# ----- observations -----
def random_state_args(e, n: int, seed: int):
    rng = np.random.default_rng(seed)
    qpos = e.mj_model.qpos0 + rng.uniform(-0.5, 0.5, (n, e.mj_model.nq))
    qvel = rng.normal(0.0, 5.0, (n, e.mj_model.nv))
    return jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32)


@functools.cache
def observe_pair(name: str, reward: str = "dense"):
    e = env(name, reward)

    def f(qpos, qvel, touched, x_init):
        if name.startswith("reacher4"):
            state = e.state_from(qpos, qvel, touched)
        else:
            state = e.state_from(qpos, qvel, x_init)
        return e.observe(state), e.obs_from_global(e.global_state(state))

    return fast_compile.jit(jax.vmap(f))


@pytest.mark.parametrize("reward", ["dense", "sparse"])
@pytest.mark.parametrize("name", NAMES)
def test_obs_from_global_equals_observe_at_random_states(name, reward):
    e = env(name, reward)
    qpos, qvel = random_state_args(e, 5, seed=0)
    touched = jax.random.bernoulli(jax.random.PRNGKey(0), 0.5, (5, 4))
    x_init = jax.random.uniform(jax.random.PRNGKey(1), (5,), minval=-20.0, maxval=20.0)
    observed, rebuilt = observe_pair(name, reward)(qpos, qvel, touched, x_init)
    assert observed.shape == (5, e.n_agents, e.obs_dim)
    np.testing.assert_array_equal(np.asarray(observed), np.asarray(rebuilt))
    assert np.all(np.isfinite(np.asarray(observed)))


@pytest.mark.parametrize("name,qvel_dist", [("halfcheetah_2x3", "normal"), ("hopper_3x1", "uniform")])
def test_reset_noise_follows_gymnasium_v5(name, qvel_dist):
    e = env(name)
    keys = jax.random.split(jax.random.PRNGKey(1), 2000)
    states = jitted(name, "dense", "reset_state", True)(keys)
    s = e.reset_noise_scale
    qpos_noise = np.asarray(states.data.qpos) - e.mj_model.qpos0
    qvel = np.asarray(states.data.qvel)
    assert np.all(np.abs(qpos_noise) <= s + 1e-6) and math.isclose(
        qpos_noise.std(), s / math.sqrt(3), rel_tol=0.05
    )
    if qvel_dist == "normal":  # half_cheetah_v5: s * N(0, 1)
        assert math.isclose(qvel.std(), s, rel_tol=0.05) and np.abs(qvel).max() > s
    else:
        assert np.all(np.abs(qvel) <= s + 1e-6)
    assert np.all(np.asarray(states.step) == 0)
    np.testing.assert_allclose(np.asarray(states.x_init), np.asarray(states.data.qpos[:, 0]))


# ----- rewards, termination, truncation -----
def test_halfcheetah_dense_reward_truncation_autoreset_and_vmap():
    e = env("halfcheetah_2x3", episode_length=3)
    reset = jitted("halfcheetah_2x3", "dense", "reset", True, episode_length=3)
    step = jitted("halfcheetah_2x3", "dense", "step", True, episode_length=3)
    batch = 2
    state, ts = reset(jax.random.split(jax.random.PRNGKey(2), batch))
    actions = jnp.stack([jnp.full((2, 3), 0.5), jnp.full((2, 3), -0.25)])
    ctrl_cost = 0.1 * np.sum(np.square(np.asarray(actions)), axis=(1, 2))
    for t in range(1, 5):
        x_before = np.asarray(state.data.qpos[:, 0])
        state, ts = step(state, actions, jax.random.split(jax.random.PRNGKey(10 + t), batch))
        x_after = np.asarray(ts.info["x_position"])
        np.testing.assert_allclose(
            np.asarray(ts.reward), (x_after - x_before) / 0.05 - ctrl_cost, rtol=1e-4, atol=1e-4
        )
        assert not np.any(ts.terminal)
        truncated = t == 3
        assert np.all(np.asarray(ts.truncated) == truncated)
        assert np.all(np.asarray(state.step) == (0 if truncated else t % 3))
        if truncated:  # auto-reset: obs of the new episode, final_obs of the reached state
            assert not np.allclose(np.asarray(ts.obs), np.asarray(ts.final_obs))
            np.testing.assert_allclose(  # two programs: float32 rounding apart
                np.asarray(ts.global_state), np.asarray(jax.vmap(e.global_state)(state)), rtol=1e-6
            )
        else:
            np.testing.assert_array_equal(np.asarray(ts.obs), np.asarray(ts.final_obs))


def test_halfcheetah_sparse_reward_is_one_beyond_forward_distance():
    e = env("halfcheetah_2x3", "sparse")
    step = jitted("halfcheetah_2x3", "sparse", "step_state")
    actions = jnp.full((2, 3), 0.5)
    ctrl_cost = 0.1 * 6 * 0.25
    for x, x_init, expected in [
        (15.5, 0.0, 1.0 - ctrl_cost),
        (14.5, 0.0, -ctrl_cost),
        (15.5, 0.6, -ctrl_cost),
    ]:
        qpos = np.array(e.mj_model.qpos0, np.float32)
        qpos[0] = x
        state = jitted("halfcheetah_2x3", "sparse", "state_from")(
            qpos, np.zeros(e.mj_model.nv, np.float32), x_init
        )
        next_state, reward, terminal = step(state, actions)
        assert math.isclose(float(reward), expected, abs_tol=1e-6), (x, x_init, float(reward))
        assert not bool(terminal) and int(next_state.step) == 1
        progress = float(next_state.data.qpos[0]) - x_init
        assert math.isclose(float(e.info(next_state)["x_progress"]), progress, abs_tol=1e-5)


# ----- sparse rewards: the progress x - x_init is part of the global state -----
SPARSE_BATCH, SPARSE_STEPS = 8, 10


@functools.cache
def sparse_rollout(name: str):
    """jit(states, actions [T, B, ...], keys [T, B]) -> (rewards [T, B], final global states [T, B, D],
    terminal [T, B], truncated [T, B], the step counters after each step [T, B]). One program per env
    serves the sparse-reward and the termination tests (an MJX step compiles in 6-18 s on CPU)."""
    step = jax.vmap(env(name, "sparse").step)

    def body(states, xs):
        states, ts = step(states, *xs)
        return states, (ts.reward, ts.final_global_state, ts.terminal, ts.truncated, states.step)

    return fast_compile.jit(lambda states, actions, keys: jax.lax.scan(body, states, (actions, keys))[1])


def sparse_start(name: str, x_init_shift):
    """SPARSE_BATCH reset states (all the same when the keys are) with x_init moved by `x_init_shift`."""
    states = jitted(name, "sparse", "reset_state", True)(
        jax.random.split(jax.random.PRNGKey(20), SPARSE_BATCH)
    )
    return states.replace(x_init=states.x_init + x_init_shift)


def sparse_inputs(e, seed: int, same_for_all: bool = False):
    n = 1 if same_for_all else SPARSE_BATCH
    action_keys = jax.random.split(jax.random.PRNGKey(seed), SPARSE_STEPS * n)
    actions = jax.vmap(e.random_actions)(action_keys).reshape(SPARSE_STEPS, n, e.n_agents, e.act_dim)
    actions = jnp.broadcast_to(actions, (SPARSE_STEPS, SPARSE_BATCH, e.n_agents, e.act_dim))
    keys = jax.random.split(jax.random.PRNGKey(seed + 1), SPARSE_STEPS * SPARSE_BATCH)
    return actions, keys.reshape(SPARSE_STEPS, SPARSE_BATCH, -1)


@pytest.mark.parametrize("name", LOCOMOTION)
def test_sparse_reward_is_a_function_of_the_reached_global_state_and_the_action(name):
    """What a critic can learn: r = 1[progress entry of the reached global state > d] - ctrl_cost(action)."""
    e = env(name, "sparse")
    d = e.forward_distance
    assert e.layout.position(("progress", 0, 0)) == e.state_dim - 1
    # x_init placed so that every rollout starts within 0.05 of the threshold, on either side of it
    states = sparse_start(name, -d + jnp.linspace(-0.05, 0.05, SPARSE_BATCH))
    actions, keys = sparse_inputs(e, seed=21)
    rewards, final_gs = (np.asarray(x) for x in sparse_rollout(name)(states, actions, keys)[:2])
    ctrl = np.asarray(jax.vmap(jax.vmap(e.ctrl_from_actions))(actions))
    ctrl_cost = e.ctrl_cost_weight * np.sum(np.square(ctrl), axis=-1)
    progressed = final_gs[..., -1] > d
    np.testing.assert_allclose(rewards, progressed.astype(np.float32) - ctrl_cost, rtol=0, atol=1e-6)
    assert progressed.any() and not progressed.all()


@pytest.mark.parametrize("name", LOCOMOTION)
def test_sparse_reward_and_global_state_see_x_init_where_the_dense_state_is_the_same(name):
    e, dense = env(name, "sparse"), env(name)
    d = e.forward_distance
    # one physics state (same reset key) and the same actions everywhere; origins 0.5 beyond / short of d
    far = np.arange(SPARSE_BATCH) % 2 == 0
    states = jitted(name, "sparse", "reset_state", True)(jnp.stack([jax.random.PRNGKey(22)] * SPARSE_BATCH))
    states = states.replace(x_init=states.x_init - d + jnp.where(far, -0.5, 0.5))
    dense_gs = np.asarray(jax.vmap(dense.global_state)(states))
    sparse_gs = np.asarray(jax.vmap(e.global_state)(states))
    np.testing.assert_array_equal(dense_gs, np.broadcast_to(dense_gs[0], dense_gs.shape))
    np.testing.assert_array_equal(sparse_gs[:, :-1], dense_gs)
    assert np.all(sparse_gs[far, -1] > d) and np.all(sparse_gs[~far, -1] < d)
    actions, keys = sparse_inputs(e, seed=23, same_for_all=True)
    rewards, final_gs = (np.asarray(x) for x in sparse_rollout(name)(states, actions, keys)[:2])
    np.testing.assert_allclose(rewards[0, far] - rewards[0, ~far], 1.0, atol=1e-6)
    np.testing.assert_array_equal(final_gs[0, far, :-1], final_gs[0, ~far, :-1])
    np.testing.assert_allclose(final_gs[0, far, -1] - final_gs[0, ~far, -1], 1.0, atol=1e-5)


@functools.cache
def both_global_states(name: str):
    sparse, dense = env(name, "sparse"), env(name)

    def f(qpos, qvel, x_init):
        state = sparse.state_from(qpos, qvel, x_init)
        return sparse.global_state(state), dense.global_state(state)

    return fast_compile.jit(jax.vmap(f))


@pytest.mark.parametrize("name", LOCOMOTION)
def test_sparse_global_state_is_the_dense_one_then_x_minus_x_init(name):
    e = env(name, "sparse")
    qpos, qvel = random_state_args(e, 5, seed=24)
    x_init = jax.random.uniform(jax.random.PRNGKey(25), (5,), minval=-20.0, maxval=20.0)
    sparse_gs, dense_gs = (np.asarray(x) for x in both_global_states(name)(qpos, qvel, x_init))
    assert sparse_gs.shape == (5, env(name).state_dim + 1) == (5, e.state_dim)
    np.testing.assert_array_equal(sparse_gs[:, :-1], dense_gs)
    x = np.asarray(qpos)[:, graph.joint(e.mj_model, e.x_joint).qpos]  # root x (humanoid: qpos[0])
    np.testing.assert_allclose(sparse_gs[:, -1], x - np.asarray(x_init), rtol=0, atol=1e-5)
    np.testing.assert_array_equal(e.obs_index, env(name).obs_index)  # agent observations unchanged


def placed_states(name: str, placements):
    """SPARSE_BATCH sparse-reward states at qpos0 and zero velocity, state i changed by `placements[i]`
    (qpos index -> value, or ("qvel", index) -> value), the states past the list as its last; x_init = the
    root x."""
    e = env(name, "sparse")
    qpos = np.tile(np.asarray(e.mj_model.qpos0, np.float32), (SPARSE_BATCH, 1))
    qvel = np.zeros((SPARSE_BATCH, e.mj_model.nv), np.float32)
    for i in range(SPARSE_BATCH):
        for where, value in placements[min(i, len(placements) - 1)].items():
            if isinstance(where, tuple):
                qvel[i, where[1]] = value
            else:
                qpos[i, where] = value
    return jitted(name, "sparse", "state_from", True)(qpos, qvel)


def first_step(name: str, states, action: float):
    """One step of every state with the same action on every agent, through the sparse rollout's program
    (its first step of SPARSE_STEPS): reward, progress reached (x - x_init), terminal, truncated, step
    counter after it, each [B]."""
    e = env(name, "sparse")
    # float32, not a weak type: the same program as the sparse-reward tests' random actions
    actions = jnp.full((SPARSE_STEPS, SPARSE_BATCH, e.n_agents, e.act_dim), action, jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(3), SPARSE_STEPS * SPARSE_BATCH)
    rewards, final_gs, terminal, truncated, steps = sparse_rollout(name)(
        states, actions, keys.reshape(SPARSE_STEPS, SPARSE_BATCH, -1)
    )
    return (np.asarray(x)[0] for x in (rewards, final_gs[..., -1], terminal, truncated, steps))


def test_hopper_terminates_when_unhealthy():
    """Healthy: the episode goes on. Unhealthy z (<= 0.7), angle (|.| >= 0.2) or a state entry beyond 100:
    terminal (not truncated), auto-reset, and no healthy reward (`is_healthy`, which gates the dense
    reward's healthy term; the dense reward's terms on healthy steps are Gymnasium's,
    tests/envs/test_mamujoco_parity.py). One step of the sparse rollout's program: a dense step would
    compile the whole MJX step again for this alone."""
    e = env("hopper_3x1", "sparse")
    assert e.terminate_when_unhealthy and e.healthy_reward == 1.0
    # healthy, z 0.6, angle 0.3, x velocity 150, then healthy again
    states = placed_states("hopper_3x1", [{}, {1: 0.6}, {2: 0.3}, {("qvel", 0): 150.0}, {}])
    unhealthy = np.isin(np.arange(SPARSE_BATCH), [1, 2, 3])
    healthy_now = np.asarray(jax.vmap(e.is_healthy)(states.data))
    np.testing.assert_array_equal(healthy_now, ~unhealthy)
    rewards, progress, terminal, truncated, steps = first_step("hopper_3x1", states, 0.5)
    np.testing.assert_array_equal(terminal, unhealthy)
    assert not truncated.any()
    np.testing.assert_array_equal(steps, np.where(unhealthy, 0, 1))
    # sparse: +1 past forward_distance from x_init (the root x at placement; only the 150 m/s state gets
    # there), minus ctrl_cost; no healthy reward either way
    progressed = progress > e.forward_distance
    np.testing.assert_array_equal(progressed, np.arange(SPARSE_BATCH) == 3)
    np.testing.assert_allclose(rewards, progressed - 1e-3 * 3 * 0.25, rtol=0, atol=1e-6)


def test_humanoid_terminates_when_torso_z_leaves_1_2():
    """Torso z in (1, 2): the episode goes on; above (2.1) or below (0.5, lying so that no contact holds it
    up): terminal, auto-reset. One step of the sparse rollout's program, as Hopper's."""
    e = env("humanoid_17x1", "sparse")
    assert e.terminate_when_unhealthy and tuple(e.healthy_z_range) == (1.0, 2.0)
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)  # 90 degrees about y: the feet clear the floor
    lying = {2: 0.5, 3: c, 4: 0.0, 5: s, 6: 0.0}
    states = placed_states("humanoid_17x1", [{2: 1.4}, {2: 2.1}, lying, {2: 1.4}])
    unhealthy = np.isin(np.arange(SPARSE_BATCH), [1, 2])
    np.testing.assert_array_equal(np.asarray(jax.vmap(e.is_healthy)(states.data)), ~unhealthy)
    _, _, terminal, truncated, steps = first_step("humanoid_17x1", states, 0.5)
    np.testing.assert_array_equal(terminal, unhealthy)
    assert not truncated.any()
    np.testing.assert_array_equal(steps, np.where(unhealthy, 0, 1))


# ----- Reacher4 -----
def arm_angles_reaching(e, point):
    """Two-link inverse kinematics (link lengths read from the model) putting the fingertip on `point`."""
    model = e.mj_model
    l0 = float(model.body_pos[model.body("body1").id][0])
    l1 = float(model.body_pos[model.body("fingertip").id][0])
    r2 = float(np.dot(point, point))
    q1 = math.acos((r2 - l0**2 - l1**2) / (2 * l0 * l1))
    q0 = math.atan2(point[1], point[0]) - math.atan2(l1 * math.sin(q1), l0 + l1 * math.cos(q1))
    return np.array([q0, q1], np.float32)


def test_reacher4_coverage_and_sparse_bonus_once():
    e = env("reacher4_2x1", "sparse")
    step = jitted("reacher4_2x1", "sparse", "step_state")
    place = jitted("reacher4_2x1", "sparse", "state_from")
    info = jitted("reacher4_2x1", "sparse", "info")
    zero_actions = jnp.zeros((2, 1))
    zero_qvel = np.zeros(2, np.float32)
    state = jitted("reacher4_2x1", "sparse", "reset_state")(jax.random.PRNGKey(5))
    assert float(info(state)["coverage"]) == 0.0
    # away from every target: nothing touched, no reward
    state, reward, terminal = step(state, zero_actions)
    assert float(info(state)["coverage"]) == 0.0 and float(reward) == 0.0 and not bool(terminal)
    rewards = []
    # The sparse reward needs no extra global state entry: it is a function of the touched flags of the
    # global states before and after the step, which the global state (and every agent) already has.
    touched_at = [e.layout.position(("touched", t, 0)) for t in range(4)]
    assert e.state_dim == env("reacher4_2x1").state_dim == 20
    for k, target in enumerate([*e.targets, e.targets[0]]):
        placed = place(arm_angles_reaching(e, target), zero_qvel, state.touched)
        assert float(info(placed)["min_target_distance"]) < 1e-5
        state, reward, _ = step(placed, zero_actions)  # still, so the tip stays on the target
        rewards.append(float(reward))
        reached = info(state)
        assert float(reached["coverage"]) == min(k + 1, 4) / 4
        assert int(reached["targets_touched"]) == min(k + 1, 4)
        before = np.asarray(e.global_state(placed))[touched_at] == 1.0
        after = np.asarray(e.global_state(state))[touched_at] == 1.0
        assert float(reward) == 50.0 * float(after.all() and not before.all())
    assert rewards == [0.0, 0.0, 0.0, 50.0, 0.0]


def test_reacher4_targets_sit_at_radius_and_angles_of_the_spec():
    e = env("reacher4_2x1")
    np.testing.assert_allclose(np.linalg.norm(e.targets, axis=-1), 0.15, rtol=1e-6)
    angles = np.rad2deg(np.arctan2(e.targets[:, 1], e.targets[:, 0])) % 360
    np.testing.assert_allclose(angles, [45, 135, 225, 315], atol=1e-4)
