"""An algorithm is one module: a toy one, defined and registered only here, runs through the CLI's config
resolution and `make_trainer`, with its own settings, its own traced hparams and both optional hooks.
The config is resolved for Navigation (the CLI knows only registered envs); the trainer then runs it on the
hand-checkable ToyEnv, which compiles far faster.

The toy learner ("toy") acts with a = tanh(bias) + code, where `code` in {-0.5, 0, 0.5} comes from its
episode latent; its latent holds a random id and the state the episode started in. `observe` counts its
calls and the states it was given; `update` counts updates and records what it saw in the Batch. An
on-policy twin ("toy_rollout") does the same through `update_rollout` and the Trajectory.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from cpig_jax.algos import registry
from cpig_jax.algos.base import Algorithm
from cpig_jax.core import settings
from cpig_jax.core.config import Config, ConfigError, make_hparams
from cpig_jax.core.trainer import make_trainer, seed_keys, stack_hparams
from cpig_jax.runs import spec as run_spec
from tests.toy_env import ToyEnv

N_CODES = 3


@struct.dataclass
class ToyLearner:
    bias: jax.Array  # [n_agents, act_dim]
    observe_calls: jax.Array  # [] int32
    observed_states: jax.Array  # [] int32: global states given to observe so far
    updates: jax.Array  # [] int32
    batch_code_matches: jax.Array  # [] float: on-policy: sum over updates of "latent's code = action's"
    episode_starts_seen: jax.Array  # [] float: sum over updates of the batch's t_in_episode == 0 samples
    start_mismatches: jax.Array  # [] float: those whose Batch.latent["start"] is not their global state


def code_of(latent_id: jax.Array) -> jax.Array:
    return (latent_id % N_CODES).astype(jnp.float32) * 0.5 - 0.5


def make_toy(config, env) -> Algorithm:
    n_agents, act_dim = env.n_agents, env.act_dim

    def init(key, hp):
        del key, hp
        zero_i, zero_f = jnp.zeros((), jnp.int32), jnp.zeros(())
        return ToyLearner(jnp.zeros((n_agents, act_dim)), zero_i, zero_i, zero_i, zero_f, zero_f, zero_f)

    def episode_start(learner, obs, global_state, key, hp):
        assert obs.shape == (n_agents, env.obs_dim) and global_state.shape == (env.state_dim,)
        return {"id": jax.random.randint(key, (), 0, 2**30), "start": global_state}

    def act(learner, obs_history, global_state, key, hp, explore, latent):
        actions = jnp.tanh(learner.bias) + code_of(latent["id"])
        if explore:
            actions = actions + config.toy_noise * jax.random.normal(key, actions.shape)
        return jnp.clip(actions, -1.0, 1.0)

    def observe(learner, global_state, hp):
        assert global_state.shape == (config.n_envs, env.state_dim)
        return learner.replace(
            observe_calls=learner.observe_calls + 1,
            observed_states=learner.observed_states + global_state.shape[0],
        )

    def update(learner, batch, key, hp):
        at_start = batch.t_in_episode == 0
        wrong = jnp.any(batch.latent["start"] != batch.global_state, axis=-1)
        learner = learner.replace(
            bias=learner.bias + hp.toy_step_size * 0.0,
            updates=learner.updates + 1,
            episode_starts_seen=learner.episode_starts_seen + jnp.sum(at_start),
            start_mismatches=learner.start_mismatches + jnp.sum(at_start & wrong),
        )
        return learner, {"toy_matches": jnp.mean(at_start)}

    def update_rollout(learner, traj, key, hp):
        matches = jnp.mean(jnp.abs(traj.actions[..., 0, 0] - code_of(traj.latent["id"])) < 1e-6)
        learner = learner.replace(
            updates=learner.updates + 1, batch_code_matches=learner.batch_code_matches + matches
        )
        return learner, {"toy_matches": matches}

    on_policy = config.algo == "toy_rollout"
    return Algorithm(
        name=config.algo,
        init=init,
        act=act,
        update=None if on_policy else update,
        metric_names=("toy_matches",),
        rollout_length=config.toy_rollout if on_policy else 0,
        update_rollout=update_rollout if on_policy else None,
        episode_start=episode_start,
        observe=observe,
    )


SETTINGS = (
    settings.Setting("toy_step_size", 0.1, float, "traced, sweepable", settings.positive),
    settings.Setting("toy_noise", 0.0, float, "exploration noise std (0: actions show the code exactly)"),
    settings.Setting("toy_rollout", 5, int, "rollout length of toy_rollout", settings.positive_int),
)


@pytest.fixture
def toy():
    for name, rollout in (("toy", None), ("toy_rollout", lambda config: config.toy_rollout)):
        registry.register(
            registry.AlgorithmSpec(
                name=name,
                build=make_toy,
                settings=SETTINGS,
                traced=("toy_step_size",),
                defaults={"mpe": {"n_envs": 4, "toy_step_size": 0.25}},
                rollout_length=rollout,
            )
        )
    yield
    registry.unregister("toy")
    registry.unregister("toy_rollout")


TINY = ["eval_every=100", "eval_episodes=3", "buffer_size=1000", "batch_size=8", "warmup_steps=100",
        "updates_per_step=2", "total_steps=300"]  # fmt: skip


def resolve(algo, sets=(), sweeps=()):
    return run_spec.resolve({"env": "navigation", "algo": algo}, [*TINY, *sets], list(sweeps), None)


def test_cli_resolution_knows_the_toy_by_its_registration_only(toy):
    spec = resolve("toy", ["toy_noise=0.0"], ["toy_step_size=0.5,1.0"])
    config = spec.config
    assert config.n_envs == 4 and config.toy_step_size == 0.25  # the spec's per-family defaults
    assert spec.sweep == (("toy_step_size", (0.5, 1.0)),)
    hp = make_hparams(config, **spec.points[1])
    assert set(hp.values) == {"gamma", "toy_step_size"} and float(hp.toy_step_size) == 1.0  # no eta, alpha...
    saved = run_spec.spec_to_json(spec)
    assert {"toy_step_size", "toy_noise", "toy_rollout"} <= set(saved["config"])
    assert "code_dim" not in saved["config"] and "mappo_clip" not in saved["config"]
    assert run_spec.spec_from_json(saved) == spec
    assert "toy, toy_rollout: gamma, toy_step_size" in run_spec.sweep_help()
    for sets, sweeps, words in (
        (["toy_stepsize=1"], [], ["toy_stepsize", "did you mean", "toy_step_size"]),
        (["code_dim=4"], [], ["code_dim", "setting of cpig", "not of algo=toy"]),
        ([], ["eta=1,2"], ["eta", "not of algo=toy"]),
        ([], ["toy_noise=0.1,0.2"], ["not sweepable", "gamma, toy_step_size"]),
        (["toy_step_size=-1"], [], ["toy_step_size=-1.0", "> 0"]),
    ):
        with pytest.raises(ConfigError) as err:
            resolve("toy", sets, sweeps)
        assert all(w in str(err.value) for w in words), (words, str(err.value))


def check_latents(latent_id, start, global_state, t_in_episode):
    """[T, E] arrays in time order: the latent is drawn at episode starts and kept through the episode."""
    latent_id, start, state, t = map(np.asarray, (latent_id, start, global_state, t_in_episode))
    for e in range(t.shape[1]):
        starts = np.flatnonzero(t[:, e] == 0)
        assert len(starts) >= 2 and starts[0] == 0  # several episodes per env, the first from init
        for a, b in zip(starts, [*starts[1:], len(t)], strict=True):
            np.testing.assert_array_equal(latent_id[a:b, e], latent_id[a, e])  # constant within an episode
            np.testing.assert_array_equal(start[a:b, e], np.broadcast_to(state[a, e], start[a:b, e].shape))
        ids = latent_id[starts, e]
        assert len(set(ids.tolist())) == len(ids)  # a fresh latent every episode


def test_toy_off_policy_trains_through_make_trainer_with_both_hooks(toy):
    config = resolve("toy").config
    trainer = make_trainer(config, ToyEnv(episode_length=5))  # compiles in seconds, unlike MPE
    state = trainer.init_batch(seed_keys([0]), stack_hparams([make_hparams(config)]))
    for chunk in range(config.n_chunks):
        state, metrics = trainer.train_chunk_batch(state, chunk >= config.warmup_chunks)
    learner, buf = jax.tree.map(lambda x: x[0], state.learner), jax.tree.map(lambda x: x[0], state.buffer)
    steps = int(state.env_steps[0])
    assert steps == config.total_steps and int(learner.observe_calls) == steps // config.n_envs
    assert int(learner.observed_states) == steps
    updates = (config.n_chunks - config.warmup_chunks) * config.iters_per_chunk * config.updates_per_step
    assert int(learner.updates) == updates
    # Batch.latent is the sampled step's episode latent: at episode starts it holds that very state.
    assert float(learner.episode_starts_seen) > 0 and float(learner.start_mismatches) == 0
    n = int(buf.size)
    check_latents(buf.latent["id"][:n], buf.latent["start"][:n], buf.global_state[:n], buf.t_in_episode[:n])
    # In learning chunks the actions came from act(..., latent=...) (warm-up actions are random).
    warm = config.warmup_steps // config.n_envs
    code = np.asarray(code_of(buf.latent["id"][warm:n]))
    np.testing.assert_allclose(np.asarray(buf.actions[warm:n, :, 0, 0]), code, atol=1e-6)
    assert np.isfinite(float(metrics["eval_return"][0]))


def test_toy_on_policy_gets_latents_in_its_trajectory(toy):
    config = resolve("toy_rollout", ["n_envs=4", "toy_rollout=25"]).config
    assert config.on_policy and config.steps_per_iteration == 100
    trainer = make_trainer(config, ToyEnv(episode_length=5))  # compiles in seconds, unlike MPE
    state = trainer.init_batch(seed_keys([1]), stack_hparams([make_hparams(config)]))
    for _ in range(config.n_chunks):
        state, metrics = trainer.train_chunk_batch(state, True)
    learner = jax.tree.map(lambda x: x[0], state.learner)
    assert int(learner.updates) == config.n_chunks * config.iters_per_chunk
    assert float(learner.batch_code_matches) == int(learner.updates)  # Trajectory.latent = the acting latent
    assert int(learner.observe_calls) == config.total_steps // config.n_envs


def test_config_reads_its_own_algorithms_settings_with_their_defaults():
    assert Config(algo="cpig").code_dim == 128
    assert Config(algo="cpig", code_dim=4).code_dim == 4
    assert (
        Config(algo="hatd3").hatd3_policy_delay == registry.get("hatd3").setting("hatd3_policy_delay").default
    )


def test_config_has_no_attribute_for_another_algorithms_setting():
    with pytest.raises(AttributeError) as err:
        _ = Config(algo="hatd3").code_dim
    message = str(err.value)
    assert "'code_dim' is a setting of cpig" in message and "not of algo=hatd3" in message
    assert all(key in message for key in registry.get("hatd3").setting_names)  # the allowed keys
    with pytest.raises(AttributeError, match="not of algo=hatd3"):  # given, it is still not hatd3's
        _ = Config(algo="hatd3", code_dim=4).code_dim
    with pytest.raises(AttributeError, match="'no_such_key' is no field or setting; algo=cpig's settings"):
        _ = Config(algo="cpig").no_such_key
    assert not hasattr(Config(algo="mappo"), "code_dim")


def test_a_registered_algorithms_settings_are_attributes_of_its_configs_only(toy):
    assert Config(algo="toy").toy_step_size == 0.1
    with pytest.raises(
        AttributeError, match="'toy_step_size' is a setting of toy, toy_rollout, not of algo=cpig"
    ):
        _ = Config(algo="cpig").toy_step_size
