"""Centralised twin critics Q_beta1, Q_beta2 over (global state, joint action) [paper eq. 7; TD3]."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from cpig_jax.nets.mlp import MLP


class TwinCritic(NamedTuple):
    """Two critics with separate parameters, stacked on a leading axis of size 2."""

    net: MLP

    def init(self, key: jax.Array, state: jax.Array, joint_action: jax.Array):
        x = critic_input(state, joint_action)
        return jax.vmap(lambda k: self.net.init(k, x))(jax.random.split(key, 2))

    def apply(self, params, state: jax.Array, joint_action: jax.Array) -> jax.Array:
        """Q values [2, ...] for state [..., S] and joint_action [..., n_agents, act_dim]."""
        x = critic_input(state, joint_action)
        return jax.vmap(lambda p: self.net.apply(p, x)[..., 0])(params)

    def apply_first(self, params, state: jax.Array, joint_action: jax.Array) -> jax.Array:
        """Q_beta1 alone [...]: what `apply(...)[0]` gives, without evaluating (and differentiating
        through) the second critic. XLA does not drop the unused critic of `apply(...)[0]` (a GPU profile
        showed both critics' matmuls), so an actor loss that reads only Q_beta1 calls this."""
        first = jax.tree.map(lambda leaf: leaf[0], params)
        return self.net.apply(first, critic_input(state, joint_action))[..., 0]


def critic_input(state: jax.Array, joint_action: jax.Array) -> jax.Array:
    flat = joint_action.reshape(joint_action.shape[:-2] + (-1,))
    lead = jnp.broadcast_shapes(state.shape[:-1], flat.shape[:-1])
    state = jnp.broadcast_to(state, lead + state.shape[-1:])
    return jnp.concatenate([state, jnp.broadcast_to(flat, lead + flat.shape[-1:])], axis=-1)


def make_twin_critic(
    hidden: tuple[int, ...], feature_norm: bool = False, layer_norm: bool = False
) -> TwinCritic:
    """CPIG's twin critics (Mish); `feature_norm` puts a LayerNorm over the state + joint-action input,
    `layer_norm` one after every hidden layer (`MLP.hidden_norm`)."""
    net = MLP(
        hidden=tuple(hidden), out_dim=1, activation="mish", input_norm=feature_norm, hidden_norm=layer_norm
    )
    return TwinCritic(net)
