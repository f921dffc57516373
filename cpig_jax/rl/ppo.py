"""PPO's pieces, shared by MAPPO and MAT: GAE advantages, MAPPO's value normaliser (ValueNorm), the clipped
surrogate and clipped value loss, and the diagonal Gaussian's log-probability and entropy."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

STD_SCALE = 0.5  # HARL's std_y_coef: std = STD_SCALE * sigmoid(w), at most 0.5 in the [-1, 1] action box
VALUE_NORM_BETA = 0.99999  # MAPPO ValueNorm's EMA rate (with debiasing, close to a running average)
VALUE_NORM_MIN_VAR = 1e-2  # MAPPO ValueNorm's variance floor
LOG_2PI = math.log(2.0 * math.pi)


@struct.dataclass
class ValueNormState:
    """MAPPO's ValueNorm: EMA of the first two moments of the returns, debiased as in Adam."""

    mean: jax.Array  # []
    mean_sq: jax.Array  # []
    debias: jax.Array  # [] sum of the EMA weights so far


def init_value_norm() -> ValueNormState:
    zero = jnp.zeros((), jnp.float32)
    return ValueNormState(zero, zero, zero)


def value_norm_update(
    state: ValueNormState, values: jax.Array, beta: float = VALUE_NORM_BETA
) -> ValueNormState:
    """One EMA step with the batch mean of `values` and of their squares (MAPPO ValueNorm.update)."""
    return ValueNormState(
        mean=beta * state.mean + (1.0 - beta) * jnp.mean(values),
        mean_sq=beta * state.mean_sq + (1.0 - beta) * jnp.mean(values**2),
        debias=beta * state.debias + (1.0 - beta),
    )


def value_norm_stats(state: ValueNormState) -> tuple[jax.Array, jax.Array]:
    """Debiased (mean, std); std floored at sqrt(VALUE_NORM_MIN_VAR)."""
    d = jnp.maximum(state.debias, 1e-5)
    mean, mean_sq = state.mean / d, state.mean_sq / d
    return mean, jnp.sqrt(jnp.maximum(mean_sq - mean**2, VALUE_NORM_MIN_VAR))


def gae_advantages(
    reward: jax.Array, value: jax.Array, next_value: jax.Array, terminal: jax.Array, done: jax.Array,
    gamma: jax.Array, lam: float,
) -> jax.Array:  # fmt: skip
    """Generalised advantage estimation (Schulman et al. 2016 eq. 16), time-major [T, ...]:

    delta_t = r_t + gamma (1 - terminal_t) V(s'_t) - V(s_t),  A_t = delta_t + gamma lam (1 - done_t) A_{t+1},
    with s'_t the state the step reached (before auto-reset), so a time-limit truncation bootstraps from
    V(s'_t) while the recursion stops at every episode end; A after the last step is 0.
    """
    delta = reward + gamma * (1.0 - terminal.astype(reward.dtype)) * next_value - value
    keep = gamma * lam * (1.0 - done.astype(reward.dtype))

    def backwards(later, inputs):
        d, k = inputs
        adv = d + k * later
        return adv, adv

    _, advantages = jax.lax.scan(backwards, jnp.zeros_like(delta[0]), (delta, keep), reverse=True)
    return advantages


def ppo_clipped_objective(ratio: jax.Array, advantage: jax.Array, clip: float) -> jax.Array:
    """PPO's clipped surrogate (Schulman et al. 2017 eq. 7), to be maximised:
    E[min(r A, clip(r, 1 - eps, 1 + eps) A)]."""
    return jnp.mean(jnp.minimum(ratio * advantage, jnp.clip(ratio, 1.0 - clip, 1.0 + clip) * advantage))


def huber(error: jax.Array, delta: float) -> jax.Array:
    """Huber loss: e^2 / 2 for |e| <= delta, delta (|e| - delta / 2) beyond (MAPPO's huber_loss)."""
    abs_e = jnp.abs(error)
    return jnp.where(abs_e <= delta, 0.5 * error**2, delta * (abs_e - 0.5 * delta))


def clipped_value_loss(
    values: jax.Array, old_values: jax.Array, targets: jax.Array, clip: float, delta: float
) -> jax.Array:
    """MAPPO's clipped value loss (Yu et al. 2022, §value clipping): with V_clip = V_old + clip(V - V_old,
    -eps, eps), E[max(huber(y - V), huber(y - V_clip))], all in normalised value units."""
    clipped = old_values + jnp.clip(values - old_values, -clip, clip)
    return jnp.mean(jnp.maximum(huber(targets - values, delta), huber(targets - clipped, delta)))


def gaussian_log_prob(actions: jax.Array, mean: jax.Array, std: jax.Array, mask: jax.Array) -> jax.Array:
    """log N(actions; mean, diag std^2), summed over the action entries where mask = 1."""
    z = (actions - mean) / std
    return jnp.sum(mask * (-0.5 * z**2 - jnp.log(std) - 0.5 * LOG_2PI), axis=-1)


def gaussian_entropy(std: jax.Array, mask: jax.Array) -> jax.Array:
    """Entropy of the diagonal Gaussian over the entries where mask = 1: sum (1/2 + log(2 pi)/2 + log std)."""
    return jnp.sum(mask * (0.5 + 0.5 * LOG_2PI + jnp.log(std)), axis=-1)


def minibatch_epochs(step, learner, samples, key: jax.Array, n_epochs: int, n_minibatches: int):
    """PPO's optimisation loop: `n_epochs` passes over `samples` (a pytree with a leading sample axis), each
    in a fresh random order cut into `n_minibatches` equal minibatches, `step(learner, minibatch) ->
    (learner, metrics)` on each in turn. Returns (learner, metrics stacked [n_epochs, n_minibatches])."""
    n = jax.tree.leaves(samples)[0].shape[0]

    def epoch(learner, k):
        order = jax.random.permutation(k, n).reshape(n_minibatches, n // n_minibatches)
        minibatches = jax.tree.map(lambda x: x[order], samples)  # leading [n_minibatches, batch]
        return jax.lax.scan(step, learner, minibatches)

    return jax.lax.scan(epoch, learner, jax.random.split(key, n_epochs))
