"""CPIG learns on dense Navigation on CPU: its evaluation return clearly beats a uniform random policy.

The protocol of tests/algos/test_learning_baselines.py (16 envs, 17,600 env steps after a 1,600-step random
warm-up, 64-wide networks, batch 128, 64 evaluation episodes every 1,600 steps), with 3 updates per
iteration (3,000 updates). Measured on this project's 2-core machine (jax 0.10.2, seeds 0 and 1 vmapped side
by side): random policy -24.41 over 256 episodes; CPIG's mean of the last three evaluations -21.32 and
-21.34 (2026-12-25, the suite's XLA flags), i.e. 3.1 better, in 78 s; with 4 updates per iteration -20.71
and -20.77 in 103 s (2026-12-22: -20.61 and -20.93; 3 updates then -21.47 and -21.34). A 64-episode
evaluation mean has a standard error of about 0.5, so the test asks for 2.0. (Before: 24,000 steps with 8
updates per iteration and 32 episodes, about -19.5 for seed 0, at twice the time.)
"""

import numpy as np
import pytest

import envs
from cpig_jax.core.config import Config, validate
from tests.algos import test_learning_baselines as baselines
from tests.learning_utils import random_policy_return, train_evals

# the baselines' off-policy protocol and CPIG networks, with CPIG's own batch and update count
LEARN = dict(baselines.OFF_POLICY, **baselines.CPIG_NETS, batch_size=128, updates_per_step=3)


@pytest.mark.slow
def test_cpig_beats_random_on_dense_navigation():
    config = validate(Config(**LEARN))
    random_return = random_policy_return(envs.make("navigation"), episodes=256)
    evals = train_evals(config)
    final = float(np.mean(evals[-3:]))
    assert np.all(np.isfinite(evals))
    assert final > random_return + 2.0, f"CPIG {final:.2f} vs random {random_return:.2f}; curve {evals}"
