"""CPIG learns on dense Navigation on CPU: its evaluation return clearly beats a uniform random policy.

Measured on this project's 2-core CI-sized machine (2026-12-13, jax 0.10.2): random policy -24.4 over
256 episodes (-22.4 over another 64: the per-episode spread is large); CPIG after 24k env steps (16 envs,
8 updates per iteration, 64-wide networks) evaluates at about -19.5 (mean of the last three evaluations,
seed 0), i.e. ~5 better; a 32-episode evaluation mean has a standard error of about 0.7, so the test asks
for 2.0.
"""

import numpy as np
import pytest

import envs
from cpig_jax.core.config import Config, validate
from tests.learning_utils import random_policy_return, train_evals

LEARN = dict(
    env="navigation", n_envs=16, updates_per_step=8, eval_every=1600, eval_episodes=32, buffer_size=100_000,
    batch_size=128, warmup_steps=3200, total_steps=24_000, actor_hidden=64, actor_layers=2,
    critic_hidden=(64, 64), code_dim=16, encoder_hidden=32, decoder_hidden=(64,), gamma=0.95,
    actor_lr=1e-3, critic_lr=1e-3,
)  # fmt: skip


@pytest.mark.slow
def test_cpig_beats_random_on_dense_navigation():
    config = validate(Config(**LEARN))
    random_return = random_policy_return(envs.make("navigation"), episodes=256)
    evals = train_evals(config)
    final = float(np.mean(evals[-3:]))
    assert np.all(np.isfinite(evals))
    assert final > random_return + 2.0, f"CPIG {final:.2f} vs random {random_return:.2f}; curve {evals}"
