"""QMIX's monotonic mixing network (Rashid et al., ICML 2018; the mixer FACMAC uses, Peng et al. 2021).

Q_tot(q, s) = elu(q . |W1(s)| + b1(s)) . |w2(s)| + V(s): the weights come from hypernetworks of the global
state s and pass through abs(), so dQ_tot/dq_i >= 0 everywhere (elu is increasing) and each agent's greedy
action of its own utility is greedy for Q_tot too. The biases are unconstrained.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp


def monotonic_mix(q: jax.Array, w1: jax.Array, b1: jax.Array, w2: jax.Array, b2: jax.Array) -> jax.Array:
    """Q_tot = elu(q |W1| + b1) . |w2| + b2 for q [..., n], W1 [..., n, e], b1 [..., e], w2 [..., e],
    b2 [...] (QMIX eq. 4's mixing with the hypernetwork outputs given)."""
    hidden = jax.nn.elu(jnp.einsum("...n,...ne->...e", q, jnp.abs(w1)) + b1)
    return jnp.einsum("...e,...e->...", hidden, jnp.abs(w2)) + b2


class QMixer(nn.Module):
    """Hypernetworks of the state (two layers, ReLU, as FACMAC's `hypernet_layers: 2`) for W1 and w2, one
    linear layer for b1 and a two-layer V(s) for b2 (QMIX)."""

    n_agents: int
    embed_dim: int = 32  # QMIX / FACMAC `mixing_embed_dim`
    hypernet_hidden: int = 64  # FACMAC `hypernet_embed`
    init_scale: float = 1.0  # variance scale of the weight hypernetworks' output layers (1 = LeCun)

    @nn.compact
    def __call__(self, q: jax.Array, state: jax.Array) -> jax.Array:
        """q [..., n_agents] agent utilities, state [..., S] -> Q_tot [...]."""
        e = self.embed_dim

        def hyper(out: int, name: str, scale: float = 1.0) -> jax.Array:
            h = nn.relu(nn.Dense(self.hypernet_hidden, name=f"{name}_0")(state))
            init = nn.initializers.variance_scaling(scale, "fan_in", "truncated_normal")
            return nn.Dense(out, kernel_init=init, name=f"{name}_1")(h)

        # Weight hypernetworks start small (variance `init_scale` / fan_in): with unit-variance |W1| and |w2|
        # the initial slope dQ_tot/dq_i is about embed_dim / 2, which multiplies the bias of a max over noisy
        # utilities in the TD target by as much.
        w1 = hyper(self.n_agents * e, "hyper_w1", self.init_scale).reshape(
            state.shape[:-1] + (self.n_agents, e)
        )
        w2 = hyper(e, "hyper_w2", self.init_scale)
        b1 = nn.Dense(e, name="hyper_b1")(state)
        b2 = hyper(1, "value")[..., 0]
        return monotonic_mix(q, w1, b1, w2, b2)
