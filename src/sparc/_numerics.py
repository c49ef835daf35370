"""Compiled scalar arithmetic that several kernels share (float64 arguments).

The kernels calling these compile them in; :func:`sparc._compiled.kernel` stamps every cached
kernel with a digest of the package's sources, so an edit here recompiles them too.
"""

from __future__ import annotations

import math

import numpy as np

from sparc._compiled import kernel

__all__ = ["clip", "norm2d"]

_SQUARE_MIN = 2.0 ** -1000  # below it a sum of squares loses bits (binary64 subnormals start at 2^-1022)


@kernel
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


@kernel
def clip(x, lower, upper):
    """``np.clip(x, lower, upper)`` of one float against bound arrays, ``minimum(maximum(x, lower),
    upper)``: a NaN anywhere propagates, and on a tie (``0.0`` against ``-0.0``) the bound."""
    x = x if x > lower or math.isnan(x) else lower
    return x if x < upper or math.isnan(x) else upper
