"""CPIG's losses as pure functions (critic, policy, reference mask and actor objective).

The consistency reference loss itself (eq. 12) is `cpig_jax.consistency.reference_loss`; the intention
learner's losses (eqs. 8-11) are in `cpig_jax.intention`.
"""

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


def policy_loss(q_new: jax.Array, normalize: bool) -> jax.Array:
    """Eq. 6 (MADDPG-style): -E[Q(s, u_a ~ pi_a(o_a), u_-a from the buffer)] for one agent; `q_new`: [B].

    With `normalize`, divided by stop_grad(mean |Q|) so that eta and alpha keep their meaning whatever the
    reward scale (CPQL / TD3+BC practice; a choice, see README).
    """
    loss = -jnp.mean(q_new)
    if normalize:
        loss = loss / jax.lax.stop_gradient(jnp.maximum(jnp.mean(jnp.abs(q_new)), 1e-6))
    return loss


def reference_mask(returns_to_go: jax.Array, q_policy: jax.Array) -> jax.Array:
    """Self-reference set B+ (SPEC 1.5): 1 where the stored return-to-go R >= Q(o, u_a ~ pi_a).

    Transitions whose episode has not ended carry R = -inf and never enter.
    """
    return (returns_to_go >= jax.lax.stop_gradient(q_policy)).astype(jnp.float32)


def masked_mean(values: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of `values` over the entries where `mask` is 1 (0 when none are)."""
    return jnp.sum(values * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def actor_loss(pi_loss: jax.Array, ref_loss: jax.Array, eta: jax.Array, alpha: jax.Array) -> jax.Array:
    """Combined actor objective: eta * policy loss (eq. 6) + alpha * reference loss (eq. 12)."""
    return eta * pi_loss + alpha * ref_loss
