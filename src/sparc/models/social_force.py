"""Social-force pedestrians reacting to one vehicle and to each other (Yang, Ozguner and Redmill 2020).

D. Yang, U. Ozguner, K. Redmill, "A social force based pedestrian motion model considering
multi-pedestrian interaction with a vehicle", ACM Trans. Spatial Algorithms Syst. 6(2), 2020;
the pedestrian model of the SPARC authors' released code. Each pedestrian ``i`` is a point
mass ``m`` of radius ``R`` with its own velocity ``v_i``; per control period ``dt``:

    ``F_i  = F_des,i + F_veh,i + sum_j F_ij``
    ``a_i  = F_i / m``, scaled down to ``|a_i| <= a_lim(S_i, |F_veh,i|)``
    ``v_i' = v_i + dt a_i + xi_i``, ``xi_i ~ N(0, diag(sigma_x^2, sigma_y^2))``, scaled down to ``|v_i'| <= v_lim``
    ``y_i' = y_i + dt v_i'``  (the velocity :meth:`SocialForcePedestrian.step` returns)

Sources of the parameters (comments in :class:`SocialForceConfig`):

- [T2] Table 2 of Yang et al. 2020, with the values of the first author's implementation
  (``params_SocialForceYang`` in ``social_force_yang.py``); SPARC's released code, which cites
  Table 2, has the same values wherever it has the parameter, except the three
  pedestrian-interaction gains of item 6 below.
- [Yang] the first author's implementation, outside Table 2 (pedestrian body ``R``, ``m``).
- [SPARC] the SPARC authors' released code (GitHub ``Yangming911/Conformal_Tube_MPC``,
  ``envs/dynamics_social_force.py``, ``utils/constants.py``).

The paper's equations are taken from the first author's implementation (the paper's text was
not at hand). Where SPARC's released code departs from them, this module follows the paper:

1. Destination switch ``beta``: linear from 1 at ``|F_veh| = F_1`` to 0 at ``F_2``. SPARC's
   code tests the thresholds in swapped order, so it switches abruptly at ``F_2``.
2. Inside the virtual contour the vehicle force continues with a negative distance, along the
   outward normal and without anisotropy. SPARC's code sets it to zero there ("freezing").
3. Anisotropy angle: between the pedestrian's velocity *relative to the vehicle*,
   ``v_i - v_veh``, and the direction from the pedestrian to the vehicle's reference point.
   SPARC's code uses the pedestrian's own velocity and the direction to the contour point.
4. Distances are between the pedestrian's boundary (radius ``R``) and the contour or the other
   pedestrian's boundary. SPARC's code uses the pedestrian's centre.
5. Speed and acceleration limits depend on the vehicle force and the crowd's sparseness and
   reach ``v_max = 2.5`` m/s and ``a_max = 5`` m/s^2 only under a strong vehicle force.
   SPARC's code caps at 2.5 and 5 always.
6. Pedestrian interaction: collision, repulsion and navigation as in the paper, with the [T2]
   gains 9825.125, 301.028 and 410.875. SPARC's code (multi-pedestrian version) has 982.125,
   30.028 and 41.875, a piecewise decay, a Gaussian anisotropy in the relative-velocity angle,
   and scales the vehicle force by 100 along the road and 0.2 across it.

Kept from SPARC's code (the paper has a goal point and no noise): the goal is the line
``y = goal_y``, ``v_d`` has no component along the road, ``sigma_des = 1`` (the first author's
code has 0.3, under ``sqrt(d^2 + sigma_des)``), and Gaussian velocity noise. Our choices: the
vehicle heads along its velocity (``+x`` when stopped); a pedestrian at rest relative to the
vehicle is treated as moving against the vehicle's heading (the first author's code nudges the
relative velocity to ``(-0.01, 0)`` in the vehicle's frame); no navigation force when the
lateral relative velocity is exactly zero (the first author's code flips a coin, which would
make the randomness drawn depend on the state).

:class:`ReleasedSocialForcePedestrian` is the other side of these choices: the pedestrian of
SPARC's released code as its benchmark runs it (``walker_logic_SF``), differences listed there.

Arrays: vehicle position and velocity ``(batch, 2)``, pedestrian positions and velocities
``(batch, N, 2)``; everything is vectorised over episodes and pedestrians. The arithmetic runs in
numba-compiled loops, one pedestrian or pair at a time; ``exp`` and ``arccos`` of the paper's
model run as numpy ufuncs between them (numba's libm differs from numpy's SIMD versions in the
last bit), and every norm is ``sqrt(x^2 + y^2)`` (:func:`sparc._numerics.norm2d`, within 3 ulp of
``hypot`` at a fifth of its cost): a step is numpy's vectorised evaluation of the same equations
with ``hypot`` to within a few ulp.
"""

from __future__ import annotations

import math
import threading
from collections import namedtuple
from dataclasses import asdict, dataclass, fields
from typing import NamedTuple

import numpy as np

from sparc._compiled import kernel
from sparc._numerics import norm2d
from sparc._validation import as_array
from sparc.agents import AgentModel
from sparc.errors import ConfigError, ShapeError

__all__ = [
    "SocialForceConfig",
    "SocialForces",
    "SocialForcePedestrian",
    "ReleasedSocialForceConfig",
    "ReleasedSocialForcePedestrian",
    "contour_distance",
    "vehicle_force",
    "destination_weight",
    "destination_force",
    "pedestrian_force",
    "sparseness",
    "motion_limits",
]


@dataclass(frozen=True, kw_only=True)
class SocialForceConfig:
    """Every parameter of the social-force pedestrian (SI units; sources in the module docstring)."""

    # scene
    dt: float = 0.1                          # [SPARC] s, control period
    goal_y: float = 20.0                     # [SPARC] m, pedestrians head for the line y = goal_y
    sigma: tuple[float, float] = (0.1, 0.5)  # [SPARC] m/s, velocity noise std per step (along x, across y)
    # pedestrian body
    mass: float = 80.0                       # [Yang] kg (also SPARC)
    radius: float = 0.27                     # [Yang] m, R: virtual boundary of a pedestrian
    # vehicle body, around the vehicle's reference point
    vehicle_rear: float = 1.2                # [SPARC] m, l_r
    vehicle_front: float = 1.0               # [SPARC] m, l_f
    vehicle_width: float = 1.2               # [SPARC] m, l_w
    # virtual contour
    l_e: float = 0.2151011                   # [T2] m, extension on every side
    d_ox: float = 0.510985                   # [T2] m, extra extension in front
    alpha_x: float = 1.394358                # [T2] s, triangle length per unit of vehicle speed
    # vehicle force
    A_veh: float = 777.5852                  # [T2] N
    b_veh: float = 2.613755                  # [T2] 1/m
    lambda_veh: float = 0.3119132            # [T2] anisotropy
    # destination force
    k_des: float = 545.3125                  # [T2] N s/m, feedback gain
    v_0: float = 1.394293                    # [T2] m/s, desired speed
    sigma_des: float = 1.0                   # [SPARC] m, slow-down length near the goal
    F_1: float = 199.7455                    # [T2] N, vehicle force where the destination force starts to fade
    F_2: float = 672.6487                    # [T2] N, vehicle force where it is off
    # pedestrian-pedestrian interaction
    alpha_col: float = 9825.125              # [T2] N/m, collision stiffness
    d_rep: float = 0.7801                    # [T2] m, repulsion range
    F_rep: float = 301.028                   # [T2] N, repulsion at contact
    sigma_rep: float = 0.45971243            # [T2] m, repulsion smoothing
    lambda_rep: float = 0.1                  # [T2] repulsion anisotropy
    d_nav: float = 1.5892008                 # [T2] m, navigation range
    F_nav: float = 410.875                   # [T2] N, navigation at contact
    sigma_nav: float = 0.41745               # [T2] m, navigation smoothing
    lambda_nav: float = 1.0                  # [T2] 1/rad, navigation anisotropy
    # sparseness (local density)
    S_range: float = 3.665375                # [T2] m, neighbours farther than this are ignored
    S_fov: float = 121.39191                 # [T2] degrees, field of view
    lambda_S: float = 1.87                   # [T2] anisotropy of the sparseness
    # speed limit v_lim(S, |F_veh|)
    v_max: float = 2.5                       # [T2] m/s
    v_normal: float = 1.7                    # [T2] m/s
    v_dense: float = 0.3                     # [T2] m/s
    beta_vS: float = 3.9761                  # [T2] 1/s, speed per unit of sparseness
    S_v0: float = 0.06566917                 # [T2] m
    beta_vF: float = 0.001577598             # [T2] m/(s N), speed per unit of vehicle force
    F_v0: float = 199.3611                   # [T2] N
    # acceleration limit a_lim(S, |F_veh|)
    a_max: float = 5.0                       # [T2] m/s^2
    a_normal: float = 2.5                    # [T2] m/s^2
    a_dense: float = 0.68                    # [T2] m/s^2
    beta_aS: float = 2.994062                # [T2] 1/s^2
    S_a0: float = 0.39941                    # [T2] m
    beta_aF: float = 0.09775474              # [T2] 1/kg, acceleration per unit of vehicle force
    F_a0: float = 53.94855                   # [T2] N

    def __post_init__(self):
        if not isinstance(self.sigma, (tuple, list)) or len(self.sigma) != 2 or not all(
                _finite(s) and s >= 0 for s in self.sigma):
            raise ConfigError(f"SocialForceConfig.sigma must be two finite numbers >= 0; got {self.sigma!r}")
        _check_config(self, positive=("dt", "mass", "vehicle_rear", "vehicle_front", "vehicle_width", "sigma_des",
                                      "d_rep", "d_nav", "v_dense", "a_dense"),
                      nonnegative=("radius", "l_e", "d_ox", "alpha_x", "A_veh", "b_veh", "k_des", "v_0",
                                   "alpha_col", "F_rep", "sigma_rep", "F_nav", "sigma_nav", "lambda_nav", "S_range",
                                   "lambda_S", "beta_vS", "beta_vF", "beta_aS", "beta_aF"),
                      unit=("lambda_veh", "lambda_rep"))
        if not 0 < self.S_fov <= 360:
            raise ConfigError(f"SocialForceConfig.S_fov must be in (0, 360] degrees; got {self.S_fov!r}")
        if not 0 <= self.F_1 < self.F_2:
            raise ConfigError(f"SocialForceConfig needs 0 <= F_1 < F_2; got F_1={self.F_1!r}, F_2={self.F_2!r}")
        if not self.v_dense <= self.v_normal <= self.v_max:
            raise ConfigError("SocialForceConfig needs v_dense <= v_normal <= v_max; got "
                              f"{self.v_dense!r}, {self.v_normal!r}, {self.v_max!r}")
        if not self.a_dense <= self.a_normal <= self.a_max:
            raise ConfigError("SocialForceConfig needs a_dense <= a_normal <= a_max; got "
                              f"{self.a_dense!r}, {self.a_normal!r}, {self.a_max!r}")


def _check_config(config, *, positive=(), nonnegative=(), unit=()) -> None:
    """Every scalar field of ``config`` finite, those named ``> 0``, ``>= 0`` or in ``[0, 1]``."""
    label = type(config).__name__
    for f in fields(config):
        value = getattr(config, f.name)
        if f.name != "sigma" and not _finite(value):
            raise ConfigError(f"{label}.{f.name} must be a finite number; got {value!r}")
    for names, ok, bound in ((positive, lambda v: v > 0, "> 0"), (nonnegative, lambda v: v >= 0, ">= 0"),
                             (unit, lambda v: 0 <= v <= 1, "in [0, 1]")):
        for name in names:
            if not ok(getattr(config, name)):
                raise ConfigError(f"{label}.{name} must be {bound}; got {getattr(config, name)!r}")


def _finite(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


# ---------------------------------------------------------------------------------------------
# Boundary checks


def _check_vehicle(vehicle_position, vehicle_velocity):
    p = as_array(vehicle_position, "vehicle_position", shape=(None, 2))
    vv = as_array(vehicle_velocity, "vehicle_velocity", shape=(None, 2))
    if vv.shape != p.shape:
        raise ShapeError(f"vehicle_velocity must have the shape of vehicle_position (batch, 2) = {p.shape}; "
                         f"got {vv.shape}")
    return p, vv


def _check_agents(y, velocity, batch: int | None, name: str = "velocity"):
    y = as_array(y, "y", shape=(None, None, 2))
    if batch is not None and y.shape[0] != batch:
        raise ShapeError(f"y must have shape (batch, N, 2) with batch = {batch} (the vehicle's); got {y.shape}")
    if velocity is None:
        return y, None
    velocity = as_array(velocity, name, shape=(None, None, 2))
    if velocity.shape != y.shape:
        raise ShapeError(f"{name} must have the shape of y (batch, N, 2) = {y.shape}; got {velocity.shape}")
    return y, velocity


# ---------------------------------------------------------------------------------------------
# Compiled kernels. Arithmetic runs in numba, one pedestrian (or pair) at a time, in the order the
# equations below state it; exp and arccos run as numpy ufuncs between the kernels (numpy's SIMD
# versions, not libm's) and norms as sqrt(x^2 + y^2) (sparc._numerics.norm2d). A step is
# two passes over each episode: the geometry (:func:`_vehicle_kernel`, :func:`_pair_cosines_kernel`),
# numpy's exp and arccos of it, then every force, limit and the velocity (:func:`_step_kernel`).


_TINY = 1e-300
_PaperParameters = namedtuple("_PaperParameters", [f.name for f in fields(SocialForceConfig) if f.name != "sigma"])


def _parameters(c: SocialForceConfig) -> _PaperParameters:
    """The config's scalar fields as a namedtuple, which the kernels (and the helpers below, as ``c``) take."""
    return _PaperParameters(**{k: float(v) for k, v in asdict(c).items() if k != "sigma"})


@kernel
def _heading(vx, vy):
    """Unit heading ``(e_x, e_y)`` (``+x`` when stopped) and speed of one vehicle."""
    speed = norm2d(vx, vy)
    if speed > 0:
        return vx / speed, vy / speed, speed
    return 1.0, 0.0, speed


@kernel
def _frame(vx, vy, c):
    """:func:`_heading` ``(e_x, e_y)`` of one vehicle, the length ``alpha_x |v_veh|`` of its contour's
    triangle and the length ``|(length, h)|`` of the triangle's slanted edges."""
    ex, ey, speed = _heading(vx, vy)
    length = c.alpha_x * speed                    # triangle from (x_f, +-h) to its tip (x_f + length, 0)
    return ex, ey, length, norm2d(length, 0.5 * c.vehicle_width + c.l_e)


@kernel
def _contour(rx, ry, ex, ey, length, edge, c):
    """Signed distance and outward normal ``(d, n_x, n_y)`` of one pedestrian at ``r = y - p`` (see
    :func:`contour_distance`) from a vehicle heading ``e`` whose triangle is ``length`` long with
    slanted edges ``edge = |(length, h)|`` long."""
    x, yl = rx * ex + ry * ey, ry * ex - rx * ey      # along the heading, to its left
    side = 1.0 if yl >= 0 else -1.0
    ay = abs(yl)                                      # mirrored: the contour is symmetric about its axis
    x_r = -(c.vehicle_rear + c.l_e)
    x_f = c.vehicle_front + c.l_e + c.d_ox
    h = 0.5 * c.vehicle_width + c.l_e
    mx, my = h / edge, length / edge                  # outward normal of the slanted edge (mirrored side)
    t = min(max(((x - x_f) * length - (ay - h) * h) / (edge * edge), 0.0), 1.0)
    behind, front = x < x_r, x >= x_f
    qx = x_r if behind else (x_f + t * length if front else x)
    qy = min(ay, h) if behind else (h * (1.0 - t) if front else h)
    inside = (x - x_f) * mx + (ay - h) * my < 0 if front else (not behind and ay < h)
    dx, dy = x - qx, ay - qy
    dist = norm2d(dx, dy)
    sign = -1.0 if inside else 1.0
    if dist > 0:
        nx, ny = sign * dx / dist, side * (sign * dy / dist)
    else:                                             # on the contour: the edge's normal
        nx, ny = (mx, side * my) if front else (0.0, side * 1.0)
    return sign * dist, nx * ex - ny * ey, nx * ey + ny * ex


@kernel
def _contour_kernel(p, vv, y, c, d, n):
    """:func:`_contour` for every episode and pedestrian: ``d: (batch, N)``, ``n: (batch, N, 2)``."""
    for b in range(y.shape[0]):
        ex, ey, length, edge = _frame(vv[b, 0], vv[b, 1], c)
        for i in range(y.shape[1]):
            d[b, i], n[b, i, 0], n[b, i, 1] = _contour(y[b, i, 0] - p[b, 0], y[b, i, 1] - p[b, 1], ex, ey, length,
                                                       edge, c)


@kernel
def _vehicle_kernel(p, vv, y, v, c, exponent, n, anisotropy):
    """The parts of :func:`vehicle_force` before its ``exp``, each ``[b, i]``: ``exponent = -b_veh (d - R)``
    ``(batch, N)``, the contour's normal ``n`` ``(batch, N, 2)`` and ``A_sin(phi)`` ``(batch, N)``."""
    for b in range(y.shape[0]):
        ex, ey, length, edge = _frame(vv[b, 0], vv[b, 1], c)
        for i in range(y.shape[1]):
            d, n[b, i, 0], n[b, i, 1] = _contour(y[b, i, 0] - p[b, 0], y[b, i, 1] - p[b, 1], ex, ey, length, edge, c)
            exponent[b, i] = -c.b_veh * (d - c.radius)
            wx, wy = v[b, i, 0] - vv[b, 0], v[b, i, 1] - vv[b, 1]
            w = norm2d(wx, wy)
            if w == 0:                                # at rest relative to the vehicle: moving against its heading
                wx, wy, w = -ex, -ey, 1.0
            gx, gy = p[b, 0] - y[b, i, 0], p[b, 1] - y[b, i, 1]
            g = norm2d(gx, gy)
            cos_phi = min(max((gx * wx + gy * wy) / (g * w), -1.0), 1.0) if g > 0 else 1.0
            anisotropy[b, i] = 1.0 if d - c.radius < 0 else c.lambda_veh + (1.0 - c.lambda_veh) * 0.5 * (1.0 + cos_phi)


@kernel
def _vehicle_term(e, n, anisotropy, b, i, c):
    """``F_veh = A_veh e A_sin n`` of pedestrian ``i`` of episode ``b`` from :func:`_vehicle_kernel`'s
    arrays, ``e = exp(exponent)``."""
    magnitude = c.A_veh * e[b, i] * anisotropy[b, i]
    return magnitude * n[b, i, 0], magnitude * n[b, i, 1]


@kernel
def _vehicle_force_kernel(e, n, anisotropy, c, out):
    """:func:`_vehicle_term` for every episode and pedestrian into ``out: (batch, N, 2)``."""
    for b in range(out.shape[0]):
        for i in range(out.shape[1]):
            out[b, i, 0], out[b, i, 1] = _vehicle_term(e, n, anisotropy, b, i, c)


# The pair kernels take the pedestrians across episodes, ``y, v: (N, 2, batch)``, and pair arrays
# ``(N (N - 1) / 2, ..., batch)`` (pair ``k`` in the row-major order of ``(i, j)``, ``i < j``), so that
# their innermost loop runs over episodes in SIMD lanes; error_model="numpy" (no ZeroDivisionError
# check, which would stop that) is safe as no divisor is zero: each is ``max(., _TINY)`` or a constant.


@kernel(error_model="numpy")
def _pair(y, v, i, j, b):
    """``n_ij = (y_j - y_i) / |y_j - y_i|``, ``|y_j - y_i|`` and ``u = v_i - v_j`` of one pair (zero
    normal for coincident pedestrians). Swapping ``i`` and ``j`` negates ``n_ij`` and ``u`` exactly."""
    rx, ry = y[j, 0, b] - y[i, 0, b], y[j, 1, b] - y[i, 1, b]
    dc = math.sqrt(rx * rx + ry * ry)
    inv = 1.0 / max(dc, _TINY)
    return rx * inv, ry * inv, dc, v[i, 0, b] - v[j, 0, b], v[i, 1, b] - v[j, 1, b]


@kernel(error_model="numpy")
def _speed(v, i, b):
    """``max(|v_i|, _TINY)``."""
    return max(math.sqrt(v[i, 0, b] * v[i, 0, b] + v[i, 1, b] * v[i, 1, b]), _TINY)


@kernel(error_model="numpy")
def _pair_cosines_kernel(y, v, cos_u, cos_v, clip_v):
    """For each pair ``k = (i, j)``: ``cos psi`` (psi between ``u`` and ``n_ij``, 0 for ``u = 0``) clipped
    to [-1, 1] into ``cos_u: (P, batch)``; ``cos phi_i = n_ij . v_i / |v_i|`` and ``cos phi_j = n_ji . v_j / |v_j|``
    (0 at rest) into ``cos_v[k, 0], cos_v[k, 1]: (P, 2, batch)`` and clipped into ``clip_v`` (same shape)."""
    agents, k = y.shape[0], 0
    for i in range(agents):
        for j in range(i + 1, agents):
            for b in range(y.shape[2]):
                nx, ny, _, ux, uy = _pair(y, v, i, j, b)
                cos_u[k, b] = min(max((ux * nx + uy * ny) / max(math.sqrt(ux * ux + uy * uy), _TINY), -1.0), 1.0)
                cos_i = (nx * v[i, 0, b] + ny * v[i, 1, b]) / _speed(v, i, b)
                cos_j = ((-nx) * v[j, 0, b] + (-ny) * v[j, 1, b]) / _speed(v, j, b)
                cos_v[k, 0, b], clip_v[k, 0, b] = cos_i, min(max(cos_i, -1.0), 1.0)
                cos_v[k, 1, b], clip_v[k, 1, b] = cos_j, min(max(cos_j, -1.0), 1.0)
            k += 1


def _pair_angles(cos_u, clip_v, c) -> None:
    """In place, as numpy ufuncs: ``cos_u -> exp(-lambda_nav psi)`` and ``clip_v -> phi``."""
    np.exp(np.multiply(-c.lambda_nav, np.arccos(cos_u, out=cos_u), out=cos_u), out=cos_u)
    np.arccos(clip_v, out=clip_v)


@kernel(error_model="numpy")
def _decay(d, d0, magnitude, smoothing):
    """``M / (2 d0) (d0 - d + sqrt((d0 - d)^2 + sigma^2))``: ``M (1 - d / d0)`` smoothed around ``d0``."""
    e = d0 - d
    return (magnitude / (2.0 * d0)) * (e + math.sqrt(e * e + smoothing * smoothing))


@kernel(error_model="numpy")
def _nearer(nearest, cos_phi, angle, d, c, cos_fov):
    """``min(nearest, d / (1 - lambda_S phi / pi))`` for a neighbour in view (``cos phi > cos_fov``,
    positive weight), else ``nearest``."""
    weight = 1.0 - c.lambda_S * angle / math.pi
    return min(nearest, d / max(weight, _TINY)) if cos_phi > cos_fov and weight > 0 else nearest


@kernel(error_model="numpy")
def _pair_forces_kernel(y, v, c, cos_fov, nav_angle, cos_v, view_angle, force, s):
    """``sum_j F_ij`` into ``force: (N, 2, batch)`` and the sparseness into ``s: (N, batch)`` (see
    :func:`pedestrian_force`, :func:`sparseness`) from :func:`_pair_cosines_kernel`'s ``cos_v`` and
    :func:`_pair_angles`' ``nav_angle[k] = exp(-lambda_nav psi)``, ``view_angle[k] = (phi_i, phi_j)``.
    Each pair is evaluated once (its distance, navigation force and repulsion magnitude are the same
    from both sides); each pedestrian's terms are added in the order of ``j``, as the sum states them."""
    force[:] = 0.0
    s[:] = np.inf
    agents, k = y.shape[0], 0
    for i in range(agents):
        for j in range(i + 1, agents):
            for b in range(y.shape[2]):
                nx, ny, dc, ux, uy = _pair(y, v, i, j, b)
                d = dc - 2.0 * c.radius
                tx, ty = ny, -nx                                    # right of n_ij
                along = ux * tx + uy * ty
                nav = _decay(d, c.d_nav, c.F_nav, c.sigma_nav) * nav_angle[k, b] * (
                    1.0 if along > 0 else (-1.0 if along < 0 else 0.0))
                collide, repel = c.alpha_col * max(-d, 0.0), _decay(d, c.d_rep, c.F_rep, c.sigma_rep)
                cos_i, cos_j = cos_v[k, 0, b], cos_v[k, 1, b]
                radial = collide + repel * (c.lambda_rep + (1.0 - c.lambda_rep) * 0.5 * (1.0 + cos_i))
                force[i, 0, b] += nav * tx - radial * nx
                force[i, 1, b] += nav * ty - radial * ny
                radial = collide + repel * (c.lambda_rep + (1.0 - c.lambda_rep) * 0.5 * (1.0 + cos_j))
                force[j, 0, b] += nav * (-ny) - radial * (-nx)      # seen from j: n_ji = -n_ij, t_ji = -t_ij
                force[j, 1, b] += nav * nx - radial * (-ny)
                if dc > 0 and d < c.S_range:                        # coincident: no neighbour in view
                    s[i, b] = _nearer(s[i, b], cos_i, view_angle[k, 0, b], d, c, cos_fov)
                    s[j, b] = _nearer(s[j, b], cos_j, view_angle[k, 1, b], d, c, cos_fov)
            k += 1


@kernel
def _beta(force_norm, c):
    """``clip((F_2 - |F_veh|) / (F_2 - F_1), 0, 1)``."""
    return min(max((c.F_2 - force_norm) / (c.F_2 - c.F_1), 0.0), 1.0)


@kernel
def _limits(s, force_norm, c):
    """``(v_lim, a_lim)`` of :func:`motion_limits` for one pedestrian."""
    v_lim = (c.v_dense + min(c.beta_vS * max(s - c.S_v0, 0.0), c.v_normal - c.v_dense)
             + min(c.beta_vF * max(force_norm - c.F_v0, 0.0), c.v_max - c.v_normal))
    a_lim = (c.a_dense + min(c.beta_aS * max(s - c.S_a0, 0.0), c.a_normal - c.a_dense)
             + min(c.beta_aF * max(force_norm - c.F_a0, 0.0), c.a_max - c.a_normal))
    return v_lim, a_lim


@kernel
def _destination(y_y, vx, vy, force_norm, c):
    """``F_des`` of :func:`destination_force` for one pedestrian at height ``y_y`` moving at ``(vx, vy)``."""
    delta = c.goal_y - y_y
    vd_y = c.v_0 * delta / math.sqrt(delta * delta + c.sigma_des * c.sigma_des)
    gain = c.k_des * _beta(force_norm, c)
    return -gain * vx, gain * (vd_y - vy)


@kernel
def _beta_kernel(force_norm, c, out):
    """:func:`_beta` over a flat array."""
    for k in range(force_norm.size):
        out[k] = _beta(force_norm[k], c)


@kernel
def _limits_kernel(s, force_norm, c, v_lim, a_lim):
    """:func:`_limits` over flat arrays."""
    for k in range(s.size):
        v_lim[k], a_lim[k] = _limits(s[k], force_norm[k], c)


@kernel
def _destination_kernel(y, v, force_norm, c, out):
    """:func:`_destination` for every episode and pedestrian into ``out: (batch, N, 2)``."""
    for b in range(y.shape[0]):
        for i in range(y.shape[1]):
            out[b, i, 0], out[b, i, 1] = _destination(y[b, i, 1], v[b, i, 0], v[b, i, 1], force_norm[b, i], c)


@kernel
def _scaled(x, y, limit):
    """``(x, y)`` scaled down to norm ``<= limit``."""
    norm = norm2d(x, y)
    factor = limit / norm if norm > limit else 1.0
    return x * factor, y * factor


@kernel
def _step_kernel(y, v, c, e, n, anisotropy, pairs, noise, sigma_x, sigma_y, f_veh, f_des, f_ped, v_lim, a_lim, out):
    """Every force, the limits and the velocity of a step from the geometry (:func:`_vehicle_kernel`,
    :func:`_pair_angles`): ``sum_j F_ij`` and ``S`` (:func:`_pair_forces_kernel` on ``pairs``, its
    arguments after ``c``), then per pedestrian ``F_veh`` (:func:`_vehicle_term`), ``F_des`` and
    ``(v_lim, a_lim)`` of ``|F_veh|``, and
    ``scale_{v_lim}(v + dt scale_{a_lim}((F_veh + F_des + F_ped) / m) + (sigma_x, sigma_y) noise)``
    into ``out``. Writes the forces and limits (``(batch, N, 2)``, ``(batch, N)``) on the way."""
    _pair_forces_kernel(pairs[0], pairs[1], c, *pairs[2:])
    pair_force, s = pairs[-2], pairs[-1]
    for b in range(y.shape[0]):
        for i in range(y.shape[1]):
            fx, fy = _vehicle_term(e, n, anisotropy, b, i, c)
            force_norm = norm2d(fx, fy)
            gx, gy = _destination(y[b, i, 1], v[b, i, 0], v[b, i, 1], force_norm, c)
            px, py = pair_force[i, 0, b], pair_force[i, 1, b]
            v_lim[b, i], a_lim[b, i] = _limits(s[i, b], force_norm, c)
            ax, ay = _scaled((fx + gx + px) / c.mass, (fy + gy + py) / c.mass, a_lim[b, i])
            out[b, i, 0], out[b, i, 1] = _scaled(v[b, i, 0] + c.dt * ax + noise[b, i, 0] * sigma_x,
                                                 v[b, i, 1] + c.dt * ay + noise[b, i, 1] * sigma_y, v_lim[b, i])
            f_veh[b, i, 0], f_veh[b, i, 1], f_des[b, i, 0], f_des[b, i, 1] = fx, fy, gx, gy
            f_ped[b, i, 0], f_ped[b, i, 1] = px, py


# ---------------------------------------------------------------------------------------------
# Vehicle: virtual contour and force


def _contour_distance(p, vv, y, c):
    d, n = np.empty(y.shape[:2]), np.empty(y.shape)
    _contour_kernel(p, vv, y, c, d, n)
    return d, n


def contour_distance(vehicle_position, vehicle_velocity, y, *, config: SocialForceConfig | None = None):
    """Signed distance ``d`` from each pedestrian to the vehicle's virtual contour and its outward normal ``n``.

    ``(batch, 2), (batch, 2), (batch, N, 2) -> d: (batch, N), n: (batch, N, 2)``. In the vehicle's
    frame (origin at its position, ``x`` along its velocity) the contour is the rectangle
    ``[-(l_r + l_e), l_f + l_e + d_ox] x [-(l_w/2 + l_e), l_w/2 + l_e]`` plus, ahead of it, the
    triangle with tip ``(l_f + l_e + d_ox + alpha_x |v_veh|, 0)``. Outside, ``d > 0`` is the
    Euclidean distance and ``n`` points from the closest contour point to the pedestrian. Inside,
    ``d < 0``: beside the vehicle it is minus the distance to the nearer long side and
    ``n = +-y``; in the triangle, minus the distance to the nearer slanted edge, ``n`` outward.
    """
    c = config or SocialForceConfig()
    p, vv = _check_vehicle(vehicle_position, vehicle_velocity)
    y, _ = _check_agents(y, None, p.shape[0])
    return _contour_distance(p, vv, y, _parameters(c))


def _vehicle_force(p, vv, y, velocity, c):
    e, n, anisotropy, out = np.empty(y.shape[:2]), np.empty(y.shape), np.empty(y.shape[:2]), np.empty(y.shape)
    _vehicle_kernel(p, vv, y, velocity, c, e, n, anisotropy)
    _vehicle_force_kernel(np.exp(e, out=e), n, anisotropy, c, out)
    return out


def vehicle_force(vehicle_position, vehicle_velocity, y, velocity, *, config: SocialForceConfig | None = None):
    """``F_veh = A_veh exp(-b_veh (d - R)) A_sin(phi) n`` on every pedestrian, ``(batch, N, 2)``.

    Inputs: vehicle position and velocity ``(batch, 2)``, pedestrian positions ``y`` and
    velocities ``(batch, N, 2)``. ``d, n`` from :func:`contour_distance`;
    ``A_sin = lambda_veh + (1 - lambda_veh) (1 + cos phi) / 2`` with ``phi`` the angle between
    ``v_i - v_veh`` and the direction from the pedestrian to the vehicle's position (``-heading``
    in place of a zero relative velocity); ``A_sin = 1`` where ``d - R < 0``.
    """
    c = config or SocialForceConfig()
    p, vv = _check_vehicle(vehicle_position, vehicle_velocity)
    y, velocity = _check_agents(y, velocity, p.shape[0])
    return _vehicle_force(p, vv, y, velocity, _parameters(c))


# ---------------------------------------------------------------------------------------------
# Destination


def destination_weight(force_norm, *, config: SocialForceConfig | None = None) -> np.ndarray:
    """``beta = clip((F_2 - |F_veh|) / (F_2 - F_1), 0, 1)``, of the shape of ``force_norm``.

    1 up to ``F_1``, linear in between, 0 from ``F_2`` on.
    """
    f = np.ascontiguousarray(as_array(force_norm, "force_norm"))
    out = np.empty(f.shape)
    _beta_kernel(f.reshape(-1), _parameters(config or SocialForceConfig()), out.reshape(-1))
    return out


def _destination_force(y, velocity, force_norm, c):
    out = np.empty(y.shape)
    _destination_kernel(y, velocity, force_norm, c, out)
    return out


def destination_force(y, velocity, vehicle_force_norm, *, config: SocialForceConfig | None = None):
    """``F_des = beta(|F_veh|) k_des (v_d - v)``: ``(batch, N, 2), (batch, N, 2), (batch, N) -> (batch, N, 2)``.

    ``v_d = (0, v_0 D / sqrt(D^2 + sigma_des^2))`` with ``D = goal_y - y`` (the pedestrian's
    ``y``); ``beta`` from :func:`destination_weight`.
    """
    c = config or SocialForceConfig()
    y, velocity = _check_agents(y, velocity, None)
    f = as_array(vehicle_force_norm, "vehicle_force_norm", shape=y.shape[:2])
    return _destination_force(y, velocity, f, _parameters(c))


# ---------------------------------------------------------------------------------------------
# Pedestrian interaction and sparseness


class _Pairs:
    """The arrays of :func:`_pair_cosines_kernel` and :func:`_pair_forces_kernel` for ``(batch, N)``: the
    pedestrians across episodes ``y, v: (N, 2, batch)``, the pair arrays, the forces and sparseness."""

    def __init__(self, batch: int, agents: int, cos_fov: float):
        pairs = agents * (agents - 1) // 2
        self.y, self.v, self.force = (np.empty((agents, 2, batch)) for _ in range(3))
        self.nav_angle, self.cos_v, self.view_angle = np.empty((pairs, batch)), *(np.empty((pairs, 2, batch))
                                                                                  for _ in range(2))
        self.s, self.cos_fov = np.empty((agents, batch)), cos_fov

    def run(self, y, velocity, c) -> tuple:
        """The geometry of ``y, velocity: (batch, N, 2)`` and its angles; the arguments of
        :func:`_pair_forces_kernel`, ``c`` left out."""
        np.copyto(self.y, y.transpose(1, 2, 0))
        np.copyto(self.v, velocity.transpose(1, 2, 0))
        _pair_cosines_kernel(self.y, self.v, self.nav_angle, self.cos_v, self.view_angle)
        _pair_angles(self.nav_angle, self.view_angle, c)
        return self.y, self.v, self.cos_fov, self.nav_angle, self.cos_v, self.view_angle, self.force, self.s


class _Scratch:
    """The arrays one step of :class:`SocialForcePedestrian` works in for one ``(batch, N)``, kept by a
    model between steps (fresh arrays of a few MB each step cost as much as the arithmetic on them)."""

    def __init__(self, batch: int, agents: int, cos_fov: float):
        self.shape = (batch, agents)
        self.e, self.anisotropy = np.empty((batch, agents)), np.empty((batch, agents))
        self.n, self.noise = np.empty((batch, agents, 2)), np.empty((batch, agents, 2))
        self.pairs = _Pairs(batch, agents, cos_fov)
        self.forces = _empty_forces(batch, agents)  # a step returns the velocity only


def _empty_forces(batch: int, agents: int) -> SocialForces:
    return SocialForces(*(np.empty((batch, agents, 2)) for _ in range(3)),
                        *(np.empty((batch, agents)) for _ in range(2)))


def _cos_fov(c) -> float:
    """``cos(S_fov / 2)``: a neighbour is in view where ``cos phi_i`` exceeds it."""
    return math.cos(math.radians(0.5 * c.S_fov))


def _interaction(y, velocity, c):
    """Pedestrian-interaction force ``(batch, N, 2)`` and sparseness ``(batch, N)``.

    The cosines of every pair (:func:`_pair_cosines_kernel`), their angles (:func:`_pair_angles`),
    then the forces (:func:`_pair_forces_kernel`). Dividing by ``max(norm, _TINY)`` turns a zero
    vector into zero.
    """
    pairs = _Pairs(*y.shape[:2], _cos_fov(c))
    args = pairs.run(y, velocity, c)
    _pair_forces_kernel(*args[:2], c, *args[2:])
    return pairs.force.transpose(2, 0, 1).copy(), pairs.s.T.copy()


def pedestrian_force(y, velocity, *, config: SocialForceConfig | None = None) -> np.ndarray:
    """``sum_j F_ij``: ``(batch, N, 2), (batch, N, 2) -> (batch, N, 2)``.

    With ``n_ij = (y_j - y_i) / |y_j - y_i|``, boundary distance ``d_ij = |y_j - y_i| - 2R``,
    ``t_ij = (n_y, -n_x)`` and ``u = v_i - v_j``:

        ``F_ij = -(alpha_col max(-d_ij, 0) + M_rep(d_ij) A_sin(phi_i)) n_ij``
        ``       + M_nav(d_ij) A_exp(psi) sign(u . t_ij) t_ij``

    ``M(d) = F / (2 d0) (d0 - d + sqrt((d0 - d)^2 + sigma^2))``; ``phi_i`` is the angle between
    ``v_i`` and ``n_ij`` (``cos phi_i = 0`` at rest), ``A_sin = lambda_rep + (1 - lambda_rep)
    (1 + cos phi_i) / 2``; ``psi`` is the angle between ``u`` and ``n_ij`` (pi/2 for ``u = 0``),
    ``A_exp = exp(-lambda_nav psi)``. Coincident pedestrians exert no force on each other.
    """
    c = config or SocialForceConfig()
    y, velocity = _check_agents(y, velocity, None)
    return _interaction(y, velocity, _parameters(c))[0]


def sparseness(y, velocity, *, config: SocialForceConfig | None = None) -> np.ndarray:
    """``S_i = min_j d_ij / (1 - lambda_S phi_i / pi)``: ``(batch, N, 2), (batch, N, 2) -> (batch, N)``.

    Over the neighbours in view: ``phi_i < S_fov / 2`` and ``d_ij < S_range`` (symbols of :func:`pedestrian_force`).
    ``inf`` without such a neighbour (the first author's code uses 1000; any value that
    saturates :func:`motion_limits` is the same).
    """
    c = config or SocialForceConfig()
    y, velocity = _check_agents(y, velocity, None)
    return _interaction(y, velocity, _parameters(c))[1]


def _motion_limits(s, force_norm, c):
    shape = np.broadcast_shapes(s.shape, force_norm.shape)
    s, f = (np.ascontiguousarray(np.broadcast_to(a, shape)).reshape(-1) for a in (s, force_norm))
    v_lim, a_lim = np.empty(shape), np.empty(shape)
    _limits_kernel(s, f, c, v_lim.reshape(-1), a_lim.reshape(-1))
    return v_lim, a_lim


def motion_limits(S, vehicle_force_norm, *, config: SocialForceConfig | None = None):
    """Speed and acceleration limits ``(v_lim, a_lim)``, each of the broadcast shape of ``S`` and ``|F_veh|``.

        ``v_lim = v_dense + min(beta_vS (S - S_v0)^+, v_normal - v_dense)``
        ``      + min(beta_vF (|F_veh| - F_v0)^+, v_max - v_normal)``

    and ``a_lim`` alike with ``a_*``, ``beta_a*``, ``S_a0``, ``F_a0``: from the dense-crowd
    value up to the normal one as the crowd thins, and up to the maximum under a strong vehicle
    force.
    """
    c = config or SocialForceConfig()
    s = as_array(S, "S", finite=False)
    if np.isnan(s).any():
        raise ConfigError(f"S must not be NaN; got {int(np.isnan(s).sum())} NaN entries")
    return _motion_limits(s, as_array(vehicle_force_norm, "vehicle_force_norm"), _parameters(c))


# ---------------------------------------------------------------------------------------------
# The agent model


class SocialForces(NamedTuple):
    """Forces on every pedestrian, each ``(batch, N, 2)``, and its limits, each ``(batch, N)``."""

    vehicle: np.ndarray
    destination: np.ndarray
    pedestrian: np.ndarray
    speed_limit: np.ndarray
    acceleration_limit: np.ndarray

    @property
    def total(self) -> np.ndarray:
        """``F_des + F_veh + sum_j F_ij``: ``(batch, N, 2)``."""
        return self.vehicle + self.destination + self.pedestrian


class SocialForcePedestrian(AgentModel):
    """N social-force pedestrians crossing toward ``y = goal_y`` (equations in :mod:`sparc.models.social_force`).

    Stateful: the state is the pedestrians' velocity ``(batch, N, 2)``. Call
    :meth:`initial_state` once per batch of episodes, then :meth:`step` every control period;
    :meth:`sample_velocity`, which sees positions only, is not available. Each step draws
    ``standard_normal((batch, N, 2))`` and nothing else from ``rng``.

    >>> model = SocialForcePedestrian()
    >>> y = np.array([[[42.0, 5.0], [43.0, 4.0]]])
    >>> state = model.initial_state(y, np.random.default_rng(0))
    >>> velocity, state = model.step(np.array([[0.0, 12.5]]), np.array([[10.0, 0.0]]), y, state,
    ...                              np.random.default_rng(0))
    >>> velocity.shape
    (1, 2, 2)
    """

    #: The arithmetic's revision, in :meth:`to_dict`: data, fits and shards stored by an earlier one
    #: miss the store (2: norms as ``sqrt(x^2 + y^2)`` where 1 took ``hypot``, last bits apart).
    revision = 2

    def __init__(self, config: SocialForceConfig | None = None):
        if config is not None and not isinstance(config, SocialForceConfig):
            raise ConfigError(f"config must be a SocialForceConfig; got {type(config).__name__}")
        self.config = config or SocialForceConfig()
        self._sigma = tuple(float(s) for s in self.config.sigma)
        self._parameters = _parameters(self.config)
        self._cos_fov = _cos_fov(self._parameters)
        self._local = threading.local()  # each thread's _Scratch

    def __getstate__(self) -> dict:
        """Pickle without the scratch arrays (made again on first use)."""
        return {k: v for k, v in self.__dict__.items() if k != "_local"}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state, _local=threading.local())

    def initial_state(self, y0, rng) -> np.ndarray:
        """Pedestrians at rest: ``(batch, N, 2) -> zeros (batch, N, 2)`` (nothing drawn from ``rng``)."""
        return np.zeros_like(as_array(y0, "y0", shape=(None, None, 2)))

    def _scratch(self, shape) -> _Scratch:
        """This thread's scratch arrays for ``(batch, N)``."""
        scratch = getattr(self._local, "scratch", None)
        if scratch is None or scratch.shape != shape:
            scratch = self._local.scratch = _Scratch(*shape, self._cos_fov)
        return scratch

    def _run(self, p, vv, y, velocity, noise, scratch: _Scratch, forces: SocialForces) -> np.ndarray:
        """The velocity of one step with standard-normal ``noise`` ``(batch, N, 2)``; writes ``forces``."""
        c = self._parameters
        _vehicle_kernel(p, vv, y, velocity, c, scratch.e, scratch.n, scratch.anisotropy)
        np.exp(scratch.e, out=scratch.e)
        pairs = scratch.pairs.run(y, velocity, c)
        out = np.empty(y.shape)
        _step_kernel(y, velocity, c, scratch.e, scratch.n, scratch.anisotropy, pairs, noise, *self._sigma, *forces, out)
        return out

    def forces(self, vehicle_position, vehicle_velocity, y, state) -> SocialForces:
        """Every force term and the limits for positions ``y`` and velocities ``state``, each ``(batch, N, 2)``."""
        p, vv = _check_vehicle(vehicle_position, vehicle_velocity)
        y, state = _check_agents(y, state, p.shape[0], "state")
        forces = _empty_forces(*y.shape[:2])
        self._run(p, vv, y, state, np.zeros(y.shape), self._scratch(y.shape[:2]), forces)
        return forces

    def step(self, vehicle_position, vehicle_velocity, y, state, rng: np.random.Generator):
        """One control period: ``(batch, 2), (batch, 2), (batch, N, 2), (batch, N, 2) -> (velocity, next state)``.

        ``velocity = scale_{v_lim}(v + dt scale_{a_lim}(F / m) + xi)`` is ``dY / dt`` over the
        period, ``(batch, N, 2)``; the next state is the same velocity.
        """
        p, vv = _check_vehicle(vehicle_position, vehicle_velocity)
        y, state = _check_agents(y, state, p.shape[0], "state")
        scratch = self._scratch(y.shape[:2])
        velocity = self._run(p, vv, y, state, rng.standard_normal(out=scratch.noise), scratch, scratch.forces)
        return velocity, velocity

    def to_dict(self) -> dict:
        return self._description(revision=self.revision, **asdict(self.config))


# ---------------------------------------------------------------------------------------------
# The SPARC authors' released pedestrian


@dataclass(frozen=True, kw_only=True)
class ReleasedSocialForceConfig:
    """Every parameter of the SPARC authors' released pedestrian (SI units).

    Sources: ``envs/dynamics_social_force.py`` (``walker_logic_SF`` and the functions it calls)
    and ``utils/constants.py`` of GitHub ``Yangming911/Conformal_Tube_MPC``; the values of
    Table 2 of Yang et al. 2020 that the code cites are those of :class:`SocialForceConfig`.
    """

    dt: float = 0.1                # dt
    goal_x: float = 30.0           # WALKER_DESTINATION_X: the pedestrians' start x, so v_d has an x part
    goal_y: float = 20.0           # WALKER_DESTINATION_Y
    mass: float = 80.0             # mass_pedestrian
    vehicle_rear: float = 1.2      # l_r
    vehicle_front: float = 1.0     # l_f
    vehicle_width: float = 1.2     # l_w
    l_e: float = 0.2151011         # contour extension on every side
    d_ox: float = 0.510985         # extra extension in front
    alpha_x: float = 1.394358      # s, triangle length per unit of vehicle speed
    A_veh: float = 777.5852        # N
    b_veh: float = 2.613755        # 1/m
    lambda_veh: float = 0.3119132  # anisotropy
    force_along: float = 100.0     # the vehicle force along the road is multiplied by this (walker_logic_SF)
    force_across: float = 0.2      # and across it by this
    k_des: float = 545.3125        # N s/m
    v_0: float = 1.394293          # m/s
    sigma_des: float = 1.0         # m
    F_off: float = 672.6487        # N: the destination force is off where |F_veh| > F_off (their F_2)
    v_max: float = 2.5             # m/s, fixed speed cap
    a_max: float = 5.0             # m/s^2, fixed acceleration cap

    def __post_init__(self):
        _check_config(self, positive=("dt", "mass", "vehicle_rear", "vehicle_front", "vehicle_width", "sigma_des",
                                      "v_max", "a_max"),
                      nonnegative=("l_e", "d_ox", "alpha_x", "A_veh", "b_veh", "force_along", "force_across",
                                   "k_des", "v_0", "F_off"),
                      unit=("lambda_veh",))


_ReleasedParameters = namedtuple("_ReleasedParameters", [f.name for f in fields(ReleasedSocialForceConfig)])


@kernel
def _closest_on_segment(px, py, x1, y1, x2, y2):
    """Closest point of the segment ``(x1, y1) -> (x2, y2)`` to ``(px, py)`` and its squared distance."""
    dx, dy = x2 - x1, y2 - y1
    t = min(max(((px - x1) * dx + (py - y1) * dy) / (dx * dx + dy * dy), 0.0), 1.0)
    cx, cy = x1 + t * dx, y1 + t * dy
    return cx, cy, (px - cx) ** 2 + (py - cy) ** 2


@kernel
def _released_kernel(p, vv, y, v, c, f_veh, f_des, out):
    """One step of :class:`ReleasedSocialForcePedestrian` for every episode and pedestrian (equations there).

    ``p, vv: (batch, 2)``, ``y, v: (batch, N, 2)``, ``c`` the config as a namedtuple; writes the
    scaled vehicle force and the destination force into ``f_veh, f_des`` and the next velocity
    into ``out``, each ``(batch, N, 2)``.
    """
    x_r = -(c.vehicle_rear + c.l_e)
    x_f = c.vehicle_front + c.l_e + c.d_ox
    h = 0.5 * c.vehicle_width + c.l_e
    sigma2 = c.sigma_des * c.sigma_des
    for b in range(y.shape[0]):
        ex, ey, speed = _heading(vv[b, 0], vv[b, 1])
        length = c.alpha_x * speed
        for i in range(y.shape[1]):
            rx, ry = y[b, i, 0] - p[b, 0], y[b, i, 1] - p[b, 1]
            x, lat = rx * ex + ry * ey, ry * ex - rx * ey        # along the heading, to its left
            wx, wl = v[b, i, 0] * ex + v[b, i, 1] * ey, v[b, i, 1] * ex - v[b, i, 0] * ey
            frozen = False
            if x > x_f:
                if length > 0 and x <= x_f + length and abs(lat) <= h * (1.0 - (x - x_f) / length):
                    frozen = True
                else:  # the nearest of the triangle's two slanted edges and its base, in this order on ties
                    cx1, cy1, s1 = _closest_on_segment(x, lat, x_f, h, x_f + length, 0.0)
                    cx2, cy2, s2 = _closest_on_segment(x, lat, x_f, -h, x_f + length, 0.0)
                    cx3, cy3, s3 = _closest_on_segment(x, lat, x_f, h, x_f, -h)
                    if s1 <= s2 and s1 <= s3:
                        cx, cy = cx1, cy1
                    elif s2 <= s3:
                        cx, cy = cx2, cy2
                    else:
                        cx, cy = cx3, cy3
            elif x >= x_r and abs(lat) <= h:
                frozen = True
            else:
                cx, cy = min(max(x, x_r), x_f), min(max(lat, -h), h)
            fa = fl = 0.0
            if not frozen:
                d = norm2d(x - cx, lat - cy)
                if d > 0:
                    na, nl = (x - cx) / d, (lat - cy) / d
                    w = norm2d(wx, wl)
                    cos_phi = min(max(-(na * wx + nl * wl) / w, -1.0), 1.0) if w > 0 else 1.0
                    magnitude = c.A_veh * math.exp(-c.b_veh * d) * (
                        c.lambda_veh + (1.0 - c.lambda_veh) * (1.0 + cos_phi) / 2.0)
                    fa, fl = c.force_along * magnitude * na, c.force_across * magnitude * nl
            fx, fy = fa * ex - fl * ey, fa * ey + fl * ex
            gain = c.k_des if norm2d(fx, fy) <= c.F_off else 0.0
            dx, dy = c.goal_x - y[b, i, 0], c.goal_y - y[b, i, 1]
            gx = gain * (c.v_0 * dx / math.sqrt(dx * dx + sigma2) - v[b, i, 0])
            gy = gain * (c.v_0 * dy / math.sqrt(dy * dy + sigma2) - v[b, i, 1])
            ax, ay = (fx + gx) / c.mass, (fy + gy) / c.mass
            a = norm2d(ax, ay)
            if a > c.a_max:
                ax, ay = ax * (c.a_max / a), ay * (c.a_max / a)
            nx, ny = v[b, i, 0] + c.dt * ax, v[b, i, 1] + c.dt * ay
            s = norm2d(nx, ny)
            if s > c.v_max:
                nx, ny = nx * (c.v_max / s), ny * (c.v_max / s)
            f_veh[b, i, 0], f_veh[b, i, 1], f_des[b, i, 0], f_des[b, i, 1] = fx, fy, gx, gy
            out[b, i, 0], out[b, i, 1] = nx, ny


class ReleasedSocialForcePedestrian(AgentModel):
    """The pedestrian of the SPARC authors' released code (``walker_logic_SF``), deterministic.

    What their benchmark (``evalcbf_multi.py``) runs: every pedestrian on its own (no
    pedestrian interaction), no noise. In the vehicle's frame (``x`` along its heading, ``+x``
    when stopped, ``l`` to its left) with ``x_r = -(l_r + l_e)``, ``x_f = l_f + l_e + d_ox``,
    ``h = l_w / 2 + l_e`` and the triangle ``(x_f, +-h) -> (x_f + alpha_x |v_veh|, 0)``:

    * inside the rectangle ``[x_r, x_f] x [-h, h]`` or the triangle (boundaries included) the
      vehicle force is zero ("freezing");
    * else ``c`` is the contour point nearest the pedestrian's centre (in front: the nearest of
      the triangle's upper edge, lower edge and base, in this order on ties), ``d = |y - c|``,
      ``n = (y - c) / d`` and
      ``F = A_veh exp(-b_veh d) (lambda_veh + (1 - lambda_veh) (1 + cos phi) / 2) n`` with
      ``cos phi = -n . v / |v|`` (1 at rest), then scaled by ``force_along`` along the heading
      and ``force_across`` across it;
    * ``F_des = beta k_des (v_d - v)``, ``v_d = v_0 (D_x / sqrt(D_x^2 + sigma_des^2),
      D_y / sqrt(D_y^2 + sigma_des^2))`` with ``D = (goal_x, goal_y) - y``, ``beta = 1`` where
      ``|F| <= F_off`` and 0 above;
    * ``a = (F + F_des) / m`` scaled down to ``|a| <= a_max``, ``v' = v + dt a`` scaled down to
      ``|v'| <= v_max``; :meth:`step` returns ``v'``.

    Where it differs from :class:`SocialForcePedestrian` (the paper's model, whose module
    docstring lists six of these): freezing inside the contour; the anisotropy angle between
    the pedestrian's own velocity and the direction to the contour point; distances from the
    centre (no radius); the abrupt destination switch at ``F_off``; fixed caps; no pedestrian
    interaction; the vehicle force scaled by (100, 0.2); a goal point with an ``x`` part; no
    noise. Their code draws the contour along ``+x``; here it follows the vehicle's heading,
    which is the same for a vehicle driving along ``+x`` (every scenario here). As in their
    evaluation, the pedestrian reacts to the speed the vehicle applies during the step
    (:attr:`sparc.agents.AgentModel.sees_control`).

    Stateful (the state is the velocity ``(batch, N, 2)``), draws nothing from ``rng``.

    >>> model = ReleasedSocialForcePedestrian()
    >>> y = np.array([[[30.0, 5.0]]])
    >>> velocity, _ = model.step(np.array([[0.0, 12.0]]), np.array([[15.0, 0.0]]), y, model.initial_state(y, None),
    ...                          np.random.default_rng(0))
    >>> velocity.round(6).tolist()   # a_max = 5 m/s^2 toward the goal (0, 20 - 5): 0.5 m/s up
    [[[0.0, 0.5]]]
    """

    sees_control = True  # their evaluation steps the pedestrians after setting the new speed
    revision = 1  # as SocialForcePedestrian.revision: its numbers have not changed

    def __init__(self, config: ReleasedSocialForceConfig | None = None):
        if config is not None and not isinstance(config, ReleasedSocialForceConfig):
            raise ConfigError(f"config must be a ReleasedSocialForceConfig; got {type(config).__name__}")
        self.config = config or ReleasedSocialForceConfig()
        self._parameters = _ReleasedParameters(**{k: float(v) for k, v in asdict(self.config).items()})

    def initial_state(self, y0, rng) -> np.ndarray:
        """Pedestrians at rest: ``(batch, N, 2) -> zeros (batch, N, 2)`` (nothing drawn from ``rng``)."""
        return np.zeros_like(as_array(y0, "y0", shape=(None, None, 2)))

    def _run(self, vehicle_position, vehicle_velocity, y, state):
        p, vv = _check_vehicle(vehicle_position, vehicle_velocity)
        y, state = _check_agents(y, state, p.shape[0], "state")
        f_veh, f_des, velocity = (np.empty_like(y) for _ in range(3))
        _released_kernel(p, vv, y, state, self._parameters, f_veh, f_des, velocity)
        return f_veh, f_des, velocity

    def forces(self, vehicle_position, vehicle_velocity, y, state) -> SocialForces:
        """The scaled vehicle force, the destination force, zero pedestrian force (each ``(batch, N, 2)``)
        and the fixed limits (each ``(batch, N)``)."""
        f_veh, f_des, _ = self._run(vehicle_position, vehicle_velocity, y, state)
        full = lambda value: np.full(f_veh.shape[:2], value)  # noqa: E731
        return SocialForces(f_veh, f_des, np.zeros_like(f_veh), full(self.config.v_max), full(self.config.a_max))

    def step(self, vehicle_position, vehicle_velocity, y, state, rng: np.random.Generator):
        """One control period: ``(batch, 2), (batch, 2), (batch, N, 2), (batch, N, 2) -> (velocity, next state)``,
        the velocity ``v'`` (``dY / dt`` over the period) being the next state too."""
        velocity = self._run(vehicle_position, vehicle_velocity, y, state)[2]
        return velocity, velocity

    sample_velocity = SocialForcePedestrian.sample_velocity
    to_dict = SocialForcePedestrian.to_dict
