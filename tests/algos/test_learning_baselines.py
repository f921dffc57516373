"""Every variant and baseline learns on dense Navigation on CPU: its evaluation return clearly beats a
uniform random policy under the same protocol (the trainer's `evaluate`: 64 parallel episodes of 25 steps,
deterministic actions, mean team return), with small networks and a few thousand gradient updates.

Measured on this project's 2-core machine (2026-12-13, jax 0.10.2), "final" = mean of the last four
evaluations; random = -24.41 (256 episodes). Wall times: the first with 1-2 other jobs on the 2 cores
(earlier settings, 32 evaluation episodes), the second with 3-4 other jobs.

| algo       | env steps | gradient updates         | final seed 0 | final seed 1 | wall (s) |
|------------|----------:|--------------------------|-------------:|-------------:|---------:|
| hatd3      |    17,600 | 8,000 critic / 4,000 actor |       -20.11 |       -21.04 |  33 / 80 |
| hasac      |    17,600 | 4,000                    |       -19.17 |       -19.52 |  29 / 57 |
| mappo      |   400,000 | 5,000 (500 rollouts x 10 epochs) | -18.54 |       -18.06 |  26 / 47 |
| cpig_wo_cp |    17,600 | 3,000                    |       -20.37 |       -21.00 |  33 / 76 |
(2026-12-15, with alpha 1 by default and cpig_wo_cp's 0.1; cpig_wo_cp seed 0 -20.56.)
| cpig_dm    |    17,600 | 3,000                    |       -20.04 |       -20.48 |  45 / 103 |
| cpig_dpm   |    17,600 | 3,000                    |       -19.78 |       -20.91 |  46 / 71 |
(cpig_dm / cpig_dpm with 10 evaluation candidates instead of 50, 2026-12-22, seeds 0 and 1 vmapped:
-20.50 / -21.27 and -20.02 / -20.83. 2026-12-25, the suite's XLA flags, seeds 0 and 1 vmapped
(`experiments/sweep_learning_test.py`): cpig_dm with N = 5 -20.64 / -21.53 in 157 s, with N = 3 (the
test's now) -20.61 / -21.57 in 117 s; cpig_dpm -20.07 / -21.04 in 147 s (N = 3 there: -20.93 / -21.09 in
151 s, as its sampler takes `dpm_steps` = 2 steps whatever N is), at batch 32 (the test's now) -21.11 /
-21.25 in 98 s.)
| cmae       |    17,600 | 8,000 critic / 4,000 actor, x 2 learners | -20.80 |     - | 385 |
(cmae: 2026-12-15, its two learners make twice HATD3's updates; wall with load ~10 on the 2 cores, 214 s of it
compiling; seed 1 not measured.)

| cmaven     |    17,600 | 4,000                    |       -21.12 |       -21.43 |      157 |
(cmaven, 2026-12-18, twin utility + mixer sets and 4 updates per iteration, CEM 32 samples / 4 elites: seeds
0-7 -21.12, -21.43, -20.94, -20.98, -20.77, -21.32, -20.09, -20.96 vmapped side by side; the lone seed-0 test
run passed in 157 s with one other job. With one set or 2 updates per iteration it stayed below the margin:
docs/algorithms.md, "CMAVEN on dense Navigation".
2026-12-25, the suite's XLA flags, seeds 0 and 1 vmapped (`experiments/sweep_learning_test.py`): CEM 32 / 4
-21.49 and -21.68 in 89 s, CEM 16 / 3 (the test's now) -20.88 and -21.66 in 66 s.)

Each test (seed 0) asserts final > random + 2.5. The smallest margins over both seeds at the tests' settings:
CMAVEN 2.75, CPIG-DM 2.84, CPIG w/o CP 3.00, CPIG-DPM 3.16 (seed 1 each, 2026-12-25), the others about 3.4 or
more.
"""

from __future__ import annotations

import numpy as np
import pytest

import envs
from cpig_jax.core.config import Config, validate
from tests.learning_utils import random_policy_return, train_evals

MARGIN = 2.5
LAST = 4  # final = mean of the last LAST evaluations
OFF_POLICY = dict(
    env="navigation", n_envs=16, eval_every=1600, eval_episodes=64, buffer_size=100_000, warmup_steps=1600,
    total_steps=17_600, gamma=0.95, actor_lr=1e-3, critic_lr=1e-3,
)  # fmt: skip
CPIG_NETS = dict(
    actor_hidden=64, actor_layers=2, critic_hidden=(64, 64), code_dim=16, encoder_hidden=32,
    decoder_hidden=(64,),
)  # fmt: skip
DIFFUSION = dict(
    OFF_POLICY, **CPIG_NETS, batch_size=64, updates_per_step=3, diffusion_steps=5, eval_candidates=10
)  # CPIG-DM's and CPIG-DPM's (see SETTINGS)
SETTINGS = {
    "hatd3": dict(OFF_POLICY, harl_hidden=(64, 64), batch_size=128, updates_per_step=8),
    # Temperature lr 10x HARL's so that exploration anneals within the short run.
    "hasac": dict(OFF_POLICY, harl_hidden=(64, 64), batch_size=128, updates_per_step=4, hasac_alpha_lr=3e-3),
    # alpha as its spec's defaults (algos/cpig.py) give w/o-CP (its MSE reference loss at alpha 1: -23.19).
    # Batch 64 (2026-12-25, seeds 0 and 1 vmapped as below: -20.09 / -21.41 in 47 s; batch 128 -20.51 / -21.38
    # in 56 s).
    "cpig_wo_cp": dict(OFF_POLICY, **CPIG_NETS, batch_size=64, updates_per_step=3, alpha=0.1),
    # Diffusion-QL's N = 5 denoising steps (the default 10 is twice as slow on CPU), batch 64; the evaluation
    # picks among 10 candidate actions instead of 50 (each candidate costs N network passes: 50 took a
    # quarter of the test's time evaluating). CPIG-DM's sampler runs N steps, so its test takes N = 3
    # (learns as well as 5, a quarter faster: table above); CPIG-DPM's runs `dpm_steps` whatever N is, and
    # its test takes batch 32 (a third faster, table above).
    "cpig_dm": dict(DIFFUSION, diffusion_steps=3),
    "cpig_dpm": dict(DIFFUSION, batch_size=32),
    # CMAVEN: 64-wide utilities, batch 64, 4 updates per iteration, CEM 16 samples / 3 elites (FACMAC's
    # 64 / 6 cost twice as much on CPU as 32 / 4, whose CEM over the utilities inside the update is 40% of a
    # learning chunk; 16 / 3 learns as well as 32 / 4 and runs the test a quarter faster: table above), twin
    # utility + mixer sets and the mixer's small weight-hypernetwork init (the defaults).
    "cmaven": dict(
        OFF_POLICY, cmaven_hidden=(64, 64), batch_size=64, updates_per_step=4, cmaven_cem_samples=16,
        cmaven_cem_elites=3,
    ),
    # HATD3's settings but batch 64 (its task learner makes as many updates as HATD3's test; 2026-12-25, seeds
    # 0 and 1 vmapped as below: -19.49 / -20.71 in 41 s, at HATD3's batch 128 -20.66 / -20.82 in 57 s); the
    # exploration probability decays from 1 to 0.1 over the first half of the run.
    "cmae": dict(
        OFF_POLICY, harl_hidden=(64, 64), batch_size=64, updates_per_step=8, cmae_explore_decay_steps=8000
    ),
    "mappo": dict(
        env="navigation", n_envs=32, mappo_rollout_length=25, eval_every=20_000, eval_episodes=64,
        total_steps=400_000, mappo_hidden=(64, 64), actor_lr=7e-4, critic_lr=7e-4,
    ),
}  # fmt: skip


@pytest.fixture(scope="module")
def random_return() -> float:
    """Mean team return of uniform random actions over 256 full episodes (the same episodes as evaluation:
    reset, 25 steps, sum of the team reward)."""
    return random_policy_return(envs.make("navigation"), episodes=256)


def train(algo: str, seed: int = 0) -> list[float]:
    """Evaluation returns after every chunk (warm-up chunks included) of one seed."""
    settings = dict(SETTINGS[algo])
    hparams = {k: settings.pop(k) for k in ("gamma", "actor_lr", "critic_lr") if k in settings}
    return train_evals(validate(Config(algo=algo, **settings, **hparams)), seed, **hparams)


def check_learns(algo: str, random_return: float) -> None:
    evals = train(algo)
    final = float(np.mean(evals[-LAST:]))
    print(f"{algo}: final {final:.2f} vs random {random_return:.2f}; curve {np.round(evals, 2).tolist()}")
    assert np.all(np.isfinite(evals))
    assert final > random_return + MARGIN, f"{algo} {final:.2f} vs random {random_return:.2f}; curve {evals}"


@pytest.mark.slow
def test_hatd3_learns(random_return):
    check_learns("hatd3", random_return)


@pytest.mark.slow
def test_hasac_learns(random_return):
    check_learns("hasac", random_return)


@pytest.mark.slow
def test_mappo_learns(random_return):
    check_learns("mappo", random_return)


@pytest.mark.slow
def test_cpig_wo_cp_learns(random_return):
    check_learns("cpig_wo_cp", random_return)


@pytest.mark.slow
def test_cpig_dm_learns(random_return):
    check_learns("cpig_dm", random_return)


@pytest.mark.slow
def test_cpig_dpm_learns(random_return):
    check_learns("cpig_dpm", random_return)


@pytest.mark.slow
def test_cmaven_learns(random_return):
    check_learns("cmaven", random_return)


@pytest.mark.slow
def test_cmae_learns(random_return):
    check_learns("cmae", random_return)
