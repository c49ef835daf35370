"""The social-force pedestrians: each force term on hand-computed cases, the contour, limits, shapes, seeds;
the authors' released pedestrian against a re-derivation of their logic and on hand-computed steps."""

import json
import math
import re

import numpy as np
import pytest

from sparc.errors import ConfigError, ShapeError
from sparc.models.scenarios import AuthorsScenario
from sparc.models.social_force import (
    ReleasedSocialForceConfig,
    ReleasedSocialForcePedestrian,
    SocialForceConfig,
    SocialForcePedestrian,
    SocialForces,
    contour_distance,
    destination_force,
    destination_weight,
    motion_limits,
    pedestrian_force,
    sparseness,
    vehicle_force,
)

# A contour with round numbers: rectangle [-1.5, 2.5] x [-1.5, 1.5] (rear 1 + l_e 0.5, front 1 + l_e 0.5
# + d_ox 1, half width 1 + l_e 0.5) and, at 3 m/s with alpha_x = 1, a triangle to the tip (5.5, 0).
BOX = dict(vehicle_rear=1.0, vehicle_front=1.0, vehicle_width=2.0, l_e=0.5, d_ox=1.0, alpha_x=1.0)
ROOT5 = math.sqrt(5.0)


def _one(point):
    return np.array([[point]], dtype=float)


@pytest.mark.parametrize("point, speed, d, n", [
    # behind: closest point (-1.5, 0)
    ((-3.5, 0.0), 3.0, 2.0, (-1.0, 0.0)),
    # behind and beside: closest is the corner (-1.5, 1.5); offset (-3, 4), length 5
    ((-4.5, 5.5), 3.0, 5.0, (-0.6, 0.8)),
    # beside, left and right: |y| - 1.5
    ((0.0, 4.0), 3.0, 2.5, (0.0, 1.0)),
    ((1.0, -2.0), 3.0, 0.5, (0.0, -1.0)),
    # inside the rectangle: minus the distance to the nearer long side, pushed out sideways
    ((0.0, 0.5), 3.0, -1.0, (0.0, 1.0)),
    # ahead of the tip (5.5, 0): the projection on the edge falls beyond the tip (t = 17.25 / 11.25 > 1)
    ((7.5, 0.0), 3.0, 2.0, (1.0, 0.0)),
    # slanted edge (2.5, 1.5) -> (5.5, 0), outward normal (1.5, 3) / 3.354 = (1, 2) / sqrt 5; midpoint (4, 0.75)
    # plus sqrt 5 times the normal = (5, 2.75): distance sqrt 5
    ((5.0, 2.75), 3.0, ROOT5, (1 / ROOT5, 2 / ROOT5)),
    # the midpoint minus sqrt(5)/4 times the normal = (3.75, 0.25) is inside the triangle, sqrt(5)/4 = 0.559 deep
    ((3.75, 0.25), 3.0, -ROOT5 / 4, (1 / ROOT5, 2 / ROOT5)),
    ((3.75, -0.25), 3.0, -ROOT5 / 4, (1 / ROOT5, -2 / ROOT5)),
    # beside the front corner: closest is the corner (2.5, 1.5), offset (1, 2)
    ((3.5, 3.5), 3.0, ROOT5, (1 / ROOT5, 2 / ROOT5)),
    # stopped vehicle: no triangle, (4.5, 0.5) is 2 m ahead of the front edge x = 2.5
    ((4.5, 0.5), 0.0, 2.0, (1.0, 0.0)),
    # on the front edge of a stopped vehicle: distance 0, the edge's normal
    ((2.5, 0.5), 0.0, 0.0, (1.0, 0.0)),
])
def test_contour_distance_and_normal_on_hand_cases(point, speed, d, n):
    got_d, got_n = contour_distance(np.zeros((1, 2)), np.array([[speed, 0.0]]), _one(point),
                                    config=SocialForceConfig(**BOX))
    np.testing.assert_allclose(got_d, [[d]], atol=1e-12)
    np.testing.assert_allclose(got_n, [[n]], atol=1e-12)


def test_contour_follows_the_vehicle_position_and_heading():
    rng = np.random.default_rng(0)
    points = rng.uniform(-8, 8, (1, 50, 2))
    config = SocialForceConfig(**BOX)
    d, n = contour_distance(np.zeros((1, 2)), np.array([[3.0, 0.0]]), points, config=config)
    turn = np.array([[0.0, -1.0], [1.0, 0.0]])  # +90 degrees: heading +y
    d2, n2 = contour_distance(np.array([[10.0, 12.0]]), np.array([[0.0, 3.0]]), points @ turn.T + [10.0, 12.0],
                              config=config)
    np.testing.assert_allclose(d2, d, atol=1e-12)
    np.testing.assert_allclose(n2, n @ turn.T, atol=1e-12)


def test_contour_distance_outside_is_the_euclidean_distance_to_the_polygon():
    config = SocialForceConfig(**BOX)
    corners = np.array([[-1.5, -1.5], [-1.5, 1.5], [2.5, 1.5], [5.5, 0.0], [2.5, -1.5], [-1.5, -1.5]])
    s = np.linspace(0, 1, 4001)[:, None]
    boundary = np.concatenate([a + s * (b - a) for a, b in zip(corners[:-1], corners[1:])])
    points = np.random.default_rng(1).uniform(-6, 9, (1, 400, 2))
    d, n = contour_distance(np.zeros((1, 2)), np.array([[3.0, 0.0]]), points, config=config)
    brute = np.linalg.norm(points[0, :, None, :] - boundary[None], axis=-1).min(axis=1)
    outside = d[0] > 0
    assert outside.sum() > 300
    np.testing.assert_allclose(d[0, outside], brute[outside], atol=2e-3)
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0)


def test_default_contour_dimensions():
    # rear 1.2 + 0.2151011, front 1.0 + 0.2151011 + 0.510985 = 1.7260861, half width 0.6 + 0.2151011 = 0.8151011
    p, v = np.array([[30.0, 12.0]]), np.array([[0.0, 0.0]])
    y = np.array([[[30.0, 12.0 + 0.8151011 + 1.0], [30.0 - 1.4151011 - 2.0, 12.0], [30.0 + 1.7260861 + 0.5, 12.0]]])
    d, _ = contour_distance(p, v, y)
    np.testing.assert_allclose(d, [[1.0, 2.0, 0.5]], atol=1e-12)
    # at 10 m/s the triangle reaches 1.7260861 + 13.94358 = 15.6696661 m ahead
    d, _ = contour_distance(p, np.array([[10.0, 0.0]]), np.array([[[30.0 + 15.6696661 + 1.0, 12.0]]]))
    np.testing.assert_allclose(d, [[1.0]], atol=1e-12)


# Vehicle force with A = 100 N, b = 1 /m, lambda = 0.5, R = 0: F = 100 exp(-d) (0.5 + 0.25 (1 + cos phi)) n.
SIMPLE = SocialForceConfig(**BOX, A_veh=100.0, b_veh=1.0, lambda_veh=0.5, radius=0.0)


@pytest.mark.parametrize("point, vehicle_speed, walker_velocity, expected", [
    # beside (d = 2.5), stopped vehicle, walking straight at it: cos phi = 1 -> 100 e^-2.5 = 8.2085
    ((0.0, 4.0), 0.0, (0.0, -1.0), (0.0, 8.2084999)),
    # beside, moving with the vehicle (relative velocity 0 -> -heading = (-1, 0)), vehicle straight below:
    # cos phi = 0 -> 0.75 * 8.2085 = 6.1563749
    ((0.0, 4.0), 3.0, (3.0, 0.0), (0.0, 6.1563749)),
    # 2 m ahead of the tip, at rest: relative velocity (-3, 0) points at the vehicle -> 100 e^-2 = 13.533528
    ((7.5, 0.0), 3.0, (0.0, 0.0), (13.5335283, 0.0)),
    # 2 m behind, at rest: relative velocity (-3, 0) points away from the vehicle -> 0.5 * 13.533528 = 6.766764
    ((-3.5, 0.0), 3.0, (0.0, 0.0), (-6.7667642, 0.0)),
    # inside (d = -1), walking away: no anisotropy -> 100 e^1 = 271.82818, outward
    ((0.0, 0.5), 3.0, (0.0, 1.0), (0.0, 271.8281828)),
])
def test_vehicle_force_on_hand_cases(point, vehicle_speed, walker_velocity, expected):
    got = vehicle_force(np.zeros((1, 2)), np.array([[vehicle_speed, 0.0]]), _one(point), _one(walker_velocity),
                        config=SIMPLE)
    np.testing.assert_allclose(got, [[expected]], rtol=1e-7, atol=1e-9)


def test_vehicle_force_uses_the_pedestrian_radius_and_the_paper_parameters():
    # R = 0.5 turns d = 2.5 into 2.0: 100 e^-2 = 13.533528
    config = SocialForceConfig(**BOX, A_veh=100.0, b_veh=1.0, lambda_veh=0.5, radius=0.5)
    got = vehicle_force(np.zeros((1, 2)), np.zeros((1, 2)), _one((0.0, 4.0)), _one((0.0, -1.0)), config=config)
    np.testing.assert_allclose(got, [[(0.0, 13.5335283)]], rtol=1e-7)
    # Table 2 values, 1 m beside a vehicle at 10 m/s, pedestrian at rest: d - R = 0.73,
    # exp(-2.613755 * 0.73) = 0.14837074; cos phi = 0 -> 0.3119132 + 0.6880868 / 2 = 0.6559566;
    # 777.5852 * 0.14837074 * 0.6559566 = 75.678297
    got = vehicle_force(np.array([[0.0, 12.5]]), np.array([[10.0, 0.0]]), _one((0.0, 12.5 + 0.8151011 + 1.0)),
                        np.zeros((1, 1, 2)))
    np.testing.assert_allclose(got, [[(0.0, 75.678297)]], rtol=1e-7)


@pytest.mark.parametrize("force, beta", [
    (0.0, 1.0), (199.7455, 1.0),
    (436.1971, 0.5),            # (F_1 + F_2) / 2
    (300.0, 0.78800207),        # (672.6487 - 300) / 472.9032; SPARC's released code gives 1 here
    (672.6487, 0.0), (1000.0, 0.0),
])
def test_destination_switches_off_between_the_thresholds(force, beta):
    np.testing.assert_allclose(destination_weight(force), beta, rtol=1e-7, atol=1e-12)


def test_destination_force_on_hand_cases():
    y = np.array([[[42.0, 19.0], [42.0, 0.0]]])
    v = np.array([[[0.2, 0.5], [0.0, 0.0]]])
    # 1 m before the goal: v_d = 1.394293 / sqrt 2 = 0.98591404; F = 545.3125 (0 - 0.2, 0.98591404 - 0.5)
    # = (-109.0625, 264.97500). 20 m before: v_d = 1.394293 * 20 / sqrt 401 = 1.3925534; F = (0, 759.37677)
    expected = np.array([[[-109.0625, 264.97500], [0.0, 759.37677]]])
    np.testing.assert_allclose(destination_force(y, v, np.zeros((1, 2))), expected, rtol=1e-7)
    np.testing.assert_allclose(destination_force(y, v, np.full((1, 2), 436.1971)), 0.5 * expected, rtol=1e-6)
    np.testing.assert_array_equal(destination_force(y, v, np.full((1, 2), 672.6487)), np.zeros((1, 2, 2)))


# Pedestrian interaction with Table 2 values and R = 0.27 (pair boundary distance d = |y_j - y_i| - 0.54):
# M_rep(d) = 301.028 / 1.5602 (0.7801 - d + sqrt((0.7801 - d)^2 + 0.45971243^2)),
# M_nav(d) = 410.875 / 3.1784016 (1.5892008 - d + sqrt((1.5892008 - d)^2 + 0.41745^2)).
@pytest.mark.parametrize("y, v, expected", [
    # at rest 1 m apart: d = 0.46, M_rep = 169.84256, A_sin = 0.1 + 0.9 / 2 = 0.55 -> 93.413408 apart;
    # zero relative velocity: no navigation
    ([(0.0, 0.0), (1.0, 0.0)], [(0.0, 0.0), (0.0, 0.0)], [(-93.413408, 0.0), (93.413408, 0.0)]),
    # overlapping by 0.1 m: collision 9825.125 * 0.1 = 982.5125 plus 0.55 * M_rep(-0.1) = 0.55 * 361.38617
    ([(0.0, 0.0), (0.44, 0.0)], [(0.0, 0.0), (0.0, 0.0)], [(-1181.2749, 0.0), (1181.2749, 0.0)]),
    # pedestrian 0 walks (1, -1) toward pedestrian 1 (at rest) 2 m ahead: d = 1.46.
    # repulsion on 0: M_rep = 27.172223, cos phi = 1/sqrt 2, A_sin = 0.1 + 0.9 (1 + 0.70711) / 2 = 0.86819805
    # -> 23.590871 along -x; on 1 (at rest): 0.55 * 27.172223 = 14.944723 along +x.
    # navigation: M_nav = 73.191593, angle between u = v_i - v_j and n_ij is pi/4 for both, exp(-pi/4) = 0.45593813
    # -> 33.370838; on 0: u . t = (1, -1) . (0, -1) > 0, along t = (0, -1); on 1: (-1, 1) . (0, 1) > 0, along (0, 1)
    ([(0.0, 0.0), (2.0, 0.0)], [(1.0, -1.0), (0.0, 0.0)], [(-23.590871, -33.370838), (14.944723, 33.370838)]),
])
def test_pedestrian_force_on_hand_cases(y, v, expected):
    got = pedestrian_force(np.array([y], float), np.array([v], float))
    np.testing.assert_allclose(got, [expected], rtol=1e-7)


def test_pedestrian_force_alone_or_coincident_is_zero():
    np.testing.assert_array_equal(pedestrian_force(np.ones((3, 1, 2)), np.ones((3, 1, 2))), np.zeros((3, 1, 2)))
    same = pedestrian_force(np.ones((1, 2, 2)), np.array([[[1.0, 0.0], [0.0, 1.0]]]))
    np.testing.assert_array_equal(same, np.zeros((1, 2, 2)))


def _pedestrian_force_loop(y, v, c):
    """The same equations, one pair at a time."""
    out = np.zeros_like(y)
    s = np.full(y.shape[:2], np.inf)
    for b in range(y.shape[0]):
        for i in range(y.shape[1]):
            for j in range(y.shape[1]):
                r = y[b, j] - y[b, i]
                dc = float(np.hypot(*r))
                if i == j or dc == 0:
                    continue
                n, t, d = r / dc, np.array([r[1], -r[0]]) / dc, dc - 2 * c.radius
                speed = float(np.hypot(*v[b, i]))
                cos_i = float(n @ v[b, i]) / speed if speed > 0 else 0.0
                u = v[b, i] - v[b, j]
                cos_u = float(n @ u) / float(np.hypot(*u)) if np.any(u) else 0.0
                m_rep = c.F_rep / (2 * c.d_rep) * (c.d_rep - d + math.hypot(c.d_rep - d, c.sigma_rep))
                m_nav = c.F_nav / (2 * c.d_nav) * (c.d_nav - d + math.hypot(c.d_nav - d, c.sigma_nav))
                radial = c.alpha_col * max(-d, 0.0) + m_rep * (c.lambda_rep + (1 - c.lambda_rep) * (1 + cos_i) / 2)
                nav = m_nav * math.exp(-c.lambda_nav * math.acos(max(-1.0, min(1.0, cos_u)))) * np.sign(u @ t)
                out[b, i] += -radial * n + nav * t
                angle = math.acos(max(-1.0, min(1.0, cos_i)))
                weight = 1 - c.lambda_S * angle / math.pi
                if angle < math.radians(c.S_fov / 2) and d < c.S_range and weight > 0:
                    s[b, i] = min(s[b, i], d / weight)
    return out, s


def test_vectorised_interaction_matches_a_loop_over_pairs():
    rng = np.random.default_rng(2)
    y, v = rng.uniform(0, 3, (4, 6, 2)), rng.normal(size=(4, 6, 2))
    v[0, 1] = 0.0
    forces, s = _pedestrian_force_loop(y, v, SocialForceConfig())
    np.testing.assert_allclose(pedestrian_force(y, v), forces, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(sparseness(y, v), s, rtol=1e-12)
    assert np.isfinite(s).sum() > 5


@pytest.mark.parametrize("other, expected", [
    ((0.0, 1.54), 1.0),                                            # straight ahead, d = 1.54 - 0.54
    ((1.54 / math.sqrt(2), 1.54 / math.sqrt(2)), 1.8779343),       # 45 degrees: 1 / (1 - 1.87 / 4)
    ((1.54, 0.0), np.inf),                                         # 90 degrees: outside the 121.4 degree view
    ((0.0, 5.0), np.inf),                                          # d = 4.46 beyond 3.665375
])
def test_sparseness_on_hand_cases(other, expected):
    y = np.array([[(0.0, 0.0), other]])
    v = np.array([[(0.0, 1.0), (0.0, 0.0)]])
    # the neighbour is at rest (cos phi = 0 < cos 60.7 degrees): it sees no one
    np.testing.assert_allclose(sparseness(y, v), [[expected, np.inf]], rtol=1e-7)


@pytest.mark.parametrize("s, force, v_lim, a_lim", [
    (np.inf, 0.0, 1.7, 2.5),              # alone, no vehicle: the normal limits
    (1.0, 0.0, 1.7, 2.4782037),           # 0.68 + 2.994062 (1 - 0.39941)
    (0.2, 0.0, 0.83411281, 0.68),         # 0.3 + 3.9761 (0.2 - 0.06566917); a at the dense value
    (-0.5, 0.0, 0.3, 0.68),               # overlapping: the dense values
    (np.inf, 60.0, 1.7, 3.0915579),       # 2.5 + 0.09775474 (60 - 53.94855)
    (np.inf, 400.0, 2.0165275, 5.0),      # 1.7 + 0.001577598 (400 - 199.3611)
    (np.inf, 1000.0, 2.5, 5.0),           # both at their maxima
])
def test_motion_limits_on_hand_cases(s, force, v_lim, a_lim):
    got_v, got_a = motion_limits(s, force)
    np.testing.assert_allclose([got_v, got_a], [v_lim, a_lim], rtol=1e-7)


def _quiet(**kw):
    return SocialForcePedestrian(SocialForceConfig(sigma=(0.0, 0.0), **kw))


def test_acceleration_and_speed_caps():
    model = _quiet()
    p, v_car = np.array([[0.0, 12.5]]), np.array([[10.0, 0.0]])
    # inside the contour: d - R = (0.2 - 0.8151011) - 0.27 = -0.8851011,
    # |F_veh| = 777.5852 exp(2.613755 * 0.8851011) = 7860.70 N > F_2, so a_lim = 5 and v_lim = 2.5
    inside = _one((0.0, 12.7))
    f = model.forces(p, v_car, inside, np.zeros((1, 1, 2)))
    np.testing.assert_allclose(f.vehicle, [[(0.0, 7860.6977)]], rtol=1e-7)
    np.testing.assert_array_equal(f.destination, np.zeros((1, 1, 2)))  # switched off above F_2
    velocity, state = model.step(p, v_car, inside, np.zeros((1, 1, 2)), np.random.default_rng(0))
    np.testing.assert_allclose(velocity, [[(0.0, 0.5)]], atol=1e-12)   # dt * 5 m/s^2, outward
    np.testing.assert_array_equal(state, velocity)                      # the state is the velocity
    velocity, _ = model.step(p, v_car, inside, _one((0.0, 10.0)), np.random.default_rng(0))
    np.testing.assert_allclose(velocity, [[(0.0, 2.5)]], atol=1e-12)   # 10 + 0.5 capped to 2.5
    # far from the vehicle and alone: a_lim = 2.5 and v_lim = 1.7
    far, away = _one((42.0, 0.0)), np.array([[-500.0, 12.5]])
    velocity, _ = model.step(away, v_car, far, np.zeros((1, 1, 2)), np.random.default_rng(0))
    np.testing.assert_allclose(velocity, [[(0.0, 0.25)]], atol=1e-12)  # F_des = 759 N -> 9.5 m/s^2, capped
    velocity, _ = model.step(away, v_car, far, _one((0.0, 3.0)), np.random.default_rng(0))
    np.testing.assert_allclose(velocity, [[(0.0, 1.7)]], atol=1e-12)


def test_fixed_limits_of_the_released_code_are_a_configuration():
    model = _quiet(v_dense=2.5, v_normal=2.5, a_dense=5.0, a_normal=5.0)
    velocity, _ = model.step(np.array([[-500.0, 12.5]]), np.zeros((1, 2)), _one((42.0, 0.0)), _one((0.0, 3.0)),
                             np.random.default_rng(0))
    np.testing.assert_allclose(velocity, [[(0.0, 2.5)]], atol=1e-12)


def test_noise_is_added_to_the_velocity_along_and_across_the_road():
    model = SocialForcePedestrian()
    far, away = _one((42.0, 0.0)), np.array([[-500.0, 12.5]])
    velocity, _ = model.step(away, np.zeros((1, 2)), far, np.zeros((1, 1, 2)), np.random.default_rng(5))
    z = np.random.default_rng(5).standard_normal((1, 1, 2))
    np.testing.assert_allclose(velocity, [[(0.1 * z[0, 0, 0], 0.25 + 0.5 * z[0, 0, 1])]], atol=1e-12)


@pytest.mark.parametrize("n", [1, 9])
def test_shapes(n):
    rng = np.random.default_rng(3)
    model = SocialForcePedestrian()
    p = np.column_stack([rng.uniform(20, 40, 4), np.full(4, 12.5)])
    v_car = np.column_stack([rng.uniform(0, 15, 4), np.zeros(4)])
    y = np.stack([rng.uniform(40, 44, (4, n)), rng.uniform(0, 8, (4, n))], axis=-1)
    state = model.initial_state(y, np.random.default_rng(0))
    np.testing.assert_array_equal(state, np.zeros((4, n, 2)))
    for _ in range(3):
        velocity, state = model.step(p, v_car, y, state, rng)
        assert velocity.shape == state.shape == (4, n, 2)
        assert np.all(np.isfinite(velocity))
        y = y + 0.1 * velocity
    f = model.forces(p, v_car, y, state)
    assert f.vehicle.shape == f.destination.shape == f.pedestrian.shape == f.total.shape == (4, n, 2)
    assert f.speed_limit.shape == f.acceleration_limit.shape == (4, n)


def test_same_seed_same_velocities_and_the_same_amount_of_randomness():
    model = SocialForcePedestrian()
    p, v_car = np.array([[30.0, 12.5], [0.0, 12.5]]), np.array([[5.0, 0.0], [15.0, 0.0]])
    y = np.random.default_rng(4).uniform(0, 8, (2, 9, 2)) + [38.0, 0.0]
    state = np.random.default_rng(5).normal(size=(2, 9, 2))
    a, _ = model.step(p, v_car, y, state, np.random.default_rng(7))
    b, _ = model.step(p, v_car, y, state, np.random.default_rng(7))
    c, _ = model.step(p, v_car, y, state, np.random.default_rng(8))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    rng1, rng2 = np.random.default_rng(7), np.random.default_rng(7)
    model.step(p, v_car, y, state, rng1)
    model.step(p + 3.0, 0.0 * v_car, y[::-1], 0.0 * state, rng2)
    assert rng1.standard_normal() == rng2.standard_normal()


def test_to_dict_is_json_and_holds_every_parameter():
    d = SocialForcePedestrian().to_dict()
    assert d["model"] == "SocialForcePedestrian" and d["k_des"] == 545.3125 and d["sigma"] == [0.1, 0.5]
    assert d["revision"] == SocialForcePedestrian.revision == 2  # stored results of revision 1 miss the store
    assert len(d) == 2 + len(SocialForceConfig.__dataclass_fields__)
    json.dumps(d)


def test_sample_velocity_points_to_the_stateful_api():
    with pytest.raises(NotImplementedError, match=re.escape("use state = initial_state(y0, rng) once")):
        SocialForcePedestrian().sample_velocity(np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 1, 2)), None)


@pytest.mark.parametrize("kwargs, message", [
    (dict(F_1=700.0), "SocialForceConfig needs 0 <= F_1 < F_2; got F_1=700.0, F_2=672.6487"),
    (dict(dt=0.0), "SocialForceConfig.dt must be > 0; got 0.0"),
    (dict(radius=-0.1), "SocialForceConfig.radius must be >= 0; got -0.1"),
    (dict(lambda_veh=1.5), "SocialForceConfig.lambda_veh must be in [0, 1]; got 1.5"),
    (dict(sigma=(0.1,)), "SocialForceConfig.sigma must be two finite numbers >= 0; got (0.1,)"),
    (dict(sigma=0.1), "SocialForceConfig.sigma must be two finite numbers >= 0; got 0.1"),
    (dict(k_des=math.nan), "SocialForceConfig.k_des must be a finite number; got nan"),
    (dict(v_normal=3.0), "SocialForceConfig needs v_dense <= v_normal <= v_max; got 0.3, 3.0, 2.5"),
    (dict(S_fov=400.0), "SocialForceConfig.S_fov must be in (0, 360] degrees; got 400.0"),
])
def test_config_errors_name_the_value(kwargs, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        SocialForceConfig(**kwargs)


@pytest.mark.parametrize("p, v_car, y, state, message", [
    (np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 3)), np.zeros((2, 3)),
     "y must have shape (any, any, 2); got (2, 3)"),
    (np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 3, 2)), np.zeros((2, 1, 2)),
     "state must have the shape of y (batch, N, 2) = (2, 3, 2); got (2, 1, 2)"),
    (np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((4, 3, 2)), np.zeros((4, 3, 2)),
     "y must have shape (batch, N, 2) with batch = 2 (the vehicle's); got (4, 3, 2)"),
    (np.zeros((2, 2)), np.zeros((3, 2)), np.zeros((2, 3, 2)), np.zeros((2, 3, 2)),
     "vehicle_velocity must have the shape of vehicle_position (batch, 2) = (2, 2); got (3, 2)"),
])
def test_shape_errors_name_expected_and_received(p, v_car, y, state, message):
    with pytest.raises(ShapeError, match=re.escape(message)):
        SocialForcePedestrian().step(p, v_car, y, state, np.random.default_rng(0))


# ---------------------------------------------------------------------------------------------
# The authors' released pedestrian (walker_logic_SF of GitHub Yangming911/Conformal_Tube_MPC)


def _released_oracle(car_v, car, walker, velocity, c):
    """The released logic re-derived, one pedestrian at a time: world coordinates with the vehicle
    along +x, the influence point on the contour, phi by arccos, the destination thresholds tested
    as their code tests them (``|F| <= F_2`` on, else ``|F| >= F_1`` off; F_1 < F_2)."""
    x_r, x_f, h = -(c.vehicle_rear + c.l_e), c.vehicle_front + c.l_e + c.d_ox, c.vehicle_width / 2 + c.l_e
    ext = c.alpha_x * abs(car_v)
    rel = walker - car

    def segment(a, b):
        a, b = np.asarray(a, float), np.asarray(b, float)
        t = min(1.0, max(0.0, float((rel - a) @ (b - a)) / float((b - a) @ (b - a))))
        q = a + t * (b - a)
        return q, float((rel - q) @ (rel - q))

    influence = None
    if rel[0] > x_f:
        top = h * (1 - (rel[0] - x_f) / ext) if ext > 0 else 0.0
        if not (ext > 0 and rel[0] <= x_f + ext and -top <= rel[1] <= top):
            (q1, s1), (q2, s2), (q3, s3) = (segment((x_f, h), (x_f + ext, 0)), segment((x_f, -h), (x_f + ext, 0)),
                                            segment((x_f, h), (x_f, -h)))
            influence = car + (q1 if s1 <= s2 and s1 <= s3 else q2 if s2 <= s3 else q3)
    elif not (x_r <= rel[0] and -h <= rel[1] <= h):
        influence = car + np.array([min(max(rel[0], x_r), x_f), min(max(rel[1], -h), h)])
    force = np.zeros(2)
    if influence is not None and np.any(walker != influence):
        d = math.dist(walker, influence)
        n = (walker - influence) / d
        speed = math.hypot(*velocity)
        phi = 0.0 if speed == 0 else math.acos(max(-1.0, min(1.0, float(-n @ velocity) / speed)))
        force = c.A_veh * math.exp(-c.b_veh * d) * (c.lambda_veh + (1 - c.lambda_veh) * (1 + math.cos(phi)) / 2) * n
    force = force * [c.force_along, c.force_across]
    magnitude, f_1, f_2 = math.hypot(*force), 199.7455, c.F_off
    beta = 1.0 if magnitude <= f_2 else 0.0 if magnitude >= f_1 else 1 - (magnitude - f_2) / (f_1 - f_2)
    goal = np.array([c.goal_x, c.goal_y])
    desired = c.v_0 * (goal - walker) / np.sqrt((goal - walker) ** 2 + c.sigma_des ** 2)
    a = (force + beta * c.k_des * (desired - velocity)) / c.mass
    if math.hypot(*a) > c.a_max:
        a = a / math.hypot(*a) * c.a_max
    v = velocity + c.dt * a
    return v / math.hypot(*v) * c.v_max if math.hypot(*v) > c.v_max else v


def _released_states(rng, batch):
    """Vehicles on y = 12 at 0-15 m/s; pedestrians around them, in every part of the contour and beyond."""
    car = np.column_stack([rng.uniform(0, 50, batch), np.full(batch, 12.0)])
    car_v = np.column_stack([rng.uniform(0, 15, batch) * (rng.random(batch) > 0.1), np.zeros(batch)])
    y = car[:, None, :] + np.stack([rng.uniform(-6, 26, (batch, 3)), rng.uniform(-5, 5, (batch, 3))], axis=-1)
    v = rng.normal(size=(batch, 3, 2)) * (rng.random((batch, 3, 1)) > 0.1)
    return car, car_v, y, v


def test_released_pedestrian_matches_the_released_logic_step_by_step():
    model = ReleasedSocialForcePedestrian()
    c = model.config
    car, car_v, y, v = _released_states(np.random.default_rng(11), 400)
    for _ in range(5):  # chained steps from the same states: the state is the returned velocity
        velocity, state = model.step(car, car_v, y, v, np.random.default_rng(0))
        expected = np.array([[_released_oracle(car_v[b, 0], car[b], y[b, i], v[b, i], c) for i in range(3)]
                             for b in range(len(car))])
        # 1e-12 m/s but for rounding: their cos(arccos(c)) loses digits where |c| is near 1, and the
        # vehicle force is then multiplied by 100
        np.testing.assert_allclose(velocity, expected, rtol=0, atol=3e-12)
        y, v, car = y + c.dt * velocity, state, car + c.dt * car_v
    # every part of the contour was visited: frozen inside, the rectangle's sides, the triangle's edges
    f = model.forces(car, car_v, y, v)
    rel = y - car[:, None, :]
    frozen = np.all(f.vehicle == 0, axis=-1)
    assert frozen.sum() > 20 and (~frozen & (rel[..., 0] > 1.7260861)).sum() > 200
    assert (np.hypot(*f.vehicle.transpose(2, 0, 1)) > c.F_off).sum() > 20            # destination switched off


@pytest.mark.parametrize("car, car_v, walker, velocity, expected", [
    # vehicle far away (exp underflows to 0): 1 m before the goal, F_des = 545.3125 (0 - 0.2, 0.98591404 - 0.5)
    # = (-109.0625, 264.975), a = (-1.36328125, 3.3121875) (|a| = 3.58 < 5): v' = v + 0.1 a
    ((-1000.0, 12.0), 0.0, (30.0, 19.0), (0.2, 0.5), (0.063671875, 0.83121875)),
    # beside a stopped vehicle, inside its contour (|y - 12| = 0.5 < 0.8151011): no vehicle force, the goal
    # pulls with 545.3125 * 1.3670... > 5 m/s^2 * 80 kg: capped, 0.5 m/s up, through the stopped car
    ((30.0, 12.0), 0.0, (30.0, 12.5), (0.0, 0.0), (0.0, 0.5)),
    # 1 m behind a stopped vehicle (x = 30 - 1.4151011 - 1), at rest: F = 777.5852 e^-2.613755 = 56.99 N
    # along -x, times 100 = 5699 N > F_off: no destination force, a = -71 m/s^2 capped to -5
    ((30.0, 12.0), 0.0, (27.5848989, 12.0), (0.0, 0.0), (-0.5, 0.0)),
    # at 2.5 m/s up, 1 m from the goal, the vehicle far away: a = 545.3125 (0.98591404 - 2.5) / 80 = -10.32 m/s^2,
    # capped to -5: v' = 2.5 - 0.5
    ((-1000.0, 12.0), 0.0, (30.0, 19.0), (0.0, 2.5), (0.0, 2.0)),
    # 0.5 m beside a vehicle stopped at (30, 12), at rest: d = 0.5, n = +y, cos phi = 1:
    # F = 777.5852 e^-1.3068775 = 210.45940 N, times 0.2 = 42.09188 N < F_off; the goal 6.6848989 m ahead:
    # v_d = 1.394293 * 6.6848989 / sqrt(6.6848989^2 + 1) = 1.3789..., F_des = 545.3125 v_d = 751.94 N;
    # a = 794.03 / 80 = 9.93 m/s^2, capped: 0.5 m/s up
    ((30.0, 12.0), 0.0, (30.0, 12.0 + 0.8151011 + 0.5), (0.0, 0.0), (0.0, 0.5)),
])
def test_released_pedestrian_on_hand_cases(car, car_v, walker, velocity, expected):
    model = ReleasedSocialForcePedestrian()
    got, _ = model.step(np.array([car]), np.array([[car_v, 0.0]]), _one(walker), _one(velocity), None)
    np.testing.assert_allclose(got, [[expected]], rtol=1e-8, atol=1e-12)


def test_released_pedestrian_is_deterministic_and_passes_the_agent_checks():
    from sparc.checks import check_agent

    check_agent(ReleasedSocialForcePedestrian(), agents=3)
    model, rng = ReleasedSocialForcePedestrian(), np.random.default_rng(3)
    car, car_v, y, v = _released_states(np.random.default_rng(4), 20)
    state = rng.bit_generator.state
    a, _ = model.step(car, car_v, y, v, rng)
    assert rng.bit_generator.state == state                  # draws nothing
    np.testing.assert_array_equal(a, model.step(car, car_v, y, v, None)[0])
    assert np.all(np.hypot(a[..., 0], a[..., 1]) <= 2.5 + 1e-12)
    d = model.to_dict()
    assert d["model"] == "ReleasedSocialForcePedestrian" and d["force_along"] == 100.0 and "sigma" not in d


def test_released_pedestrians_through_the_authors_scenario():
    """Whole episodes: reference control at 15 m/s collides as often as the authors' released code
    reports (17.4 % of 1000 episodes; the issue's port gave 17.42 % of 1e5), every pedestrian keeps
    below 2.5 m/s, and every episode ends (the vehicle passes 50 m or everyone reaches y = 20)."""
    from sparc.control import ReferenceController
    from sparc.simulation import simulate

    scenario = AuthorsScenario(pedestrians=1, pedestrian_model="released")
    res = simulate(scenario, ReferenceController(), episodes=3000, seed=5, record=200)
    rate = res.summary.collided.mean()
    assert abs(rate - 0.1742) < 3.3 * math.sqrt(0.1742 * 0.8258 / 3000)
    assert np.all(res.summary.length < scenario.steps)
    speed = np.linalg.norm(res.trajectories.agent_velocity(scenario.dt), axis=-1)
    assert np.all(speed[res.trajectories.valid()] <= 2.5 + 1e-9)
    assert scenario.to_dict()["pedestrian_model"] == "released"
    assert scenario.agent.config.goal_x == scenario.start_x


@pytest.mark.parametrize("make, error, message", [
    (lambda: ReleasedSocialForceConfig(v_max=0.0), ConfigError, "ReleasedSocialForceConfig.v_max must be > 0; got 0.0"),
    (lambda: ReleasedSocialForceConfig(lambda_veh=2.0), ConfigError,
     "ReleasedSocialForceConfig.lambda_veh must be in [0, 1]; got 2.0"),
    (lambda: ReleasedSocialForceConfig(k_des=math.inf), ConfigError,
     "ReleasedSocialForceConfig.k_des must be a finite number; got inf"),
    (lambda: ReleasedSocialForcePedestrian(SocialForceConfig()), ConfigError,
     "config must be a ReleasedSocialForceConfig; got SocialForceConfig"),
    (lambda: AuthorsScenario(pedestrian_model="yang"), ValueError,
     "unknown AuthorsScenario.pedestrian_model 'yang'; choose one of 'paper', 'released'"),
    (lambda: AuthorsScenario(pedestrian_model="released", social_force={"sigma": (0.1, 0.5)}), TypeError,
     "unexpected keyword argument 'sigma'"),
])
def test_released_configuration_errors_name_the_value(make, error, message):
    with pytest.raises(error, match=re.escape(message)):
        make()


def _paper_states(rng, batch, agents):
    """Vehicles on y = 12.5, some stopped; pedestrians beside, ahead of and inside the contour, some
    at rest, some coincident, some sharing the vehicle's velocity."""
    p = np.column_stack([rng.uniform(0, 50, batch), np.full(batch, 12.5)])
    v_car = np.column_stack([rng.uniform(0, 15, batch) * (rng.random(batch) > 0.2), np.zeros(batch)])
    y = np.stack([p[:, None, 0] + rng.uniform(-5, 20, (batch, agents)), rng.uniform(8, 17, (batch, agents))], axis=-1)
    v = rng.normal(size=(batch, agents, 2)) * (rng.random((batch, agents, 1)) > 0.15)
    if agents > 1:
        y[:20, 1] = y[:20, 0]                        # coincident pedestrians
        y[20:60, 1] = y[20:60, 0] + rng.uniform(-0.6, 0.6, (40, 2))   # overlapping bodies
    v[60:80, 0] = v_car[60:80]                       # at rest relative to the vehicle
    return p, v_car, y, v


def _assert_close_vectors(got, expected, what, tol=1e-11):
    """``|got - expected| <= tol |expected|`` for each vector of a ``(batch, N, 2)`` array (each number
    otherwise), infinities and NaN where they are."""
    got, expected = np.atleast_1d(got), np.atleast_1d(expected)
    finite = np.isfinite(expected)
    np.testing.assert_array_equal(got[~finite], expected[~finite], err_msg=what)
    size = np.where(finite, expected, 0.0)
    diff = np.where(finite, got, 0.0) - size
    if expected.ndim == 3 and expected.shape[-1] == 2:  # (batch, N, 2): vectors; (batch, N): numbers
        diff, size = np.hypot(diff[..., 0], diff[..., 1]), np.hypot(size[..., 0], size[..., 1])
    assert np.all(np.abs(diff) <= tol * np.abs(size)), (what, np.max(np.abs(diff) / np.maximum(np.abs(size), 1e-300)))


@pytest.mark.parametrize("agents", [1, 3, 9])
def test_compiled_paper_model_matches_the_numpy_implementation(agents):
    """Every force, limit and step of the compiled model against the numpy code it replaced, which
    takes every norm with ``hypot`` where the kernels take ``sqrt(x^2 + y^2)`` (3 ulp apart). Those
    ulp grow to ~1e-12 of a vector on these states (pedestrians on and inside the contour, whose
    normal is ill-conditioned there, coincident or at rest): 1e-11 is the tolerance; the
    pedestrian-interaction force, which takes no such norm, is equal to the last bit."""
    from baseline import baseline

    old = baseline("social_force")
    rng = np.random.default_rng(agents)
    p, v_car, y, v = _paper_states(rng, 600, agents)
    new_model, old_model = SocialForcePedestrian(), old.SocialForcePedestrian()
    for name, got, expected in zip(SocialForces._fields, new_model.forces(p, v_car, y, v),
                                   old_model.forces(p, v_car, y, v)):
        _assert_close_vectors(got, expected, name)
    for _ in range(3):                               # chained steps, the same noise
        got, _ = new_model.step(p, v_car, y, v, np.random.default_rng(9))
        expected, _ = old_model.step(p, v_car, y, v, np.random.default_rng(9))
        _assert_close_vectors(got, expected, "step")
        y, v = y + 0.1 * expected, expected
    np.testing.assert_array_equal(pedestrian_force(y, v), old.pedestrian_force(y, v))
    for fn, args in ((contour_distance, (p, v_car, y)), (vehicle_force, (p, v_car, y, v)), (pedestrian_force, (y, v)),
                     (sparseness, (y, v)), (destination_force, (y, v, rng.uniform(0, 900, y.shape[:2]))),
                     (destination_weight, (rng.uniform(0, 900, (7, 3)),)),
                     (motion_limits, (np.r_[np.inf, rng.uniform(-1, 4, 50)], rng.uniform(0, 900, 51)))):
        got, expected = fn(*args), getattr(old, fn.__name__)(*args)
        for g, e in zip(*((o if isinstance(o, tuple) else (o,)) for o in (got, expected))):
            _assert_close_vectors(g, e, fn.__name__)


def test_paper_model_keeps_scratch_arrays_per_thread_and_pickles_without_them():
    import pickle
    import threading

    model = SocialForcePedestrian()
    p, v_car, y, v = _paper_states(np.random.default_rng(3), 100, 4)
    first, _ = model.step(p, v_car, y, v, np.random.default_rng(1))
    again, _ = model.step(p, v_car, y, v, np.random.default_rng(1))    # the same scratch arrays, reused
    np.testing.assert_array_equal(first, again)
    copy = pickle.loads(pickle.dumps(model))
    assert "_local" in copy.__dict__ and not hasattr(copy._local, "scratch")
    np.testing.assert_array_equal(copy.step(p, v_car, y, v, np.random.default_rng(1))[0], first)
    results = []                       # threads stepping one model at once get their own scratch arrays
    threads = [threading.Thread(target=lambda: results.append(model.step(p, v_car, y, v, np.random.default_rng(1))[0]))
               for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 4 and all(np.array_equal(r, first) for r in results)


@pytest.mark.parametrize("agents", [1, 2, 9])
@pytest.mark.parametrize("config", [SocialForceConfig(), SocialForceConfig(F_v0=-60.0, F_a0=-30.0)],
                         ids=["paper", "negative_thresholds"])
def test_fused_paper_step_is_the_composition_of_the_public_force_functions(agents, config):
    """One step (one compiled pass after numpy's exp/arccos) against vehicle_force, destination_force,
    pedestrian_force, sparseness and motion_limits composed with the velocity update in numpy, on
    states with coincident and overlapping pedestrians, pedestrians at rest and stopped vehicles;
    also with thresholds below 0, where the limits depend on ``|F_veh|`` everywhere."""
    p, v_car, y, v = _paper_states(np.random.default_rng(20 + agents), 400, agents)
    v[80:100] = 0.0                                  # pedestrians at rest
    model = SocialForcePedestrian(config)
    f_veh = vehicle_force(p, v_car, y, v, config=config)

    def length(x):  # the kernels' norm
        return np.sqrt(x[..., 0] * x[..., 0] + x[..., 1] * x[..., 1])

    norm = length(f_veh)
    f_des, f_ped = destination_force(y, v, norm, config=config), pedestrian_force(y, v, config=config)
    v_lim, a_lim = motion_limits(sparseness(y, v, config=config), norm, config=config)

    def scaled(x, limit):
        size = length(x)
        return x * np.where(size > limit, limit / np.where(size > 0, size, 1.0), 1.0)[..., None]

    noise = np.random.default_rng(7).standard_normal(y.shape) * config.sigma
    expected = scaled(v + config.dt * scaled((f_veh + f_des + f_ped) / config.mass, a_lim) + noise, v_lim)
    got, state = model.step(p, v_car, y, v, np.random.default_rng(7))
    np.testing.assert_allclose(got, expected, rtol=1e-13, atol=1e-13)
    assert state is got
    forces = model.forces(p, v_car, y, v)
    for name, g, e in zip(SocialForces._fields, forces, (f_veh, f_des, f_ped, v_lim, a_lim)):
        np.testing.assert_allclose(g, e, rtol=1e-13, atol=1e-13, err_msg=name)
    # the limits of |F_veh| to the last bit: the same norm
    np.testing.assert_array_equal(forces.speed_limit, v_lim)
    np.testing.assert_array_equal(forces.acceleration_limit, a_lim)
