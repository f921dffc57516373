"""HATD3 (HARL; Zhong et al., JMLR 2024): heterogeneous-agent TD3 with a centralised twin critic.

One `update`: the twin critics regress onto the clipped double-Q target with target policy smoothing
(TD3, Fujimoto et al. 2018); every `hatd3_policy_delay`-th update, the agents' deterministic actors are
updated one after another in a fresh random order (`sequential.py`), each maximising Q1 at the joint
action where the agents updated before it already use their new policies; then the target actors and
critics move by polyak averaging (HARL updates the targets only on actor steps, as TD3 does).
The critic target is HARL's n-step one, y = R^(n) + gamma^m (1 - terminal) min_j Q_target_j(s_{t+m}, a'),
from the buffer's `nstep_*` fields (`Config.n_step`; m = n unless t's episode ends sooner).
Choices (documented in docs/algorithms.md): no LayerNorm over the raw input features by default
(`Config.feature_norm` adds one; HARL's off-policy PlainMLP nets have none), no gradient clipping (HARL
clips none off-policy), the last observation of the history as input.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from cpig_jax.algos.base import Algorithm, bind_steps, env_sizes, in_lockstep
from cpig_jax.algos.harl.sequential import HARL_COMMON, HARL_SETTINGS, random_order, sequential_update
from cpig_jax.algos.registry import AlgorithmSpec, register
from cpig_jax.core.buffer import Batch
from cpig_jax.core.optim import Flat, adam, init_opt, tree_ema
from cpig_jax.core.settings import Setting, non_negative, positive_int
from cpig_jax.nets.critics import TwinCritic
from cpig_jax.nets.mlp import MLP
from cpig_jax.rl import td
from envs.core import MultiAgentEnv

if TYPE_CHECKING:  # read as types only: cpig_jax.core.config imports the registry, which imports this module
    from cpig_jax.core.config import Config, HParams

METRICS = ("critic_loss", "actor_loss", "q_mean", "actor_updated")
NO_CLIP = math.inf  # HARL's off-policy learners do not clip gradients
OPTIMIZER = adam(NO_CLIP)  # every actor and critic of the learner (stateless, so built once here)


@struct.dataclass
class HATD3Learner:
    actor: Flat  # per-agent deterministic actors, one parameter vector per agent (`optim.Flat`)
    actor_target: Flat
    critic: Flat  # twin critics (the tree stacks them on a leading axis of 2)
    critic_target: Flat
    actor_opt: tuple  # per-agent Adam states, stacked on the agent axis
    critic_opt: tuple
    step: jax.Array  # [] int32: critic updates so far; actors update when it is a multiple of the delay


def smoothed_target_actions(
    target_actions: jax.Array, noise: jax.Array, policy_noise: float, noise_clip: float
) -> jax.Array:
    """TD3's target policy smoothing (Fujimoto et al. 2018 eq. 15; HARL `get_target_actions`):
    a' = clip(mu'(o') + clip(policy_noise * z, -noise_clip, noise_clip), -1, 1), z ~ N(0, I) = `noise`."""
    smoothing = jnp.clip(policy_noise * noise, -noise_clip, noise_clip)
    return jnp.clip(target_actions + smoothing, -1.0, 1.0)


def actor_update_due(step: jax.Array, policy_delay: int) -> jax.Array:
    """TD3's delayed policy update: after the critic update number `step` (1-based), update the actors iff
    step is a multiple of the delay (HARL: total_it % policy_freq == 0)."""
    return step % policy_delay == 0


def deterministic_actor_loss(q1: jax.Array) -> jax.Array:
    """DDPG/TD3 actor objective for one agent, -E[Q1(s, u)] at the sequential joint action (HARL HATD3)."""
    return -jnp.mean(q1)


def make_tanh_actor(hidden: tuple[int, ...], act_dim: int, feature_norm: bool = False):
    """HARL's deterministic policy: an MLP (ReLU) with a tanh output, actions in [-1, 1]. -> (init, apply)."""
    net = MLP(hidden=tuple(hidden), out_dim=act_dim, activation="relu", input_norm=feature_norm)
    return net.init, lambda params, obs: jnp.tanh(net.apply(params, obs))


def make_harl_critic(config: Config) -> TwinCritic:
    """HARL's twin centralised critics on [state, joint action]: MLPs (ReLU) of widths `harl_hidden`."""
    return TwinCritic(
        MLP(hidden=tuple(config.harl_hidden), out_dim=1, activation="relu", input_norm=config.feature_norm)
    )


class HATD3Nets(NamedTuple):
    """The networks and the env's sizes a HATD3 learner's steps need (`make_nets`); every step below takes
    it first, so a test can call one step on a hand-made batch."""

    config: Config
    actor_init: Callable  # (key, obs) -> one agent's actor params
    policy: Callable  # (params, obs) -> tanh actions
    critic: TwinCritic
    action_mask: jax.Array  # [n_agents, act_dim]
    n_agents: int
    obs_dim: int
    act_dim: int
    state_dim: int

    def all_policies(self, actor: Flat, obs: jax.Array) -> jax.Array:
        """Per-agent parameter vectors [n_agents, P], [n_agents, ..., obs_dim] -> [n_agents, ..., act_dim]."""
        return jax.vmap(self.policy)(actor.tree, obs)


def make_nets(config: Config, env: MultiAgentEnv) -> HATD3Nets:
    actor_init, policy = make_tanh_actor(config.harl_hidden, env.act_dim, config.feature_norm)
    return HATD3Nets(
        config=config,
        actor_init=actor_init,
        policy=policy,
        critic=make_harl_critic(config),
        **env_sizes(env),
    )


def make_hatd3(config: Config, env: MultiAgentEnv) -> Algorithm:
    """HATD3 behind the `Algorithm` interface: this module's steps bound to the networks (`make_nets`)."""
    return bind_steps(make_nets(config, env), "hatd3", METRICS, init=init, act=act, update=update)


def init(nets: HATD3Nets, key: jax.Array, hp: HParams) -> HATD3Learner:
    actor_key, critic_key = jax.random.split(key)
    actor = jax.vmap(lambda k: Flat.of(nets.actor_init(k, jnp.zeros((1, nets.obs_dim)))))(
        jax.random.split(actor_key, nets.n_agents)
    )
    critic_params = Flat.of(
        nets.critic.init(
            critic_key, jnp.zeros((1, nets.state_dim)), jnp.zeros((1, nets.n_agents, nets.act_dim))
        )
    )
    return HATD3Learner(
        actor=actor,
        actor_target=actor,
        critic=critic_params,
        critic_target=critic_params,
        actor_opt=jax.vmap(lambda p: init_opt(OPTIMIZER, p, hp.actor_lr))(actor),
        critic_opt=init_opt(OPTIMIZER, critic_params, hp.critic_lr),
        step=jnp.zeros((), jnp.int32),
    )


def act(
    nets: HATD3Nets,
    learner: HATD3Learner,
    obs_history: jax.Array,
    global_state: jax.Array,
    key: jax.Array,
    hp: HParams,
    explore: bool,
) -> jax.Array:
    del global_state  # decentralised acting; no critic-based action selection
    actions = nets.all_policies(learner.actor, obs_history[:, -1])
    if explore:  # HARL: Gaussian exploration noise (std 0.1) on the deterministic action
        actions = actions + hp.exploration_noise * jax.random.normal(key, actions.shape)
    return jnp.clip(actions, -1.0, 1.0) * nets.action_mask


def update_critic(
    nets: HATD3Nets, learner: HATD3Learner, batch: Batch, next_actions: jax.Array, key: jax.Array, hp: HParams
):
    """`next_actions`: [n_agents, B, A], the target actors' actions m steps ahead (`update` computes
    them), before the smoothing noise. -> (learner with the critic stepped and `step` + 1, loss)."""
    config, critic = nets.config, nets.critic
    noise = jax.random.normal(key, next_actions.shape)
    next_actions = smoothed_target_actions(
        next_actions, noise, config.hatd3_policy_noise, config.hatd3_noise_clip
    )
    next_actions = jnp.swapaxes(next_actions * nets.action_mask[:, None], 0, 1)
    next_q = critic.apply(learner.critic_target.tree, batch.nstep_global_state, next_actions)
    target = td.nstep_td_target(batch.nstep_reward, batch.nstep_discount, next_q)
    loss_fn = lambda p: td.critic_loss(critic.apply(p.tree, batch.global_state, batch.actions), target)  # noqa: E731
    loss, grads = jax.value_and_grad(loss_fn)(learner.critic)
    updates, opt = OPTIMIZER.update(grads, learner.critic_opt, learner.critic)
    params = jax.tree.map(jnp.add, learner.critic, updates)
    return learner.replace(critic=params, critic_opt=opt, step=learner.step + 1), loss


def update_actors(
    nets: HATD3Nets, learner: HATD3Learner, batch: Batch, joint: jax.Array, key: jax.Array, hp: HParams
):
    """HARL's sequential actor update, then polyak updates of the target actors and critics. `joint`:
    [B, n_agents, A], the current policies' joint action at the batch's observations."""
    obs = jnp.swapaxes(batch.obs, 0, 1)  # [n_agents, B, obs_dim]
    policy, mask = nets.policy, nets.action_mask

    def agent_step(i, agent_state, joint_actions, _key):
        params, opt = agent_state

        def loss_fn(p):
            own = policy(p.tree, obs[i]) * mask[i]
            q = nets.critic.apply_first(
                learner.critic.tree, batch.global_state, joint_actions.at[:, i].set(own)
            )
            return deterministic_actor_loss(q)

        grads = jax.grad(loss_fn)(params)
        updates, opt = OPTIMIZER.update(grads, opt, params)
        params = jax.tree.map(jnp.add, params, updates)
        return (params, opt), policy(params.tree, obs[i]) * mask[i], {}

    order_key, step_key = jax.random.split(key)
    order = random_order(order_key, nets.n_agents, nets.config.harl_fixed_order)
    (actor, actor_opt), _, _ = sequential_update(
        order,
        (learner.actor, learner.actor_opt),
        joint,
        agent_step,
        jax.random.split(step_key, nets.n_agents),
    )
    return learner.replace(
        actor=actor,
        actor_opt=actor_opt,
        actor_target=tree_ema(learner.actor_target, actor, 1.0 - hp.tau),
        critic_target=tree_ema(learner.critic_target, learner.critic, 1.0 - hp.tau),
    )


def update(nets: HATD3Nets, learner: HATD3Learner, batch: Batch, key: jax.Array, hp: HParams):
    """One critic step; every `hatd3_policy_delay`-th one the actors and targets too (module docstring)."""
    noise_key, actor_key = jax.random.split(key)
    next_obs = jnp.swapaxes(batch.nstep_obs_history[..., -1, :], 0, 1)  # [n_agents, B, obs_dim] at t+m
    obs = jnp.swapaxes(batch.obs, 0, 1)
    # The target actors at the next observations and the current actors at the batch's (neither changes
    # in the critic step) in one call over the two parameter sets: one batched matmul per layer for both.
    both = jax.tree.map(lambda a, b: jnp.stack([a, b]), learner.actor_target, learner.actor)
    next_actions, actions = jax.vmap(nets.all_policies)(both, jnp.stack([next_obs, obs]))
    learner, critic_loss = update_critic(nets, learner, batch, next_actions, noise_key, hp)
    joint = jnp.swapaxes(actions * nets.action_mask[:, None], 0, 1)  # [B, n_agents, A]
    q_policy = nets.critic.apply_first(learner.critic.tree, batch.global_state, joint)
    # one predicate for all runs: their step counts are equal, so the actors' update is skipped, not
    # computed and discarded, on the steps without one (`in_lockstep`)
    due = in_lockstep(actor_update_due(learner.step, nets.config.hatd3_policy_delay))
    learner = jax.lax.cond(
        due, lambda lr: update_actors(nets, lr, batch, joint, actor_key, hp), lambda lr: lr, learner
    )
    metrics = {
        "critic_loss": critic_loss,
        "actor_loss": deterministic_actor_loss(q_policy),  # at the current policies, before this update
        "q_mean": jnp.mean(q_policy),
        "actor_updated": due.astype(jnp.float32),
    }
    return learner, metrics


# HATD3 MuJoCo: 10 envs, lr 5e-4 / 1e-3, exploration noise 0.1, n_step 5 (Hopper 3x1, Humanoid 17x1) or 10
# (HalfCheetah 2x3; used for 6x1 too; Reacher has no HARL config: the family's 5). HATD3 MPE
# (simple_spread / simple_reference continuous): 20 envs, hidden [128, 128], n_step 1.
_COMMON = dict(HARL_COMMON, actor_lr=5e-4, critic_lr=1e-3, exploration_noise=0.1)
SPEC = register(
    AlgorithmSpec(
        name="hatd3",
        build=make_hatd3,
        settings=HARL_SETTINGS
        + (
            Setting(
                "hatd3_policy_noise",
                0.2,
                float,
                "std of the target policy smoothing noise [TD3]",
                non_negative,
            ),
            Setting("hatd3_noise_clip", 0.5, float, "smoothing noise clipped to +-noise_clip", non_negative),
            Setting(
                "hatd3_policy_delay",
                2,
                int,
                "actor and target updates every this many critic updates",
                positive_int,
            ),
        ),
        traced=("actor_lr", "critic_lr", "tau", "exploration_noise"),
        defaults={
            "mujoco": dict(_COMMON, n_envs=10, n_step=5),
            "mpe": dict(_COMMON, n_envs=20, n_step=1, harl_hidden=(128, 128)),
            "halfcheetah_2x3": dict(n_step=10),
            "halfcheetah_6x1": dict(n_step=10),
        },
        n_step=True,
    )
)
