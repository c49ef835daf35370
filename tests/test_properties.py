"""Property-based tests (hypothesis) of the conformal and safety functions."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from sparc.conformal import conformal_quantile, conformal_rank
from sparc.regions import BoxRegion
from sparc.safety import solve_cbf_qp

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
alphas = st.floats(0.001, 0.999, allow_nan=False)
scores = arrays(np.float64, st.integers(1, 60), elements=st.floats(0, 1e3, allow_nan=False))


@given(scores, alphas, alphas)
def test_quantile_is_monotone_in_alpha(s, a1, a2):
    lo, hi = sorted((a1, a2))
    assert conformal_quantile(s, hi) <= conformal_quantile(s, lo)


@given(scores, alphas, st.floats(0, 10, allow_nan=False))
def test_quantile_is_monotone_in_the_scores(s, alpha, shift):
    bumped = s.copy()
    bumped[0] += shift
    assert conformal_quantile(bumped, alpha) >= conformal_quantile(s, alpha)


@given(st.integers(0, 10_000), alphas)
def test_rank_is_the_smallest_valid_one(n, alpha):
    k = conformal_rank(n, alpha)
    assert k >= (n + 1) * (1 - alpha) - 1e-9 and k - 1 < (n + 1) * (1 - alpha) + 1e-9


@settings(max_examples=200, deadline=None)  # no deadline: the first example may compile a numba kernel
@given(arrays(np.float64, (3, 2), elements=finite), arrays(np.float64, (3, 2), elements=st.floats(0, 50)),
       arrays(np.float64, (3, 2), elements=finite))
def test_distance_is_zero_exactly_inside(centre, half, p):
    region = BoxRegion(centre[:, None, :], half[:, None, :])
    d, g = region.distance(p)
    inside = region.contains(p[:, None, :])
    assert np.all((d == 0) == inside)
    assert np.all(d >= 0)
    assert np.all(g[inside] == 0)


@settings(max_examples=300, deadline=None)
@given(st.integers(1, 3).flatmap(lambda m: st.tuples(
    arrays(np.float64, (4, m), elements=finite), arrays(np.float64, (4, m), elements=st.floats(-5, 5)),
    arrays(np.float64, (4,), elements=finite), arrays(np.float64, (m,), elements=st.floats(0.01, 10)))))
def test_filter_output_respects_bounds_and_constraint_when_feasible(args):
    u_ref, a, b, width = args
    lo, hi = -width, width
    sol = solve_cbf_qp(u_ref, a[:, None, :], b[:, None], lo, hi)
    assert np.all(np.isfinite(sol.u))
    assert np.all(sol.u >= lo) and np.all(sol.u <= hi)
    f = sol.feasible
    scale = 1 + np.abs(b[f]) + np.abs(a[f]).sum(axis=1) * width.max()
    assert np.all(np.einsum("bm,bm->b", a[f], sol.u[f]) - b[f] >= -1e-9 * scale)
    # feasibility is exactly "the box holds a point meeting the constraint"
    best = np.einsum("bm,bm->b", a, np.where(a > 0, hi, lo))
    np.testing.assert_array_equal(f, best >= b)


@settings(max_examples=300, deadline=None)
@given(arrays(np.float64, (6, 1), elements=st.floats(-20, 20)),
       arrays(np.float64, (6, 3, 1), elements=st.floats(-5, 5)),
       arrays(np.float64, (6, 3), elements=st.floats(-30, 30)))
def test_one_input_several_constraints(u_ref, A, b):
    lo, hi = np.array([0.0]), np.array([15.0])
    sol = solve_cbf_qp(u_ref, A, b, lo, hi)
    assert np.all(sol.u >= lo) and np.all(sol.u <= hi)
    f = sol.feasible
    slack = A[:, :, 0] * sol.u - b
    assert np.all(slack[f] >= -1e-9 * (1 + np.abs(b[f])))
    # a feasible point exists exactly when the filter says so: check on a fine grid
    grid = np.linspace(0, 15, 3001)
    meets = np.all(A[:, :, 0, None] * grid[None, None, :] >= b[..., None] - 1e-9, axis=1).any(axis=1)
    assert np.all(meets[f])
