"""CPIG's mechanisms measured at the learner level: they must change what the agents do.

- self-reference moves the executed one-step actions toward the reference actions (CPIG vs w/o-SR),
- B+ is empty on a sparse task before any reward and takes rewarded transitions once they exist,
- evaluation with action selection executes the candidate the critic prefers,
- w/o-IG feeds no random mask bit,
- the n-step critic target (`Config.n_step`) sees a reward n - 1 steps ahead that the 1-step one misses.
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from cpig_jax.algos.cpig.learner import make_cpig
from cpig_jax.algos.cpig.policies import select_candidate
from cpig_jax.core.buffer import make_replay_buffer
from cpig_jax.core.config import Config, make_hparams
from cpig_jax.core.types import Transition
from tests.toy_env import ToyEnv, ToyState

pytestmark = pytest.mark.compile_fast  # tests/conftest.py: most XLA optimisations off

TINY = dict(
    n_envs=4,
    eval_every=100,
    eval_episodes=2,
    buffer_size=2000,
    batch_size=64,
    warmup_steps=100,
    total_steps=200,
    actor_hidden=32,
    actor_layers=2,
    critic_hidden=(32, 32),
    code_dim=4,
    encoder_hidden=8,
    decoder_hidden=(8,),
    history_len=2,
)


def warmup_batch(env_name: str, reward: str, seed: int = 0, steps: int = 25):
    """Config, env, buffer state and one replay batch after `steps` random vector steps of TINY.n_envs envs
    (the trainer's warm-up, without compiling its evaluation or learner)."""
    config = Config(env=env_name, reward=reward, **TINY)
    env = envs.make(env_name, reward)
    buffer = make_replay_buffer(env, config.buffer_size, config.n_envs, config.history_len)
    gamma = jnp.float32(config.gamma)

    @jax.jit
    def fill(key):
        reset_key, key = jax.random.split(key)
        env_state, ts = jax.vmap(env.reset)(jax.random.split(reset_key, config.n_envs))

        def step(carry, k):
            buf, env_state, ts = carry
            act_key, step_key = jax.random.split(k)
            actions = jax.vmap(env.random_actions)(jax.random.split(act_key, config.n_envs))
            t = env_state.step
            env_state, next_ts = jax.vmap(env.step)(
                env_state, actions, jax.random.split(step_key, config.n_envs)
            )
            buf = buffer.add(buf, Transition(ts.global_state, ts.obs, t, actions, next_ts), gamma)
            return (buf, env_state, next_ts), None

        (buf, _, _), _ = jax.lax.scan(step, (buffer.init(), env_state, ts), jax.random.split(key, steps))
        return buf, buffer.sample(buf, jax.random.key(3), config.batch_size, gamma)

    buf, batch = fill(jax.random.key(seed))
    return config, env, buf, batch


@functools.cache
def trained(env_name: str, reward: str, use_reference: bool, n_updates: int = 300):
    """(config, env, hp, initial learner, jitted run(learner, batch) -> (learner, reference fraction per
    update)); built once per variant and shared by the tests."""
    config, env, _, _ = warmup_batch(env_name, reward, steps=1)
    algo = make_cpig(config, env, use_reference=use_reference)
    hp = make_hparams(config)

    @jax.jit
    def run(learner, batch):
        def body(lr, key):
            lr, metrics = algo.update(lr, batch, key, hp)
            return lr, metrics["reference_fraction"]

        return jax.lax.scan(body, learner, jax.random.split(jax.random.key(2), n_updates))

    return config, env, hp, algo.init(jax.random.key(1), hp), run


def one_step_actions(config, env, learner, batch, hp, **variant):
    """The actions evaluation executes with a single sample (K = 1): one step of f at T, mask on."""
    algo = make_cpig(config.replace(eval_candidates=1), env, **variant)
    keys = jax.random.split(jax.random.key(9), batch.reward.shape[0])
    act = lambda h, s, k: algo.act(learner, h, s, k, hp, False)
    return jax.jit(jax.vmap(act))(batch.obs_history, batch.global_state, keys)


@pytest.mark.slow
def test_self_reference_moves_executed_actions_toward_reference_actions():
    """Same start, same batch, same 300 updates: half the batch is in B+ (R = 100 above its Q and above the
    batch mean) with reference action 0.3 in every dimension; the other half (R = -100) is not. CPIG's
    one-step actions on the B+ states end closer to 0.3 than w/o-SR's. Measured on CPU (2026-12-15, dense
    Navigation, defaults alpha = 1, reconstruction form): mean distance 1.95 (CPIG) vs 2.38 (w/o-SR), ratio
    0.82; with the old alpha = 0.05 it was 2.27 vs 2.38, and with the consistency form the pull does not
    reach T (tests/algos/cpig/test_consistency.py)."""
    config, env, _, batch = warmup_batch("navigation", "dense")
    good = jnp.arange(batch.reward.shape[0]) % 2 == 0
    batch = batch.replace(
        returns_to_go=jnp.where(good, 100.0, -100.0),
        actions=jnp.where(good[:, None, None], 0.3, batch.actions),
    )
    distances, fractions = {}, {}
    for name, use_reference in (("cpig", True), ("wo_sr", False)):
        config, env, hp, learner, run = trained("navigation", "dense", use_reference)
        learner, fraction = run(learner, batch)
        actions = one_step_actions(config, env, learner, batch, hp, use_reference=use_reference)
        error = jnp.linalg.norm(actions - batch.actions, axis=-1).mean(-1)  # [B], mean over agents
        distances[name] = float(jnp.mean(error[good]))
        fractions[name] = float(fraction[-1])
    assert fractions == {"cpig": 0.5, "wo_sr": 0.0}
    assert distances["cpig"] < 0.9 * distances["wo_sr"], distances


def test_reference_set_empty_before_any_reward_and_filled_after_one():
    """Sparse Reference: after 100 random steps no reward has been seen, every empirical return is 0, and
    B+ stays empty (the paper's R >= Q let about half of each batch in: R = 0, or the bootstrapped tail
    value, against critic noise around 0; tests/algos/cpig/test_losses.py has that rule's numbers). Then a
    rewarded episode's transitions (R = 1 on a quarter of the batch) enter, and only they."""
    _, _, buf, batch = warmup_batch("reference", "sparse")
    assert float(jnp.max(jnp.abs(buf.reward))) == 0.0  # the premise: no reward yet
    _, _, _, learner, run = trained("reference", "sparse", True)
    _, fraction = run(learner, batch)
    np.testing.assert_array_equal(fraction, 0.0)
    rewarded = jnp.arange(batch.reward.shape[0]) % 4 == 0
    _, fraction = run(learner, batch.replace(returns_to_go=jnp.where(rewarded, 1.0, batch.returns_to_go)))
    np.testing.assert_allclose(fraction[:10], 0.25)  # the rewarded quarter enters, and only it


class HandCritic(NamedTuple):
    """Twin critics with no parameters: Q_1 = -|u - target|^2 over the joint action, Q_2 = Q_1 + 1 (the
    clipped double-Q min is Q_1)."""

    target: jax.Array

    def init(self, key, state, joint_action):
        return {}

    def apply(self, params, state, joint_action):
        q = -jnp.sum((joint_action - self.target) ** 2, axis=(-2, -1))
        return jnp.stack([q, q + 1.0])

    def apply_first(self, params, state, joint_action):
        return self.apply(params, state, joint_action)[0]


def test_evaluation_executes_the_candidate_the_critic_prefers():
    """Toy-sized navigation, w/o-IG (psi empty) so the candidates can be rebuilt here from the same keys:
    the executed joint action is the argmax of the hand-made critic over the k joint candidates."""
    k = 64
    config = Config(env="navigation", **TINY).replace(eval_candidates=k)
    env = envs.make("navigation")
    target = jnp.full((env.n_agents, env.act_dim), 0.5) * jnp.asarray(env.action_mask)
    algo = make_cpig(config, env, use_intention=False, critic=HandCritic(target))
    hp = make_hparams(config)
    learner = algo.init(jax.random.key(0), hp)
    history = jax.random.normal(jax.random.key(1), (env.n_agents, config.history_len, env.obs_dim))
    state = jnp.zeros((env.state_dim,))
    key = jax.random.key(5)
    chosen = algo.act(learner, history, state, key, hp, False)
    # Rebuild the candidates with act's key splits (act -> sample key -> candidate keys per agent).
    from cpig_jax.algos.cpig.policies import make_policy

    policy = make_policy(config, env.act_dim)
    _, sample_key, _ = jax.random.split(key, 3)
    cand_key, _ = jax.random.split(sample_key)
    obs = jnp.broadcast_to(history[:, -1][:, None], (env.n_agents, k, env.obs_dim))
    cand = jax.vmap(policy.sample)(
        learner.actor.tree, obs, jnp.zeros((env.n_agents, k, 0)), jnp.ones((env.n_agents, k)),
        jax.random.split(cand_key, env.n_agents),
    )  # fmt: skip
    joint = jnp.swapaxes(cand * jnp.asarray(env.action_mask)[:, None], 0, 1)
    q = HandCritic(target).apply({}, state, joint)[0]
    np.testing.assert_allclose(chosen, joint[jnp.argmax(q)], atol=1e-6)
    single = make_cpig(config.replace(eval_candidates=1), env, use_intention=False, critic=HandCritic(target))
    q_single = HandCritic(target).apply({}, state, single.act(learner, history, state, key, hp, False))[0]
    assert float(jnp.max(q)) > float(q_single)  # choosing among 64 beats one sample


def test_select_candidate_argmax_and_softmax():
    candidates = jnp.array([[0.0], [1.0], [2.0]])
    q = jnp.array([0.0, 3.0, 1.0])
    np.testing.assert_array_equal(select_candidate(candidates, q, jax.random.key(0), "argmax"), [1.0])
    draws = jax.vmap(
        lambda k: select_candidate(candidates, jnp.log(jnp.array([1.0, 3.0, 0.0])), k, "softmax")
    )(jax.random.split(jax.random.key(1), 4000))
    counts = np.bincount(np.asarray(draws[:, 0]).astype(int), minlength=3) / 4000
    np.testing.assert_allclose(counts, [0.25, 0.75, 0.0], atol=0.03)  # CPQL's softmax over Q
    with pytest.raises(ValueError, match="allowed: argmax, softmax"):
        select_candidate(candidates, q, jax.random.key(0), "best")


def test_without_intentions_the_policy_sees_no_random_mask_bit():
    """w/o-IG has no intention learner, so there is nothing to mask: exploring actions do not depend on
    mask_keep_prob (the old code fed the policy a random mask flag)."""
    config = Config(env="navigation", **TINY)
    env = envs.make("navigation")
    algo = make_cpig(config, env, use_intention=False)
    learner = algo.init(jax.random.key(0), make_hparams(config))
    history = jax.random.normal(jax.random.key(1), (env.n_agents, config.history_len, env.obs_dim))
    state = jnp.zeros((env.state_dim,))
    acts = [
        algo.act(learner, history, state, jax.random.key(4), make_hparams(config, mask_keep_prob=p), True)
        for p in (0.0, 1.0)
    ]
    np.testing.assert_array_equal(acts[0], acts[1])
    with_intention = make_cpig(config, env)
    learner = with_intention.init(jax.random.key(0), make_hparams(config))
    acts = [
        with_intention.act(
            learner, history, state, jax.random.key(4), make_hparams(config, mask_keep_prob=p), True
        )
        for p in (0.0, 1.0)
    ]
    assert not np.allclose(acts[0], acts[1])  # CPIG itself does mask its guidance at random


class SparseToy(ToyEnv):
    """ToyEnv (x counts up by 1 a step, 4-step episodes) with one reward, 1 at episode step 2, and no
    termination: every episode ends by its time limit."""

    def step_state(self, state, actions):
        reward = (state.step == 2).astype(jnp.float32)
        return ToyState(state.x + 1.0, state.step + 1), reward, jnp.zeros((), bool)


class StateCritic(NamedTuple):
    """Twin critics with no parameters: Q_i(s, u) = w_i s[0] (the joint action ignored)."""

    w: tuple[float, float]

    def init(self, key, state, joint_action):
        return {}

    def apply(self, params, state, joint_action):
        lead = jnp.broadcast_shapes(state.shape[:-1], joint_action.shape[:-2])
        x0 = jnp.broadcast_to(state[..., 0], lead)
        return jnp.stack([self.w[0] * x0, self.w[1] * x0])

    def apply_first(self, params, state, joint_action):
        return self.apply(params, state, joint_action)[0]


def sparse_toy_batches(n_step: int):
    """One env of SparseToy, 12 random steps (three episodes), a 512-sample batch with `n_step` windows."""
    env = SparseToy()
    buffer = make_replay_buffer(env, 64, 1, 2, n_step)

    @jax.jit
    def fill(key):
        reset_key, loop_key, sample_key = jax.random.split(key, 3)
        env_state, ts = jax.vmap(env.reset)(jax.random.split(reset_key, 1))

        def body(carry, k):
            buf, env_state, ts = carry
            actions = jax.vmap(env.random_actions)(jax.random.split(k, 1))
            new_state, new_ts = jax.vmap(env.step)(env_state, actions, jax.random.split(k, 1))
            buf = buffer.add(buf, Transition(ts.global_state, ts.obs, env_state.step, actions, new_ts), 0.99)
            return (buf, new_state, new_ts), None

        (buf, _, _), _ = jax.lax.scan(body, (buffer.init(), env_state, ts), jax.random.split(loop_key, 12))
        return buffer.sample(buf, sample_key, 512, 0.99)

    return env, fill(jax.random.key(0))


@pytest.mark.parametrize("w", [(0.0, 0.0), (1.0, 2.0)])
def test_nstep_critic_target_sees_a_reward_the_one_step_target_does_not(w):
    """CPIG's critic loss on SparseToy, with critics Q_i = w_i s[0] (min = w_1 s[0], x >= 0): the 3-step
    target of a step at episode index tau is y = sum_{k<m} gamma^k r_{t+k} + gamma^m w_1 x0(s_{t+m}),
    m = min(3, 4 - tau) (the window stops at the time limit, which bootstraps), x0(s_{t+m}) = x0(s_t) + m;
    the one reward (at index 2) gives R = gamma^(2 - tau) for tau <= 2, 0 at tau = 3. The 1-step target
    r_t + gamma w_1 (x0 + 1) sees it only at tau = 2. With w = 0 (no bootstrap): y = gamma^2 at tau = 0.
    The loss is sum_i mean((w_i x0(s_t) - y)^2), by hand from the batch's states and episode indices."""
    gamma = 0.99
    losses = {}
    for n_step in (1, 3):
        env, batch = sparse_toy_batches(n_step)
        config = Config(**TINY).replace(batch_size=512)
        algo = make_cpig(config, env, critic=StateCritic(w))
        hp = make_hparams(config)
        _, metrics = jax.jit(algo.update)(algo.init(jax.random.key(0), hp), batch, jax.random.key(1), hp)
        tau = np.asarray(batch.t_in_episode)
        assert set(tau.tolist()) == {0, 1, 2, 3}
        x0 = np.asarray(batch.global_state)[:, 0].astype(np.float64)
        m = np.minimum(n_step, 4 - tau)
        reward_ahead = (2 - tau >= 0) & (2 - tau < m)  # the reward at index 2 lies in the window
        ret = np.where(reward_ahead, gamma ** (2 - tau), 0.0)
        y = ret + gamma**m * w[0] * (x0 + m)
        hand = sum(np.mean((wi * x0 - y) ** 2) for wi in w)
        np.testing.assert_allclose(float(metrics["critic_loss"]), hand, rtol=1e-5)
        np.testing.assert_allclose(np.asarray(batch.nstep_reward), ret, rtol=1e-6)  # the premise
        losses[n_step] = float(metrics["critic_loss"])
        if w == (0.0, 0.0):  # y = R: at tau = 0 the 3-step target is gamma^2, the 1-step one 0
            assert np.all(ret[tau == 0] == (gamma**2 if n_step == 3 else 0.0))
    assert not np.isclose(losses[1], losses[3])
