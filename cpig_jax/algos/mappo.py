"""MAPPO (Yu et al., "The Surprising Effectiveness of PPO in Cooperative Multi-Agent Games", NeurIPS 2022).

On-policy: the trainer collects `mappo_rollout_length` steps of every env with the Gaussian policies (one
per agent, separate parameters), then `update_rollout` computes GAE advantages from a centralised value
function V(s) on the global state, and runs `mappo_epochs` epochs of `mappo_minibatches` minibatches of
the clipped surrogate (per agent) and the clipped Huber value loss on normalised targets (MAPPO's
ValueNorm: running mean / std of the returns, debiased). Advantages are normalised per rollout.
Choices (docs/algorithms.md): HARL's state-independent std = 0.5 sigmoid(w) (0.25 at start); actions are
sampled unclipped and the env clips them (MAPPO/HARL practice); no feature normalisation; the value
normaliser is updated once per rollout (MAPPO updates it per minibatch on the same returns).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from cpig_jax.algos.base import Algorithm, Trajectory, bind_steps, env_sizes
from cpig_jax.algos.registry import AlgorithmSpec, register
from cpig_jax.core.optim import adam, init_opt
from cpig_jax.core.settings import (
    ConfigError,
    Setting,
    non_negative,
    positive,
    positive_int,
    unit_closed,
    widths,
)
from cpig_jax.nets.mlp import orthogonal
from cpig_jax.rl.ppo import (
    STD_SCALE,
    ValueNormState,
    clipped_value_loss,
    gae_advantages,
    gaussian_entropy,
    gaussian_log_prob,
    init_value_norm,
    minibatch_epochs,
    ppo_clipped_objective,
    value_norm_stats,
    value_norm_update,
)
from envs.core import MultiAgentEnv

if TYPE_CHECKING:  # read as types only: cpig_jax.core.config imports the registry, which imports this module
    from cpig_jax.core.config import Config, HParams

METRICS = (
    "policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction", "policy_std", "value_mean",
    "return_mean", "return_std",
)  # fmt: skip


@struct.dataclass
class MAPPOLearner:
    actor: dict  # per-agent Gaussian policies, stacked on the agent axis
    critic: dict  # centralised V(s)
    actor_opt: tuple
    critic_opt: tuple
    value_norm: ValueNormState


class GaussianActor(nn.Module):
    """MAPPO's actor: ReLU MLP -> mean (orthogonal init, gain 0.01), state-independent std (HARL form)."""

    hidden: tuple[int, ...]
    act_dim: int

    @nn.compact
    def __call__(self, obs):
        x = obs
        for width in self.hidden:
            x = nn.relu(nn.Dense(width, kernel_init=orthogonal(math.sqrt(2.0)))(x))
        mean = nn.Dense(self.act_dim, kernel_init=orthogonal(0.01))(x)
        std_logit = self.param("std_logit", nn.initializers.zeros, (self.act_dim,))
        return mean, jnp.broadcast_to(STD_SCALE * jax.nn.sigmoid(std_logit), mean.shape)


class ValueNet(nn.Module):
    """MAPPO's centralised critic V(s): ReLU MLP on the global state, linear output (orthogonal, gain 1)."""

    hidden: tuple[int, ...]

    @nn.compact
    def __call__(self, state):
        x = state
        for width in self.hidden:
            x = nn.relu(nn.Dense(width, kernel_init=orthogonal(math.sqrt(2.0)))(x))
        return nn.Dense(1, kernel_init=orthogonal(1.0))(x)[..., 0]


@struct.dataclass
class Samples:
    """A rollout flattened to N = T x n_envs samples, with what the PPO losses need."""

    obs: jax.Array  # [N, n_agents, obs_dim]
    global_state: jax.Array  # [N, state_dim]
    actions: jax.Array  # [N, n_agents, act_dim]
    old_log_prob: jax.Array  # [N, n_agents]
    advantage: jax.Array  # [N], normalised
    old_value: jax.Array  # [N], value at collection, in the units of `target`
    target: jax.Array  # [N], return target (normalised units)


class MAPPONets(NamedTuple):
    """MAPPO's networks, optimiser and static sizes: what its steps read besides the learner state."""

    config: Config
    actor: GaussianActor  # one agent's policy; the learner stacks the agents' parameters
    critic: ValueNet
    tx: optax.GradientTransformation  # actors (per agent) and critic
    action_mask: jax.Array  # [n_agents, act_dim]
    n_agents: int
    obs_dim: int
    act_dim: int
    state_dim: int
    n_samples: int  # samples per rollout: n_envs x mappo_rollout_length


def make_nets(config: Config, env: MultiAgentEnv) -> MAPPONets:
    n_samples = config.n_envs * config.mappo_rollout_length
    return MAPPONets(
        config=config,
        actor=GaussianActor(hidden=tuple(config.mappo_hidden), act_dim=env.act_dim),
        critic=ValueNet(hidden=tuple(config.mappo_hidden)),
        tx=adam(config.mappo_grad_clip),
        n_samples=n_samples,
        **env_sizes(env),
    )


def make_mappo(config: Config, env: MultiAgentEnv) -> Algorithm:
    """MAPPO behind the `Algorithm` interface: this module's steps bound to the networks (`make_nets`)."""
    nets, steps = make_nets(config, env), dict(init=init, act=act, update=None, update_rollout=update_rollout)
    return bind_steps(nets, "mappo", METRICS, rollout_length=config.mappo_rollout_length, **steps)


def policies(nets: MAPPONets, actor: dict, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Every agent's (mean, std) from its own parameters: stacked params, [n_agents, ..., obs_dim] obs."""
    return jax.vmap(nets.actor.apply)(actor, obs)


def init(nets: MAPPONets, key: jax.Array, hp: HParams) -> MAPPOLearner:
    actor_key, critic_key = jax.random.split(key)
    actor = jax.vmap(lambda k: nets.actor.init(k, jnp.zeros((1, nets.obs_dim))))(
        jax.random.split(actor_key, nets.n_agents)
    )
    critic = nets.critic.init(critic_key, jnp.zeros((1, nets.state_dim)))
    return MAPPOLearner(
        actor=actor,
        critic=critic,
        actor_opt=jax.vmap(lambda p: init_opt(nets.tx, p, hp.actor_lr))(actor),
        critic_opt=init_opt(nets.tx, critic, hp.critic_lr),
        value_norm=init_value_norm(),
    )


def act(
    nets: MAPPONets,
    learner: MAPPOLearner,
    obs_history: jax.Array,
    global_state: jax.Array,
    key: jax.Array,
    hp: HParams,
    explore: bool,
) -> jax.Array:
    del global_state  # decentralised acting; no critic-based action selection
    mean, std = policies(nets, learner.actor, obs_history[:, -1])
    if explore:  # unclipped sample: its log-prob is exact; the env clips to [-1, 1]
        return (mean + std * jax.random.normal(key, mean.shape)) * nets.action_mask
    return jnp.clip(mean, -1.0, 1.0) * nets.action_mask


def denormalize(nets: MAPPONets, learner: MAPPOLearner, values: jax.Array) -> jax.Array:
    if not nets.config.mappo_value_norm:
        return values
    mean, std = value_norm_stats(learner.value_norm)
    return values * std + mean


def log_probs(nets: MAPPONets, actor: dict, obs: jax.Array, actions: jax.Array) -> jax.Array:
    """[N, n_agents] log-probs of `actions` [N, n_agents, A] at obs [N, n_agents, obs_dim]."""
    mean, std = policies(nets, actor, jnp.swapaxes(obs, 0, 1))
    log_prob = gaussian_log_prob(jnp.swapaxes(actions, 0, 1), mean, std, nets.action_mask[:, None])
    return jnp.swapaxes(log_prob, 0, 1)


def prepare(
    nets: MAPPONets, learner: MAPPOLearner, traj: Trajectory, hp: HParams
) -> tuple[MAPPOLearner, Samples, dict]:
    """GAE on the rollout (values denormalised), ValueNorm update, normalised targets and advantages."""
    config = nets.config
    old_value = denormalize(nets, learner, nets.critic.apply(learner.critic, traj.global_state))  # [T, E]
    next_value = denormalize(nets, learner, nets.critic.apply(learner.critic, traj.next_global_state))
    done = jnp.logical_or(traj.terminal, traj.truncated)
    # Without truncation bootstrapping every episode end stops the return (RESULTS.md: on sparse
    # Navigation, bootstrapping from the never-trained final states let the values grow without bound).
    ends_return = traj.terminal if config.mappo_truncation_bootstrap else done
    advantage = gae_advantages(
        traj.reward, old_value, next_value, ends_return, done, hp.gamma, config.mappo_gae_lambda
    )
    returns = advantage + old_value
    if config.mappo_value_norm:
        learner = learner.replace(value_norm=value_norm_update(learner.value_norm, returns))
        mean, std = value_norm_stats(learner.value_norm)
        # Targets AND the clipping centre in the updated normaliser's units: MAPPO's code centres the
        # clip on the output under the previous statistics, a lag that let the values run away here.
        target, old_value = (returns - mean) / std, (old_value - mean) / std
    else:
        target = returns
    flat = lambda x: x.reshape((nets.n_samples,) + x.shape[2:])  # noqa: E731
    obs, actions = flat(traj.obs_history[..., -1, :]), flat(traj.actions)
    advantage = flat(advantage)
    advantage = (advantage - jnp.mean(advantage)) / (jnp.std(advantage) + 1e-5)
    samples = Samples(
        obs=obs, global_state=flat(traj.global_state), actions=actions,
        old_log_prob=log_probs(nets, learner.actor, obs, actions), advantage=advantage,
        old_value=flat(old_value), target=flat(target),
    )  # fmt: skip
    return learner, samples, {"return_mean": jnp.mean(returns), "return_std": jnp.std(returns)}


def actor_loss(nets: MAPPONets, actor: dict, mb: Samples) -> tuple[jax.Array, dict]:
    """The agents' clipped surrogates minus the entropy bonus, summed over agents; with PPO's statistics."""
    config, mask = nets.config, nets.action_mask[:, None]
    mean, std = policies(nets, actor, jnp.swapaxes(mb.obs, 0, 1))  # [n_agents, B, A]
    log_ratio = gaussian_log_prob(jnp.swapaxes(mb.actions, 0, 1), mean, std, mask) - mb.old_log_prob.T
    ratio = jnp.exp(log_ratio)
    objective = jax.vmap(ppo_clipped_objective, in_axes=(0, None, None))(
        ratio, mb.advantage, config.mappo_clip
    )
    entropy = jnp.mean(gaussian_entropy(std, mask), axis=-1)  # [n_agents]
    loss = jnp.sum(-objective - config.mappo_entropy_coef * entropy)
    stats = {
        "policy_loss": -jnp.mean(objective),
        "entropy": jnp.mean(entropy),
        "approx_kl": jnp.mean((ratio - 1.0) - log_ratio),  # Schulman's k3 estimator, >= 0
        "clip_fraction": jnp.mean((jnp.abs(ratio - 1.0) > config.mappo_clip).astype(jnp.float32)),
        "policy_std": jnp.mean(std),
    }
    return loss, stats


def value_loss(nets: MAPPONets, critic: dict, mb: Samples) -> tuple[jax.Array, jax.Array]:
    """The clipped Huber value loss on the normalised targets, and the mean value (a logged statistic)."""
    values = nets.critic.apply(critic, mb.global_state)
    config = nets.config
    loss = clipped_value_loss(
        values, mb.old_value, mb.target, config.mappo_value_clip, config.mappo_huber_delta
    )
    return loss, jnp.mean(values)


def minibatch_update(nets: MAPPONets, learner: MAPPOLearner, mb: Samples, hp: HParams):
    """One Adam step of the actors on `actor_loss` and of the critic on `value_loss`."""
    actor_grads, stats = jax.grad(lambda a: actor_loss(nets, a, mb), has_aux=True)(learner.actor)
    updates, actor_opt = jax.vmap(nets.tx.update)(actor_grads, learner.actor_opt, learner.actor)
    actor = jax.tree.map(jnp.add, learner.actor, updates)
    (loss, value_mean), critic_grads = jax.value_and_grad(lambda c: value_loss(nets, c, mb), has_aux=True)(
        learner.critic
    )
    updates, critic_opt = nets.tx.update(critic_grads, learner.critic_opt, learner.critic)
    critic = jax.tree.map(jnp.add, learner.critic, updates)
    learner = learner.replace(actor=actor, actor_opt=actor_opt, critic=critic, critic_opt=critic_opt)
    return learner, {**stats, "value_loss": loss, "value_mean": value_mean}


def update_rollout(nets: MAPPONets, learner: MAPPOLearner, traj: Trajectory, key: jax.Array, hp: HParams):
    """`prepare`, then `mappo_epochs` epochs over shuffled minibatches of the rollout."""
    config = nets.config
    learner, samples, return_stats = prepare(nets, learner, traj, hp)

    step = lambda lr, mb: minibatch_update(nets, lr, mb, hp)  # noqa: E731
    learner, metrics = minibatch_epochs(
        step, learner, samples, key, config.mappo_epochs, config.mappo_minibatches
    )
    return learner, {**jax.tree.map(jnp.mean, metrics), **return_stats}


def _check_minibatches(config: Config) -> None:
    samples = config.n_envs * config.mappo_rollout_length
    if samples % config.mappo_minibatches:
        raise ConfigError(
            f"mappo_minibatches={config.mappo_minibatches}: must divide "
            f"n_envs x mappo_rollout_length = {samples}"
        )


_S = Setting
# The MAPPO paper's MPE settings (it uses 128 envs; 40 x 25 steps make one rollout per 1000-step evaluation
# period); HARL's tuned MAMuJoCo settings (HalfCheetah 2x3; HARL's rollout is 200 steps, 250 here so that
# 20 envs x 250 divides the 10000-step evaluation period).
SPEC = register(
    AlgorithmSpec(
        name="mappo",
        build=make_mappo,
        settings=(
            _S(
                "mappo_hidden",
                (64, 64),
                tuple[int, ...],
                "actor and value MLP widths (ReLU) [MAPPO, MPE]",
                widths,
            ),
            _S(
                "mappo_rollout_length",
                25,
                int,
                "env steps per env in one rollout = one iteration",
                positive_int,
            ),
            _S("mappo_epochs", 10, int, "PPO epochs over each rollout [MAPPO, MPE]", positive_int),
            _S("mappo_minibatches", 1, int, "minibatches per epoch [MAPPO]", positive_int),
            _S("mappo_clip", 0.2, float, "PPO ratio clip epsilon [MAPPO]", positive),
            _S(
                "mappo_value_clip",
                0.2,
                float,
                "value clipping range (normalised units) [MAPPO]",
                non_negative,
            ),
            _S("mappo_gae_lambda", 0.95, float, "GAE lambda [MAPPO]", unit_closed),
            _S("mappo_entropy_coef", 0.01, float, "entropy bonus weight [MAPPO]", non_negative),
            _S("mappo_huber_delta", 10.0, float, "Huber loss delta of the value loss [MAPPO]", positive),
            _S("mappo_grad_clip", 10.0, float, "global-norm gradient clip [MAPPO]", positive),
            _S("mappo_value_norm", True, bool, "normalise value targets by running mean/std (ValueNorm)"),
            _S(
                "mappo_truncation_bootstrap",
                True,
                bool,
                "bootstrap V(s') at a time-limit truncation (false: the time limit ends the return, as PPO "
                "codes with use_proper_time_limits off)",
            ),
        ),
        traced=("actor_lr", "critic_lr"),
        defaults={
            "mpe": dict(
                actor_lr=7e-4,
                critic_lr=7e-4,
                n_envs=40,
                mappo_rollout_length=25,
                mappo_epochs=10,
                mappo_clip=0.2,
                # MAPPO's MPE code ends the return at the time limit (use_proper_time_limits off): on sparse
                # Navigation, bootstrapping there let the values grow without bound (RESULTS.md).
                mappo_truncation_bootstrap=False,
            ),
            "mujoco": dict(
                actor_lr=5e-4,
                critic_lr=5e-4,
                n_envs=20,
                mappo_rollout_length=250,
                mappo_epochs=15,
                mappo_clip=0.05,
                mappo_hidden=(128, 128, 128),
                mappo_truncation_bootstrap=True,  # HARL's use_proper_time_limits
            ),
        },  # fmt: skip
        rollout_length=lambda config: config.mappo_rollout_length,
        validate=_check_minibatches,
    )
)
