"""Trainer: seeds in a batch equal seeds alone; a sweep is one vmapped call; warm-up and learning chunks."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpig_jax.core.config import Config, make_hparams
from cpig_jax.core.trainer import make_trainer, push_history, seed_keys, stack_hparams
from tests import fast_compile
from tests.toy_env import ToyEnv

pytestmark = pytest.mark.compile_fast  # tests/conftest.py: most XLA optimisations off

TINY = dict(
    n_envs=2,
    updates_per_step=2,
    eval_every=20,
    eval_episodes=3,
    buffer_size=200,
    batch_size=16,
    warmup_steps=20,
    total_steps=60,
    actor_hidden=16,
    actor_layers=2,
    critic_hidden=(16, 16),
    code_dim=4,
    encoder_hidden=8,
    decoder_hidden=(8,),
    history_len=2,
)


@pytest.fixture(scope="module")
def trainer():
    return make_trainer(Config(**TINY), ToyEnv(episode_length=5))


def run_chunks(trainer, seeds, hparams, learn_pattern=(False, True)):
    state = trainer.init_batch(seed_keys(seeds), stack_hparams(hparams))
    metrics = []
    for learn in learn_pattern:
        state, m = trainer.train_chunk_batch(state, learn)
        metrics.append(m)
    return state, metrics


def assert_trees_close(a, b, **tol):
    jax.tree.map(lambda x, y: np.testing.assert_allclose(np.asarray(x), np.asarray(y), **tol), a, b)


def test_seed_in_batch_equals_seed_alone(trainer):
    hp = make_hparams(trainer.config)
    both, m_both = run_chunks(trainer, [0, 1], [hp, hp])
    alone, m_alone = run_chunks(trainer, [1], [hp])
    pick = lambda tree: jax.tree.map(lambda x: x[1:2], tree)
    # Batched and single matmuls may round differently on CPU; they agree to float32 precision.
    assert_trees_close(pick(both.learner), alone.learner, rtol=1e-5, atol=1e-6)
    assert_trees_close(pick(m_both[-1]), m_alone[-1], rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(pick(both.buffer.actions) != 0, alone.buffer.actions != 0)


def test_different_seeds_differ(trainer):
    hp = make_hparams(trainer.config)
    state, _ = run_chunks(trainer, [0, 1], [hp, hp], learn_pattern=(False,))
    leaves = jax.tree.leaves(state.learner.actor)
    assert any(not np.allclose(x[0], x[1]) for x in leaves), "each seed must get its own initialisation"


def test_sweep_one_seed_two_learning_rates_in_one_call(trainer):
    # The same batch size (2) as the seed test above, so the compiled chunk is reused; the CLI's
    # 2 seeds x 2 learning rates grid is tested end to end in test_cli.py.
    grid = [make_hparams(trainer.config, actor_lr=lr, critic_lr=lr) for lr in (1e-4, 1e-2)]
    state, metrics = run_chunks(trainer, [0, 0], grid)
    lrs = state.learner.critic_opt[1].hyperparams["learning_rate"]
    np.testing.assert_allclose(lrs, [1e-4, 1e-2], rtol=1e-6)
    assert metrics[-1]["eval_return"].shape == (2,)
    # Same seed, other learning rate: same warm-up data, different learned critic.
    np.testing.assert_array_equal(state.buffer.actions[0, :10], state.buffer.actions[1, :10])
    assert any(not np.allclose(c[0], c[1]) for c in jax.tree.leaves(state.learner.critic))


def test_warmup_chunk_does_not_update_and_learning_chunk_does(trainer):
    hp = make_hparams(trainer.config)
    state0 = trainer.init_batch(seed_keys([3]), stack_hparams([hp]))
    before = jax.tree.map(np.asarray, state0.learner.critic)  # copy: the state is donated below
    state1, m1 = trainer.train_chunk_batch(state0, False)
    assert_trees_close(state1.learner.critic, before, rtol=0, atol=0)
    assert int(state1.env_steps[0]) == 20 and int(state1.buffer.size[0]) == 10
    state2, m2 = trainer.train_chunk_batch(state1, True)
    changed = [
        not np.allclose(a, b)
        for a, b in zip(
            jax.tree.leaves(state2.learner.critic.tree), jax.tree.leaves(before.tree), strict=True
        )
    ]
    assert all(changed)
    for key in ("critic_loss", "actor_loss", "reference_fraction", "q_mean", "recon_loss", "perplexity"):
        assert np.isfinite(m2[key]).all(), key
    assert float(m1["critic_loss"][0]) == 0.0 and float(m2["critic_loss"][0]) > 0.0
    assert 0.0 <= float(m2["reference_fraction"][0]) <= 1.0


def test_an_unrolled_update_loop_runs_the_same_updates(trainer):
    """`update_unroll` puts several updates in one trip of the iteration's update loop (here both of
    updates_per_step=2: the loop is gone, bench.py census-chunk counts what that does to the compiled
    chunk); the updates, their batches and keys are the same, so the learner and metrics agree with the
    rolled loop's to float32 rounding (XLA may fuse the unrolled program differently)."""
    unrolled = make_trainer(Config(**{**TINY, "update_unroll": 2}), ToyEnv(episode_length=5))
    hp = make_hparams(trainer.config)
    rolled_state, rolled_metrics = run_chunks(trainer, [4], [hp])
    state, metrics = run_chunks(unrolled, [4], [hp])
    assert float(metrics[-1]["critic_loss"][0]) > 0.0  # the learning chunk updated
    assert_trees_close(state.learner, rolled_state.learner, rtol=1e-5, atol=1e-6)
    assert_trees_close(metrics[-1], rolled_metrics[-1], rtol=1e-4, atol=1e-5)


def test_the_train_metrics_of_the_last_update_leave_the_learning_as_it_is(trainer):
    """The default `update_metrics=last` (the fixture's) and "mean" run the same updates: the learners agree
    to float32 rounding (two programs); only the logged losses differ, the last update's against the mean
    of both. An unknown value is refused, naming the allowed ones."""
    from cpig_jax.core.config import ConfigError, validate

    assert trainer.config.update_metrics == "last"
    mean = make_trainer(Config(**{**TINY, "update_metrics": "mean"}), ToyEnv(episode_length=5))
    hp = make_hparams(trainer.config)
    last_state, last_metrics = run_chunks(trainer, [4], [hp])
    state, metrics = run_chunks(mean, [4], [hp])
    assert_trees_close(state.learner, last_state.learner, rtol=1e-5, atol=1e-6)
    assert float(metrics[-1]["critic_loss"][0]) != float(last_metrics[-1]["critic_loss"][0])
    with pytest.raises(ConfigError, match=r"^update_metrics='every': allowed: last, mean$"):
        validate(Config(update_metrics="every"))


@pytest.mark.parametrize("unroll", [1, 2, 4])
def test_the_last_updates_metrics_drop_the_metric_code_of_the_others(unroll):
    """`update_metrics`: "mean" gives the mean of the updates' metrics, "last" the last update's, both after
    the same updates (here a running sum over 1, 2, 3, 4). A metric computed by a sort only for the metrics
    stays in the rolled loop's body under "mean"; under "last" the loop runs the first three updates without
    it (XLA drops it) and the fourth once after the loop."""
    from cpig_jax.core.trainer import run_updates

    def update(total, x):
        return total + x, {"x": x, "sorted": jnp.sort(jnp.arange(8.0) * total)[-1]}

    xs = jnp.arange(1.0, 5.0)
    programs = {}
    for mode in ("mean", "last"):
        fn = jax.jit(lambda xs, mode=mode: run_updates(update, jnp.float32(0.0), xs, unroll, mode))
        total, metrics = fn(xs)
        assert float(total) == 10.0
        assert float(metrics["x"]) == (2.5 if mode == "mean" else 4.0)
        assert float(metrics["sorted"]) == (7 * (0 + 1 + 3 + 6) / 4 if mode == "mean" else 7 * 6.0)
        programs[mode] = fn.lower(xs).compile().as_text()
    if unroll == 1:  # a rolled loop: which program has the sort inside its loop's body
        for mode, inside in (("mean", True), ("last", False)):
            text = programs[mode]
            body = re.search(r"body=(%[^\s,]+)", text).group(1)
            body_text = text.split(f"\n{body} ", 1)[1].split("\n}", 1)[0]
            assert ("sort(" in body_text) == inside, mode


def test_update_unroll_must_divide_the_updates_of_an_iteration_and_its_default_unrolls_them_on_a_gpu():
    from cpig_jax.core.config import ConfigError, validate
    from cpig_jax.core.trainer import update_unroll

    assert validate(Config(updates_per_step=10, update_unroll=5)).update_unroll == 5
    allowed = r"\(allowed: 0, 1, 2, 5, 10; 0: all of them on a GPU, 1 elsewhere\)"
    with pytest.raises(ConfigError, match=rf"^update_unroll=3: must divide updates_per_step=10 {allowed}$"):
        validate(Config(updates_per_step=10, update_unroll=3))
    with pytest.raises(ConfigError, match=r"^update_unroll=-1: must be an integer >= 0 \(0: all updates on"):
        validate(Config(update_unroll=-1))
    default = Config(updates_per_step=10)
    assert default.update_unroll == 0 and jax.default_backend() == "cpu"
    assert update_unroll(default) == 1 and update_unroll(default, "gpu") == 10  # all ten: one CUDA graph
    assert update_unroll(Config(updates_per_step=10, update_unroll=2), "gpu") == 2  # a given one is kept


def test_a_checkpoint_is_the_same_run_at_any_unroll():
    """update_unroll runs the same updates, so it is left out of a checkpoint's identity: a run resumes at
    another unroll, and checkpoints written before the setting existed still resume."""
    from cpig_jax.core.config import validate
    from cpig_jax.runs.spec import RunSpec, identity_of

    rolled, default, unrolled = (
        identity_of(RunSpec(validate(Config(update_unroll=u)), ())) for u in (1, 0, 10)
    )
    assert rolled == default == unrolled and "update_unroll" not in rolled["config"]


def test_push_history_restarts_on_new_episode():
    hist = jnp.arange(12.0).reshape(1, 1, 3, 4)  # [n_envs, n_agents, h, obs_dim]
    obs = jnp.full((1, 1, 4), -1.0)
    kept = push_history(hist, obs, jnp.array([False]))
    np.testing.assert_array_equal(kept[0, 0], [[4, 5, 6, 7], [8, 9, 10, 11], [-1, -1, -1, -1]])
    fresh = push_history(hist, obs, jnp.array([True]))
    np.testing.assert_array_equal(fresh[0, 0], [[0, 0, 0, 0], [0, 0, 0, 0], [-1, -1, -1, -1]])


def test_a_training_chunk_compiles_once_per_program():
    """Brax's re-trace check with chex: the first warm-up and learning chunks (one program: `learn` is
    traced) trace the env a fixed number of times, and later chunks, other seeds or another sweep point of
    the same program never again. A retrace (a dtype or structure that drifts between chunks, a Python value
    baked in) would recompile every chunk. The env calls its physics hooks through jitted copies
    (`MultiAgentEnv.jit_step_state`), so every call site in the program shares one trace of each; its
    observation hook is traced at each call site. The program vmaps over the runs under a named axis
    (`algos.base.run_vmap`), and a jitted hook called both inside and outside that vmap is traced once in
    each: `reset_state` also by `make_trainer`'s probe of the env's info keys."""
    import chex

    class CountedToy(ToyEnv):
        pass

    traces = {"step_state": 0, "reset_state": 0, "agent_obs": 0}

    def counted(name):
        def hook(self, *args):
            traces[name] += 1
            return getattr(ToyEnv, name)(self, *args)

        hook.__name__ = hook.__qualname__ = f"counted_{name}"  # chex keeps its counts by function name
        return hook

    # measured: 1 trace of the step hook and 2 of the reset hook (see above); 7 of the observation hook
    # (observe's call sites in reset and step, traced by init, the training step and the evaluation of the
    # one chunk program: warm-up and learning chunks share it, 12 when they were two programs)
    LIMITS = {"step_state": 1, "reset_state": 2, "agent_obs": 7}
    for name in traces:
        setattr(CountedToy, name, chex.assert_max_traces(counted(name), n=LIMITS[name]))
    trainer = make_trainer(Config(**TINY), CountedToy(episode_length=5))
    config = trainer.config
    state, _ = run_chunks(trainer, [0, 1], [make_hparams(config)] * 2, (False, True))
    first = dict(traces)
    assert first == LIMITS
    assert trainer.train_chunk_batch._cache_size() == 1  # a warm-up and a learning chunk: one program
    for _ in range(2):
        state, _ = trainer.train_chunk_batch(state, True)
    other = trainer.init_batch(seed_keys([5, 6]), stack_hparams([make_hparams(config, actor_lr=1e-3)] * 2))
    trainer.train_chunk_batch(trainer.train_chunk_batch(other, False)[0], True)
    assert traces == first  # chex raises first if one more trace happens


def test_this_module_compiles_with_most_optimisations_off_and_suite_level_restores_them():
    """The `compile_fast` marker (tests/conftest.py) reaches the compile options of this module's programs."""
    from jax._src import compiler  # what jit passes to XLA; no public API shows a program's options

    def level() -> int:
        options = compiler.get_compile_options(num_replicas=1, num_partitions=1)
        return options.executable_build_options.debug_options.xla_backend_optimization_level

    if fast_compile.level_given():
        pytest.skip("the suite was started with an LLVM level of its own, which every program keeps")
    assert level() == 0
    with fast_compile.suite_level():
        assert level() != 0
        with fast_compile.optimisations_off():
            assert level() == 0
        assert level() != 0
    assert level() == 0
