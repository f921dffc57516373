"""The clipped double-Q TD target (eq. 7), its n-step form over the replay buffer's n-step fields (CPIG,
HATD3 and CMAE's two HATD3 learners) and the twin-critic regression loss (CPIG, HATD3, HASAC, CMAE).
CMAVEN's target is over its mixed Q_tot and stays in its module."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def td_target(reward: jax.Array, terminal: jax.Array, next_q: jax.Array, gamma: jax.Array) -> jax.Array:
    """Eq. 7 target with clipped double-Q: y = r + gamma (1 - terminal) min_i Q_target_i(s', u').

    `next_q`: [2, B] target-critic values at the next state and next actions. Time-limit truncation is not
    terminal, so truncated transitions bootstrap.
    """
    return reward + gamma * (1.0 - terminal.astype(reward.dtype)) * jnp.min(next_q, axis=0)


def critic_loss(q: jax.Array, target: jax.Array) -> jax.Array:
    """Eq. 7: sum over the twin critics of E[(Q_i(s, u) - y)^2], y held fixed. `q`: [2, B]."""
    return jnp.sum(jnp.mean(jnp.square(q - jax.lax.stop_gradient(target)[None]), axis=-1))


def nstep_td_target(nstep_reward: jax.Array, nstep_discount: jax.Array, next_q: jax.Array) -> jax.Array:
    """HARL's n-step clipped double-Q target: y = R^(n) + discount * min_j Q_target_j(s_{t+m}, a'), with
    discount = gamma^m (0 if terminated within the m steps) from the buffer. `next_q`: [2, B]. With n = 1
    (R = r, discount = gamma (1 - terminal)) it is `td_target` exactly."""
    return nstep_reward + nstep_discount * jnp.min(next_q, axis=0)
