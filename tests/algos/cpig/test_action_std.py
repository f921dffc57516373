"""The behaviour-policy stochasticity metrics (`stochasticity.action_std`): hand values of the helper, what
CPIG, its variants and HASAC log once per training chunk (`Algorithm.behaviour_metrics`), and that the columns
reach a training chunk's metrics."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpig_jax.algos.cpig.learner import VARIANTS, make_cpig
from cpig_jax.algos.harl import hasac
from cpig_jax.core.buffer import make_replay_buffer
from cpig_jax.core.config import Config, make_hparams
from cpig_jax.core.trainer import make_trainer, seed_keys, stack_hparams
from cpig_jax.core.types import Transition
from cpig_jax.rl.stochasticity import STD_DRAWS, STD_METRICS, STD_STATES, action_std
from tests.toy_env import ToyEnv

pytestmark = pytest.mark.compile_fast  # tests/conftest.py: most XLA optimisations off

NETS = dict(
    actor_hidden=16, actor_layers=2, critic_hidden=(16, 16), code_dim=4, encoder_hidden=8,
    decoder_hidden=(8,), history_len=2, n_boundaries=10, eval_candidates=2, diffusion_steps=3,
    harl_hidden=(16, 16),
)  # fmt: skip


def c4(n: int) -> float:
    """E[sample std (ddof 1)] / sigma of n Gaussian draws:
    sqrt(2 / (n - 1)) Gamma(n / 2) / Gamma((n - 1) / 2)"""
    return math.sqrt(2.0 / (n - 1)) * math.exp(math.lgamma(n / 2) - math.lgamma((n - 1) / 2))


# ----- the helper, on hand-made policy functions -----


def test_a_policy_that_ignores_z_has_exactly_zero_std():
    mean = jnp.linspace(-0.9, 0.9, 15).reshape(5, 3)  # values whose running sums round in float32
    assert float(action_std(lambda key: mean, jax.random.key(0), 8)) == 0.0


def test_linear_in_z_matches_the_sample_std_by_hand():
    c, k, key = 0.7, 8, jax.random.key(3)
    fn = lambda kk: c * jax.random.normal(kk, (4, 3))
    z = np.stack([np.asarray(jax.random.normal(kk, (4, 3))) for kk in jax.random.split(key, k)])
    expected = np.mean(np.std(c * z, axis=0, ddof=1))
    np.testing.assert_allclose(float(action_std(fn, key, k)), expected, rtol=1e-5)
    # two draws: the std of (a, b) with ddof 1 is |a - b| / sqrt(2), entry by entry
    z2 = np.stack([np.asarray(jax.random.normal(kk, (4, 3))) for kk in jax.random.split(key, 2)])
    by_hand = np.mean(np.abs(c * z2[0] - c * z2[1]) / math.sqrt(2.0))
    np.testing.assert_allclose(float(action_std(fn, key, 2)), by_hand, rtol=1e-5)


def test_masked_action_dims_do_not_count():
    # entries: column 0 has std 0 (ignores z), column 1 is c z, column 2 is padding (masked out)
    c, key = 2.0, jax.random.key(5)
    fn = lambda kk: jnp.stack(
        [jnp.zeros(6), c * jax.random.normal(kk, (6,)), 5.0 * jax.random.normal(kk, (6,))], -1
    )
    mask = jnp.array([1.0, 1.0, 0.0])
    z = np.stack([np.asarray(jax.random.normal(kk, (6,))) for kk in jax.random.split(key, 8)])
    expected = np.mean(np.std(c * z, axis=0, ddof=1)) / 2.0  # half the counted entries have std 0
    np.testing.assert_allclose(float(action_std(fn, key, 8, mask)), expected, rtol=1e-5)


def test_exploration_noise_on_a_z_ignoring_policy_reads_sigma():
    sigma, mu = 0.1, jnp.linspace(-0.5, 0.5, 12)  # the clip at +-1 is >= 5 sigma away
    fn = lambda kk: jnp.clip(mu + sigma * jax.random.normal(kk, mu.shape), -1.0, 1.0)
    np.testing.assert_allclose(float(action_std(fn, jax.random.key(1), 4000)), sigma, rtol=0.02)
    # with the logged K = 8 draws the mean sample std is c4(8) sigma = 0.965 sigma (hand: Gamma values)
    assert abs(c4(8) - 0.9650) < 1e-4
    many = jnp.mean(jax.vmap(lambda kk: action_std(fn, kk, 8))(jax.random.split(jax.random.key(2), 500)))
    np.testing.assert_allclose(float(many), c4(8) * sigma, rtol=0.01)


def test_fewer_than_two_draws_are_refused():
    with pytest.raises(ValueError, match="k=1"):
        action_std(lambda kk: jnp.zeros(3), jax.random.key(0), 1)


# ----- what the learners log -----


def toy_batch(batch_size=64):
    """A replay batch of ToyEnv (random actions), states scaled to O(1) so tanh outputs are not saturated."""
    env = ToyEnv()
    buffer = make_replay_buffer(env, 200, 2, 2, 1)

    @jax.jit
    def fill(key):
        reset_key, loop_key, sample_key = jax.random.split(key, 3)
        env_state, ts = jax.vmap(env.reset)(jax.random.split(reset_key, 2))

        def body(carry, k):
            buf, env_state, ts = carry
            act_key, step_key = jax.random.split(k)
            actions = jax.vmap(env.random_actions)(jax.random.split(act_key, 2)) * 0.4  # no termination
            new_state, new_ts = jax.vmap(env.step)(env_state, actions, jax.random.split(step_key, 2))
            buf = buffer.add(buf, Transition(ts.global_state, ts.obs, env_state.step, actions, new_ts), 0.99)
            return (buf, new_state, new_ts), None

        (buf, _, _), _ = jax.lax.scan(body, (buffer.init(), env_state, ts), jax.random.split(loop_key, 16))
        return buffer.sample(buf, sample_key, batch_size, 0.99)

    batch = fill(jax.random.key(0))
    scale = lambda x: x / 100.0
    return env, batch.replace(
        obs_history=scale(batch.obs_history), global_state=scale(batch.global_state),
        next_obs_history=scale(batch.next_obs_history), next_global_state=scale(batch.next_global_state),
        nstep_obs_history=scale(batch.nstep_obs_history), nstep_global_state=scale(batch.nstep_global_state),
        tail_obs_history=scale(batch.tail_obs_history), tail_global_state=scale(batch.tail_global_state),
    )  # fmt: skip


def updates_metrics(algo, hp, batch, n=20):
    """The behaviour metrics after n updates from a fresh learner on one batch, averaged over n draws of the
    hook (the trainer calls it once per chunk)."""

    @jax.jit
    def run(key):
        learner = algo.init(jax.random.key(0), hp)
        update_key, metric_key = jax.random.split(key)
        step = lambda lr, k: (algo.update(lr, batch, k, hp)[0], None)
        learner, _ = jax.lax.scan(step, learner, jax.random.split(update_key, n))
        measure = lambda k: algo.behaviour_metrics(learner, batch, k, hp)
        return jax.tree.map(jnp.mean, jax.vmap(measure)(jax.random.split(metric_key, n)))

    return run(jax.random.key(1))


@pytest.mark.parametrize("name", ["cpig", "cpig_wo_cp", "cpig_wo_ig", "cpig_dm"])
def test_cpig_variants_log_both_stds(name):
    env, batch = toy_batch()
    sigma = 0.1
    # w/o-CP with the mask always on (mask_keep_prob 1): its only other random input, a fresh mask bit,
    # would move the deterministic action too (as it does while collecting)
    keep = dict(mask_keep_prob=1.0) if name == "cpig_wo_cp" else {}
    config = Config(algo=name, exploration_noise=sigma, **keep, **NETS)
    kwargs, _ = VARIANTS[name]
    algo = make_cpig(config, env, name=name, **kwargs)
    hp = make_hparams(config)
    m = updates_metrics(algo, hp, batch)
    assert set(STD_METRICS) <= set(algo.metric_names) and set(STD_METRICS) <= set(m)
    z, total = float(m["action_std_z"]), float(m["action_std_total"])
    if name == "cpig_wo_cp":  # deterministic MLP: z changes nothing; the total is the Gaussian noise alone
        assert z == 0.0
        # total: 20 draws x STD_STATES = 8 states x 3 real action dims, K = 8 draws: the mean sample std is
        # c4(8) sigma, +- 0.012 sigma (1 sd: sqrt(1 - c4^2) sigma / sqrt(480))
        assert STD_STATES * 20 * 3 == 480
        np.testing.assert_allclose(total, c4(STD_DRAWS) * sigma, rtol=0.06)
    else:  # the noise moves a generative policy's samples (at init: consistency ~0.05 here, DDPM ~0.8)
        assert 1e-3 < z < 1.2 and 0.05 < total < 1.2


def test_hasac_logs_the_sampled_action_std_as_both_columns():
    env, batch = toy_batch()
    config = Config(algo="hasac", **NETS)
    algo, hp = hasac.make_hasac(config, env), make_hparams(config)
    m = updates_metrics(algo, hp, batch)
    assert set(STD_METRICS) <= set(algo.metric_names)
    assert float(m["action_std_z"]) == float(m["action_std_total"])
    # log-std ~ 0 at init: tanh(mean + z), z ~ N(0, 1), has std ~0.6 near mean 0
    assert 0.3 < float(m["action_std_z"]) < 0.8


def test_the_columns_reach_a_training_chunks_metrics():
    config = Config(
        n_envs=2, updates_per_step=1, eval_every=20, eval_episodes=2, buffer_size=200, batch_size=16,
        warmup_steps=20, total_steps=40, **NETS,
    )  # fmt: skip
    trainer = make_trainer(config, ToyEnv(episode_length=5))
    state = trainer.init_batch(seed_keys([0]), stack_hparams([make_hparams(config)]))
    state, warm = trainer.train_chunk_batch(state, False)
    _, learnt = trainer.train_chunk_batch(state, True)
    for column in STD_METRICS:
        assert float(warm[column][0]) == 0.0  # warm-up chunks log zeros for the learner's metrics
        assert 0.0 < float(learnt[column][0]) < 1.5
