"""The regions a calibration yields and a barrier keeps out of: axis-aligned boxes around each
agent's predicted position, one per agent (one-step) or per agent and step ahead (multi-step).

:class:`BoxRegion` holds centres ``(batch, N, 2)`` or ``(batch, N, k, 2)`` and half-widths, and
answers containment and the signed distance with its gradient (compiled, exact to the bit of the
numpy expression); :func:`horizon_boxes` builds the multi-step boxes ``Y_t + j dt (v_hat_j +- R_j)``.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from sparc._compiled import kernel
from sparc._numerics import clip
from sparc._validation import as_array, check_positive
from sparc.errors import ConfigError, ShapeError

__all__ = ["BoxRegion", "box_distance", "horizon_boxes"]


def horizon_boxes(position: np.ndarray, velocity: np.ndarray, dt: float, radius: np.ndarray) -> BoxRegion:
    """The boxes ``Y_t + j dt (v_hat_j +- R_j)``, ``j = 1..k``, of every agent.

    ``position: (batch, N, 2)``, mean velocities ``velocity: (batch, N, k, 2)`` and radii
    ``radius: (k, 2)`` (m/s) -> centres ``(batch, N, k, 2)``, half-widths ``j dt R_j: (k, 2)``.
    """
    dt = check_positive(dt, "dt")
    radius = as_array(radius, "radius", shape=(None, 2), finite=False)
    position = as_array(position, "position", shape=(None, None, 2), finite=False)
    velocity = as_array(velocity, "velocity", finite=False)
    (batch, agents), k = position.shape[:2], radius.shape[0]
    if velocity.shape != (batch, agents, k, 2):
        raise ShapeError(f"velocity must have shape (batch, N, k, 2) = {(batch, agents, k, 2)}, the mean velocities "
                         f"over the next j = 1..{k} steps; got {velocity.shape}")
    steps = dt * np.arange(1, k + 1)[:, None]  # (k, 1): j dt
    centre = np.empty((batch, agents, k, 2))
    _horizon_centres(np.ascontiguousarray(position, dtype=float).reshape(-1, 2),
                     np.ascontiguousarray(velocity).reshape(batch * agents, 2 * k), np.repeat(steps[:, 0], 2),
                     centre.reshape(batch * agents, 2 * k))
    return BoxRegion(centre, steps * radius)


@kernel
def _horizon_centres(y, velocity, steps, centre):
    """``centre[r, 2 j + a] = y[r, a] + steps[2 j + a] velocity[r, 2 j + a]``: each agent ``r`` of the
    batch a row, its ``k`` boxes' coordinates flat: ``(batch N, 2), (batch N, 2 k), (2 k,) -> (batch N, 2 k)``
    (one pass; numpy broadcasting here runs inner loops of length 2)."""
    for r in range(velocity.shape[0]):
        for c in range(velocity.shape[1]):
            centre[r, c] = y[r, c % 2] + steps[c] * velocity[r, c]


@kernel
def box_distance(px, py, cx, cy, hx, hy):
    """``(d, n_x, n_y)``: the distance from ``(px, py)`` to the box ``[c - h, c + h]`` and its
    gradient, as numpy computes :meth:`BoxRegion.distance`, to the last bit (the sign of a NaN
    apart): ``diff = p - clip(p, c - h, c + h)`` (numpy's ``clip``: a NaN propagates, on a tie
    the bound), ``d = hypot(diff)``, ``n = diff / d`` (``/ 1`` where ``d > 0`` fails)."""
    dx = px - clip(px, cx - hx, cx + hx)
    dy = py - clip(py, cy - hy, cy + hy)
    # hypot(x, 0) is |x| exactly (NaN and infinities alike): the call is needed only off the axes
    d = abs(dy) if dx == 0 else abs(dx) if dy == 0 else math.hypot(dx, dy)
    scale = d if d > 0 else 1.0
    return d, dx / scale, dy / scale


@kernel
def _box_distances(p, centre, half, d, grad):
    """:func:`box_distance` of ``p: (batch, N or 1, 2)`` to each box ``centre, half: (batch, N, 2)``,
    into ``d: (batch, N)`` and ``grad: (batch, N, 2)``."""
    for b in range(centre.shape[0]):
        for i in range(centre.shape[1]):
            j = i if p.shape[1] > 1 else 0
            d[b, i], grad[b, i, 0], grad[b, i, 1] = box_distance(p[b, j, 0], p[b, j, 1], centre[b, i, 0],
                                                                 centre[b, i, 1], half[b, i, 0], half[b, i, 1])


@kernel
def _contains(p, centre, half, out):
    """``out[b, i]``: ``centre - half <= p <= centre + half`` in both coordinates, for points ``p:
    (batch, N or 1, 2)`` and boxes ``centre, half: (batch, N, 2)``."""
    for b in range(centre.shape[0]):
        for i in range(centre.shape[1]):
            j = i if p.shape[1] > 1 else 0
            out[b, i] = True
            for a in range(2):
                c, h, q = centre[b, i, a], half[b, i, a], p[b, j, a]
                out[b, i] = out[b, i] and c - h <= q <= c + h


@kernel
def _contains_ring(points, centre, half, start, out):
    """``out[b, i] = all_j (centre - half <= points[:, :, (start + j) % k] <= centre + half)[b, i, j]``."""
    k = centre.shape[2]
    for b in range(points.shape[0]):
        for i in range(points.shape[1]):
            inside, slot = True, start % k
            for j in range(k):
                for a in range(2):
                    c, h, q = centre[b, i, j, a], half[b, i, j, a], points[b, i, slot, a]
                    if not (q >= c - h and q <= c + h):
                        inside = False
                        break
                if not inside:
                    break
                slot = slot + 1 if slot + 1 < k else 0
            out[b, i] = inside


class BoxRegion:
    """Axis-aligned boxes ``[centre - half_width, centre + half_width]`` in the plane.

    ``centre: (batch, N, 2)``; ``half_width`` broadcasts against it (e.g. ``(2,)``) and may be
    ``inf`` (the whole plane). Read-only, as checked at construction: it holds read-only views of
    the arrays given (no copy; those stay writable, and writing into them changes the region's
    boxes but not its cached ``lower`` and ``upper``): for other boxes make a new region.
    """

    def __init__(self, centre, half_width):
        for name, value in (("centre", centre), ("half_width", half_width)):
            view = np.asarray(value, dtype=float).view()
            view.flags.writeable = False
            object.__setattr__(self, name, view)
        if np.any(self.half_width < 0) or np.any(np.isnan(self.half_width)):
            raise ConfigError(f"half_width must be >= 0; got {self.half_width}")
        try:
            fits = np.broadcast_shapes(self.half_width.shape, self.centre.shape) == self.centre.shape
        except ValueError:
            fits = False
        if not fits or self.centre.ndim < 1 or self.centre.shape[-1] != 2:
            raise ShapeError(f"half_width must broadcast to the shape of centre (..., 2) = {self.centre.shape}; "
                             f"got half_width {self.half_width.shape}")

    def __setattr__(self, name, value):
        raise AttributeError(f"a BoxRegion is read-only (its checks and bounds were made for its arrays); got "
                             f"an assignment to {name!r}: make a new BoxRegion")

    @functools.cached_property
    def lower(self) -> np.ndarray:
        """``centre - half_width``, of the shape of ``centre`` (computed on first use)."""
        return self.centre - self.half_width

    @functools.cached_property
    def upper(self) -> np.ndarray:
        """``centre + half_width``, of the shape of ``centre`` (computed on first use)."""
        return self.centre + self.half_width

    def area(self) -> np.ndarray:
        """Area of each box, broadcastable to ``(batch, N)``."""
        return np.prod(2.0 * self.half_width, axis=-1)

    def contains(self, points) -> np.ndarray:
        """Whether each agent's point lies in its box (boundary included): ``(batch, N or 1, 2) ->
        (batch, N)``.

        Tested against the same ``centre -+ half_width`` as :meth:`distance`, so that a point is
        contained exactly when its distance is zero (compiled: :func:`_contains`)."""
        points, centre = self._points(points), self.centre
        out = np.empty(centre.shape[:2], bool)
        _contains(points, centre, np.broadcast_to(self.half_width, centre.shape), out)
        return out

    def _points(self, p) -> np.ndarray:
        """``p: (batch, 2)`` or ``(batch, N or 1, 2)`` as ``(batch, N or 1, 2)`` floats, or a ShapeError."""
        p = np.asarray(p, dtype=float)
        points = p[:, None, :] if p.ndim == 2 else p
        centre = self.centre
        if points.ndim != 3 or centre.ndim != 3 or points.shape[::2] != centre.shape[::2] or points.shape[1] not in (
                1, centre.shape[1]):
            raise ShapeError(f"points must be (batch, 2) or (batch, N, 2) for boxes of centre (batch, N, 2) = "
                             f"{centre.shape}; got {p.shape}")
        return points

    def contains_ring(self, points, start: int) -> np.ndarray:
        """Whether every agent lies in each of its ``k`` boxes (``centre: (batch, N, k, 2)``, boundary
        included) at the positions ``points: (batch, N, k, 2)`` held in a ring: box ``j`` against
        slot ``(start + j) % k``. Returns ``(batch, N)`` bool; the same as ``contains`` box by box."""
        points = np.asarray(points, dtype=float)
        if points.shape != self.centre.shape:
            raise ShapeError(f"points must have the shape of the boxes' centre (batch, N, k, 2) = "
                             f"{self.centre.shape}; got {points.shape}")
        out = np.empty(points.shape[:2], bool)
        _contains_ring(points, self.centre, np.broadcast_to(self.half_width, self.centre.shape), int(start), out)
        return out

    def distance(self, p) -> tuple[np.ndarray, np.ndarray]:
        """Euclidean distance from ``p: (batch, 2)`` (or one point per box, ``(batch, N, 2)``) to
        each box, and its gradient in ``p``.

        ``d = ||p - clip(p, lower, upper)||``, shape ``(batch, N)``; gradient
        ``(p - clip(p)) / d``, shape ``(batch, N, 2)``, zero inside the box (where ``d = 0``).
        """
        points, centre = self._points(p), self.centre
        d, grad = np.empty(centre.shape[:2]), np.empty(centre.shape)
        _box_distances(points, centre, np.broadcast_to(self.half_width, centre.shape), d, grad)
        return d, grad

    def distance_hessian(self, p) -> np.ndarray:
        """Second derivative of the distance in ``p``: ``(D - n n^T) / d``, ``(batch, N, 2, 2)``.

        ``n`` is the gradient and ``D`` the diagonal of the coordinates in which ``p`` lies
        outside the box (the distance does not depend on the others); zero inside the box.
        """
        d, n = self.distance(p)
        diff = p[:, None, :] - np.clip(p[:, None, :], self.lower, self.upper)
        outside = (diff != 0).astype(float)
        hess = outside[..., :, None] * np.eye(2) - n[..., :, None] * n[..., None, :]
        return hess / np.where(d > 0, d, np.inf)[..., None, None]
