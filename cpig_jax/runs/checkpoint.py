"""Checkpoints of the full training state (learner, replay buffer, optimiser states, EMA codebook, PRNG keys).

Layout: `<run>/checkpoints/step_<env steps>/` holds two orbax items, `state` (the TrainState with typed
PRNG keys stored as their raw key data) and `meta` (JSON: what the state is for, the shape and dtype of
every leaf, and a checksum of its bytes).

Why it is safe to resume from whatever `latest` returns:
- orbax writes a checkpoint under a temporary name and renames it when complete, and `latest` only
  matches the final `step_<N>` names, so a crash mid-save leaves nothing that resume would pick;
- older checkpoints are deleted only after the new one is complete;
- `restore` refuses (CheckpointError) a checkpoint written for another env, algorithm, config or set of
  shapes, or whose bytes do not hash to the stored checksum, before anything is written. The one shape
  that may differ is the replay buffer's slot count, which follows the run's length
  (`Config.replay_capacity`): a buffer that never wrapped is resized to the template's, exactly.

A save that fails to write (disk full, permissions, I/O error) removes what it wrote and raises
`outputs.WriteError`, one line with the space the state needs and the space free; orbax's own reports of
the failure (tracebacks from its writer threads on stderr) are held back, since that line says it all.
A restore that fails to read (damaged files) is one CheckpointError line in the same way.
"""

from __future__ import annotations

import contextlib
import functools
import gc
import hashlib
import logging
import math
import os
import re
import shutil
import sys
import threading
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from cpig_jax.core import buffer as replay
from cpig_jax.runs.outputs import WriteError, free_bytes, human_bytes

FORMAT = 1
_STEP_DIR = re.compile(r"^step_(\d+)$")
# How tensorstore (inside orbax) reports an OS error: "...: No space left on device [os_error_code='28']"
_OS_ERROR = re.compile(r"os_error_code='(\d+)'")
_WRITE_FAILURES = ("RESOURCE_EXHAUSTED", "PERMISSION_DENIED", "DATA_LOSS", "No space left on device")
_READ_FAILURES = ("DATA_LOSS", "Error reading", "Error decoding", "Error opening", "error while reading")


class CheckpointError(Exception):
    """A checkpoint that cannot be used: unreadable, corrupt, or written for another run."""


def is_key(x: Any) -> bool:
    return jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _key_impl(state: Any) -> str | None:
    keys = [x for x in jax.tree.leaves(state) if is_key(x)]
    return str(jax.random.key_impl(keys[0])) if keys else None


def to_saveable(state: Any) -> dict[str, Any]:
    """The state as a flat {leaf index: array} mapping that orbax can store.

    Typed PRNG keys become their uint32 key data, and empty leaves (orbax refuses zero-size arrays) are
    left out: `from_saveable` rebuilds them from the template. Indices rather than pytree paths name the
    entries because orbax gives '.' and '/' in names a meaning of its own; `meta["leaves"]` maps them.
    """
    leaves = jax.tree.leaves(state)
    return {_name(i): jax.random.key_data(x) if is_key(x) else x for i, x in enumerate(leaves) if x.size}


def from_saveable(saveable: dict[str, Any], template: Any, key_impl: str | None) -> Any:
    """Inverse of to_saveable, for a template of abstract shapes (jax.eval_shape of the initial state)."""
    leaves, treedef = jax.tree.flatten(template)
    out = []
    for i, t in enumerate(leaves):
        stored = _stored_shape(t)
        data = saveable[_name(i)] if math.prod(t.shape) else jnp.zeros(stored.shape, stored.dtype)
        out.append(jax.random.wrap_key_data(data, impl=key_impl) if is_key(t) else data)
    return jax.tree.unflatten(treedef, out)


def _stored_shape(t: Any) -> jax.ShapeDtypeStruct:
    """Shape and dtype of a leaf as stored (key data for a typed key)."""
    return jax.eval_shape(jax.random.key_data, t) if is_key(t) else jax.ShapeDtypeStruct(t.shape, t.dtype)


def _abstract_saveable(template: Any) -> dict[str, jax.ShapeDtypeStruct]:
    """What to_saveable gives for a state shaped like `template`, as restore targets on the first device."""
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    targets = {}
    for i, t in enumerate(jax.tree.leaves(template)):
        if math.prod(t.shape):
            stored = _stored_shape(t)
            targets[_name(i)] = jax.ShapeDtypeStruct(stored.shape, stored.dtype, sharding=device)
    return targets


def _name(index: int) -> str:
    return f"leaf_{index:05d}"


def describe(tree: Any) -> list[list]:
    """[path, shape, dtype] of every leaf (of a state or of its abstract shapes)."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return [[jax.tree_util.keystr(path), list(x.shape), str(x.dtype)] for path, x in leaves]


def checksum(saveable: dict[str, Any]) -> str:
    """A hash of every stored byte, with names, shapes and dtypes: damage that still decodes is caught."""
    digest = hashlib.blake2b(digest_size=16)
    for name, leaf in sorted(saveable.items()):
        array = np.ascontiguousarray(np.asarray(leaf))
        digest.update(f"{name}{array.shape}{array.dtype.str}".encode())
        digest.update(array.view(np.uint8).reshape(-1).data)
    return digest.hexdigest()


def step_of(path: Path) -> int:
    match = _STEP_DIR.match(path.name)
    if not match:
        raise ValueError(f"not a checkpoint directory: {path}")
    return int(match.group(1))


def latest(ckpt_dir: Path) -> Path | None:
    """The newest complete checkpoint, or None. Temporary (in-progress) directories never match."""
    if not ckpt_dir.is_dir():
        return None
    done = [p for p in ckpt_dir.iterdir() if p.is_dir() and _STEP_DIR.match(p.name)]
    return max(done, key=step_of, default=None)


def save(ckpt_dir: Path, step: int, state: Any, identity: dict[str, Any], extra: dict[str, Any]) -> Path:
    """Write `state` as checkpoint `step`, then delete older ones (only once the new one is complete).

    `identity` must match on restore; `extra` (e.g. wall time) is stored and returned as is.
    """
    path = ckpt_dir / f"step_{step}"
    saveable = to_saveable(state)
    meta = {
        "format": FORMAT,
        "step": step,
        "identity": identity,
        "leaves": describe(state),
        "key_impl": _key_impl(state),
        "checksum": checksum(saveable),
        **extra,
    }
    if not path.exists():  # the same step saved twice (e.g. a signal right after a periodic save)
        failure = _write(ckpt_dir, path, saveable, meta)
        if failure is not None:
            _remove_partial(ckpt_dir, step)
            raise WriteError(
                f"cannot write the checkpoint at env step {step} to {path}: {failure} "
                f"(needs about {human_bytes(state_bytes(saveable))}, the state's bytes; "
                f"{human_bytes(free_bytes(ckpt_dir) or 0)} free there); the partial checkpoint was removed"
            )
    _prune(ckpt_dir, keep=path)
    return path


def _write(ckpt_dir: Path, path: Path, saveable: dict[str, Any], meta: dict[str, Any]) -> str | None:
    """Save with orbax; None when done, the reason (one line) when the filesystem refused a write.

    Other errors propagate. stderr is held meanwhile (`_held_stderr`) and shown unless the write failed;
    after a failure the failed writer tasks are collected while it is still held, so that asyncio's
    "Task exception was never retrieved" reports of them go with the rest."""
    held, failure = _Held(), None
    try:
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        with _held_stderr(held):
            checkpointer = ocp.Checkpointer(ocp.CompositeCheckpointHandler())
            try:
                args = ocp.args.Composite(state=ocp.args.StandardSave(saveable), meta=ocp.args.JsonSave(meta))
                checkpointer.save(path.absolute(), args=args)
            except Exception as err:
                if not is_write_failure(err):
                    raise
                failure = write_failure_reason(err)
            finally:
                checkpointer.close()
            if failure is not None:
                _quiet_failed_orbax_tasks()
                del checkpointer
                gc.collect()
                held.wait_quiet()
    except OSError as err:  # mkdir
        failure = write_failure_reason(err)
    except Exception:
        held.release()
        _remove_partial(ckpt_dir, step_of(path))
        raise
    if failure is None:
        held.release()  # saved: whatever orbax printed goes to stderr after all
    return failure


class _FailedOrbaxTasks(logging.Filter):
    """Drops asyncio's "Task/Future exception was never retrieved" reports of orbax tasks that failed to
    write (they come when the tasks are collected, which may be at exit, after the one-line message) and,
    once a read has failed, of tasks that failed to read (`is_read_failure`)."""

    def __init__(self) -> None:
        super().__init__()
        self.reads = False

    def filter(self, record: logging.LogRecord) -> bool:
        if not str(record.msg).split("\n", 1)[0].endswith("exception was never retrieved"):
            return True
        err = record.exc_info[1] if record.exc_info else None
        return not (err is not None and (is_write_failure(err) or (self.reads and is_read_failure(err))))


def _quiet_failed_orbax_tasks(reads: bool = False) -> None:
    """After a failed save (or, with `reads`, a failed restore), for the rest of the process: orbax's tasks
    keep failing in the background for a while (tensorstore calls back into event loops orbax has closed:
    "RuntimeError: Event loop is closed", printed through sys.excepthook), and asyncio reports their
    exceptions when it collects them; a writer whose fragments' coroutines were made but never run (their
    event loop gone) leaves Python's "coroutine '..write_fragment' was never awaited" warning for when they
    are collected, at exit; after a failed read, its other read coroutines are closed when collected and
    Python prints their errors ("Exception ignored in: <coroutine ... _read_array_index_and_device_put>",
    through sys.unraisablehook). Those reports are dropped; any other error or warning is printed as
    before."""
    logger = logging.getLogger("asyncio")
    tasks = next((f for f in logger.filters if isinstance(f, _FailedOrbaxTasks)), None)
    if tasks is None:  # the first failure: what every failure needs
        tasks = _FailedOrbaxTasks()
        logger.addFilter(tasks)
        warnings.filterwarnings(
            "ignore", message=r"coroutine '[\w.<>]*write_fragment' was never awaited", category=RuntimeWarning
        )
        previous = sys.excepthook

        def excepthook(kind: type[BaseException], value: BaseException, tb: Any) -> None:
            if isinstance(value, RuntimeError) and str(value) == "Event loop is closed":
                return
            previous(kind, value, tb)

        sys.excepthook = excepthook
    if reads and not tasks.reads:  # the first failed read: what only reads need
        tasks.reads = True
        previous_unraisable = sys.unraisablehook

        def unraisablehook(unraisable: Any) -> None:  # a read coroutine closed when collected
            if unraisable.exc_value is None or not is_read_failure(unraisable.exc_value):
                previous_unraisable(unraisable)

        sys.unraisablehook = unraisablehook


def state_bytes(saveable: dict[str, Any]) -> int:
    """Bytes of the arrays a checkpoint stores (orbax compresses, so what it writes is at most about this)."""
    return sum(int(x.size) * np.dtype(x.dtype).itemsize for x in saveable.values())


def is_write_failure(err: BaseException) -> bool:
    """Whether a save failed because the filesystem refused a write (not a bug in what was saved)."""
    text = str(err)
    return isinstance(err, OSError) or bool(_OS_ERROR.search(text)) or any(w in text for w in _WRITE_FAILURES)


def is_read_failure(err: BaseException) -> bool:
    """Whether an orbax task's error is tensorstore's report of a read it could not make or decode."""
    return any(w in str(err) for w in _READ_FAILURES)


def write_failure_reason(err: BaseException) -> str:
    """The OS's words for why a save failed ("No space left on device"), else orbax's message, one line."""
    if isinstance(err, OSError) and err.strerror:
        return err.strerror
    code = _OS_ERROR.search(str(err))
    return os.strerror(int(code.group(1))) if code else _one_line(err)


def _remove_partial(ckpt_dir: Path, step: int) -> None:
    """What a failed save of `step` left: orbax's temporaries (step_<N>.orbax-...) and step_<N> itself."""
    if not ckpt_dir.is_dir():
        return
    for entry in ckpt_dir.iterdir():
        if entry.name == f"step_{step}" or entry.name.startswith(f"step_{step}."):
            shutil.rmtree(entry, ignore_errors=True)


class _Held:
    def __init__(self) -> None:
        self.chunks: list[bytes] = []
        self.last = time.monotonic()  # when the last bytes came

    def wait_quiet(self, quiet_s: float = 0.5, at_most_s: float = 5.0) -> None:
        """Until nothing has come for `quiet_s` (orbax's writer threads finishing), at most `at_most_s`."""
        start = time.monotonic()
        while time.monotonic() - self.last < quiet_s and time.monotonic() - start < at_most_s:
            time.sleep(0.05)

    def release(self) -> None:
        """Write what was held to the real stderr (after a successful save)."""
        data = b"".join(self.chunks)
        self.chunks.clear()
        if data:
            try:
                os.write(sys.stderr.fileno(), data)
            except (OSError, ValueError):
                pass


@contextlib.contextmanager
def _held_stderr(held: _Held) -> Iterator[None]:
    """File descriptor 2 goes into `held` (a pipe a thread drains) while orbax writes: its writer threads
    print tracebacks and log errors there when a write fails. The caller releases them on success."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):
        yield  # no usable fd 2: nothing to hold back
        return
    read_end, write_end = os.pipe()

    def drain() -> None:
        while data := os.read(read_end, 1 << 16):
            held.chunks.append(data)
            held.last = time.monotonic()

    reader = threading.Thread(target=drain, name="cpig-held-stderr", daemon=True)
    reader.start()
    os.dup2(write_end, 2)
    os.close(write_end)
    try:
        yield
    finally:
        try:
            sys.stderr.flush()
        except (OSError, ValueError):
            pass
        os.dup2(saved, 2)  # closes the pipe's last write end: the reader sees its end
        os.close(saved)
        reader.join(timeout=10)
        if not reader.is_alive():
            os.close(read_end)


def _prune(ckpt_dir: Path, keep: Path) -> None:
    """Older checkpoints and leftovers of interrupted saves (orbax temporaries named step_<N>.orbax-...)."""
    for entry in ckpt_dir.iterdir():
        if entry != keep and entry.name.startswith("step_") and entry.is_dir():
            shutil.rmtree(entry, ignore_errors=True)


def read_meta(path: Path) -> dict[str, Any]:
    try:
        meta = _orbax_restore(path, ocp.args.Composite(meta=ocp.args.JsonRestore())).meta
    except _ReadFailure as err:  # orbax/tensorstore raise many types for a damaged directory
        raise CheckpointError(f"{path}: unreadable checkpoint metadata ({err}); refusing to resume") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a cpig_jax checkpoint of format {FORMAT}; refusing to resume")
    return meta


def restore(path: Path, template: Any, identity: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
    """The state saved at `path`, shaped like `template` (abstract shapes of a fresh state), and its meta.

    Raises CheckpointError, naming what differs, for another run's checkpoint or damaged bytes.
    """
    meta = read_meta(path)
    difference = _first_difference(meta.get("identity"), identity)
    if difference:
        where, saved, here = difference
        raise CheckpointError(
            f"{path} was written for {where}={saved!r} but this run has {where}={here!r}; refusing to resume"
        )
    wanted, (template, resized) = template, _as_stored(meta, template)
    for saved, here in zip(meta["leaves"], describe(template), strict=False):
        if saved[0] != here[0]:
            raise CheckpointError(
                f"{path}: the checkpoint's state has leaf {saved[0]} where this run's has {here[0]} (a state "
                "of another layout, e.g. written before parameters were stored as flat vectors); refusing "
                "to resume"
            )
        if saved != here:
            raise CheckpointError(
                f"{path}: state leaf {here[0]} is {saved[1]} {saved[2]} in the checkpoint but "
                f"{here[1]} {here[2]} in this run; refusing to resume"
            )
    if len(meta["leaves"]) != len(describe(template)):
        raise CheckpointError(
            f"{path}: the checkpoint has {len(meta['leaves'])} state leaves, this run "
            f"{len(describe(template))}; refusing to resume"
        )
    targets = _abstract_saveable(template)
    saveable = _restore_arrays(path, targets)
    if saveable.keys() != targets.keys() or checksum(saveable) != meta["checksum"]:
        raise CheckpointError(
            f"{path}: the state's bytes do not match their checksum (corrupt); refusing to resume"
        )
    state = from_saveable(saveable, template, meta["key_impl"])
    if resized is None:
        return state, meta
    capacity, side = wanted.buffer.global_state.shape[1], wanted.buffer.final_state.shape[1]
    if not replay.never_wrapped(state.buffer, capacity, side):
        raise CheckpointError(
            f"{path}: its replay buffer ({resized[0]} slots per env) has wrapped, so it cannot become this "
            f"run's {capacity} slots per env; refusing to resume"
        )
    to_wanted = functools.partial(replay.resize, capacity=capacity, side=side)
    state = state.replace(buffer=jax.jit(jax.vmap(to_wanted))(state.buffer))
    return state, {**meta, "buffer_resized": list(resized)}


def _as_stored(meta: dict[str, Any], template: Any) -> tuple[Any, tuple[int, int] | None]:
    """The template with its replay buffer (a `buffer` attribute of [runs, ...] BufferState leaves) in the
    checkpoint's slot count, and (stored, wanted) slots per env, where only that differs; else unchanged.

    The buffer's slot count follows the run's length (`Config.replay_capacity`), which --steps may change
    on resume; `restore` then resizes the restored buffer to the template's, exactly (`buffer.resize`)."""
    buf = getattr(template, "buffer", None)
    if not isinstance(buf, replay.BufferState):
        return template, None
    shapes = {entry[0]: entry[1] for entry in meta.get("leaves", [])}
    slots, side = shapes.get(".buffer.global_state"), shapes.get(".buffer.final_state")
    if not (isinstance(slots, list) and isinstance(side, list) and len(slots) == len(side) == 4):
        return template, None
    here = (buf.global_state.shape[1], buf.final_state.shape[1])
    if (slots[1], side[1]) == here or min(slots[1], side[1]) < 1:
        return template, None
    to_stored = functools.partial(replay.resize, capacity=int(slots[1]), side=int(side[1]))
    stored = jax.eval_shape(jax.vmap(to_stored), buf)
    return template.replace(buffer=stored), (int(slots[1]), here[0])


def _restore_arrays(path: Path, abstract: Any | None) -> Any:
    item = ocp.args.StandardRestore(abstract) if abstract is not None else ocp.args.StandardRestore()
    try:
        return _orbax_restore(path, ocp.args.Composite(state=item)).state
    except _ReadFailure as err:
        raise CheckpointError(f"{path}: cannot read the saved state ({err}); refusing to resume") from None


class _ReadFailure(Exception):
    """orbax could not read a checkpoint item; the message is orbax's error, one line."""


def _orbax_restore(path: Path, args: Any) -> Any:
    """orbax's restore of `args` from `path`, or _ReadFailure with its error in one line.

    As for a failed save (`_write`), stderr is held meanwhile: after a read of damaged bytes fails,
    tensorstore's pending reads call back into the event loop orbax has closed and print tracebacks, and
    asyncio reports the failed read tasks when it collects them. Those are dropped, since the caller's
    one-line refusal says it all; on success whatever was printed is shown."""
    held, failure = _Held(), None
    with _held_stderr(held):
        checkpointer = ocp.Checkpointer(ocp.CompositeCheckpointHandler())
        try:
            restored = checkpointer.restore(path.absolute(), args=args)
        except Exception as err:
            failure = _one_line(err)
        finally:
            checkpointer.close()
        if failure is not None:
            _quiet_failed_orbax_tasks(reads=True)
            del checkpointer
            gc.collect()
            held.wait_quiet()
    if failure is not None:
        raise _ReadFailure(failure)
    held.release()
    return restored


def read_arrays(path: Path) -> dict[str, np.ndarray]:
    """Every stored (non-empty) leaf as numpy, keyed by its pytree path, without a template."""
    paths = [entry[0] for entry in read_meta(path)["leaves"]]
    return {paths[int(name.split("_")[1])]: np.asarray(x) for name, x in _restore_arrays(path, None).items()}


def _first_difference(saved: Any, here: Any, where: str = "") -> tuple[str, Any, Any] | None:
    """The first (path, saved value, current value) where two JSON-like values differ, or None."""
    if isinstance(saved, dict) and isinstance(here, dict):
        for key in sorted(set(saved) | set(here)):
            found = _first_difference(saved.get(key), here.get(key), f"{where}.{key}" if where else key)
            if found:
                return found
        return None
    return None if saved == here else (where or "checkpoint", saved, here)


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return f"{type(err).__name__}: {text[:240]}"
