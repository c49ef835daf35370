"""The paper's vehicles: a car on a straight road and a planar double integrator."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sparc.errors import ConfigError
from sparc.systems import AlongPath1D, ControlAffineSystem

__all__ = ['RoadVehicle1D', 'DoubleIntegrator2D']


@dataclass(frozen=True, kw_only=True)
class RoadVehicle1D(AlongPath1D):
    """The paper's vehicle: a point driving along a straight lane, ``x_dot = u``.

    State ``x = (s,)``, the distance along the road (m); input ``u`` the speed (m/s) in
    ``[speed_min, speed_max]``; position ``p(x) = (s, lane_y)``. ``f(x) = 0``, ``g(x) = 1``.
    """

    lane_y: float = 12.5

    def position(self, x):
        p = np.empty((x.shape[0], 2))
        p[:, 0], p[:, 1] = x[:, 0], self.lane_y
        return p

    def position_jacobian(self, x):
        jac = np.zeros((x.shape[0], 2, 1))
        jac[:, 0, 0] = 1.0
        return jac

    def velocity(self, x, u):
        """``(u, 0)``: the vehicle drives along the lane at speed ``u``."""
        v = np.zeros((len(u), 2))
        v[:, 0] = u[:, 0]
        return v


@dataclass(frozen=True, kw_only=True)
class DoubleIntegrator2D(ControlAffineSystem):
    """A planar vehicle that cannot stop instantly: ``p_dot = v``, ``v_dot = u``.

    State ``x = (p_x, p_y, v_x, v_y)``, input ``u = (a_x, a_y)`` (m/s^2) with
    ``-brake <= a_x <= accel`` and ``|a_y| <= lateral``: braking and swerving. The barrier on
    the position has relative degree two; :class:`sparc.safety.SafetyFilter` with
    ``relative_degree=2`` handles it. ``p_ddot = u`` (:meth:`position_acceleration`). The
    fallback asks for the deceleration that would stop it within ``brake_time`` (s), clipped.
    """

    accel: float = 3.0
    brake: float = 6.0
    lateral: float = 2.0
    brake_time: float = 0.1
    state_dim: int = 4

    def __post_init__(self):
        for name in ("accel", "brake", "lateral", "brake_time"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"DoubleIntegrator2D.{name} must be > 0; got {getattr(self, name)!r}")

    @property
    def u_min(self) -> np.ndarray:
        return np.array([-self.brake, -self.lateral])

    @property
    def u_max(self) -> np.ndarray:
        return np.array([self.accel, self.lateral])

    def f(self, x):
        out = np.zeros_like(x)
        out[:, :2] = x[:, 2:]
        return out

    def g(self, x):
        out = np.zeros((len(x), 4, 2))
        out[:, 2, 0] = out[:, 3, 1] = 1.0
        return out

    def position(self, x):
        return x[:, :2]

    def position_jacobian(self, x):
        jac = np.zeros((len(x), 2, 4))
        jac[:, 0, 0] = jac[:, 1, 1] = 1.0
        return jac

    def position_acceleration(self, x):
        """``p_ddot = A0(x) + A1(x) u``: ``A0 = 0: (batch, 2)``, ``A1 = I: (batch, 2, 2)``."""
        return np.zeros((len(x), 2)), np.broadcast_to(np.eye(2), (len(x), 2, 2))

    def fallback_control(self, x):
        """Brake to a stop along the road and cancel lateral motion, ``u = -v / brake_time`` within
        the input bounds."""
        return np.clip(-x[:, 2:] / self.brake_time, self.u_min, self.u_max)

    def step(self, x, u, dt):
        """Exact for constant ``u``: ``p + dt v + dt^2 u / 2``, ``v + dt u``."""
        out = np.empty_like(x)
        out[:, :2] = x[:, :2] + dt * x[:, 2:] + 0.5 * dt * dt * u
        out[:, 2:] = x[:, 2:] + dt * u
        return out
