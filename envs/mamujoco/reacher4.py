"""Reacher4 2x1 on MJX: the CPIG paper's own exploration task (docs/reference.md §4; details are choices).

The two-link reacher arm of Gymnasium (agent 0 drives joint0, agent 1 drives joint1) must touch four fixed
targets at radius `target_radius` and angles 45/135/225/315 degrees. Dense reward: -min_j |tip - target_j|
- ctrl_cost_weight * sum a^2. Sparse reward: +coverage_bonus once, at the step where the last of the four
targets is first touched (tip within `touch_radius`), 0 otherwise. No termination; 50-step episodes.

Observations follow MaMuJoCo's Reacher 2x1 layout for the joint-local part (own joint sin, cos, qvel, then
the neighbour joint's sin, cos) and replace MaMuJoCo's single-target globals by this task's: the tip
position (x, y), the tip-to-target vectors of the four targets (4 x 2) and which targets were touched (4).
The global state holds cos q (2), sin q (2), qvel (2), tip (2), tip-to-target (8), touched (4).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from mujoco import mjx

from envs import options
from envs.mamujoco import base, graph

TARGET_ANGLES_DEG = (45.0, 135.0, 225.0, 315.0)
ARM_REACH = 0.21  # link0 0.1 + link1-to-fingertip 0.11 in reacher.xml
# Default MJX solver caps (solver_iterations, ls_iterations), measured as locomotion.py's (0: the asset's).
REACHER4_SOLVER = (2, 2)
REACHER4_RULES = {
    **base.MJX_RULES,
    "touch_radius": options.POSITIVE,
    "target_radius": options.Real(0.0, ARM_REACH, low_open=True),  # the four targets must be reachable
    "coverage_bonus": options.ANY_REAL,
}


@struct.dataclass
class ReacherState:
    data: mjx.Data  # kinematics refreshed after each step, so xpos is the reached state's
    step: jax.Array  # [] int32
    touched: jax.Array  # [4] bool, targets touched so far this episode


class Reacher4x2x1(base.MJXEnv):
    name = "reacher4_2x1"
    asset = "reacher4.xml"
    timestep = 0.01
    frame_skip = 2
    partition = (("joint0",), ("joint1",))

    def __init__(
        self,
        *,
        reward: str = "dense",
        episode_length: int = 50,
        touch_radius: float = 0.02,
        target_radius: float = 0.15,
        coverage_bonus: float = 50.0,
        ctrl_cost_weight: float = 1.0,
        reset_noise_scale: float = 0.1,
        solver_iterations: int = REACHER4_SOLVER[0],
        ls_iterations: int = REACHER4_SOLVER[1],
    ):
        self.set_options(REACHER4_RULES, locals())
        angles = np.deg2rad(TARGET_ANGLES_DEG)
        self.targets = (
            np.stack([np.cos(angles), np.sin(angles)], axis=-1).astype(np.float32) * self.target_radius
        )
        model = self.load_asset()
        self._tip_body = graph.body_id(model, "fingertip")
        n_targets = len(TARGET_ANGLES_DEG)
        layout = graph.StateLayout(
            [
                graph.Segment("cos_qpos", tuple(range(model.nq))),
                graph.Segment("sin_qpos", tuple(range(model.nq))),
                graph.Segment("qvel", tuple(range(model.nv))),
                graph.Segment("tip", (0, 1)),
                graph.Segment("tip_to_target", tuple(range(n_targets)), 2),
                graph.Segment("touched", tuple(range(n_targets))),
            ]
        )

        def expand(name, category):
            j = graph.joint(model, name)
            # MaMuJoCo's Reacher nodes observe a joint angle as (sin, cos)
            return (
                [("sin_qpos", j.qpos, 0), ("cos_qpos", j.qpos, 0)]
                if category == "qpos"
                else [("qvel", j.dof, 0)]
            )

        edges = graph.kinematic_edges(model, [name for part in self.partition for name in part])
        globals_ = (
            [("tip", 0, 0), ("tip", 1, 0)]
            + [("tip_to_target", t, k) for t in range(n_targets) for k in range(2)]
            + [("touched", t, 0) for t in range(n_targets)]
        )
        obs_items = [
            graph.local_items(graph.joints_by_depth(part, edges, 1), (("qpos", "qvel"), ("qpos",)), expand)
            + globals_
            for part in self.partition
        ]
        self.edges = edges
        self._setup(
            mj_model=model,
            frame_skip=self.frame_skip,
            partition=self.partition,
            layout=layout,
            obs_items=obs_items,
            episode_length=self.episode_length,
        )

    def tip(self, data: mjx.Data) -> jax.Array:
        return data.xpos[self._tip_body, :2]

    def target_distances(self, data: mjx.Data) -> jax.Array:
        return jnp.linalg.norm(self.tip(data) - jnp.asarray(self.targets), axis=-1)

    def reset_state(self, key: jax.Array) -> ReacherState:
        # reacher_v5: qpos0 + U(-0.1, 0.1), qvel U(-0.005, 0.005) (no target to place)
        qpos_key, qvel_key = jax.random.split(key)
        s = self.reset_noise_scale
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32) + jax.random.uniform(
            qpos_key, (self.mj_model.nq,), minval=-s, maxval=s
        )
        qvel = jax.random.uniform(qvel_key, (self.mj_model.nv,), minval=-0.005, maxval=0.005)
        return self.state_from(qpos, qvel)

    def state_from(self, qpos: jax.Array, qvel: jax.Array, touched: jax.Array | None = None) -> ReacherState:
        """A step-0 state at the given joint angles/velocities; no target touched unless `touched` says so."""
        data = mjx.kinematics(self.model, self.initial_data(jnp.asarray(qpos), jnp.asarray(qvel)))
        touched = jnp.zeros(len(TARGET_ANGLES_DEG), bool) if touched is None else jnp.asarray(touched, bool)
        return ReacherState(data, jnp.zeros((), jnp.int32), touched)

    def step_state(self, state: ReacherState, actions: jax.Array):
        ctrl = self.ctrl_from_actions(actions)
        # Fresh kinematics after the last substep: the tip the reward and observation use is the reached one.
        data = mjx.kinematics(self.model, self.physics_step(state.data, ctrl))
        distances = self.target_distances(data)
        touched = state.touched | (distances <= self.touch_radius)
        if self.reward_type == "dense":
            reward = -jnp.min(distances) - self.ctrl_cost_weight * jnp.sum(jnp.square(ctrl))
        else:
            completed = jnp.all(touched) & jnp.logical_not(jnp.all(state.touched))
            reward = self.coverage_bonus * completed.astype(jnp.float32)
        next_state = state.replace(data=data, step=state.step + 1, touched=touched)
        return next_state, reward, jnp.zeros((), bool)

    def features(self, state: ReacherState):
        d = state.data
        tip = self.tip(d)
        return {
            "cos_qpos": jnp.cos(d.qpos),
            "sin_qpos": jnp.sin(d.qpos),
            "qvel": d.qvel,
            "tip": tip,
            "tip_to_target": tip - jnp.asarray(self.targets),
            "touched": state.touched.astype(jnp.float32),
        }

    def info(self, state: ReacherState):
        return {
            "coverage": jnp.mean(state.touched.astype(jnp.float32)),
            "targets_touched": jnp.sum(state.touched.astype(jnp.int32)),
            "min_target_distance": jnp.min(self.target_distances(state.data)),
        }
