"""The typed pytrees passed between modules: what the trainer gives the buffer (`Transition`), what the
buffer gives an off-policy learner (`Batch`) and what the trainer gives an on-policy one (`Trajectory`).

`latent` is the per-env episode latent of an algorithm that declares `Algorithm.episode_start` (MAVEN's
z, CMAE's explore flag and goal): the latent the action was taken under, stored once per step. It is None
(no leaves, nothing stored) for every other algorithm.
"""

from __future__ import annotations

from typing import Any

import jax
from flax import struct

from envs.core import TimeStep


@struct.dataclass
class Transition:
    """One vector step of the n_envs training envs, as `ReplayBuffer.add` stores it."""

    global_state: jax.Array  # [E, state_dim]: the state the actions were taken in
    obs: jax.Array  # [E, n_agents, obs_dim]: its observations
    t_in_episode: jax.Array  # [E] int: env step index within the episode
    actions: jax.Array  # [E, n_agents, act_dim]
    timestep: TimeStep  # batched over E: the step's outcome
    latent: Any = None  # pytree of [E, ...]: the episode latent the actions were taken under


@struct.dataclass
class Batch:
    obs_history: jax.Array  # [B, n_agents, h, obs_dim], zero before the episode start
    next_obs_history: jax.Array  # [B, n_agents, h, obs_dim]
    global_state: jax.Array  # [B, state_dim]
    next_global_state: jax.Array  # [B, state_dim]
    actions: jax.Array  # [B, n_agents, act_dim]
    reward: jax.Array  # [B]
    terminal: jax.Array  # [B] bool
    truncated: jax.Array  # [B] bool
    returns_to_go: jax.Array  # [B], -inf while the episode runs
    # The state its episode ended in (valid where returns_to_go is finite): lets a learner add the
    # bootstrap gamma^steps_to_tail * V(tail) to R where the episode was truncated rather than terminated.
    tail_obs_history: jax.Array  # [B, n_agents, h, obs_dim]
    tail_global_state: jax.Array  # [B, state_dim]
    steps_to_tail: jax.Array  # [B] float: env steps from t to the episode's end
    tail_truncated: jax.Array  # [B] bool: the episode ended by its time limit
    # n-step TD target pieces (HATD3 / HASAC): y = nstep_reward + nstep_discount * V(nstep state). With
    # n_step = 1 they are reward, gamma (1 - terminal), next_global_state and next_obs_history.
    nstep_reward: jax.Array  # [B]: sum_{k<m} gamma^k r_{t+k}, m = min(n, steps to the episode's end)
    nstep_discount: jax.Array  # [B]: gamma^m, 0 where the episode terminated within the m steps
    nstep_global_state: jax.Array  # [B, state_dim]: the state reached after the m steps (pre-reset)
    nstep_obs_history: jax.Array  # [B, n_agents, h, obs_dim]: the histories ending there
    # For a latent policy: t_in_episode == 0 picks episode starts, whose returns_to_go is the episode's
    # discounted return and global_state its initial state (MAVEN's hierarchical policy objective).
    t_in_episode: jax.Array  # [B] int32: env step index of t within its episode
    latent: Any = None  # pytree of [B, ...]: the episode latent t's action was taken under

    @property
    def obs(self) -> jax.Array:
        return self.obs_history[..., -1, :]

    @property
    def next_obs(self) -> jax.Array:
        return self.next_obs_history[..., -1, :]


@struct.dataclass
class Trajectory:
    """One on-policy rollout, time-major: [T, n_envs, ...]. Row t is the transition taken at step t."""

    obs_history: jax.Array  # [T, E, n_agents, h, obs_dim]: histories the actions were taken on
    global_state: jax.Array  # [T, E, state_dim]: state the actions were taken in
    actions: jax.Array  # [T, E, n_agents, act_dim]: as `act` returned them (before the env's clipping)
    reward: jax.Array  # [T, E]
    terminal: jax.Array  # [T, E] bool: no bootstrap
    truncated: jax.Array  # [T, E] bool: time limit, bootstrap from next_global_state
    next_global_state: jax.Array  # [T, E, state_dim]: the state reached (before any auto-reset)
    next_obs: jax.Array  # [T, E, n_agents, obs_dim]: the observations reached (before any auto-reset)
    latent: Any = None  # pytree of [T, E, ...]: the episode latent each action was taken under
