"""`jit` for test programs that are compiled for a few calls (one MJX step checked against MuJoCo's C
stepping, a 10-step rollout): XLA's CPU code at LLVM level 0 for them alone (`compiler_options`), where the
suite's other programs get level 1 (tests/conftest.py). Measured 2026-12-24 on the 2-core machine, one
`step_state` of each env: Hopper 17.6 s -> 13.9 s of compiling, Humanoid 8.5 s -> 5.8 s, 50 steps after it
0.12 s -> 0.14 s and 0.09 s -> 0.10 s. Their checks are tolerances against a reference implementation, which
the rounding of either level meets. A level named in the XLA_FLAGS the suite started with wins.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import jax

LEVEL_0 = {"xla_backend_optimization_level": 0}


def jit(fun: Callable, **kwargs: Any) -> Callable:
    """jax.jit(fun) compiled at LLVM level 0 (unless the suite was started with a level of its own)."""
    if os.environ.get("CPIG_TEST_XLA_LEVEL_GIVEN", "0") == "1":
        return jax.jit(fun, **kwargs)
    return jax.jit(fun, compiler_options=LEVEL_0, **kwargs)
