"""What a setting is, and the settings every algorithm shares: the leaf the config and the registry build on.

`Setting` declares one config key (default, type, doc, check); the checks below (`positive`, `unit_open`,
...) return what is allowed when a value is not, None when it is. `SharedFields` holds the shared fields of
`cpig_jax.core.config.Config` (env, loop, replay, the common learner rates); `SHARED_TRACED` declares, as
`Setting`s, the shared fields an algorithm may list as traced (`AlgorithmSpec.traced`), with their checks.

This module imports nothing from the package: `cpig_jax.algos.registry` (the algorithms' specs) and
`cpig_jax.core.config` (which looks algorithms up in the registry) both import it, and neither imports the
other back (`tests/test_imports.py`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

REFERENCE_LOSSES = ("reconstruction", "consistency")  # forms of eq. 12 (cpig_jax.algos.cpig.consistency)
SELECTIONS = (
    "argmax",
    "softmax",
)  # candidate-selection rules (cpig_jax.algos.cpig.policies.select_candidate)
# The learners' matmul precision (`matmul_precision`; `cpig_jax.algos.make_algorithm` applies it): JAX's
# default (TF32 tensor cores for float32 on recent NVIDIA GPUs, float32 on CPU), float32 throughout, or
# bfloat16 inputs with float32 accumulation (a choice: the reference implementations use float32/TF32).
MATMUL_PRECISIONS = ("default", "float32", "bfloat16")
UPDATE_METRICS = ("last", "mean")  # which of an iteration's updates give its train metrics


class ConfigError(ValueError):
    """A config field has a value outside its allowed range; the message names field, value and range."""


@dataclasses.dataclass(frozen=True)
class Setting:
    """One setting: a config key with its default, its type (what the CLI coerces strings to)
    and a check returning what is allowed when a value is not (None when it is)."""

    name: str
    default: Any
    type: Any  # int, float, bool, str or tuple[int, ...]
    doc: str
    check: Callable[[Any], str | None] | None = None


# --- checks shared by the settings: each returns what is allowed, or None when fine ---


def positive_int(v: Any) -> str | None:
    ok = isinstance(v, int) and not isinstance(v, bool) and v >= 1
    return None if ok else "must be an integer >= 1"


def positive(v: Any) -> str | None:
    return None if _number(v) and v > 0 else "must be > 0"


def non_negative(v: Any) -> str | None:
    return None if _number(v) and v >= 0 else "must be a number >= 0"


def unit_open(v: Any) -> str | None:
    return None if _number(v) and 0.0 < v < 1.0 else "must lie in (0, 1)"


def unit_closed(v: Any) -> str | None:
    return None if _number(v) and 0.0 <= v <= 1.0 else "must lie in [0, 1]"


def widths(v: Any) -> str | None:
    ok = (
        isinstance(v, tuple)
        and v
        and all(isinstance(x, int) and not isinstance(x, bool) and x >= 1 for x in v)
    )
    return None if ok else "must be a non-empty list of integers >= 1"


def one_of(*allowed: Any) -> Callable[[Any], str | None]:
    def check(v: Any) -> str | None:
        return None if v in allowed else f"allowed: {', '.join(map(str, allowed))}"

    return check


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


@dataclasses.dataclass(frozen=True)
class SharedFields:
    """The settings every algorithm shares: the fields of `cpig_jax.core.config.Config` (which adds the
    selected algorithm's own settings). No algorithm's setting may take one of these names
    (`registry.register`)."""

    # --- what to run ---
    env: str = "navigation"  # registered env name (envs.registered())
    reward: str = "dense"  # "dense" | "sparse"
    algo: str = "cpig"  # a registered algorithm (cpig_jax.algos.registry.names())
    env_options: tuple[
        tuple[str, Any], ...
    ] = ()  # extra keyword options for envs.make, as (key, value) pairs
    seed: int = 0  # first seed; seeds are seed, seed+1, ..., seed+n_seeds-1
    n_seeds: int = 1  # seeds run side by side in one vmapped program
    # --- loop (counts are env steps per seed) ---
    total_steps: int = 2_000_000  # env steps per seed
    n_envs: int = 10  # parallel training envs per seed; one iteration steps each once
    updates_per_step: int = (
        10  # gradient updates per iteration (n_envs keeps Algorithm 1's 1 update per env step)
    )
    # updates of an iteration run per trip of its update loop (lax.scan's `unroll`): the same updates, one
    # straight-line program of this many (a speed choice, docs/running.md: on a GPU one CUDA graph, whose
    # concurrent schedule can overlap one update's steps with the next one's where they are independent);
    # 0: all of them on a GPU, 1 elsewhere (`cpig_jax.core.trainer.update_unroll`)
    update_unroll: int = 0
    # which of an iteration's updates give its train metrics (UPDATE_METRICS; losses, q_mean, ...): "last"
    # (the last update's, so XLA drops the metric code of the others: fewer kernels per update, the same
    # learning) or "mean" (the mean over all of them); either way a chunk's row averages its iterations
    update_metrics: str = "last"
    warmup_steps: int = (
        10_000  # random actions, no updates, until this many env steps (rounded up to a chunk)
    )
    eval_every: int = 1_000  # env steps between evaluations; one jitted chunk per evaluation
    eval_episodes: int = 20  # evaluation episodes (run in parallel), mask on, no exploration noise
    # --- replay ---
    buffer_size: int = 1_000_000  # transitions per seed (split evenly over n_envs)
    batch_size: int = 256  # transitions per gradient update
    history_len: int = 4  # observations per agent history (CPIG's intention encoder reads all of it)
    n_step: int = 1  # TD target length of the algorithms that read the buffer's n-step fields [HARL]
    # --- shared by the learners that use them (an algorithm lists the ones it traces: SHARED_TRACED) ---
    feature_norm: bool = False  # LayerNorm over raw observation / critic inputs of off-policy nets (README)
    actor_lr: float = 5e-4
    critic_lr: float = 5e-4
    gamma: float = 0.99  # discount; always traced (the buffer's returns-to-go use it)
    tau: float = 0.005  # polyak rate of the critic targets
    exploration_noise: float = 0.1  # std of Gaussian noise added to training actions (choice)
    # precision of the learners' matmuls (MATMUL_PRECISIONS; the envs' physics keep JAX's default)
    matmul_precision: str = "default"


SHARED_FIELD_NAMES = tuple(f.name for f in dataclasses.fields(SharedFields))


def _shared(name: str, doc: str, check: Callable[[Any], str | None]) -> Setting:
    field = {f.name: f for f in dataclasses.fields(SharedFields)}[name]
    return Setting(name, field.default, float, doc, check)


# The shared fields an algorithm may list as traced (name -> declaration; the default is the field's).
SHARED_TRACED: dict[str, Setting] = {
    s.name: s
    for s in (
        _shared("gamma", "discount; always traced", unit_open),
        _shared("tau", "polyak rate of the critic targets", unit_open),
        _shared("actor_lr", "actor learning rate", positive),
        _shared("critic_lr", "critic learning rate", positive),
        _shared("exploration_noise", "std of the training actions' Gaussian noise", non_negative),
    )
}
