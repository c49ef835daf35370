"""Routes: the polyline a vehicle drives along, parametrised by arc length, and the vehicle that does.

A :class:`Route` through points ``P_0 .. P_{V-1}`` (consecutive points distinct) has arc lengths
``a_0 = 0``, ``a_{i+1} = a_i + |P_{i+1} - P_i|`` and unit directions ``e_i``; the point at arc
length ``s`` on segment ``i`` (``a_i <= s < a_{i+1}``) is ``P_i + (s - a_i) e_i``. Before its
start and beyond its end the route goes straight on along its first and last segments (a vehicle
does not stop where a recording does)::

    >>> route = Route([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]])
    >>> route.length
    7.0
    >>> route.position(np.array([1.0, 5.0, 9.0])).tolist()
    [[1.0, 0.0], [3.0, 2.0], [3.0, 6.0]]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sparc._validation import as_array
from sparc.errors import ConfigError, ConfigTypeError, ShapeError
from sparc.systems import AlongPath1D

__all__ = ["Route", "RouteVehicle1D"]


class Route:
    """A polyline ``points: (V, 2)`` m, ``V >= 2``, by arc length (module docstring).

    Consecutive repeated points (a recorded vehicle standing still) are merged; fewer than two
    distinct points is refused (a route needs a direction).
    """

    def __init__(self, points):
        points = as_array(points, "route points")
        if points.ndim != 2 or points.shape[1] != 2:
            raise ShapeError(f"route points must have shape (V, 2); got {points.shape}")
        step = np.linalg.norm(np.diff(points, axis=0), axis=1)
        keep = np.r_[True, step > 0]
        points = points[keep]
        if len(points) < 2:
            raise ConfigError(f"a route needs two distinct points; got {int(keep.sum())} distinct of {keep.size} "
                              f"(a vehicle that never moves has no route)")
        self.points = points
        step = np.linalg.norm(np.diff(points, axis=0), axis=1)
        self.arc = np.r_[0.0, np.cumsum(step)]  # (V,)
        self.direction = np.diff(points, axis=0) / step[:, None]  # (V - 1, 2)

    def __repr__(self) -> str:
        return f"Route({len(self.points)} points, {self.length:.2f} m)"

    def to_dict(self) -> dict:
        return {"class": "sparc.routes.Route", "points": self.points.tolist()}

    @property
    def length(self) -> float:
        """The route's arc length (m)."""
        return float(self.arc[-1])

    @property
    def segments(self) -> int:
        return len(self.direction)

    def segment(self, s: np.ndarray) -> np.ndarray:
        """The segment holding arc length ``s`` (any shape), ``0 .. V-2`` (the end segments beyond the ends)."""
        return np.clip(np.searchsorted(self.arc, s, side="right") - 1, 0, self.segments - 1)

    def position(self, s: np.ndarray) -> np.ndarray:
        """The point at arc length ``s: (...)``: ``(..., 2)``."""
        s = np.asarray(s, dtype=float)
        i = self.segment(s)
        return self.points[i] + (s - self.arc[i])[..., None] * self.direction[i]

    def tangent(self, s: np.ndarray) -> np.ndarray:
        """The unit direction at arc length ``s: (...)`` (the segment starting there at a joint): ``(..., 2)``."""
        return self.direction[self.segment(np.asarray(s, dtype=float))]


@dataclass(frozen=True, kw_only=True, eq=False)
class RouteVehicle1D(AlongPath1D):
    """A point driving along a polyline :class:`Route`, ``x_dot = u``.

    State ``x = (s,)``, the arc length along the route (m); input ``u`` the speed along it (m/s)
    in ``[speed_min, speed_max]``; position ``p(x) = route(s)``, velocity ``u e(s)`` with ``e`` the
    route's unit direction. :class:`sparc.safety.PathFilter` follows the route itself, not the
    straight line along ``e(s)``. A recorded vehicle replayed along its own path
    (:mod:`sparc.shadow`) is this system; on a straight route it is the paper's
    :class:`sparc.models.RoadVehicle1D`.
    """

    route: Route

    def __post_init__(self):
        if not isinstance(self.route, Route):
            raise ConfigTypeError(f"route must be a sparc.routes.Route; got {type(self.route).__name__}")
        super().__post_init__()

    def position(self, x):
        return self.route.position(x[:, 0])

    def position_jacobian(self, x):
        return self.route.tangent(x[:, 0])[:, :, None]

    def velocity(self, x, u):
        """``u e(s)``: along the route at speed ``u``."""
        return u[:, :1] * self.route.tangent(x[:, 0])
