"""Parameter checks shared by the estimator and its kernels: each names what was wrong."""

from __future__ import annotations

import math
from numbers import Integral, Real


def _is_real(value) -> bool:
    return isinstance(value, Real) and not isinstance(value, bool)


def positive_number(name: str, value) -> float:
    if not (_is_real(value) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    return float(value)


def non_negative_number(name: str, value) -> float:
    if not (_is_real(value) and math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be a number >= 0, got {value!r}")
    return float(value)


def number_in(name: str, value, low: float, high: float) -> float:
    if not (_is_real(value) and low <= value <= high):
        raise ValueError(f"{name} must lie in [{low:g}, {high:g}], got {value!r}")
    return float(value)


def positive_int(name: str, value) -> int:
    if not (isinstance(value, Integral) and not isinstance(value, bool) and int(value) >= 1):
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)
