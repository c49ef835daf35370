"""Control barrier functions of prediction regions, the CBF-QP safety filter, and the path filter.

For each agent, the barrier is the distance from the vehicle to that agent's region minus
the safe distance, ``h(x) = min_{y in O_hat} ||p(x) - y|| - d_safe`` (paper eq. 19), and the
filter solves, batched over episodes,

    ``min_u ||u - u_ref||^2   s.t.   Lf h(x) + Lg h(x) u >= -beta(h(x)),   u_min <= u <= u_max``

with the linear class-K function ``beta(h) = gamma * h`` (paper eqs. 13-16). The CBF constrains
the present state; :class:`PathFilter` instead keeps the vehicle's path over a horizon clear of
regions predicted for later times (multi-step regions and a scalar input).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, NamedTuple

import numpy as np

from sparc._compiled import kernel
from sparc._numerics import clip, norm2d
from sparc._validation import check_bounds, check_choice, check_positive, check_positive_int
from sparc.errors import ConfigError, ConfigTypeError, ShapeError
from sparc.regions import BoxRegion, box_distance
from sparc.routes import Route
from sparc.systems import ControlAffineSystem

__all__ = ["BarrierValue", "region_barrier", "QPSolution", "verified", "solve_cbf_qp", "solve_qp_daqp", "SafetyFilter",
           "FilterResult", "PathFilter", "check_footprint", "excluded_interval", "closest_allowed", "route_intervals"]


class BarrierValue(NamedTuple):
    """``h: (batch, N)`` and ``dh/dx: (batch, N, n)``."""

    h: np.ndarray
    grad: np.ndarray


def region_barrier(system: ControlAffineSystem, x: np.ndarray, region: BoxRegion, d_safe: float) -> BarrierValue:
    """``h(x) = dist(p(x), region) - d_safe`` and ``dh/dx = d dist/dp @ dp/dx`` for each agent
    (:meth:`BoxRegion.distance`, compiled: :func:`_region_rows`)."""
    p = np.asarray(system.position(x), dtype=float)
    jac = np.asarray(system.position_jacobian(x), dtype=float)
    centre = region.centre
    if p.shape != (centre.shape[0], 2) or jac.shape != (len(p), 2, system.state_dim) or centre.ndim != 3:
        raise ShapeError(f"position (batch, 2), its jacobian (batch, 2, {system.state_dim}) and the region's centre "
                         f"(batch, N, 2) must share the batch; got {p.shape}, {jac.shape} and {centre.shape}")
    h, grad = np.empty(centre.shape[:2]), np.empty(centre.shape[:2] + (system.state_dim,))
    _region_rows(p, jac, centre, np.broadcast_to(region.half_width, centre.shape), float(d_safe), h, grad)
    return BarrierValue(h, grad)


@kernel
def _region_rows(p, jac, centre, half, d_safe, h, grad):
    """:func:`region_barrier` into ``h: (batch, N)`` and ``grad: (batch, N, n)``: ``h = d - d_safe``
    and ``grad = n_0 J_0 + n_1 J_1`` (from 0.0, as numpy's einsum) for the distance ``d`` and its
    gradient ``n`` (:func:`sparc.regions.box_distance`) from ``p: (batch, 2)`` to each box
    ``centre, half: (batch, N, 2)``, ``jac: (batch, 2, n)`` the position's jacobian."""
    for b in range(centre.shape[0]):
        for k in range(centre.shape[1]):
            d, nx, ny = box_distance(p[b, 0], p[b, 1], centre[b, k, 0], centre[b, k, 1], half[b, k, 0], half[b, k, 1])
            h[b, k] = d - d_safe
            for s in range(jac.shape[2]):
                grad[b, k, s] = 0.0 + nx * jac[b, 0, s] + ny * jac[b, 1, s]


def _probe_barrier(barrier, system: ControlAffineSystem, batch: int = 3) -> None:
    """Call a user barrier on ``batch`` zero states and unit boxes; refuse wrong shapes."""
    x = np.zeros((batch, system.state_dim))
    value = barrier(x, BoxRegion(np.zeros((batch, 1, 2)), np.ones(2)))
    if not isinstance(value, tuple) or len(value) != 2:
        raise ConfigTypeError(f"barrier(x, region) must return (h, grad); got {type(value).__name__}")
    h, grad = (np.asarray(v) for v in value)
    if h.ndim != 2 or h.shape[0] != batch or grad.shape != (batch, h.shape[1], system.state_dim):
        raise ShapeError(f"barrier(x, region) must give h: (batch, K) and grad: (batch, K, n) = ({batch}, K, "
                         f"{system.state_dim}); got h {h.shape} and grad {grad.shape}")


class QPSolution(NamedTuple):
    """Batched solution: ``u: (batch, m)``; ``feasible``, ``active: (batch,)`` bool (active: some
    constraint binds); ``multiplier: (batch, K)`` the constraints' Lagrange multipliers ``>= 0``."""

    u: np.ndarray
    feasible: np.ndarray
    active: np.ndarray
    multiplier: np.ndarray


#: relative tolerance of the check every solver's answer passes before it is called feasible
FEASIBILITY_TOLERANCE = 1e-9


def _normalised(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each constraint ``a_k u >= b_k`` divided by ``||a_k||``: ``A: (batch, K, m)``, ``b: (batch,
    K)``; returns ``A / c``, ``b / c`` and ``c: (batch, K)``. ``c = s sqrt(sum_i (a_ki / s)^2)``,
    ``s = max_i |a_ki|`` (no overflow; for one input ``c = |a|`` exactly, so ``a / c = +-1``);
    ``c = 1`` for a zero row (met iff ``b_k <= 0``) and one with a NaN or an infinity."""
    top = np.abs(A).max(axis=2)
    scaled = (top > 0) & np.isfinite(top)
    s = np.where(scaled, top, 1.0)
    with np.errstate(invalid="ignore", over="ignore"):
        c = np.where(scaled, s * np.sqrt(((A / s[..., None]) ** 2).sum(axis=2)), 1.0)
    return A / c[..., None], b / c, c


def _meets(A: np.ndarray, b: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Where ``u`` meets each constraint of normalised rows (:func:`_normalised`), within rounding:
    ``A u - b >= -tol (1 + |b| + sum_i |A_i u_i|)``, ``tol`` = :data:`FEASIBILITY_TOLERANCE`, and
    ``A u - b > -inf``; a zero row, which rounds nothing, exactly: ``b <= 0``. ``A: (..., K, m)``,
    ``b: (..., K)``, ``u: (..., m)``; returns ``(..., K)`` bool."""
    terms = A * u[..., None, :]
    with np.errstate(invalid="ignore", over="ignore"):
        slack = terms.sum(axis=-1) - b
        least = np.where(np.any(A != 0, axis=-1),
                         -FEASIBILITY_TOLERANCE * (1.0 + np.abs(b) + np.abs(terms).sum(axis=-1)), 0.0)
        return (slack >= least) & (slack > -np.inf)


def _verified_normalised(sol: QPSolution, u_ref, A, b, u_min, u_max) -> QPSolution:
    """:func:`verified` of rows already normalised (:func:`_normalised`)."""
    tol = FEASIBILITY_TOLERANCE
    with np.errstate(invalid="ignore", over="ignore"):
        inside = (sol.u >= u_min - tol * (1.0 + np.abs(u_min))) & (sol.u <= u_max + tol * (1.0 + np.abs(u_max)))
    feasible = sol.feasible & _meets(A, b, sol.u).all(axis=1) & inside.all(axis=1)
    return sol._replace(u=np.where(feasible[:, None], sol.u, np.clip(u_ref, u_min, u_max)), feasible=feasible)


def verified(sol: QPSolution, u_ref: np.ndarray, A: np.ndarray, b: np.ndarray, u_min: np.ndarray,
             u_max: np.ndarray) -> QPSolution:
    """``sol`` with ``feasible`` kept only where ``u`` meets its own constraints (elsewhere
    ``u = clip(u_ref)``, as for every infeasible row).

    In normalised units: each constraint divided by ``||a_k||`` (:func:`_normalised`),
    ``a_k u - b_k >= -tol (1 + |b_k| + sum_i |a_ki u_i|)`` (and ``> -inf``) for every constraint
    (a zero row exactly: ``b_k <= 0``; :func:`_meets`) and ``u_min - tol (1 + |u_min|) <= u <=
    u_max + tol (1 + |u_max|)``, ``tol`` = :data:`FEASIBILITY_TOLERANCE`: rounding in a correct
    answer passes, a violating input is never reported feasible, and the slack is a distance,
    whatever the rows' scale. ``A: (batch, K, m)``, ``b: (batch, K)``, ``sol.u: (batch, m)``.
    """
    An, bn, _ = _normalised(A, b)
    return _verified_normalised(sol, u_ref, An, bn, u_min, u_max)


def _breakpoints(u_ref, a, b, corner, u_min, u_max):
    """The breakpoint search of :func:`_single_constraint` on rows whose ``a . clip(u_ref) < b``:
    ``lambda: (k,)`` and ``clip(u_ref + lambda a): (k, m)``."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        breaks = np.concatenate([(u_min - u_ref) / a, (u_max - u_ref) / a], axis=1)
    breaks = np.where(np.isfinite(breaks) & (breaks > 0), breaks, 0.0)
    breaks = np.sort(breaks, axis=1)  # (k, 2m)
    with np.errstate(over="ignore"):  # a huge breakpoint times a large a_i saturates at the bound anyway
        phi = np.einsum("km,kjm->kj", a, np.clip(u_ref[:, None, :] + breaks[..., None] * a[:, None, :], u_min, u_max))
    # past the last breakpoint every coordinate sits at the corner; rounding in u_ref + lambda a
    # must not hide that phi reaches b there (a constraint met only at the corner)
    phi[:, -1] = np.einsum("km,km->k", a, corner)
    # first breakpoint at which phi reaches b (the last where even the corner misses b by rounding:
    # it passed the check); phi is linear between
    reach = phi >= b[:, None]
    reach[:, -1] = True
    j = np.argmax(reach, axis=1)
    rows = np.arange(len(j))
    lam_hi, phi_hi = breaks[rows, j], phi[rows, j]
    lam_lo = np.where(j > 0, breaks[rows, j - 1], 0.0)
    phi_lo = np.where(j > 0, phi[rows, np.maximum(j - 1, 0)], np.einsum("km,km->k", a, np.clip(u_ref, u_min, u_max)))
    slope = np.where(lam_hi > lam_lo, (phi_hi - phi_lo) / np.where(lam_hi > lam_lo, lam_hi - lam_lo, 1.0), 0.0)
    lam = np.where(slope > 0, lam_lo + (b - phi_lo) / np.where(slope > 0, slope, 1.0), lam_hi)
    return lam, np.clip(u_ref + lam[:, None] * a, u_min, u_max)


def _binary_scale(norm: np.ndarray) -> np.ndarray:
    """``2^-e`` for ``norm = f 2^e``, ``f`` in ``[0.5, 1)`` (``e`` kept within ``[-1021, 1021]``, so
    ``2^-e`` is a normal float): a row times it has a norm in ``[0.5, 1)`` and no new rounding."""
    return np.ldexp(1.0, -np.clip(np.frexp(norm)[1], -1021, 1021))


def _single_constraint(u_ref, a, b, u_min, u_max):
    """One constraint ``a . u >= b`` and a box, any ``m`` (breakpoint search on ``lambda``):
    ``u_ref, a: (batch, m)``, ``b: (batch,)``.

    Feasible where the box corner maximising ``a . u`` passes the check in normalised units
    (:func:`_meets` of :func:`_normalised`). The search runs on the row times a power of two
    (:func:`_binary_scale`): its norm within ``[0.5, 1)``, no breakpoint overflowing whatever the
    row's scale, and, there being no rounding in that scaling, the answer of the row as given
    (dividing by the norm itself would round ``a`` and ``b``, which moves the answer of a
    constraint met only at the corner by up to 1e-11). Where its answer misses the constraint,
    by rounding in ``u_ref + lambda a`` when ``|u_ref|`` is far larger than the box, the search
    runs again from that answer (inside the box: the rounding is then that of the answer's
    size), and where even that misses, the answer is the corner, which meets it.
    """
    an, bn, norm = (v[:, 0] for v in _normalised(a[:, None, :], b[:, None]))
    scale = _binary_scale(norm)
    a, b = a * scale[:, None], b * scale
    u0 = np.clip(u_ref, u_min, u_max)
    best = np.where(a > 0, u_max, u_min)  # the box corner that maximises a . u
    active = np.einsum("bm,bm->b", a, u0) < b
    feasible = _meets(an[:, None], bn[:, None], best)[:, 0]
    lam = np.zeros(b.shape)
    u = u0.copy()
    solve = active & feasible
    if np.any(solve):
        lam[solve], u[solve] = _breakpoints(u_ref[solve], a[solve], b[solve], best[solve], u_min, u_max)
        miss = solve & ~_meets(an[:, None], bn[:, None], u)[:, 0]
        if np.any(miss):  # again from the rounded answer; the corner if that misses too
            _, again = _breakpoints(u[miss], a[miss], b[miss], best[miss], u_min, u_max)
            met = _meets(an[miss][:, None], bn[miss][:, None], again)[:, 0]
            u[miss] = np.where(met[:, None], again, best[miss])
    # lambda of the scaled row is that of the row as given over the scale: 2 lambda scale is its multiplier
    # (inf where it exceeds the largest float: a row of norm ~1e-300 against |u_ref| ~ 1e8)
    with np.errstate(over="ignore"):
        multiplier = 2.0 * lam * scale
    return QPSolution(u=u, feasible=feasible, active=active, multiplier=multiplier[:, None])


@kernel
def _clip(x, lower, upper):
    """``np.clip`` of one float with bounds given once for all rows: a NaN propagates, and on a tie
    (``0.0`` against ``-0.0``) ``x`` is kept, as numpy does for such bounds (for bound arrays:
    :func:`sparc._numerics.clip`)."""
    x = lower if lower > x or math.isnan(lower) else x
    return upper if upper < x or math.isnan(upper) else x


@kernel
def _meets_scalar(a, b, u):
    """:func:`_meets` of one constraint ``a u >= b`` on one input, normalised here: ``a / c``,
    ``b / c`` with ``c = |a|`` (1 where ``a`` is 0 or not finite), as :func:`_normalised` divides."""
    c = abs(a) if 0 < abs(a) < np.inf else 1.0
    term, bn = a / c * u, b / c
    slack = term - bn
    if a == 0:  # a zero row rounds nothing
        return slack >= 0.0 and slack > -np.inf
    return slack >= -FEASIBILITY_TOLERANCE * (1.0 + abs(bn) + abs(term)) and slack > -np.inf


@kernel(error_model="numpy")  # x / 0 is +-inf or NaN, as numpy's
def _search_scalar(ur, ai, bi, corner, lower, upper):
    """:func:`_breakpoints` of one row on one input: ``(lambda, u)``. The two breakpoints are
    ``lambda = (lower - u_ref) / a`` and ``(upper - u_ref) / a`` (kept where finite and ``> 0``, else 0),
    ``phi`` at the second is ``a`` times the corner; ``0.0 +`` is einsum's start of a sum."""
    u0 = _clip(ur, lower, upper)
    s0, s1 = (lower - ur) / ai, (upper - ur) / ai
    s0 = s0 if math.isfinite(s0) and s0 > 0 else 0.0
    s1 = s1 if math.isfinite(s1) and s1 > 0 else 0.0
    s0, s1 = min(s0, s1), max(s0, s1)
    phi0 = 0.0 + ai * _clip(ur + s0 * ai, lower, upper)
    if phi0 >= bi:  # the first breakpoint at which phi reaches b
        lam_lo, phi_lo, lam_hi, phi_hi = 0.0, 0.0 + ai * u0, s0, phi0
    else:
        lam_lo, phi_lo, lam_hi, phi_hi = s0, phi0, s1, 0.0 + ai * corner
    slope = (phi_hi - phi_lo) / (lam_hi - lam_lo) if lam_hi > lam_lo else 0.0
    lam = lam_lo + (bi - phi_lo) / slope if slope > 0 else lam_hi
    return lam, _clip(ur + lam * ai, lower, upper)


@kernel(error_model="numpy")  # x / 0 is +-inf or NaN, as numpy's
def _single_scalar(u_ref, a, b, lower, upper, u, feasible, active, multiplier):
    """:func:`verified` of :func:`_single_constraint` for one input (``m = 1``), row by row with the
    same rounded operations: ``u_ref, a, b`` and the outputs ``(batch,)``. Feasible where the
    corner passes the check in normalised units (:func:`_meets_scalar`); the search
    (:func:`_search_scalar`) on the row times the power of two of :func:`_binary_scale` (the
    answer of the row as given, to the bit), again from its answer where that misses the
    constraint, and the corner where that misses too."""
    tol = FEASIBILITY_TOLERANCE
    for i in range(u_ref.size):
        ur = u_ref[i]
        norm = abs(a[i]) if 0 < abs(a[i]) < np.inf else 1.0
        scale = math.ldexp(1.0, -min(max(math.frexp(norm)[1], -1021), 1021))
        ai, bi = a[i] * scale, b[i] * scale
        u0 = _clip(ur, lower, upper)
        corner = upper if ai > 0 else lower
        active[i] = 0.0 + ai * u0 < bi
        ok = _meets_scalar(a[i], b[i], corner)
        lam, ui = 0.0, u0
        if active[i] and ok:
            lam, ui = _search_scalar(ur, ai, bi, corner, lower, upper)
            if not _meets_scalar(a[i], b[i], ui):  # rounding in u_ref + lambda a: again from the answer
                again = _search_scalar(ui, ai, bi, corner, lower, upper)[1]
                ui = again if _meets_scalar(a[i], b[i], again) else corner
        ok = (ok and _meets_scalar(a[i], b[i], ui) and ui >= lower - tol * (1.0 + abs(lower))
              and ui <= upper + tol * (1.0 + abs(upper)))
        u[i], feasible[i], multiplier[i] = ui if ok else u0, ok, 2.0 * lam * scale


@kernel(error_model="numpy")  # x / 0 is +-inf or NaN, as numpy's
def _scalar_input(u_ref, a, b, lower, upper, u, feasible, active, multiplier):
    """Several constraints ``a_k u >= b_k`` on one input, :func:`verified`, row by row: each bounds
    ``u`` from one side (``u >= b_k / a_k`` where ``a_k > 0``, ``u <= b_k / a_k`` where ``a_k < 0``,
    ``b_k <= 0`` where ``a_k = 0``); ``u`` is ``u_ref`` clipped to the intersection of those intervals
    with the box. ``u_ref, u, feasible, active: (batch,)``, ``a, b, multiplier: (batch, K)``; the
    binding constraint's multiplier from stationarity ``2 (u - u_ref) = mu_k a_k``. The same
    rounded operations as numpy's: the tightest bounds are its ``argmax`` / ``argmin`` (the first,
    a NaN before all), met with the box by ``np.maximum`` / ``np.minimum`` (a NaN propagates, on a
    tie the bound of the constraint). The answer is checked in normalised units
    (:func:`_meets_scalar`); normalising would not change it: ``b_k / a_k`` is the ratio of the
    normalised row ``(+-1, b_k / |a_k|)`` to the bit (IEEE rounding is sign-symmetric)."""
    tol = FEASIBILITY_TOLERANCE
    for i in range(u_ref.size):
        ur, k_lo, k_hi, low, high, sound = u_ref[i], 0, 0, -np.inf, np.inf, True
        for k in range(a.shape[1]):
            ratio = b[i, k] / a[i, k]
            low_k, high_k = ratio if a[i, k] > 0 else -np.inf, ratio if a[i, k] < 0 else np.inf
            if k == 0 or (not math.isnan(low) and not low_k <= low):
                k_lo, low = k, low_k
            if k == 0 or (not math.isnan(high) and not high_k >= high):
                k_hi, high = k, high_k
            sound = sound and (a[i, k] != 0 or b[i, k] <= 0)
        box = _clip(ur, lower, upper)
        lo_i = lower if lower > low or math.isnan(lower) else low
        hi_i = upper if upper < high or math.isnan(upper) else high
        ok = lo_i <= hi_i and sound
        ui = clip(ur, lo_i, hi_i) if ok else box
        multiplier[i] = 0.0
        if ok and ui > ur and low >= lower:
            multiplier[i, k_lo] = 2.0 * (ui - ur) / a[i, k_lo]
        if ok and ui < ur and high <= upper:
            multiplier[i, k_hi] = 2.0 * (ui - ur) / a[i, k_hi]
        binds = False
        for k in range(a.shape[1]):
            ok = ok and _meets_scalar(a[i, k], b[i, k], ui)
            binds = binds or multiplier[i, k] > 0
        ok = ok and ui >= lower - tol * (1.0 + abs(lower)) and ui <= upper + tol * (1.0 + abs(upper))
        u[i], feasible[i], active[i] = ui if ok else box, ok, not (lo_i <= hi_i and sound) or binds


def solve_cbf_qp(u_ref: np.ndarray, A: np.ndarray, b: np.ndarray, u_min: np.ndarray,
                 u_max: np.ndarray) -> QPSolution:
    """Exact batched solution of ``min ||u - u_ref||^2 s.t. A u >= b, u_min <= u <= u_max``.

    ``u_ref: (batch, m)``, ``A: (batch, K, m)``, ``b: (batch, K)``, bounds ``(m,)``. Two cases
    have a closed form, batched over episodes:

    * one constraint (``K = 1``), any ``m``: the minimiser is
      ``u(lambda) = clip(u_ref + lambda a, u_min, u_max)`` with the smallest ``lambda >= 0`` for
      which ``a . u(lambda) >= b``; ``phi(lambda) = a . u(lambda)`` is piecewise linear and
      non-decreasing, so ``lambda`` is found exactly between its ``2m`` breakpoints;
    * one input (``m = 1``), any ``K``: each constraint bounds ``u`` from one side; ``u`` is
      ``u_ref`` clipped to the intersection of those intervals with the box.

    One input is solved by compiled loops over the rows (:func:`_single_scalar`,
    :func:`_scalar_input`), one constraint on several inputs by numpy (:func:`_single_constraint`).

    Feasibility is decided, and every answer checked (:func:`verified`), in normalised units:
    each constraint over its norm, so that its slack is a distance whatever the rows' scale.
    Where ``|u_ref|`` is far larger than the box, ``u_ref + lambda a`` rounds at the size of
    ``u_ref`` (1e-8 at 1e8): an answer that misses its constraint so is solved again from itself
    (:func:`_single_constraint`), so a feasible problem is not called infeasible for it.

    The multipliers ``(batch, K)`` are those of the stated problem (stationarity
    ``2 (u - u_ref) = A^T mu + box terms``). Every answer is checked against its constraints
    before it is called feasible. Where no admissible ``u`` meets every constraint,
    ``feasible`` is False, ``u`` is ``clip(u_ref)`` and :class:`SafetyFilter` applies the
    system's fallback control instead. Other shapes need the general backend :func:`solve_qp_daqp`.
    """
    batch, k, m = A.shape
    if u_ref.shape != (batch, m) or b.shape != (batch, k):
        raise ShapeError(f"u_ref must be (batch, m) = ({batch}, {m}) and b (batch, K) = ({batch}, {k}); "
                         f"got {u_ref.shape} and {b.shape}")
    if k == 0:  # no agent: nothing to keep out of
        return QPSolution(u=np.clip(u_ref, u_min, u_max), feasible=np.ones(batch, bool), active=np.zeros(batch, bool),
                          multiplier=np.zeros((batch, 0)))
    if k == 1 and m > 1:
        return verified(_single_constraint(u_ref, A[:, 0], b[:, 0], u_min, u_max), u_ref, A, b, u_min, u_max)
    if m == 1:  # compiled, row by row
        u, multiplier = np.empty(batch), np.empty((batch, k))
        feasible, active = np.empty(batch, bool), np.empty(batch, bool)
        rows = (np.ascontiguousarray(u_ref[:, 0], dtype=float), np.ascontiguousarray(A[:, :, 0], dtype=float),
                np.ascontiguousarray(b, dtype=float), float(u_min[0]), float(u_max[0]))
        if k == 1:
            _single_scalar(rows[0], rows[1][:, 0], rows[2][:, 0], *rows[3:], u, feasible, active, multiplier[:, 0])
        else:
            _scalar_input(*rows, u, feasible, active, multiplier)
        return QPSolution(u=u[:, None], feasible=feasible, active=active, multiplier=multiplier)
    raise ConfigError(f"the exact solver handles one constraint or one input; got K={k} constraints and "
                      f"m={m} inputs (use the 'daqp' backend)")


def solve_qp_daqp(u_ref: np.ndarray, A: np.ndarray, b: np.ndarray, u_min: np.ndarray,
                  u_max: np.ndarray) -> QPSolution:
    """``min ||u - u_ref||^2 s.t. A u >= b, u_min <= u <= u_max`` for several constraints, with daqp.

    ``u_ref: (batch, m)``, ``A: (batch, K, m)``, ``b: (batch, K)``. daqp (dual active set, MIT
    licence) solves one small dense QP per episode: a Python loop over the batch, so this is the
    general path, not the fast one. Each constraint is divided by its norm first
    (:func:`_normalised`: daqp's tolerances are absolute, and rows of norm 1e-6 passed them with
    ``u_ref`` itself); a zero row is met iff ``b_k <= 0`` and is not given to daqp. An answer that
    misses its (normalised) constraints by rounding, ``|u_ref|`` far larger than the box, is
    solved again from itself. The multipliers are those of the stated rows. Every answer is
    checked (:func:`verified`); infeasible rows are flagged and keep ``clip(u_ref)``.
    """
    import daqp
    batch, k, m = A.shape
    if u_ref.shape != (batch, m) or b.shape != (batch, k):
        raise ShapeError(f"u_ref must be (batch, m) = ({batch}, {m}) and b (batch, K) = ({batch}, {k}); "
                         f"got {u_ref.shape} and {b.shape}")
    An, bn, norm = _normalised(A, b)
    zero = ~np.any(An != 0, axis=2)
    H = 2.0 * np.eye(m)
    upper = np.r_[u_max, np.full(k, np.inf)]
    lower = np.broadcast_to(np.r_[u_min, np.zeros(k)], (batch, m + k)).copy()
    lower[:, m:] = np.where(zero, -np.inf, bn)  # a zero row binds nothing where b <= 0
    sense = np.zeros(m + k, dtype=np.intc)
    u = np.clip(u_ref, u_min, u_max)
    feasible = ~np.any(zero & ~(bn <= 0), axis=1)
    lam = np.zeros((batch, k))
    for i in np.flatnonzero(feasible):
        x, _, flag, info = daqp.solve(H, -2.0 * u_ref[i], An[i], upper, lower[i], sense, primal_tol=1e-12)
        if flag == 1:
            u[i] = np.clip(x, u_min, u_max)  # daqp's may lie outside by rounding
            lam[i] = -info["lam"][m:]  # daqp's sign convention for lower bounds is negative
        else:
            feasible[i] = False
    for i in np.flatnonzero(feasible & ~_meets(An, bn, u).all(axis=1)):  # again from the rounded answer
        x, _, flag, _ = daqp.solve(H, -2.0 * u[i], An[i], upper, lower[i], sense, primal_tol=1e-12)
        if flag == 1:
            u[i] = np.clip(x, u_min, u_max)
    active = feasible & np.any(lam > 0, axis=1)
    sol = _verified_normalised(QPSolution(u=u, feasible=feasible, active=active, multiplier=lam), u_ref, An, bn,
                               u_min, u_max)
    return sol._replace(multiplier=lam / norm)


def _changed(u, u_ref, lower, upper) -> np.ndarray:
    """Where the filter's ``u`` differs from ``clip(u_ref)`` by more than solver rounding (elementwise)."""
    return np.abs(u - np.clip(u_ref, lower, upper)) > FEASIBILITY_TOLERANCE * (1.0 + np.abs(u))


def _check_filtered_system(system: ControlAffineSystem) -> None:
    """What both filters' kernels read without bounds checks: the bounds ``(m,)`` and the
    fallback's ``(batch, m)``, checked once at construction (before a step needs the fallback)."""
    check_bounds(system)
    _fallback(system, np.zeros((3, system.state_dim)))


def _fallback(system: ControlAffineSystem, x: np.ndarray) -> np.ndarray:
    """``system.fallback_control(x)`` at ``x: (batch, n)`` with non-finite entries as 0, ``(batch, m)``."""
    fallback = np.asarray(system.fallback_control(np.where(np.isfinite(x), x, 0.0)), dtype=float)
    if fallback.shape != (len(x), system.input_dim):
        raise ShapeError(f"{type(system).__name__}.fallback_control must give (batch, m) = ({len(x)}, "
                         f"{system.input_dim}); got {fallback.shape}")
    return fallback


def _presence(present, region: BoxRegion) -> np.ndarray:
    """``present: (batch, K)`` bool for the region's ``K`` boxes (all True where None)."""
    shape = region.centre.shape[:2]
    if present is None:
        return np.ones(shape, bool)
    present = np.asarray(present)
    if present.shape != shape or present.dtype != bool:
        raise ShapeError(f"present must be a bool array (batch, K) = {shape}, one flag per box of the region; got "
                         f"{present.dtype} {present.shape}")
    return present


def _filter_inputs(system: ControlAffineSystem, x, u_ref, region: BoxRegion) -> tuple[np.ndarray, np.ndarray]:
    """``x: (batch, n)`` and ``u_ref: (batch, m)`` as float arrays whose batch is the region's;
    non-finite entries are allowed (they are faults, answered with the fallback control)."""
    x, u_ref = system.check_state(x, finite=False), system.check_input(u_ref, "u_ref", finite=False)
    if len(u_ref) != len(x) or region.centre.shape[0] != len(x):
        raise ShapeError(f"x, u_ref and the region's centre (batch, N, 2) must share the batch; got x {x.shape}, "
                         f"u_ref {u_ref.shape} and centre {region.centre.shape}")
    return x, u_ref


class FilterResult(NamedTuple):
    """Control and per-episode diagnostics of one filter call.

    ``u: (batch, m)``; ``h: (batch, N)``; ``active`` (the filter changed ``u_ref``),
    ``feasible`` and ``fault`` (a non-finite input: state, reference, prediction or region)
    ``: (batch,)`` bool.
    """

    u: np.ndarray
    h: np.ndarray
    active: np.ndarray
    feasible: np.ndarray
    fault: np.ndarray


@dataclass(frozen=True, kw_only=True)
class SafetyFilter:
    """CBF-QP safety filter keeping ``system`` at least ``d_safe`` from each agent's region.

    One constraint per agent ``i``: ``Lf h_i + Lg h_i u >= -gamma h_i``. ``gamma`` (1/s) is the
    slope of ``beta(h) = gamma * h``. ``backend``: ``"exact"`` (:func:`solve_cbf_qp`, batched in
    closed form: one agent, or one input), ``"daqp"`` (:func:`solve_qp_daqp`, any shape, one QP
    per episode) or ``"auto"`` (exact where it applies, daqp otherwise).

    ``barrier``: your own barrier instead of the distance to the boxes, a callable
    ``barrier(x, region) -> BarrierValue(h: (batch, K), grad: (batch, K, n))`` (``K`` constraints,
    safe where ``h >= 0``; ``d_safe`` is then not used), for relative degree 1; it is probed at
    construction on a batch of zero states and unit boxes.

    Infeasible steps (no admissible input meets every constraint, e.g. the vehicle is already
    inside the margin) get ``system.fallback_control(x)`` (for the vehicle: brake to a stop) and
    are flagged: the guarantee is void there. So do faulty steps, whose inputs are not finite
    (a predictor returning NaN, a missing observation, a non-finite reference): the output is
    always finite and within the input bounds. ``fallback_control`` is called only in a step
    where some episode needs it (and once at construction, to check its shape).
    """

    system: ControlAffineSystem
    d_safe: float
    gamma: float = 1.0
    backend: str = "auto"
    relative_degree: int = 1
    gamma2: float = 1.0
    barrier: Callable[[np.ndarray, BoxRegion], BarrierValue] | None = None

    def __post_init__(self):
        check_positive(self.d_safe, "d_safe", allow_zero=True)
        check_positive(self.gamma, "gamma")
        check_positive(self.gamma2, "gamma2")
        check_choice(self.backend, "backend", ("auto", "exact", "daqp"))
        check_choice(self.relative_degree, "relative_degree", (1, 2))
        _check_filtered_system(self.system)
        if self.barrier is not None:
            if self.relative_degree != 1:
                raise ConfigError("a user barrier needs relative_degree=1 (the second-order constraint needs the "
                                  f"distance's Hessian); got relative_degree={self.relative_degree}")
            _probe_barrier(self.barrier, self.system)

    def constraints(self, x: np.ndarray, region: BoxRegion) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``h: (batch, N)`` and the linear constraints ``A u >= b`` of every agent.

        Relative degree 1: ``A = Lg h: (batch, N, m)``, ``b = -gamma h - Lf h: (batch, N)``.
        Relative degree 2 (high-order CBF, Xiao & Belta 2021): with ``psi_1 = h_dot + gamma h``,
        require ``psi_1_dot + gamma2 psi_1 >= 0``, i.e. for ``p_ddot = A0 + A1 u`` and
        ``h = d(p) - d_safe``: ``n . A1 u >= -(p_dot^T H p_dot + n . A0 + (gamma + gamma2) n . p_dot
        + gamma gamma2 h)``, ``n`` and ``H`` the gradient and Hessian of the distance ``d``.
        """
        if self.relative_degree == 2:
            return self._second_order(x, region)
        h, grad = (region_barrier(self.system, x, region, self.d_safe) if self.barrier is None
                   else self.barrier(x, region))
        h, grad = np.asarray(h, dtype=float), np.asarray(grad, dtype=float)
        f, g = np.asarray(self.system.f(x), dtype=float), np.asarray(self.system.g(x), dtype=float)
        (batch, n), m = x.shape, self.system.input_dim
        if h.ndim != 2 or grad.shape != h.shape + (n,) or len(h) != batch or f.shape != (batch, n) or g.shape != (
                batch, n, m):
            raise ShapeError(f"the barrier's h (batch, K) and gradient (batch, K, n), f(x) (batch, n) and g(x) (batch, "
                             f"n, m) must agree with batch {batch}, n = {n}, m = {m}; got h {h.shape}, gradient "
                             f"{grad.shape}, f {f.shape} and g {g.shape}")
        A, b = np.empty(grad.shape[:2] + (m,)), np.empty(h.shape)
        _lie_rows(h, grad, f, g, float(self.gamma), A, b)
        return h, A, b

    def _second_order(self, x, region):
        system = self.system
        p = system.position(x)
        p_dot = np.einsum("bpn,bn->bp", system.position_jacobian(x), system.f(x))
        d, n = region.distance(p)
        hess = region.distance_hessian(p)
        a0, a1 = system.position_acceleration(x)
        h = d - self.d_safe
        h_dot = np.einsum("bkp,bp->bk", n, p_dot)
        curvature = np.einsum("bp,bkpq,bq->bk", p_dot, hess, p_dot)
        b = -(curvature + np.einsum("bkp,bp->bk", n, a0) + (self.gamma + self.gamma2) * h_dot
              + self.gamma * self.gamma2 * h)
        return h, np.einsum("bkp,bpm->bkm", n, a1), b

    def __call__(self, x: np.ndarray, u_ref: np.ndarray, region: BoxRegion, lead_time=None,
                 present=None) -> FilterResult:
        """Filter ``u_ref: (batch, m)`` at states ``x: (batch, n)`` against ``region`` (N boxes).

        ``present: (batch, N)`` (default all): the boxes whose agents are there; an absent one's
        constraint is ``0 u >= 0`` (met by every input) and its ``h`` inf. ``lead_time`` (when each
        box holds its agent) is not used: the barrier treats every box as an obstacle now."""
        x, u_ref = _filter_inputs(self.system, x, u_ref, region)
        present = None if present is None else _presence(present, region)
        lo, hi = self.system.u_min, self.system.u_max
        with np.errstate(invalid="ignore"):
            h, A, b = self.constraints(x, region)
        if present is not None:
            if h.shape != present.shape:
                raise ShapeError(f"present must be (batch, K) = {h.shape}, one flag per constraint of the barrier; "
                                 f"got {present.shape}")
            absent = ~present
            A[absent], b[absent], h = 0.0, 0.0, np.where(present, h, np.inf)
        # the sound rows are solved; a faulty one (a NaN or an infinity in its A, b or u_ref; x enters
        # through b) is solved as A = 0, b = 0, u_ref = 0 and gets the fallback
        fault, u_sound = np.empty(len(x), bool), np.empty_like(u_ref)
        _sound_rows(A, b, u_ref, fault, u_sound)
        if present is not None:  # a non-finite state is a fault even where no constraint reads it
            fault |= ~np.isfinite(x).all(axis=1)
        agents = h.shape[1]
        if self.backend == "exact" or (self.backend == "auto" and (agents <= 1 or self.system.input_dim == 1)):
            sol = solve_cbf_qp(u_sound, A, b, lo, hi)
        else:
            sol = solve_qp_daqp(u_sound, A, b, lo, hi)
        ok = sol.feasible & ~fault
        fallback = u_sound if ok.all() else _fallback(self.system, x)  # _applied reads it only where not ok
        u, active = np.empty_like(u_ref), np.empty(len(x), bool)
        _applied(sol.u, ok, fallback, u_sound, lo, hi, u, active)
        return FilterResult(u=u, h=h, active=active, feasible=ok, fault=fault)


@kernel
def _lie_rows(h, grad, f, g, gamma, A, b):
    """The CBF constraints ``A u >= b`` of a relative-degree-1 barrier: ``A = Lg h = grad g:
    (batch, K, m)`` and ``b = -gamma h - Lf h = -gamma h - grad f: (batch, K)``, from ``h: (batch,
    K)``, ``grad: (batch, K, n)``, ``f: (batch, n)``, ``g: (batch, n, m)``. Each sum starts at 0.0
    and adds over ``n`` in order, as numpy's einsum does for ``n <= 2`` (for larger ``n`` einsum's
    order depends on the CPU's vector width: the two agree within rounding)."""
    for i in range(grad.shape[0]):
        for k in range(grad.shape[1]):
            lf = 0.0
            for s in range(grad.shape[2]):
                lf += grad[i, k, s] * f[i, s]
            b[i, k] = -gamma * h[i, k] - lf
            for c in range(g.shape[2]):
                lg = 0.0
                for s in range(grad.shape[2]):
                    lg += grad[i, k, s] * g[i, s, c]
                A[i, k, c] = lg


@kernel
def _sound_rows(A, b, u_ref, fault, u_sound):
    """``fault[i]``: an entry of ``A[i]: (K, m)``, ``b[i]: (K,)`` or ``u_ref[i]: (m,)`` is not
    finite; there ``A[i]``, ``b[i]`` (in place) and ``u_sound[i]`` are 0, elsewhere ``u_sound[i] =
    u_ref[i]``. Column by column, each a pass over the rows (a loop that vectorises)."""
    batch = A.shape[0]
    probe = np.zeros(batch)  # v * 0 is a zero for a finite v, NaN for a NaN or an infinity
    for k in range(A.shape[1]):
        for i in range(batch):
            probe[i] += b[i, k] * 0.0
        for c in range(A.shape[2]):
            for i in range(batch):
                probe[i] += A[i, k, c] * 0.0
    for c in range(u_ref.shape[1]):
        for i in range(batch):
            probe[i] += u_ref[i, c] * 0.0
    u_sound[:] = u_ref
    for i in range(batch):
        fault[i] = probe[i] != probe[i]
        if fault[i]:
            A[i], b[i], u_sound[i] = 0.0, 0.0, 0.0


@kernel
def _applied(u_qp, ok, fallback, u_ref, lower, upper, u, active):
    """``u = u_qp`` where ``ok``, else ``fallback`` (all ``(batch, m)``), and ``active``: not ``ok``,
    or some ``|u - clip(u_ref)| > tol (1 + |u|)`` (:func:`_changed`)."""
    for i in range(u.shape[0]):
        changed = False
        for c in range(u.shape[1]):
            u[i, c] = value = u_qp[i, c] if ok[i] else fallback[i, c]
            changed = changed or abs(value - clip(u_ref[i, c], lower[c], upper[c])) > (
                FEASIBILITY_TOLERANCE * (1.0 + abs(value)))
        active[i] = not ok[i] or changed


def _check_speed_input(system: ControlAffineSystem) -> None:
    """Refuse a system whose input does not move its position directly: ``J(x) g(x) = 0``
    (``J = position_jacobian``, ``(batch, 2, n)``; ``g: (batch, n, m)``) at both probe states
    ``x = 0`` and ``x = 1`` (every entry), where the path filter needs ``p_dot = J (f + g u)`` to
    depend on ``u``."""
    name = type(system).__name__
    x = np.zeros((2, system.state_dim))
    x[1] = 1.0
    jac, g = np.asarray(system.position_jacobian(x), dtype=float), np.asarray(system.g(x), dtype=float)
    if jac.shape != (2, 2, system.state_dim) or g.shape != (2, system.state_dim, system.input_dim):
        raise ShapeError(f"{name}.position_jacobian(x) and g(x) must give (batch, 2, n) = (2, 2, {system.state_dim}) "
                         f"and (batch, n, m) = (2, {system.state_dim}, {system.input_dim}); got {jac.shape} and "
                         f"{g.shape}")
    if np.all(np.einsum("bpn,bnm->bpm", jac, g) == 0):
        raise ConfigError(f"PathFilter needs an input that sets the planar velocity (a speed, as RoadVehicle1D's: "
                          f"velocity(x, u) = v0(x) + v1(x) u); {name}'s input does not move its position directly "
                          "(position_jacobian(x) @ g(x) = 0 at x = 0 and x = 1: an acceleration, say), so the path "
                          "under a held input is not p(x) + tau velocity(x, u). For an acceleration input use "
                          "SafetyFilter(relative_degree=2).")


@kernel
def _slab(r, w, extent):
    """Open interval of ``u`` with ``|r + u w| < extent`` (all or nothing where ``w = 0``)."""
    if w != 0:
        t1, t2 = (-extent - r) / w, (extent - r) / w
        return min(t1, t2), max(t1, t2)
    return (-np.inf, np.inf) if abs(r) < extent else (np.inf, -np.inf)


@kernel
def _interval(rx, ry, wx, wy, hx, hy, d):
    """``(lo, hi)`` of :func:`excluded_interval` for one box: ``r = q - centre``, ``w``, half-widths
    ``h``, margin ``d``."""
    lo, hi = np.inf, -np.inf
    for ex, ey in ((hx + d, hy), (hx, hy + d)):  # the two widened boxes
        ay, by = _slab(ry, wy, ey)
        if ay < by:  # else the piece is empty whatever the other slab (for the road vehicle w_y = 0: no division)
            ax, bx = _slab(rx, wx, ex)
            a, b = max(ax, ay), min(bx, by)
            if a < b:  # the hull of the pieces met so far and (a, b)
                lo, hi = min(lo, a), max(hi, b)
    a = wx * wx + wy * wy
    for sx, sy in ((1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)):  # |r + u w - corner| < d: quadratic in u
        cx, cy = rx - sx * hx, ry - sy * hy
        b, c = wx * cx + wy * cy, cx * cx + cy * cy - d * d
        if a > 0:
            disc = b * b - a * c
            if disc > 0:  # False for NaN: a corner at infinity
                root, mid = math.sqrt(disc) / a, -b / a
                if mid - root < mid + root:
                    lo, hi = min(lo, mid - root), max(hi, mid + root)
        elif c < 0:
            lo, hi = -np.inf, np.inf
    if not lo < hi:
        return np.inf, np.inf
    return lo, hi


@kernel
def _intervals(rx, ry, wx, wy, hx, hy, d, lo, hi):
    """:func:`_interval` over flat arrays of equal length, into ``lo, hi``."""
    for i in range(rx.size):
        lo[i], hi[i] = _interval(rx[i], ry[i], wx[i], wy[i], hx[i], hy[i], d[i])


def excluded_interval(q, w, centre, half_width, d):
    """The open interval ``(lo, hi)`` of ``u`` for which ``q + u w`` is closer than ``d`` to a box.

    ``q, w, centre: (batch, K, 2)``, ``half_width`` broadcasting to them, ``d`` to ``(batch, K)``;
    returns ``lo, hi: (batch, K)``, ``lo = hi = +inf`` where no ``u`` is excluded (at ``d = 0``:
    the points inside the open box). The points closer than ``d`` form the box grown by ``d``: the
    union of the box widened by ``d`` along ``x``, the box widened along ``y`` and the four discs
    of radius ``d`` at its corners. That union is convex, so its trace on the line is the hull of
    the pieces' intervals: ``|r_x + u w_x| < e_x`` and ``|r_y + u w_y| < e_y`` for each widened
    box (``r = q - centre``), ``|r + u w - c|^2 < d^2`` (roots of a quadratic) for each corner ``c``.
    """
    q, w, centre = (np.asarray(a, dtype=float) for a in (q, w, centre))
    half_width, d = np.asarray(half_width, dtype=float), np.asarray(d, dtype=float)
    r = q - centre
    shape = np.broadcast_shapes(r.shape[:-1], w.shape[:-1], half_width.shape[:-1], d.shape)
    flat = [np.ascontiguousarray(np.broadcast_to(a, shape)).ravel()
            for a in (r[..., 0], r[..., 1], w[..., 0], w[..., 1], half_width[..., 0], half_width[..., 1], d)]
    lo, hi = np.empty(flat[0].size), np.empty(flat[0].size)
    _intervals(*flat, lo, hi)
    return lo.reshape(shape), hi.reshape(shape)


@kernel
def _closest(u, lower, upper, lo, hi):
    """:func:`closest_allowed` for one row: ``u`` scalar, ``lo, hi: (K,)``; returns ``(u*, feasible)``."""
    u = min(max(u, lower), upper)
    left, right = np.inf, -np.inf
    for k in range(lo.size):  # the intervals holding u
        if lo[k] < u < hi[k]:
            left, right = min(left, lo[k]), max(right, hi[k])
    if not left < right:
        return u, True
    grown = True
    while grown:  # add every interval overlapping the open component (left, right) until none is left
        grown = False
        for k in range(lo.size):
            if lo[k] < right and hi[k] > left and (lo[k] < left or hi[k] > right):
                left, right, grown = min(left, lo[k]), max(right, hi[k]), True
    ok_left = left >= lower and math.isfinite(left)
    ok_right = right <= upper and math.isfinite(right)
    if ok_left and ok_right:
        return (left if u - left <= right - u else right), True
    if ok_left:
        return left, True
    if ok_right:
        return right, True
    return u, False


@kernel
def _closest_rows(u, lower, upper, lo, hi, out, feasible):
    """:func:`_closest` for every row of ``lo, hi: (batch, K)``, into ``out, feasible: (batch,)``."""
    for b in range(u.size):
        out[b], feasible[b] = _closest(u[b], lower, upper, lo[b], hi[b])


def closest_allowed(u, lower, upper, lo, hi):
    """The point of ``[lower, upper]`` outside every open interval ``(lo_k, hi_k)`` closest to ``u``.

    ``u: (batch,)``, scalar bounds, ``lo, hi: (batch, K)`` (no NaN; ``lo = hi = inf`` for an
    empty interval). Returns ``u*`` and ``feasible``, each ``(batch,)``. Exact: the intervals
    holding ``clip(u)`` and every interval overlapping their union, repeatedly, form the
    connected component ``(left, right)`` of the union around it (intervals meeting at an end
    point stay apart: the end point is allowed). ``clip(u)`` is kept if no interval holds it,
    else the nearer admissible end of its component (the lower one on a tie); no admissible end
    means infeasible (``u*`` is ``clip(u)`` there).
    """
    u, lo, hi = (np.ascontiguousarray(v, dtype=float) for v in (u, lo, hi))
    if u.ndim != 1 or lo.ndim != 2 or lo.shape != hi.shape or len(lo) != len(u):
        raise ShapeError(f"closest_allowed: u must be (batch,) and lo, hi both (batch, K); got u {u.shape}, lo "
                         f"{lo.shape} and hi {hi.shape}")
    if np.isnan(lo).any() or np.isnan(hi).any():
        raise ConfigError("closest_allowed: the intervals must not be NaN; got "
                          f"{int(np.isnan(lo).sum() + np.isnan(hi).sum())} NaN ends")
    out, feasible = np.empty(u.shape), np.empty(u.shape, bool)
    _closest_rows(u, float(lower), float(upper), lo, hi, out, feasible)
    return out, feasible


@kernel
def _misses(rx, ry, wx, wy, hx, hy, d, lower, upper):
    """True where a box (``r, w, h, d`` as in :func:`_interval`) excludes no ``u`` between ``lower`` and ``upper``.

    A conservative slab test of the box grown by ``d`` as a rectangle, with no division or root:
    both ends of ``r + u w``, ``u = lower, upper``, lie at least ``m = 1e-6 (|r_x| + |r_y| + h_x +
    h_y + d + (|lower| + |upper|)(|w_x| + |w_y|))`` beyond one of its sides (never where ``m`` is
    not finite: an infinite half-width or bound). The segment is then at least ``m`` from every
    piece of :func:`_interval`, while rounding moves a slab's ends by ``~1e-16`` of that scale and
    a corner's roots by at most ``sqrt(13 eps) |c| / |w| < m / (20 |w|)``, ``|c|^2 = c_x^2 + c_y^2
    + d^2`` (the discriminant ``a (d^2 - dist^2)`` is off by up to ``13 eps a |c|^2``): the interval
    :func:`_interval` returns is then empty or lies beyond ``lower`` or ``upper``, on one side.
    """
    m = 1e-6 * (abs(rx) + abs(ry) + hx + hy + d + (abs(lower) + abs(upper)) * (abs(wx) + abs(wy)))
    ex, ey = hx + d + m, hy + d + m
    x0, x1, y0, y1 = rx + lower * wx, rx + upper * wx, ry + lower * wy, ry + upper * wy
    return m < np.inf and (min(x0, x1) >= ex or max(x0, x1) <= -ex or min(y0, y1) >= ey or max(y0, y1) <= -ey)


@kernel
def _path_rows(r, w, half, n, d, u_ref, lower, upper, lo, hi):
    """Excluded intervals of the first ``n`` boxes of one row at margin ``d`` into ``lo, hi`` and the
    closest allowed input."""
    for k in range(n):
        lo[k], hi[k] = _interval(r[k, 0], r[k, 1], w[k, 0], w[k, 1], half[k, 0], half[k, 1], d)
    return _closest(u_ref, lower, upper, lo[:n], hi[:n])


@kernel
def _beyond(point, centre, half):
    """``point - clip(point, centre - half, centre + half)``: how far a coordinate lies outside the box."""
    return point - min(max(point, centre - half), centre + half)


@kernel
def _checked(u, feasible, h, centre, d_safe, fallback):
    """One row's answer after its check: ``(u, feasible)``.

    Feasible only where every clearance ``h: (K,)`` is ``>= -tol (1 + d_safe + max |centre|)``
    (``centre: (K, 2)``, ``tol`` = :data:`FEASIBILITY_TOLERANCE`: rounding passes, a path closer
    than ``d_safe`` does not), else the ``fallback``.
    """
    clear = True
    for j in range(h.size):
        clear = clear and h[j] >= 0.0
    if not clear:  # h >= 0 passes whatever the scale: it is needed only here
        top = 0.0
        for j in range(h.size):
            if h[j] < np.inf:  # a box of an absent agent (h inf) has no centre
                top = max(top, abs(centre[j, 0]), abs(centre[j, 1]))
        clear = True
        for j in range(h.size):
            clear = clear and h[j] >= -FEASIBILITY_TOLERANCE * (1.0 + d_safe + top)
    if feasible and not clear:
        u = fallback
    return u, feasible and clear


@kernel
def _path_filter(p, v0, v1, tau, centre, half, present, d_safe, u_ref, lower, upper, fallback, bisections, fault, u,
                 feasible, h_out):
    """The path filter on every row, into ``u, feasible: (batch,)`` and the clearance
    ``h_out: (batch, K)``, the distance from the point met to each box minus ``d_safe`` (see
    :class:`PathFilter`), each answer checked (:func:`_checked`).

    ``p, v0, v1: (batch, 2)``: position and velocity ``v0 + u v1``; ``tau: (K,)``; ``centre,
    half: (batch, K, 2)``; ``present: (batch, K)``: boxes of absent agents are skipped (``h_out``
    inf); ``fault: (batch,)`` on entry where the state or ``u_ref`` is not finite or a present box's
    half-width is NaN, on exit also where a present box's centre is not finite. Box ``k`` is met at ``q_k + u
    w_k``, ``q_k = p + tau_k v0``, ``w_k = tau_k v1``. Rows where no input keeps ``d_safe`` get
    the input of the largest margin found by bisection and ``feasible`` False; ``fallback`` where
    even margin 0 admits none and on ``fault`` rows (``h_out`` NaN there). Only the boxes
    :func:`_misses` keeps are solved for, which gives the answer of every box (why:
    docs/authors_benchmark.md, "Why pruning boxes is exact").
    """
    batch, k = centre.shape[0], centre.shape[1]
    r, w, h = np.empty((k, 2)), np.empty((k, 2)), np.empty((k, 2))
    lo, hi = np.empty(k), np.empty(k)
    for b in range(batch):
        n, bad = 0, fault[b]
        for j in range(k):
            if not present[b, j]:
                continue
            bad = bad or not (math.isfinite(centre[b, j, 0]) and math.isfinite(centre[b, j, 1]))
            rx, ry = p[b, 0] + tau[j] * v0[b, 0] - centre[b, j, 0], p[b, 1] + tau[j] * v0[b, 1] - centre[b, j, 1]
            wx, wy, hx, hy = tau[j] * v1[b, 0], tau[j] * v1[b, 1], half[b, j, 0], half[b, j, 1]
            if not _misses(rx, ry, wx, wy, hx, hy, d_safe, lower, upper):
                r[n, 0], r[n, 1], w[n, 0], w[n, 1], h[n, 0], h[n, 1] = rx, ry, wx, wy, hx, hy
                n += 1
        if bad:
            fault[b], u[b], feasible[b] = True, fallback[b], False
            h_out[b] = np.nan
            continue
        ub, ok = _path_rows(r, w, h, n, d_safe, u_ref[b], lower, upper, lo, hi)
        if not ok:  # bisection on the margin in [0, d_safe], on the boxes excluding something
            m = 0
            for j in range(n):
                if lo[j] < np.inf:
                    r[m], w[m], h[m] = r[j], w[j], h[j]
                    m += 1
            below, above = 0.0, d_safe
            best, found = _path_rows(r, w, h, m, 0.0, u_ref[b], lower, upper, lo, hi)
            ub = best if found else fallback[b]
            for _ in range(bisections):
                mid = 0.5 * (below + above)
                cand, found = _path_rows(r, w, h, m, mid, u_ref[b], lower, upper, lo, hi)
                if found:
                    ub, below = cand, mid
                else:
                    above = mid
        for j in range(k):  # dist(q + u w, [centre - half, centre + half]), as BoxRegion.distance
            if not present[b, j]:
                h_out[b, j] = np.inf
                continue
            dx = _beyond(p[b, 0] + tau[j] * v0[b, 0] + ub * (tau[j] * v1[b, 0]), centre[b, j, 0], half[b, j, 0])
            dy = _beyond(p[b, 1] + tau[j] * v0[b, 1] + ub * (tau[j] * v1[b, 1]), centre[b, j, 1], half[b, j, 1])
            h_out[b, j] = norm2d(dx, dy) - d_safe
        u[b], feasible[b] = _checked(ub, ok, h_out[b], centre[b], d_safe, fallback[b])


#: how far (in units of ``1 + max(|u_min|, |u_max|)``) a route segment's excluded interval is carried past
#: an interior joint, so that intervals of consecutive segments excluding the joint overlap (open
#: intervals meeting at a point would admit it)
ROUTE_JOINT_OVERLAP = 1e-9


def route_intervals(route: Route, s, tau, centre, half_width, d, lower: float, upper: float, present=None):
    """The open intervals of ``u`` for which ``route(s + u tau_k)`` is closer than ``d`` to box ``k``.

    ``s: (batch,)`` arc lengths, ``tau: (K,)`` lead times, ``centre: (batch, K, 2)``,
    ``half_width`` broadcasting to it, ``d: (batch,)`` margins, ``present: (batch, K)``. Box
    ``k`` can be met anywhere on the reach ``[s + lower tau_k, s + upper tau_k]``; on route
    segment ``i`` (arc ``[a_i, a_{i+1}]``, start ``P_i``, direction ``e_i``) the point met is
    ``q + u w``, ``q = P_i + (s - a_i) e_i``, ``w = tau_k e_i``, for ``u`` in ``[(a_i - s) /
    tau_k, (a_{i+1} - s) / tau_k]``: :func:`excluded_interval` of that line cut to that range
    (the end segments uncut beyond the route's ends; at an interior joint carried
    :data:`ROUTE_JOINT_OVERLAP` past it, a conservative sliver). Returns ``lo, hi: (batch, J)``,
    ``J`` the most (box, segment) pairs of a row, ``lo = hi = inf`` for an empty or padding entry.
    """
    s, tau = np.asarray(s, dtype=float), np.asarray(tau, dtype=float)
    centre = np.asarray(centre, dtype=float)
    half = np.broadcast_to(np.asarray(half_width, dtype=float), centre.shape)
    batch, boxes = centre.shape[:2]
    present = np.ones((batch, boxes), bool) if present is None else present
    row, box = np.nonzero(present)
    reach_lo, reach_hi = s[row] + lower * tau[box], s[row] + upper * tau[box]
    first, last = route.segment(reach_lo), route.segment(reach_hi)
    count = last - first + 1
    start = np.cumsum(count) - count
    pair = np.repeat(np.arange(len(row)), count)
    seg = first[pair] + np.arange(int(count.sum())) - start[pair]
    row, box = row[pair], box[pair]
    e, a = route.direction[seg], route.arc[seg]
    q = route.points[seg] + (s[row] - a)[:, None] * e
    w = tau[box, None] * e
    lo, hi = excluded_interval(q, w, centre[row, box], half[row, box], np.asarray(d, dtype=float)[row])
    slack = ROUTE_JOINT_OVERLAP * (1.0 + max(abs(lower), abs(upper)))
    cut_lo = np.where(seg > 0, (a - s[row]) / tau[box] - slack, -np.inf)
    cut_hi = np.where(seg < route.segments - 1, (route.arc[seg + 1] - s[row]) / tau[box] + slack, np.inf)
    lo, hi = np.maximum(lo, cut_lo), np.minimum(hi, cut_hi)
    empty = ~(lo < hi)
    lo[empty], hi[empty] = np.inf, np.inf
    per_row = np.bincount(row, minlength=batch)
    out_lo = np.full((batch, max(int(per_row.max(initial=0)), 1)), np.inf)
    out_hi = out_lo.copy()
    order = np.argsort(row, kind="stable")
    column = np.arange(len(row)) - np.repeat(np.cumsum(per_row) - per_row, per_row)
    out_lo[row[order], column], out_hi[row[order], column] = lo[order], hi[order]
    return out_lo, out_hi


def _route_filter(route, s, tau, centre, half, present, d_safe, u_ref, lower, upper, fallback, bisections, fault):
    """:class:`PathFilter` along a route (its docstring, :func:`route_intervals`), batched:
    ``(u, feasible, h)``; the largest margin by bisection where ``d_safe`` admits no input, the
    ``fallback`` where even margin 0 admits none, and every answer checked as :func:`_checked` does."""
    batch = len(s)
    live = present & ~fault[:, None]
    bad_centre = (live & ~np.isfinite(centre).all(axis=2)).any(axis=1)
    fault |= bad_centre
    live &= ~fault[:, None]
    centre = np.where(live[..., None], centre, 0.0)  # the boxes not read (absent, faulty rows) at 0

    def solve(d):
        lo, hi = route_intervals(route, s, tau, centre, half, d, lower, upper, live)
        return closest_allowed(u_ref, lower, upper, lo, hi)

    u, feasible = solve(np.full(batch, d_safe))
    stuck = ~feasible & ~fault
    if stuck.any():  # the largest margin in [0, d_safe] that admits an input
        below, above = np.zeros(batch), np.full(batch, d_safe)
        best, found = solve(below)
        u = np.where(stuck, np.where(found, best, fallback), u)
        for _ in range(bisections):
            mid = 0.5 * (below + above)
            cand, found = solve(mid)
            take = stuck & found
            u = np.where(take, cand, u)
            below, above = np.where(take, mid, below), np.where(stuck & ~found, mid, above)
    point = route.position(s[:, None] + u[:, None] * tau[None, :])  # (batch, K, 2)
    with np.errstate(invalid="ignore"):  # absent and faulty boxes: their NaN is not read
        distance = BoxRegion(centre, half).distance(point)[0]
    h = np.where(present, distance - d_safe, np.inf)
    top = np.max(np.where(live, np.abs(centre).max(axis=2), 0.0), axis=1, initial=0.0)
    clear = np.all(h >= 0.0, axis=1) | np.all(h >= -FEASIBILITY_TOLERANCE * (1.0 + d_safe + top)[:, None], axis=1)
    u = np.where(feasible & ~clear, fallback, u)
    feasible = feasible & clear & ~fault
    u = np.where(fault, fallback, u)
    h[fault] = np.nan
    return u, feasible, h


def check_footprint(footprint, name: str) -> None:
    """``footprint`` is None or ``(half length, half width)``, finite and ``>= 0`` m (:class:`PathFilter`)."""
    if footprint is not None and (len(footprint) != 2 or not all(math.isfinite(v) and v >= 0 for v in footprint)):
        raise ConfigError(f"{name} must be (half length, half width) >= 0 in m; got {footprint!r}")


@dataclass(frozen=True, kw_only=True)
class PathFilter:
    """Keeps the vehicle's path with its input held ``d_safe`` away from each region at the time it holds its agent.

    Box ``k`` of the region holds an agent at ``t + tau_k`` (its ``lead_time``). With the scalar
    input ``u`` held, the vehicle's planar velocity ``v(x, u) = v0 + v1 u`` puts it at
    ``p(x) + tau v(x, u) = q + u w`` at ``t + tau``, and the filter solves

        ``min_u |u - u_ref|   s.t.   dist(p(x) + tau_k v(x, u), B_k) >= d_safe  for every k,   u_min <= u <= u_max``

    Every box excludes one open interval of ``u`` (:func:`excluded_interval`); the minimiser is
    exact (:func:`closest_allowed`). Waiting short of a crossing and passing it before an agent
    arrives are both admissible; stopping where an agent will walk into the vehicle is not,
    which a barrier on the present state allows (the stopped-vehicle collisions of the one-step
    SPARC). With ``footprint = (a, b)`` the vehicle is the rectangle ``2a`` long (along its
    direction of motion) and ``2b`` wide around ``p(x)``, not a point: every box is grown by the
    rectangle's axis-aligned extent at the present heading (exact for a vehicle moving along an
    axis, as the road vehicle or a straight route along one; on other headings the rectangle's
    bounding box, conservative while the heading holds, not where a route turns within the
    look-ahead), and ``d_safe`` is kept from the body.
    Where no admissible input keeps ``d_safe``, the input keeping the largest margin
    ``d < d_safe`` (bisection, to ``d_safe / 2**bisections``) is applied and the step is flagged
    infeasible; where even ``d = 0`` admits none, or an input is not finite, the system's
    fallback control. Compiled (numba), one episode at a time.

    The path is exact for vehicles whose planar velocity is constant under a held input (the
    road vehicle) and for a vehicle along a polyline route (a system with a ``route``,
    :class:`sparc.routes.Route`, whose state is the arc length ``s``, as
    :class:`sparc.routes.RouteVehicle1D`): box ``k`` is then met at ``route(s + u tau_k)``, and
    each route segment the reach ``[s + u_min tau_k, s + u_max tau_k]`` meets excludes one open
    interval of ``u`` (:func:`route_intervals`). For others it extrapolates the present velocity
    along a straight line. The
    input must set that velocity (a speed): a system whose input does not enter the position's
    derivative, ``position_jacobian(x) @ g(x) = 0`` (an acceleration, as a double integrator's,
    whose path under a held input is a parabola), is refused at construction
    (:class:`sparc.errors.ConfigError`); :class:`SafetyFilter` with ``relative_degree=2`` filters
    such an input.
    """

    system: ControlAffineSystem
    d_safe: float
    bisections: int = 8
    footprint: tuple[float, float] | None = None

    def __post_init__(self):
        check_positive(self.d_safe, "d_safe", allow_zero=True)
        _check_filtered_system(self.system)
        if self.system.input_dim != 1:
            raise ConfigError(f"PathFilter needs a scalar input; {type(self.system).__name__} has "
                              f"input_dim={self.system.input_dim}")
        _check_speed_input(self.system)
        check_positive_int(self.bisections, "bisections", minimum=0)
        check_footprint(self.footprint, "footprint")

    def _grown(self, half: np.ndarray, v1: np.ndarray) -> np.ndarray:
        """``half: (batch, K, 2)`` grown by the footprint's axis-aligned extent at the heading of
        ``v1: (batch, 2)`` (the direction the input moves the vehicle): ``(|c| a + |s| b, |s| a + |c| b)``."""
        if self.footprint is None:
            return half
        a, b = self.footprint
        norm = np.hypot(v1[:, 0], v1[:, 1])
        c = np.abs(np.divide(v1[:, 0], norm, out=np.ones(len(v1)), where=norm > 0))
        s = np.abs(np.divide(v1[:, 1], norm, out=np.zeros(len(v1)), where=norm > 0))
        return half + np.stack([c * a + s * b, s * a + c * b], axis=1)[:, None, :]

    def __call__(self, x: np.ndarray, u_ref: np.ndarray, region: BoxRegion, lead_time, present=None) -> FilterResult:
        """Filter ``u_ref: (batch, 1)`` at ``x: (batch, n)`` against ``region`` (K boxes) holding
        their agents ``lead_time: (K,)`` seconds ahead; ``present: (batch, K)`` (default all) the
        boxes whose agents are there (the others are not constraints). ``h: (batch, K)``: the
        path's clearance minus ``d_safe`` (NaN where an input is not finite, inf for an absent box)."""
        x, u_ref = _filter_inputs(self.system, x, u_ref, region)
        present = _presence(present, region)
        lead_time = np.asarray(lead_time, dtype=float)
        centre = region.centre
        if lead_time.shape != (centre.shape[1],) or not np.all(lead_time > 0):
            raise ConfigError(f"lead_time must be {centre.shape[1]} positive times (one per box); got {lead_time!r}")
        lower, upper = float(self.system.u_min[0]), float(self.system.u_max[0])
        half = np.broadcast_to(region.half_width, centre.shape)
        fault = ~(np.isfinite(x).all(axis=1) & np.isfinite(u_ref[:, 0]))  # the kernel adds non-finite centres
        # an infinite half-width is a region (the whole line or plane), not a fault; a NaN one is
        nan_half = np.isnan(region.half_width)
        if nan_half.any():
            fault |= (np.broadcast_to(nan_half, centre.shape).any(axis=2) & present).any(axis=1)
        sound = np.where(fault[:, None], 0.0, x)
        fallback = _fallback(self.system, x)[:, 0]
        ur = np.where(fault, 0.0, u_ref[:, 0])
        route = getattr(self.system, "route", None)
        if isinstance(route, Route):
            half = self._grown(half, route.tangent(sound[:, 0]))
            u, feasible, h = _route_filter(route, sound[:, 0], lead_time, centre, half, present, float(self.d_safe), ur,
                                           lower, upper, fallback, self.bisections, fault)
            return FilterResult(u=u[:, None], h=h, active=~feasible | _changed(u, ur, lower, upper),
                                feasible=feasible, fault=fault)
        position = np.asarray(self.system.position(sound), dtype=float)
        v0, v_one = (np.asarray(self.system.velocity(sound, np.full((len(x), 1), u)), dtype=float) for u in (0.0, 1.0))
        if not position.shape == v0.shape == v_one.shape == (len(x), 2):
            raise ShapeError(f"{type(self.system).__name__}.position(x) and velocity(x, u) must give (batch, 2) = "
                             f"({len(x)}, 2); got {position.shape}, and {v0.shape} and {v_one.shape} at u = 0 and 1")
        v1 = v_one - v0
        half = self._grown(half, v1)
        u, h, feasible = np.empty(len(x)), np.empty(centre.shape[:2]), np.empty(len(x), bool)
        _path_filter(position, v0, v1, lead_time, centre, half, present, float(self.d_safe), ur, lower, upper,
                     fallback, self.bisections, fault, u, feasible, h)
        return FilterResult(u=u[:, None], h=h, active=~feasible | _changed(u, ur, lower, upper), feasible=feasible,
                            fault=fault)
