"""Policy classes behind one interface, so CPIG and its variants share one learner.

A `PolicyModel` is a bundle of pure functions for ONE agent (the learner vmaps over the agent axis):
- `init(key, obs, psi, mask) -> params`
- `sample(params, obs, psi, mask, key) -> action in [-1, 1]` (differentiable in params: eq. 6 backprops it)
- `reference_loss(params, ema_params, obs, actions, psi, mask, key) -> per-sample loss` (eq. 12 for the
  consistency policy; the variants use their own generative/regression loss toward the reference actions)
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from cpig_jax import consistency
from cpig_jax.config import Config


class PolicyModel(NamedTuple):
    init: Callable
    sample: Callable
    reference_loss: Callable


def consistency_policy(config: Config, act_dim: int) -> PolicyModel:
    """CPIG's consistency-model policy f_theta (eq. 4), one-step (or `sample_steps`) generation."""
    schedule = consistency.ConsistencySchedule(
        sigma_data=config.sigma_data, eps=config.eps, T=config.T, rho=config.rho, n_boundaries=config.n_boundaries
    )
    net = consistency.ConsistencyNet(act_dim=act_dim, hidden=config.actor_hidden, n_layers=config.actor_layers)

    def init(key, obs, psi, mask):
        u = jnp.zeros(obs.shape[:-1] + (act_dim,))
        tau = jnp.full(obs.shape[:-1], schedule.T)
        return net.init(key, obs, u, psi, mask, tau)["params"]

    def sample(params, obs, psi, mask, key):
        return consistency.sample_actions(net, params, obs, psi, mask, key, schedule, n_steps=config.sample_steps)

    def reference_loss(params, ema_params, obs, actions, psi, mask, key):
        return consistency.reference_loss(
            net, params, ema_params, obs, actions, psi, mask, key, schedule, weighting=config.ref_weighting
        )

    return PolicyModel(init, sample, reference_loss)


def make_policy(config: Config, act_dim: int) -> PolicyModel:
    """The policy class of `config.algo` (CPIG and its ablations without the CP change use the consistency model)."""
    return consistency_policy(config, act_dim)


def tree_ema(ema: jax.Array, new: jax.Array, decay: jax.Array):
    """ema <- decay * ema + (1 - decay) * new, leaf by leaf (polyak averaging)."""
    return jax.tree.map(lambda e, n: decay * e + (1.0 - decay) * n, ema, new)
