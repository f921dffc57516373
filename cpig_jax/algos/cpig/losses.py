"""CPIG's losses as pure functions (policy, reference mask and actor objective); the critic's TD target
and loss, shared with the other off-policy learners, are `cpig_jax.rl.td`.

The consistency reference loss itself (eq. 12) is `cpig_jax.algos.cpig.consistency.reference_loss`;
the intention learner's losses (eqs. 8-11) are in `cpig_jax.algos.cpig.intention`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def policy_loss(q_new: jax.Array, normalize: bool, floor: float = 1.0) -> jax.Array:
    """Eq. 6 (MADDPG-style): -E[Q(s, u_a ~ pi_a(o_a), u_-a from the buffer)] for one agent; `q_new`: [B].

    With `normalize`, divided by stop_grad(max(mean |Q|, floor)) so that eta and alpha keep their meaning
    whatever the reward scale (CPQL / TD3+BC practice; a choice, see docs/design_choices.md). The floor
    matters on sparse rewards: before the first reward Q is critic noise near 0, and dividing by its own size
    would turn that noise into a unit-strength gradient that dwarfs alpha * L_ref; with the floor the Q term
    stays as small as Q is (|loss| <= mean |Q| / floor).
    """
    loss = -jnp.mean(q_new)
    if normalize:
        loss = loss / jax.lax.stop_gradient(jnp.maximum(jnp.mean(jnp.abs(q_new)), floor))
    return loss


def reference_mask(
    returns_to_go: jax.Array,
    q_policy: jax.Array,
    margin: float = 0.0,
    baseline_returns: jax.Array | None = None,
) -> jax.Array:
    """Self-reference set B+ (docs/reference.md §1.5 with a margin; docs/design_choices.md), per sample.

    1 where the return-to-go R (bootstrapped at a time limit, when the learner does so) satisfies
    R >= Q(o, u_a ~ pi_a) + margin and, given `baseline_returns` (the empirical returns, same shape), where
    that empirical return is above the mean of the batch's finite ones (the trailing axis). Transitions
    whose episode has not ended carry R = -inf and never enter. The paper's rule is margin 0 without the
    baseline; with it, about half of every batch enters on a sparse task before any reward (R = 0, or
    the critic's own tail value, against Q that is critic noise around 0), and the reference loss then
    clones warm-up and random actions. The baseline asks a transition to have earned more than the others
    did, so while every empirical return is equal (no reward seen yet) nothing enters.
    """
    mask = returns_to_go >= jax.lax.stop_gradient(q_policy) + margin
    if baseline_returns is not None:
        finite = jnp.isfinite(baseline_returns)
        total = jnp.sum(jnp.where(finite, baseline_returns, 0.0), axis=-1, keepdims=True)
        mean = total / jnp.maximum(jnp.sum(finite, axis=-1, keepdims=True), 1)
        mask = mask & (baseline_returns > mean)
    return mask.astype(jnp.float32)


def masked_mean(values: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of `values` over the entries where `mask` is 1 (0 when none are)."""
    return jnp.sum(values * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def actor_loss(pi_loss: jax.Array, ref_loss: jax.Array, eta: jax.Array, alpha: jax.Array) -> jax.Array:
    """Combined actor objective: eta * policy loss (eq. 6) + alpha * reference loss (eq. 12)."""
    return eta * pi_loss + alpha * ref_loss
