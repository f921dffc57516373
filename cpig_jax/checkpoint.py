"""Checkpoints of the full training state (learner, replay buffer, optimiser states, EMA codebook, PRNG keys).

Layout: `<run>/checkpoints/step_<env steps>/` holds two orbax items, `state` (the TrainState with typed
PRNG keys stored as their raw key data) and `meta` (JSON: what the state is for, the shape and dtype of
every leaf, and a checksum of its bytes).

Why it is safe to resume from whatever `latest` returns:
- orbax writes a checkpoint under a temporary name and renames it when complete, and `latest` only
  matches the final `step_<N>` names, so a crash mid-save leaves nothing that resume would pick;
- older checkpoints are deleted only after the new one is complete;
- `restore` refuses (CheckpointError) a checkpoint written for another env, algorithm, config or set of
  shapes, or whose bytes do not hash to the stored checksum, before anything is written.
"""

from __future__ import annotations

import hashlib
import math
import re
import shutil
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

FORMAT = 1
_STEP_DIR = re.compile(r"^step_(\d+)$")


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
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    if not path.exists():  # the same step saved twice (e.g. a signal right after a periodic save)
        checkpointer = ocp.Checkpointer(ocp.CompositeCheckpointHandler())
        try:
            checkpointer.save(
                path.absolute(),
                args=ocp.args.Composite(state=ocp.args.StandardSave(saveable), meta=ocp.args.JsonSave(meta)),
            )
        finally:
            checkpointer.close()
    _prune(ckpt_dir, keep=path)
    return path


def _prune(ckpt_dir: Path, keep: Path) -> None:
    """Older checkpoints and leftovers of interrupted saves (orbax temporaries named step_<N>.orbax-...)."""
    for entry in ckpt_dir.iterdir():
        if entry != keep and entry.name.startswith("step_") and entry.is_dir():
            shutil.rmtree(entry, ignore_errors=True)


def read_meta(path: Path) -> dict[str, Any]:
    checkpointer = ocp.Checkpointer(ocp.CompositeCheckpointHandler())
    try:
        meta = checkpointer.restore(
            path.absolute(), args=ocp.args.Composite(meta=ocp.args.JsonRestore())
        ).meta
    except Exception as err:  # orbax/tensorstore raise many types for a damaged directory
        raise CheckpointError(
            f"{path}: unreadable checkpoint metadata ({_one_line(err)}); refusing to resume"
        ) from None
    finally:
        checkpointer.close()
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
    for saved, here in zip(meta["leaves"], describe(template), strict=False):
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
    return from_saveable(saveable, template, meta["key_impl"]), meta


def _restore_arrays(path: Path, abstract: Any | None) -> Any:
    checkpointer = ocp.Checkpointer(ocp.CompositeCheckpointHandler())
    try:
        item = ocp.args.StandardRestore(abstract) if abstract is not None else ocp.args.StandardRestore()
        return checkpointer.restore(path.absolute(), args=ocp.args.Composite(state=item)).state
    except Exception as err:
        raise CheckpointError(
            f"{path}: cannot read the saved state ({_one_line(err)}); refusing to resume"
        ) from None
    finally:
        checkpointer.close()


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
