"""The compiled scalar helpers against the standard library."""

import math

import numpy as np

from sparc._numerics import norm2d


def test_norm2d_within_3_ulp_of_hypot():
    """The kernels' norm (sqrt of the sum of squares) against math.hypot, over 36 decades and at
    the extremes where it falls back to hypot (overflowing and underflowing squares) or is exact."""
    rng = np.random.default_rng(7)
    x = rng.standard_normal(200_000) * 10.0 ** rng.uniform(-18, 18, 200_000)
    y = rng.standard_normal(200_000) * 10.0 ** rng.uniform(-18, 18, 200_000)
    extremes = [(1e200, 3e199), (1e-200, 2e-201), (2.0 ** -520, 1.0), (1.0 - 2.0 ** -53, 2.0 ** -27),
                (2.0 ** 511, 2.0 ** 511), (-0.0, 0.0), (np.inf, np.nan), (np.nan, -np.inf), (np.nan, 1.0),
                (1e-160, 1e-160), (0.0, -3.0), (-4.0, 0.0)]
    x, y = np.concatenate([x, [a for a, _ in extremes]]), np.concatenate([y, [b for _, b in extremes]])
    got = np.array([norm2d(a, b) for a, b in zip(x, y)])
    want = np.array([math.hypot(a, b) for a, b in zip(x, y)])
    finite = np.isfinite(want)
    assert np.array_equal(np.isnan(got), np.isnan(want)) and np.array_equal(got[~finite & ~np.isnan(want)],
                                                                             want[~finite & ~np.isnan(want)])
    assert np.max(np.abs(got[finite] - want[finite]) / np.spacing(want[finite])) <= 3
    assert got[-2] == 3.0 and got[-1] == 4.0  # exactly |x| where the other coordinate is 0
