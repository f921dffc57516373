"""The shared MJX environment class of the multi-agent MuJoCo tasks, and the options they all take.

`MJXEnv` owns what every task has in common: loading the asset (shipped under `assets/`), checking the
timestep, the agent -> actuator map (by joint name) with the affine map of actions in [-1, 1] onto each
actuator's ctrlrange, frame-skipped `mjx.step` inside `lax.fori_loop`, and observations as gathers of the
global state through `obs_index` (so `observe(state) == obs_from_global(global_state(state))` by
construction; the parity tests check the tables against Gymnasium-Robotics). Subclasses set the physics
hooks (`reset_state`, `step_state`, `features`) and the observation layout.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs import options
from envs.core import MultiAgentEnv
from envs.mamujoco import graph

ASSET_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets")
ASSET_SOLVER = 0  # solver_iterations / ls_iterations value that keeps the asset's own setting
# The options every MJX task takes (each task adds its own to these).
MJX_RULES: dict[str, options.Rule] = {
    **options.COMMON_RULES,
    "ctrl_cost_weight": options.NONNEGATIVE,
    "reset_noise_scale": options.NONNEGATIVE,
    # the two solver caps: an integer >= 1, or ASSET_SOLVER (0) to keep the asset's value
    "solver_iterations": options.Integer(ASSET_SOLVER),
    "ls_iterations": options.Integer(ASSET_SOLVER),
}


def load_model(
    file_name: str,
    timestep: float,
    solver_iterations: int = ASSET_SOLVER,
    ls_iterations: int = ASSET_SOLVER,
) -> mujoco.MjModel:
    """Compile a shipped asset and check its timestep against the one the task is defined with.

    `solver_iterations` / `ls_iterations` (ASSET_SOLVER = 0: the asset's, MuJoCo's defaults 100 / 50 unless
    the asset sets them) overwrite `opt.iterations` / `opt.ls_iterations` of the MjModel before MJX sees it,
    so the C reference stepping of the same MjModel uses them too. MJX runs the solver as a `while_loop`
    (vmapped envs stop together) and each iteration's line search as a scan of `ls_iterations` steps, so at
    small batch, where a step is a chain of small kernels, the caps set its cost (BENCHMARKS.md). Each task's
    defaults are the cheapest caps that keep it within the parity tests' bounds of C stepping with the
    asset's own solver (envs/mamujoco/README.md, "Solver options").
    """
    model = mujoco.MjModel.from_xml_path(os.path.join(ASSET_DIR, file_name))
    if not math.isclose(model.opt.timestep, timestep, rel_tol=1e-9):
        raise ValueError(f"{file_name}: timestep {model.opt.timestep} != expected {timestep}")
    if solver_iterations != ASSET_SOLVER:
        model.opt.iterations = solver_iterations
    if ls_iterations != ASSET_SOLVER:
        model.opt.ls_iterations = ls_iterations
    return model


class MJXEnv(MultiAgentEnv):
    """Base class of the MJX tasks. Subclasses call `_setup` in `__init__` and implement the hooks."""

    asset: str
    timestep: float
    solver_iterations: int
    ls_iterations: int

    @property
    def solver(self) -> tuple[int, int]:
        """(solver_iterations, ls_iterations) as given (ASSET_SOLVER = 0: the asset's)."""
        return self.solver_iterations, self.ls_iterations

    def load_asset(self) -> mujoco.MjModel:
        """The task's asset with its timestep checked and the solver caps applied."""
        return load_model(self.asset, self.timestep, self.solver_iterations, self.ls_iterations)

    def _setup(
        self,
        *,
        mj_model: mujoco.MjModel,
        frame_skip: int,
        partition: Sequence[Sequence[str]],
        layout: graph.StateLayout,
        obs_items: Sequence[Sequence[graph.Item]],
        episode_length: int,
    ) -> None:
        self.mj_model = mj_model
        self.model = mjx.put_model(mj_model)
        # A fresh mjx.Data (zeros, qpos0) that resets start from; put_data of MjData matches C defaults.
        # Kept as host (numpy) arrays: put_data's arrays are committed to a device, and a jitted step called
        # on a state made outside jit from them (`initial_data` + replace) then saw committed arguments where
        # its first call saw the uncommitted ones jit returns, and compiled the whole MJX step again.
        self._template = jax.tree.map(np.asarray, mjx.put_data(mj_model, mujoco.MjData(mj_model)))
        self.frame_skip = frame_skip
        self.dt = frame_skip * float(mj_model.opt.timestep)
        self.partition = tuple(tuple(part) for part in partition)
        self.n_agents = len(self.partition)
        self.act_sizes = tuple(len(part) for part in self.partition)
        self.actuator_index = graph.actuator_table(mj_model, self.partition)
        if not np.all(mj_model.actuator_ctrllimited):
            raise ValueError(f"{self.name}: every actuator needs a ctrlrange to map actions in [-1, 1] onto")
        low, high = mj_model.actuator_ctrlrange[:, 0], mj_model.actuator_ctrlrange[:, 1]
        self._ctrl_mid = jnp.asarray((low + high) / 2, jnp.float32)
        self._ctrl_half = jnp.asarray((high - low) / 2, jnp.float32)
        # Position of actuator k in the flattened [n_agents, act_dim] action array: ctrl is one gather.
        flat = np.zeros(mj_model.nu, np.int32)
        for (agent, slot), act in np.ndenumerate(self.actuator_index):
            if act >= 0:
                flat[act] = agent * self.act_dim + slot
        self._action_of_actuator = jnp.asarray(flat)
        self.layout = layout
        self.state_dim = layout.size
        self.obs_sizes = tuple(len(items) for items in obs_items)
        self.obs_index = graph.index_table(layout, obs_items)
        self.episode_length = episode_length

    # ----- shared pieces of the hooks -----
    def ctrl_from_actions(self, actions: jax.Array) -> jax.Array:
        """[n_agents, act_dim] actions in [-1, 1] -> [nu] ctrl inside each actuator's ctrlrange."""
        per_actuator = actions.reshape(-1)[self._action_of_actuator]
        return self._ctrl_mid + self._ctrl_half * per_actuator

    def physics_step(self, data: mjx.Data, ctrl: jax.Array) -> mjx.Data:
        """`frame_skip` MJX steps under a constant ctrl (MujocoEnv.do_simulation)."""
        data = data.replace(ctrl=ctrl.astype(data.ctrl.dtype))

        def substep(_, d):
            # Under jax_enable_x64 mjx.step returns some int64 fields for int32 inputs: keep the carry's
            # dtypes (a no-op in the default float32 mode).
            return jax.tree.map(lambda new, old: new.astype(old.dtype), mjx.step(self.model, d), d)

        return jax.lax.fori_loop(0, self.frame_skip, substep, data)

    def initial_data(self, qpos: jax.Array, qvel: jax.Array) -> mjx.Data:
        t = self._template
        return t.replace(qpos=jnp.asarray(qpos, t.qpos.dtype), qvel=jnp.asarray(qvel, t.qvel.dtype))

    def features(self, state) -> dict[str, jax.Array]:
        """Feature name -> array of rows, the material the global state layout picks from."""
        raise NotImplementedError

    # ----- MultiAgentEnv hooks -----
    def global_state(self, state) -> jax.Array:
        return self.layout.assemble(self.features(state), jnp).astype(jnp.float32)

    def agent_obs(self, state) -> jax.Array:
        index = jnp.asarray(self.obs_index)
        gathered = jnp.take(self.global_state(state), jnp.maximum(index, 0), axis=-1)
        return jnp.where(index >= 0, gathered, 0.0)
