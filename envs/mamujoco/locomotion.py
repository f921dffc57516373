"""What the locomotion tasks on MJX share (HalfCheetah 2x3 / 6x1 in `halfcheetah.py`, Hopper 3x1 in
`hopper.py`, Humanoid 17x1 in `humanoid.py`): the `Locomotion` base class, its options and the planar
walkers' state layout.

Physics, rewards, termination and reset noise follow Gymnasium's v5 single-agent envs (half_cheetah_v5,
hopper_v5, humanoid_v5); agent partitions, neighbour graphs (agent_obsk = 1) and observation order follow
Gymnasium-Robotics MaMuJoCo (mujoco_multi.py / obsk.py). The global state is Gymnasium's single-agent
observation. Sparse rewards are this project's choice (docs/reference.md §4); they depend on the progress
x - x_init (root x since reset), which Gymnasium's observation leaves out, so with reward="sparse" the global
state ends with that progress (one more entry, after every entry the agent observations index) and the
sparse reward is a function of the reached global state and the action.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct
from mujoco import mjx

from envs import options
from envs.mamujoco import base, graph

# MaMuJoCo's default local categories per graph depth (agent_obsk = 1: own joints, then neighbours).
LOCAL_CATEGORIES = (("qpos", "qvel"), ("qpos",))
BODY_WIDTH = {"cinert": 10, "cvel": 6, "cfrc_ext": 6}
# Each task's default MJX solver caps (solver_iterations, ls_iterations; HALFCHEETAH_SOLVER, HOPPER_SOLVER,
# HUMANOID_SOLVER in their files) are the cheapest measured setting that keeps it within
# tests/envs/test_mamujoco_parity.py's bounds of MuJoCo's C stepping with the asset's own solver (100 / 50;
# humanoid's asset: 8 / 50). 0 (base.ASSET_SOLVER) keeps the asset's. See envs/mamujoco/README.md.

# The options every locomotion task takes; Hopper and Humanoid add HEALTH_RULES.
LOCOMOTION_RULES: dict[str, options.Rule] = {
    **base.MJX_RULES,
    "forward_distance": options.POSITIVE,
    "forward_reward_weight": options.ANY_REAL,
}
HEALTH_RULES: dict[str, options.Rule] = {
    "healthy_reward": options.ANY_REAL,
    "terminate_when_unhealthy": options.BOOLEAN,
    "healthy_z_range": options.INTERVAL,
}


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

    frame_skip: int
    x_joint = "rootx"  # the joint whose first qpos is the forward position
    # options (LOCOMOTION_RULES), set by the subclasses' __init__
    forward_reward_weight: float
    ctrl_cost_weight: float
    forward_distance: float
    reset_noise_scale: float
    healthy_reward: float = 0.0
    terminate_when_unhealthy: bool = False

    def _build(self, partition, edges_fn, local_categories, global_items_fn, segments_fn):
        """Load the asset and set up the agents, their observations and the global state layout."""
        model = self.load_asset()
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
            episode_length=self.episode_length,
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


def all_rows_but(n: int, skipped: set[int]) -> tuple[int, ...]:
    return tuple(i for i in range(n) if i not in skipped)


def planar_segments(model) -> list[graph.Segment]:
    """Gymnasium's planar-walker observation: qpos without root x, then qvel."""
    skipped = {graph.joint(model, "rootx").qpos}
    return [
        graph.Segment("qpos", all_rows_but(model.nq, skipped)),
        graph.Segment("qvel", tuple(range(model.nv))),
    ]


def planar_globals(model) -> list[graph.Item]:
    """MaMuJoCo's root nodes (root_x, root_z, root_y), categories qpos then qvel; root x position excluded."""
    roots = [graph.joint(model, name) for name in ("rootx", "rootz", "rooty")]
    return [("qpos", j.qpos, 0) for j in roots[1:]] + [("qvel", j.dof, 0) for j in roots]
