"""MAT, the Multi-Agent Transformer (Wen et al., "Multi-Agent Reinforcement Learning is a Sequence Modeling
Problem", NeurIPS 2022), for continuous actions.

An encoder (self-attention over all agents' observation embeddings) gives a representation o_hat^m and a
value V(o_hat^m) per agent; a decoder generates the joint action agent by agent: agent m's Gaussian mean reads
the encoder's output and the actions of agents 1..m-1 only (a causal mask over the action tokens, shifted by
one with a zero start token). Acting decodes sequentially (a `lax.fori_loop` over the static agent count);
training re-evaluates stored joint actions in one teacher-forced pass with the same mask, which gives the
same log-probs (tests/algos/test_mat.py). The update is MAT's PPO (paper eq. 4-5): per-agent GAE advantages
from the per-agent values on the shared team reward, normalised per rollout; the clipped surrogate on each
agent's conditional ratio pi(a^m | o, a^{1:m-1}) / pi_old (or, `mat_ratio="joint"`, on the joint action's
ratio with the agents' mean advantage); MAT's clipped Huber value loss on ValueNorm-normalised returns; one
Adam over encoder and decoder. The std is state-independent, std = 0.5 sigmoid(w) with w a learnt vector
started at 1 (MAT's code names w `log_std`). The GAE, surrogate, value-loss, ValueNorm and Gaussian pieces are
MAPPO's (`cpig_jax.rl.ppo`). Settings and choices: docs/algorithms.md.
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
    one_of,
    positive,
    positive_int,
    unit_closed,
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
STD_LOGIT_INIT = 1.0  # MAT's decoder starts its std parameter at ones: std = 0.5 sigmoid(1) = 0.366
HUBER_DELTA = 10.0  # MAT's huber_delta
RELU_GAIN = math.sqrt(2.0)  # MAT's init_(..., activate=True): orthogonal with the ReLU gain
SMALL_GAIN = 0.01  # MAT's init_ default gain: attention projections and output layers


def causal_mask(n: int) -> jax.Array:
    """[n, n] bool, True where query position i may attend to key position j (j <= i)."""
    return jnp.tril(jnp.ones((n, n), dtype=bool))


def attend(query: jax.Array, key: jax.Array, value: jax.Array, mask: jax.Array | None) -> jax.Array:
    """Scaled dot-product attention over the token axis: query/key/value [..., L, d] -> [..., L, d];
    softmax_j(q_i . k_j / sqrt(d)) over the j that `mask[i, j]` allows (all j when mask is None)."""
    scores = query @ jnp.swapaxes(key, -1, -2) / math.sqrt(query.shape[-1])
    if mask is not None:
        scores = jnp.where(mask, scores, -jnp.inf)
    return jax.nn.softmax(scores, axis=-1) @ value


def _dense(width: int, gain: float, name: str | None = None) -> nn.Dense:
    init = orthogonal(gain)
    return nn.Dense(width, kernel_init=init, bias_init=nn.initializers.zeros, name=name)


class SelfAttention(nn.Module):
    """MAT's multi-head attention: separate key / value / query inputs, optional causal mask."""

    n_embd: int
    n_head: int
    masked: bool

    @nn.compact
    def __call__(self, key, value, query):
        length, head = query.shape[-2], self.n_embd // self.n_head

        def heads(x, name):  # [..., L, D] -> [..., H, L, D / H]
            x = _dense(self.n_embd, SMALL_GAIN, name)(x)
            return jnp.swapaxes(x.reshape(x.shape[:-1] + (self.n_head, head)), -2, -3)

        k, v, q = heads(key, "key"), heads(value, "value"), heads(query, "query")
        y = attend(q, k, v, causal_mask(length) if self.masked else None)
        y = jnp.swapaxes(y, -2, -3).reshape(query.shape)
        return _dense(self.n_embd, SMALL_GAIN, "proj")(y)


class Mlp(nn.Module):
    n_embd: int

    @nn.compact
    def __call__(self, x):
        return _dense(self.n_embd, SMALL_GAIN)(nn.gelu(_dense(self.n_embd, RELU_GAIN)(x)))


class EncodeBlock(nn.Module):
    """Unmasked self-attention over the agents, then an MLP; residuals with post-LayerNorm (MAT)."""

    n_embd: int
    n_head: int

    @nn.compact
    def __call__(self, x):
        x = nn.LayerNorm()(x + SelfAttention(self.n_embd, self.n_head, masked=False)(x, x, x))
        return nn.LayerNorm()(x + Mlp(self.n_embd)(x))


class DecodeBlock(nn.Module):
    """Causal self-attention over the action tokens; causal attention with the encoder's representation as
    the query and the action tokens as keys / values; an MLP (MAT's DecodeBlock)."""

    n_embd: int
    n_head: int

    @nn.compact
    def __call__(self, x, rep):
        x = nn.LayerNorm()(x + SelfAttention(self.n_embd, self.n_head, masked=True)(x, x, x))
        x = nn.LayerNorm()(rep + SelfAttention(self.n_embd, self.n_head, masked=True)(x, x, rep))
        return nn.LayerNorm()(x + Mlp(self.n_embd)(x))


def _head(x, n_embd: int, out: int):
    return _dense(out, SMALL_GAIN)(nn.LayerNorm()(nn.gelu(_dense(n_embd, RELU_GAIN)(x))))


class Encoder(nn.Module):
    n_block: int
    n_embd: int
    n_head: int

    @nn.compact
    def __call__(self, obs):
        """obs [..., n_agents, obs_dim] -> (values [..., n_agents], rep [..., n_agents, n_embd])."""
        x = nn.gelu(_dense(self.n_embd, RELU_GAIN)(nn.LayerNorm()(obs)))
        rep = nn.LayerNorm()(x)
        for _ in range(self.n_block):
            rep = EncodeBlock(self.n_embd, self.n_head)(rep)
        return _head(rep, self.n_embd, 1)[..., 0], rep


class Decoder(nn.Module):
    act_dim: int
    n_block: int
    n_embd: int
    n_head: int

    @nn.compact
    def __call__(self, shifted_actions, rep):
        """shifted_actions [..., n_agents, act_dim] (row m = agent m-1's action, row 0 zeros), rep ->
        (means [..., n_agents, act_dim], std [act_dim])."""
        x = nn.LayerNorm()(nn.gelu(_dense(self.n_embd, RELU_GAIN)(shifted_actions)))
        for _ in range(self.n_block):
            x = DecodeBlock(self.n_embd, self.n_head)(x, rep)
        std_logit = self.param("std_logit", nn.initializers.constant(STD_LOGIT_INIT), (self.act_dim,))
        return _head(x, self.n_embd, self.act_dim), STD_SCALE * jax.nn.sigmoid(std_logit)


class MultiAgentTransformer(nn.Module):
    act_dim: int
    n_block: int
    n_embd: int
    n_head: int

    def setup(self):
        self.encoder = Encoder(self.n_block, self.n_embd, self.n_head)
        self.decoder = Decoder(self.act_dim, self.n_block, self.n_embd, self.n_head)

    def encode(self, obs):
        return self.encoder(obs)

    def decode(self, shifted_actions, rep):
        return self.decoder(shifted_actions, rep)

    def __call__(self, obs, actions):
        """Teacher-forced pass: (values, means, std) of `actions` [..., n_agents, act_dim] at `obs`."""
        values, rep = self.encode(obs)
        means, std = self.decode(shift_actions(actions), rep)
        return values, means, std


def shift_actions(actions: jax.Array) -> jax.Array:
    """[..., n, A] -> [..., n, A] with row 0 zeros (the start token) and row m = actions[m - 1]."""
    return jnp.concatenate([jnp.zeros_like(actions[..., :1, :]), actions[..., :-1, :]], axis=-2)


def sequential_decode(decode, rep: jax.Array, noise: jax.Array, action_mask: jax.Array):
    """Generate one env's joint action agent by agent: step m runs the decoder on the actions chosen so far
    (later rows still zeros, which the causal mask hides from agent m) and takes agent m's row.

    decode: (shifted_actions [n, A], rep [n, E]) -> (means [n, A], std [A]); noise [n, A] (zeros: the
    deterministic mean actions). Returns (actions [n, A], per-agent log-probs [n]); actions are masked by
    `action_mask` [n, A] and fed, masked, to the later agents.
    """
    n = rep.shape[0]

    def agent_step(m, carry):
        actions, log_probs = carry
        means, std = decode(shift_actions(actions), rep)
        mean = jax.lax.dynamic_index_in_dim(means, m, keepdims=False)
        mask = jax.lax.dynamic_index_in_dim(action_mask, m, keepdims=False)
        action = (mean + std * noise[m]) * mask
        log_prob = gaussian_log_prob(action, mean, std, mask)
        return actions.at[m].set(action), log_probs.at[m].set(log_prob)

    zeros = (jnp.zeros_like(noise), jnp.zeros((n,), noise.dtype))
    return jax.lax.fori_loop(0, n, agent_step, zeros)


def evaluate_actions(
    net: MultiAgentTransformer, params, obs: jax.Array, actions: jax.Array, action_mask: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Teacher-forced parallel decoding of stored joint actions (one pass, causal mask): values [..., n],
    per-agent log-probs log pi(a^m | o, a^{1:m-1}) [..., n], the entropy per active action entry (MAT's
    code averages the Gaussian entropy over action entries; padded entries are left out) and std [A]."""
    values, means, std = net.apply(params, obs, actions)
    log_prob = gaussian_log_prob(actions, means, std, action_mask)
    entropy = jnp.sum(gaussian_entropy(std, action_mask)) / jnp.sum(action_mask)
    return values, log_prob, entropy, std


def mat_policy_objective(
    log_prob: jax.Array, old_log_prob: jax.Array, advantage: jax.Array, clip: float, ratio: str
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The clipped surrogate to maximise, with its ratios and log-ratios, on [B, n_agents] log-probs and
    advantages. "agent": MAT eq. 5, 1/(B n) sum_b sum_m min(r^m A^m, clip(r^m) A^m) with
    r^m = pi(a^m | o, a^{1:m-1}) / pi_old(...). "joint": the joint action's ratio prod_m r^m against the
    agents' mean advantage (GAE is linear in V, so that is the advantage of the joint value mean_m V^m)."""
    log_ratio = log_prob - old_log_prob
    if ratio == "joint":
        log_ratio, advantage = jnp.sum(log_ratio, axis=-1), jnp.mean(advantage, axis=-1)
    ratios = jnp.exp(log_ratio)
    return ppo_clipped_objective(ratios, advantage, clip), ratios, log_ratio


@struct.dataclass
class MATLearner:
    params: dict  # encoder + decoder (one network, one optimiser, as MAT)
    opt: tuple
    value_norm: ValueNormState


@struct.dataclass
class Samples:
    """A rollout flattened to N = T x n_envs samples."""

    obs: jax.Array  # [N, n_agents, obs_dim]
    actions: jax.Array  # [N, n_agents, act_dim]
    old_log_prob: jax.Array  # [N, n_agents]
    advantage: jax.Array  # [N, n_agents], normalised
    old_value: jax.Array  # [N, n_agents], in the units of `target`
    target: jax.Array  # [N, n_agents]


class MATNets(NamedTuple):
    """MAT's network, optimiser and static sizes: what its steps read besides the learner state."""

    config: Config
    net: MultiAgentTransformer
    tx: optax.GradientTransformation  # one Adam over encoder and decoder
    action_mask: jax.Array  # [n_agents, act_dim] (float32, as every env gives it)
    n_agents: int
    obs_dim: int
    act_dim: int
    state_dim: int
    n_samples: int  # samples per rollout: n_envs x mat_rollout_length


def make_nets(config: Config, env: MultiAgentEnv) -> MATNets:
    n_samples = config.n_envs * config.mat_rollout_length
    return MATNets(
        config=config,
        net=MultiAgentTransformer(env.act_dim, config.mat_n_block, config.mat_n_embd, config.mat_n_head),
        tx=adam(config.mat_grad_clip),
        n_samples=n_samples,
        **env_sizes(env),
    )


def make_mat(config: Config, env: MultiAgentEnv) -> Algorithm:
    """MAT behind the `Algorithm` interface: this module's steps bound to the network (`make_nets`)."""
    nets, steps = make_nets(config, env), dict(init=init, act=act, update=None, update_rollout=update_rollout)
    return bind_steps(nets, "mat", METRICS, rollout_length=config.mat_rollout_length, **steps)


def init(nets: MATNets, key: jax.Array, hp: HParams) -> MATLearner:
    obs, actions = jnp.zeros((1, nets.n_agents, nets.obs_dim)), jnp.zeros((1, nets.n_agents, nets.act_dim))
    params = nets.net.init(key, obs, actions)
    return MATLearner(params=params, opt=init_opt(nets.tx, params, hp.actor_lr), value_norm=init_value_norm())


def act(nets: MATNets, learner, obs_history, global_state, key, hp, explore: bool) -> jax.Array:
    del global_state, hp  # MAT's encoder reads the observations (MAT's default, encode_state off)
    net, shape = nets.net, (nets.n_agents, nets.act_dim)
    _, rep = net.apply(learner.params, obs_history[:, -1], method=MultiAgentTransformer.encode)
    decode = lambda shifted, r: net.apply(learner.params, shifted, r, method=MultiAgentTransformer.decode)  # noqa: E731
    noise = jax.random.normal(key, shape) if explore else jnp.zeros(shape)
    actions, _ = sequential_decode(decode, rep, noise, nets.action_mask)
    # Exploring actions go out unclipped (their log-prob is exact; the env clips), as MAPPO here.
    return actions if explore else jnp.clip(actions, -1.0, 1.0)


def denormalize(learner: MATLearner, values: jax.Array) -> jax.Array:
    mean, std = value_norm_stats(learner.value_norm)
    return values * std + mean


def prepare(nets: MATNets, learner: MATLearner, traj: Trajectory, hp: HParams):
    """Per-agent GAE on the team reward (values denormalised), ValueNorm update, normalised targets."""
    net = nets.net
    obs = traj.obs_history[..., -1, :]  # [T, E, n, obs_dim]
    encode = lambda o: net.apply(learner.params, o, method=MultiAgentTransformer.encode)[0]  # noqa: E731
    old_value = denormalize(learner, encode(obs))  # [T, E, n]
    next_value = denormalize(learner, encode(traj.next_obs))
    done = jnp.logical_or(traj.terminal, traj.truncated)[..., None]
    advantage = gae_advantages(
        traj.reward[..., None], old_value, next_value, traj.terminal[..., None], done, hp.gamma,
        nets.config.mat_gae_lambda,
    )  # fmt: skip
    returns = advantage + old_value
    value_norm = value_norm_update(learner.value_norm, returns)
    mean, std = value_norm_stats(value_norm)
    flat = lambda x: x.reshape((nets.n_samples,) + x.shape[2:])  # noqa: E731
    obs, actions, advantage = flat(obs), flat(traj.actions), flat(advantage)
    old_log_prob = evaluate_actions(net, learner.params, obs, actions, nets.action_mask)[1]
    samples = Samples(
        obs=obs, actions=actions, old_log_prob=old_log_prob,
        advantage=(advantage - jnp.mean(advantage)) / (jnp.std(advantage) + 1e-5),
        old_value=flat((old_value - mean) / std), target=flat((returns - mean) / std),
    )  # fmt: skip
    stats = {"return_mean": jnp.mean(returns), "return_std": jnp.std(returns)}
    return learner.replace(value_norm=value_norm), samples, stats


def loss(nets: MATNets, params: dict, mb: Samples) -> tuple[jax.Array, dict]:
    """MAT's PPO loss on one minibatch: clipped surrogate, entropy bonus and clipped value loss."""
    config, mask = nets.config, nets.action_mask
    values, log_prob, entropy, std = evaluate_actions(nets.net, params, mb.obs, mb.actions, mask)
    objective, ratios, log_ratio = mat_policy_objective(
        log_prob, mb.old_log_prob, mb.advantage, config.mat_clip, config.mat_ratio
    )
    value_loss = clipped_value_loss(values, mb.old_value, mb.target, config.mat_clip, HUBER_DELTA)
    total = -objective - config.mat_entropy_coef * entropy + config.mat_value_loss_coef * value_loss
    stats = {
        "policy_loss": -objective, "value_loss": value_loss, "entropy": entropy,
        "approx_kl": jnp.mean((ratios - 1.0) - log_ratio),  # Schulman's k3 estimator, >= 0
        "clip_fraction": jnp.mean((jnp.abs(ratios - 1.0) > config.mat_clip).astype(jnp.float32)),
        "policy_std": jnp.sum(std * jnp.max(mask, 0)) / jnp.sum(jnp.max(mask, 0)),
        "value_mean": jnp.mean(values),
    }  # fmt: skip
    return total, stats


def minibatch_update(nets: MATNets, learner: MATLearner, mb: Samples, hp: HParams):
    """One Adam step of the whole transformer on `loss`."""
    grads, stats = jax.grad(lambda p: loss(nets, p, mb), has_aux=True)(learner.params)
    updates, opt = nets.tx.update(grads, learner.opt, learner.params)
    return learner.replace(params=jax.tree.map(jnp.add, learner.params, updates), opt=opt), stats


def update_rollout(nets: MATNets, learner: MATLearner, traj: Trajectory, key: jax.Array, hp: HParams):
    """`prepare`, then `mat_epochs` epochs over shuffled minibatches of the rollout."""
    config = nets.config
    learner, samples, return_stats = prepare(nets, learner, traj, hp)

    step = lambda lr, mb: minibatch_update(nets, lr, mb, hp)  # noqa: E731
    learner, metrics = minibatch_epochs(
        step, learner, samples, key, config.mat_epochs, config.mat_minibatches
    )
    return learner, {**jax.tree.map(jnp.mean, metrics), **return_stats}


MAT_RATIOS = ("agent", "joint")  # the PPO ratio forms of `mat_policy_objective`


def _check_mat(config: Config) -> None:
    """Cross-setting checks: equal head widths, minibatches that split a rollout evenly."""
    if config.mat_n_embd % config.mat_n_head:
        raise ConfigError(
            f"mat_n_head={config.mat_n_head}: must divide mat_n_embd={config.mat_n_embd} (equal head widths)"
        )
    samples = config.n_envs * config.mat_rollout_length
    if samples % config.mat_minibatches:
        raise ConfigError(
            f"mat_minibatches={config.mat_minibatches}: must divide n_envs x mat_rollout_length = {samples}"
        )


_S = Setting
# MAT's published scripts (PKU-MARL/Multi-Agent-Transformer mat/scripts/train_mpe.sh, train_mujoco.sh; rest
# from mat/config.py; docs/algorithms.md). MPE: lr 7e-4, 10 epochs, clip 0.05, 1 minibatch, 25-step rollouts
# (128 envs there; 40 here so that 40 x 25 is one 1000-step evaluation period, as MAPPO). MuJoCo: lr 5e-5,
# 10 epochs, clip 0.05, entropy 0.001, grad norm 0.5, 40 minibatches, 100-step rollouts (40 envs there; 50
# here so that 50 x 100 divides the 10000-step evaluation period). Both: n_block 1, n_embd 64, 1 head.
SPEC = register(
    AlgorithmSpec(
        name="mat",
        build=make_mat,
        settings=(
            _S("mat_n_block", 1, int, "encoder and decoder blocks [MAT]", positive_int),
            _S("mat_n_embd", 64, int, "embedding width [MAT]", positive_int),
            _S("mat_n_head", 1, int, "attention heads [MAT]", positive_int),
            _S("mat_rollout_length", 25, int, "env steps per env per rollout = iteration", positive_int),
            _S("mat_epochs", 10, int, "PPO epochs over each rollout [MAT]", positive_int),
            _S("mat_minibatches", 1, int, "minibatches per epoch [MAT MPE]", positive_int),
            _S("mat_clip", 0.05, float, "PPO ratio clip, also the value clip [MAT clip_param]", positive),
            _S("mat_entropy_coef", 0.01, float, "entropy weight (mean per action entry)", non_negative),
            _S("mat_value_loss_coef", 1.0, float, "weight of the value loss in MAT's one loss", non_negative),
            _S("mat_grad_clip", 10.0, float, "global-norm gradient clip [MAT max_grad_norm]", positive),
            _S("mat_gae_lambda", 0.95, float, "GAE lambda [MAT]", unit_closed),
            _S("mat_ratio", "agent", str, "agent: per-agent ratios (MAT eq. 5) | joint", one_of(*MAT_RATIOS)),
        ),
        traced=("actor_lr",),
        defaults={
            "mpe": dict(actor_lr=7e-4, n_envs=40, mat_rollout_length=25, mat_minibatches=1),
            "mujoco": dict(
                actor_lr=5e-5,
                n_envs=50,
                mat_rollout_length=100,
                mat_minibatches=40,
                mat_entropy_coef=0.001,
                mat_grad_clip=0.5,
            ),
        },  # fmt: skip
        rollout_length=lambda config: config.mat_rollout_length,
        validate=_check_mat,
        doc="Multi-Agent Transformer (Wen et al. 2022): autoregressive decoder over agents, MAT's PPO",
    )
)
