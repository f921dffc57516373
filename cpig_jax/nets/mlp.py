"""Small network building blocks shared by the policy, the intention learner and the critics."""

from __future__ import annotations

import math
from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np


def _mish_value(x: jax.Array) -> jax.Array:
    return x * jnp.tanh(jax.nn.softplus(x))


@jax.custom_vjp
def mish(x: jax.Array) -> jax.Array:
    """Mish activation, x * tanh(softplus(x)) (the activation of CPQL's and CPIG's policy MLP).

    Its derivative is given by hand (`_mish_bwd`) so that reverse mode keeps one tensor per activation, its
    input, instead of autodiff's intermediates of softplus and tanh: in the 5-seed CPIG update the
    elementwise kernels move the [seeds, agents, batch, 256] activations through memory several times each
    (GPU profile, BENCHMARKS.md). The backward pass recomputes the slope from that input in the kernel
    that multiplies it with the cotangent, so each layer costs one elementwise kernel per pass. The value
    is the same expression; the derivative is the exact one, written in jax ops so that it differentiates
    again."""
    return _mish_value(x)


def _mish_slope(x: jax.Array) -> jax.Array:
    # d/dx x tanh(sp(x)) = tanh(sp(x)) + x sech^2(sp(x)) sp'(x), with sp' = sigmoid and sech^2 = 1 - tanh^2.
    # sp(x) is written log1p(exp(x)) here, not as the value's softplus: XLA then finds no subexpression
    # shared with the forward pass, and computes the slope inside the backward kernel that multiplies it
    # with the cotangent instead of keeping tanh(sp(x)) as a third tensor between the passes.
    tanh_sp = jnp.tanh(jnp.log1p(jnp.exp(x)))
    return tanh_sp + x * jax.nn.sigmoid(x) * (1.0 - tanh_sp * tanh_sp)


def _mish_fwd(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    return _mish_value(x), x


def _mish_bwd(x: jax.Array, g: jax.Array) -> tuple[jax.Array]:
    return (_mish_slope(x) * g,)


mish.defvjp(_mish_fwd, _mish_bwd)


def _gelu_value(x: jax.Array) -> jax.Array:
    return jax.nn.gelu(x, approximate=False)


@jax.custom_vjp
def _exact_gelu(x: jax.Array) -> jax.Array:
    """Exact (erf) GELU, x Phi(x): PyTorch's nn.GELU, what the reference implementations use (JAX defaults
    to the tanh approximation). Its derivative is given by hand for the reason of `mish`'s: reverse mode
    keeps the input and the backward kernel recomputes the slope, one elementwise kernel per pass."""
    return _gelu_value(x)


def _gelu_slope(x: jax.Array) -> jax.Array:
    # d/dx x Phi(x) = Phi(x) + x phi(x). Phi's erfc argument is written x * -sqrt(1/2), the value's
    # -x * sqrt(1/2) to the bit, so that XLA shares nothing with the forward pass (see `_mish_slope`).
    phi = jnp.exp(-0.5 * x * x) / math.sqrt(2.0 * math.pi)
    return 0.5 * jax.lax.erfc(x * -math.sqrt(0.5)) + x * phi


def _gelu_fwd(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    return _gelu_value(x), x


def _gelu_bwd(x: jax.Array, g: jax.Array) -> tuple[jax.Array]:
    return (_gelu_slope(x) * g,)


_exact_gelu.defvjp(_gelu_fwd, _gelu_bwd)


ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "mish": mish,
    "relu": jax.nn.relu,
    "gelu": _exact_gelu,
    "tanh": jnp.tanh,
}


def get_activation(name: str) -> Callable[[jax.Array], jax.Array]:
    """Look an activation up by name; unknown names raise ValueError listing the allowed ones."""
    if name not in ACTIVATIONS:
        raise ValueError(f"activation={name!r} is not supported; allowed: {sorted(ACTIVATIONS)}")
    return ACTIVATIONS[name]


def normalize_features(x: jax.Array, enabled: bool) -> jax.Array:
    """HARL's `use_feature_normalization`: a LayerNorm (scale 1, bias 0 at init) over the raw input features.

    Call it inside a compact module; it adds an `input_norm` submodule when enabled and is the identity
    (no parameters) otherwise, so a network without it keeps its parameter tree exactly.
    """
    return nn.LayerNorm(name="input_norm")(x) if enabled else x


def orthonormalize_columns(z: jax.Array) -> jax.Array:
    """Q of the reduced QR of z [m, n] (m >= n) whose R has a positive diagonal, by classical Gram-Schmidt
    applied twice per column (CGS2: orthogonal to float32 rounding), without LAPACK.

    The same Q as `q * sign(diag(r))` from `jnp.linalg.qr(z)`, which is what `jax.random.orthogonal` and
    flax's orthogonal initializer compute. Written by hand because jaxlib 0.10's CPU QR kernel
    (`lapack_sgeqrf_ffi`) splits a batch over XLA's intra-op thread pool from inside a pool thread and
    waits for it: when as many QRs run at once as the pool has threads (2 on a 2-core machine: the seeds-
    vmapped init of two orthogonally initialised layers), every thread waits and the program hangs for
    good (seen in gdb; docs/running.md, "Fixed problem").
    """
    m, n = z.shape
    if m < n:
        raise ValueError(f"orthonormalize_columns needs rows >= columns, got shape {z.shape}")

    def column(j, q):
        a = jax.lax.dynamic_index_in_dim(z, j, axis=1, keepdims=False)
        v = a - q @ (q.T @ a)  # q's columns j.. are still zero
        v = v - q @ (q.T @ v)
        return jax.lax.dynamic_update_index_in_dim(q, v / jnp.linalg.norm(v), j, axis=1)

    return jax.lax.fori_loop(0, n, column, jnp.zeros_like(z))


def orthogonal(scale: float = 1.0, column_axis: int = -1) -> Callable[..., jax.Array]:
    """Drop-in for `nn.initializers.orthogonal(scale, column_axis)`: the same normal draws and the same
    matrix (to float32 rounding), orthonormalised by `orthonormalize_columns` instead of LAPACK's QR."""

    def init(key: jax.Array, shape: tuple[int, ...], dtype=jnp.float32) -> jax.Array:
        if len(shape) < 2:
            raise ValueError(f"orthogonal initializer needs a shape of rank >= 2, got {shape}")
        n_rows, n_cols = math.prod(shape) // shape[column_axis], shape[column_axis]
        z = jax.random.normal(key, (max(n_rows, n_cols), min(n_rows, n_cols)), dtype)
        q = orthonormalize_columns(z)
        q = q.T if n_rows < n_cols else q
        q = jnp.moveaxis(q.reshape(tuple(np.delete(shape, column_axis)) + (n_cols,)), -1, column_axis)
        return jnp.asarray(scale, dtype) * q

    return init


class MLP(nn.Module):
    """Dense layers of widths `hidden` with `activation` between them, then a linear `out_dim` layer;
    `input_norm` puts a LayerNorm over the input first (`normalize_features`); `hidden_norm` a LayerNorm
    after every hidden Dense, before its activation (the critic normalisation of high update-rate
    off-policy RL, e.g. RLPD, Ball et al. 2023: every hidden feature vector has unit scale, so Q can grow
    only through the last layer's weights). Both off: the parameter tree has Dense layers only."""

    hidden: tuple[int, ...]
    out_dim: int
    activation: str = "mish"
    input_norm: bool = False
    hidden_norm: bool = False

    def __post_init__(self) -> None:
        # Validate at construction so a typo fails before anything is traced.
        get_activation(self.activation)
        if self.out_dim <= 0 or any(width <= 0 for width in self.hidden):
            raise ValueError(f"MLP widths must be positive: hidden={self.hidden}, out_dim={self.out_dim}")
        super().__post_init__()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = get_activation(self.activation)
        x = normalize_features(x, self.input_norm)
        for width in self.hidden:
            x = nn.Dense(width)(x)
            x = act(nn.LayerNorm()(x) if self.hidden_norm else x)
        return nn.Dense(self.out_dim)(x)
