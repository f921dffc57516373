"""`matmul_precision` reaches every matmul of the learners' steps and none of the env's physics.

The CPU backend computes the bfloat16 algorithm in float32 (jax 0.10.2: the same product to the last bit),
so these tests read the programs, not their numbers: the precision a matmul carries in the lowered chunk
is what the GPU's compiler gets.
"""

from __future__ import annotations

import re

import jax
import pytest

import envs
from cpig_jax.algos import make_algorithm
from cpig_jax.core.config import Config, ConfigError, make_hparams, validate
from cpig_jax.core.trainer import make_trainer, seed_keys, stack_hparams
from cpig_jax.runs.spec import RunSpec, identity_of

TINY = dict(
    n_envs=2, eval_every=20, eval_episodes=2, total_steps=40, warmup_steps=20, batch_size=8,
    updates_per_step=1,
)  # fmt: skip
BF16 = "lhs_precision_type = bf16"


def chunk_dots(config: Config) -> list[str]:
    """The dot_general lines of the lowered (not compiled) seed-vmapped learning chunk."""
    trainer = make_trainer(config, envs.make(config.env, config.reward, **config.env_kwargs))
    state = jax.eval_shape(trainer.init_batch, seed_keys([0]), stack_hparams([make_hparams(config)]))
    text = trainer.train_chunk_batch.lower(state, True).as_text()
    return re.findall(r"stablehlo\.dot_general[^\n]*", text)


def test_every_matmul_of_a_cpig_chunk_carries_the_precision():
    base = dict(algo="cpig", env="navigation", buffer_size=400, **TINY)
    default = chunk_dots(validate(Config(**base)))
    bf16 = chunk_dots(validate(Config(**base, matmul_precision="bfloat16")))
    f32 = chunk_dots(validate(Config(**base, matmul_precision="float32")))
    # MPE's step has no matmul: every dot is a network pass (acting, the update's forward and backward
    # passes, the evaluation's candidate scoring)
    assert len(default) == len(bf16) == len(f32) > 50
    assert not any(BF16 in d or "HIGHEST" in d for d in default)
    assert all(BF16 in d for d in bf16)
    assert all("HIGHEST" in d and BF16 not in d for d in f32)


def test_the_mujoco_physics_keeps_the_default_precision():
    config = validate(
        Config(
            algo="hatd3", env="halfcheetah_2x3", buffer_size=400, env_options=(("episode_length", 20),),
            matmul_precision="bfloat16", **TINY,
        )
    )  # fmt: skip
    dots = chunk_dots(config)
    learner = [d for d in dots if BF16 in d]
    # HATD3's networks: the actors (acting, evaluation, target and current passes, their backward) and
    # the twin critics; MJX's step (mass matrix, constraint solver) is the rest
    assert 20 < len(learner) < len(dots) - 50


def test_the_learner_functions_trace_under_it_outside_the_trainer_too():
    config = validate(Config(algo="hatd3", env="navigation", matmul_precision="bfloat16"))
    algo = make_algorithm(config, envs.make("navigation"))
    hp = make_hparams(config)
    learner = jax.eval_shape(algo.init, jax.random.key(0), hp)
    env = envs.make("navigation")
    obs = jax.ShapeDtypeStruct((env.n_agents, config.history_len, env.obs_dim), "float32")
    state = jax.ShapeDtypeStruct((env.state_dim,), "float32")
    text = (
        jax.jit(lambda lr, o, s: algo.act(lr, o, s, jax.random.key(0), hp, False))
        .lower(learner, obs, state)
        .as_text()
    )
    dots = re.findall(r"stablehlo\.dot_general[^\n]*", text)
    assert dots and all(BF16 in d for d in dots)


def test_an_unknown_precision_is_refused_naming_the_allowed_ones():
    with pytest.raises(ConfigError, match=r"matmul_precision='fp16': allowed: default, float32, bfloat16"):
        validate(Config(matmul_precision="fp16"))


def test_a_checkpoints_identity_leaves_the_precision_out():
    default = RunSpec(validate(Config()), ())
    bf16 = RunSpec(validate(Config(matmul_precision="bfloat16")), ())
    assert identity_of(default) == identity_of(bf16)
    assert identity_of(default) != identity_of(RunSpec(validate(Config(tau=0.01)), ()))
