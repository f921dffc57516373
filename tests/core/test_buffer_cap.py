"""The replay buffer capped at what a run adds (Config.replay_capacity) and resized on resume (buffer.resize).

The cap must change memory only: an unfilled buffer samples the same slots whatever its capacity, and a
capped buffer is resized to a longer (or shorter) run's capacity exactly."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from cpig_jax.core import buffer as replay
from cpig_jax.core.buffer import make_replay_buffer
from cpig_jax.core.config import Config
from cpig_jax.runs import checkpoint
from cpig_jax.runs.checkpoint import CheckpointError
from tests.core.test_buffer import GAMMA, run
from tests.toy_env import ToyEnv

pytestmark = pytest.mark.compile_fast  # tests/conftest.py: most XLA optimisations off

IDENTITY = {"env": "toy", "algo": "cpig", "config": {}}
STEPS = 12  # three 4-step episodes of ToyEnv, one of them cut short by a terminal step
TERMINATE_AT = (5,)


def assert_same(a, b):
    leaves_a, leaves_b = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(leaves_a) == len(leaves_b)
    for x, y in zip(leaves_a, leaves_b, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_replay_capacity_is_the_run_length_plus_one_slot_within_buffer_size():
    config = Config(env="navigation", buffer_size=1_000_000, n_envs=10, total_steps=2_000, eval_every=1_000)
    assert config.replay_capacity(25) == 201 and config.replay_buffer_size(25) == 2_010
    assert config.buffer_size == 1_000_000  # the config keeps what was given
    # never more than buffer_size // n_envs (the buffer then wraps as before)
    assert config.replace(buffer_size=1_000).replay_capacity(25) == 100
    # never fewer than 2 episodes per env, nor n_step + 1 slots
    short = config.replace(total_steps=100, eval_every=100)
    assert short.replay_capacity(25) == 50 and short.replay_capacity(4) == 11
    assert short.replace(n_step=20, algo="hatd3").replay_capacity(4) == 21
    # total_steps not a multiple of eval_every: the run takes whole chunks
    assert config.replace(total_steps=1_500).replay_capacity(25) == 201


@pytest.mark.parametrize("history_len, n_step", [(2, 1), (3, 2)])
def test_an_unfilled_buffer_samples_the_same_whatever_its_capacity(history_len, n_step):
    env = ToyEnv()
    capped = make_replay_buffer(env, STEPS + 1, 1, history_len, n_step)  # the run's 12 steps + 1 slot
    full = make_replay_buffer(env, 40, 1, history_len, n_step)
    buf_capped, _ = run(env, capped, STEPS, TERMINATE_AT)
    buf_full, _ = run(env, full, STEPS, TERMINATE_AT)
    for seed in range(3):
        key = jax.random.key(seed)
        assert_same(capped.sample(buf_capped, key, 64, GAMMA), full.sample(buf_full, key, 64, GAMMA))


@pytest.mark.parametrize("history_len, n_step", [(2, 1), (3, 2)])
def test_resize_gives_exactly_the_state_of_the_other_capacity(history_len, n_step):
    env = ToyEnv()
    small = make_replay_buffer(env, STEPS + 1, 1, history_len, n_step)
    large = make_replay_buffer(env, 40, 1, history_len, n_step)
    buf_small, _ = run(env, small, STEPS, TERMINATE_AT)
    buf_large, _ = run(env, large, STEPS, TERMINATE_AT)
    big, little = (40, large.spec.side), (STEPS + 1, small.spec.side)
    assert replay.never_wrapped(buf_small, *big) and replay.never_wrapped(buf_large, *little)
    assert_same(replay.resize(buf_small, *big), buf_large)  # grown (a resumed run with more --steps)
    assert_same(replay.resize(buf_large, *little), buf_small)  # shrunk (fewer, but not below its size)
    # A batched state (the runs' leading axis) resizes run by run.
    batched = jax.tree.map(lambda x: np.stack([x, x]), buf_small)
    grown = jax.vmap(lambda b: replay.resize(b, *big))(batched)
    assert_same(grown, jax.tree.map(lambda x: np.stack([x, x]), buf_large))


def test_never_wrapped_refuses_a_filled_or_too_small_buffer():
    env = ToyEnv()
    buffer = make_replay_buffer(env, STEPS, 1, history_len=2)  # exactly the run's steps: it fills
    buf, _ = run(env, buffer, STEPS, TERMINATE_AT)
    side = lambda capacity: replay.side_rows(capacity, env.episode_length)
    assert int(buf.size) == STEPS and int(buf.head) == 0
    assert not replay.never_wrapped(buf, 40, side(40))
    buffer = make_replay_buffer(env, 40, 1, history_len=2)
    buf, _ = run(env, buffer, STEPS, TERMINATE_AT)
    assert replay.never_wrapped(buf, STEPS + 1, side(STEPS + 1))
    assert not replay.never_wrapped(buf, STEPS, side(STEPS))  # it would be full there


@struct.dataclass
class WithBuffer:
    buffer: replay.BufferState  # [runs, ...], as in a TrainState
    count: jax.Array


def batched(buf):
    return WithBuffer(jax.tree.map(lambda x: jnp.stack([x, x]), buf), jnp.arange(2))


def test_restore_resizes_a_never_wrapped_buffer_to_the_templates_and_refuses_a_wrapped_one(tmp_path):
    env = ToyEnv()
    small = make_replay_buffer(env, STEPS + 1, 1, history_len=2)
    large = make_replay_buffer(env, 40, 1, history_len=2)
    state = batched(run(env, small, STEPS, TERMINATE_AT)[0])
    path = checkpoint.save(tmp_path / "a", STEPS, state, IDENTITY, {})
    template = jax.eval_shape(lambda: batched(large.init()))
    restored, meta = checkpoint.restore(path, template, IDENTITY)
    assert_same(restored, batched(run(env, large, STEPS, TERMINATE_AT)[0]))
    assert meta["buffer_resized"] == [STEPS + 1, 40]
    # Into its own shapes: nothing resized.
    same, meta = checkpoint.restore(path, jax.eval_shape(lambda: state), IDENTITY)
    assert_same(same, state) and "buffer_resized" not in meta
    # A buffer that filled and wrapped cannot change its size.
    full = make_replay_buffer(env, STEPS - 2, 1, history_len=2)
    wrapped = batched(run(env, full, STEPS, TERMINATE_AT)[0])
    path = checkpoint.save(tmp_path / "b", STEPS, wrapped, IDENTITY, {})
    with pytest.raises(CheckpointError, match="has wrapped"):
        checkpoint.restore(path, template, IDENTITY)
