"""Shared pieces of the learning tests: a random policy's return and a short training run."""

import jax
import jax.numpy as jnp
import numpy as np

import envs
from cpig_jax.core.config import Config, HParams, make_hparams
from cpig_jax.core.trainer import make_trainer, seed_keys, stack_hparams


def random_policy_return(env, episodes: int = 256, seed: int = 123) -> float:
    """Mean team return of uniform random actions over full episodes (reset, episode_length steps)."""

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


def train_points(config: Config, seeds: list[int], hparams: list[HParams], on_chunk=None) -> np.ndarray:
    """Evaluation returns [chunks, points] after every chunk (warm-up chunks included) of the points (one
    seed and one HParams each) trained side by side, vmapped; on_chunk(chunk, metrics) sees each chunk."""
    trainer = make_trainer(config, envs.make(config.env, config.reward, **config.env_kwargs))
    state = trainer.init_batch(seed_keys(seeds), stack_hparams(hparams))
    evals = []
    for chunk in range(config.n_chunks):
        state, metrics = trainer.train_chunk_batch(state, chunk >= config.warmup_chunks)
        evals.append(np.asarray(metrics["eval_return"]))
        if on_chunk is not None:
            on_chunk(chunk, metrics)
    return np.array(evals)


def train_evals(config: Config, seed: int = 0, **hparams: float) -> list[float]:
    """Evaluation returns after every chunk (warm-up chunks included) of one seed."""
    return [float(x) for x in train_points(config, [seed], [make_hparams(config, **hparams)])[:, 0]]
