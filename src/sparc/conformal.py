"""Split conformal prediction over joint trajectories, and the regions it yields.

Residuals are prediction errors of the agent's velocity, ``e = dY/dt - dY_hat/dt`` (m/s),
shaped ``(trajectories, steps, N, 2)``. A *score* maps each calibration trajectory to one
number (or one per coordinate); the finite-sample quantile of the scores bounds the score of
a new exchangeable trajectory with probability ``>= 1 - alpha``.

Scores (DESIGN 3.3, 3.4):

* ``"paper"`` (Definition 1, per coordinate): ``R_j = sup_{t, n} |e_{t,n,j}|``. Each coordinate
  covers the whole trajectory with ``>= 1 - alpha``; the box, by the union bound, only with
  ``>= 1 - 2 alpha``.
* ``"joint"`` (normalised max): ``R = sup_{t, n} max_j |e_{t,n,j}| / s_j`` with scales ``s_j``
  fixed on the training split; the box ``q * s`` covers the whole trajectory, both
  coordinates at once, with ``>= 1 - alpha``.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from sparc._compiled import kernel
from sparc._numerics import clip
from sparc._validation import as_array, check_alpha, check_choice, check_positive, check_positive_int
from sparc.errors import ConfigError, ConfigTypeError, IncorrectOrderError, ShapeError

__all__ = [
    "RANK_TOLERANCE",
    "SCORES",
    "SPREAD_QUANTILE",
    "BoxRegion",
    "ConformalCalibrator",
    "HorizonCalibrator",
    "box_distance",
    "check_residuals",
    "conformal_quantile",
    "conformal_rank",
    "coverage_floor",
    "horizon_boxes",
    "weighted_conformal_quantile",
]

SCORES = ("paper", "joint")


#: ``(n + 1)(1 - alpha)`` within this of an integer is that integer: binary rounding of a decimal
#: ``alpha`` moves the product by about ``n * 1e-16``, while a decimal ``alpha`` of at most 6 digits
#: puts it at least ``1e-6`` away from any integer it is not (so those ranks are exact)
RANK_TOLERANCE = 1e-9

#: quantile of a calibration's coverage distribution taken as the lowest it plausibly gives
SPREAD_QUANTILE = 0.005


def conformal_rank(n: int, alpha):
    """Rank ``k = ceil((n + 1) (1 - alpha))`` of the split-conformal quantile.

    ``alpha`` is read as the decimal it prints as (``0.15`` is exactly 15/100), so that
    ``conformal_rank(19, 0.15) == 17`` rather than the 18 that binary floating point gives
    (:data:`RANK_TOLERANCE`). An array of levels (adaptive inference's ``alpha_t``, any real
    values) gives an array of ranks, ``<= 0`` or ``> n`` where the level is out of reach.

    >>> conformal_rank(9, 0.1)
    9
    >>> conformal_rank(19, 0.15)
    17
    >>> conformal_rank(9, np.array([0.2, 0.05, 1.2])).tolist()
    [8, 10, -2]
    """
    check_positive_int(n, "n", minimum=0)
    if np.ndim(alpha) == 0:
        alpha = check_alpha(alpha)
    k = np.ceil((int(n) + 1) * (1.0 - np.asarray(alpha, dtype=float)) - RANK_TOLERANCE).astype(np.int64)
    return int(k) if np.ndim(alpha) == 0 else k


def coverage_floor(n: int, alpha: float, q: float = SPREAD_QUANTILE) -> float:
    """The lowest coverage one calibration set of ``n`` scores plausibly gives: the ``q``-quantile
    of a split-conformal region's coverage, ``Beta(k, n + 1 - k)`` with ``k`` =
    :func:`conformal_rank` (1 where ``k > n``: the region is the whole plane)."""
    from scipy.stats import beta

    k = conformal_rank(n, alpha)
    return float(beta.ppf(q, k, n + 1 - k)) if k <= n else 1.0


def conformal_quantile(scores, alpha: float, *, on_infinite: str = "inf") -> np.ndarray:
    """The ``k``-th smallest score along axis 0, ``k = conformal_rank(n, alpha)``.

    ``scores: (n,)`` or ``(n, d)``; returns a scalar array or ``(d,)``. When ``k > n`` (too few
    scores for this ``alpha``) the quantile is ``+inf`` (``on_infinite="inf"``) or a
    ``ValueError`` (``on_infinite="raise"``).

    >>> float(conformal_quantile(np.arange(1.0, 10.0), 0.1))
    9.0
    >>> float(conformal_quantile(np.arange(1.0, 10.0), 0.05))
    inf
    """
    check_choice(on_infinite, "on_infinite", ("inf", "raise"))
    scores = as_array(scores, "scores")
    if scores.ndim not in (1, 2):
        raise ShapeError(f"scores must have shape (n,) or (n, d); got {scores.shape}")
    n = scores.shape[0]
    if n == 0:
        raise ConfigError("scores must hold at least one calibration score; got an empty array")
    k = conformal_rank(n, alpha)
    if k > n:
        if on_infinite == "raise":
            raise ConfigError(f"alpha={alpha} needs at least {math.ceil(1 / alpha) - 1} calibration "
                             f"scores for a finite region (rank k={k} > n={n})")
        return np.full(scores.shape[1:], np.inf)
    return np.partition(scores, k - 1, axis=0)[k - 1]


def weighted_conformal_quantile(scores, weights, alpha: float, test_weight: float) -> float:
    """Weighted split-conformal quantile: the smallest score ``s_(j)`` with
    ``sum_{i: s_i <= s_(j)} w_i / (sum_i w_i + w_test) >= 1 - alpha`` (``inf`` if none).

    ``scores, weights: (n,)``, ``weights >= 0``; ``test_weight``: the new point's weight, or an
    upper bound on it (conservative). With weights proportional to the likelihood ratio of the
    target distribution to the calibration one, this is weighted conformal prediction (Tibshirani
    et al. 2019); unit weights over the pooled (step, agent) pairs with ``test_weight`` the most
    pairs of one episode is conformal risk control of the pooled miss rate
    (:class:`HorizonCalibrator` ``weighting="length"``). Equal weights and ``test_weight = 1`` give :func:`conformal_quantile`.

    >>> float(weighted_conformal_quantile(np.arange(1.0, 10.0), np.ones(9), 0.1, 1.0))
    9.0
    >>> float(weighted_conformal_quantile([1.0, 2.0, 3.0], [1.0, 1.0, 8.0], 0.5, 1.0))
    3.0
    """
    scores = as_array(scores, "scores", ndim=1)
    weights = as_array(weights, "weights", shape=(len(scores),))
    alpha = check_alpha(alpha)
    if np.any(weights < 0) or not test_weight >= 0:
        raise ConfigError(f"weights must be >= 0; got min {weights.min()!r} and test_weight {test_weight!r}")
    order = np.argsort(scores, kind="stable")
    cumulative = np.cumsum(weights[order]) / (weights.sum() + float(test_weight))
    reach = np.nonzero(cumulative >= 1.0 - alpha - RANK_TOLERANCE)[0]
    return float(scores[order][reach[0]]) if len(reach) else float("inf")


def check_residuals(residuals, name: str) -> np.ndarray:
    """``residuals: (trajectories, steps, N, 2)`` as a float array, or a ShapeError naming ``name``."""
    residuals = as_array(residuals, name, ndim=4)
    if residuals.shape[-1] != 2 or residuals.shape[0] == 0 or residuals.shape[1] == 0:
        raise ShapeError(f"{name} must have shape (trajectories >= 1, steps >= 1, N, 2); got {residuals.shape}")
    return residuals


class ConformalCalibrator:
    """Split conformal calibration of a box around the predicted agent velocity.

    Use in stages: ``fit(train_residuals)`` (fixes the joint score's scales),
    ``conformalize(cal_residuals)`` (computes the calibration scores), then ``radius(alpha)``
    or ``predict_region(...)``. Radii are half-widths in m/s, shape ``(2,)``. ``event``: the
    coverage event the calibration bounds (:class:`sparc.metrics.ControllerMetrics`),
    ``"episode"``: every step of an episode.

    >>> rng = np.random.default_rng(0)
    >>> cal = ConformalCalibrator("joint").fit(rng.normal(size=(50, 10, 1, 2)))
    >>> cal = cal.conformalize(rng.normal(size=(99, 10, 1, 2)))
    >>> cal.radius(0.1).shape
    (2,)
    """

    event = "episode"

    def __init__(self, score: str = "paper"):
        self.score = check_choice(score, "score", SCORES)
        self.scales: np.ndarray | None = None
        self.scores: np.ndarray | None = None

    def fit(self, train_residuals) -> ConformalCalibrator:
        """Fix the per-coordinate scales ``s_j`` (root mean square of the training residuals)."""
        residuals = check_residuals(train_residuals, "train_residuals")
        scales = np.sqrt(np.mean(residuals ** 2, axis=(0, 1, 2)))
        if not np.all(scales > 0):
            raise ConfigError(f"training residuals must not vanish in any coordinate; got RMS {scales}")
        self.scales = scales
        return self

    def score_trajectories(self, residuals) -> np.ndarray:
        """Scores of whole trajectories: ``(K, T, N, 2) -> (K, 2)`` (paper) or ``(K,)`` (joint)."""
        if self.scales is None:
            raise IncorrectOrderError("Incorrect method order: call fit before conformalize.")
        residuals = np.abs(check_residuals(residuals, "residuals"))
        if self.score == "paper":
            return residuals.max(axis=(1, 2))
        return (residuals / self.scales).max(axis=(1, 2, 3))

    def conformalize(self, cal_residuals) -> ConformalCalibrator:
        """Compute and keep the calibration scores of held-out trajectories."""
        self.scores = self.score_trajectories(cal_residuals)
        return self

    @property
    def n(self) -> int:
        """Number of calibration trajectories."""
        if self.scores is None:
            raise IncorrectOrderError("Incorrect method order: call conformalize before using the calibration.")
        return int(self.scores.shape[0])

    def radius(self, alpha: float, *, on_infinite: str = "inf") -> np.ndarray:
        """Half-widths ``R(alpha)`` of the velocity box, ``(2,)``, in m/s."""
        if self.scores is None:
            raise IncorrectOrderError("Incorrect method order: call conformalize before radius.")
        q = conformal_quantile(self.scores, alpha, on_infinite=on_infinite)
        return q if self.score == "paper" else q * self.scales

    def predict_region(self, position, velocity, dt: float, alpha: float) -> BoxRegion:
        """Region for the next position: box ``position + dt * velocity +- dt * R(alpha)``.

        ``position, velocity: (batch, N, 2)``.
        """
        dt = check_positive(dt, "dt")
        return BoxRegion(position + dt * velocity, dt * self.radius(alpha))

    def to_dict(self) -> dict:
        """JSON-serialisable state."""
        if self.scores is None:
            raise IncorrectOrderError("Incorrect method order: call conformalize before saving.")
        return {"score": self.score, "scales": self.scales.tolist(), "scores": self.scores.tolist()}

    @classmethod
    def from_dict(cls, state: dict) -> ConformalCalibrator:
        """Inverse of :meth:`to_dict`."""
        cal = cls(state["score"])
        cal.scales = as_array(state["scales"], "scales", shape=(2,))
        cal.scores = as_array(state["scores"], "scores")
        return cal


class HorizonCalibrator(ConformalCalibrator):
    """Calibration of ``k``-step forecasts: the multi-step regions.

    Residuals of mean velocities over ``j = 1..k`` steps, ``(K, T, N, k, 2)``, normalised by
    scales ``s_{j,c}`` (RMS on the training split); the radii ``q s_j`` (``(k, 2)``, m/s) make
    the boxes ``Y_t + j dt (v_hat_j +- q s_j)``. Two scores:

    * ``"horizon"`` (whole episode, every agent): ``R = sup_{t, n, j, c} |e_{t,n,j,c}| / s_{j,c}``.
      The boxes hold every agent at every one of the next ``k`` steps, from every step of an
      episode, with probability ``>= 1 - alpha``.
    * ``"horizon_agent"`` (one step, one agent): calibration trajectory ``i`` contributes
      ``max_{j,c} |e_{t_i,n_i,j,c}| / s_{j,c}`` at one step ``t_i`` drawn uniformly from
      ``t < min(L_i, T - k + 1)`` (``L_i`` the steps before its episode finished; the windows
      of the residual array) and one agent ``n_i`` drawn uniformly (from ``seed``, required
      for this score), so the ``K`` scores are i.i.d. Guarantee, for a new episode from the
      calibration episodes' distribution: at a step drawn the same way, a uniformly drawn agent
      lies in its boxes at every one of the next ``k`` steps with probability ``>= 1 - alpha``
      (per agent and step, as a per-sample calibration of each pedestrian claims; not for all
      agents at once, not for the whole episode, and not in closed loop, where the vehicle's
      reactions shift the distribution). The probability is marginal over the calibration
      episodes, the new episode, its drawn step and agent, *and the calibration's draws*: for
      one fixed draw pattern it can be far from ``1 - alpha`` (agents of unequal noise, few
      trajectories), so a seed reused across calibrations voids it. Derive ``seed`` from the
      run's seed sequence, as the studies do (``PaperStudyConfig.seeds()["calibrate"]``).

    ``weighting="length"`` (``"horizon_agent"`` only) calibrates for the *pooled* event, the
    fraction of all (step, agent) pairs covered (event ``"horizon_pooled"``), in which long
    episodes count more: the scores are every pair of every calibration episode (``W_i N`` of
    episode ``i``, ``W_i = min(L_i, T - k + 1)`` windows) and ``q`` is the smallest with
    ``#{pairs <= q} >= (1 - alpha)(#pairs + B)``, ``B = (T - k + 1) N`` the most pairs one
    episode can have. This is conformal risk control (Angelopoulos et al. 2022) with the
    per-episode loss ``misses_i(q) - alpha W_i N`` (non-increasing in ``q``, at most
    ``(1 - alpha) B``), whose guarantee ``E[misses] <= alpha E[W N]`` says the expected pooled
    coverage is ``>= 1 - alpha``. Unlike one draw per episode weighed by its length, it uses
    every window, so its quantile varies little between calibration sets. ``episodes``: the
    number of calibration episodes. The default (``"episode"``) bounds one uniformly drawn pair
    per episode.
    """

    SCORES = ("horizon", "horizon_agent")
    WEIGHTINGS = ("episode", "length")

    @property
    def event(self) -> str:
        """The coverage event bounded: ``"horizon_episode"`` (``"horizon"``), ``"horizon_agent"`` or,
        length-weighted, ``"horizon_pooled"``."""
        if self.score == "horizon":
            return "horizon_episode"
        return "horizon_pooled" if self.weighting == "length" else "horizon_agent"

    def __init__(self, score: str = "horizon", *, seed: int | None = None, weighting: str = "episode"):
        self.score = check_choice(score, "score", self.SCORES)
        self.weighting = check_choice(weighting, "weighting", self.WEIGHTINGS)
        if self.weighting == "length" and self.score != "horizon_agent":
            raise ConfigError(f"weighting='length' applies to the 'horizon_agent' score (one draw per episode); "
                             f"got score {self.score!r}")
        self.max_weight: float | None = None  # weighting='length': the most pairs one episode can have
        self.episodes: int | None = None  # weighting='length': calibration episodes behind the pooled scores
        if seed is None and self.score == "horizon_agent":
            raise ConfigTypeError("HorizonCalibrator('horizon_agent') needs seed= for its (step, agent) draws, derived "
                            "from the run's seed (its guarantee is marginal over those draws); got None")
        self.seed = None if seed is None else check_positive_int(seed, "seed", minimum=0)
        self.scales = None
        self.scores = None

    @staticmethod
    def _check(residuals, name):
        residuals = as_array(residuals, name, ndim=5)
        if residuals.shape[-1] != 2 or 0 in residuals.shape:
            raise ShapeError(f"{name} must have shape (trajectories, steps, N, k, 2), none empty; got {residuals.shape}")
        return residuals

    def fit(self, train_residuals) -> HorizonCalibrator:
        scales = np.sqrt(np.mean(self._check(train_residuals, "train_residuals") ** 2, axis=(0, 1, 2)))
        if not np.all(scales > 0):
            raise ConfigError(f"training residuals must not vanish at any horizon and coordinate; got RMS {scales}")
        self.scales = scales
        return self

    def score_trajectories(self, residuals, lengths=None) -> np.ndarray:
        """Scores ``(K,)``; ``lengths: (K,)`` are the steps before each episode finished (for
        ``"horizon_agent"``; every step counts if None)."""
        if self.scales is None:
            raise IncorrectOrderError("Incorrect method order: call fit before conformalize.")
        residuals = self._check(residuals, "residuals")
        if self.score == "horizon":
            return (np.abs(residuals) / self.scales).max(axis=(1, 2, 3, 4))
        k, steps, agents = residuals.shape[:3]
        if lengths is None:
            lengths = np.full(k, steps)
        lengths = as_array(lengths, "lengths", shape=(k,))
        if np.any(lengths < 1) or np.any(lengths != np.round(lengths)):
            raise ConfigError(f"lengths must be whole numbers of steps >= 1; got min {lengths.min()!r}")
        windows = np.minimum(lengths, steps).astype(int)
        if self.weighting == "length":  # every live (window, agent) pair
            live = np.arange(steps)[None, :] < windows[:, None]
            self._pooled = (float(steps * agents), k)
            return (np.abs(residuals) / self.scales).max(axis=(3, 4))[live].ravel()
        rng = np.random.default_rng(self.seed)
        step = rng.integers(windows)
        agent = rng.integers(agents, size=k)
        return (np.abs(residuals[np.arange(k), step, agent]) / self.scales).max(axis=(1, 2))  # the drawn pairs only

    def conformalize(self, cal_residuals, lengths=None) -> "HorizonCalibrator":
        """Compute and keep the calibration scores (``lengths`` as in :meth:`score_trajectories`;
        needed for ``weighting="length"``)."""
        if self.weighting == "length" and lengths is None:
            raise ConfigError("weighting='length' needs the episodes' lengths (conformalize(residuals, lengths)); "
                             "got None")
        self.scores = self.score_trajectories(cal_residuals, lengths)
        if self.weighting == "length":
            self.max_weight, self.episodes = self._pooled
        return self

    def quantile(self, alpha: float, *, on_infinite: str = "inf") -> float:
        """The calibrated quantile ``q`` (score units; ``radius = q * scales``)."""
        if self.scores is None:
            raise IncorrectOrderError("Incorrect method order: call conformalize before radius.")
        if self.weighting == "length":
            q = weighted_conformal_quantile(self.scores, np.ones(len(self.scores)), alpha, self.max_weight)
            if np.isinf(q) and on_infinite == "raise":
                raise ConfigError(f"alpha={alpha} is out of reach of the weighted calibration scores")
            return q
        return float(conformal_quantile(self.scores, alpha, on_infinite=on_infinite))

    def radius(self, alpha: float, *, on_infinite: str = "inf") -> np.ndarray:
        """Half-widths ``(k, 2)`` in m/s of the mean-velocity boxes at horizons ``1..k``."""
        return self.quantile(alpha, on_infinite=on_infinite) * self.scales

    def predict_region(self, position, velocity, dt: float, alpha: float) -> BoxRegion:
        """Boxes of every agent at the next ``k`` steps (:func:`horizon_boxes` with ``R(alpha)``).

        ``position: (batch, N, 2)``; ``velocity: (batch, N, k, 2)``, the mean velocities over the
        next ``j = 1..k`` steps (:meth:`sparc.prediction.HorizonPredictor.predict_horizon`).
        Returns centres ``(batch, N, k, 2)`` and half-widths ``(k, 2)``: the ``horizon_region``
        :class:`sparc.control.SPARCController` keeps out of.
        """
        return horizon_boxes(position, velocity, dt, self.radius(alpha))

    def to_dict(self) -> dict:
        out = {**super().to_dict(), "seed": self.seed, "weighting": self.weighting}
        if self.weighting == "length":
            out.update(max_weight=self.max_weight, episodes=self.episodes)
        return out

    @classmethod
    def from_dict(cls, state: dict) -> HorizonCalibrator:
        cal = cls(state["score"], seed=state.get("seed"), weighting=state.get("weighting", "episode"))
        cal.scales = as_array(state["scales"], "scales", ndim=2)
        cal.scores = as_array(state["scores"], "scores", ndim=1)
        if cal.weighting == "length":
            cal.max_weight, cal.episodes = float(state["max_weight"]), int(state["episodes"])
        return cal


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
