"""Policy classes behind one interface, so CPIG and its variants share one learner.

A `PolicyModel` is a bundle of pure functions for ONE agent (the learner vmaps over the agent axis):
- `init(key, obs, psi, mask) -> params`
- `sample(params, obs, psi, mask, key) -> action in [-1, 1]` (differentiable in params: eq. 6 backprops it)
- `reference_loss(params, ema_params, obs, actions, psi, mask, key) -> per-sample loss` (eq. 12 for the
  consistency policy; the variants use their own generative/regression loss toward the reference actions)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from cpig_jax.algos.cpig import consistency, diffusion
from cpig_jax.core.settings import SELECTIONS
from cpig_jax.nets.mlp import MLP, normalize_features

if (
    TYPE_CHECKING
):  # a type only: cpig_jax.core.config imports the registry, whose algorithms import this module
    from cpig_jax.core.config import Config


class PolicyModel(NamedTuple):
    init: Callable
    sample: Callable
    reference_loss: Callable
    stochastic: bool = True  # False: `sample` ignores its key, so candidate actions would all be equal
    # Optional: (params, ema_params, obs, actions, psi, mask, sample_key, ref_key) ->
    # (sample(..., sample_key), reference_loss(..., ref_key)) in one network call; without it,
    # `sample_and_reference_loss` calls the two.
    fused: Callable | None = None


def sample_and_reference_loss(
    policy: PolicyModel, params, ema_params, obs, actions, psi, mask, sample_key, ref_key
):
    """The policy's actions on (obs, psi, mask) and its per-sample reference loss toward `actions`: what
    `sample` and `reference_loss` give with these keys, in the policy's one-call form where it has one."""
    if policy.fused is not None:
        return policy.fused(params, ema_params, obs, actions, psi, mask, sample_key, ref_key)
    action = policy.sample(params, obs, psi, mask, sample_key)
    return action, policy.reference_loss(params, ema_params, obs, actions, psi, mask, ref_key)


def consistency_policy(config: Config, act_dim: int) -> PolicyModel:
    """CPIG's consistency-model policy f_theta (eq. 4), one-step (or `sample_steps`) generation.

    Its reference loss is eq. 12 in the form `config.ref_loss` names: "reconstruction" (default, CPQL's
    online loss: every level pulled onto the reference action) or "consistency" (consistency training
    against the EMA model one level below)."""
    schedule = consistency.ConsistencySchedule(
        sigma_data=config.sigma_data,
        eps=config.eps,
        T=config.T,
        rho=config.rho,
        n_boundaries=config.n_boundaries,
    )
    net = consistency.ConsistencyNet(
        act_dim=act_dim,
        hidden=config.actor_hidden,
        n_layers=config.actor_layers,
        obs_norm=config.feature_norm,
    )

    def init(key, obs, psi, mask):
        u = jnp.zeros(obs.shape[:-1] + (act_dim,))
        tau = jnp.full(obs.shape[:-1], schedule.T)
        return net.init(key, obs, u, psi, mask, tau)["params"]

    def sample(params, obs, psi, mask, key):
        return consistency.sample_actions(
            net, params, obs, psi, mask, key, schedule, n_steps=config.sample_steps
        )

    def reference_loss(params, ema_params, obs, actions, psi, mask, key):
        if config.ref_loss == "reconstruction":
            return consistency.reconstruction_reference_loss(
                net, params, obs, actions, psi, mask, key, schedule, weighting=config.ref_weighting
            )
        return consistency.reference_loss(
            net, params, ema_params, obs, actions, psi, mask, key, schedule, weighting=config.ref_weighting
        )

    def fused(params, ema_params, obs, actions, psi, mask, sample_key, ref_key):
        del ema_params  # the reconstruction form has no EMA target
        keys = (sample_key, ref_key)
        return consistency.sample_and_reconstruction_loss(
            net, params, obs, actions, psi, mask, *keys, schedule, weighting=config.ref_weighting
        )

    one_call = config.ref_loss == "reconstruction" and config.sample_steps == 1
    return PolicyModel(init, sample, reference_loss, fused=fused if one_call else None)


class DeterministicNet(nn.Module):
    """mu_theta(o, psi): an MLP (n_layers x hidden, Mish) on [obs, psi * mask, mask], tanh output (MADDPG);
    `obs_norm`: a LayerNorm over the observation part only (`Config.feature_norm`)."""

    act_dim: int
    hidden: int = 256
    n_layers: int = 3
    obs_norm: bool = False

    @nn.compact
    def __call__(self, obs, psi, guide_mask):
        batch = obs.shape[:-1]
        obs = normalize_features(obs, self.obs_norm)
        mask = jnp.broadcast_to(jnp.asarray(guide_mask, obs.dtype), batch)
        psi = jnp.broadcast_to(psi, batch + psi.shape[-1:]).astype(obs.dtype)
        inputs = jnp.concatenate([obs, psi * mask[..., None], mask[..., None]], axis=-1)
        return jnp.tanh(MLP(hidden=(self.hidden,) * self.n_layers, out_dim=self.act_dim)(inputs))


def deterministic_policy(config: Config, act_dim: int) -> PolicyModel:
    """CPIG-w/o-CP (paper §Ablation): a deterministic MLP policy on (o, psi), MADDPG-like.

    `sample` ignores its key: exploration is the trainer's Gaussian `exploration_noise`. Its reference loss
    is the MSE toward the reference action, mean over action dims: the deterministic counterpart of eq. 12
    (regress the policy onto the actions of B+, as self-imitation learning does); `ema_params` is unused.
    """
    net = DeterministicNet(
        act_dim=act_dim,
        hidden=config.actor_hidden,
        n_layers=config.actor_layers,
        obs_norm=config.feature_norm,
    )

    def init(key, obs, psi, mask):
        return net.init(key, obs, psi, mask)["params"]

    def sample(params, obs, psi, mask, key):
        del key
        return net.apply({"params": params}, obs, psi, mask)

    def reference_loss(params, ema_params, obs, actions, psi, mask, key):
        del ema_params, key
        return jnp.mean((sample(params, obs, psi, mask, None) - actions) ** 2, axis=-1)

    return PolicyModel(init, sample, reference_loss, stochastic=False)


def diffusion_policy(config: Config, act_dim: int, sampler: str) -> PolicyModel:
    """CPIG-DM (`sampler="ddpm"`, N = `diffusion_steps` denoising steps, Diffusion-QL) and CPIG-DPM
    (`sampler="dpm"`, the same model sampled with DPM-Solver in `dpm_steps` steps of order `dpm_order`).

    The reference loss is the DDPM noise-prediction loss on the reference actions (Diffusion-QL's BC loss,
    `diffusion.noise_prediction_loss`), the diffusion counterpart of eq. 12; `ema_params` is unused there
    (the learner's EMA copy still gives the TD-target actions, as Diffusion-QL's EMA actor does).
    """
    if sampler not in ("ddpm", "dpm"):
        raise ValueError(f"sampler={sampler!r}: allowed: ddpm, dpm")
    schedule = diffusion.VPSchedule(
        n_steps=config.diffusion_steps, beta_min=config.diffusion_beta_min, beta_max=config.diffusion_beta_max
    )
    net = diffusion.NoiseNet(
        act_dim=act_dim,
        hidden=config.actor_hidden,
        n_layers=config.actor_layers,
        obs_norm=config.feature_norm,
    )

    def eps_fn(params, obs, psi, mask):
        return lambda x, t: net.apply({"params": params}, obs, x, psi, mask, t)

    def init(key, obs, psi, mask):
        x, t = jnp.zeros(obs.shape[:-1] + (act_dim,)), jnp.ones(obs.shape[:-1])
        return net.init(key, obs, x, psi, mask, t)["params"]

    def sample(params, obs, psi, mask, key):
        shape = obs.shape[:-1] + (act_dim,)
        if sampler == "ddpm":
            return diffusion.ddpm_sample(eps_fn(params, obs, psi, mask), key, shape, schedule)
        return diffusion.dpm_solver_sample(
            eps_fn(params, obs, psi, mask), key, shape, schedule, config.dpm_steps, order=config.dpm_order
        )

    def reference_loss(params, ema_params, obs, actions, psi, mask, key):
        del ema_params
        return diffusion.noise_prediction_loss(eps_fn(params, obs, psi, mask), actions, key, schedule)

    return PolicyModel(init, sample, reference_loss)


POLICY_KINDS = ("consistency", "deterministic", "ddpm", "dpm")


def make_policy(config: Config, act_dim: int, kind: str = "consistency") -> PolicyModel:
    """The policy class `kind`: "consistency" (CPIG's f_theta), "deterministic" (an MLP, w/o-CP),
    "ddpm" (a DDPM, DM) or "dpm" (the same model sampled with DPM-Solver, DPM)."""
    if kind == "deterministic":
        return deterministic_policy(config, act_dim)
    if kind in ("ddpm", "dpm"):
        return diffusion_policy(config, act_dim, kind)
    if kind == "consistency":
        return consistency_policy(config, act_dim)
    raise ValueError(f"kind={kind!r}: allowed: {', '.join(POLICY_KINDS)}")


def select_candidate(candidates: jax.Array, q: jax.Array, key: jax.Array, rule: str) -> jax.Array:
    """Action selection among K candidates (CPQL's `sample_action`): candidates [K, ...], scores q [K].

    "argmax": the candidate the critic scores highest; "softmax": one drawn with probabilities softmax(q),
    as CPQL does (with unnormalised Q, so on large reward scales it is close to argmax).
    """
    if rule == "argmax":
        return candidates[jnp.argmax(q)]
    if rule == "softmax":
        return candidates[jax.random.categorical(key, q)]
    raise ValueError(f"rule={rule!r}: allowed: {', '.join(SELECTIONS)}")
