"""Split conformal prediction over joint trajectories: the radii of the regions (:mod:`sparc.regions`).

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

import copy
import math
import warnings
from typing import NamedTuple

import numpy as np

from sparc._validation import as_array, check_alpha, check_choice, check_positive, check_positive_int
from sparc.errors import ConfigError, ConfigTypeError, IncorrectOrderError, ShapeError
from sparc.regions import BoxRegion, horizon_boxes

__all__ = [
    "AgentCalibrator",
    "aci_misses_stream",
    "AgentResiduals",
    "RANK_TOLERANCE",
    "SCORES",
    "SPREAD_QUANTILE",
    "ConformalCalibrator",
    "HorizonCalibrator",
    "calibrator_from_dict",
    "check_residuals",
    "conformal_quantile",
    "conformal_rank",
    "coverage_floor",
    "draw_windows",
    "weighted_conformal_quantile",
    "window_scores",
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
    (:class:`HorizonCalibrator` ``weighting="length"``). Equal weights and ``test_weight = 1`` give
    :func:`conformal_quantile`.

    >>> float(weighted_conformal_quantile(np.arange(1.0, 10.0), np.ones(9), 0.1, 1.0))
    9.0
    >>> float(weighted_conformal_quantile([1.0, 2.0, 3.0], [1.0, 1.0, 8.0], 0.5, 1.0))
    3.0
    """
    scores = as_array(scores, "scores", ndim=1)
    weights = as_array(weights, "weights", shape=(len(scores),))
    alpha = check_alpha(alpha)
    if np.any(weights < 0) or not test_weight >= 0:
        raise ConfigError(f"weights must be >= 0; got min {float(weights.min())!r} and test_weight {test_weight!r}")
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


def window_scores(residuals: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """The normalised ``k``-step score of each window and agent, ``max_{j,c} |e_{j,c}| / s_{j,c}``:
    residuals ``(..., k, 2)`` and scales ``(k, 2)`` -> ``(...)``, e.g. ``(K, W, N)``."""
    return (np.abs(residuals) / scales).max(axis=(-2, -1))


def draw_windows(windows: np.ndarray, agents: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """One window ``t_i < windows_i`` and one agent ``n_i < agents`` per episode ``i``, drawn
    uniformly from ``seed`` (the ``"horizon_agent"`` score's draws): ``(step, agent)``, each ``(K,)``."""
    rng = np.random.default_rng(seed)
    return rng.integers(windows), rng.integers(agents, size=len(windows))


class ConformalCalibrator:
    """Split conformal calibration of a box around the predicted agent velocity.

    Use in stages: ``fit(train_residuals)`` (fixes the scales ``s_j``),
    ``conformalize(cal_residuals, lengths=None)`` (computes the calibration scores), then
    ``radius(alpha)`` or ``predict_region(...)``. Radii are half-widths in m/s, shape ``(2,)``.
    ``event``: the coverage event the calibration bounds (:class:`sparc.metrics.ControllerMetrics`),
    ``"episode"``: every step of an episode. :class:`HorizonCalibrator` takes the same calls
    (``multi_step``: its residuals have a horizon axis); :func:`calibrator_from_dict` restores
    either.

    >>> rng = np.random.default_rng(0)
    >>> cal = ConformalCalibrator("joint").fit(rng.normal(size=(50, 10, 1, 2)))
    >>> cal = cal.conformalize(rng.normal(size=(99, 10, 1, 2)))
    >>> cal.radius(0.1).shape
    (2,)
    """

    SCORES = SCORES
    event = "episode"
    #: Residuals ``(K, T, N, k, 2)`` with a horizon axis (else ``(K, T, N, 2)``).
    multi_step = False

    def __init__(self, score: str = "paper"):
        self.score = check_choice(score, "score", self.SCORES)
        self.scales: np.ndarray | None = None
        self.scores: np.ndarray | None = None

    def _residuals(self, residuals, name: str) -> np.ndarray:
        return check_residuals(residuals, name)

    def fit(self, train_residuals) -> ConformalCalibrator:
        """Fix the scales ``s`` (root mean square of the training residuals per coordinate, and
        per horizon for multi-step residuals)."""
        return self.fit_scales(np.sqrt(np.mean(self._residuals(train_residuals, "train_residuals") ** 2,
                                               axis=(0, 1, 2))))

    def fit_scales(self, rms) -> ConformalCalibrator:
        """Fix the scales to ``rms``, the training residuals' root mean square that :meth:`fit`
        computes, made elsewhere (:func:`sparc.data.residual_rms`, without holding them all):
        ``(2,)``, or ``(k, 2)`` for multi-step residuals."""
        scales = as_array(rms, "rms", shape=(None, 2) if self.multi_step else (2,))
        if not np.all(scales > 0):
            raise ConfigError(f"training residuals must not vanish in any coordinate (or horizon); got RMS {scales}")
        self.scales = scales
        return self

    def _lengths(self, residuals: np.ndarray, lengths) -> np.ndarray:
        """``lengths: (K,)``, the steps before each episode finished (every step if None)."""
        k, steps = residuals.shape[:2]
        if lengths is None:
            return np.full(k, steps)
        lengths = as_array(lengths, "lengths", shape=(k,))
        if np.any(lengths < 1) or np.any(lengths != np.round(lengths)):
            raise ConfigError(f"lengths must be whole numbers of steps >= 1; got min {float(lengths.min())!r}")
        return lengths

    def score_trajectories(self, residuals, lengths=None) -> np.ndarray:
        """Scores of whole trajectories: ``(K, T, N, 2) -> (K, 2)`` (paper) or ``(K,)`` (joint).
        ``lengths: (K,)`` are checked only: a step after its episode finished has residual 0."""
        if self.scales is None:
            raise IncorrectOrderError("Incorrect method order: call fit before conformalize.")
        residuals = np.abs(self._residuals(residuals, "residuals"))
        self._lengths(residuals, lengths)
        if self.score == "paper":
            return residuals.max(axis=(1, 2))
        return (residuals / self.scales).max(axis=(1, 2, 3))

    def conformalize(self, cal_residuals, lengths=None) -> ConformalCalibrator:
        """Compute and keep the calibration scores of held-out trajectories."""
        self.scores = self.score_trajectories(cal_residuals, lengths)
        return self

    def reconformalized(self, residuals, lengths=None, *, seed: int | None = None,
                        weighting: str | None = None) -> ConformalCalibrator:
        """A copy, scales kept, conformalized on other residuals (e.g. closed-loop rollouts);
        ``seed`` and ``weighting`` are the draws' of a multi-step score."""
        return copy.copy(self).conformalize(residuals, lengths)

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

    Residuals of mean velocities over ``j = 1..k`` steps, ``(K, T, N, k, 2)`` (``T`` windows),
    normalised by scales ``s_{j,c}`` (RMS on the training split); radii ``q s_j``, ``(k, 2)``
    m/s, make the boxes ``Y_t + j dt (v_hat_j +- q s_j)`` (:func:`sparc.regions.horizon_boxes`).

    * ``"horizon"``: ``R = sup_{t,n,j,c} |e_{t,n,j,c}| / s_{j,c}``; every agent in its ``k`` boxes
      from every window of the episode with probability ``>= 1 - alpha`` (``"horizon_episode"``).
    * ``"horizon_agent"``: per episode ``i`` the score of one window ``t_i < min(L_i, T)`` and one
      agent drawn uniformly (``seed``, required: the guarantee is marginal over the draws, so
      derive it from the run's seed); a pair drawn the same way in a new episode is in its ``k``
      boxes with probability ``>= 1 - alpha`` (``"horizon_agent"``).
    * ``weighting="length"`` (``"horizon_agent"`` only): conformal risk control over every live
      (window, agent) pair; the expected fraction of pairs covered is ``>= 1 - alpha``
      (``"horizon_pooled"``); ``episodes`` the calibration episodes, ``max_weight`` the most
      pairs one episode can hold.

    ``lengths: (K,)``, the steps before each episode finished, limit the windows counted. The
    derivations, and what each event does not promise: docs/guarantees.md ("The multi-step
    scores"). Errors: :class:`sparc.errors.ConfigTypeError` without ``seed`` for
    ``"horizon_agent"``, :class:`sparc.errors.ConfigError` for a weighting the score does not
    take, :class:`sparc.errors.ShapeError` for residuals of another shape.
    """

    SCORES = ("horizon", "horizon_agent")
    WEIGHTINGS = ("episode", "length")
    multi_step = True

    @property
    def event(self) -> str:
        """The coverage event bounded: ``"horizon_episode"`` (``"horizon"``), ``"horizon_agent"`` or,
        length-weighted, ``"horizon_pooled"``."""
        if self.score == "horizon":
            return "horizon_episode"
        return "horizon_pooled" if self.weighting == "length" else "horizon_agent"

    def __init__(self, score: str = "horizon", *, seed: int | None = None, weighting: str = "episode"):
        super().__init__(score)
        self.weighting = check_choice(weighting, "weighting", self.WEIGHTINGS)
        if self.weighting == "length" and self.score != "horizon_agent":
            raise ConfigError(f"weighting='length' applies to the 'horizon_agent' score (one draw per episode); "
                              f"got score {self.score!r}")
        self.max_weight: float | None = None  # weighting='length': the most pairs one episode can have
        self.episodes: int | None = None  # weighting='length': calibration episodes behind the pooled scores
        if seed is None and self.score == "horizon_agent":
            raise ConfigTypeError("HorizonCalibrator('horizon_agent') needs seed= for its (step, agent) draws, "
                                  "derived from the run's seed (its guarantee is marginal over those draws); got None")
        self.seed = None if seed is None else check_positive_int(seed, "seed", minimum=0)

    def _residuals(self, residuals, name: str) -> np.ndarray:
        residuals = as_array(residuals, name, ndim=5)
        if residuals.shape[-1] != 2 or 0 in residuals.shape:
            raise ShapeError(f"{name} must have shape (trajectories, steps, N, k, 2), none empty; got "
                             f"{residuals.shape}")
        return residuals

    def score_trajectories(self, residuals, lengths=None) -> np.ndarray:
        """Scores ``(K,)`` (every live pair of every episode for ``weighting="length"``);
        ``lengths: (K,)`` are the steps before each episode finished (every step counts if None)."""
        if self.scales is None:
            raise IncorrectOrderError("Incorrect method order: call fit before conformalize.")
        residuals = self._residuals(residuals, "residuals")
        lengths = self._lengths(residuals, lengths)
        if self.score == "horizon":  # every window counts: one after its episode finished has residual 0
            return (np.abs(residuals) / self.scales).max(axis=(1, 2, 3, 4))
        k, steps, agents = residuals.shape[:3]
        windows = np.minimum(lengths, steps).astype(int)
        if self.weighting == "length":  # every live (window, agent) pair
            live = np.arange(steps)[None, :] < windows[:, None]
            return window_scores(residuals, self.scales)[live].ravel()
        step, agent = draw_windows(windows, agents, self.seed)
        return window_scores(residuals[np.arange(k), step, agent], self.scales)  # the drawn pairs only

    def conformalize(self, cal_residuals, lengths=None) -> HorizonCalibrator:
        """Compute and keep the calibration scores (``lengths`` as in :meth:`score_trajectories`;
        needed for ``weighting="length"``, which also keeps ``episodes`` and ``max_weight``)."""
        if self.weighting == "length" and lengths is None:
            raise ConfigError("weighting='length' needs the episodes' lengths (conformalize(residuals, lengths)); "
                              "got None")
        self.scores = self.score_trajectories(cal_residuals, lengths)
        if self.weighting == "length":
            shape = np.shape(cal_residuals)
            self.max_weight, self.episodes = float(shape[1] * shape[2]), int(shape[0])
        return self

    def reconformalized(self, residuals, lengths=None, *, seed: int | None = None,
                        weighting: str | None = None) -> HorizonCalibrator:
        """A copy, scales kept, conformalized on other residuals: ``"horizon_agent"`` with fresh
        draws from ``seed`` and the ``weighting`` given (its own ``"length"`` kept), ``"horizon"``
        as it is."""
        agent = self.score == "horizon_agent"
        weighting = "length" if self.weighting == "length" else (weighting or "episode") if agent else "episode"
        new = HorizonCalibrator(self.score, seed=seed if agent else None, weighting=weighting)
        new.scales = self.scales
        return new.conformalize(residuals, lengths)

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


class AgentResiduals(NamedTuple):
    """Per-agent ``k``-step errors of agents that come and go: ``errors: (K, W, N, k, 2)`` (m/s;
    NaN where the slot is empty at the window's step or its agent was no longer seen ``j`` steps
    on) and ``age: (K, W, N)``, the states the slot's agent had been seen for at the window's step
    (0: empty); :func:`sparc.data.agent_residuals`."""

    errors: np.ndarray
    age: np.ndarray


class AgentCalibrator:
    """Per-agent ``k``-step regions, one calibration per history length: agents that come and go.

    An agent seen for ``a`` states is forecast by the model for that history length
    (:class:`sparc.prediction.PerAgentPredictor`); class ``c = min(a, C)``, ``C`` = ``classes``.
    Each class has its own scales ``s_c: (k, 2)`` (RMS on the training split, :meth:`fit`); a
    (window, agent) pair whose agent was seen at the next step is scored ``max_{j,c'} |e_{j,c'}| /
    s_{c,j,c'}`` over the horizons ``j`` at which its agent was still seen. Radii ``q_c s_c``:
    ``(C, k, 2)`` m/s.

    * ``"agent"`` (event ``"agent"``): per calibration episode and class, the score of one pair of
      the class drawn uniformly (``seed``), and ``q_c`` each class's quantile. In a new episode
      exchangeable with the calibration ones, a pair of class ``c`` drawn the same way lies in its
      ``k`` boxes (as far as its agent is seen) with probability ``>= 1 - alpha``, for each class:
      split conformal on one score per episode, episodes independent. An episode without a pair of
      the class has no score for it (``scores[i, c]`` NaN): the bound is conditional on the class
      occurring.
    * ``"agent_episode"`` (event ``"horizon_episode"``): per episode the largest score of all its
      pairs (0 for an episode without one), one quantile ``q`` for every class: every agent present,
      from every window of the episode, lies in its boxes with probability ``>= 1 - alpha`` (the
      paper's trajectory-level guarantee for a changing set).

    Residuals: :class:`AgentResiduals`.
    """

    SCORES = ("agent", "agent_episode")
    multi_step = True
    #: the fewest training errors of a class whose own RMS sets its scale (:meth:`fit`)
    MIN_ERRORS = 30

    def __init__(self, classes: int, *, score: str = "agent", seed: int | None = None):
        self.classes = check_positive_int(classes, "classes")
        self.score = check_choice(score, "score", self.SCORES)
        if seed is None and score == "agent":
            raise ConfigTypeError("AgentCalibrator('agent') needs seed= for its draws of one pair per episode and "
                                  "class, derived from the run's seed; got None")
        self.seed = None if seed is None else check_positive_int(seed, "seed", minimum=0)
        self.scales: np.ndarray | None = None  # (C, k, 2)
        self.scores: np.ndarray | None = None  # (K, C), NaN where an episode has no pair of the class; (K,)

    @property
    def event(self) -> str:
        """``"agent"``, or ``"horizon_episode"`` for ``"agent_episode"``."""
        return "agent" if self.score == "agent" else "horizon_episode"

    def _check(self, residuals, name: str) -> AgentResiduals:
        if not isinstance(residuals, AgentResiduals):
            raise ConfigTypeError(f"{name} must be sparc.conformal.AgentResiduals (errors, age) of a per-agent "
                                  f"predictor (sparc.data.agent_residuals); got {type(residuals).__name__}")
        errors, age = np.asarray(residuals.errors, dtype=float), np.asarray(residuals.age)
        if errors.ndim != 5 or errors.shape[-1] != 2 or age.shape != errors.shape[:3]:
            raise ShapeError(f"{name} must hold errors (K, W, N, k, 2) and age (K, W, N); got {errors.shape} and "
                             f"{age.shape}")
        return AgentResiduals(errors, age)

    def _class(self, age: np.ndarray) -> np.ndarray:
        """Class index ``min(a, C) - 1`` of each pair, -1 for an empty slot."""
        return np.where(age > 0, np.minimum(age, self.classes) - 1, -1)

    def fit(self, train_residuals: AgentResiduals) -> AgentCalibrator:
        """Fix the scales ``s_c``: the RMS of the class's finite training errors at each horizon and
        coordinate; where the class has fewer than :attr:`MIN_ERRORS` of them or they vanish (a
        coordinate nobody moved in, e.g. cars keeping their lane), the RMS over every class
        (scales are free, fixed before calibration: any choice keeps the guarantee)."""
        errors, age = self._check(train_residuals, "train_residuals")
        cls = self._class(age)
        with np.errstate(invalid="ignore", divide="ignore"):
            def rms(e):
                return np.sqrt(np.nansum(e ** 2, axis=0) / np.isfinite(e).sum(axis=0)), np.isfinite(e).sum(axis=0)
            pooled, total = rms(errors[cls >= 0])
            scales = np.empty((self.classes,) + errors.shape[3:])
            for c in range(self.classes):
                own, count = rms(errors[cls == c])  # (k, 2)
                scales[c] = np.where((count >= self.MIN_ERRORS) & (own > 0), own, pooled)
        if not np.all(scales > 0):
            raise ConfigError(f"training residuals must not vanish at any horizon or coordinate; got RMS over every "
                              f"history length {pooled.tolist()} from {int(total.min())} errors")
        self.scales = scales
        return self

    def pair_scores(self, residuals: AgentResiduals) -> tuple[np.ndarray, np.ndarray]:
        """``(scores, classes)``, each ``(K, W, N)``: the normalised score of every pair over its
        horizons still seen (NaN where none is) and its class (-1: empty slot)."""
        if self.scales is None:
            raise IncorrectOrderError("Incorrect method order: call fit before conformalize.")
        errors, age = self._check(residuals, "residuals")
        if errors.shape[3:] != self.scales.shape[1:]:
            raise ShapeError(f"residuals must have k = {self.scales.shape[1]} horizons; got errors {errors.shape}")
        cls = self._class(age)
        scaled = np.abs(errors) / self.scales[np.maximum(cls, 0)]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN pair: no horizon seen
            scores = np.nanmax(scaled.reshape(scaled.shape[:3] + (-1,)), axis=3)
        return np.where(cls >= 0, scores, np.nan), cls

    def conformalize(self, cal_residuals: AgentResiduals, lengths=None) -> AgentCalibrator:
        """One drawn pair per episode and class, or each episode's largest score (class docstring);
        ``lengths`` are not needed (steps after an episode finished hold NaN errors)."""
        scores, cls = self.pair_scores(cal_residuals)
        k = scores.shape[0]
        if self.score == "agent_episode":
            flat = scores.reshape(k, -1)
            self.scores = np.max(np.where(np.isnan(flat), 0.0, flat), axis=1, initial=0.0)
            return self
        flat, cls = scores.reshape(k, -1), cls.reshape(k, -1)
        u = np.random.default_rng(self.seed).random((k, self.classes))
        self.scores = np.full((k, self.classes), np.nan)
        for c in range(self.classes):
            eligible = (cls == c) & np.isfinite(flat)
            count = eligible.sum(axis=1)
            pick = np.minimum((u[:, c] * count).astype(np.int64), np.maximum(count - 1, 0))  # the pick-th eligible
            index = np.argmax(np.cumsum(eligible, axis=1) > pick[:, None], axis=1)
            self.scores[:, c] = np.where(count > 0, flat[np.arange(k), index], np.nan)
        return self

    def reconformalized(self, residuals, lengths=None, *, seed: int | None = None,
                        weighting: str | None = None) -> AgentCalibrator:
        """A copy, scales kept, conformalized on other residuals with draws from ``seed``."""
        if weighting not in (None, "episode"):
            raise ConfigError(f"the {self.score} score takes one score per episode (and class); got "
                              f"weighting={weighting!r}")
        new = AgentCalibrator(self.classes, score=self.score, seed=self.seed if seed is None else seed)
        new.scales = self.scales
        return new.conformalize(residuals)

    def _conformalized(self) -> np.ndarray:
        if self.scores is None:
            raise IncorrectOrderError("Incorrect method order: call conformalize before using the calibration.")
        return self.scores

    @property
    def n(self) -> int:
        """Calibration episodes (those with a pair of a class may be fewer: :attr:`counts`)."""
        return int(self._conformalized().shape[0])

    @property
    def counts(self) -> np.ndarray:
        """Scores of each class, ``(C,)``."""
        return np.isfinite(self._conformalized()).sum(axis=0)

    def radius(self, alpha: float, *, on_infinite: str = "inf") -> np.ndarray:
        """Half-widths ``(C, k, 2)`` in m/s: ``q_c s_c`` per class, ``q_c`` the conformal quantile
        of the class's scores (``inf`` where they are too few for ``alpha``)."""
        scores = self._conformalized()
        if self.score == "agent_episode":
            return conformal_quantile(scores, alpha, on_infinite=on_infinite) * self.scales
        q = np.array([conformal_quantile(column[np.isfinite(column)], alpha, on_infinite=on_infinite)
                      if np.isfinite(column).any() else np.inf for column in scores.T])
        return q[:, None, None] * self.scales

    def to_dict(self) -> dict:
        self._conformalized()
        return {"score": self.score, "classes": self.classes, "seed": self.seed, "scales": self.scales.tolist(),
                "scores": np.where(np.isfinite(self.scores), self.scores, -1.0).tolist()}

    @classmethod
    def from_dict(cls, state: dict) -> AgentCalibrator:
        cal = cls(state["classes"], score=state["score"], seed=state["seed"])
        cal.scales = as_array(state["scales"], "scales", ndim=3)
        scores = as_array(state["scores"], "scores", ndim=1 if cal.score == "agent_episode" else 2)
        cal.scores = np.where(scores >= 0, scores, np.nan)  # -1: an episode without a pair of the class
        return cal


def calibrator_from_dict(state: dict) -> ConformalCalibrator:
    """A stored calibrator (:meth:`ConformalCalibrator.to_dict`) of the class whose scores hold its
    score."""
    if state.get("score") in AgentCalibrator.SCORES:
        return AgentCalibrator.from_dict(state)
    for cls in (ConformalCalibrator, HorizonCalibrator):
        if state.get("score") in cls.SCORES:
            return cls.from_dict(state)
    known = ConformalCalibrator.SCORES + HorizonCalibrator.SCORES + AgentCalibrator.SCORES
    raise ConfigError(f"unknown calibrator score {state.get('score')!r}; choose one of {', '.join(map(repr, known))}")


def aci_misses_stream(scores: np.ndarray, times: np.ndarray, streams: np.ndarray, cal_scores: np.ndarray,
                      alpha: float, gamma: float, delay: int) -> np.ndarray:
    """Adaptive conformal inference with one state per *stream* (a clip: all its tracks, in time order).

    ``scores: (S,)`` test scores made at integer grid times ``times: (S,)`` in streams ``streams: (S,)``.
    Within a stream, every prediction at time ``t`` uses the level
    ``alpha_t = alpha + gamma sum_{u <= t} (alpha - mean_{s: t_s + delay = u} err_s)``, one update per
    time ``u`` at which outcomes become known (the positions ``delay`` steps after ``t_s``; the
    mean keeps the step size of several pedestrians at once that of one track), the
    quantile of ``cal_scores`` at rank ``ceil((n + 1)(1 - alpha_t))`` (whole plane above ``n``, empty
    below 1) and ``err = score > q``. Returns the miss indicators ``(S,)``. Unlike :func:`sparc.studies.real.aci_misses`
    a new track starts from the state its clip has reached, not from ``alpha``.
    """
    scores, times = np.asarray(scores, dtype=float), np.asarray(times)
    sorted_cal = np.sort(np.asarray(cal_scores, dtype=float))
    n = len(sorted_cal)
    err = np.zeros(len(scores), dtype=bool)
    _, stream_id = np.unique(np.asarray(streams), return_inverse=True)
    for sid in range(int(stream_id.max()) + 1 if len(scores) else 0):
        rows = np.flatnonzero(stream_id == sid)
        rows = rows[np.argsort(times[rows], kind="stable")]
        t = times[rows]
        known = t + delay  # when each outcome is known
        by_known = np.argsort(known, kind="stable")
        credit, pointer = 0.0, 0
        for a, b in zip(*_runs(t)):
            first = pointer
            while pointer < len(rows) and known[by_known[pointer]] <= t[a]:
                pointer += 1
            if pointer > first:  # one update per time, by the mean error of the outcomes now known
                credit += alpha - float(np.mean(err[rows[by_known[first:pointer]]]))
            rank = math.ceil((n + 1) * (1 - (alpha + gamma * credit)) - 1e-12)
            q = math.inf if rank > n else (-math.inf if rank < 1 else sorted_cal[rank - 1])
            err[rows[a:b]] = scores[rows[a:b]] > q
    return err


def _runs(sorted_values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Starts and ends of the runs of equal values in a sorted array."""
    starts = np.flatnonzero(np.r_[True, sorted_values[1:] != sorted_values[:-1]])
    return starts, np.r_[starts[1:], len(sorted_values)]


# ---------------------------------------------------------------------------------------------- folds
