"""Gradient application and target-network averaging, shared by every learner.

`adam(grad_clip)` is the clipped Adam every learner builds ONCE and shares between its parameter groups.
It fixes no learning rate: the rate lives in the optimiser state (optax's injected hyperparameters),
written there by `init_opt` from the traced, sweepable hyperparameter, and every `update` reads it from
the state. (Passing
the rate at update time instead, to an optimiser without injected hyperparameters, changed the training
numbers at float32 rounding, ~2e-6 relative after one chunk: this keeps them bit-identical.)
The clip and Adam run on ONE raveled vector per parameter group (`flatten`): on a GPU, launch-bound at these
network sizes, that is a few kernels per group instead of a few per leaf (BENCHMARKS.md). A learner that
also STORES its parameters as one vector per group (`Flat`: CPIG, HATD3, CMAE) writes them, their EMA and
their targets with one kernel each as well in the CPU's compiled program; on an H200 that storage made
CPIG's training iteration 3% slower, not faster (BENCHMARKS.md, 2026-12-25).
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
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


@jax.tree_util.register_pytree_with_keys_class
class Flat:
    """A parameter tree stored as ONE vector: its leaves raveled in `jax.tree.leaves` order (the order of
    `ravel_pytree`, so the clipped Adam of `adam` sees the same vector as before) along the last axis,
    leading axes (agents, seeds) kept. It is a pytree with one leaf, `flat`, so the Adam step, the
    parameter add and the EMA / target averages (`tree_ema`) are one elementwise pass over the vector each,
    where a tree of L leaves took L kernels to write (BENCHMARKS.md, "Parameters stored as flat vectors").
    `.tree` gives the tree back, as slices of the vector, for the networks to apply; gradients through it
    come back as a Flat. The layout (tree structure and leaf shapes) is static."""

    def __init__(self, flat: jax.Array, layout: tuple):
        self.flat, self.layout = flat, layout

    def tree_flatten_with_keys(self):
        return ((jax.tree_util.GetAttrKey("flat"), self.flat),), self.layout

    @classmethod
    def tree_unflatten(cls, layout, children):
        return cls(children[0], layout)

    @classmethod
    def of(cls, tree: Any) -> Flat:
        """`tree` (float32 leaves, no leading axes) as one vector."""
        leaves, treedef = jax.tree.flatten(tree)
        flat = jnp.concatenate([jnp.ravel(x) for x in leaves]) if leaves else jnp.zeros((0,), jnp.float32)
        return cls(flat, (treedef, tuple(tuple(x.shape) for x in leaves)))

    @property
    def tree(self) -> Any:
        """The parameter tree: each leaf a slice of the vector, with the vector's leading axes in front."""
        treedef, shapes = self.layout
        lead, leaves, start = self.flat.shape[:-1], [], 0
        for shape in shapes:
            size = math.prod(shape)
            leaves.append(self.flat[..., start : start + size].reshape(*lead, *shape))
            start += size
        return jax.tree.unflatten(treedef, leaves)
