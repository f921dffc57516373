"""Eager validation of MPE env options (outside jit): messages name the option, the value and the range."""

from __future__ import annotations

import math

import numpy as np


def check_reward(reward) -> None:
    if reward not in ("dense", "sparse"):
        raise ValueError(f"reward must be 'dense' or 'sparse', got {reward!r}")


def check_int(name: str, value, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")


def check_float(name: str, value, low: float, high: float, *, low_open: bool = False) -> None:
    ok = isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool)
    ok = ok and not math.isnan(value) and (low < value if low_open else low <= value) and value <= high
    if not ok:
        raise ValueError(
            f"{name} must be a number in {'(' if low_open else '['}{low}, {high}], got {value!r}"
        )
