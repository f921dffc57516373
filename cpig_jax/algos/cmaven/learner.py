"""CMAVEN: MAVEN (Mahajan et al., NeurIPS 2019) with continuous actions, the CPIG paper's Table I baseline.

- A hierarchical policy pi_z(z | s_0) draws a categorical latent z (one of `n_latents`, MAVEN's noise_dim)
  at the episode start from the initial global state; z conditions every agent's utility for the whole
  episode (`episode_start`; the trainer carries it per env and stores it with every step).
- Agent utilities Q_i(o_i, a_i; z) = <phi_i(o_i, a_i), W_i(z)>: an MLP of the observation and the action,
  read out by z-dependent weights from a linear hypernetwork of z (MAVEN's `noise_rnn_agent` hyper head,
  with the action as an input because actions are continuous). Separate parameters per agent.
- Greedy actions by CEM over each agent's own utility (FACMAC's COMIX, Peng et al., NeurIPS 2021; `cem.py`),
  Gaussian exploration noise on top while training (FACMAC's 0.1).
- QMIX's monotonic mixer of the utilities (`mixing.py`), its hypernetworks reading [s, z] (MAVEN's noise
  mixer); TD learning of Q_tot against target networks: y = r + gamma (1 - terminal) Q_tot'(s', a'; z) with
  double Q-learning (MAVEN's `double_q`): a' the CEM-greedy actions of the ONLINE utilities at s', valued by
  the target utilities and mixer; the same z (z is fixed within the episode). By default two utility +
  mixer sets fit the same target y = r + gamma (1 - terminal) min(Q_tot'_1, Q_tot'_2) (`twin_q`, clipped
  double Q as TD3 / QT-Opt: CEM-maximised targets overestimate; a choice not in MAVEN or FACMAC); set 1
  acts and feeds the MI term.
- MAVEN's mutual-information term: a variational discriminator q_psi(z | sigma_t) on the per-step summary
  sigma_t = [s_t, softmax over P probe actions of Q_i(o_i, a_p; z) for every agent]: MAVEN's non-recurrent
  discriminator reads [s_t, softmax_a Q_i(o_i, a; z)] over the discrete actions; the probes (the centre of
  the action box and the centres of its 2 act_dim faces) stand in for the action set. The softmax is blind
  to a shift of an agent's utilities, so z cannot be told apart by a mere offset of Q. Its cross-entropy
  is added to the TD loss with weight `mi_weight` (MAVEN's `mi_loss`); the gradient reaches the utilities.
- pi_z is trained on the episode return by REINFORCE from replay: G = sum_t r_t, so one sampled step t of
  an episode contributes rho * grad log pi_z(z | s_0) (r_t - mean r) (the return split over its steps;
  unbiased up to the constant episode length for on-policy z), rho = min(pi_z / mu_z, `is_clip`) the
  truncated importance weight against the behaviour probability mu_z stored at the draw (MAVEN trains its
  bandit policy from a buffer of recent episodes without a correction), plus MAVEN's entropy bonus.

The latent stored per step is `Latent(z one-hot, s_0, log mu_z(z | s_0))`: the discriminator and the
utilities read z, the REINFORCE update reads s_0 and the behaviour log-probability.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import TYPE_CHECKING, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from cpig_jax.algos.base import Algorithm, bind_steps, env_sizes
from cpig_jax.algos.cmaven.cem import cem_maximize, check_cem_sizes
from cpig_jax.algos.cmaven.mixing import QMixer
from cpig_jax.algos.registry import AlgorithmSpec, register
from cpig_jax.core.optim import adam, init_opt, tree_ema
from cpig_jax.core.settings import ConfigError, Setting, non_negative, positive, positive_int, widths
from cpig_jax.nets.mlp import MLP
from envs.core import MultiAgentEnv

if TYPE_CHECKING:  # read as types only: cpig_jax.core.config imports the registry, which imports this module
    from cpig_jax.core.config import Config, HParams

METRICS = ("td_loss", "mi_loss", "q_tot_mean", "z_policy_loss", "z_entropy")


@dataclasses.dataclass(frozen=True)
class CMAVENSettings:
    """The static settings of CMAVEN (sources in docs/algorithms.md)."""

    n_latents: int = 2  # K, values of z (MAVEN noisemix configs: noise_dim 2)
    hidden: tuple[int, ...] = (256, 256)  # utility MLP widths (ReLU); the HARL baselines' width (choice)
    discrim_hidden: tuple[int, ...] = (64, 64)  # discriminator MLP (MAVEN SMAC: discrim_size 64)
    z_policy_hidden: tuple[int, ...] = (64,)  # hierarchical policy MLP on s_0 (choice)
    mixer_embed: int = 32  # QMIX / FACMAC mixing_embed_dim
    hypernet_hidden: int = 64  # FACMAC hypernet_embed
    # Variance scale of the mixer's weight-hypernetwork outputs (mixing.py; 1 = LeCun): at 1, Q_tot diverged
    # upward on dense Navigation (mean Q_tot +23 after 800 updates, returns near -24); 0.01 kept it bounded.
    mixer_init_scale: float = 0.01
    cem_samples: int = 64  # FACMAC CEM: N = 64
    cem_elites: int = 6  # Ne = 6
    cem_iters: int = 2  # maxits = 2
    cem_init_std: float = 1.0  # std of CEM's first pre-tanh Gaussian (FACMAC: 1)
    mi_weight: float = 1.0  # MAVEN mi_loss (noisemix configs: 1)
    entropy_coef: float = 0.001  # MAVEN entropy_scaling of the hierarchical policy
    is_clip: float = 1.0  # truncation of pi_z / mu_z (choice)
    grad_clip: float = 10.0  # MAVEN / PyMARL grad_norm_clip
    # Clipped double Q over two utility + mixer sets (QT-Opt's remedy for targets maximised by CEM; TD3's
    # min): y uses min(Q_tot'_1, Q_tot'_2) at the online set 1's CEM-greedy a'; set 1 acts (choice, not in
    # MAVEN or FACMAC). With one set, Q_tot diverged upward at 4-8 updates per step on dense Navigation and
    # CMAVEN stayed near random (docs/algorithms.md, "CMAVEN on dense Navigation").
    twin_q: bool = True

    def __post_init__(self) -> None:
        check_cem_sizes(self.cem_samples, self.cem_elites, self.cem_iters)
        if isinstance(self.n_latents, bool) or not isinstance(self.n_latents, int) or self.n_latents < 1:
            raise ValueError(f"cmaven n_latents={self.n_latents!r}: must be an integer >= 1")
        for name in ("hidden", "discrim_hidden", "z_policy_hidden"):
            value = getattr(self, name)
            if not value or not all(isinstance(v, int) and v >= 1 for v in value):
                raise ValueError(f"cmaven {name}={value!r}: must be a non-empty list of integers >= 1")
        for name in ("mixer_embed", "hypernet_hidden"):
            if not getattr(self, name) >= 1:
                raise ValueError(f"cmaven {name}={getattr(self, name)!r}: must be >= 1")
        for name in ("mi_weight", "entropy_coef"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"cmaven {name}={getattr(self, name)!r}: must be >= 0")
        for name in ("is_clip", "grad_clip", "mixer_init_scale", "cem_init_std"):
            if not getattr(self, name) > 0:
                raise ValueError(f"cmaven {name}={getattr(self, name)!r}: must be > 0")


# ----- the per-episode latent -----


class Latent(NamedTuple):
    """The episode latent the trainer carries per env and stores with every step (a pytree)."""

    z: jax.Array  # [..., K] one-hot
    initial_state: jax.Array  # [..., state_dim]: s_0 of the episode, the input of pi_z
    behaviour_log_prob: jax.Array  # [...]: log mu_z(z | s_0) when z was drawn


# ----- networks -----


class UtilityNet(nn.Module):
    """Q_i(o, a; z) = <phi(o, a), W(z)>: MLP features phi (ReLU), z-dependent read-out from a linear
    hypernetwork of z (MAVEN's hyper head W = Linear(z)). o [..., O], a [..., A], z [..., K] broadcast."""

    hidden: tuple[int, ...]

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array, z: jax.Array) -> jax.Array:
        lead = jnp.broadcast_shapes(obs.shape[:-1], action.shape[:-1], z.shape[:-1])
        x = jnp.concatenate(
            [
                jnp.broadcast_to(obs, lead + obs.shape[-1:]),
                jnp.broadcast_to(action, lead + action.shape[-1:]),
            ],
            axis=-1,
        )
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        # Read-out weights of variance 1 / width: initial utilities O(|phi|), not O(sqrt(width) |phi|).
        read_out = nn.Dense(
            self.hidden[-1], kernel_init=nn.initializers.normal(self.hidden[-1] ** -0.5), name="hyper_z"
        )(jnp.broadcast_to(z, lead + z.shape[-1:]))
        return jnp.sum(x * read_out, axis=-1)


def agent_utilities(net: UtilityNet, params, obs: jax.Array, actions: jax.Array, z: jax.Array) -> jax.Array:
    """Every agent's utility with its own parameters (stacked on the agent axis):
    obs [..., n, O], actions [..., n, A], z [..., K] (broadcastable leading dims) -> [..., n]."""
    obs_a, act_a = jnp.moveaxis(obs, -2, 0), jnp.moveaxis(actions, -2, 0)
    q = jax.vmap(lambda p, o, a: net.apply(p, o, a, z))(params, obs_a, act_a)
    return jnp.moveaxis(q, 0, -1)


# ----- losses (pure) -----


def td_target(reward: jax.Array, terminal: jax.Array, next_q_tot: jax.Array, gamma: jax.Array) -> jax.Array:
    """QMIX's one-step target y = r + gamma (1 - terminal) Q_tot'(s', a'*); time limits bootstrap."""
    return reward + gamma * (1.0 - terminal.astype(reward.dtype)) * next_q_tot


def discriminator_loss(logits: jax.Array, z_index: jax.Array) -> jax.Array:
    """MAVEN's MI lower bound term: E[-log q_psi(z | sigma)], the cross-entropy of the discriminator's
    logits [B, K] against the episode's z [B] (MAVEN eq. 7's variational posterior)."""
    log_q = jax.nn.log_softmax(logits, axis=-1)
    return -jnp.mean(jnp.take_along_axis(log_q, z_index[:, None], axis=-1)[:, 0])


def z_policy_loss(
    logits: jax.Array,
    z_index: jax.Array,
    behaviour_log_prob: jax.Array,
    reward: jax.Array,
    entropy_coef: float,
    is_clip: float,
) -> tuple[jax.Array, jax.Array]:
    """REINFORCE of pi_z(z | s_0) on the episode return, one sampled step at a time (module docstring):
    L = -mean[rho * log pi(z | s_0) * (r - mean r)] - entropy_coef * mean H(pi(. | s_0)),
    rho = stop_grad(min(pi / mu, is_clip)). logits [B, K] at the samples' s_0; returns (L, mean entropy)."""
    log_pi_all = jax.nn.log_softmax(logits, axis=-1)
    log_pi = jnp.take_along_axis(log_pi_all, z_index[:, None], axis=-1)[:, 0]
    rho = jax.lax.stop_gradient(jnp.minimum(jnp.exp(log_pi - behaviour_log_prob), is_clip))
    advantage = reward - jnp.mean(reward)
    entropy = -jnp.sum(jnp.exp(log_pi_all) * log_pi_all, axis=-1)
    return -jnp.mean(rho * log_pi * advantage) - entropy_coef * jnp.mean(entropy), jnp.mean(entropy)


# ----- the learner -----


@struct.dataclass
class CMAVENLearner:
    q_params: dict  # {"utility": per-agent stacked, "mixer": ..., "discriminator": ...}: one optimiser
    q_target: dict  # {"utility", "mixer"}: polyak copies
    z_policy: dict
    q_opt: tuple
    z_opt: tuple


class CMAVENNets(NamedTuple):
    """CMAVEN's networks, settings, optimiser and the env's sizes: what its steps read besides the learner."""

    utility: UtilityNet
    mixer: QMixer
    discriminator: MLP
    z_policy: MLP
    settings: CMAVENSettings
    tx: optax.GradientTransformation  # utilities + mixer + discriminator (critic_lr), pi_z (actor_lr)
    action_mask: jax.Array  # [n_agents, act_dim]
    n_agents: int
    obs_dim: int
    act_dim: int
    state_dim: int


def make_nets(s: CMAVENSettings, env: MultiAgentEnv) -> CMAVENNets:
    return CMAVENNets(
        utility=UtilityNet(hidden=tuple(s.hidden)),
        mixer=QMixer(
            n_agents=env.n_agents,
            embed_dim=s.mixer_embed,
            hypernet_hidden=s.hypernet_hidden,
            init_scale=s.mixer_init_scale,
        ),
        discriminator=MLP(hidden=tuple(s.discrim_hidden), out_dim=s.n_latents, activation="relu"),
        z_policy=MLP(hidden=tuple(s.z_policy_hidden), out_dim=s.n_latents, activation="relu"),
        settings=s,
        tx=adam(s.grad_clip),
        **env_sizes(env),
    )


def probe_actions(act_dim: int) -> jax.Array:
    """[2 act_dim + 1, act_dim]: the centre of the action box and the centres of its faces, the fixed action
    set over which an agent's z-conditioned preferences are read (MAVEN's softmax over discrete actions)."""
    eye = jnp.eye(act_dim)
    return jnp.concatenate([jnp.zeros((1, act_dim)), eye, -eye], axis=0)


def discriminator_input(state: jax.Array, probe_q: jax.Array) -> jax.Array:
    """sigma_t = [s_t, softmax over the probe actions of each agent's utility]: state [B, S], probe_q
    [P, B, n] (MAVEN's [s_t, softmax_a Q_i(o_i, a; z)], invariant to a shift of an agent's utilities)."""
    boltzmann = jax.nn.softmax(probe_q, axis=0)  # [P, B, n]
    flat = jnp.moveaxis(boltzmann, 0, -1).reshape(state.shape[:-1] + (-1,))  # [B, n * P]
    return jnp.concatenate([state, flat], axis=-1)


def greedy_actions(nets: CMAVENNets, utility_params, obs: jax.Array, z: jax.Array, key: jax.Array):
    """CEM-greedy action of every agent's own utility: obs [..., n, O], z [..., K] -> CEMResult with
    action [..., n, A] and value [..., n] (the utilities there)."""
    s, action_mask = nets.settings, nets.action_mask
    shape = obs.shape[:-1] + (action_mask.shape[-1],)
    score = lambda a: agent_utilities(nets.utility, utility_params, obs, a * action_mask, z)
    result = cem_maximize(score, key, shape, s.cem_samples, s.cem_elites, s.cem_iters, s.cem_init_std)
    return result._replace(action=result.action * action_mask)


def mixed_q(nets: CMAVENNets, utility, mixer, obs, actions, global_state, z) -> jax.Array:
    """Q_tot(s, a; z) of one utility + mixer set: obs [B, n, O], actions [B, n, A], global_state [B, S],
    z [B, K] -> [B]."""
    q = agent_utilities(nets.utility, utility, obs, actions, z)  # [B, n]
    return nets.mixer.apply(mixer, q, jnp.concatenate([global_state, z], axis=-1))


def q_sets(params: dict) -> list[tuple[str, str]]:
    """The (utility, mixer) key pairs present in params: one set, or two with twin_q."""
    return [("utility", "mixer")] + ([("utility2", "mixer2")] if "utility2" in params else [])


def clipped_q_tot(nets: CMAVENNets, params: dict, obs, actions, global_state, z) -> jax.Array:
    """Q_tot of the one set, or the smaller of the twin sets' (clipped double Q: TD3, QT-Opt) -> [B]."""
    q_tots = [mixed_q(nets, params[u], params[m], obs, actions, global_state, z) for u, m in q_sets(params)]
    return functools.reduce(jnp.minimum, q_tots)


def q_loss(nets: CMAVENNets, q_params: dict, batch, z: jax.Array, target: jax.Array, mi_weight: float):
    """The agents' objective: TD loss of the mixed Q_tot(s, a; z) toward y (summed over the twin sets when
    there are two) plus `mi_weight` times the discriminator's cross-entropy on sigma_t of set 1 (MAVEN's
    `loss + mi_loss * discrim_loss`). Returns (loss, (td, mi, mean Q_tot of set 1))."""
    target = jax.lax.stop_gradient(target)
    q_tots = [
        mixed_q(nets, q_params[u], q_params[m], batch.obs, batch.actions, batch.global_state, z)
        for u, m in q_sets(q_params)
    ]
    td = sum(jnp.mean(jnp.square(q_tot - target)) for q_tot in q_tots)
    n_agents, act_dim = batch.actions.shape[-2:]
    probes = probe_actions(act_dim)
    probes = jnp.broadcast_to(
        probes[:, None, None, :], (probes.shape[0], 1, n_agents, act_dim)
    )  # [P, 1, n, A]
    probe_q = agent_utilities(nets.utility, q_params["utility"], batch.obs, probes, z)  # [P, B, n]
    sigma = discriminator_input(batch.global_state, probe_q)
    mi = discriminator_loss(
        nets.discriminator.apply(q_params["discriminator"], sigma), jnp.argmax(z, axis=-1)
    )
    return td + mi_weight * mi, (td, mi, jnp.mean(q_tots[0]))


def init_set(nets: CMAVENNets, utility_key: jax.Array, mixer_key: jax.Array) -> tuple[dict, dict]:
    """One utility + mixer set: per-agent utilities (stacked on the agent axis) and the mixer."""
    k = nets.settings.n_latents
    inputs = (jnp.zeros((1, nets.obs_dim)), jnp.zeros((1, nets.act_dim)), jnp.zeros((1, k)))
    utility = jax.vmap(lambda kk: nets.utility.init(kk, *inputs))(
        jax.random.split(utility_key, nets.n_agents)
    )
    mixer = nets.mixer.init(mixer_key, jnp.zeros((1, nets.n_agents)), jnp.zeros((1, nets.state_dim + k)))
    return utility, mixer


def init(nets: CMAVENNets, key: jax.Array, hp: HParams) -> CMAVENLearner:
    utility_key, mixer_key, discrim_key, z_key = jax.random.split(key, 4)
    utility, mixer = init_set(nets, utility_key, mixer_key)
    n_probes = probe_actions(nets.act_dim).shape[0]
    discriminator = nets.discriminator.init(
        discrim_key, jnp.zeros((1, nets.state_dim + nets.n_agents * n_probes))
    )
    z_policy = nets.z_policy.init(z_key, jnp.zeros((1, nets.state_dim)))
    q_params = {"utility": utility, "mixer": mixer, "discriminator": discriminator}
    if nets.settings.twin_q:  # a second set from its own keys
        q_params["utility2"], q_params["mixer2"] = init_set(
            nets, *jax.random.split(jax.random.fold_in(key, 1))
        )
    return CMAVENLearner(
        q_params=q_params,
        q_target={name: q_params[name] for pair in q_sets(q_params) for name in pair},
        z_policy=z_policy,
        q_opt=init_opt(nets.tx, q_params, hp.critic_lr),
        z_opt=init_opt(nets.tx, z_policy, hp.actor_lr),
    )


def episode_start(nets: CMAVENNets, learner: CMAVENLearner, obs, global_state, key, hp) -> Latent:
    """Draw z ~ pi_z(. | s_0) for one env's new episode; the latent also keeps s_0 and log mu(z | s_0)."""
    del obs, hp
    logits = nets.z_policy.apply(learner.z_policy, global_state)
    z_index = jax.random.categorical(key, logits)
    log_prob = jax.nn.log_softmax(logits)[z_index]
    return Latent(jax.nn.one_hot(z_index, nets.settings.n_latents), global_state, log_prob)


def act(nets: CMAVENNets, learner, obs_history, global_state, key, hp, explore: bool, latent: Latent):
    """CEM-greedy actions of one env's agents under the episode's z; Gaussian noise when exploring."""
    del global_state
    cem_key, noise_key = jax.random.split(key)
    actions = greedy_actions(nets, learner.q_params["utility"], obs_history[:, -1], latent.z, cem_key).action
    if explore:  # FACMAC's COMIX: Gaussian noise (std 0.1) on the CEM action
        actions = actions + hp.exploration_noise * jax.random.normal(noise_key, actions.shape)
    return jnp.clip(actions, -1.0, 1.0) * nets.action_mask


def update_q(nets: CMAVENNets, learner: CMAVENLearner, batch, key: jax.Array, hp: HParams):
    """One step of the utilities, mixer(s) and discriminator on `q_loss` toward the double-Q target
    (MAVEN's double_q: the online utilities pick a' by CEM, the target ones value it); the targets are left
    alone (`update` averages them). Returns (learner, (td, mi, mean Q_tot))."""
    z = batch.latent.z
    next_actions = greedy_actions(nets, learner.q_params["utility"], batch.next_obs, z, key).action
    next_q_tot = clipped_q_tot(
        nets, learner.q_target, batch.next_obs, next_actions, batch.next_global_state, z
    )
    target = td_target(batch.reward, batch.terminal, next_q_tot, hp.gamma)
    loss = lambda p: q_loss(nets, p, batch, z, target, nets.settings.mi_weight)  # noqa: E731
    grads, stats = jax.grad(loss, has_aux=True)(learner.q_params)
    updates, q_opt = nets.tx.update(grads, learner.q_opt, learner.q_params)
    return learner.replace(q_params=jax.tree.map(jnp.add, learner.q_params, updates), q_opt=q_opt), stats


def update_z_policy(nets: CMAVENNets, learner: CMAVENLearner, batch, hp: HParams):
    """One step of the latent policy pi_z on `z_policy_loss`. Returns (learner, (loss, entropy))."""
    s, latent = nets.settings, batch.latent

    def z_loss(params):
        logits = nets.z_policy.apply(params, latent.initial_state)
        return z_policy_loss(
            logits, jnp.argmax(latent.z, axis=-1), latent.behaviour_log_prob, batch.reward, s.entropy_coef,
            s.is_clip,
        )  # fmt: skip

    (loss, entropy), grads = jax.value_and_grad(z_loss, has_aux=True)(learner.z_policy)
    updates, z_opt = nets.tx.update(grads, learner.z_opt, learner.z_policy)
    return learner.replace(z_policy=jax.tree.map(jnp.add, learner.z_policy, updates), z_opt=z_opt), (
        loss,
        entropy,
    )


def update(nets: CMAVENNets, learner: CMAVENLearner, batch, key: jax.Array, hp: HParams):
    """`update_q`, `update_z_policy` (both from the learner before this update), then the Polyak targets."""
    q_learner, (td, mi, q_tot_mean) = update_q(nets, learner, batch, key, hp)
    z_learner, (z_pl, z_entropy) = update_z_policy(nets, learner, batch, hp)
    online = {name: q_learner.q_params[name] for name in learner.q_target}
    learner = CMAVENLearner(
        q_params=q_learner.q_params,
        q_target=tree_ema(learner.q_target, online, 1.0 - hp.tau),
        z_policy=z_learner.z_policy,
        q_opt=q_learner.q_opt,
        z_opt=z_learner.z_opt,
    )
    metrics = {
        "td_loss": td,
        "mi_loss": mi,
        "q_tot_mean": q_tot_mean,
        "z_policy_loss": z_pl,
        "z_entropy": z_entropy,
    }
    return learner, metrics


def settings_of(config: Config) -> CMAVENSettings:
    """CMAVENSettings from the config's cmaven_* keys."""
    return CMAVENSettings(
        **{f.name: getattr(config, f"cmaven_{f.name}") for f in dataclasses.fields(CMAVENSettings)}
    )


def make_cmaven(config: Config, env: MultiAgentEnv) -> Algorithm:
    """CMAVEN behind the `Algorithm` interface: this module's steps bound to the networks (`make_nets`)."""
    nets = make_nets(settings_of(config), env)
    return bind_steps(nets, "cmaven", METRICS, init=init, act=act, update=update, episode_start=episode_start)


def _validate(config: Config) -> None:
    try:
        settings_of(config)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    if config.n_step != 1:
        raise ConfigError(f"n_step={config.n_step}: cmaven's TD target is one-step; use n_step=1")


# One update per vector step with HARL's batch 1000 and polyak 0.005, as the HARL baselines here (choice);
# lr 5e-4 (MAVEN's lr), exploration noise 0.1 (FACMAC's COMIX); HATD3's env counts and MPE widths.
_DEFAULT = CMAVENSettings()
_COMMON = dict(
    batch_size=1000, updates_per_step=1, tau=0.005, actor_lr=5e-4, critic_lr=5e-4, exploration_noise=0.1
)
SPEC = register(
    AlgorithmSpec(
        name="cmaven",
        build=make_cmaven,
        settings=(
            Setting(
                "cmaven_n_latents",
                _DEFAULT.n_latents,
                int,
                "K, values of the latent z [MAVEN noise_dim]",
                positive_int,
            ),
            Setting("cmaven_hidden", _DEFAULT.hidden, tuple[int, ...], "utility MLP widths (ReLU)", widths),
            Setting(
                "cmaven_discrim_hidden",
                _DEFAULT.discrim_hidden,
                tuple[int, ...],
                "discriminator MLP widths [MAVEN]",
                widths,
            ),
            Setting(
                "cmaven_z_policy_hidden", _DEFAULT.z_policy_hidden, tuple[int, ...], "pi_z MLP widths", widths
            ),
            Setting("cmaven_mixer_embed", _DEFAULT.mixer_embed, int, "QMIX mixing_embed_dim", positive_int),
            Setting(
                "cmaven_hypernet_hidden",
                _DEFAULT.hypernet_hidden,
                int,
                "mixer hypernetwork width [FACMAC]",
                positive_int,
            ),
            Setting(
                "cmaven_mixer_init_scale",
                _DEFAULT.mixer_init_scale,
                float,
                "variance scale of the mixer's weight hypernetworks' outputs",
                positive,
            ),
            Setting(
                "cmaven_cem_samples",
                _DEFAULT.cem_samples,
                int,
                "CEM samples per round [FACMAC]",
                positive_int,
            ),
            Setting(
                "cmaven_cem_elites",
                _DEFAULT.cem_elites,
                int,
                "CEM elites (>= 2, <= samples) [FACMAC]",
                positive_int,
            ),
            Setting("cmaven_cem_iters", _DEFAULT.cem_iters, int, "CEM rounds [FACMAC]", positive_int),
            Setting(
                "cmaven_cem_init_std",
                _DEFAULT.cem_init_std,
                float,
                "std of CEM's first pre-tanh Gaussian [FACMAC: 1]",
                positive,
            ),
            Setting(
                "cmaven_mi_weight",
                _DEFAULT.mi_weight,
                float,
                "weight of the discriminator loss [MAVEN mi_loss]",
                non_negative,
            ),
            Setting(
                "cmaven_entropy_coef",
                _DEFAULT.entropy_coef,
                float,
                "pi_z entropy bonus [MAVEN entropy_scaling]",
                non_negative,
            ),
            Setting(
                "cmaven_is_clip", _DEFAULT.is_clip, float, "truncation of pi_z / mu_z (choice)", positive
            ),
            Setting(
                "cmaven_grad_clip", _DEFAULT.grad_clip, float, "global-norm gradient clip [MAVEN]", positive
            ),
            Setting(
                "cmaven_twin_q",
                _DEFAULT.twin_q,
                bool,
                "clipped double Q over two utility + mixer sets (choice)",
            ),
        ),
        traced=("actor_lr", "critic_lr", "tau", "exploration_noise"),
        defaults={
            "mujoco": dict(_COMMON, n_envs=10),
            "mpe": dict(_COMMON, n_envs=20, cmaven_hidden=(128, 128)),
        },
        validate=_validate,
        doc="MAVEN with continuous actions: CEM-greedy z-conditioned utilities, QMIX mixer, MI discriminator",
    )
)
