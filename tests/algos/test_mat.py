"""MAT (cpig_jax/algos/mat.py): the causal attention by hand, the decoder's autoregressive dependence (agent m
sees earlier agents' actions only), teacher-forced parallel decoding against sequential decoding, the
Gaussian head and the PPO objective by hand, the config / trainer path, and a learning test on dense
Navigation like the other baselines' (tests/algos/test_learning_baselines.py)."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from cpig_jax.algos import mat
from cpig_jax.core.config import Config, ConfigError, make_hparams, paper_config, validate
from cpig_jax.core.trainer import make_trainer, seed_keys, stack_hparams
from experiments.bench import iteration_config
from tests import fast_compile
from tests.algos import test_learning_baselines as baselines
from tests.learning_utils import random_policy_return, train_evals
from tests.toy_env import ToyEnv

pytestmark = pytest.mark.compile_fast  # tests/conftest.py: most XLA optimisations off

N_AGENTS, ACT_DIM, OBS_DIM = 3, 2, 4
# Agent 0 has one actuator (a padded entry), agents 1 and 2 two, as the MuJoCo partitions pad.
ACTION_MASK = jnp.array([[1.0, 0.0], [1.0, 1.0], [1.0, 1.0]])


# ---------------------------------------------------------------- causal attention by hand


def test_causal_attention_hand_values():
    """With zero queries every allowed score is 0, so row i is the mean of the values of tokens 0..i."""
    value = jnp.array([[1.0], [2.0], [4.0]])
    zeros = jnp.zeros((3, 1))
    out = mat.attend(zeros, zeros, value, mat.causal_mask(3))
    np.testing.assert_allclose(out[:, 0], [1.0, 1.5, 7.0 / 3.0], rtol=1e-6)
    np.testing.assert_allclose(mat.attend(zeros, zeros, value, None)[:, 0], [7.0 / 3.0] * 3, rtol=1e-6)
    # Scores q.k / sqrt(1) = (0, ln 3) for row 1: weights 1/4, 3/4; token 2 stays hidden from row 1.
    query, key = jnp.array([[0.0], [1.0], [1.0]]), jnp.array([[0.0], [math.log(3.0)], [10.0]])
    out = mat.attend(query, key, value, mat.causal_mask(3))
    np.testing.assert_allclose(out[:2, 0], [1.0, 0.25 * 1.0 + 0.75 * 2.0], rtol=1e-6)
    np.testing.assert_array_equal(mat.causal_mask(3), np.tril(np.ones((3, 3), bool)))


# ---------------------------------------------------------------- the decoder is autoregressive


def inspectable_net():
    """A MAT with 2 blocks and 2 heads whose kernels are scaled by 100: MAT's 0.01-gain initialisation
    makes the decoder's means nearly constant; at gain ~1 a change of an input that agent m reads moves its
    mean by O(0.1) or more, so "changes" and "does not change" are told apart by many orders of magnitude."""
    net = mat.MultiAgentTransformer(ACT_DIM, n_block=2, n_embd=8, n_head=2)
    params = net.init(jax.random.key(0), jnp.zeros((N_AGENTS, OBS_DIM)), jnp.zeros((N_AGENTS, ACT_DIM)))
    scale = lambda path, x: x * 100.0 if path[-1].key == "kernel" else x  # noqa: E731
    return net, jax.tree_util.tree_map_with_path(scale, params)


def decoder_means(net, params, obs, actions):
    return net.apply(params, obs, actions)[1]  # teacher-forced: row m from actions of agents < m


def test_agent_m_reads_earlier_actions_only_and_all_observations():
    net, params = inspectable_net()
    obs = jax.random.normal(jax.random.key(1), (N_AGENTS, OBS_DIM))
    actions = jax.random.uniform(jax.random.key(2), (N_AGENTS, ACT_DIM), minval=-1.0, maxval=1.0)
    base = decoder_means(net, params, obs, actions)
    for j in range(N_AGENTS):  # perturb agent j's action
        moved = decoder_means(net, params, obs, actions.at[j].add(jnp.array([0.7, -0.9])))
        for m in range(N_AGENTS):
            shift = float(jnp.max(jnp.abs(moved[m] - base[m])))
            if j >= m:  # agent m's own and later agents' actions are hidden from it
                assert shift < 1e-6, (m, j, shift)
            else:
                assert shift > 1e-2, (m, j, shift)
    # The encoder attends over every agent: agent 0's mean depends on the last agent's observation (a
    # perturbation that is not constant across entries: the input LayerNorm removes a constant shift).
    moved = decoder_means(net, params, obs.at[N_AGENTS - 1].add(jnp.arange(OBS_DIM) * 0.5), actions)
    assert float(jnp.max(jnp.abs(moved[0] - base[0]))) > 1e-2


def test_parallel_teacher_forced_log_probs_equal_sequential_decoding():
    net, params = inspectable_net()
    obs = jax.random.normal(jax.random.key(3), (5, N_AGENTS, OBS_DIM))  # 5 independent joint observations
    noise = jax.random.normal(jax.random.key(4), (5, N_AGENTS, ACT_DIM))

    def sequential(o, z):
        _, rep = net.apply(params, o, method=mat.MultiAgentTransformer.encode)
        decode = lambda s, r: net.apply(params, s, r, method=mat.MultiAgentTransformer.decode)  # noqa: E731
        return mat.sequential_decode(decode, rep, z, ACTION_MASK)

    actions, seq_log_prob = jax.jit(jax.vmap(sequential))(obs, noise)
    _, par_log_prob, _, std = mat.evaluate_actions(net, params, obs, actions, ACTION_MASK)
    np.testing.assert_allclose(par_log_prob, seq_log_prob, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(actions[:, 0, 1], 0.0)  # the padded entry is masked out
    # The sampled actions are mean + std * noise of the sequential means, so the log-probs are the
    # standard-normal ones of the noise: a hand formula independent of the network.
    z2 = jnp.sum(ACTION_MASK * noise**2, -1)
    hand = -0.5 * z2 - jnp.sum(ACTION_MASK * (jnp.log(std) + 0.5 * math.log(2 * math.pi)), -1)
    np.testing.assert_allclose(seq_log_prob, hand, rtol=1e-5, atol=1e-5)
    # Deterministic decoding (zero noise) feeds the means forward and equals a teacher-forced pass on them.
    means, _ = jax.vmap(sequential)(obs, jnp.zeros_like(noise))
    np.testing.assert_allclose(decoder_means(net, params, obs, means) * ACTION_MASK, means, atol=1e-6)


# ---------------------------------------------------------------- Gaussian head and objective by hand


def test_gaussian_head_log_prob_and_entropy_hand_values():
    """At initialisation std = 0.5 sigmoid(1) = 0.5 / (1 + e^-1) = 0.365529 in every entry; the entropy
    per active entry is 1/2 + ln(2 pi)/2 + ln 0.365529 = 0.412530; the log-prob sums the active entries."""
    net = mat.MultiAgentTransformer(ACT_DIM, n_block=1, n_embd=8, n_head=1)
    obs = jnp.zeros((1, N_AGENTS, OBS_DIM))
    params = net.init(jax.random.key(0), obs, jnp.zeros((1, N_AGENTS, ACT_DIM)))
    actions = jnp.array([[[0.3, 0.0], [-0.2, 0.5], [1.0, -1.0]]])
    _, log_prob, entropy, std = mat.evaluate_actions(net, params, obs, actions, ACTION_MASK)
    np.testing.assert_allclose(std, [0.365529, 0.365529], rtol=1e-5)
    np.testing.assert_allclose(float(entropy), 0.412530, rtol=1e-5)
    means = np.asarray(net.apply(params, obs, actions)[1][0])
    s = 0.5 / (1.0 + math.exp(-1.0))
    entry = lambda a, m: -0.5 * ((a - m) / s) ** 2 - math.log(s) - 0.5 * math.log(2 * math.pi)  # noqa: E731
    hand = [
        entry(0.3, means[0, 0]),  # agent 0's second entry is padding
        entry(-0.2, means[1, 0]) + entry(0.5, means[1, 1]),
        entry(1.0, means[2, 0]) + entry(-1.0, means[2, 1]),
    ]
    np.testing.assert_allclose(log_prob[0], hand, rtol=1e-5)


def test_policy_objective_per_agent_and_joint_hand_values():
    """Ratios (1.1, 0.9), advantages (2, 0), clip 0.05. Per agent (MAT eq. 5): min(2.2, 1.05 * 2) = 2.1 and
    0, mean 1.05. Joint: ratio 1.1 * 0.9 = 0.99 inside the clip, advantage mean 1: 0.99."""
    log_prob = jnp.log(jnp.array([[1.1, 0.9]]))
    old, adv = jnp.zeros((1, 2)), jnp.array([[2.0, 0.0]])
    agent, ratios, _ = mat.mat_policy_objective(log_prob, old, adv, 0.05, "agent")
    np.testing.assert_allclose(float(agent), 1.05, rtol=1e-6)
    np.testing.assert_allclose(ratios, [[1.1, 0.9]], rtol=1e-6)
    joint, ratios, _ = mat.mat_policy_objective(log_prob, old, adv, 0.05, "joint")
    np.testing.assert_allclose(float(joint), 0.99, rtol=1e-6)
    np.testing.assert_allclose(ratios, [0.99], rtol=1e-6)
    # Gradients: the per-agent form stops at agent 0's clipped ratio; the joint form reaches both agents.
    g_agent = jax.grad(lambda lp: mat.mat_policy_objective(lp, old, adv, 0.05, "agent")[0])(log_prob)
    g_joint = jax.grad(lambda lp: mat.mat_policy_objective(lp, old, adv, 0.05, "joint")[0])(log_prob)
    np.testing.assert_allclose(g_agent, [[0.0, 0.0]], atol=1e-7)
    np.testing.assert_allclose(g_joint, [[0.99, 0.99]], rtol=1e-6)


# ---------------------------------------------------------------- config and trainer path

TINY = dict(
    algo="mat", n_envs=2, mat_rollout_length=5, eval_every=20, eval_episodes=2, total_steps=40,
    mat_epochs=2, mat_minibatches=2, history_len=2, mat_n_embd=8,
)  # fmt: skip


@functools.cache
def minibatch_programs():
    """MAT's nets on ToyEnv (entropy bonus off) and the jitted `init`, `minibatch_update` and
    `evaluate_actions`, built once for both signs: eager calls of the transformer dispatch op by op."""
    config = Config(**{**TINY, "mat_entropy_coef": 0.0})
    nets = mat.make_nets(config, ToyEnv())
    init = jax.jit(lambda key, hp: mat.init(nets, key, hp))
    step = jax.jit(lambda learner, b, hp: mat.minibatch_update(nets, learner, b, hp))
    evaluate = jax.jit(
        lambda params, obs, act: mat.evaluate_actions(nets.net, params, obs, act, nets.action_mask)
    )
    return config, nets, init, step, evaluate


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_mat_minibatch_step_moves_log_probs_along_the_advantage_and_values_toward_the_target(sign):
    """One `minibatch_update` alone (MAT's one loss, entropy bonus off): at ratio 1 the policy loss is
    -mean(advantage), the value loss is MAT's Huber by hand, the conditional log-probs of the taken joint
    actions rise for a positive advantage and fall for a negative one; 30 steps (at a 10x rate) move the
    per-agent values most of the way to their target."""
    config, nets, init, step, evaluate_actions = minibatch_programs()
    hp = make_hparams(config, actor_lr=1e-3)
    learner = init(jax.random.key(0), hp)
    n = 64
    k_obs, k_act = jax.random.split(jax.random.key(1))
    obs = jax.random.normal(k_obs, (n, nets.n_agents, nets.obs_dim))
    actions = 0.3 * jax.random.normal(k_act, (n, nets.n_agents, nets.act_dim)) * nets.action_mask
    evaluate = lambda learner: evaluate_actions(learner.params, obs, actions)
    values, old_log_prob, _, _ = evaluate(learner)
    mb = mat.Samples(
        obs=obs, actions=actions, old_log_prob=old_log_prob, advantage=jnp.full((n, nets.n_agents), sign),
        old_value=values, target=jnp.full((n, nets.n_agents), 2.0),
    )  # fmt: skip
    new, m = step(learner, mb, hp)
    np.testing.assert_allclose(float(m["policy_loss"]), -sign, rtol=1e-6)
    np.testing.assert_allclose(float(m["value_loss"]), float(jnp.mean(0.5 * (values - 2.0) ** 2)), rtol=1e-5)
    assert float(sign * jnp.mean(evaluate(new)[1] - old_log_prob)) > 0.0
    gap0 = float(jnp.mean(jnp.abs(values - 2.0)))
    fast = make_hparams(config, actor_lr=1e-2)  # one optimiser for the whole network: a faster rate here
    new = init(jax.random.key(0), fast)
    for _ in range(30):
        values_now, log_prob_now = evaluate(new)[:2]
        new, m = step(new, mb.replace(old_value=values_now, old_log_prob=log_prob_now), fast)
    assert float(jnp.mean(jnp.abs(evaluate(new)[0] - 2.0))) < 0.5 * gap0


def test_config_counts_defaults_and_validation():
    config = validate(Config(**TINY))
    assert config.on_policy and config.rollout_length == 5 and config.iters_per_chunk == 2
    with pytest.raises(ConfigError, match="must be a multiple of n_envs x rollout length = 10"):
        validate(Config(**{**TINY, "eval_every": 14}))
    with pytest.raises(ConfigError, match="mat_minibatches=3: must divide"):
        validate(Config(**{**TINY, "mat_minibatches": 3}))
    with pytest.raises(ConfigError, match="mat_n_head=3: must divide mat_n_embd=8"):
        validate(Config(**{**TINY, "mat_n_head": 3}))
    with pytest.raises(ConfigError, match="mat_ratio='team': allowed: agent, joint"):
        validate(Config(**{**TINY, "mat_ratio": "team"}))
    mpe, mujoco = paper_config("navigation", algo="mat"), paper_config("halfcheetah_2x3", algo="mat")
    assert (mpe.actor_lr, mpe.n_envs, mpe.mat_rollout_length, mpe.mat_clip) == (7e-4, 40, 25, 0.05)
    assert (mujoco.actor_lr, mujoco.mat_rollout_length, mujoco.mat_minibatches) == (5e-5, 100, 40)
    assert (mujoco.mat_entropy_coef, mujoco.mat_grad_clip, mujoco.n_envs) == (0.001, 0.5, 50)
    assert mujoco.eval_every % mujoco.steps_per_iteration == 0
    # `bench.py time`'s per-iteration rows take on-policy algorithms with their own envs and whole rollouts.
    bench = iteration_config("halfcheetah_2x3", "mat", "default", None, 200, False)
    assert (bench.n_envs, bench.mat_rollout_length, bench.eval_every) == (50, 100, 10_000)
    assert iteration_config("navigation", "mat", "default", None, 5, True).iters_per_chunk == 1


def test_trainer_chunk_updates_mat_and_acts_inside_the_box():
    config = Config(**TINY)
    env = ToyEnv(episode_length=5)
    trainer = make_trainer(config, env)
    state = trainer.init_batch(seed_keys([0]), stack_hparams([make_hparams(config)]))
    assert state.buffer is None
    before = jax.tree.map(np.asarray, state.learner.params)
    state, metrics = trainer.train_chunk_batch(state, True)
    np.testing.assert_array_equal(state.env_steps, [20])
    changed = jax.tree.map(lambda a, b: bool(np.any(np.asarray(a) != b)), state.learner.params, before)
    assert all(jax.tree.leaves(changed))
    for key in mat.METRICS:
        assert np.isfinite(metrics[key]).all(), key
    algo = mat.make_mat(config, env)
    learner = jax.tree.map(lambda x: x[0], state.learner)
    history = jnp.full((env.n_agents, config.history_len, env.obs_dim), 50.0)
    greedy = algo.act(learner, history, jnp.zeros(3), jax.random.key(0), None, False)
    assert greedy.shape == (2, 2) and float(jnp.max(jnp.abs(greedy))) <= 1.0
    assert float(greedy[0, 1]) == 0.0  # ToyEnv's agent 0 has one actuator


# ---------------------------------------------------------------- learning on dense Navigation

# MAT's MPE settings (lr 7e-4, 1 minibatch, clip 0.05, n_block 1, 1 head, 25-step rollouts) with n_embd 32
# instead of 64 and 5 PPO epochs instead of 10 (the PPO update dominates the CPU time: each halves it), 16
# envs and 200k steps (500 rollouts x 5 epochs). Measured (CPU, 2-core machine, seeds 0 / 1 / 2 against
# random -24.41): with 10 epochs -20.50 / -19.78 / -20.29 (2026-12-22, 43-47 s each); 2026-12-25, the suite's
# XLA flags, the three seeds vmapped: 10 epochs -20.19 / -20.04 / -21.25 in 106 s, 5 epochs (the test's)
# -19.69 / -19.51 / -21.13 in 64 s (margins 4.7 / 4.9 / 3.3); 160k steps at 10 epochs -20.90 / -21.14 /
# -20.45 in 96 s. 32 envs x 400k steps (MAPPO's learning-test loop) gave -20.00 for seed 0 in three times
# the time.
LEARN = dict(
    env="navigation", algo="mat", n_envs=16, mat_rollout_length=25, eval_every=10_000, eval_episodes=64,
    total_steps=200_000, mat_n_embd=32, mat_epochs=5,
)  # fmt: skip


@pytest.mark.slow
def test_mat_learns_dense_navigation():
    with fast_compile.suite_level():  # a learning run: its time is running, not compiling
        random_return = random_policy_return(envs.make("navigation"), episodes=256)
        evals = train_evals(validate(Config(**LEARN)), 0, actor_lr=7e-4)
    final = float(np.mean(evals[-baselines.LAST :]))
    print(f"mat: final {final:.2f} vs random {random_return:.2f}; curve {np.round(evals, 2).tolist()}")
    assert np.all(np.isfinite(evals))
    assert final > random_return + baselines.MARGIN, f"mat {final:.2f} vs random {random_return:.2f}"
