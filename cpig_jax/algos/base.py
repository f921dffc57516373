"""The interface every off-policy algorithm presents to the trainer.

An `Algorithm` is a bundle of pure functions over an algorithm-specific learner pytree; the trainer owns
envs, replay, evaluation and the scan, and never looks inside the learner.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import optax


class Algorithm(NamedTuple):
    name: str
    # (key, hparams) -> learner state pytree
    init: Callable[[jax.Array, Any], Any]
    # (learner, obs_history [n_agents, h, obs_dim] of ONE env, key, hparams, explore: static bool)
    #   -> actions [n_agents, act_dim] in [-1, 1]
    act: Callable[..., jax.Array]
    # (learner, Batch, key, hparams) -> (learner, metrics dict of scalars); one gradient update
    update: Callable[..., tuple[Any, dict[str, jax.Array]]]
    metric_names: tuple[str, ...]


def adam(learning_rate: jax.Array, grad_clip: float) -> optax.GradientTransformation:
    """Adam behind a global-norm clip; the learning rate sits in the optimiser state, so it can be traced."""
    return optax.chain(
        optax.clip_by_global_norm(grad_clip), optax.inject_hyperparams(optax.adam)(learning_rate=learning_rate)
    )


def split_keys(key: jax.Array, n: int) -> jax.Array:
    return jax.random.split(key, n)
