"""How stochastic a behaviour policy still is: the spread of fresh action draws at fixed states, logged by
the learners whose policies draw from noise (CPIG and its variants, HASAC)."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

# The behaviour-policy stochasticity metrics (`action_std`): STD_DRAWS fresh draws per state, on the first
# STD_STATES states of each update's batch (a uniform replay sample, so a random subset). The logged value
# is the mean over a chunk's updates, so few states suffice: on CPU (paper nets, Navigation, batch 256)
# 8 states cost no measurable update time, 16 cost 6%, 64 cost 54%.
STD_DRAWS = 8
STD_STATES = 8
STD_METRICS = ("action_std_z", "action_std_total")


def action_std(sample_fn: Callable, key: jax.Array, k: int = STD_DRAWS, mask: jax.Array | None = None):
    """Mean per-entry sample standard deviation over k draws of `sample_fn(key) -> actions [..., A]`.

    A consistency policy can lose its stochasticity: once the Q term dominates eq. 6, f(o, z, T) may learn
    to ignore z and exploration is left to the Gaussian noise alone. This measures it: the k draws use the
    keys split from `key`; at every entry (state, agent, action dim) the std over the draws is the unbiased
    one, sqrt(sum_j (a_j - mean)^2 / (k - 1)); the result is the mean of those stds over the entries where
    `mask` (broadcast to the action shape; None: all) is 1, so padded action dims of heterogeneous agents
    do not count. Deviations are taken from the first draw (the shifted-data formula), so k equal draws
    give exactly 0. Not differentiated (a logged diagnostic)."""
    if k < 2:
        raise ValueError(f"k={k}: a standard deviation needs >= 2 draws")
    draws = jax.lax.stop_gradient(jax.vmap(sample_fn)(jax.random.split(key, k)))  # [k, ..., A]
    dev = draws - draws[0]
    var = (jnp.sum(dev**2, axis=0) - jnp.sum(dev, axis=0) ** 2 / k) / (k - 1)
    std = jnp.sqrt(jnp.maximum(var, 0.0))
    if mask is None:
        return jnp.mean(std)
    weight = jnp.broadcast_to(jnp.asarray(mask, std.dtype), std.shape)
    return jnp.sum(std * weight) / jnp.maximum(jnp.sum(weight), 1.0)
