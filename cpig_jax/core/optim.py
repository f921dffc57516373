"""Gradient application and target-network averaging, shared by every learner.

`adam(grad_clip)` is the clipped Adam every learner builds ONCE and shares between its parameter groups.
It fixes no learning rate: the rate lives in the optimiser state (optax's injected hyperparameters),
written there by `init_opt` from the traced, sweepable hyperparameter, and every `update` reads it from
the state. (Passing
the rate at update time instead, to an optimiser without injected hyperparameters, changed the training
numbers at float32 rounding, ~2e-6 relative after one chunk: this keeps them bit-identical.)
The clip and Adam run on ONE raveled vector per parameter group (`flatten`): on a GPU, launch-bound at these
network sizes, that is a few kernels per group instead of a few per leaf (BENCHMARKS.md).
"""

from __future__ import annotations

from typing import Any

import jax
import optax
from jax.flatten_util import ravel_pytree


def flatten(inner: optax.GradientTransformation) -> optax.GradientTransformation:
    """`inner` on the raveled parameters and gradients, its state of flat vectors: `optax.flatten`'s
    transformation, written here because that one cannot take a tree with no leaves (it concatenates an
    empty list), which a parameter-free critic has; `ravel_pytree` gives a [0] vector there."""

    def update(updates, state, params=None):
        flat, unravel = ravel_pytree(updates)
        flat, state = inner.update(flat, state, None if params is None else ravel_pytree(params)[0])
        return unravel(flat), state

    return optax.GradientTransformation(lambda params: inner.init(ravel_pytree(params)[0]), update)


def adam(grad_clip: float) -> optax.GradientTransformation:
    """Adam behind a global-norm clip, built once per learner; its learning rate comes from `init_opt`.
    Its state holds flat vectors (moments of the raveled parameters), not one array per leaf."""
    return flatten(
        optax.chain(
            optax.clip_by_global_norm(grad_clip),
            optax.inject_hyperparams(optax.adam)(learning_rate=0.0),  # placeholder: `init_opt` sets the rate
        )
    )


def init_opt(tx: optax.GradientTransformation, params: Any, learning_rate: jax.Array) -> optax.OptState:
    """`tx`'s state for `params` with its learning rate set to `learning_rate` (traced: sweeps work)."""
    return optax.tree_utils.tree_set(tx.init(params), learning_rate=learning_rate)


def tree_ema(ema: Any, new: Any, decay: jax.Array) -> Any:
    """ema <- decay * ema + (1 - decay) * new, leaf by leaf (Polyak averaging of target networks; CPIG's
    EMA policy). A Polyak rate tau is decay = 1 - tau."""
    return jax.tree.map(lambda e, n: decay * e + (1.0 - decay) * n, ema, new)
