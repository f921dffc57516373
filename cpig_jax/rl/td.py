"""The clipped double-Q TD target and the twin-critic regression loss (eq. 7), shared by CPIG, HATD3,
HASAC, CMAVEN and CMAE."""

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
