"""The locomotion tasks on MJX: HalfCheetah 2x3 / 6x1, Hopper 3x1 and Humanoid 17x1.

Physics, rewards, termination and reset noise follow Gymnasium's v5 single-agent envs (half_cheetah_v5,
hopper_v5, humanoid_v5); agent partitions, neighbour graphs (agent_obsk = 1) and observation order follow
Gymnasium-Robotics MaMuJoCo (mujoco_multi.py / obsk.py). The global state is Gymnasium's single-agent
observation. Sparse rewards are this project's choice (SPEC section 4); they depend on the progress
x - x_init (root x since reset), which Gymnasium's observation leaves out, so with reward="sparse" the global
state ends with that progress (one more entry, after every entry the agent observations index) and the
sparse reward is a function of the reached global state and the action.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct
from mujoco import mjx

from envs.mamujoco import base, graph

# MaMuJoCo's default local categories per graph depth (agent_obsk = 1: own joints, then neighbours).
LOCAL_CATEGORIES = (("qpos", "qvel"), ("qpos",))
HUMANOID_LOCAL_CATEGORIES = (("qpos", "qvel", "cinert", "cvel", "qfrc_actuator", "cfrc_ext"), ("qpos",))
BODY_WIDTH = {"cinert": 10, "cvel": 6, "cfrc_ext": 6}
# Default MJX solver caps (solver_iterations, ls_iterations): the cheapest measured setting that keeps each
# task within tests/test_mamujoco_parity.py's bounds of MuJoCo's C stepping with the asset's own solver
# (100 / 50; humanoid's asset: 8 / 50). 0 (base.ASSET_SOLVER) keeps the asset's. See envs/mamujoco/README.md.
HALFCHEETAH_SOLVER = (4, 2)
HOPPER_SOLVER = (4, 2)
HUMANOID_SOLVER = (8, 2)


@struct.dataclass
class LocomotionState:
    data: mjx.Data  # full MJX data: derived fields (xipos, cinert, ...) are what Gymnasium reads after a step
    step: jax.Array  # [] int32, env steps since reset
    x_init: jax.Array  # [] float32, root x at reset (sparse reward origin)


PROGRESS = graph.Segment("progress", (0,))  # sparse only: root x - x_init, the last global state entry


def _joint_items(model, name: str, category: str) -> list[graph.Item]:
    """Items a category contributes for one hinge/slide joint (MaMuJoCo build_obs semantics)."""
    j = graph.joint(model, name)
    if category == "qpos":
        return [("qpos", j.qpos, 0)]
    if category in ("qvel", "qfrc_actuator"):
        return [(category, j.dof, 0)]
    if category in BODY_WIDTH:
        return [(category, j.body, k) for k in range(BODY_WIDTH[category])]
    raise ValueError(f"unknown observation category {category!r}")


class Locomotion(base.MJXEnv):
    """Forward running. Dense: forward velocity (+ healthy) - costs; sparse: +1 beyond forward_distance.

    Global state: Gymnasium's observation, plus (sparse only) the progress `qpos[x_joint] - x_init` last.
    """

    asset: str
    timestep: float
    frame_skip: int
    x_joint = "rootx"  # the joint whose first qpos is the forward position
    # set in __init__ of the subclasses
    forward_reward_weight: float
    ctrl_cost_weight: float
    forward_distance: float
    reset_noise_scale: float
    healthy_reward: float = 0.0
    terminate_when_unhealthy: bool = False

    def _build(self, partition, edges_fn, local_categories, global_items_fn, segments_fn, episode_length):
        model = base.load_model(self.asset, self.timestep, *self.solver)
        joints = [name for part in partition for name in part]
        edges = edges_fn(model, joints)
        expand = lambda name, category: _joint_items(model, name, category)
        obs_items = [
            graph.local_items(graph.joints_by_depth(part, edges, depth=1), local_categories, expand)
            + global_items_fn(model)
            for part in partition
        ]
        self.edges = edges
        self._x_qpos = graph.joint(model, self.x_joint).qpos
        # Appended last, so the sparse layout shares every position (and obs_index) with the dense one.
        segments = segments_fn(model) + ([PROGRESS] if self.reward_type == "sparse" else [])
        self._setup(
            mj_model=model,
            frame_skip=self.frame_skip,
            partition=partition,
            layout=graph.StateLayout(segments),
            obs_items=obs_items,
            episode_length=episode_length,
        )

    # ----- task pieces a subclass may override -----
    def reset_noise(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(qpos noise, qvel noise); Gymnasium v5 default: both U(-s, s)."""
        s = self.reset_noise_scale
        qpos_key, qvel_key = jax.random.split(key)
        return (
            jax.random.uniform(qpos_key, (self.mj_model.nq,), minval=-s, maxval=s),
            jax.random.uniform(qvel_key, (self.mj_model.nv,), minval=-s, maxval=s),
        )

    def complete_reset(self, data: mjx.Data) -> mjx.Data:
        """Fill derived fields that the observation or reward read at reset (none if only qpos/qvel)."""
        return data

    def complete_step(self, data: mjx.Data) -> mjx.Data:
        """Derived fields computed after the frame-skipped steps (where MujocoEnv runs rnePostConstraint)."""
        return data

    def data_features(self, data: mjx.Data) -> dict[str, jax.Array]:
        """Feature name -> rows of the physics features the global state picks from (Gymnasium's obs)."""
        raise NotImplementedError

    def progress(self, state: LocomotionState) -> jax.Array:
        """Root x travelled since reset, `qpos[x_joint] - x_init`: what the sparse reward thresholds."""
        return state.data.qpos[self._x_qpos] - state.x_init

    def features(self, state: LocomotionState) -> dict[str, jax.Array]:
        features = self.data_features(state.data)
        if self.reward_type == "sparse":
            features["progress"] = self.progress(state)[None]
        return features

    def forward_position(self, data: mjx.Data) -> jax.Array:
        """The x whose finite difference is the rewarded forward velocity."""
        return data.qpos[self._x_qpos]

    def is_healthy(self, data: mjx.Data) -> jax.Array:
        return jnp.ones((), bool)

    def extra_cost(self, data: mjx.Data) -> jax.Array:
        return jnp.zeros((), jnp.float32)

    def state_from(
        self, qpos: jax.Array, qvel: jax.Array, x_init: jax.Array | None = None
    ) -> LocomotionState:
        """A step-0 state at qpos/qvel (as MujocoEnv.set_state gives); x_init defaults to the root x."""
        data = self.complete_reset(self.initial_data(jnp.asarray(qpos), jnp.asarray(qvel)))
        x_init = data.qpos[self._x_qpos] if x_init is None else jnp.asarray(x_init, jnp.float32)
        return LocomotionState(data, jnp.zeros((), jnp.int32), x_init)

    # ----- MultiAgentEnv hooks -----
    def reset_state(self, key: jax.Array) -> LocomotionState:
        qpos_noise, qvel_noise = self.reset_noise(key)
        return self.state_from(jnp.asarray(self.mj_model.qpos0, jnp.float32) + qpos_noise, qvel_noise)

    def step_state(self, state: LocomotionState, actions: jax.Array):
        ctrl = self.ctrl_from_actions(actions)
        x_before = self.forward_position(state.data)
        data = self.complete_step(self.physics_step(state.data, ctrl))
        next_state = state.replace(data=data, step=state.step + 1)
        x_velocity = (self.forward_position(data) - x_before) / self.dt
        ctrl_cost = self.ctrl_cost_weight * jnp.sum(jnp.square(ctrl))
        healthy = self.is_healthy(data)
        if self.reward_type == "dense":
            reward = (
                self.forward_reward_weight * x_velocity
                + self.healthy_reward * healthy
                - ctrl_cost
                - self.extra_cost(data)
            )
        else:
            # the progress entry of next_state's sparse global state, so the reward is a function of it
            progressed = self.progress(next_state) > self.forward_distance
            reward = progressed.astype(jnp.float32) - ctrl_cost
        terminal = jnp.logical_and(self.terminate_when_unhealthy, jnp.logical_not(healthy))
        return next_state, reward, terminal

    def info(self, state: LocomotionState) -> dict[str, jax.Array]:
        return {"x_position": state.data.qpos[self._x_qpos], "x_progress": self.progress(state)}


def _all_rows_but(n: int, skipped: set[int]) -> tuple[int, ...]:
    return tuple(i for i in range(n) if i not in skipped)


def _planar_segments(model) -> list[graph.Segment]:
    """Gymnasium's planar-walker observation: qpos without root x, then qvel."""
    skipped = {graph.joint(model, "rootx").qpos}
    return [
        graph.Segment("qpos", _all_rows_but(model.nq, skipped)),
        graph.Segment("qvel", tuple(range(model.nv))),
    ]


def _planar_globals(model) -> list[graph.Item]:
    """MaMuJoCo's root nodes (root_x, root_z, root_y), categories qpos then qvel; root x position excluded."""
    roots = [graph.joint(model, name) for name in ("rootx", "rootz", "rooty")]
    return [("qpos", j.qpos, 0) for j in roots[1:]] + [("qvel", j.dof, 0) for j in roots]


# MaMuJoCo's HalfCheetah graph: the two legs' chains joined at the thighs (through the torso, which the
# strict kinematic rule would not link since the torso carries only root joints).
HALFCHEETAH_EDGES = (
    ("bfoot", "bshin"),
    ("bshin", "bthigh"),
    ("bthigh", "fthigh"),
    ("fthigh", "fshin"),
    ("fshin", "ffoot"),
)


class HalfCheetah(Locomotion):
    """Global state: qpos[1:], qvel (17), then with reward="sparse" the progress qpos[rootx] - x_init."""

    asset = "half_cheetah.xml"
    timestep = 0.01
    frame_skip = 5
    partition: tuple[tuple[str, ...], ...]

    def __init__(
        self,
        *,
        reward: str = "dense",
        episode_length: int = 1000,
        forward_distance: float = 15.0,
        forward_reward_weight: float = 1.0,
        ctrl_cost_weight: float = 0.1,
        reset_noise_scale: float = 0.1,
        solver_iterations: int = HALFCHEETAH_SOLVER[0],
        ls_iterations: int = HALFCHEETAH_SOLVER[1],
    ):
        self.reward_type = base.check_reward(self.name, reward)
        episode_length = base.check_int(self.name, "episode_length", episode_length)
        self.forward_distance = base.check_float(
            self.name, "forward_distance", forward_distance, open_low=True
        )
        self.forward_reward_weight = base.check_float(
            self.name, "forward_reward_weight", forward_reward_weight, -math.inf
        )
        self.ctrl_cost_weight = base.check_float(self.name, "ctrl_cost_weight", ctrl_cost_weight)
        self.reset_noise_scale = base.check_float(self.name, "reset_noise_scale", reset_noise_scale)
        self.solver = base.check_solver(self.name, solver_iterations, ls_iterations)
        self._build(
            self.partition,
            lambda model, joints: HALFCHEETAH_EDGES,
            LOCAL_CATEGORIES,
            _planar_globals,
            _planar_segments,
            episode_length,
        )

    def data_features(self, data):
        return {"qpos": data.qpos, "qvel": data.qvel}

    def reset_noise(self, key):
        # half_cheetah_v5: qpos + U(-s, s), qvel + s * N(0, 1)
        s = self.reset_noise_scale
        qpos_key, qvel_key = jax.random.split(key)
        return (
            jax.random.uniform(qpos_key, (self.mj_model.nq,), minval=-s, maxval=s),
            s * jax.random.normal(qvel_key, (self.mj_model.nv,)),
        )


class HalfCheetah2x3(HalfCheetah):
    """Agent 0: back leg (bthigh, bshin, bfoot); agent 1: front leg (fthigh, fshin, ffoot)."""

    name = "halfcheetah_2x3"
    partition = (("bthigh", "bshin", "bfoot"), ("fthigh", "fshin", "ffoot"))


class HalfCheetah6x1(HalfCheetah):
    """Agent i drives joint i of (bthigh, bshin, bfoot, fthigh, fshin, ffoot)."""

    name = "halfcheetah_6x1"
    partition = (("bthigh",), ("bshin",), ("bfoot",), ("fthigh",), ("fshin",), ("ffoot",))


class Hopper3x1(Locomotion):
    """Agents: thigh_joint, leg_joint, foot_joint. Observed qvel are clipped to [-10, 10] as in Gymnasium.

    Global state: qpos[1:] and clipped qvel (11), then with reward="sparse" the progress qpos[rootx] - x_init.
    """

    name = "hopper_3x1"
    asset = "hopper.xml"
    timestep = 0.002
    frame_skip = 4
    partition = (("thigh_joint",), ("leg_joint",), ("foot_joint",))

    def __init__(
        self,
        *,
        reward: str = "dense",
        episode_length: int = 1000,
        forward_distance: float = 1.0,
        forward_reward_weight: float = 1.0,
        ctrl_cost_weight: float = 1e-3,
        healthy_reward: float = 1.0,
        terminate_when_unhealthy: bool = True,
        healthy_state_range: tuple[float, float] = (-100.0, 100.0),
        healthy_z_range: tuple[float, float] = (0.7, math.inf),
        healthy_angle_range: tuple[float, float] = (-0.2, 0.2),
        reset_noise_scale: float = 5e-3,
        solver_iterations: int = HOPPER_SOLVER[0],
        ls_iterations: int = HOPPER_SOLVER[1],
    ):
        n = self.name
        self.reward_type = base.check_reward(n, reward)
        episode_length = base.check_int(n, "episode_length", episode_length)
        self.forward_distance = base.check_float(n, "forward_distance", forward_distance, open_low=True)
        self.forward_reward_weight = base.check_float(
            n, "forward_reward_weight", forward_reward_weight, -math.inf
        )
        self.ctrl_cost_weight = base.check_float(n, "ctrl_cost_weight", ctrl_cost_weight)
        self.healthy_reward = base.check_float(n, "healthy_reward", healthy_reward, -math.inf)
        self.terminate_when_unhealthy = base.check_bool(
            n, "terminate_when_unhealthy", terminate_when_unhealthy
        )
        self.healthy_state_range = base.check_interval(n, "healthy_state_range", healthy_state_range)
        self.healthy_z_range = base.check_interval(n, "healthy_z_range", healthy_z_range)
        self.healthy_angle_range = base.check_interval(n, "healthy_angle_range", healthy_angle_range)
        self.reset_noise_scale = base.check_float(n, "reset_noise_scale", reset_noise_scale)
        self.solver = base.check_solver(n, solver_iterations, ls_iterations)
        self._build(
            self.partition,
            graph.kinematic_edges,
            LOCAL_CATEGORIES,
            _planar_globals,
            _planar_segments,
            episode_length,
        )
        model = self.mj_model
        self._z_qpos = graph.joint(model, "rootz").qpos
        self._angle_qpos = graph.joint(model, "rooty").qpos
        # hopper_v5 state_vector()[2:]: everything but root x and z positions
        self._checked_qpos = jnp.asarray(_all_rows_but(model.nq, {self._x_qpos, self._z_qpos}))

    def data_features(self, data):
        return {"qpos": data.qpos, "qvel": jnp.clip(data.qvel, -10.0, 10.0)}

    def is_healthy(self, data):
        z, angle = data.qpos[self._z_qpos], data.qpos[self._angle_qpos]
        checked = jnp.concatenate([data.qpos[self._checked_qpos], data.qvel])
        (s_lo, s_hi), (z_lo, z_hi), (a_lo, a_hi) = (
            self.healthy_state_range,
            self.healthy_z_range,
            self.healthy_angle_range,
        )
        healthy_state = jnp.all((checked > s_lo) & (checked < s_hi))
        return healthy_state & (z > z_lo) & (z < z_hi) & (angle > a_lo) & (angle < a_hi)


# Humanoid agents in actuator order (agent i drives actuator i, as Gymnasium-Robotics' act_ids and HARL do).
HUMANOID_JOINTS = (
    "abdomen_y",
    "abdomen_z",
    "abdomen_x",
    "right_hip_x",
    "right_hip_z",
    "right_hip_y",
    "right_knee",
    "left_hip_x",
    "left_hip_z",
    "left_hip_y",
    "left_knee",
    "right_shoulder1",
    "right_shoulder2",
    "right_elbow",
    "left_shoulder1",
    "left_shoulder2",
    "left_elbow",
)


def _humanoid_segments(model) -> list[graph.Segment]:
    """humanoid_v5 observation: qpos[2:], qvel, cinert[1:], cvel[1:], qfrc_actuator[6:], cfrc_ext[1:]."""
    root = graph.joint(model, "root")
    bodies = tuple(range(1, model.nbody))
    return [
        graph.Segment("qpos", _all_rows_but(model.nq, {root.qpos, root.qpos + 1})),
        graph.Segment("qvel", tuple(range(model.nv))),
        graph.Segment("cinert", bodies, 10),
        graph.Segment("cvel", bodies, 6),
        graph.Segment("qfrc_actuator", _all_rows_but(model.nv, set(range(root.dof, root.dof + root.ndof)))),
        graph.Segment("cfrc_ext", bodies, 6),
    ]


def _humanoid_globals(model) -> list[graph.Item]:
    """MaMuJoCo's humanoid root node: torso qpos[2:7] (height and orientation) and qvel[:6]."""
    root = graph.joint(model, "root")
    return [("qpos", root.qpos + k, 0) for k in range(2, 7)] + [("qvel", root.dof + k, 0) for k in range(6)]


class Humanoid17x1(Locomotion):
    """One actuator per agent; neighbours from the kinematic tree (same body or parent/child bodies).

    Each agent observes its joint's qpos, qvel and qfrc_actuator plus cinert, cvel and cfrc_ext of the body
    the joint moves, then the qpos of its graph neighbours, then the torso (root) qpos[2:7] and qvel[:6].
    Global state: humanoid_v5's observation (348), then with reward="sparse" the progress of the root x,
    qpos[0] - x_init (the sparse reward's x; the dense reward's forward position is the COM's).
    """

    name = "humanoid_17x1"
    asset = "humanoid.xml"
    timestep = 0.003
    frame_skip = 5
    x_joint = "root"
    partition = tuple((name,) for name in HUMANOID_JOINTS)

    def __init__(
        self,
        *,
        reward: str = "dense",
        episode_length: int = 1000,
        forward_distance: float = 5.0,
        forward_reward_weight: float = 1.25,
        ctrl_cost_weight: float = 0.1,
        contact_cost_weight: float = 5e-7,
        contact_cost_max: float = 10.0,
        healthy_reward: float = 5.0,
        terminate_when_unhealthy: bool = True,
        healthy_z_range: tuple[float, float] = (1.0, 2.0),
        reset_noise_scale: float = 1e-2,
        solver_iterations: int = HUMANOID_SOLVER[0],
        ls_iterations: int = HUMANOID_SOLVER[1],
    ):
        n = self.name
        self.reward_type = base.check_reward(n, reward)
        episode_length = base.check_int(n, "episode_length", episode_length)
        self.forward_distance = base.check_float(n, "forward_distance", forward_distance, open_low=True)
        self.forward_reward_weight = base.check_float(
            n, "forward_reward_weight", forward_reward_weight, -math.inf
        )
        self.ctrl_cost_weight = base.check_float(n, "ctrl_cost_weight", ctrl_cost_weight)
        self.contact_cost_weight = base.check_float(n, "contact_cost_weight", contact_cost_weight)
        self.contact_cost_max = base.check_float(n, "contact_cost_max", contact_cost_max)
        self.healthy_reward = base.check_float(n, "healthy_reward", healthy_reward, -math.inf)
        self.terminate_when_unhealthy = base.check_bool(
            n, "terminate_when_unhealthy", terminate_when_unhealthy
        )
        self.healthy_z_range = base.check_interval(n, "healthy_z_range", healthy_z_range)
        self.reset_noise_scale = base.check_float(n, "reset_noise_scale", reset_noise_scale)
        self.solver = base.check_solver(n, solver_iterations, ls_iterations)
        self._build(
            self.partition,
            graph.kinematic_edges,
            HUMANOID_LOCAL_CATEGORIES,
            _humanoid_globals,
            _humanoid_segments,
            episode_length,
        )
        self._z_qpos = graph.joint(self.mj_model, "root").qpos + 2
        mass = jnp.asarray(self.mj_model.body_mass, jnp.float32)
        self._mass_fraction = mass / jnp.sum(mass)

    def data_features(self, d):
        return {
            "qpos": d.qpos,
            "qvel": d.qvel,
            "cinert": d._impl.cinert,
            "cvel": d.cvel,
            "qfrc_actuator": d.qfrc_actuator,
            "cfrc_ext": d._impl.cfrc_ext,
        }

    def complete_reset(self, data):
        # What mj_forward gives the reset observation: body frames, COM inertias and velocities. ctrl is 0, so
        # qfrc_actuator stays 0, and cfrc_ext stays 0 as in a freshly reset MjData.
        data = mjx.kinematics(self.model, data)
        data = mjx.com_pos(self.model, data)
        return mjx.com_vel(self.model, data)

    def complete_step(self, data):
        return mjx.rne_postconstraint(self.model, data)

    def forward_position(self, data):
        # humanoid_v5 mass_center: mass-weighted body COM x (xipos as left by the last mj_step)
        return jnp.sum(self._mass_fraction * data.xipos[:, 0])

    def is_healthy(self, data):
        z = data.qpos[self._z_qpos]
        return (z > self.healthy_z_range[0]) & (z < self.healthy_z_range[1])

    def extra_cost(self, data):
        contact_cost = self.contact_cost_weight * jnp.sum(jnp.square(data._impl.cfrc_ext))
        return jnp.minimum(contact_cost, self.contact_cost_max)
