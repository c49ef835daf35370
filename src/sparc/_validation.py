"""Errors and boundary checks shared by every module.

Every public function validates its input here, so that a wrong shape, a NaN or an
out-of-range value fails at once with a message that names the value, what was
expected and what was received.
"""

from __future__ import annotations

import math
from numbers import Real

import numpy as np

from sparc.errors import ConfigError, ConfigTypeError, ShapeError

__all__ = ["as_array", "check_alpha", "check_positive_int", "check_choice", "check_bounds"]


def as_array(value, name: str, *, ndim: int | None = None, shape: tuple | None = None,
             finite: bool = True, dtype=np.float64) -> np.ndarray:
    """Return ``value`` as an array, checking dimension, shape and finiteness.

    ``shape`` may hold ``None`` for free axes, e.g. ``(None, 2)`` for ``(batch, 2)``.
    """
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise ConfigTypeError(f"{name} must be numeric array-like; got {type(value).__name__}") from exc
    if ndim is not None and arr.ndim != ndim:
        raise ShapeError(f"{name} must have {ndim} dimensions; got shape {arr.shape}")
    if shape is not None and (arr.ndim != len(shape)
                              or any(s is not None and s != a for s, a in zip(shape, arr.shape))):
        expected = "(" + ", ".join("any" if s is None else str(s) for s in shape) + ")"
        raise ShapeError(f"{name} must have shape {expected}; got {arr.shape}")
    if finite and arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
        raise ConfigError(f"{name} must be finite; got {bad} NaN or infinite entries")
    return arr


def check_bounds(system) -> tuple[np.ndarray, np.ndarray]:
    """``system.u_min, system.u_max`` as float arrays, both of shape ``(m,)`` with ``m >= 1`` (the
    compiled filters read them input by input, without bounds checks)."""
    u_min, u_max = np.asarray(system.u_min, dtype=float), np.asarray(system.u_max, dtype=float)
    if u_min.ndim != 1 or u_min.shape[0] < 1 or u_max.shape != u_min.shape:
        raise ShapeError(f"{type(system).__name__}.u_min and u_max must have the same shape (m,) with m >= 1; got "
                         f"{u_min.shape} and {u_max.shape}")
    return u_min, u_max


def check_alpha(alpha, name: str = "alpha") -> float:
    """Return ``alpha`` as a float, requiring ``0 < alpha < 1``."""
    if isinstance(alpha, bool) or not isinstance(alpha, Real) or not 0.0 < float(alpha) < 1.0:
        raise ConfigError(f"{name} must be a number in the open interval (0, 1); got {alpha!r}")
    return float(alpha)


def check_positive_int(value, name: str, *, minimum: int = 1) -> int:
    """Return ``value`` as an int, requiring ``value >= minimum``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ConfigError(f"{name} must be an integer >= {minimum}; got {value!r}")
    return int(value)


def check_positive(value, name: str, *, allow_zero: bool = False) -> float:
    """Return ``value`` as a finite float, requiring ``value > 0`` (or ``>= 0``)."""
    ok = isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0 or (value == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ConfigError(f"{name} must be a finite number {bound}; got {value!r}")
    return float(value)


def check_choice(value, name: str, choices) -> str:
    """Return ``value`` if it is one of ``choices``, else raise naming them."""
    if value not in choices:
        raise ConfigError(f"unknown {name} {value!r}; choose one of {', '.join(map(repr, choices))}")
    return value
