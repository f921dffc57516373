"""Small network building blocks shared by the policy, the intention learner and the critics."""

from __future__ import annotations

from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp


def mish(x: jax.Array) -> jax.Array:
    """Mish activation, x * tanh(softplus(x)) (the activation of CPQL's and CPIG's policy MLP)."""
    return x * jnp.tanh(jax.nn.softplus(x))


def _exact_gelu(x: jax.Array) -> jax.Array:
    # PyTorch's nn.GELU (what the reference implementations use) is the exact erf form; JAX defaults
    # to the tanh approximation.
    return jax.nn.gelu(x, approximate=False)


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


class MLP(nn.Module):
    """Dense layers of widths `hidden` with `activation` between them, then a linear `out_dim` layer;
    `input_norm` puts a LayerNorm over the input first (`normalize_features`)."""

    hidden: tuple[int, ...]
    out_dim: int
    activation: str = "mish"
    input_norm: bool = False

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
            x = act(nn.Dense(width)(x))
        return nn.Dense(self.out_dim)(x)
