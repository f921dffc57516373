"""Runs (seed x sweep point) sharded across devices: the outermost layer of the transform stack.

Every TrainState leaf carries the run axis first (the trainer vmaps over it), and runs never talk to each
other, so splitting that axis over a 1-D mesh ("runs") is pure data parallelism: each device computes its
own runs with no collectives (but one: HATD3's delayed-update predicate, equal in every run, is ANDed over
them, `algos.base.in_lockstep`, a one-scalar all-reduce per update), and seed i gives the same numbers on 1
or N devices up to float rounding of a different per-device batch size.

- `run_mesh(n_devices)`: a Mesh over the first `n_devices` local devices.
- `shard_runs(tree, mesh)`: put a pytree's run axis on the mesh (scalars replicated).
- `sharded_trainer(trainer, mesh)`: the same Trainer whose `init_batch` / `train_chunk_batch` take and
  return run-sharded state (the state is still donated).

Several processes (hosts): `initialize_multihost(...)` (= `jax.distributed.initialize`) in every process
before anything else touches JAX, then `run_mesh(devices=jax.devices())` over all processes' devices. The
jitted chunk is unchanged. Every process builds the same full host values (keys, hparams: they are cheap)
and `shard_runs` puts each process's shards on its own devices; `gather_runs` brings metrics (or any
run-sharded tree) back whole to every process (`process_allgather`). Tested with 2 processes x 2 CPU devices
on one machine (tests/core/test_multihost.py); `run.py` itself is single-process (its checkpoints and outputs
are written by one process from fully addressable arrays), so a multi-host run is driven by a script like that
test's worker for now.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from cpig_jax.algos.base import run_vmap
from cpig_jax.core.trainer import Trainer, learn_is_static

RUN_AXIS = "runs"


def run_mesh(n_devices: int | None = None, *, devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh named "runs" over the first `n_devices` of `devices` (default: all local devices)."""
    available = list(jax.local_devices() if devices is None else devices)
    n = len(available) if n_devices is None else n_devices
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n_devices={n_devices!r}: must be an integer >= 1")
    if n > len(available):
        kind = available[0].platform if available else "jax"
        raise ValueError(f"n_devices={n}: only {len(available)} {kind} device(s) available")
    return Mesh(available[:n], (RUN_AXIS,))


def check_runs_divisible(n_runs: int, n_devices: int) -> None:
    """ValueError naming the numbers and the counts that would work, unless n_devices divides n_runs.

    Checked on the host before anything is traced: a jit with an uneven sharding fails later and less
    clearly, and padding with dummy runs would waste a device's share of work silently.
    """
    if n_runs % n_devices == 0:
        return
    fits = [d for d in range(1, n_devices + 1) if n_runs % d == 0]
    lower = n_runs - n_runs % n_devices
    more = [lower + n_devices] + ([lower] if lower else [])
    raise ValueError(
        f"{n_runs} runs (seeds x sweep points) cannot be split evenly over {n_devices} devices; "
        f"use {' or '.join(map(str, fits[::-1]))} {'device' if fits == [1] else 'devices'}, "
        f"or {' or '.join(map(str, more))} runs"
    )


def run_sharding(mesh: Mesh) -> NamedSharding:
    """The leading (run) axis split over the mesh, every other axis whole on each device."""
    return NamedSharding(mesh, PartitionSpec(RUN_AXIS))


def spans_processes(mesh: Mesh) -> bool:
    """True when some of the mesh's devices belong to other processes (a multi-host mesh)."""
    return any(d.process_index != jax.process_index() for d in mesh.devices.flat)


def _put(x: Any, sharding: NamedSharding, multiprocess: bool) -> jax.Array:
    if not multiprocess:
        return jax.device_put(x, sharding)
    # Onto devices of other processes device_put takes host values only (the same in every process), and
    # typed PRNG keys travel as their raw key data.
    if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        data = jax.device_put(np.asarray(jax.random.key_data(x)), sharding)
        return jax.jit(
            lambda d: jax.random.wrap_key_data(d, impl=jax.random.key_impl(x)), out_shardings=sharding
        )(data)
    return jax.device_put(np.asarray(x), sharding)


def shard_runs(tree: Any, mesh: Mesh) -> Any:
    """Every leaf's leading (run) axis sharded over `mesh`; 0-d leaves (no run axis) replicated.

    On a mesh spanning several processes every process must pass the same values.
    """
    leaves = jax.tree.leaves(tree)
    sizes = {x.shape[0] for x in leaves if x.ndim > 0}
    if len(sizes) > 1:
        raise ValueError(f"leaves disagree on the number of runs (leading axis sizes {sorted(sizes)})")
    if sizes:
        check_runs_divisible(sizes.pop(), mesh.size)
    sharded, replicated = run_sharding(mesh), NamedSharding(mesh, PartitionSpec())
    multi = spans_processes(mesh)
    return jax.tree.map(lambda x: _put(x, sharded if x.ndim > 0 else replicated, multi), tree)


def gather_runs(tree: Any) -> Any:
    """A run-sharded tree as whole host (numpy) arrays, in every process; typed keys as their key data."""
    raw = jax.tree.map(
        lambda x: jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x, tree
    )
    if all(x.is_fully_addressable for x in jax.tree.leaves(raw)):
        return jax.device_get(raw)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(raw, tiled=True)


def initialize_multihost(coordinator_address: str, num_processes: int, process_id: int) -> None:
    """`jax.distributed.initialize`, checked first: call in every process before anything else uses JAX."""
    if not isinstance(num_processes, int) or num_processes < 1:
        raise ValueError(f"num_processes={num_processes!r}: must be an integer >= 1")
    if not isinstance(process_id, int) or not 0 <= process_id < num_processes:
        raise ValueError(f"process_id={process_id!r}: must be an integer in [0, {num_processes})")
    jax.distributed.initialize(
        coordinator_address=coordinator_address, num_processes=num_processes, process_id=process_id
    )


def sharded_trainer(trainer: Trainer, mesh: Mesh) -> Trainer:
    """`trainer` with `init_batch` / `train_chunk_batch` whose inputs and outputs are run-sharded on `mesh`.

    Built from the trainer's per-run `init` / `train_chunk`, so `make_trainer` itself is untouched. Fixing
    out_shardings keeps the state on the mesh chunk after chunk (otherwise XLA may pick another layout and
    the next call would reshard, breaking donation); in_shardings moves an unsharded state (a fresh or
    restored one) onto the mesh on the first call. Every input and output leaf has the run axis first
    (vmap's outputs always do), so one sharding covers the whole pytree.
    """
    runs = run_sharding(mesh)
    init_jit = jax.jit(run_vmap(trainer.init), in_shardings=runs, out_shardings=runs)
    # the state, and (where it is traced) `learn`, one value for all
    static = learn_is_static(trainer.config)
    chunk_jit = jax.jit(
        run_vmap(trainer.train_chunk, in_axes=(0, None)),
        static_argnums=(1,) if static else (),
        donate_argnums=0,
        in_shardings=runs if static else (runs, NamedSharding(mesh, PartitionSpec())),
        out_shardings=runs,
    )

    def checked(fn):
        @functools.wraps(fn)
        def call(first, *rest):
            check_runs_divisible(jax.tree.leaves(first)[0].shape[0], mesh.size)
            return fn(first, *rest)

        return call

    return trainer._replace(init_batch=checked(init_jit), train_chunk_batch=checked(chunk_jit))


__all__ = [
    "RUN_AXIS",
    "run_mesh",
    "check_runs_divisible",
    "run_sharding",
    "spans_processes",
    "shard_runs",
    "gather_runs",
    "initialize_multihost",
    "sharded_trainer",
]
