"""LLVM level 0 for the test programs whose time is XLA compiling, where the suite's other programs get level
1 (tests/conftest.py); a level named in the XLA_FLAGS the suite started with wins everywhere.

- `jit`: for programs compiled for a few calls in the test process (one MJX step checked against MuJoCo's C
  stepping, a 10-step rollout), through jax.jit's `compiler_options`. Measured 2026-12-24 on the 2-core
  machine, one `step_state` of each env: Hopper 17.6 s -> 13.9 s of compiling, Humanoid 8.5 s -> 5.8 s, 50
  steps after it 0.12 s -> 0.14 s and 0.09 s -> 0.10 s. Their checks are tolerances against a reference
  implementation, which the rounding of either level meets.
- `optimisations_off`: for the test modules marked `compile_fast` (tests/conftest.py), whose time is XLA
  compiling short programs checked against hand-worked values or within tolerances: every program compiled
  inside it gets `jax_disable_most_optimizations` (LLVM level 0 and LLVM's expensive passes off, in the
  compile options, so the persistent cache keeps them apart from the level-1 ones). Measured 2026-12-25,
  each module alone with `-n 0` (docs/testing.md). A program compiled earlier in the process at the
  suite's level is reused as it is (jit's in-memory cache does not key on the option), so a marked module
  must pass at either level; `suite_level` compiles at the suite's level inside a marked module (for a test
  that compares two programs bit for bit).
- `child_xla_flags`: the XLA_FLAGS of the child processes of modules marked `children_compile_fast`
  (tests/conftest.py), which train a few hundred steps each (a 4-seed tiny CLI run of 400 steps: 46 s ->
  27 s).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator
from typing import Any

import jax

OPT_FLAG = "--xla_backend_optimization_level"
# Whether the XLA_FLAGS the suite started with named the level: "1" or "0", set by pytest's first process
# (tests/conftest.py, before it adds level 1), inherited by the xdist workers and every child.
LEVEL_GIVEN_VAR = "CPIG_TEST_XLA_LEVEL_GIVEN"
LEVEL_0 = {"xla_backend_optimization_level": 0}


def level_given() -> bool:
    return os.environ.get(LEVEL_GIVEN_VAR) == "1"


def child_xla_flags(flags: str) -> str:
    """`flags` with the level set to 0, unless the suite was started with a level of its own."""
    if level_given():
        return flags
    return " ".join(f"{OPT_FLAG}=0" if flag.startswith(f"{OPT_FLAG}=") else flag for flag in flags.split())


def jit(fun: Callable, **kwargs: Any) -> Callable:
    """jax.jit(fun) compiled at LLVM level 0, unless the suite was started with a level of its own."""
    if level_given():
        return jax.jit(fun, **kwargs)
    return jax.jit(fun, compiler_options=LEVEL_0, **kwargs)


DISABLE_FLAG = "jax_disable_most_optimizations"


@contextlib.contextmanager
def _most_optimizations_disabled(disabled: bool) -> Iterator[None]:
    previous = jax.config.values[DISABLE_FLAG]  # a bool flag: no attribute of jax.config reads it
    jax.config.update(DISABLE_FLAG, disabled and not level_given())
    try:
        yield
    finally:
        jax.config.update(DISABLE_FLAG, previous)


def optimisations_off() -> contextlib.AbstractContextManager[None]:
    """Programs compiled inside it skip most XLA optimisations, unless the suite was started with a level
    of its own."""
    return _most_optimizations_disabled(True)


def suite_level() -> contextlib.AbstractContextManager[None]:
    """Programs compiled inside it get the suite's optimisations, also in a `compile_fast` module."""
    return _most_optimizations_disabled(False)
