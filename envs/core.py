"""The multi-agent environment API that every environment in this project shares.

An environment is an immutable Python object holding static settings; its `reset` and `step` are pure
functions of (state, actions, key) and therefore jit- and vmap-able (Gymnax style). Subclasses provide the
physics (`reset_state`, `step_state`) and observations (`agent_obs`, `global_state`); this base class adds
what is common: action clipping and masking, padding + one-hot agent ids, truncation at the time limit and
auto-reset that keeps the pre-reset observation for bootstrapping.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import options


@struct.dataclass
class TimeStep:
    """What `reset` and `step` return besides the state.

    After an auto-reset, `obs`/`global_state` belong to the new episode while `final_obs`/
    `final_global_state` are the observation of the state the transition actually reached; when the
    transition did not end an episode the two pairs are equal.
    """

    obs: jax.Array  # [n_agents, obs_dim]: padded per-agent observation, then a one-hot agent id
    global_state: jax.Array  # [state_dim]
    reward: jax.Array  # []: team reward of the transition just taken (0 at reset)
    terminal: jax.Array  # [] bool: the episode ended for a reason inside the MDP (no bootstrap)
    truncated: jax.Array  # [] bool: the episode hit its time limit (bootstrap through it)
    final_obs: jax.Array  # [n_agents, obs_dim]
    final_global_state: jax.Array  # [state_dim]
    info: dict[str, jax.Array]  # env-specific scalars of the reached (pre-reset) state

    @property
    def done(self) -> jax.Array:
        return jnp.logical_or(self.terminal, self.truncated)


def tree_where(cond: jax.Array, on_true: Any, on_false: Any) -> Any:
    """Select between two pytrees of the same structure with a scalar predicate."""
    return jax.tree.map(lambda a, b: jnp.where(cond, a, b), on_true, on_false)


class MultiAgentEnv:
    """Base class. Subclasses set the spec attributes in `__init__` and implement the four hooks."""

    name: str
    reward_type: str  # "dense" | "sparse"
    n_agents: int
    obs_sizes: tuple[int, ...]  # true per-agent observation sizes, before padding and agent id
    act_sizes: tuple[int, ...]  # true per-agent action sizes, before padding
    state_dim: int
    episode_length: int
    # [n_agents, max(obs_sizes)] int32 indices into the global state, -1 where padded; None when agent
    # observations are not slices of the global state. Lets a replay buffer store the state once.
    obs_index: np.ndarray | None = None

    def set_options(self, rules: Mapping[str, options.Rule], values: Mapping[str, Any]) -> None:
        """Check a constructor's options against `rules` and keep each, parsed, as an attribute.

        `values` is the constructor's `locals()` taken first thing, so the table must name every keyword
        argument (`envs.options.check_options`); `reward` is kept as `reward_type`. Call it before building
        anything, so a bad value is reported before any model is loaded or compiled.
        """
        for option, value in options.check_options(self.name, rules, values).items():
            setattr(self, "reward_type" if option == "reward" else option, value)

    # ----- spec derived from the attributes above -----
    @property
    def obs_dim(self) -> int:
        return max(self.obs_sizes) + self.n_agents

    @property
    def act_dim(self) -> int:
        return max(self.act_sizes)

    @property
    def action_mask(self) -> np.ndarray:
        """[n_agents, act_dim] float32, 1 where the agent really has that action entry."""
        mask = np.zeros((self.n_agents, self.act_dim), np.float32)
        for i, size in enumerate(self.act_sizes):
            mask[i, :size] = 1.0
        return mask

    # ----- hooks for subclasses -----
    def reset_state(self, key: jax.Array) -> Any:
        """A fresh episode's state; it must have an int32 field `step` equal to 0."""
        raise NotImplementedError

    def step_state(self, state: Any, actions: jax.Array) -> tuple[Any, jax.Array, jax.Array]:
        """Advance one env step with actions in [-1, 1] (already clipped and masked).

        Returns (next_state with `step` incremented, team reward [], terminal [] bool).
        """
        raise NotImplementedError

    def agent_obs(self, state: Any) -> jax.Array:
        """[n_agents, max(obs_sizes)] observations, each zero-padded at the end."""
        raise NotImplementedError

    def global_state(self, state: Any) -> jax.Array:
        """[state_dim] global state."""
        raise NotImplementedError

    def info(self, state: Any) -> dict[str, jax.Array]:
        """Env-specific scalars computed from a state (same keys for every state)."""
        return {}

    # ----- the public API -----
    def observe(self, state: Any) -> jax.Array:
        """Padded observations with the one-hot agent id appended: [n_agents, obs_dim]."""
        ids = jnp.eye(self.n_agents, dtype=jnp.float32)
        return jnp.concatenate([self.agent_obs(state).astype(jnp.float32), ids], axis=-1)

    def obs_from_global(self, global_state: jax.Array) -> jax.Array:
        """Rebuild `observe(state)` from `global_state(state)` through `obs_index` (any leading dims)."""
        if self.obs_index is None:
            raise ValueError(f"{self.name}: agent observations are not slices of the global state")
        index = jnp.asarray(self.obs_index)
        gathered = jnp.take(global_state, jnp.maximum(index, 0), axis=-1)
        gathered = jnp.where(index >= 0, gathered, 0.0)
        ids = jnp.broadcast_to(
            jnp.eye(self.n_agents, dtype=gathered.dtype), gathered.shape[:-1] + (self.n_agents,)
        )
        return jnp.concatenate([gathered, ids], axis=-1)

    # `reset` and `step` call the physics hooks through these jitted copies, one per env object: every
    # program that steps the env (training, evaluation, warm-up and learning chunks, playback) then shares
    # one trace of each at a given shape (vmap traces a jitted function at its unbatched shapes). Tracing an
    # MJX step takes seconds; XLA inlines the call, so the compiled programs are the same.
    @functools.cached_property
    def jit_reset_state(self):
        return jax.jit(self.reset_state)

    @functools.cached_property
    def jit_step_state(self):
        return jax.jit(self.step_state)

    def reset(self, key: jax.Array) -> tuple[Any, TimeStep]:
        state = self.jit_reset_state(key)
        obs, gstate = self.observe(state), self.global_state(state).astype(jnp.float32)
        false = jnp.zeros((), bool)
        timestep = TimeStep(
            obs, gstate, jnp.zeros((), jnp.float32), false, false, obs, gstate, self.info(state)
        )
        return state, timestep

    def step(self, state: Any, actions: jax.Array, key: jax.Array) -> tuple[Any, TimeStep]:
        """One env step with auto-reset. `actions`: [n_agents, act_dim] in [-1, 1]."""
        out_state, timestep, _ = self.step_with_final(state, actions, key)
        return out_state, timestep

    def step_with_final(self, state: Any, actions: jax.Array, key: jax.Array) -> tuple[Any, TimeStep, Any]:
        """`step`, and the state it reached before any auto-reset (an ended episode's final state, whose
        observation and global state are the timestep's `final_obs` / `final_global_state`)."""
        if actions.shape != (self.n_agents, self.act_dim):
            raise ValueError(
                f"{self.name}: actions must have shape {(self.n_agents, self.act_dim)}, got {actions.shape}"
            )
        actions = jnp.clip(actions, -1.0, 1.0) * jnp.asarray(self.action_mask)
        next_state, reward, terminal = self.jit_step_state(state, actions)
        terminal = jnp.asarray(terminal, bool)
        truncated = jnp.logical_and(next_state.step >= self.episode_length, jnp.logical_not(terminal))
        final_obs = self.observe(next_state)
        final_gstate = self.global_state(next_state).astype(jnp.float32)
        info = self.info(next_state)
        done = jnp.logical_or(terminal, truncated)
        reset_state = self.jit_reset_state(key)
        out_state = tree_where(done, reset_state, next_state)
        obs = jnp.where(done, self.observe(reset_state), final_obs)
        gstate = jnp.where(done, self.global_state(reset_state).astype(jnp.float32), final_gstate)
        timestep = TimeStep(
            obs, gstate, jnp.asarray(reward, jnp.float32), terminal, truncated, final_obs, final_gstate, info
        )
        return out_state, timestep, next_state

    def random_actions(self, key: jax.Array) -> jax.Array:
        """Uniform actions in [-1, 1], zero where masked."""
        u = jax.random.uniform(key, (self.n_agents, self.act_dim), minval=-1.0, maxval=1.0)
        return u * jnp.asarray(self.action_mask)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(name={self.name!r}, reward={self.reward_type!r}, "
            f"n_agents={self.n_agents}, "
            f"obs_sizes={self.obs_sizes}, act_sizes={self.act_sizes}, state_dim={self.state_dim}, "
            f"episode_length={self.episode_length})"
        )
