import re

import numpy as np
import pytest
from scipy.stats import norm

from sparc.conformal import ConformalCalibrator, conformal_quantile, conformal_rank
from sparc.errors import IncorrectOrderError, ShapeError
from sparc.regions import BoxRegion


@pytest.mark.parametrize("n, alpha, k", [(9, 0.1, 9), (19, 0.15, 17), (99, 0.05, 95), (999, 0.15, 850),
                                         (1000, 0.15, 851), (10, 0.5, 6), (1, 0.5, 1), (0, 0.5, 1)])
def test_rank_is_exact(n, alpha, k):
    assert conformal_rank(n, alpha) == k


def test_rank_matches_exact_decimal_arithmetic():
    """Against ceil((n + 1)(1 - alpha)) in exact rationals, for decimal alphas of 1 to 6 digits (exactly
    on an integer for many of them), scalar and array alike."""
    import math
    from fractions import Fraction

    rng = np.random.default_rng(0)
    digits = rng.integers(1, 7, 4000)
    alphas = [float(round(int(rng.integers(1, 10 ** d)) / 10 ** int(d), int(d))) for d in digits]
    ns = rng.integers(0, 200_000, 4000)
    exact = [math.ceil((int(n) + 1) * (1 - Fraction(repr(a)))) for n, a in zip(ns, alphas)]
    assert [conformal_rank(int(n), a) for n, a in zip(ns, alphas)] == exact
    on_integer = sum(((int(n) + 1) * (1 - Fraction(repr(a)))).denominator == 1 for n, a in zip(ns, alphas))
    assert on_integer > 100
    for n in (0, 19, 999, 100_000):
        batch = np.array(alphas[:500])
        np.testing.assert_array_equal(conformal_rank(n, batch), [conformal_rank(n, float(a)) for a in batch])


def test_rank_tiny_alpha_gives_infinite_region():
    scores = np.arange(1.0, 10.0)  # n = 9
    assert conformal_quantile(scores, 0.1) == 9.0
    assert np.isinf(conformal_quantile(scores, 0.09))  # alpha < 1/(n+1)
    with pytest.raises(ValueError, match=re.escape("alpha=0.09 needs at least 11 calibration scores")):
        conformal_quantile(scores, 0.09, on_infinite="raise")


@pytest.mark.parametrize("alpha", [0, 1, -0.1, 1.5, float("nan"), "0.1", None, True])
def test_alpha_outside_open_interval(alpha):
    with pytest.raises(ValueError,
                       match=re.escape(f"alpha must be a number in the open interval (0, 1); got {alpha!r}")):
        conformal_rank(10, alpha)


def test_quantile_errors():
    with pytest.raises(ValueError, match="at least one calibration score; got an empty array"):
        conformal_quantile(np.array([]), 0.1)
    with pytest.raises(ValueError, match="scores must be finite; got 1 NaN"):
        conformal_quantile(np.array([1.0, np.nan]), 0.1)
    with pytest.raises(ShapeError, match=re.escape("scores must have shape (n,) or (n, d); got (2, 2, 2)")):
        conformal_quantile(np.ones((2, 2, 2)), 0.1)
    with pytest.raises(ValueError, match="unknown on_infinite 'nan'"):
        conformal_quantile(np.ones(3), 0.1, on_infinite="nan")


def test_calibrator_stage_order_and_shapes():
    cal = ConformalCalibrator("joint")
    with pytest.raises(IncorrectOrderError,
                       match=re.escape("Incorrect method order: call conformalize before radius.")):
        cal.radius(0.1)
    with pytest.raises(IncorrectOrderError, match="call fit before conformalize"):
        cal.conformalize(np.ones((3, 4, 1, 2)))
    with pytest.raises(ShapeError, match=re.escape("train_residuals must have shape "
                                                   "(trajectories >= 1, steps >= 1, N, 2); got (0, 4, 1, 2)")):
        cal.fit(np.ones((0, 4, 1, 2)))
    with pytest.raises(ValueError, match="unknown score 'box'"):
        ConformalCalibrator("box")
    with pytest.raises(ValueError, match="residuals must be finite"):
        ConformalCalibrator("paper").fit(np.ones((2, 3, 1, 2))).conformalize(np.full((2, 3, 1, 2), np.nan))


def test_calibrator_roundtrip():
    rng = np.random.default_rng(0)
    cal = ConformalCalibrator("joint").fit(rng.normal(size=(20, 5, 1, 2))).conformalize(rng.normal(size=(30, 5, 1, 2)))
    again = ConformalCalibrator.from_dict(cal.to_dict())
    np.testing.assert_array_equal(again.radius(0.2), cal.radius(0.2))


def _coverage_trials(score, alpha, n=99, test=400, resplits=300, steps=10, seed=0):
    """Mean trajectory-level coverage over resplits, per coordinate and for the whole box."""
    rng = np.random.default_rng(seed)
    scales = np.array([0.5, 2.0])
    # heavy-tailed, correlated-in-time residuals: exchangeable across trajectories, not within one
    e = rng.standard_t(4, size=(resplits, n + test, steps, 1, 2))
    e = np.cumsum(e, axis=2) / np.sqrt(np.arange(1, steps + 1))[:, None, None] * scales
    train = rng.standard_t(4, size=(50, steps, 1, 2)) * scales
    per_coord, box = [], []
    for r in range(resplits):
        cal = ConformalCalibrator(score).fit(train).conformalize(e[r, :n])
        radius = cal.radius(alpha)
        inside = np.abs(e[r, n:]) <= radius  # (test, steps, 1, 2)
        per_coord.append(inside.all(axis=(1, 2)).mean(axis=0))
        box.append(inside.all(axis=(1, 2, 3)).mean())
    return np.array(per_coord), np.array(box), n


def _band(alpha, n, resplits, test, tests=8, level=0.01):
    """Expected coverage k/(n+1) and a Bonferroni-corrected tolerance for the mean over resplits."""
    k = conformal_rank(n, alpha)
    c = k / (n + 1)
    var_beta = k * (n + 1 - k) / ((n + 1) ** 2 * (n + 2))  # coverage given calibration ~ Beta(k, n+1-k)
    std = np.sqrt((var_beta + c * (1 - c) / test) / resplits)
    return c, norm.ppf(1 - level / (2 * tests)) * std


@pytest.mark.parametrize("alpha", [0.1, 0.25])
def test_joint_score_covers_the_whole_box(alpha):
    per_coord, box, n = _coverage_trials("joint", alpha)
    c, tol = _band(alpha, n, 300, 400)
    assert 1 - alpha <= c <= 1 - alpha + 1 / (n + 1)
    assert abs(box.mean() - c) < tol, (box.mean(), c, tol)


@pytest.mark.parametrize("alpha", [0.1, 0.25])
def test_paper_score_covers_each_coordinate_and_the_box_by_union_bound(alpha):
    per_coord, box, n = _coverage_trials("paper", alpha, seed=1)
    c, tol = _band(alpha, n, 300, 400)
    for j in range(2):
        assert abs(per_coord[:, j].mean() - c) < tol, (j, per_coord[:, j].mean(), c, tol)
    assert box.mean() >= 1 - 2 * alpha - tol
    assert box.mean() < c - tol  # the box alone does not reach 1 - alpha: coordinates miss separately


def test_box_region_contains_and_distance():
    region = BoxRegion(np.array([[[0.0, 0.0]]]), np.array([1.0, 2.0]))
    inside = np.array([[[1.0, -2.0]]])
    assert region.contains(inside).all()
    assert not region.contains(np.array([[[1.0001, 0.0]]])).any()
    p = np.array([[4.0, 6.0], [0.5, 0.5], [-3.0, 0.0]])
    region = BoxRegion(np.zeros((3, 1, 2)), np.array([1.0, 2.0]))
    d, g = region.distance(p)
    np.testing.assert_allclose(d[:, 0], [5.0, 0.0, 2.0])
    np.testing.assert_allclose(g[:, 0], [[0.6, 0.8], [0.0, 0.0], [-1.0, 0.0]])
    eps = 1e-6
    for j in range(2):
        step = np.zeros(2)
        step[j] = eps
        fd = (region.distance(p + step)[0] - region.distance(p - step)[0]) / (2 * eps)
        np.testing.assert_allclose(fd[:, 0], g[:, 0, j], atol=1e-6)


def test_a_box_region_is_read_only_and_leaves_the_callers_arrays_writable():
    """Its bounds are cached and its shapes checked once: neither may go stale."""
    centre, half = np.zeros((2, 1, 2)), np.ones(2)
    region = BoxRegion(centre, half)
    np.testing.assert_array_equal(region.lower, -np.ones((2, 1, 2)))
    with pytest.raises(AttributeError, match="a BoxRegion is read-only .* an assignment to 'centre'"):
        region.centre = np.ones((2, 1, 2))
    with pytest.raises(ValueError, match="read-only"):
        region.centre[0, 0, 0] = 5.0
    with pytest.raises(ValueError, match="read-only"):
        region.half_width[0] = 5.0
    assert centre.flags.writeable and half.flags.writeable  # the caller's own arrays


def test_infinite_region_covers_the_plane():
    region = BoxRegion(np.zeros((2, 1, 2)), np.array([np.inf, np.inf]))
    assert region.contains(np.array([[[1e9, -1e9]], [[0.0, 0.0]]])).all()
    d, g = region.distance(np.array([[5.0, 5.0], [0.0, 1.0]]))
    assert np.all(d == 0) and np.all(g == 0)


def _bits(a):
    return np.asarray(a, dtype=float).view(np.uint64)


def test_box_distance_is_numpys_to_the_last_bit():
    """The compiled BoxRegion.distance and contains against numpy's formulas, per batch and per box points: inside,
    on the edge, 1 ulp off it, on the axes through the box (where hypot is skipped), infinite and
    empty boxes, NaN, signed zeros against zero bounds (clip's tie: the sign of the gradient)."""
    rng = np.random.default_rng(44)
    centre = (rng.choice([-1.0, 0.0, -0.0, 2.5], (4000, 3, 2))
              + rng.normal(size=(4000, 3, 2)) * (rng.random((4000, 3, 1)) < .5))
    half = rng.choice([0.0, 0.5, 1.0, np.inf], (4000, 3, 2))
    region = BoxRegion(centre, half)
    for p in (rng.normal(scale=3, size=(4000, 2)), rng.choice([-1.5, -1.0, -0.0, 0.0, 1.0, 3.5, np.nan], (4000, 3, 2)),
              np.nextafter(region.upper, np.inf)):
        d, grad = region.distance(p)
        q = p[:, None, :] if p.ndim == 2 else p
        with np.errstate(invalid="ignore"):
            diff = q - np.clip(q, region.lower, region.upper)
        want_d = np.hypot(diff[..., 0], diff[..., 1])
        want_grad = diff / np.where(want_d > 0, want_d, 1.0)[..., None]
        np.testing.assert_array_equal(region.contains(p), np.all((q >= region.lower) & (q <= region.upper), axis=-1))
        for a, b in ((d, want_d), (grad, want_grad)):
            np.testing.assert_array_equal(_bits(np.where(np.isnan(a), np.nan, a)),
                                          _bits(np.where(np.isnan(b), np.nan, b)))
    with pytest.raises(ShapeError, match=r"points must be \(batch, 2\) or \(batch, N, 2\) for boxes of centre"):
        region.distance(np.zeros((4000, 2, 2)))


def test_box_region_refuses_half_widths_that_do_not_fit_its_centres():
    with pytest.raises(ShapeError, match=r"half_width must broadcast to the shape of centre \(\.\.\., 2\) = "
                                         r"\(3, 1, 2\); got half_width \(3, 4, 2\)"):
        BoxRegion(np.zeros((3, 1, 2)), np.ones((3, 4, 2)))
    with pytest.raises(ShapeError, match=r"centre \(\.\.\., 2\) = \(3, 3\)"):
        BoxRegion(np.zeros((3, 3)), np.ones(3))
