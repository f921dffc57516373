"""HASAC (HARL; Liu et al., "Maximum Entropy Heterogeneous-Agent RL", ICLR 2024), centralised twin critic.

One `update`: the soft twin critics regress onto HARL's n-step soft target R^(n) + gamma^m (1 - terminal)
(min_j Q_target_j(s_{t+m}, a') - alpha_c sum_i log pi_i(a'_i | o_{i,t+m})), a' from the current policies
(the buffer's `nstep_*` fields, `Config.n_step`; m = n unless t's episode ends sooner); the agents'
squashed-Gaussian policies are updated one after another in a fresh random order (`sequential.py`), each
maximising min_j Q_j(s, a) - alpha_i log pi_i at the joint action where the agents updated before it already
act with their new policies; each agent's temperature alpha_i is tuned towards the target entropy -|A_i|
right after its policy step, and the critic's joint temperature alpha_c towards -sum_i |A_i| (HARL's two
kinds of alpha); then the target critics move by polyak averaging. Once per training chunk the trainer
logs the std of the sampled actions (`action_std_z`, `action_std_total`; the `behaviour_metrics` hook,
`sampled_action_std`), CPIG's stochasticity metrics.
Alpha starts at `hasac_alpha_init` = 1 (HARL's code starts log alpha at 0 when auto-tuning).
Choices (README.md, Algorithms): no LayerNorm over the raw input features by default
(`Config.feature_norm` adds one; HARL's off-policy PlainMLP nets have none), no gradient clipping, the last
observation of the history as input.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from cpig_jax.algos.base import Algorithm, bind_steps, env_sizes
from cpig_jax.algos.harl.hatd3 import make_harl_critic
from cpig_jax.algos.harl.sequential import HARL_COMMON, HARL_SETTINGS, random_order, sequential_update
from cpig_jax.algos.registry import AlgorithmSpec, register
from cpig_jax.core.buffer import Batch
from cpig_jax.core.optim import adam, init_opt, tree_ema
from cpig_jax.core.settings import ConfigError, Setting, positive
from cpig_jax.nets.critics import TwinCritic
from cpig_jax.nets.mlp import MLP
from cpig_jax.rl import td
from cpig_jax.rl.stochasticity import STD_DRAWS, STD_METRICS, STD_STATES, action_std
from envs.core import MultiAgentEnv

if TYPE_CHECKING:  # read as types only: cpig_jax.core.config imports the registry, which imports this module
    from cpig_jax.core.config import Config, HParams

METRICS = ("critic_loss", "actor_loss", "q_mean", "entropy", "alpha", "critic_alpha") + STD_METRICS
NO_CLIP = math.inf  # HARL's off-policy learners do not clip gradients
OPTIMIZER = adam(NO_CLIP)  # every actor and critic of the learner (stateless, so built once here)
LOG_2 = math.log(2.0)


@struct.dataclass
class HASACLearner:
    actor: dict  # per-agent squashed-Gaussian policies, stacked on the agent axis
    critic: dict  # twin soft critics, stacked on a leading axis of 2
    critic_target: dict
    log_alpha: jax.Array  # [n_agents] per-agent temperatures (log)
    critic_log_alpha: jax.Array  # [] the critic's joint temperature (log)
    actor_opt: tuple
    critic_opt: tuple
    alpha_opt: tuple  # per-agent Adam states of log_alpha, stacked on the agent axis
    critic_alpha_opt: tuple


def squashed_gaussian_log_prob(pre_tanh: jax.Array, mean: jax.Array, log_std: jax.Array, mask: jax.Array):
    """log pi(a) of a = tanh(u), u ~ N(mean, exp(log_std)^2), summed over the action entries where mask = 1.

    Change of variables (SAC, Haarnoja et al. 2018 eq. 21): log pi(a) = log N(u) - sum log(1 - tanh(u)^2),
    with log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)) for numerical stability (no log of ~0).
    """
    z = (pre_tanh - mean) * jnp.exp(-log_std)
    gaussian = -0.5 * z**2 - log_std - 0.5 * math.log(2.0 * math.pi)
    jacobian = 2.0 * (LOG_2 - pre_tanh - jax.nn.softplus(-2.0 * pre_tanh))
    return jnp.sum(mask * (gaussian - jacobian), axis=-1)


def squashed_gaussian_sample(mean: jax.Array, log_std: jax.Array, noise: jax.Array, mask: jax.Array):
    """Reparameterised sample a = tanh(mean + std z) and its log-prob (masked action entries are 0)."""
    pre_tanh = mean + jnp.exp(log_std) * noise
    return jnp.tanh(pre_tanh) * mask, squashed_gaussian_log_prob(pre_tanh, mean, log_std, mask)


def soft_td_target(
    nstep_reward: jax.Array, nstep_discount: jax.Array, next_q: jax.Array, next_log_prob: jax.Array,
    alpha: jax.Array,
) -> jax.Array:  # fmt: skip
    """Soft clipped double-Q n-step target (SAC eq. 3 / HARL soft twin critic):
    y = R^(n) + discount (min_j Q_target_j(s_{t+m}, a') - alpha sum_i log pi_i(a'_i | o_{i,t+m})), with
    discount = gamma^m (0 if terminated within the m steps); n = 1: r + gamma (1 - terminal) (...).
    `next_q`: [2, B]; `next_log_prob`: [B], the joint log-prob (sum over agents)."""
    soft_value = jnp.min(next_q, axis=0) - alpha * next_log_prob
    return nstep_reward + nstep_discount * soft_value


def soft_actor_loss(q: jax.Array, log_prob: jax.Array, alpha: jax.Array) -> jax.Array:
    """HASAC's per-agent policy objective (SAC eq. 7 at the sequential joint action):
    E[alpha_i log pi_i(a_i | o_i) - min_j Q_j(s, a)], alpha held fixed."""
    return jnp.mean(jax.lax.stop_gradient(alpha) * log_prob - q)


def temperature_loss(log_alpha: jax.Array, log_prob: jax.Array, target_entropy: float) -> jax.Array:
    """SAC's automatic temperature loss (Haarnoja et al. 2018b eq. 18, HARL's form on log alpha):
    -E[log_alpha * (log pi(a) + target_entropy)], the log-probs held fixed. Its gradient pushes alpha up
    when the entropy -E[log pi] is below the target and down when it is above."""
    return -jnp.mean(log_alpha * jax.lax.stop_gradient(log_prob + target_entropy))


def make_gaussian_actor(
    hidden: tuple[int, ...], act_dim: int, log_std_min: float, log_std_max: float, feature_norm: bool = False
):
    """HARL's squashed Gaussian policy: an MLP (ReLU) giving mean and log-std (clipped). -> (init, apply)."""
    net = MLP(hidden=tuple(hidden), out_dim=2 * act_dim, activation="relu", input_norm=feature_norm)

    def apply(params, obs):
        mean, log_std = jnp.split(net.apply(params, obs), 2, axis=-1)
        return mean, jnp.clip(log_std, log_std_min, log_std_max)

    return net.init, apply


class HASACNets(NamedTuple):
    """The networks, optimisers and env sizes a HASAC learner's steps need (`make_nets`); every step below
    takes it first, so a test can call one step on a hand-made batch."""

    config: Config
    actor_init: Callable  # (key, obs) -> one agent's actor params
    gaussian: Callable  # (params, obs) -> (mean, clipped log-std)
    critic: TwinCritic
    alpha_tx: optax.GradientTransformation  # Adam on log alpha
    action_mask: jax.Array  # [n_agents, act_dim]
    target_entropy: jax.Array  # [n_agents]: -|A_i|, each agent's TRUE action size
    joint_target_entropy: float  # the critic temperature's target: -sum |A_i|
    n_agents: int
    obs_dim: int
    act_dim: int
    state_dim: int

    def sample(self, params, obs, mask, key):
        """One agent's squashed-Gaussian (action, log-prob)."""
        mean, log_std = self.gaussian(params, obs)
        return squashed_gaussian_sample(mean, log_std, jax.random.normal(key, mean.shape), mask)

    def sample_all(self, actor, obs, key):
        """Every agent's (action [n_agents, ..., A], log-prob [n_agents, ...]) at obs [n_agents, ..., o]."""
        return jax.vmap(self.sample)(actor, obs, self.action_mask, jax.random.split(key, self.n_agents))


def make_nets(config: Config, env: MultiAgentEnv) -> HASACNets:
    actor_init, gaussian = make_gaussian_actor(
        config.harl_hidden,
        env.act_dim,
        config.hasac_log_std_min,
        config.hasac_log_std_max,
        config.feature_norm,
    )
    return HASACNets(
        config=config,
        actor_init=actor_init,
        gaussian=gaussian,
        critic=make_harl_critic(config),
        alpha_tx=optax.adam(config.hasac_alpha_lr),
        target_entropy=-jnp.asarray(env.act_sizes, jnp.float32),
        joint_target_entropy=-float(sum(env.act_sizes)),
        **env_sizes(env),
    )


def make_hasac(config: Config, env: MultiAgentEnv) -> Algorithm:
    """HASAC behind the `Algorithm` interface: this module's steps bound to the networks (`make_nets`)."""
    steps = dict(init=init, act=act, update=update, behaviour_metrics=sampled_action_std)
    return bind_steps(make_nets(config, env), "hasac", METRICS, **steps)


def init(nets: HASACNets, key: jax.Array, hp: HParams) -> HASACLearner:
    config, n_agents = nets.config, nets.n_agents
    actor_key, critic_key = jax.random.split(key)
    actor = jax.vmap(lambda k: nets.actor_init(k, jnp.zeros((1, nets.obs_dim))))(
        jax.random.split(actor_key, n_agents)
    )
    critic_params = nets.critic.init(
        critic_key, jnp.zeros((1, nets.state_dim)), jnp.zeros((1, n_agents, nets.act_dim))
    )
    log_alpha = jnp.full((n_agents,), math.log(config.hasac_alpha_init), jnp.float32)
    critic_log_alpha = jnp.asarray(math.log(config.hasac_alpha_init), jnp.float32)
    return HASACLearner(
        actor=actor,
        critic=critic_params,
        critic_target=critic_params,
        log_alpha=log_alpha,
        critic_log_alpha=critic_log_alpha,
        actor_opt=jax.vmap(lambda p: init_opt(OPTIMIZER, p, hp.actor_lr))(actor),
        critic_opt=init_opt(OPTIMIZER, critic_params, hp.critic_lr),
        alpha_opt=jax.vmap(nets.alpha_tx.init)(log_alpha),
        critic_alpha_opt=nets.alpha_tx.init(critic_log_alpha),
    )


def act(
    nets: HASACNets,
    learner: HASACLearner,
    obs_history: jax.Array,
    global_state: jax.Array,
    key: jax.Array,
    hp: HParams,
    explore: bool,
) -> jax.Array:
    del global_state  # decentralised acting; no critic-based action selection
    obs = obs_history[:, -1]
    if explore:
        return nets.sample_all(learner.actor, obs, key)[0]
    mean, _ = jax.vmap(nets.gaussian)(learner.actor, obs)
    return jnp.tanh(mean) * nets.action_mask  # deterministic evaluation: the mode's squashed mean


def update_critic(
    nets: HASACNets, learner: HASACLearner, batch: Batch, next_actions, next_log_prob, hp: HParams
):
    """`next_actions`, `next_log_prob`: the current policies' sample at the observations m steps ahead
    ([n_agents, B, A], [n_agents, B]; `update` draws them)."""
    critic = nets.critic
    next_q = critic.apply(learner.critic_target, batch.nstep_global_state, jnp.swapaxes(next_actions, 0, 1))
    alpha_c = jnp.exp(learner.critic_log_alpha)
    target = soft_td_target(
        batch.nstep_reward, batch.nstep_discount, next_q, jnp.sum(next_log_prob, 0), alpha_c
    )
    loss_fn = lambda p: td.critic_loss(critic.apply(p, batch.global_state, batch.actions), target)  # noqa: E731
    loss, grads = jax.value_and_grad(loss_fn)(learner.critic)
    updates, opt = OPTIMIZER.update(grads, learner.critic_opt, learner.critic)
    return learner.replace(critic=jax.tree.map(jnp.add, learner.critic, updates), critic_opt=opt), loss


def update_actors(
    nets: HASACNets, learner: HASACLearner, batch: Batch, joint, order_key, step_key, hp: HParams
):
    """HARL's sequential soft policy updates, each followed by that agent's temperature step.
    `joint`: [B, n_agents, A], the current policies' sample at the batch's observations."""
    obs = jnp.swapaxes(batch.obs, 0, 1)  # [n_agents, B, obs_dim]
    mask, alpha_tx = nets.action_mask, nets.alpha_tx

    def agent_step(i, agent_state, joint_actions, k):
        params, opt, log_alpha, alpha_opt = agent_state
        loss_key, resample_key = jax.random.split(k)

        def loss_fn(p):
            own, log_prob = nets.sample(p, obs[i], mask[i], loss_key)
            q = nets.critic.apply(learner.critic, batch.global_state, joint_actions.at[:, i].set(own))
            return soft_actor_loss(jnp.min(q, axis=0), log_prob, jnp.exp(log_alpha)), (log_prob, q)

        (loss, (log_prob, q)), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt = OPTIMIZER.update(grads, opt, params)
        params = jax.tree.map(jnp.add, params, updates)
        alpha_grad = jax.grad(temperature_loss)(log_alpha, log_prob, nets.target_entropy[i])
        alpha_update, alpha_opt = alpha_tx.update(alpha_grad, alpha_opt, log_alpha)
        new_action, _ = nets.sample(params, obs[i], mask[i], resample_key)
        metrics = {"actor_loss": loss, "q_mean": jnp.mean(q), "log_prob": log_prob}
        return (params, opt, log_alpha + alpha_update, alpha_opt), new_action, metrics

    order = random_order(order_key, nets.n_agents, nets.config.harl_fixed_order)
    states = (learner.actor, learner.actor_opt, learner.log_alpha, learner.alpha_opt)
    states, _, metrics = sequential_update(
        order, states, joint, agent_step, jax.random.split(step_key, nets.n_agents)
    )
    actor, actor_opt, log_alpha, alpha_opt = states
    # The critic's joint temperature, from the log-probs each agent had at its own step (as HARL).
    joint_log_prob = jnp.sum(metrics["log_prob"], axis=0)
    c_grad = jax.grad(temperature_loss)(learner.critic_log_alpha, joint_log_prob, nets.joint_target_entropy)
    c_update, c_opt = alpha_tx.update(c_grad, learner.critic_alpha_opt, learner.critic_log_alpha)
    learner = learner.replace(
        actor=actor, actor_opt=actor_opt, log_alpha=log_alpha, alpha_opt=alpha_opt,
        critic_log_alpha=learner.critic_log_alpha + c_update, critic_alpha_opt=c_opt,
    )  # fmt: skip
    entropy = -jnp.mean(metrics["log_prob"])
    return learner, {"actor_loss": jnp.mean(metrics["actor_loss"]), "q_mean": jnp.mean(metrics["q_mean"]),
                     "entropy": entropy}  # fmt: skip


def sampled_action_std(
    nets: HASACNets, learner: HASACLearner, batch: Batch, key: jax.Array, hp: HParams
) -> dict:
    """The std of the exploring actions (`stochasticity.action_std`, as CPIG logs it): STD_DRAWS fresh
    squashed-Gaussian samples tanh(mean + std z) at each of the batch's first STD_STATES observations,
    averaged over states, agents and the agents' real action dims. HASAC explores with that sample
    alone (no added noise, no clip beyond tanh), so `action_std_total` is the same number."""
    obs = jnp.swapaxes(batch.obs[:STD_STATES], 0, 1)  # [n_agents, S, obs_dim]
    draw = lambda k: nets.sample_all(learner.actor, obs, k)[0]  # noqa: E731
    std = action_std(draw, key, STD_DRAWS, nets.action_mask[:, None])
    return {"action_std_z": std, "action_std_total": std}


def update(nets: HASACNets, learner: HASACLearner, batch: Batch, key: jax.Array, hp: HParams):
    """The critic step, the sequential actor and temperature steps, then the target critic's polyak step."""
    critic_key, actor_key = jax.random.split(key)
    init_key, order_key, step_key = jax.random.split(actor_key, 3)
    # The critic step leaves the actors as they are, so the bootstrap sample (next observations) and
    # the sequential update's starting joint action (the batch's observations) are one batched call:
    # a kernel each instead of two. Each half keeps its own key, so the draws are the same as apart.
    next_obs = jnp.swapaxes(batch.nstep_obs_history[..., -1, :], 0, 1)  # [n_agents, B, obs_dim] at t+m
    obs = jnp.stack([next_obs, jnp.swapaxes(batch.obs, 0, 1)])
    actions, log_prob = jax.vmap(nets.sample_all, in_axes=(None, 0, 0))(
        learner.actor, obs, jnp.stack([critic_key, init_key])
    )
    learner, critic_loss = update_critic(nets, learner, batch, actions[0], log_prob[0], hp)
    joint = jnp.swapaxes(actions[1], 0, 1)  # [B, n_agents, A]
    learner, metrics = update_actors(nets, learner, batch, joint, order_key, step_key, hp)
    learner = learner.replace(critic_target=tree_ema(learner.critic_target, learner.critic, 1.0 - hp.tau))
    metrics.update(critic_loss=critic_loss, alpha=jnp.mean(jnp.exp(learner.log_alpha)),
                   critic_alpha=jnp.exp(learner.critic_log_alpha))  # fmt: skip
    return learner, metrics


def _check_log_std(config: Config) -> None:
    if not config.hasac_log_std_min < config.hasac_log_std_max:
        raise ConfigError(
            f"hasac_log_std_min={config.hasac_log_std_min}, hasac_log_std_max={config.hasac_log_std_max}: "
            "need min < max"
        )


# HASAC MuJoCo (HalfCheetah 2x3 / 6x1; no Hopper, Humanoid or Reacher config, so those take the same):
# 20 envs, lr 1e-3 / 1e-3, n_step 10, auto alpha (lr 3e-4). HASAC MPE: 20 envs, lr 5e-4 / 5e-4, n_step 20.
SPEC = register(
    AlgorithmSpec(
        name="hasac",
        build=make_hasac,
        settings=HARL_SETTINGS
        + (
            Setting(
                "hasac_alpha_init", 1.0, float, "initial temperature of every agent and the critic", positive
            ),
            Setting("hasac_alpha_lr", 3e-4, float, "Adam learning rate of log alpha [HARL]", positive),
            Setting("hasac_log_std_min", -20.0, float, "log-std clip of the squashed Gaussian [HARL, SAC]"),
            Setting("hasac_log_std_max", 2.0, float, "log-std clip, upper end"),
        ),
        traced=("actor_lr", "critic_lr", "tau"),
        defaults={
            "mujoco": dict(
                HARL_COMMON, actor_lr=1e-3, critic_lr=1e-3, n_envs=20, hasac_alpha_lr=3e-4, n_step=10
            ),
            "mpe": dict(
                HARL_COMMON, actor_lr=5e-4, critic_lr=5e-4, n_envs=20, hasac_alpha_lr=3e-4, n_step=20
            ),
        },
        n_step=True,
        validate=_check_log_std,
    )
)
