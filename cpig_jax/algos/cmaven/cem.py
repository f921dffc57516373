"""The cross-entropy method (CEM) over the action box [-1, 1]^d: greedy actions of a continuous Q function.

FACMAC's Q-based agents (COMIX; Peng et al., NeurIPS 2021) pick the greedy action of each agent's utility
with CEM: sample `n_samples` pre-squash Gaussian points u ~ N(mu, sigma^2) (mu = 0, sigma = 1 at first),
score a = tanh(u), refit mu and sigma to the `n_elites` best u, for `n_iters` rounds (FACMAC: 64 samples,
6 elites, 2 rounds). Here every batch element (e.g. every agent of every env) has its own Gaussian and its
own elites, so one call maximises many independent utilities at once, as a monotonic mixer permits.
Returned is the best point scored in any round, the final mean tanh(mu) included (FACMAC returns the best
sample of the last round; keeping the best of all rounds makes the result monotone in the rounds run).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp


class CEMResult(NamedTuple):
    action: jax.Array  # [*batch, d]: the best point found, in [-1, 1]^d
    value: jax.Array  # [*batch]: its score
    mean_values: jax.Array  # [n_iters + 1, *batch]: score at tanh(mu) before the first refit and after each


def check_cem_sizes(n_samples: int, n_elites: int, n_iters: int) -> None:
    """ValueError naming the bad size, before anything is traced."""
    for name, value in (("n_samples", n_samples), ("n_elites", n_elites), ("n_iters", n_iters)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"CEM {name}={value!r}: must be an integer >= 1")
    if not 2 <= n_elites <= n_samples:
        raise ValueError(f"CEM n_elites={n_elites}: must lie in [2, n_samples={n_samples}] (a std needs 2)")


def elites(samples: jax.Array, scores: jax.Array, n_elites: int) -> jax.Array:
    """The `n_elites` highest-scoring samples per batch element: samples [N, *batch, d], scores [N, *batch]
    -> [n_elites, *batch, d]."""
    _, top = jax.lax.top_k(jnp.moveaxis(scores, 0, -1), n_elites)  # [*batch, k]
    picked = jnp.take_along_axis(jnp.moveaxis(samples, 0, -2), top[..., None], axis=-2)  # [*batch, k, d]
    return jnp.moveaxis(picked, -2, 0)


def cem_maximize(
    score_fn: Callable[[jax.Array], jax.Array],
    key: jax.Array,
    shape: tuple[int, ...],
    n_samples: int = 64,
    n_elites: int = 6,
    n_iters: int = 2,
    init_std: float = 1.0,
) -> CEMResult:
    """Maximise `score_fn` over [-1, 1]^d independently for every batch element.

    score_fn: actions [M, *batch, d] -> scores [M, *batch] (M = n_samples, or 1 for the mean), element-wise
    in the batch. shape: (*batch, d). Elites are refitted in the pre-tanh space (FACMAC), std unbiased.
    """
    check_cem_sizes(n_samples, n_elites, n_iters)
    mu = jnp.zeros(shape)
    sigma = jnp.full(shape, init_std)

    def round_(carry, round_key):
        mu, sigma, best_action, best_value = carry
        pre = mu + sigma * jax.random.normal(round_key, (n_samples,) + tuple(shape))
        actions = jnp.tanh(pre)
        scores = score_fn(actions)
        i = jnp.argmax(scores, axis=0)  # [*batch]
        sample_best = jnp.take_along_axis(actions, i[None, ..., None], axis=0)[0]
        sample_value = jnp.max(scores, axis=0)
        better = sample_value > best_value
        best_action = jnp.where(better[..., None], sample_best, best_action)
        best_value = jnp.maximum(sample_value, best_value)
        top = elites(pre, scores, n_elites)
        mu, sigma = jnp.mean(top, axis=0), jnp.std(top, axis=0, ddof=1)
        mean_value = score_fn(jnp.tanh(mu)[None])[0]
        better = mean_value > best_value
        best_action = jnp.where(better[..., None], jnp.tanh(mu), best_action)
        best_value = jnp.maximum(mean_value, best_value)
        return (mu, sigma, best_action, best_value), mean_value

    start_value = score_fn(jnp.tanh(mu)[None])[0]
    carry = (mu, sigma, jnp.tanh(mu), start_value)
    # Round i's key is fold_in(key, i): the first rounds do not depend on how many follow.
    round_keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n_iters))
    (_, _, action, value), mean_values = jax.lax.scan(round_, carry, round_keys)
    return CEMResult(action, value, jnp.concatenate([start_value[None], mean_values], axis=0))
