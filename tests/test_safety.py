import re

import daqp
import numpy as np
import pytest

from oracle import clarabel_qp
from sparc.errors import ShapeError
from sparc.models.vehicles import DoubleIntegrator2D, RoadVehicle1D
from sparc.regions import BoxRegion
from sparc.safety import PathFilter, SafetyFilter, region_barrier, solve_cbf_qp, solve_qp_daqp
from sparc.systems import ControlAffineSystem


def _random_instances(rng, batch, m):
    u_min = -rng.uniform(0.5, 2.0, m)
    u_max = rng.uniform(0.5, 2.0, m)
    u_ref = rng.uniform(-3, 3, (batch, m))
    a = rng.normal(size=(batch, m))
    a[rng.random((batch, m)) < 0.1] = 0.0  # some zero gradients
    # b spread so that about a third each are inactive, active and infeasible
    best = np.einsum("bm,bm->b", a, np.where(a > 0, u_max, u_min))
    b = best * rng.uniform(-1.0, 1.5, batch)
    return u_ref, a, b, u_min, u_max


def _daqp(u_ref, a, b, u_min, u_max):
    m = len(u_ref)
    x, _, flag, info = daqp.solve(2 * np.eye(m), -2 * u_ref, a[None, :], np.r_[u_max, np.inf],
                                  np.r_[u_min, b], np.zeros(m + 1, dtype=np.intc), primal_tol=1e-12)
    return x, flag, info["lam"][-1]


@pytest.mark.parametrize("m", [1, 2, 3])
def test_exact_qp_matches_daqp_and_kkt(m):
    rng = np.random.default_rng(m)
    u_ref, a, b, u_min, u_max = _random_instances(rng, 3000, m)
    sol = solve_cbf_qp(u_ref, a[:, None, :], b[:, None], u_min, u_max)
    kinds = {"inactive": 0, "active": 0, "infeasible": 0}
    for i in range(len(b)):
        x, flag, _ = _daqp(u_ref[i], a[i], b[i], u_min, u_max)
        if flag == 1:
            assert sol.feasible[i]
            np.testing.assert_allclose(sol.u[i], x, atol=1e-8)
            kinds["active" if sol.active[i] else "inactive"] += 1
        else:
            assert flag < 0 and not sol.feasible[i], (i, flag)
            kinds["infeasible"] += 1
    assert min(kinds.values()) > 300, kinds
    # KKT of the feasible ones: u = clip(u_ref + lam a), lam >= 0, complementary slackness, a.u >= b
    f = sol.feasible
    lam = sol.multiplier[:, 0]  # of min ||u - u_ref||^2: stationarity gives u = clip(u_ref + lam a / 2)
    np.testing.assert_allclose(sol.u[f], np.clip(u_ref[f] + 0.5 * lam[f, None] * a[f], u_min, u_max), atol=1e-12)
    slack = np.einsum("bm,bm->b", a[f], sol.u[f]) - b[f]
    assert np.all(lam >= 0)
    assert np.all(slack >= -1e-9)
    assert np.all(np.abs(lam[f] * slack) < 1e-8)
    # infeasible instances keep clip(u_ref); the filter replaces it by the system's fallback
    np.testing.assert_array_equal(sol.u[~f], np.clip(u_ref[~f], u_min, u_max))


def test_reported_corner_case_is_solved_exactly():
    """The only admissible input is the box corner u = 0.3 (a . u = 0.09 = b); the first breakpoint
    (u = -1, a . u = -0.3) must not be reported feasible (issue 13, item 1)."""
    s = solve_cbf_qp(np.array([[-3.0]]), np.array([[[0.3]]]), np.array([[0.09]]), np.array([-1.0]), np.array([0.3]))
    np.testing.assert_allclose(s.u, [[0.3]], rtol=1e-12)
    assert s.feasible[0]


@pytest.mark.parametrize("m", [1, 2, 3, 5])
def test_exact_qp_matches_clarabel_including_tight_corners(m):
    """Random instances, a third of them made exactly tight at the maximising corner (b = a . corner):
    the same verdict as Clarabel, every feasible answer meets its constraint, costs no more than
    Clarabel's and lies within Clarabel's accuracy of it; a tight instance's answer is the corner."""
    rng = np.random.default_rng(100 + m)
    u_ref, a, b, u_min, u_max = _random_instances(rng, 2000, m)
    corner = np.where(a > 0, u_max, u_min)
    tight = rng.random(len(b)) < 1 / 3
    b[tight] = np.einsum("bm,bm->b", a, corner)[tight]
    sol = solve_cbf_qp(u_ref, a[:, None, :], b[:, None], u_min, u_max)
    u_oracle, solved = clarabel_qp(u_ref, a[:, None, :], b[:, None], u_min, u_max)
    np.testing.assert_array_equal(sol.feasible, solved)
    f = sol.feasible
    assert (f & tight).sum() > 500 and (f & ~tight).sum() > 500 and (~f).sum() > 150
    slack = np.einsum("bm,bm->b", a, sol.u) - b
    assert np.all(slack[f] >= -1e-9 * (1 + np.abs(b[f]) + np.abs(a * sol.u).sum(axis=1)[f]))
    assert np.all((sol.u >= u_min) & (sol.u <= u_max))
    cost, cost_oracle = ((sol.u - u_ref) ** 2).sum(axis=1), ((u_oracle - u_ref) ** 2).sum(axis=1)
    assert np.all(cost[f] <= cost_oracle[f] + 1e-7 * (1 + cost_oracle[f]))
    np.testing.assert_allclose(sol.u[f], u_oracle[f], atol=1e-4)
    only_corner = f & tight & np.all(a != 0, axis=1)  # every coordinate must sit at the corner
    np.testing.assert_allclose(sol.u[only_corner], corner[only_corner], rtol=1e-12, atol=1e-12)


def test_verified_refuses_a_violating_answer():
    """A solver's answer is called feasible only if it meets its constraints within the stated tolerance."""
    from sparc.safety import QPSolution, verified

    A, b = np.array([[[1.0, 1.0]], [[1.0, 1.0]], [[1.0, 1.0]]]), np.array([[1.0], [1.0], [1.0]])
    u = np.array([[0.5, 0.5 - 1e-12], [0.5, 0.4], [0.5, 1.5]])  # rounding; violates a . u >= b; leaves the box
    sol = QPSolution(u=u, feasible=np.ones(3, bool), active=np.ones(3, bool), multiplier=np.zeros((3, 1)))
    out = verified(sol, np.zeros((3, 2)), A, b, -np.ones(2), np.ones(2))
    np.testing.assert_array_equal(out.feasible, [True, False, False])
    np.testing.assert_array_equal(out.u[1:], 0.0)  # clip(u_ref), as for every infeasible row


def test_filter_at_a_box_corner_with_zero_margin_stops():
    """A vehicle exactly d_safe from a box corner (h = 0) may not approach it: the constraint is
    -(dx / d) u >= 0, so the only admissible speed is u = 0, whatever the reference speed."""
    system = RoadVehicle1D(lane_y=0.0)
    filt = SafetyFilter(system=system, d_safe=1.0, gamma=1.0, backend="exact")
    speeds = np.linspace(0.05, 15.0, 300)[:, None]
    corner = np.array([20.0, 0.6])  # the box's lower-left corner; the vehicle sits at distance 1 from it
    region = BoxRegion(np.tile(corner + [0.5, 0.5], (300, 1, 1)), np.array([0.5, 0.5]))
    x = np.full((300, 1), corner[0] - np.sqrt(1.0 - corner[1] ** 2))
    out = filt(x, speeds, region)
    np.testing.assert_allclose(out.h, 0.0, atol=1e-12)
    assert np.all(out.u[:, 0] <= 1e-9 * (1 + speeds[:, 0])), out.u[out.u[:, 0] > 0]


def test_qp_shape_errors():
    with pytest.raises(ShapeError, match=re.escape("u_ref must be (batch, m) = (3, 2) and b (batch, K) = (3, 1); "
                                                   "got (3, 1) and (3, 1)")):
        solve_cbf_qp(np.zeros((3, 1)), np.zeros((3, 1, 2)), np.zeros((3, 1)), np.zeros(1), np.ones(1))
    with pytest.raises(ValueError, match=re.escape("the exact solver handles one constraint or one input; "
                                                   "got K=2 constraints and m=2 inputs")):
        solve_cbf_qp(np.zeros((3, 2)), np.zeros((3, 2, 2)), np.zeros((3, 2)), np.zeros(2), np.ones(2))


def test_barrier_gradient_matches_finite_differences():
    system = RoadVehicle1D(lane_y=0.0)
    region = BoxRegion(np.array([[[10.0, 1.0]]] * 3), np.array([0.5, 0.3]))
    x = np.array([[2.0], [8.0], [12.0]])
    value = region_barrier(system, x, region, 1.0)
    eps = 1e-6
    fd = (region_barrier(system, x + eps, region, 1.0).h - region_barrier(system, x - eps, region, 1.0).h) / (2 * eps)
    np.testing.assert_allclose(value.grad[:, :, 0], fd, atol=1e-6)


def test_forward_invariance_static_obstacle_closed_form():
    """Single integrator toward a static point ahead: h_{t+1} >= (1 - gamma dt) h_t >= 0 and the
    vehicle never enters the margin, for every initial gap and reference speed."""
    gamma, dt, d_safe = 2.0, 0.1, 1.0
    system = RoadVehicle1D(lane_y=0.0)
    filt = SafetyFilter(system=system, d_safe=d_safe, gamma=gamma)
    rng = np.random.default_rng(0)
    x = rng.uniform(0.0, 40.0, (500, 1))
    obstacle = BoxRegion(np.tile([[[50.0, 0.0]]], (500, 1, 1)), np.zeros(2))
    u_ref = rng.uniform(0.0, 15.0, (500, 1))
    h_prev = region_barrier(system, x, obstacle, d_safe).h[:, 0]
    h0 = h_prev.copy()
    for t in range(1, 200):
        out = filt(x, u_ref, obstacle)
        assert out.feasible.all()
        x = system.step(x, out.u, dt)
        h = region_barrier(system, x, obstacle, d_safe).h[:, 0]
        assert np.all(h >= (1 - gamma * dt) * h_prev - 1e-9)
        assert np.all(h >= h0 * (1 - gamma * dt) ** t - 1e-9)
        h_prev = h
    assert np.all(h >= 0)


def test_filter_brakes_when_infeasible():
    system = RoadVehicle1D(lane_y=0.0)
    filt = SafetyFilter(system=system, d_safe=1.0, gamma=1.0)
    region = BoxRegion(np.array([[[10.5, 0.0]]]), np.zeros(2))  # vehicle already inside the margin
    out = filt(np.array([[10.0]]), np.array([[8.0]]), region)
    assert not out.feasible[0] and out.active[0]
    assert out.u[0, 0] == 0.0


@pytest.mark.parametrize("kwargs, msg", [({"d_safe": -1.0}, "d_safe must be a finite number >= 0; got -1.0"),
                                         ({"d_safe": 1.0, "gamma": 0.0}, "gamma must be a finite number > 0; got 0.0")])
def test_filter_config_errors(kwargs, msg):
    with pytest.raises(ValueError, match=re.escape(msg)):
        SafetyFilter(system=RoadVehicle1D(), **kwargs)


@pytest.mark.parametrize("x, u_ref, batch, msg", [
    (np.zeros(3), np.zeros((3, 1)), 3, "x must have shape (any, 1); got (3,)"),
    (np.zeros((3, 1)), np.zeros((3, 2)), 3, "u_ref must have shape (any, 1); got (3, 2)"),
    (np.zeros((3, 1)), np.zeros((2, 1)), 3, "x, u_ref and the region's centre (batch, N, 2) must share the batch; "
                                            "got x (3, 1), u_ref (2, 1) and centre (3, 1, 2)"),
    (np.zeros((4, 1)), np.zeros((4, 1)), 3, "x, u_ref and the region's centre (batch, N, 2) must share the batch; "
                                            "got x (4, 1), u_ref (4, 1) and centre (3, 1, 2)"),
])
def test_filter_call_errors_name_the_shapes(x, u_ref, batch, msg):
    region = BoxRegion(np.zeros((batch, 1, 2)), np.ones(2))
    for filt in (SafetyFilter(system=RoadVehicle1D(), d_safe=1.0), PathFilter(system=RoadVehicle1D(), d_safe=1.0)):
        with pytest.raises(ShapeError, match=re.escape(msg)):
            filt(x, u_ref, region, np.ones(1))


def test_daqp_backend_is_a_dependency():
    """backend="auto" routes several agents with several inputs to daqp: it must install with the package."""
    import tomllib
    from pathlib import Path

    project = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"]
    assert any(dep.split(">")[0].split("=")[0].strip() == "daqp" for dep in project["dependencies"])


@pytest.mark.parametrize("m", [1, 2])
def test_daqp_backend_agrees_with_exact_on_one_constraint(m):
    rng = np.random.default_rng(10 + m)
    u_ref, a, b, u_min, u_max = _random_instances(rng, 500, m)
    exact = solve_cbf_qp(u_ref, a[:, None, :], b[:, None], u_min, u_max)
    general = solve_qp_daqp(u_ref, a[:, None, :], b[:, None], u_min, u_max)
    np.testing.assert_array_equal(exact.feasible, general.feasible)
    f = exact.feasible
    np.testing.assert_allclose(general.u[f], exact.u[f], atol=1e-8)
    np.testing.assert_allclose(general.multiplier[f], exact.multiplier[f], atol=1e-6)


def test_daqp_backend_kkt_with_several_constraints():
    rng = np.random.default_rng(3)
    batch, k, m = 400, 3, 2
    u_min, u_max = -np.ones(m), np.ones(m)
    u_ref = rng.uniform(-2, 2, (batch, m))
    A = rng.normal(size=(batch, k, m))
    b = rng.uniform(-1.5, 0.5, (batch, k))
    sol = solve_qp_daqp(u_ref, A, b, u_min, u_max)
    f = sol.feasible
    assert 50 < f.sum() < batch
    slack = np.einsum("bkm,bm->bk", A, sol.u) - b
    assert np.all(slack[f] >= -1e-9) and np.all(sol.multiplier >= 0)
    assert np.all(np.abs(sol.multiplier * slack)[f] < 1e-8)
    # stationarity of min ||u - u_ref||^2: 2 (u - u_ref) - A^T lam + box multipliers = 0, so the
    # gradient left over after the constraints is zero on every coordinate not at a bound
    rest = 2 * (sol.u - u_ref) - np.einsum("bkm,bk->bm", A, sol.multiplier)
    free = (sol.u > u_min + 1e-9) & (sol.u < u_max - 1e-9)
    assert np.all(np.abs(rest[f][free[f]]) < 1e-8)
    assert np.all(rest[f][(sol.u[f] >= u_max - 1e-9)] <= 1e-8)
    assert np.all(rest[f][(sol.u[f] <= u_min + 1e-9)] >= -1e-8)


def test_exact_one_input_several_constraints_matches_daqp_and_kkt():
    rng = np.random.default_rng(4)
    batch, k = 3000, 4
    u_min, u_max = np.array([0.0]), np.array([15.0])
    u_ref = rng.uniform(-2, 17, (batch, 1))
    A = rng.normal(size=(batch, k, 1))
    A[rng.random((batch, k)) < 0.1] = 0.0
    b = rng.normal(scale=6.0, size=(batch, k))
    exact = solve_cbf_qp(u_ref, A, b, u_min, u_max)
    general = solve_qp_daqp(u_ref, A, b, u_min, u_max)
    np.testing.assert_array_equal(exact.feasible, general.feasible)
    f = exact.feasible
    assert 300 < f.sum() < batch - 300
    np.testing.assert_allclose(exact.u[f], general.u[f], atol=1e-8)
    np.testing.assert_allclose(exact.multiplier[f], general.multiplier[f], atol=1e-6)
    slack = A[:, :, 0] * exact.u - b
    assert np.all(slack[f] >= -1e-9) and np.all(np.abs(exact.multiplier * slack)[f] < 1e-8)


def test_filter_with_several_pedestrians_keeps_away_from_every_region():
    system = RoadVehicle1D(lane_y=0.0)
    filt = SafetyFilter(system=system, d_safe=1.0, gamma=1.0)
    region = BoxRegion(np.array([[[20.0, 0.0], [8.0, 0.5]]]), np.array([0.2, 0.2]))
    out = filt(np.array([[0.0]]), np.array([[15.0]]), region)
    # the nearer pedestrian at 8 m binds: u <= gamma h dist / dx
    dist = np.hypot(7.8, 0.3)
    assert out.feasible[0] and out.active[0]
    np.testing.assert_allclose(out.u[0, 0], (dist - 1.0) * dist / 7.8)


def test_distance_hessian_matches_finite_differences():
    region = BoxRegion(np.zeros((4, 1, 2)), np.array([1.0, 0.5]))
    p = np.array([[3.0, 2.0], [3.0, 0.1], [-2.0, -1.5], [0.2, 0.1]])  # corner, face, corner, inside
    hess = region.distance_hessian(p)
    eps = 1e-5
    for j in range(2):
        step = np.zeros(2)
        step[j] = eps
        fd = (region.distance(p + step)[1] - region.distance(p - step)[1]) / (2 * eps)
        np.testing.assert_allclose(hess[:, 0, :, j], fd[:, 0], atol=1e-6)
    assert np.all(hess[3] == 0)


def test_second_order_barrier_keeps_a_braking_vehicle_safe():
    """Double integrator toward a static point ahead: with psi_1(0) = h_dot + gamma h >= 0 and
    enough braking, the high-order CBF keeps h >= 0 (Xiao & Belta 2021, Theorem 2)."""
    from sparc.models.vehicles import DoubleIntegrator2D

    system = DoubleIntegrator2D(brake=8.0)
    # gamma1 = gamma2 = 1/2: with the constraint active h'' + 2 g h' + g^2 h = 0 (critically damped),
    # whose largest deceleration g v0 - g^2 c at t = 0 stays within the brake limit
    g1, g2, dt, d_safe = 0.5, 0.5, 0.01, 1.0
    filt = SafetyFilter(system=system, d_safe=d_safe, gamma=g1, gamma2=g2, relative_degree=2)
    speeds = np.linspace(2.0, 15.0, 40)
    h0 = speeds / g1 + 0.5  # psi_1(0) = -v + gamma h = gamma c >= 0 with c = 0.5
    x = np.stack([50.0 - d_safe - h0, np.zeros(40), speeds, np.zeros(40)], axis=1)
    obstacle = BoxRegion(np.tile([[[50.0, 0.0]]], (40, 1, 1)), np.zeros(2))
    u_ref = np.tile([[3.0, 0.0]], (40, 1))
    worst = np.inf
    for _ in range(2500):
        out = filt(x, u_ref, obstacle)
        assert out.feasible.all()
        x = system.step(x, out.u, dt)
        worst = min(worst, out.h.min())
    assert worst >= -1e-3  # discretisation at dt = 0.01
    assert np.all(np.abs(x[:, 2]) < 0.05)  # they came to a stop in front of it


def _gap_barrier(x, region):
    """Keep the vehicle 1 m behind the nearest box's left edge along the road: h = (c_x - w_x - 1) - s."""
    from sparc.safety import BarrierValue

    h = region.lower[..., 0] - 1.0 - x[:, :1]
    return BarrierValue(h, -np.ones(h.shape + (1,)))


def test_user_barrier_replaces_the_box_distance_closed_form():
    """x_dot = u with h = e - s: the constraint -u >= -gamma h gives u = clip(min(u_ref, gamma h))."""
    system = RoadVehicle1D(lane_y=0.0)
    filt = SafetyFilter(system=system, d_safe=1.0, gamma=2.0, barrier=_gap_barrier)
    rng = np.random.default_rng(5)
    x, u_ref = rng.uniform(0, 40, (500, 1)), rng.uniform(0, 15, (500, 1))
    region = BoxRegion(np.stack([rng.uniform(10, 50, 500), np.zeros(500)], -1)[:, None, :], np.array([0.5, 0.5]))
    out = filt(x, u_ref, region)
    h = region.lower[:, 0, 0] - 1.0 - x[:, 0]
    ok = 2.0 * h >= 0  # the input box [0, 15] admits u = 0 only when h >= 0
    np.testing.assert_array_equal(out.feasible, ok)
    np.testing.assert_allclose(out.u[ok, 0], np.clip(np.minimum(u_ref[ok, 0], 2.0 * h[ok]), 0, 15), atol=1e-12)
    np.testing.assert_allclose(out.h[:, 0], h)


def test_user_barrier_errors():
    with pytest.raises(ShapeError, match=re.escape("barrier(x, region) must give h: (batch, K) and grad: (batch, K, n) "
                                                   "= (3, K, 1); got h (3, 1) and grad (3, 1)")):
        SafetyFilter(system=RoadVehicle1D(), d_safe=1.0, barrier=lambda x, r: (x, x))
    with pytest.raises(ValueError, match=re.escape("a user barrier needs relative_degree=1")):
        SafetyFilter(system=RoadVehicle1D(), d_safe=1.0, barrier=_gap_barrier, relative_degree=2)


def _bits(a):
    a = np.asarray(a)
    return a.view(np.uint64) if a.dtype == float else a


@pytest.mark.parametrize("k", [1, 2, 5])
def test_compiled_one_input_solver_is_identical_to_numpy(k):
    """One input is solved by compiled loops over the rows: every bit as the numpy code, verified
    (K = 1: _single_constraint, which serves several inputs; K > 1: the numpy _scalar_input of
    benchmarks/_baseline.py's commit). Gradients from 1e-300 to 1e300 and zero, exactly tight
    constraints, signed zeros against the bounds, infinities and NaN."""
    from baseline import baseline
    from sparc.safety import _single_constraint, verified

    scalar_input = None if k == 1 else baseline("safety")._scalar_input
    rng = np.random.default_rng(30 + k)
    special = np.array([-np.inf, -2.0, -0.0, 0.0, 0.5, np.inf, np.nan])
    grid = rng.choice(special, (20_000, 2 * k + 1))  # rows of u_ref, a and b
    for lower, upper in ((0.0, 15.0), (-0.0, 1.0), (-1.0, 0.0), (-rng.uniform(0, 3), rng.uniform(0.1, 3))):
        batch = 20_000
        u_ref = rng.uniform(-5, 20, (batch, 1)) * 10.0 ** rng.integers(-3, 3, (batch, 1))
        A = rng.normal(size=(batch, k, 1)) * 10.0 ** rng.integers(-300, 300, (batch, k, 1))
        A[rng.random((batch, k)) < 0.1] = 0.0
        b = rng.normal(scale=6.0, size=(batch, k))
        tight = rng.random((batch, k)) < 0.3
        b[tight] = (A[:, :, 0] * rng.choice([lower, upper, 1.0], (batch, k)))[tight]
        u_ref, b = np.concatenate([u_ref, grid[:, :1]]), np.concatenate([b, grid[:, 1 + k:]])
        A = np.concatenate([A, grid[:, 1:1 + k, None]])
        bounds = np.array([lower]), np.array([upper])
        with np.errstate(all="ignore"):
            new = solve_cbf_qp(u_ref, A, b, *bounds)
            ref = verified(_single_constraint(u_ref, A[:, 0], b[:, 0], *bounds) if k == 1
                           else scalar_input(u_ref, A, b, *bounds), u_ref, A, b, *bounds)
        for name in new._fields:
            np.testing.assert_array_equal(_bits(getattr(new, name)), _bits(getattr(ref, name)), err_msg=name)
        assert min(new.feasible.sum(), (~new.feasible).sum(), (new.active & new.feasible).sum()) > 1000


class _Unicycle(ControlAffineSystem):
    """A numpy unicycle ``x = (p_x, p_y, heading)``, ``u = (speed, turn rate)``, position a
    lever 0.1 ahead, a drift: three states, two inputs, a state-dependent ``g`` and jacobian."""

    state_dim, u_min, u_max = 3, np.array([0.0, -1.0]), np.array([1.0, 1.0])

    def g(self, x):
        c, s = np.cos(x[:, 2]), np.sin(x[:, 2])
        return np.stack([c, np.zeros_like(c), s, np.zeros_like(c), np.zeros_like(c), np.ones_like(c)],
                        -1).reshape(-1, 3, 2)

    def f(self, x):
        return 0.3 * np.tanh(x)  # a drift, so that Lf h is not zero

    def position(self, x):
        return np.stack([x[:, 0] + 0.1 * np.sin(x[:, 2]), x[:, 1]], -1)

    def position_jacobian(self, x):
        jac = np.zeros((len(x), 2, 3))
        jac[:, 0, 0], jac[:, 0, 2], jac[:, 1, 1] = 1.0, 0.1 * np.cos(x[:, 2]), 1.0
        return jac


def _filter_problem(rng, system, agents, batch=3000):
    """States, references and boxes with the hard cases in: points inside, on and next to a box,
    empty and infinite boxes, NaN and infinite states, references and centres, huge states."""
    n, m = system.state_dim, system.input_dim
    x = rng.uniform(-5, 5, (batch, n)) * rng.choice([1.0, 1e-3, 1e3], (batch, 1))
    u_ref = rng.uniform(-3, 15, (batch, m))
    centre = rng.uniform(-8, 8, (batch, agents, 2))
    half = rng.uniform(0, 2, (batch, agents, 2)) * (rng.random((batch, agents, 1)) > 0.1)
    p = system.position(np.where(np.isfinite(x), x, 0.0))
    on_edge = rng.random(batch) < 0.1  # the point exactly on a box's edge, or 1 ulp outside
    centre[on_edge, 0, 0] = p[on_edge, 0] + half[on_edge, 0, 0]
    centre[on_edge, 0, 1] = np.nextafter(p[on_edge, 1] - half[on_edge, 0, 1], np.inf)
    x[rng.random(batch) < 0.01, 0] = np.nan
    x[rng.random(batch) < 0.01, -1] = 1e307
    u_ref[rng.random(batch) < 0.01, 0] = np.inf
    centre[rng.random(batch) < 0.01, 0, 1] = np.nan
    half[rng.random(batch) < 0.01, 0, 0] = np.inf
    return x, u_ref, BoxRegion(centre, half)


class _NumpyDistance:
    """``region`` with the distance of numpy's clip and hypot (commit 9113a85), for
    ``SafetyFilter._second_order`` (its Hessian is numpy's too)."""

    def __init__(self, region):
        self.region = region

    def distance(self, p):
        diff = p[:, None, :] - np.clip(p[:, None, :], self.region.lower, self.region.upper)
        dist = np.hypot(diff[..., 0], diff[..., 1])
        return dist, diff / np.where(dist > 0, dist, 1.0)[..., None]

    def distance_hessian(self, p):
        return self.region.distance_hessian(p)


def _numpy_filter(filt, x, u_ref, region):
    """SafetyFilter.__call__ as numpy code (commit 9113a85): the barrier by np.hypot and einsum, the
    fault test on row sums, the answer by np.where; today's solvers (tested on their own above)."""
    from sparc.safety import _changed, solve_cbf_qp, solve_qp_daqp

    system, lo, hi = filt.system, filt.system.u_min, filt.system.u_max
    with np.errstate(all="ignore"):
        if filt.relative_degree == 2:
            h, A, b = filt._second_order(x, _NumpyDistance(region))
        else:
            dist, n = _NumpyDistance(region).distance(system.position(x))
            grad = np.einsum("bnp,bpx->bnx", n, system.position_jacobian(x))
            h = dist - filt.d_safe
            A = np.einsum("bkn,bnm->bkm", grad, system.g(x))
            b = -filt.gamma * h - np.einsum("bkn,bn->bk", grad, system.f(x))
        fault = ~np.isfinite(A.sum(axis=(1, 2)) + b.sum(axis=1) + u_ref.sum(axis=1))
    A, b = np.where(fault[:, None, None], 0.0, A), np.where(fault[:, None], 0.0, b)
    u_ref = np.where(fault[:, None], 0.0, u_ref)
    exact = filt.backend == "exact" or (filt.backend == "auto" and (h.shape[1] == 1 or system.input_dim == 1))
    sol = (solve_cbf_qp if exact else solve_qp_daqp)(u_ref, A, b, lo, hi)
    ok = sol.feasible & ~fault
    u = np.where(ok[:, None], sol.u, system.fallback_control(np.where(np.isfinite(x), x, 0.0)))
    return dict(u=u, h=h, active=~ok | np.any(_changed(u, u_ref, lo, hi), axis=1), feasible=ok, fault=fault)


@pytest.mark.parametrize("system, relative_degree", [(RoadVehicle1D(), 1), (DoubleIntegrator2D(), 1),
                                                     (DoubleIntegrator2D(), 2), (_Unicycle(), 1)],
                         ids=["road", "double-integrator", "double-integrator-order-2", "unicycle"])
@pytest.mark.parametrize("agents", [1, 3])
def test_compiled_filter_is_identical_to_the_numpy_filter(system, relative_degree, agents):
    """SafetyFilter's compiled barrier (region_barrier, BoxRegion.distance), constraint rows, fault
    test and answer against the same steps in numpy (:func:`_numpy_filter`): u, h, active, feasible
    and fault to the last bit (the sign of a NaN apart), with both backends. The unicycle's ``Lf
    h`` sums three products, which einsum adds in another order than in turn on CPUs with wide
    vectors: its ``u`` is equal within rounding (the double integrator's two zeros hide the order)."""
    rng = np.random.default_rng(40 + agents + 3 * relative_degree + system.state_dim)
    x, u_ref, region = _filter_problem(rng, system, agents)
    backends = ("auto", "daqp") if agents > 1 and system.input_dim > 1 else ("auto", "exact")
    for backend in backends:
        filt = SafetyFilter(system=system, d_safe=1.0, gamma=rng.choice([0.5, 1.0, 3.0]), backend=backend,
                            relative_degree=relative_degree)
        want, got = _numpy_filter(filt, x, u_ref, region), filt(x, u_ref, region)
        assert got.fault.any() and (~got.fault).any() and got.active.any() and (~got.feasible).any()
        for name, b in want.items():
            a = getattr(got, name)
            if isinstance(system, _Unicycle) and name == "u":
                np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14, err_msg=f"u, backend {backend}")
                continue
            if a.dtype == float:
                a, b = np.where(np.isnan(a), np.nan, a), np.where(np.isnan(b), np.nan, b)
            np.testing.assert_array_equal(_bits(a), _bits(b), err_msg=f"{name}, backend {backend}")


def test_a_finite_row_whose_sum_overflows_is_solved_not_a_fault():
    """The fault test is per entry: finite constraints near the largest float are solved (and
    checked), not answered with the fallback because their sum overflows."""
    def huge(x, region):  # two constraints h = 1e308: b = -gamma h each, their sum -inf
        return np.full((len(x), 2), 1e308), np.ones((len(x), 2, 1))

    filt = SafetyFilter(system=RoadVehicle1D(), d_safe=1.0, barrier=huge)
    out = filt(np.zeros((3, 1)), np.full((3, 1), 10.0), BoxRegion(np.zeros((3, 2, 2)), np.ones(2)))
    assert not out.fault.any() and out.feasible.all() and not out.active.any()
    np.testing.assert_array_equal(out.u, 10.0)


def test_input_bounds_of_different_shapes_are_refused():
    """The kernels read u_min and u_max input by input: both must be (m,)."""
    class Lopsided(DoubleIntegrator2D):
        @property
        def u_max(self):
            return np.array([1.0])

    for make in (lambda s: SafetyFilter(system=s, d_safe=1.0), lambda s: PathFilter(system=s, d_safe=1.0)):
        with pytest.raises(ShapeError, match=re.escape("Lopsided.u_min and u_max must have the same shape (m,) with "
                                                       "m >= 1; got (2,) and (1,)")):
            make(Lopsided())


def test_a_barrier_or_system_of_the_wrong_shape_is_refused_before_the_kernels():
    """The compiled rows index without bounds checks: a shape that passed the probe but is wrong
    at another batch is refused with the shapes named."""
    def fickle(x, region):  # right on the probe's 3 rows, one constraint short elsewhere
        k = 2 if len(x) == 3 else 1
        return np.zeros((len(x), k)), np.zeros((len(x), 2, 1))

    filt = SafetyFilter(system=RoadVehicle1D(), d_safe=1.0, barrier=fickle)
    with pytest.raises(ShapeError, match=r"gradient \(batch, K, n\).*got h \(5, 1\), gradient \(5, 2, 1\)"):
        filt(np.zeros((5, 1)), np.zeros((5, 1)), BoxRegion(np.zeros((5, 2, 2)), np.ones(2)))

    class NoBrake(RoadVehicle1D):
        def fallback_control(self, x):
            return np.zeros(len(x))

    class FickleBrake(RoadVehicle1D):  # right on the probe's 3 rows
        def fallback_control(self, x):
            return np.zeros((len(x), 1) if len(x) == 3 else len(x))

    for make in (SafetyFilter, PathFilter):
        with pytest.raises(ShapeError, match=r"NoBrake.fallback_control must give \(batch, m\) = \(3, 1\); "
                                             r"got \(3,\)"):
            make(system=NoBrake(), d_safe=1.0)
    x, u = np.array([[-10.0], [0.0], [5.0], [8.0], [9.0]]), np.full((5, 1), 10.0)
    region = BoxRegion(np.tile([0.0, RoadVehicle1D().lane_y], (5, 1, 1)), np.ones(2))  # s = 0 is inside: infeasible
    with pytest.raises(ShapeError, match=r"FickleBrake.fallback_control must give \(batch, m\) = \(5, 1\); "
                                         r"got \(5,\)"):
        SafetyFilter(system=FickleBrake(), d_safe=1.0)(x, u, region)
    with pytest.raises(ShapeError, match=r"FickleBrake.fallback_control must give"):
        PathFilter(system=FickleBrake(), d_safe=1.0)(x, u, region, lead_time=[1.0])

    class Flat(RoadVehicle1D):  # a position of the wrong shape would be read past its end
        def position(self, x):
            return super().position(x)[:, :1]

    with pytest.raises(ShapeError, match=r"Flat.position\(x\) and velocity\(x, u\) must give \(batch, 2\) = "
                                         r"\(5, 2\); got \(5, 1\), and \(5, 2\) and \(5, 2\) at u = 0 and 1"):
        PathFilter(system=Flat(), d_safe=1.0)(x, u, region, lead_time=[1.0])
