"""CPIG learns on dense Navigation on CPU: its evaluation return clearly beats a uniform random policy.

Measured on this project's 2-core CI-sized machine (2026-12-13, jax 0.10.2): random policy -22.4 over
64 episodes; CPIG after 24k env steps (16 envs, 8 updates per iteration, 64-wide networks) evaluates at
about -19.5 (mean of the last three evaluations, seed 0), i.e. ~2.9 better; the standard error of a
32-episode mean is about 0.7, so the test asks for 2.0.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from cpig_jax.config import Config, make_hparams, validate
from cpig_jax.trainer import make_trainer, seed_keys, stack_hparams

LEARN = dict(
    env="navigation", n_envs=16, updates_per_step=8, eval_every=1600, eval_episodes=32, buffer_size=100_000,
    batch_size=128, warmup_steps=3200, total_steps=24_000, actor_hidden=64, actor_layers=2,
    critic_hidden=(64, 64), code_dim=16, encoder_hidden=32, decoder_hidden=(64,), gamma=0.95,
    actor_lr=1e-3, critic_lr=1e-3,
)  # fmt: skip


def random_policy_return(env, episodes: int, seed: int = 123) -> float:
    """Mean team return of uniform random actions over `episodes` full episodes."""

    def episode(key):
        reset_key, key = jax.random.split(key)
        state, _ = env.reset(reset_key)

        def step(carry, k):
            state, ret = carry
            act_key, step_key = jax.random.split(k)
            state, ts = env.step(state, env.random_actions(act_key), step_key)
            return (state, ret + ts.reward), None

        (_, ret), _ = jax.lax.scan(step, (state, 0.0), jax.random.split(key, env.episode_length))
        return ret

    return float(jnp.mean(jax.jit(jax.vmap(episode))(jax.random.split(jax.random.key(seed), episodes))))


def train(config: Config, seed: int = 0) -> list[float]:
    env = envs.make(config.env, config.reward)
    trainer = make_trainer(config, env)
    state = trainer.init_batch(seed_keys([seed]), stack_hparams([make_hparams(config)]))
    evals = []
    for chunk in range(config.n_chunks):
        state, metrics = trainer.train_chunk_batch(state, chunk >= config.warmup_chunks)
        evals.append(float(metrics["eval_return"][0]))
    return evals


@pytest.mark.slow
def test_cpig_beats_random_on_dense_navigation():
    config = validate(Config(**LEARN))
    random_return = random_policy_return(envs.make("navigation"), episodes=64)
    evals = train(config)
    final = float(np.mean(evals[-3:]))
    assert np.all(np.isfinite(evals))
    assert final > random_return + 2.0, f"CPIG {final:.2f} vs random {random_return:.2f}; curve {evals}"
