"""The path filter: excluded intervals and the closest allowed input against brute force, closed-form
crossings, the largest-margin fallback, faults and errors."""

import re

import numpy as np
import pytest

from baseline import baseline
from sparc.errors import ConfigError, ShapeError
from sparc.models.vehicles import DoubleIntegrator2D, RoadVehicle1D
from sparc.regions import BoxRegion
from sparc.safety import PathFilter, SafetyFilter, closest_allowed, excluded_interval
from sparc.systems import ControlAffineSystem, FunctionalSystem


def _box_distance(points, centre, half):
    gap = np.maximum(np.abs(points - centre) - half, 0.0)
    return np.hypot(gap[..., 0], gap[..., 1])


def test_excluded_interval_matches_a_dense_grid():
    rng = np.random.default_rng(0)
    batch, k = 40, 6
    q = rng.uniform(-5, 5, (batch, k, 2))
    w = rng.normal(size=(batch, k, 2))
    w[:5] = 0.0                      # the input does not move the vehicle: all or nothing
    w[5:10, :, 1] = 0.0              # along x only, as the road vehicle
    centre = rng.uniform(-5, 5, (batch, k, 2))
    half = rng.uniform(0, 2, (batch, k, 2))
    d = rng.uniform(0.1, 3, (batch, k))
    lo, hi = excluded_interval(q, w, centre, half, d)
    u = np.linspace(-60, 60, 24001)
    dist = _box_distance(q[..., None, :] + u[:, None] * w[..., None, :], centre[..., None, :], half[..., None, :])
    inside = (lo[..., None] < u) & (u < hi[..., None])
    close = dist < d[..., None]
    # agree everywhere except within a grid step of the interval's ends
    near_end = (np.abs(u - lo[..., None]) < 0.02) | (np.abs(u - hi[..., None]) < 0.02)
    assert np.all((inside == close) | near_end)
    assert np.all(np.isinf(lo[~close.any(axis=-1)]))  # nothing excluded: lo = hi = +inf


def test_excluded_interval_of_a_crossing_in_closed_form():
    # vehicle at s = 0 on y = 0 moving 1 m per unit input; a point agent at (20, 1.2), d = 2
    lo, hi = excluded_interval(np.zeros((1, 1, 2)), np.array([[[1.0, 0.0]]]), np.array([[[20.0, 1.2]]]),
                               np.zeros(2), 2.0)
    half_chord = np.sqrt(2.0 ** 2 - 1.2 ** 2)
    np.testing.assert_allclose([lo[0, 0], hi[0, 0]], [20 - half_chord, 20 + half_chord])


def test_closest_allowed_matches_brute_force():
    rng = np.random.default_rng(1)
    batch, k = 300, 5
    lo = rng.uniform(-2, 17, (batch, k))
    hi = lo + rng.exponential(3.0, (batch, k))
    lo[:20, 2:], hi[:20, 2:] = np.inf, np.inf       # some empty intervals
    u_ref = rng.uniform(-3, 18, batch)
    u, feasible = closest_allowed(u_ref, 0.0, 15.0, lo, hi)
    grid = np.linspace(0.0, 15.0, 150001)
    allowed = ~np.any((lo[:, :, None] < grid) & (grid < hi[:, :, None]), axis=1)
    for i in range(batch):
        if not allowed[i].any():
            assert not feasible[i]
            continue
        assert feasible[i]
        assert 0.0 <= u[i] <= 15.0 and not np.any((lo[i] < u[i]) & (u[i] < hi[i]))
        best = np.min(np.abs(grid[allowed[i]] - np.clip(u_ref[i], 0, 15)))
        assert abs(u[i] - np.clip(u_ref[i], 0, 15)) <= best + 1e-4


def _crossing(box_x, box_y=0.0, half=(0.0, 0.0), lead=1.0, d_safe=2.0, u_ref=15.0, **kw):
    filt = PathFilter(system=RoadVehicle1D(lane_y=0.0), d_safe=d_safe, **kw)
    centre = np.array([[[x, y] for x, y in zip(np.atleast_1d(box_x),
                                               np.broadcast_to(box_y, np.shape(np.atleast_1d(box_x))))]])
    lead = np.broadcast_to(lead, centre.shape[1]).astype(float)
    return filt(np.zeros((1, 1)), np.array([[u_ref]]), BoxRegion(centre, np.array(half)), lead)


def test_path_filter_keeps_passing_waits_or_stops_short():
    # the box holds its agent 1 s ahead: u excluded in (box_x - 2, box_x + 2)
    assert _crossing(20.0).u[0, 0] == 15.0                     # 15 m in 1 s stays 5 m short: allowed
    res = _crossing(14.0)                                       # excluded (12, 16): 16 > 15 m/s, so wait at 12
    assert res.u[0, 0] == pytest.approx(12.0) and res.feasible[0] and res.active[0]
    assert res.h[0, 0] == pytest.approx(0.0, abs=1e-9)
    assert _crossing(14.0, u_ref=13.5).u[0, 0] == pytest.approx(12.0)  # the nearer end (12 vs 16 capped)
    res = _crossing(14.0, lead=0.5)                             # 0.5 s ahead: excluded (24, 32) m/s: pass freely
    assert res.u[0, 0] == 15.0 and not res.active[0]


def test_path_filter_keeps_the_largest_margin_where_nothing_keeps_d_safe():
    # four agents 3 m beside the lane; d_safe 4 m excludes every speed in [0, 15]
    xs = np.array([2.0, 7.0, 12.0, 15.0])
    res = _crossing(xs, box_y=3.0, d_safe=4.0, bisections=10)
    assert not res.feasible[0] and res.active[0] and not res.fault[0]
    grid = np.linspace(0, 15, 150001)
    clearance = np.min(np.hypot(grid[:, None] - xs, 3.0), axis=1)
    achieved = np.min(np.hypot(res.u[0, 0] - xs, 3.0))
    assert achieved >= clearance.max() - 4.0 / 2 ** 10 - 1e-6
    np.testing.assert_allclose(res.h[0], np.hypot(res.u[0, 0] - xs, 3.0) - 4.0)


def test_path_filter_brakes_where_the_path_runs_through_a_box_at_every_speed():
    res = _crossing(7.5, half=(8.0, 0.5))      # the box covers the path at every speed in [0, 15]
    assert res.u[0, 0] == 0.0 and not res.feasible[0]


def test_path_filter_faults_get_the_fallback():
    filt = PathFilter(system=RoadVehicle1D(lane_y=0.0), d_safe=2.0)
    centre = np.array([[[20.0, 0.0]], [[np.nan, 0.0]], [[20.0, 0.0]]])
    x = np.array([[0.0], [0.0], [np.inf]])
    res = filt(x, np.full((3, 1), 15.0), BoxRegion(centre, np.zeros(2)), np.array([1.0]))
    np.testing.assert_array_equal(res.fault, [False, True, True])
    np.testing.assert_array_equal(res.u[:, 0], [15.0, 0.0, 0.0])
    assert np.all(np.isfinite(res.u))


def test_path_filter_clearance_is_never_negative_where_feasible():
    rng = np.random.default_rng(2)
    filt = PathFilter(system=RoadVehicle1D(lane_y=12.0), d_safe=2.5)
    batch, k = 500, 12
    x = rng.uniform(0, 40, (batch, 1))
    centre = np.stack([rng.uniform(20, 40, (batch, k)), rng.uniform(5, 19, (batch, k))], axis=-1)
    res = filt(x, rng.uniform(0, 15, (batch, 1)), BoxRegion(centre, np.array([0.3, 1.0])),
               np.tile(0.1 * np.arange(1, 5), 3))
    assert res.feasible.mean() > 0.2
    assert np.all(res.h[res.feasible] >= -1e-9)
    assert np.all((res.u >= 0) & (res.u <= 15))


def test_path_filter_extrapolates_a_functional_system_along_its_velocity():
    # a vehicle driving along the diagonal y = x at speed u: the path is the line through the origin
    s = np.sqrt(0.5)
    sys = FunctionalSystem(f=lambda x: np.zeros_like(x), g=lambda x: np.ones((len(x), 1, 1)),
                           position=lambda x: np.stack([s * x[:, 0], s * x[:, 0]], axis=-1),
                           position_jacobian=lambda x: np.full((len(x), 2, 1), s),
                           u_min=np.array([0.0]), u_max=np.array([15.0]), state_dim=1)
    filt = PathFilter(system=sys, d_safe=1.0)
    centre = np.array([[[10 * s, 10 * s]]])      # on the diagonal 10 m ahead, 1 s ahead
    res = filt(np.zeros((1, 1)), np.array([[10.5]]), BoxRegion(centre, np.zeros(2)), np.array([1.0]))
    assert res.u[0, 0] == pytest.approx(11.0, abs=1e-6)   # pass 1 m beyond it (excluded speeds: (9, 11))
    res = filt(np.zeros((1, 1)), np.array([[10.0]]), BoxRegion(centre, np.zeros(2)), np.array([1.0]))
    assert res.u[0, 0] == pytest.approx(9.0, abs=1e-6)    # equally near: the lower end, stop 1 m short


def test_path_filter_rejects_what_it_cannot_do():
    with pytest.raises(ValueError, match="scalar input.*DoubleIntegrator2D has input_dim=2"):
        PathFilter(system=DoubleIntegrator2D(), d_safe=1.0)
    with pytest.raises(ValueError, match="bisections must be an integer >= 0; got -1"):
        PathFilter(system=RoadVehicle1D(), d_safe=1.0, bisections=-1)
    filt = PathFilter(system=RoadVehicle1D(), d_safe=1.0)
    region = BoxRegion(np.zeros((1, 2, 2)), np.zeros(2))
    with pytest.raises(ValueError, match="lead_time must be 2 positive times"):
        filt(np.zeros((1, 1)), np.zeros((1, 1)), region, np.array([0.1]))
    with pytest.raises(ValueError, match="lead_time must be 2 positive times"):
        filt(np.zeros((1, 1)), np.zeros((1, 1)), region, np.array([0.1, 0.0]))


class _LaneDoubleIntegrator(ControlAffineSystem):
    """A car on a lane that accelerates: ``x = (s, v)``, ``s_dot = v``, ``v_dot = a``, input ``a`` in
    [-6, 3] m/s^2, position ``(s, 0)``. Its input does not set the velocity: ``J g = 0``."""

    state_dim, u_min, u_max = 2, np.array([-6.0]), np.array([3.0])

    def f(self, x):
        return np.stack([x[:, 1], np.zeros(len(x))], -1)

    def g(self, x):
        return np.tile([[[0.0], [1.0]]], (len(x), 1, 1))

    def position(self, x):
        return np.stack([x[:, 0], np.zeros(len(x))], -1)

    def position_jacobian(self, x):
        return np.tile([[[1.0, 0.0], [0.0, 0.0]]], (len(x), 1, 1))

    def position_acceleration(self, x):
        return np.zeros((len(x), 2)), np.tile([[[1.0], [0.0]]], (len(x), 1, 1))


def _acceleration_message(name):
    return (f"PathFilter needs an input that sets the planar velocity (a speed, as RoadVehicle1D's: velocity(x, u) = "
            f"v0(x) + v1(x) u); {name}'s input does not move its position directly (position_jacobian(x) @ g(x) = 0 at "
            "x = 0 and x = 1: an acceleration, say), so the path under a held input is not p(x) + tau velocity(x, u). "
            "For an acceleration input use SafetyFilter(relative_degree=2).")


def test_path_filter_refuses_an_acceleration_input():
    """A 1-D double integrator (scalar acceleration) ran without a word, its path taken as p + tau v
    whatever the input (issue 24, item 5): refused, with what it needs and what to use instead;
    the second-order SafetyFilter takes it. A FunctionalSystem of the same dynamics likewise."""
    with pytest.raises(ConfigError, match=re.escape(_acceleration_message("_LaneDoubleIntegrator"))):
        PathFilter(system=_LaneDoubleIntegrator(), d_safe=1.0)
    functional = FunctionalSystem(f=lambda x: np.stack([x[:, 1], 0 * x[:, 1]], -1),
                                  g=lambda x: np.tile([[[0.0], [1.0]]], (len(x), 1, 1)),
                                  position=lambda x: np.stack([x[:, 0], 0 * x[:, 0]], -1),
                                  position_jacobian=lambda x: np.tile([[[1.0, 0.0], [0.0, 0.0]]], (len(x), 1, 1)),
                                  u_min=[-6.0], u_max=[3.0], state_dim=2)
    with pytest.raises(ConfigError, match=re.escape(_acceleration_message("FunctionalSystem"))):
        PathFilter(system=functional, d_safe=1.0)
    out = SafetyFilter(system=_LaneDoubleIntegrator(), d_safe=1.0, relative_degree=2)(
        np.array([[0.0, 10.0]]), np.array([[3.0]]), BoxRegion(np.array([[[16.0, 0.0]]]), np.zeros(2)))
    # h = 15, h_dot = -10: h_ddot + 2 h_dot + h >= 0 is -u - 20 + 15 >= 0, so it brakes at 5 m/s^2
    assert out.feasible[0] and out.u[0, 0] == pytest.approx(-5.0)


def test_path_filter_takes_a_speed_input_whatever_the_state():
    """Inputs that set the velocity pass: the road vehicle, a vehicle whose speed enters only away
    from x = 0 (J g = 0 at x = 0, not at x = 1)."""
    PathFilter(system=RoadVehicle1D(), d_safe=1.0)
    scaled = FunctionalSystem(f=lambda x: np.zeros_like(x), g=lambda x: x[:, :, None],
                              position=lambda x: np.stack([x[:, 0], 0 * x[:, 0]], -1),
                              position_jacobian=lambda x: np.tile([[[1.0], [0.0]]], (len(x), 1, 1)),
                              u_min=[0.0], u_max=[15.0], state_dim=1)
    PathFilter(system=scaled, d_safe=1.0)


def test_closest_allowed_with_unbounded_inputs_and_bad_intervals():
    u, ok = closest_allowed(np.array([0.0]), -np.inf, np.inf, np.array([[-np.inf]]), np.array([[np.inf]]))
    assert not ok[0]                                   # the whole line excluded: no finite end to move to
    u, ok = closest_allowed(np.array([0.0]), -np.inf, 3.0, np.array([[-np.inf]]), np.array([[5.0]]))
    assert not ok[0]
    u, ok = closest_allowed(np.array([0.0]), -np.inf, np.inf, np.array([[-1.0]]), np.array([[0.5]]))
    assert ok[0] and u[0] == 0.5
    with pytest.raises(ValueError, match="must not be NaN; got 2 NaN ends"):
        closest_allowed(np.array([1.0]), 0.0, 3.0, np.array([[np.nan, 0.0]]), np.array([[np.nan, 2.0]]))
    # the kernel indexes without bounds checks: intervals of the wrong shape are refused
    for lo, hi in ((np.zeros((1, 1)), np.ones((1, 1))), (np.zeros((3, 2)), np.ones((3, 1)))):
        with pytest.raises(ShapeError, match=rf"u must be \(batch,\) and lo, hi both \(batch, K\); got u \(3,\), "
                                             rf"lo \({lo.shape[0]}, {lo.shape[1]}\) and hi"):
            closest_allowed(np.zeros(3), 0.0, 3.0, lo, hi)


def test_path_filter_infinite_region_is_not_a_fault():
    filt = PathFilter(system=RoadVehicle1D(lane_y=0.0), d_safe=1.0)
    res = filt(np.zeros((1, 1)), np.array([[15.0]]), BoxRegion(np.array([[[20.0, 0.0]]]), np.array([np.inf, 1.0])),
               np.array([1.0]))
    assert not res.fault[0] and not res.feasible[0] and res.u[0, 0] == 0.0
    assert np.isnan(_crossing(np.nan).h).all()         # faulty rows: no clearance to report


def _hard_intervals(rng, batch, k):
    """Random boxes and lines, with the cases that need care: w = 0, w along x only, infinite
    half-widths, lines tangent to a grown box's side or corner, zero margins."""
    q = rng.uniform(-5, 5, (batch, k, 2))
    w = rng.normal(size=(batch, k, 2))
    w[:40] = 0.0
    w[40:200, :, 1] = 0.0
    centre = rng.uniform(-5, 5, (batch, k, 2))
    half = rng.uniform(0, 2, (batch, k, 2)) * (rng.random((batch, k, 1)) > 0.1)
    half[200:220, :, 0] = np.inf
    d = rng.uniform(0, 3, (batch, k)) * (rng.random((batch, k)) > 0.05)
    tangent = slice(220, 300)              # |q_y - centre_y| = half_y + d exactly: touching the grown box
    q[tangent, :, 1] = centre[tangent, :, 1] + half[tangent, :, 1] + d[tangent]
    return q, w, centre, half, d


def test_compiled_intervals_and_closest_input_are_identical_to_the_numpy_implementation():
    old = baseline("safety")
    rng = np.random.default_rng(7)
    q, w, centre, half, d = _hard_intervals(rng, 600, 12)
    lo, hi = excluded_interval(q, w, centre, half, d)
    lo0, hi0 = old.excluded_interval(q, w, centre, half, d)
    np.testing.assert_array_equal(lo, lo0)
    np.testing.assert_array_equal(hi, hi0)
    assert np.isinf(lo).mean() > 0.1 and np.isfinite(lo).mean() > 0.3
    u_ref = rng.uniform(-20, 20, len(q))
    for bounds in ((0.0, 15.0), (-np.inf, np.inf), (-3.0, 3.0)):
        u, ok = closest_allowed(u_ref, *bounds, lo, hi)
        u0, ok0 = old.closest_allowed(u_ref, *bounds, lo0, hi0)
        np.testing.assert_array_equal(u, u0)
        np.testing.assert_array_equal(ok, ok0)


def _assert_same_answer(new, old, d_safe, what=""):
    """Every output bit for bit as the numpy code's, but the clearance ``h``, whose norm is
    ``sqrt(dx^2 + dy^2)`` for the numpy code's ``hypot``: within 3 ulp of the distance ``h + d_safe``."""
    for name in new._fields:
        if name != "h":
            np.testing.assert_array_equal(getattr(new, name), getattr(old, name), err_msg=f"{what} {name}")
    np.testing.assert_array_equal(np.isnan(new.h), np.isnan(old.h), err_msg=f"{what} NaN clearances")
    distance = old.h + d_safe
    ok = ~np.isnan(old.h)
    assert np.all(np.abs(new.h - old.h)[ok] <= 3 * np.spacing(np.maximum(np.abs(distance[ok]), d_safe))), what


@pytest.mark.parametrize("agents", [1, 3, 9])
def test_compiled_path_filter_matches_the_numpy_implementation(agents):
    old = baseline("safety")
    rng = np.random.default_rng(agents)
    batch, k = 4000 // (agents + 1), 15
    system = RoadVehicle1D(lane_y=12.0)
    x = rng.uniform(0, 45, (batch, 1))
    ahead = x[:, None, 0] + rng.uniform(-5, 30, (batch, agents * k))
    centre = np.stack([ahead, rng.uniform(4, 20, (batch, agents * k))], axis=-1)
    half = np.tile(np.linspace(0.05, 1.2, k)[:, None] * [0.4, 1.0], (agents, 1))
    lead = np.tile(0.1 * np.arange(1, k + 1), agents)
    u_ref = rng.uniform(0, 15, (batch, 1))
    centre[:10, 0] = np.nan                 # faults
    x[10:20] = np.inf
    for filt, region in ((PathFilter(system=system, d_safe=2.5), BoxRegion(centre, half)),
                         (PathFilter(system=system, d_safe=2.5, bisections=3), BoxRegion(centre, half)),
                         (PathFilter(system=system, d_safe=4.0), BoxRegion(centre, 2.0 * half))):
        new_res = filt(x, u_ref, region, lead)
        old_res = old.PathFilter(system=system, d_safe=filt.d_safe, bisections=filt.bisections)(x, u_ref, region, lead)
        _assert_same_answer(new_res, old_res, filt.d_safe)
        assert (~new_res.feasible & ~new_res.fault).sum() > 10            # the bisection ran


def test_path_filter_verifies_its_answer():
    """An answer whose path comes closer than d_safe is never reported feasible: it gets the fallback.
    The kernel checks each row's clearance h against -1e-9 (1 + d_safe + max |centre|), here 7e-9."""
    from sparc.safety import _changed, _checked

    centre = np.full((1, 2), 5.0)

    def checked(u, h):  # d_safe 1, fallback 0; active as PathFilter flags it (u_ref 10, bounds [0, 15])
        u, feasible = _checked(u, True, h, centre, 1.0, 0.0)
        return u, feasible, bool(not feasible or _changed(np.array([u]), np.array([10.0]), 0.0, 15.0)[0])

    assert checked(10.0, np.array([-0.5])) == (0.0, False, True)  # 0.5 m inside the margin
    assert checked(10.0, np.array([3.0, -6.9e-9])) == (10.0, True, False)  # rounding
    assert checked(10.0, np.array([3.0, -7.1e-9])) == (0.0, False, True)
    assert checked(10.0, np.array([np.nan])) == (0.0, False, True)
    assert checked(12.0, np.array([0.0])) == (12.0, True, True)  # feasible, changed u_ref


def _skipped_and_harmless(r, w, half, d, lower, upper):
    """Which boxes ``_misses`` skips, and which exclude nothing between the bounds (flat arrays)."""
    import numba

    from sparc.safety import _misses

    @numba.njit
    def misses(r, w, half, d, lower, upper, out):
        for i in range(out.size):
            out[i] = _misses(r[i, 0], r[i, 1], w[i, 0], w[i, 1], half[i, 0], half[i, 1], d[i], lower[i], upper[i])

    skipped = np.empty(len(d), bool)
    misses(r, w, half, d, lower, upper, skipped)
    lo, hi = (a[:, 0] for a in excluded_interval(r[:, None], w[:, None], 0.0 * r[:, None], half[:, None], d[:, None]))
    return skipped, np.isinf(lo) | (hi <= lower) | (lo >= upper), np.isfinite(lo)


def _margin(r, w, half, d, lower, upper):
    return 1e-6 * (np.abs(r).sum(1) + half.sum(1) + d + (np.abs(lower) + np.abs(upper)) * np.abs(w).sum(1))


def test_box_miss_test_never_skips_a_box_that_excludes_an_admissible_input():
    """The kernel solves only for the boxes _misses keeps; those it skips must exclude nothing
    between the bounds. Lines ending just beyond a side or a corner of the grown box, by about the
    test's margin m (m depends on r: a few fixed-point steps), coordinates from 1e-3 to 1e7."""
    rng = np.random.default_rng(11)
    n = 300_000
    size = 10.0 ** rng.integers(-3, 8, n)
    half = rng.uniform(0, 2, (n, 2)) * size[:, None] * (rng.random((n, 1)) > 0.2)
    d = rng.uniform(0, 3, n) * size * (rng.random(n) > 0.1) * 10.0 ** rng.integers(-12, 1, n)
    w = rng.normal(size=(n, 2)) * 10.0 ** rng.integers(-3, 4, (n, 1))
    w[rng.random(n) < 0.5, 1] = 0.0
    w[rng.random(n) < 0.05, 0] = 0.0
    lower = rng.uniform(-5, 5, n)
    upper = lower + rng.exponential(10, n)
    end = np.where(rng.random(n) < 0.5, lower, upper)
    extent = half + d[:, None]
    beyond = rng.choice([1.0, 1 + 1e-12, 1.001, 2.0, 1e3], (n, 1))
    axis = np.where(rng.random((n, 1)) < 0.5, [[1.0, 0.0]], [[0.0, 1.0]])
    side = np.where(rng.random((n, 2)) < 0.5, -1.0, 1.0) * axis
    side[rng.random(n) < 0.3] = np.sign(rng.normal(size=(2,)))  # corners
    along = rng.uniform(-1, 1, (n, 2)) * extent
    r = np.where(side != 0, side * extent, along) - end[:, None] * w
    for _ in range(4):
        r = np.where(side != 0, side * (extent + beyond * _margin(r, w, half, d, lower, upper)[:, None]), along)
        r -= end[:, None] * w
    skipped, harmless, nonempty = _skipped_and_harmless(r, w, half, d, lower, upper)
    assert skipped.mean() > 0.2 and (skipped & nonempty).mean() > 0.05
    assert np.all(harmless[skipped]), np.flatnonzero(skipped & ~harmless)[:5]


def test_box_miss_margin_covers_a_corners_rounded_roots():
    """A lane passing a corner at d + m (d = 0 or tiny): the discriminant of the corner's disc,
    b^2 - a c, is then -a m^2 but rounds positive by ~eps a |c|^2, which opens a spurious interval
    around the corner unless m >> sqrt(eps) |c| (a factor 1e-9 in m instead of 1e-6 fails here)."""
    rng = np.random.default_rng(12)
    n = 300_000
    half = rng.uniform(0, 2, (n, 2)) * 10.0 ** rng.integers(-2, 4, (n, 1))
    d = np.where(rng.random(n) < 0.5, 0.0, rng.uniform(0, 1, n) * 10.0 ** rng.integers(-14, -6, n))
    w = np.stack([rng.normal(size=n), np.zeros(n)], -1)
    lower, upper = np.zeros(n), rng.uniform(1, 30, n)
    r = np.stack([rng.choice([-1, 1], n) * half[:, 0] - rng.uniform(0, 1, n) * upper * w[:, 0], half[:, 1] + d], -1)
    for _ in range(4):  # the corner is met between the bounds, the lane beyond the top side by 1 to 3 m
        r[:, 1] = half[:, 1] + d + rng.choice([1.0, 1.5, 3.0], n) * _margin(r, w, half, d, lower, upper)
    skipped, harmless, _ = _skipped_and_harmless(r, w, half, d, lower, upper)
    assert skipped.mean() > 0.99
    assert np.all(harmless[skipped])


def _diagonal_vehicle(angle: float) -> FunctionalSystem:
    """A vehicle driving at speed u in [-2, 15] along the line at ``angle`` through (0, 0.3)."""
    c, s = np.cos(angle), np.sin(angle)
    return FunctionalSystem(f=lambda x: np.zeros_like(x), g=lambda x: np.ones((len(x), 1, 1)),
                            position=lambda x: np.stack([c * x[:, 0], 0.3 + s * x[:, 0]], axis=-1),
                            position_jacobian=lambda x: np.tile([[[c], [s]]], (len(x), 1, 1)),
                            u_min=np.array([-2.0]), u_max=np.array([15.0]), state_dim=1)


def test_compiled_path_filter_matches_the_numpy_implementation_on_hard_instances():
    """Random lanes and diagonal paths, shared and per-box half-widths, infinite half-widths, boxes
    touching the grown box's side at the input bounds or the lane, zero margins, every kind of fault,
    with and without the bisection: every output bit for bit as the numpy code's, the clearance to 3 ulp."""
    old = baseline("safety")
    rng = np.random.default_rng(21)
    seen = np.zeros(3, int)  # infeasible, faulty, active rows
    for trial in range(60):
        kind = trial % 6
        system = RoadVehicle1D(lane_y=rng.uniform(-2, 2)) if kind < 3 else _diagonal_vehicle(rng.uniform(0, 2 * np.pi))
        batch, k = 100, int(rng.integers(1, 60))
        x = rng.uniform(-5, 30, (batch, 1))
        lead = rng.uniform(0.05, 2.0, k)
        centre = np.stack([x + rng.uniform(-10, 40, (batch, k)), rng.uniform(-4, 4, (batch, k))], -1)
        half = (np.broadcast_to(rng.uniform(0, 2, 2), (k, 2)).copy() if kind == 1
                else rng.uniform(0, 2, (batch, k, 2)) * (rng.random((batch, k, 1)) > 0.1))
        d = float(rng.choice([0.0, 0.5, 1.0, 2.5, 5.0]))
        if kind in (2, 5):  # |p_y - c_y| = h_y + d, and a box's side met exactly at an input bound
            lane = system.position(np.zeros((1, 1)))[0, 1]
            touch = rng.random((batch, k)) < 0.5
            centre[..., 1] = np.where(touch, lane + rng.choice([-1.0, 1.0], (batch, k)) * (half[..., 1] + d),
                                      centre[..., 1])
            bound = rng.choice([system.u_min[0], system.u_max[0]], (batch, k))
            centre[..., 0] = np.where(rng.random((batch, k)) < 0.3, x + lead * bound - half[..., 0] - d,
                                      centre[..., 0])
        if kind == 4:
            half[:, : k // 3, 0] = np.inf
        u_ref = rng.uniform(-5, 20, (batch, 1))
        centre[rng.random(batch) < 0.05, 0, rng.integers(0, 2)] = rng.choice([np.nan, np.inf, -np.inf])
        x[rng.random(batch) < 0.03] = np.nan
        u_ref[rng.random(batch) < 0.03] = np.inf
        region = BoxRegion(centre, half)
        for bisections in (0, 3, 8):
            new = PathFilter(system=system, d_safe=d, bisections=bisections)(x, u_ref, region, lead)
            with np.errstate(invalid="ignore"):  # the numpy code adds inf and -inf of a faulty row
                ref = old.PathFilter(system=system, d_safe=d, bisections=bisections)(x, u_ref, region, lead)
            _assert_same_answer(new, ref, d, f"trial {trial}")
        seen += [(~new.feasible & ~new.fault).sum(), new.fault.sum(), new.active.sum()]
    assert np.all(seen > 300), seen
