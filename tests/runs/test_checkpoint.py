"""Checkpoints: exact round trip (typed PRNG keys, empty leaves), atomic replacement, refusals."""

import gc
import logging
import sys
import types
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from cpig_jax.runs import checkpoint
from cpig_jax.runs.checkpoint import CheckpointError

IDENTITY = {"env": "toy", "algo": "cpig", "config": {"actor_hidden": 16}}


@struct.dataclass
class ToyState:
    params: dict
    key: jax.Array  # typed keys, one per run
    empty: jax.Array  # zero-size, as buffers of envs without some field have
    counts: jax.Array
    mask: jax.Array


def toy_state(seed=0, width=3):
    keys = jax.vmap(jax.random.key)(jnp.arange(2) + seed)
    return ToyState(
        params={"w": jax.random.normal(jax.random.key(seed), (2, width)), "b": jnp.full((2,), 0.5 + seed)},
        key=jax.vmap(lambda k: jax.random.split(k)[0])(keys),
        empty=jnp.zeros((2, 0)),
        counts=jnp.arange(2, dtype=jnp.int32),
        mask=jnp.array([True, False]),
    )


def assert_states_equal(a, b):
    a, b = checkpoint.to_saveable(a), checkpoint.to_saveable(b)
    assert a.keys() == b.keys()
    for name in a:
        np.testing.assert_array_equal(np.asarray(a[name]), np.asarray(b[name]), err_msg=name)


def test_round_trip_is_exact_and_keys_stay_typed(tmp_path):
    state = toy_state()
    path = checkpoint.save(tmp_path, 100, state, IDENTITY, {"wall_time": 1.25})
    assert checkpoint.latest(tmp_path) == path and checkpoint.step_of(path) == 100
    template = jax.eval_shape(lambda: toy_state())
    restored, meta = checkpoint.restore(path, template, IDENTITY)
    assert_states_equal(restored, state)
    assert jax.dtypes.issubdtype(restored.key.dtype, jax.dtypes.prng_key)
    assert restored.empty.shape == (2, 0) and restored.mask.dtype == jnp.bool_
    assert meta["wall_time"] == 1.25 and meta["step"] == 100
    # The restored keys continue the same random stream.
    np.testing.assert_array_equal(jax.random.uniform(restored.key[1]), jax.random.uniform(state.key[1]))
    arrays = checkpoint.read_arrays(path)
    np.testing.assert_array_equal(arrays[".params['w']"], np.asarray(state.params["w"]))
    assert ".empty" not in arrays  # empty leaves are rebuilt, not stored


def test_new_checkpoint_replaces_the_old_only_when_complete(tmp_path):
    checkpoint.save(tmp_path, 100, toy_state(0), IDENTITY, {})
    leftover = tmp_path / "step_300.orbax-checkpoint-tmp-1234"  # what a crash mid-save leaves behind
    leftover.mkdir()
    assert checkpoint.latest(tmp_path).name == "step_100"
    checkpoint.save(tmp_path, 200, toy_state(1), IDENTITY, {})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["step_200"]
    restored, _ = checkpoint.restore(checkpoint.latest(tmp_path), jax.eval_shape(toy_state), IDENTITY)
    assert_states_equal(restored, toy_state(1))


def test_other_run_or_other_shapes_are_refused(tmp_path):
    path = checkpoint.save(tmp_path, 100, toy_state(), IDENTITY, {})
    template = jax.eval_shape(toy_state)
    other = {**IDENTITY, "config": {"actor_hidden": 32}}
    with pytest.raises(
        CheckpointError, match=r"config\.actor_hidden=16 but this run has config\.actor_hidden=32"
    ):
        checkpoint.restore(path, template, other)
    with pytest.raises(CheckpointError, match=r"algo='cpig' but this run has algo='hasac'"):
        checkpoint.restore(path, template, {**IDENTITY, "algo": "hasac"})
    with pytest.raises(
        CheckpointError, match=r"params\['w'\] is \[2, 3\] float32 in the checkpoint but \[2, 4\]"
    ):
        checkpoint.restore(path, jax.eval_shape(lambda: toy_state(width=4)), IDENTITY)


def test_a_state_of_another_layout_is_refused_naming_both_leaves(tmp_path):
    """Parameters saved as a tree, restored into a state that keeps them as one flat vector."""
    from cpig_jax.core.optim import Flat

    path = checkpoint.save(tmp_path, 100, toy_state(), IDENTITY, {})
    flat = jax.eval_shape(lambda: toy_state().replace(params=Flat.of(toy_state().params)))
    with pytest.raises(
        CheckpointError, match=r"has leaf \.params\['b'\] where this run's has \.params\.flat"
    ):
        checkpoint.restore(path, flat, IDENTITY)


def test_damaged_bytes_or_metadata_are_refused(tmp_path):
    path = checkpoint.save(tmp_path, 100, toy_state(), IDENTITY, {})
    template = jax.eval_shape(toy_state)
    data = max((p for p in (path / "state").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    blob = bytearray(data.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    data.write_bytes(bytes(blob))
    with pytest.raises(CheckpointError, match="refusing to resume"):
        checkpoint.restore(path, template, IDENTITY)
    (path / "meta" / "metadata").write_text('{"format": 1, "identity"')
    with pytest.raises(CheckpointError, match="unreadable checkpoint metadata"):
        checkpoint.restore(path, template, IDENTITY)


@pytest.fixture
def asyncio_logger(monkeypatch):
    """asyncio's logger without the checkpoint module's filters; this process's filters and hooks come back
    afterwards."""
    logger = logging.getLogger("asyncio")
    others = [f for f in logger.filters if not isinstance(f, checkpoint._FailedOrbaxTasks)]
    monkeypatch.setattr(logger, "filters", others)
    monkeypatch.setattr(sys, "excepthook", sys.excepthook)
    monkeypatch.setattr(sys, "unraisablehook", sys.unraisablehook)
    return logger


def shown(logger, err: BaseException) -> bool:
    """Whether asyncio's "Task exception was never retrieved" report of `err` passes the logger's filters."""
    message = "Task exception was never retrieved"
    record = logging.LogRecord("asyncio", logging.ERROR, "", 0, message, (), None)
    record.exc_info = (type(err), err, None)
    return all(f.filter(record) for f in logger.filters)


def test_after_a_failed_save_only_the_failed_writers_reports_are_dropped(asyncio_logger):
    """Once a save has failed, orbax's leftover writers report at exit (asyncio's "exception was never
    retrieved", "Event loop is closed", an un-run fragment writer's "never awaited"): those go, so the CLI's
    one-line error stays one line; another coroutine's warning and other errors still show."""

    def never_run(name):
        async def coroutine():
            pass

        coroutine.__qualname__ = name
        coroutine()  # made, never awaited: Python warns when it is collected

    def warnings_of(name):
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("default")
            checkpoint._quiet_failed_orbax_tasks()
            never_run(name)
            gc.collect()
        return [str(w.message) for w in seen if issubclass(w.category, RuntimeWarning)]

    assert warnings_of("_write_array.<locals>.write_fragment") == []
    assert warnings_of("some_other_task") == ["coroutine 'some_other_task' was never awaited"]
    assert not shown(asyncio_logger, OSError(28, "No space left on device"))
    assert shown(asyncio_logger, ValueError("a bug"))


def test_after_a_failed_read_only_the_failed_readers_reports_are_dropped(asyncio_logger, monkeypatch):
    """After a restore of damaged files fails, its other read tasks are reported when collected (asyncio's
    "never retrieved", Python's "Exception ignored in" a closed read coroutine): those go; other errors and
    other unraisables still show."""
    seen = []
    monkeypatch.setattr(sys, "unraisablehook", seen.append)
    checkpoint._quiet_failed_orbax_tasks(reads=True)
    read = Exception("Encountered error while reading array index: (slice(0, 4, 1),).")
    assert not shown(asyncio_logger, read)
    assert shown(asyncio_logger, ValueError("a bug"))
    unraisable = types.SimpleNamespace(exc_value=read)
    other = types.SimpleNamespace(exc_value=ValueError("a bug"))
    sys.unraisablehook(unraisable)
    sys.unraisablehook(other)
    assert seen == [other]
