"""Compiled scalar arithmetic that several kernels share (float64 arguments).

A kernel compiled with ``cache=True`` keeps its own copy of what it calls from here in numba's
cache, which only an edit of the kernel's own file invalidates: after editing this file (or
:func:`sparc.conformal.box_distance`, which ``safety.py`` calls), clear ``src/sparc/__pycache__``
and ``src/sparc/models/__pycache__``, or the kernels keep running the old code.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["clip", "norm2d"]

_SQUARE_MIN = 2.0 ** -1000  # below it a sum of squares loses bits (binary64 subnormals start at 2^-1022)


@numba.njit(cache=True, nogil=True)
def norm2d(x, y):
    """``|(x, y)|``: ``|x|`` or ``|y|`` where the other is 0 (exactly; NaN and infinities alike), else
    ``sqrt(x^2 + y^2)``, within 3 ulp of ``math.hypot`` at a fifth of its cost, or ``hypot`` itself
    where the sum of squares overflows or falls below ``2^-1000``."""
    if x == 0:
        return abs(y)
    if y == 0:
        return abs(x)
    square = x * x + y * y
    return math.sqrt(square) if _SQUARE_MIN <= square < np.inf else math.hypot(x, y)


@numba.njit(cache=True, nogil=True)
def clip(x, lower, upper):
    """``np.clip(x, lower, upper)`` of one float against bound arrays, ``minimum(maximum(x, lower),
    upper)``: a NaN anywhere propagates, and on a tie (``0.0`` against ``-0.0``) the bound."""
    x = x if x > lower or math.isnan(x) else lower
    return x if x < upper or math.isnan(x) else upper
