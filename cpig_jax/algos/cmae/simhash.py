"""SimHash visitation counts over low-dimensional projections of the state (CMAE's restricted spaces).

SimHash (Tang et al., "#Exploration", NeurIPS 2017) maps a continuous state s to the k-bit code
sign(A g(s)) with a fixed Gaussian matrix A, so that nearby states share a code and counts become
meaningful in a continuous space; the counts live in a fixed-size table indexed by the code. CMAE (Liu et
al., ICML 2021) counts visits in several restricted spaces, each a subset of the state dimensions; here
every restricted space (a "projection") gets its own SimHash over its own dimensions, so two states that
differ only along the dimensions a projection ignores share that projection's cell.

Choices (docs/algorithms.md): g(s) = (s_p / scale, 1), i.e. the code of projection p is
sign(A_p s_p / scale + b_p) with A_p, b_p standard Gaussian. Tang's g without the constant 1 gives
hyperplanes through the origin, which split a 1-D projection into only 2 cells; the offset b makes the
cells an arrangement of k affine hyperplanes, which split a d-dimensional projection into at most
sum_{i<=d} C(k, i) cells (`reachable_cells`), the number the normalised entropy divides by.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

MAX_BITS = 20  # a count table of 2^20 cells per projection is the largest we allow


@struct.dataclass
class SimHash:
    """Fixed hash parameters of P projections of the state, each of at most D dimensions and k bits."""

    dims: jax.Array  # [P, D] int32: state indices of each projection, padded with 0
    matrix: jax.Array  # [P, k, D] float32: Gaussian A_p, zero in the padded columns
    offset: jax.Array  # [P, k] float32: Gaussian b_p
    n_cells: jax.Array  # [P] float32: cells reachable by projection p, min(2^k, sum_{i<=d_p} C(k, i))
    scale: float = struct.field(pytree_node=False, default=1.0)  # states are divided by it before hashing

    @property
    def n_projections(self) -> int:
        return self.dims.shape[0]

    @property
    def n_bits(self) -> int:
        return self.matrix.shape[1]

    @property
    def table_size(self) -> int:
        return 2**self.n_bits


def reachable_cells(n_bits: int, n_dims: int) -> int:
    """Regions of R^d cut by k affine hyperplanes in general position, sum_{i<=d} C(k, i), capped at 2^k."""
    return min(2**n_bits, sum(math.comb(n_bits, i) for i in range(min(n_dims, n_bits) + 1)))


def default_projections(state_dim: int) -> tuple[tuple[int, ...], ...]:
    """CMAE's level-1 and level-2 restricted spaces, kept linear in state_dim: every single dimension, then
    every consecutive pair (2i, 2i+1) (choice: MPE stores its 2-D positions and velocities as such pairs)."""
    singles = tuple((i,) for i in range(state_dim))
    pairs = tuple((i, i + 1) for i in range(0, state_dim - 1, 2))
    return singles + pairs


def make_simhash(
    projections: Sequence[Sequence[int]], state_dim: int, n_bits: int, key: jax.Array, scale: float = 1.0
) -> SimHash:
    """Draw the fixed Gaussian hash of every projection (a tuple of distinct state indices)."""
    if isinstance(n_bits, bool) or not isinstance(n_bits, int) or not 1 <= n_bits <= MAX_BITS:
        raise ValueError(f"n_bits={n_bits!r}: must be an integer in [1, {MAX_BITS}]")
    if not scale > 0:
        raise ValueError(f"scale={scale!r}: must be > 0")
    if not projections:
        raise ValueError("projections: need at least one")
    for p in projections:
        if not p or len(set(p)) != len(p) or not all(0 <= i < state_dim for i in p):
            raise ValueError(
                f"projection {tuple(p)!r}: must be distinct state indices in [0, {state_dim}) (state_dim)"
            )
    width = max(len(p) for p in projections)
    dims = np.zeros((len(projections), width), np.int32)
    valid = np.zeros((len(projections), width), np.float32)
    for row, p in enumerate(projections):
        dims[row, : len(p)] = p
        valid[row, : len(p)] = 1.0
    matrix_key, offset_key = jax.random.split(key)
    matrix = jax.random.normal(matrix_key, (len(projections), n_bits, width)) * valid[:, None, :]
    offset = jax.random.normal(offset_key, (len(projections), n_bits))
    n_cells = np.array([reachable_cells(n_bits, len(p)) for p in projections], np.float32)
    return SimHash(jnp.asarray(dims), matrix, offset, jnp.asarray(n_cells), float(scale))


def bits_to_code(bits: jax.Array) -> jax.Array:
    """[..., k] bools -> [...] int32, bit j weighted 2^j."""
    return jnp.sum(bits.astype(jnp.int32) << jnp.arange(bits.shape[-1], dtype=jnp.int32), axis=-1)


def code_to_bits(code: jax.Array, n_bits: int) -> jax.Array:
    """[...] int32 -> [..., k] bools (inverse of `bits_to_code`)."""
    return ((code[..., None] >> jnp.arange(n_bits, dtype=jnp.int32)) & 1).astype(bool)


def codes(hasher: SimHash, states: jax.Array) -> jax.Array:
    """SimHash cell of every projection: states [..., state_dim] -> [..., P] int32 in [0, 2^k)."""
    x = jnp.take(states, hasher.dims, axis=-1) / hasher.scale  # [..., P, D]
    pre = jnp.einsum("pkd,...pd->...pk", hasher.matrix, x) + hasher.offset
    return bits_to_code(pre > 0)


def code_in(hasher: SimHash, states: jax.Array, projection: jax.Array) -> jax.Array:
    """The cell of one projection per state: states [..., state_dim], projection [...] int -> [...] int32."""
    projection = jnp.broadcast_to(projection, states.shape[:-1])
    x = jnp.take_along_axis(states, hasher.dims[projection], axis=-1) / hasher.scale  # [..., D]
    pre = jnp.einsum("...kd,...d->...k", hasher.matrix[projection], x) + hasher.offset[projection]
    return bits_to_code(pre > 0)


def init_counts(hasher: SimHash) -> jax.Array:
    """[P, 2^k] int32 visit counts, all zero."""
    return jnp.zeros((hasher.n_projections, hasher.table_size), jnp.int32)


def add_counts(counts: jax.Array, cell_codes: jax.Array) -> jax.Array:
    """Add one visit per row of `cell_codes` [N, P] (from `codes`) to every projection's table."""
    rows = jnp.broadcast_to(jnp.arange(counts.shape[0]), cell_codes.shape)
    return counts.at[rows, cell_codes].add(1)


def distinct_cells(counts: jax.Array) -> jax.Array:
    """[P] int32: cells visited at least once, per projection."""
    return jnp.sum(counts > 0, axis=-1)
