"""Parity of the MJX multi-agent MuJoCo envs with Gymnasium-Robotics MaMuJoCo and with MuJoCo's C stepping.

Observation tests set the same qpos/qvel into MaMuJoCo's single-agent env and into ours and compare every
agent's observation (before padding) element by element. Dynamics tests run our env's step (float32 MJX)
against `mujoco.mj_step` (float64 C) on the same MjModel with the same frame skip and actions. Every jitted
function is built once per env (module-level cache), since MJX compilation on CPU takes 10-35 s.
"""

from __future__ import annotations

import functools
import math
import os
import subprocess
import sys
import warnings

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

pytest.importorskip("gymnasium_robotics")
import gymnasium  # noqa: E402
from gymnasium_robotics import mamujoco_v1  # noqa: E402
from gymnasium_robotics.envs.multiagent_mujoco import obsk  # noqa: E402

import envs  # noqa: E402
from envs.mamujoco import graph  # noqa: E402
from envs.mamujoco.base import ASSET_DIR, ASSET_SOLVER, load_model  # noqa: E402
from tests import fast_compile  # noqa: E402

MAMUJOCO = {
    "halfcheetah_2x3": ("HalfCheetah", "2x3"),
    "halfcheetah_6x1": ("HalfCheetah", "6x1"),
    "hopper_3x1": ("Hopper", "3x1"),
}
N_STATES = 6
DYN_STEPS = 100
REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
GYM_ASSETS = os.path.join(os.path.dirname(gymnasium.__file__), "envs", "mujoco", "assets")


@pytest.fixture(autouse=True, scope="module")
def _log_elsewhere(tmp_path_factory):
    """Gymnasium's half_cheetah.xml uses the deprecated settotalmass; MuJoCo logs that to ./MUJOCO_LOG.TXT."""
    cwd = os.getcwd()
    os.chdir(tmp_path_factory.mktemp("mujoco_log"))
    yield
    os.chdir(cwd)


@functools.cache
def env(name: str):
    return envs.make(name)


@functools.cache
def mamujoco(scenario: str, conf: str):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ma = mamujoco_v1.parallel_env(scenario, conf, agent_obsk=1)
    ma.reset(seed=0)
    return ma


@functools.cache
def observe_fn(name: str):
    """jit(qpos, qvel) -> (agent_obs, global_state) of the state MujocoEnv.set_state would give."""
    e = env(name)

    def f(qpos, qvel):
        state = e.state_from(qpos, qvel)
        return e.agent_obs(state), e.global_state(state), e.features(state)

    return fast_compile.jit(f)


@functools.cache
def step_fn(name: str):
    return fast_compile.jit(env(name).step_state)


def random_states(model: mujoco.MjModel, n: int, seed: int, qvel_scale: float = 3.0):
    """qpos0 + U(-0.5, 0.5), qvel ~ N(0, qvel_scale^2): well beyond reset noise, to exercise every entry."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield model.qpos0 + rng.uniform(-0.5, 0.5, model.nq), rng.normal(0.0, qvel_scale, model.nv)


# ----- assets -----
@pytest.mark.parametrize(
    "name,reference,n_bodies",
    [
        ("halfcheetah_2x3", "half_cheetah.xml", None),
        ("hopper_3x1", "hopper.xml", None),
        ("humanoid_17x1", "humanoid.xml", None),
        ("reacher4_2x1", "reacher.xml", 4),  # world and the arm; the reference adds the target body
    ],
)
def test_shipped_assets_have_the_reference_bodies_joints_and_actuators(name, reference, n_bodies):
    ours, ref = env(name).mj_model, mujoco.MjModel.from_xml_path(os.path.join(GYM_ASSETS, reference))
    n_bodies = n_bodies or ref.nbody
    assert ours.nbody == n_bodies and ours.opt.timestep == ref.opt.timestep
    for field in ("body_mass", "body_inertia", "body_pos", "body_quat", "body_ipos", "body_parentid"):
        np.testing.assert_allclose(
            getattr(ours, field), getattr(ref, field)[:n_bodies], rtol=1e-12, atol=1e-12
        )
    n_joints = ours.njnt
    for field in ("jnt_type", "jnt_qposadr", "jnt_dofadr", "jnt_bodyid", "jnt_range", "jnt_axis", "qpos0"):
        np.testing.assert_allclose(getattr(ours, field)[:n_joints], getattr(ref, field)[:n_joints])
    for field in ("dof_armature", "dof_damping", "actuator_gear", "actuator_ctrlrange", "actuator_trnid"):
        np.testing.assert_allclose(getattr(ours, field), getattr(ref, field)[: len(getattr(ours, field))])


# ----- observations -----
@pytest.mark.parametrize("name", list(MAMUJOCO))
def test_observation_tables_match_mamujoco(name):
    e, ma = env(name), mamujoco(*MAMUJOCO[name])
    assert e.n_agents == len(ma.possible_agents)
    assert e.state_dim == ma.state().shape[0]
    for i, agent in enumerate(ma.possible_agents):
        assert e.obs_sizes[i] == ma.observation_space(agent).shape[0]
        # MaMuJoCo's cached factorization: indices of each agent observation into state()
        np.testing.assert_array_equal(e.obs_index[i, : e.obs_sizes[i]], ma.observation_factorization[agent])
        assert np.all(e.obs_index[i, e.obs_sizes[i] :] == -1)


@pytest.mark.parametrize("name", list(MAMUJOCO))
def test_observations_match_mamujoco_at_random_states(name):
    e, ma = env(name), mamujoco(*MAMUJOCO[name])
    single = ma.single_agent_env.unwrapped
    # hopper clips observed qvel to [-10, 10]: large velocities check the clip is in the same places
    scale = 8.0 if name.startswith("hopper") else 3.0
    for qpos, qvel in random_states(single.model, N_STATES, seed=1, qvel_scale=scale):
        single.set_state(qpos, qvel)
        reference = ma._get_obs()
        obs, gstate, _ = observe_fn(name)(jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32))
        obs = np.asarray(obs)
        for i, agent in enumerate(ma.possible_agents):
            np.testing.assert_allclose(obs[i, : e.obs_sizes[i]], reference[agent], rtol=1e-6, atol=1e-6)
            assert np.all(obs[i, e.obs_sizes[i] :] == 0.0)
        np.testing.assert_allclose(np.asarray(gstate), ma.state(), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("name", [*MAMUJOCO, "reacher4_2x1"])
def test_action_maps_match_mamujoco(name):
    e = env(name)
    ma = mamujoco(*MAMUJOCO.get(name, ("Reacher", "2x1")))
    expected = [[node.act_ids for node in part] for part in ma.agent_action_partitions]
    for i, act_ids in enumerate(expected):
        assert list(e.actuator_index[i, : len(act_ids)]) == act_ids
        assert e.act_sizes[i] == len(act_ids)
    rng = np.random.default_rng(2)
    for _ in range(3):
        local = {agent: rng.uniform(-1, 1, ma.action_space(agent).shape[0]) for agent in ma.possible_agents}
        padded = np.zeros((e.n_agents, e.act_dim), np.float32)
        for i, agent in enumerate(ma.possible_agents):
            padded[i, : len(local[agent])] = local[agent]
        # ctrlrange is [-1, 1] in these models: the affine map is the identity, ctrl == MaMuJoCo's action
        np.testing.assert_allclose(
            np.asarray(e.ctrl_from_actions(jnp.asarray(padded))),
            ma.map_local_actions_to_global_action(local),
            atol=1e-6,
        )


def test_reacher4_matches_mamujoco_reacher_2x1_where_comparable():
    """Reacher4 keeps MaMuJoCo Reacher 2x1's partition and joint-local categories; its globals are its own.

    MaMuJoCo agent 0: [sin q0, cos q0, qvel0, sin q1, cos q1, target_x, target_y];
    agent 1: [sin q1, cos q1, qvel1, fingertip - target (3), sin q0, cos q0, target_x, target_y].
    Reacher4 has four fixed targets, so the single-target entries differ (see envs/mamujoco/reacher4.py).
    """
    ma = mamujoco("Reacher", "2x1")
    single = ma.single_agent_env.unwrapped
    comparable = {0: [0, 1, 2, 3, 4], 1: [0, 1, 2, 6, 7]}
    rng = np.random.default_rng(3)
    for _ in range(N_STATES):
        q, v = rng.uniform(-3.0, 3.0, 2), rng.normal(0.0, 3.0, 2)
        target = rng.uniform(-0.2, 0.2, 2)
        single.set_state(np.concatenate([q, target]), np.concatenate([v, [0.0, 0.0]]))
        reference = ma._get_obs()
        obs, _, features = observe_fn("reacher4_2x1")(
            jnp.asarray(q, jnp.float32), jnp.asarray(v, jnp.float32)
        )
        obs = np.asarray(obs)
        for i, agent in enumerate(ma.possible_agents):
            np.testing.assert_allclose(obs[i, :5], reference[agent][comparable[i]], rtol=1e-6, atol=1e-6)
        # the shipped arm (reacher4.xml) puts the fingertip where Gymnasium's reacher.xml does
        tip = single.data.body("fingertip").xpos[:2]
        np.testing.assert_allclose(np.asarray(features["tip"]), tip, atol=1e-6)
        np.testing.assert_allclose(
            reference["agent_1"][3:5], tip - single.data.body("target").xpos[:2], atol=1e-9
        )


def test_humanoid_maps_joints_by_name_unlike_mamujoco_abdomen_nodes():
    """MaMuJoCo's humanoid graph gives node abdomen_y the qpos of abdomen_z and vice versa; we map by name."""
    e = env("humanoid_17x1")
    model = e.mj_model
    parts, _, _ = obsk.get_parts_and_edges("Humanoid", None)
    for node in parts[0]:
        j = graph.joint(model, node.label)
        assert graph.actuator_for_joint(model, node.label) == node.act_ids
        mamujoco_qpos = model.nq + node.qpos_ids  # negative index into qpos
        if node.label in ("abdomen_y", "abdomen_z"):
            other = graph.joint(model, "abdomen_z" if node.label == "abdomen_y" else "abdomen_y")
            assert mamujoco_qpos == other.qpos != j.qpos
        else:
            assert mamujoco_qpos == j.qpos
    # agent i drives actuator i, whose joint has the agent's name
    for i, (joint_name,) in enumerate(e.partition):
        assert e.actuator_index[i, 0] == i
        assert model.actuator_trnid[i, 0] == graph.joint(model, joint_name).id


def mamujoco_humanoid_17x1():
    """MaMuJoCo's own build_obs over our 17x1 factorization (nodes from our names, bodies and graph)."""
    e = env("humanoid_17x1")
    model = e.mj_model
    nodes = {}
    for (name,) in e.partition:
        j = graph.joint(model, name)
        nodes[name] = obsk.Node(name, j.qpos, j.dof, graph.actuator_for_joint(model, name), bodies=(j.body,))
    root = obsk.Node(
        "root", None, None, None, extra_obs={"qpos": lambda d: d.qpos[2:7], "qvel": lambda d: d.qvel[:6]}
    )
    factorization = {
        "partition": [(nodes[name],) for (name,) in e.partition],
        "edges": [obsk.HyperEdge(nodes[a], nodes[b]) for a, b in e.edges],
        "globals": [root],
    }
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return mamujoco_v1.parallel_env("Humanoid", "17x1", agent_obsk=1, agent_factorization=factorization)


def test_humanoid_observations_match_gymnasium_and_mamujoco_build_obs():
    e = env("humanoid_17x1")
    ma = mamujoco_humanoid_17x1()
    ma.reset(seed=0)
    single = ma.single_agent_env.unwrapped  # Gymnasium Humanoid-v5 on Gymnasium's own humanoid.xml
    assert e.state_dim == ma.state().shape[0] == 348
    for i, agent in enumerate(ma.possible_agents):
        assert e.obs_sizes[i] == ma.observation_space(agent).shape[0]
        np.testing.assert_array_equal(e.obs_index[i, : e.obs_sizes[i]], ma.observation_factorization[agent])
    for qpos, qvel in random_states(single.model, N_STATES, seed=4, qvel_scale=1.0):
        qpos[3:7] /= np.linalg.norm(qpos[3:7])  # a valid root quaternion
        single.set_state(qpos, qvel)  # mj_forward: cinert, cvel filled; ctrl 0 -> qfrc_actuator 0; cfrc_ext 0
        obs, gstate, _ = observe_fn("humanoid_17x1")(
            jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32)
        )
        np.testing.assert_allclose(np.asarray(gstate), single._get_obs(), rtol=1e-5, atol=1e-5)
        reference = ma._get_obs()
        for i, agent in enumerate(ma.possible_agents):
            np.testing.assert_allclose(
                np.asarray(obs)[i, : e.obs_sizes[i]], reference[agent], rtol=1e-5, atol=1e-5
            )


# ----- dynamics against MuJoCo's C stepping -----
# The reference is always mj_step of the asset's own model (its own solver settings, MuJoCo's 100 / 50
# unless the asset sets them): the env's DEFAULT solver caps (the cheapest that stay within these bounds,
# envs/mamujoco/README.md "Solver options") and the asset-solver option (solver_iterations = ls_iterations =
# ASSET_SOLVER) are both held to the bounds below.
# (env, rollout bound on qpos, rollout bound on qvel, steps the bound covers). Measured on CPU with these
# seeds, float32 MJX with the asset's solver vs float64 C, max abs error over the steps (qpos / qvel):
#   halfcheetah 7.1e-5 / 7.0e-3 over 25 steps (the qvel peak is a foot impact at step 12); beyond that the
#     contact dynamics amplify rounding ~1.5x per step (6.3e-2 / 2.7 at step 100) and float64 MJX diverges
#     the same way, only later (see the x64 test), so the 100-step check is the one-step error below;
#   hopper 4.3e-6 / 2.4e-5, humanoid 2.5e-5 / 6.7e-4, reacher4 2.9e-5 / 1.4e-4 over 100 steps.
# One env step from each of the 100 C states (no accumulation): halfcheetah 3.3e-6 / 1.9e-4, hopper
# 4.1e-7 / 3.8e-6, humanoid 1.4e-6 / 5.8e-5, reacher4 6.4e-7 / 2.6e-6.
# The default caps (experiments/solver_caps.py, 2026-12-15): halfcheetah 4 x 2, hopper 4 x 2 and reacher4
# 2 x 2 give the same errors as the asset's solver to three digits; humanoid 8 x 2 3.8e-5 / 6.3e-4 (one step
# 1.4e-6 / 5.8e-5). One iteration fewer fails these bounds: halfcheetah 2 x 2-8 0.35 / 7.5, hopper 2 x 2
# 1.1e-3 / 1.6e-2, humanoid 4 x 4 0.15 / 10.7, reacher4 1 x 4 1.0 / 1.5.
DYNAMICS = [
    ("halfcheetah_2x3", 1e-3, 5e-2, 25),
    ("hopper_3x1", 3e-5, 5e-4, DYN_STEPS),
    ("humanoid_17x1", 3e-4, 1e-2, DYN_STEPS),
    ("reacher4_2x1", 3e-4, 2e-3, DYN_STEPS),
]
# One env step from the C state, max over the 100 states of the C trajectory.
ONE_STEP_QPOS, ONE_STEP_QVEL = 3e-5, 2e-3


ASSET_OPTIONS = {"solver_iterations": ASSET_SOLVER, "ls_iterations": ASSET_SOLVER}


@functools.cache
def asset_env(name: str):
    return envs.make(name, **ASSET_OPTIONS)


def asset_model(e) -> mujoco.MjModel:
    """The asset's MjModel with the asset's own solver settings, whatever caps env `e` was built with."""
    return load_model(e.asset, e.timestep)


def c_trajectory(e, state, actions, model: mujoco.MjModel | None = None):
    """qpos/qvel after each env step of mj_step, and the C state before each step.

    `model`: the MjModel C steps (default: the asset's own, uncapped solver, `asset_model(e)`)."""
    m = asset_model(e) if model is None else model
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = np.asarray(state.data.qpos, np.float64), np.asarray(state.data.qvel, np.float64)
    mujoco.mj_forward(m, d)
    before, qpos, qvel = [], [], []
    for a in actions:
        before.append((d.qpos.copy(), d.qvel.copy(), d.qacc_warmstart.copy()))
        d.ctrl[:] = np.asarray(e.ctrl_from_actions(jnp.asarray(a)), np.float64)
        mujoco.mj_step(m, d, nstep=e.frame_skip)
        qpos.append(d.qpos.copy())
        qvel.append(d.qvel.copy())
    return before, np.array(qpos), np.array(qvel)


@pytest.mark.parametrize("name,qpos_tol,qvel_tol,horizon", DYNAMICS)
def test_default_env_dynamics_match_mujoco_c_stepping_of_the_asset_solver(name, qpos_tol, qvel_tol, horizon):
    """The guarantee users get: the env as `envs.make(name)` builds it follows C with the asset's solver."""
    e = env(name)
    assert (e.mj_model.opt.iterations, e.mj_model.opt.ls_iterations) == e.solver  # the default caps
    check_dynamics(e, step_fn(name), qpos_tol, qvel_tol, horizon)


@pytest.mark.parametrize("name", [d[0] for d in DYNAMICS])
def test_asset_solver_option_builds_the_assets_own_solver(name):
    e = asset_env(name)
    reference = asset_model(e).opt
    assert (e.mj_model.opt.iterations, e.mj_model.opt.ls_iterations) == (
        reference.iterations,
        reference.ls_iterations,
    )
    capped = env(name).mj_model.opt  # the default env's caps: below the asset's in one setting or both
    assert capped.iterations <= reference.iterations and capped.ls_iterations < reference.ls_iterations


# The option's dynamics on one model, Hopper: floor contacts for the solver to resolve, and the asset's
# 100 / 50 iterations against the default 4 / 2 (Humanoid's asset sets 8 iterations itself; Reacher's only
# constraint is a joint limit). The MJX step is compiled again for every solver setting (8-21 s per model
# on CPU), and the other models' asset-solver steps add little to the default env's test above.
ASSET_DYNAMICS = [d for d in DYNAMICS if d[0] == "hopper_3x1"]


@pytest.mark.parametrize("name,qpos_tol,qvel_tol,horizon", ASSET_DYNAMICS)
def test_asset_solver_option_dynamics_match_mujoco_c_stepping(name, qpos_tol, qvel_tol, horizon):
    e = asset_env(name)
    check_dynamics(e, fast_compile.jit(e.step_state), qpos_tol, qvel_tol, horizon)


def check_dynamics(e, step, qpos_tol, qvel_tol, horizon):
    name = e.name
    state = fast_compile.jit(e.reset_state)(jax.random.PRNGKey(7))
    actions = (
        np.asarray(
            jax.random.uniform(jax.random.PRNGKey(8), (DYN_STEPS, e.n_agents, e.act_dim), minval=-1, maxval=1)
        )
        * e.action_mask
    )
    before, c_qpos, c_qvel = c_trajectory(e, state, actions)

    mjx_qpos, mjx_qvel = [], []
    s = state
    for a in actions:  # termination is ignored: the physics goes on, as mj_step's does
        s, _, _ = step(s, jnp.asarray(a))
        mjx_qpos.append(np.asarray(s.data.qpos))
        mjx_qvel.append(np.asarray(s.data.qvel))
    qpos_err = np.abs(np.array(mjx_qpos) - c_qpos).max(axis=1)
    qvel_err = np.abs(np.array(mjx_qvel) - c_qvel).max(axis=1)

    # One env step from each C state along the trajectory: the per-step model error without chaos.
    one_qpos, one_qvel = [], []
    for (qpos, qvel, warmstart), a, cq, cv in zip(before, actions, c_qpos, c_qvel, strict=True):
        s = state.replace(
            data=e.initial_data(qpos, qvel).replace(qacc_warmstart=jnp.asarray(warmstart, jnp.float32))
        )
        s, _, _ = step(s, jnp.asarray(a))
        one_qpos.append(np.abs(np.asarray(s.data.qpos) - cq).max())
        one_qvel.append(np.abs(np.asarray(s.data.qvel) - cv).max())
    print(
        f"{name} solver {e.solver}: rollout max err qpos {qpos_err[:horizon].max():.2e} "
        f"qvel {qvel_err[:horizon].max():.2e} "
        f"over {horizon} steps (at step 100: {qpos_err[-1]:.2e} / {qvel_err[-1]:.2e}); "
        f"one-step max err qpos {max(one_qpos):.2e} qvel {max(one_qvel):.2e}"
    )
    assert np.all(np.isfinite(qpos_err)) and np.all(np.isfinite(qvel_err))
    assert qpos_err[:horizon].max() < qpos_tol, qpos_err
    assert qvel_err[:horizon].max() < qvel_tol, qvel_err
    assert max(one_qpos) < ONE_STEP_QPOS and max(one_qvel) < ONE_STEP_QVEL


# Caps below the defaults change the model that both steppers use: MJX still follows mj_step of that
# MjModel. Measured over 25 steps (max qpos / qvel error): halfcheetah 4 / 4 (Brax's) 7.1e-5 / 7.0e-3 (C's
# float64 solver converges within 4 iterations there: its capped and asset-solver trajectories are
# identical); humanoid 1 / 4 (Brax's MJX humanoid) 2.4e-3 / 1.6e-1: one Newton step leaves an unconverged,
# more rounding-sensitive solution, and the capped model is far from the asset's (C qpos 0.28 apart),
# which the test checks too.
CAPPED = [
    ("halfcheetah_2x3", {"solver_iterations": 4, "ls_iterations": 4}, 1e-3, 5e-2),
    ("humanoid_17x1", {"solver_iterations": 1, "ls_iterations": 4}, 1e-2, 5e-1),
]


@pytest.mark.parametrize("name,options,qpos_tol,qvel_tol", CAPPED)
def test_capped_solver_dynamics_match_mujoco_c_stepping_of_the_same_model(name, options, qpos_tol, qvel_tol):
    e = envs.make(name, **options)
    assert (e.mj_model.opt.iterations, e.mj_model.opt.ls_iterations) == (
        options["solver_iterations"],
        options["ls_iterations"],
    )
    state = fast_compile.jit(e.reset_state)(jax.random.PRNGKey(7))
    steps = 25
    actions = (
        np.asarray(
            jax.random.uniform(jax.random.PRNGKey(8), (steps, e.n_agents, e.act_dim), minval=-1, maxval=1)
        )
        * e.action_mask
    )
    _, c_qpos, c_qvel = c_trajectory(e, state, actions, model=e.mj_model)
    step = fast_compile.jit(e.step_state)
    mjx_qpos, mjx_qvel = [], []
    s = state
    for a in actions:
        s, _, _ = step(s, jnp.asarray(a))
        mjx_qpos.append(np.asarray(s.data.qpos))
        mjx_qvel.append(np.asarray(s.data.qvel))
    qpos_err = np.abs(np.array(mjx_qpos) - c_qpos).max()
    qvel_err = np.abs(np.array(mjx_qvel) - c_qvel).max()
    _, default_qpos, _ = c_trajectory(e, state, actions)  # the asset's solver
    model_gap = np.abs(default_qpos - c_qpos).max()
    print(
        f"{name} {options}: max err qpos {qpos_err:.2e} qvel {qvel_err:.2e}; "
        f"capped vs asset-solver C qpos {model_gap:.2e}"
    )
    assert qpos_err < qpos_tol and qvel_err < qvel_tol
    if name == "humanoid_17x1":  # MJX follows the capped model, not the default one
        assert qpos_err < model_gap / 10


GYM_IDS = {"halfcheetah_2x3": "HalfCheetah-v5", "hopper_3x1": "Hopper-v5", "humanoid_17x1": "Humanoid-v5"}


@pytest.mark.parametrize("name", list(GYM_IDS))
def test_rewards_terminals_and_global_state_match_gymnasium_v5_on_the_same_model(name):
    """Gymnasium's own v5 env, loaded with our shipped asset, against our env for a few steps (before chaos).

    This checks the reward terms (forward velocity over dt, healthy reward, control and contact costs), the
    termination rule and the global state after steps (for Humanoid: cinert, cvel, qfrc_actuator and the
    cfrc_ext of mj_rnePostConstraint, all as MujocoEnv leaves them after mj_step).
    """
    e, step = env(name), step_fn(name)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        single = gymnasium.make(GYM_IDS[name], xml_file=os.path.join(ASSET_DIR, e.asset)).unwrapped
    single.reset(seed=0)
    state = fast_compile.jit(e.reset_state)(jax.random.PRNGKey(9))
    single.set_state(np.asarray(state.data.qpos, np.float64), np.asarray(state.data.qvel, np.float64))
    rng = np.random.default_rng(10)
    for _ in range(5):
        actions = rng.uniform(-1.0, 1.0, (e.n_agents, e.act_dim)).astype(np.float32)
        ctrl = np.asarray(e.ctrl_from_actions(jnp.asarray(actions)), np.float64)
        obs, reward, terminated, _, _ = single.step(ctrl)
        state, our_reward, our_terminal = step(state, jnp.asarray(actions))
        np.testing.assert_allclose(np.asarray(e.global_state(state)), obs, rtol=1e-3, atol=2e-4)
        assert math.isclose(float(our_reward), reward, rel_tol=1e-3, abs_tol=2e-3), (
            float(our_reward),
            reward,
        )
        assert bool(our_terminal) == terminated


X64_SCRIPT = """
import jax, jax.numpy as jnp, numpy as np, mujoco, envs
e = envs.make("halfcheetah_2x3", solver_iterations=0, ls_iterations=0)  # the asset's solver
state = e.reset_state(jax.random.PRNGKey(7))
actions = np.asarray(jax.random.uniform(jax.random.PRNGKey(8), (50, 2, 3), minval=-1, maxval=1))
step = jax.jit(e.step_state)
m = e.mj_model; d = mujoco.MjData(m)
d.qpos[:], d.qvel[:] = np.asarray(state.data.qpos), np.asarray(state.data.qvel)
err = 0.0
for a in actions:
    d.ctrl[:] = np.asarray(e.ctrl_from_actions(jnp.asarray(a)))
    mujoco.mj_step(m, d, nstep=e.frame_skip)
    state, _, _ = step(state, jnp.asarray(a))
    err = max(err, np.abs(np.asarray(state.data.qpos) - d.qpos).max())
print(err)
"""


@pytest.mark.slow
def test_halfcheetah_divergence_is_float_rounding_not_a_model_difference():
    """With float64 MJX the 50-step HalfCheetah rollout agrees with C to ~1e-7 (float32: ~2e-2)."""
    env_vars = dict(os.environ, JAX_ENABLE_X64="1", JAX_PLATFORMS="cpu")
    out = subprocess.run(
        [sys.executable, "-c", X64_SCRIPT],
        cwd=REPO,
        env=env_vars,
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    err = float(out.stdout.strip().splitlines()[-1])
    print(f"halfcheetah float64 MJX vs C, 50 steps: max qpos err {err:.2e}")
    assert err < 1e-5
