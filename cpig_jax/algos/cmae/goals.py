"""CMAE's exploration pieces (Liu et al., "Cooperative Exploration for Multi-Agent Deep RL", ICML 2021):
the choice of a shared goal from the least-explored restricted space, the intrinsic goal reward, the
schedule of exploration episodes and the goal's network input. Pure functions over SimHash counts
(`cpig_jax.algos.cmae.simhash`); the learner that uses them is `cpig_jax.algos.cmae.learner`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from cpig_jax.algos.cmae import simhash


@struct.dataclass
class Goal:
    """A shared exploration goal: a cell of one restricted space (projection)."""

    projection: jax.Array  # [] int32: index of the restricted space
    cell: jax.Array  # [] int32: its SimHash cell


def normalised_entropy(counts: jax.Array, n_cells: jax.Array) -> jax.Array:
    """CMAE's eta_k = H_k / H_max,k per restricted space: H_k the entropy of the visit distribution
    counts_k / sum(counts_k), H_max,k = log(number of cells of space k). counts: [P, C], n_cells: [P].
    A space with no visits has eta = 1 (nothing is known to be under-explored there)."""
    counts = counts.astype(jnp.float32)
    total = jnp.sum(counts, axis=-1, keepdims=True)
    p = counts / jnp.maximum(total, 1.0)
    entropy = -jnp.sum(jnp.where(p > 0, p * jnp.log(jnp.where(p > 0, p, 1.0)), 0.0), axis=-1)
    eta = entropy / jnp.log(jnp.maximum(n_cells, 2.0))
    return jnp.where(total[..., 0] > 0, eta, 1.0)


def choose_goal(counts: jax.Array, n_cells: jax.Array) -> Goal:
    """CMAE's goal: the restricted space of lowest normalised entropy, and in it the visited cell (count > 0)
    with the fewest visits. Ties go to the lowest index (argmin). Only spaces with at least two visited
    cells are candidates (choice): one where every state so far fell in a single cell (a constant state
    entry, such as MPE's silent communication channels) has entropy 0 but no rarer cell to aim for, its
    only cell being where the agents already are. No candidate: projection 0; before any visit, cell 0."""
    eta = normalised_entropy(counts, n_cells)
    candidate = simhash.distinct_cells(counts) >= 2
    projection = jnp.argmin(jnp.where(candidate, eta, 2.0)).astype(jnp.int32)  # eta <= 1 for candidates
    row = counts[projection]
    cell = jnp.argmin(jnp.where(row > 0, row, jnp.iinfo(jnp.int32).max)).astype(jnp.int32)
    return Goal(projection, cell)


def goal_reward(hasher: simhash.SimHash, reached_state: jax.Array, goal: Goal) -> jax.Array:
    """CMAE's intrinsic reward: 1 where the reached state's cell in the goal's restricted space is the
    goal cell, else 0. reached_state: [..., state_dim], goal fields [...] -> [...] float32."""
    return (simhash.code_in(hasher, reached_state, goal.projection) == goal.cell).astype(jnp.float32)


def explore_probability(env_steps: jax.Array, start: float, end: float, decay_steps: int) -> jax.Array:
    """Probability that an episode is an exploration episode: linear from `start` at step 0 to `end` at
    `decay_steps` env steps, then constant (CMAE anneals its exploration-policy probability over training)."""
    frac = jnp.clip(env_steps.astype(jnp.float32) / max(decay_steps, 1), 0.0, 1.0)
    return start + (end - start) * frac


def goal_features(goal: Goal, n_projections: int, n_bits: int) -> jax.Array:
    """Network input of a goal: one-hot of its projection, then its cell's bits as +-1. [..., P + k]."""
    one_hot = jax.nn.one_hot(goal.projection, n_projections)
    bits = simhash.code_to_bits(goal.cell, n_bits).astype(jnp.float32) * 2.0 - 1.0
    return jnp.concatenate([one_hot, bits], axis=-1)
