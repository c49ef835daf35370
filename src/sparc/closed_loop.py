"""Closed-loop calibration: calibrate on rollouts of the deployed controller until the radius settles, then certify.

Split conformal regions hold for data exchangeable with the calibration data; a controller that
reacts to its regions changes the data (endogenous shift: Binny & Dixit 2025, "Who Moved My
Distribution?"). :func:`recalibrate` iterates the map

    ``T(R) = Quantile_{1 - alpha}(scores of rollouts under the controller with radius R)``

from the open-loop radius ``R_0`` to a fixed point ``R = T(R)``, where the calibration rollouts
are exchangeable with deployment; :func:`certify` then measures the final controller's coverage
of its own event on fresh rollouts no iteration has seen. The robust variant deploys, at every
iteration, the radius at level ``1 - alpha + eps_i``, ``eps_i`` the measured Kolmogorov distance
between the last two iterates' score distributions (the idea of transferring the guarantee
across an update by bounding its effect on the environment: Mirzaeedodangeh et al. 2025).

The update rule, the stopping tolerance and what is returned without convergence:

* **Secant** (default). The map's direction is not known in advance: larger regions make the
  vehicle more cautious, which lowers the closed-loop scores of pedestrians who keep their pace
  (``T`` decreasing) but raises them where pedestrians accept gaps more readily in front of a slow
  vehicle (``T`` increasing). The first step is damped, ``R_1 = R_0 + beta (T(R_0) - R_0)``; from
  then on each coordinate takes the secant step on ``g(R) = T(R) - R`` through the last two
  iterates (the slope of ``T`` measured from them, whatever its sign; the step at most ten times
  ``|g|``), kept inside the bracket of the fixed point once one is known: the largest radius seen
  with ``T(R) > R`` (too small) and the smallest with ``T(R) <= R`` (large enough); a step that
  leaves the bracket is replaced by its midpoint. ``"damped"`` keeps ``R_{i+1} = R_i + beta (T(R_i)
  - R_i)`` (a contraction for a decreasing ``T`` of slope ``-s``, ``s < 2 / beta - 1``, slow for an
  increasing one), ``"plain"`` is ``R_{i+1} = T(R_i)``. An infinite radius (too few scores for the
  level) is taken as is.
* **Tolerance tied to the quantile's sampling spread**: stop when
  ``|T(R_i) - R_i| <= spread_i``, the half-width of the order statistics one binomial standard
  deviation ``sqrt(n alpha (1 - alpha))`` of ranks either side of the conformal rank (relative):
  a smaller change cannot be told from a resample of the calibration set.
* **No convergence** (iteration cap, or a 2-cycle of the plain update): the result is a radius
  *checked* to satisfy ``T(R) <= R`` (regions at least as large as their own closed-loop
  quantile: conservative), whatever the direction of ``T``: the smallest iterate that met it on
  the iterations' rollouts, then verified on fresh rollouts (:func:`recalibrate`); if it fails
  there, the largest radius seen, verified the same way. If none passes, ``radius`` is None and
  ``verified`` False: no radius is returned that was not checked.
"""

from __future__ import annotations

import logging
import math
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from sparc._validation import check_alpha, check_choice, check_positive, check_positive_int
from sparc.conformal import ConformalCalibrator, HorizonCalibrator, conformal_rank
from sparc.control import Controller
from sparc.data import TrajectoryDataset, residuals
from sparc.errors import ConfigError
from sparc.metrics import Z95, class_coverage, event_coverage
from sparc.prediction import Predictor
from sparc.scenarios import Scenario
from sparc.simulation import DEFAULT_SHARD_SIZE, simulate

__all__ = [
    "UPDATES",
    "Certificate",
    "ClosedLoopConfig",
    "RecalibrationResult",
    "certify",
    "closed_loop_residuals",
    "iterate",
    "quantile_spread",
    "recalibrate",
    "relative_change",
    "score_distance",
]

log = logging.getLogger("sparc")

UPDATES = ("secant", "damped", "plain")


@dataclass(frozen=True, kw_only=True)
class ClosedLoopConfig:
    """Settings of closed-loop calibration (:func:`recalibrate`, :func:`certify`).

    ``trajectories``: calibration rollouts per iteration (the same episodes every iteration:
    common random numbers make ``T`` deterministic); ``certify_trajectories``: fresh rollouts of
    the final controller (another seed); ``tol``: relative stopping tolerance, or None for the
    quantile's sampling spread (:func:`quantile_spread`); ``update``: ``"secant"``, ``"damped"``
    or ``"plain"``, ``beta`` the damping (of the first step for ``"secant"``); ``weighting``:
    ``"length"`` calibrates the ``"horizon_agent"`` score for the pooled (step, agent) event
    (:class:`sparc.conformal.HorizonCalibrator`), ``"episode"`` for one drawn pair per episode;
    ``robust``: deploy the radius at ``1 - alpha + eps`` at every iteration (see the module
    docstring); ``seed``: of the rollouts.
    """

    trajectories: int = 1_000
    certify_trajectories: int = 2_000
    max_iterations: int = 8
    tol: float | None = None
    update: str = "secant"
    beta: float = 0.5
    weighting: str = "episode"
    robust: bool = False
    seed: int = 0

    def __post_init__(self):
        for name in ("trajectories", "certify_trajectories", "max_iterations"):
            check_positive_int(getattr(self, name), f"ClosedLoopConfig.{name}")
        check_positive_int(self.seed, "ClosedLoopConfig.seed", minimum=0)
        if self.tol is not None:
            check_positive(self.tol, "ClosedLoopConfig.tol")
        check_choice(self.update, "ClosedLoopConfig.update", UPDATES)
        check_choice(self.weighting, "ClosedLoopConfig.weighting", HorizonCalibrator.WEIGHTINGS)
        if not 0 < self.beta <= 1:
            raise ConfigError(f"ClosedLoopConfig.beta must be in (0, 1]; got {self.beta!r}")

    def seeds(self) -> dict[str, int]:
        """Independent seeds of the iterations' rollouts, the certification's, the score draws and
        the fresh rollouts that verify a radius when the iteration does not converge."""
        a, b, c, d, e = np.random.SeedSequence(self.seed).generate_state(5)
        return {"iterate": int(a), "certify": int(b), "draws": int(c), "certify_draws": int(d), "verify": int(e)}

    def to_dict(self) -> dict:
        return asdict(self)


def closed_loop_residuals(scenario: Scenario, predictor: Predictor, controller: Controller, *, trajectories: int,
                          seed: int, shard_size: int = DEFAULT_SHARD_SIZE, one_step: bool = False,
                          executor=None) -> tuple[np.ndarray, np.ndarray]:
    """Residuals ``dY/dt - predictor(window)`` on ``trajectories`` rollouts under ``controller``
    (``(K, T, N, 2)``, or ``(K, T - k + 1, N, k, 2)`` for a multi-step predictor unless
    ``one_step``: :func:`sparc.data.residuals`) and the episodes' lengths ``(K,)``. The windows are
    those the controller saw (braking included)."""
    sim = simulate(scenario, controller, episodes=trajectories, seed=seed, shard_size=shard_size,
                   record=trajectories, executor=executor)
    data = TrajectoryDataset(sim.trajectories, scenario.dt, scenario.to_dict(), scenario.agent.to_dict())
    return residuals(predictor, data, one_step=one_step), np.asarray(sim.trajectories.length)


def relative_change(new, old) -> float:
    """``max_j |new_j - old_j| / old_j``; 0 where both are equal (also both 0 or both inf), inf where only one is inf.

    >>> round(relative_change([1.1, 2.0], [1.0, 2.0]), 6)
    0.1
    >>> relative_change([np.inf, 1.0], [np.inf, 1.0])
    0.0
    """
    new, old = np.asarray(new, dtype=float), np.asarray(old, dtype=float)
    same = new == old
    with np.errstate(divide="ignore", invalid="ignore"):
        change = np.where(same, 0.0, np.abs(new - old) / np.abs(old))
    change = np.where(~same & (np.isinf(new) | np.isinf(old)), np.inf, change)
    return float(np.max(np.nan_to_num(change, nan=np.inf, posinf=np.inf)))


def quantile_spread(scores, alpha: float, episodes: int | None = None) -> float:
    """Relative sampling spread of the conformal quantile of ``scores: (n,)`` or ``(n, d)``:
    ``(s_(k+d) - s_(k-d)) / (2 s_(k))``, ``k`` = :func:`sparc.conformal.conformal_rank`,
    ``d = ceil(sqrt(n alpha (1 - alpha)))`` (one binomial standard deviation of the rank);
    the largest over columns, ``inf`` when the rank is out of reach. Scores pooled from
    ``episodes < n`` episodes (dependent within one) count as ``episodes`` independent ones:
    ``d = ceil(sqrt(episodes alpha (1 - alpha)) n / episodes)``.

    NaN scores (an episode without a pair of a class, :class:`sparc.conformal.AgentCalibrator`)
    are left out of their column, and a column too short for the rank (its radius infinite
    whatever the iteration) out of the largest.

    >>> round(quantile_spread(np.arange(1.0, 1001.0), 0.15), 4)
    0.0141
    """
    s = np.asarray(scores, dtype=float)
    if s.ndim == 2 and np.isnan(s).any():
        columns = [c[~np.isnan(c)] for c in s.T]
        reached = [c for c in columns if len(c) and conformal_rank(len(c), alpha) <= len(c)]
        return max((quantile_spread(c, alpha, episodes) for c in reached), default=math.inf)
    s = np.sort(s, axis=0)
    n = s.shape[0]
    k = conformal_rank(n, check_alpha(alpha))
    if k > n:
        return math.inf
    m = n if episodes is None else min(int(episodes), n)
    d = math.ceil(math.sqrt(m * alpha * (1 - alpha)) * n / m)
    lo, hi = s[max(k - 1 - d, 0)], s[min(k - 1 + d, n - 1)]
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(s[k - 1] > 0, (hi - lo) / (2 * s[k - 1]), 0.0)
    return float(np.max(rel))


def score_distance(a, b, weights_a=None, weights_b=None) -> float:
    """Kolmogorov distance ``sup_s |F_a(s) - F_b(s)|`` between two (weighted) score samples
    ``(n,)`` (for per-coordinate scores ``(n, d)``: the largest over columns).

    A quantile threshold covers a fraction ``F(q)`` of its scores, so a shift of the score
    distribution by at most ``eps`` in this distance moves any region's coverage by at most
    ``eps``: calibrating at ``alpha - eps`` keeps ``1 - alpha`` under it.

    >>> score_distance([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])
    0.0
    >>> score_distance([1.0, 2.0], [3.0, 4.0])
    1.0
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.ndim == 2:
        return max(score_distance(a[:, j], b[:, j], weights_a, weights_b) for j in range(a.shape[1]))
    wa = np.ones(len(a)) if weights_a is None else np.asarray(weights_a, dtype=float)
    wb = np.ones(len(b)) if weights_b is None else np.asarray(weights_b, dtype=float)
    grid = np.union1d(a, b)

    def cdf(x, w):
        order = np.argsort(x)
        cum = np.concatenate([[0.0], np.cumsum(w[order]) / w.sum()])
        return cum[np.searchsorted(x[order], grid, side="right")]

    return float(np.max(np.abs(cdf(a, wa) - cdf(b, wb))))


@dataclass
class RecalibrationResult:
    """Outcome of :func:`recalibrate`.

    ``radii[0]`` is the open-loop radius, ``radii[i]`` the one deployed in iteration ``i + 1``'s
    rollouts; ``images[i] = T(radii[i])``, the quantile of those rollouts;
    ``changes[i] = relative_change(images[i], radii[i])`` and ``spreads[i]`` the tolerance it was
    held to. ``radius``: the result: ``images[-1]`` when converged, else a radius checked to
    satisfy ``T(R) <= R`` (module docstring), or None if none passed (``verified`` False).
    ``checks``: the fresh-rollout verifications run without convergence, each ``{"radius",
    "image", "holds"}``. ``eps``: for the robust variant, the measured score distance that set
    each deployed level. ``calibrator``: conformalized on the last iteration's rollouts.
    ``certificate``: set by :func:`certify`. ``seconds``: the time it took; ``deployment``: what
    it was made for (score, alpha, filter), set by :func:`sparc.pipeline.recalibrate_closed_loop`.
    """

    calibrator: ConformalCalibrator
    radii: list
    images: list
    changes: list
    spreads: list
    converged: bool
    cycle: bool
    radius: np.ndarray | None
    eps: list = field(default_factory=list)
    checks: list = field(default_factory=list)
    certificate: Certificate | None = None
    seconds: float = 0.0
    deployment: dict | None = None

    @property
    def iterations(self) -> int:
        """Closed-loop calibrations run."""
        return len(self.images)

    @property
    def verified(self) -> bool:
        """Whether ``radius`` was checked: a fixed point, or ``T(R) <= R`` on fresh rollouts."""
        return self.radius is not None

    def to_dict(self) -> dict:
        return {"radii": [np.asarray(r).tolist() for r in self.radii],
                "images": [np.asarray(r).tolist() for r in self.images], "changes": list(self.changes),
                "spreads": list(self.spreads), "iterations": self.iterations, "converged": self.converged,
                "cycle": self.cycle, "verified": self.verified,
                "radius": None if self.radius is None else np.asarray(self.radius).tolist(), "eps": list(self.eps),
                "checks": [{**c, "radius": np.asarray(c["radius"]).tolist(), "image": np.asarray(c["image"]).tolist()}
                           for c in self.checks],
                "certificate": None if self.certificate is None else self.certificate.to_dict(),
                "seconds": self.seconds, "deployment": self.deployment}


#: one-sided level of :class:`Certificate`'s test: a correct calibration fails it this often
CERTIFICATE_LEVEL = 0.05


@dataclass(frozen=True)
class Certificate:
    """Closed-loop coverage of the final controller on ``episodes`` fresh rollouts: of its own
    ``event`` (``level`` with a 95 % ``interval``), and of the per-episode and the pooled
    (step, agent) events for multi-step regions; ``mean_speed`` (m/s) and ``collision_rate``.

    What it tests (``holds``): the hypothesis that the deployed radius is a correct split-conformal
    calibration of the deployed closed loop, from ``calibration`` episodes exchangeable with it. A
    radius calibrated on ``n`` episodes is itself random: its coverage ``C`` has the law
    ``Beta(k, n + 1 - k)``, ``k = ceil((n + 1)(1 - alpha))`` (mean ``expected = k / (n + 1) >= 1 -
    alpha``), and the certification's level estimates ``C``. ``p_value`` is the probability, under
    the hypothesis, of a level as low as the one seen or lower: exact (beta-binomial) for the
    events counted per episode (``"episode"``, ``"horizon_episode"``), a normal approximation with
    variance ``Var C + se^2`` (``se`` the level's standard error) for the averaged and pooled
    ones. ``holds`` is ``p_value >= CERTIFICATE_LEVEL``: a correct calibration fails it in at most
    5 % of calibrations, a shifted one (coverage below what ``n`` calibration episodes give) in
    most. For the pooled event ``n`` counts episodes, not pairs (its quantile varies less than
    ``Beta`` says, so the test is conservative). Without ``calibration`` (None: a radius of unknown
    origin), ``C`` is taken as exactly ``target = 1 - alpha``.
    """

    event: str
    episodes: int
    level: float
    interval: tuple[float, float]
    target: float
    mean_speed: float
    collision_rate: float
    others: dict
    calibration: int | None = None
    expected: float | None = None
    p_value: float = 1.0

    @property
    def holds(self) -> bool:
        """Whether the level is consistent with a correct calibration (``p_value >= 0.05``)."""
        return self.p_value >= CERTIFICATE_LEVEL

    def to_dict(self) -> dict:
        return {**asdict(self), "interval": list(self.interval), "holds": self.holds}


def certificate_p_value(event: str, level: float, interval: tuple[float, float], episodes: int, alpha: float,
                        calibration: int | None) -> tuple[float, float]:
    """``(p_value, expected)`` of :class:`Certificate`'s test: the lower-tail probability of a
    certified ``level`` (of ``episodes`` fresh episodes, 95 % ``interval``) under a correct
    calibration on ``calibration`` episodes at ``alpha``, and that calibration's mean coverage.

    >>> p, expected = certificate_p_value("episode", 0.9, (0.886, 0.913), 2000, 0.1, 1000)
    >>> round(expected, 4), 0.3 < p < 0.7
    (0.9001, True)
    """
    from scipy.stats import betabinom, norm

    if calibration is None:
        expected, var_c = 1.0 - alpha, 0.0
        a = b = None
    else:
        n = check_positive_int(calibration, "calibration")
        k = conformal_rank(n, alpha)
        if k > n:  # the whole plane: covered for certain
            return 1.0, 1.0
        a, b = k, n + 1 - k
        expected, var_c = a / (n + 1), a * b / ((n + 1) ** 2 * (n + 2))
    if event in ("episode", "horizon_episode") and a is not None:
        return float(betabinom.cdf(round(level * episodes), episodes, a, b)), expected
    se = (interval[1] - interval[0]) / (2 * Z95)
    if event in ("episode", "horizon_episode"):  # binomial, no calibration spread
        se = math.sqrt(max(expected * (1 - expected), 0.0) / episodes)
    scale = math.sqrt(var_c + se * se)
    if scale == 0:
        return (1.0 if level >= expected else 0.0), expected
    return float(norm.cdf((level - expected) / scale)), expected


def _level_radius(cal: ConformalCalibrator, alpha: float) -> np.ndarray:
    return np.asarray(cal.radius(alpha), dtype=float)


def _robust_radius(cal: ConformalCalibrator, alpha: float, eps: float) -> np.ndarray:
    """The radius at level ``1 - alpha + eps``; where that level is out of reach of the ``n``
    scores, the largest score's (with a warning: the robust guarantee is then not met)."""
    radius = _level_radius(cal, max(alpha - eps, 1.0 / (len(cal.scores) + 1)))
    if np.all(np.isfinite(radius)):
        return radius
    warnings.warn(f"the robust level 1 - alpha + eps = {1 - alpha + eps:.4f} is out of reach of {len(cal.scores)} "
                  "closed-loop scores; using the largest score (the robust guarantee does not hold)", stacklevel=3)
    q = np.max(np.asarray(cal.scores, dtype=float), axis=0)
    return q if cal.score == "paper" else q * cal.scales


def recalibrate(scenario: Scenario, predictor: Predictor, calibrator: ConformalCalibrator, alpha: float,
                make_controller: Callable[[np.ndarray], Controller], *, trajectories: int, seed: int,
                tol: float | None = None, max_iterations: int = 8, update: str = "secant", beta: float = 0.5,
                weighting: str = "episode", robust: bool = False, draw_seed: int | None = None,
                verify_seed: int | None = None, shard_size: int = DEFAULT_SHARD_SIZE,
                executor=None) -> RecalibrationResult:
    """Calibrate on rollouts of the deployed controller itself until the radius settles.

    ``R_0 = calibrator.radius(alpha)`` (open loop); iteration ``i`` rolls out ``trajectories``
    episodes (seed ``seed``, the same every iteration) under ``make_controller(R_i)``, scores
    the predictor's residuals with ``calibrator``'s score and scales (the one-step scores on the
    one-step errors of every step, the horizon scores on the ``k``-step errors with the episodes'
    lengths, draws from ``draw_seed``, ``weighting``) and takes ``T(R_i)``, the quantile at ``1 -
    alpha``. It stops when ``relative_change(T(R_i), R_i) <= tol`` (default:
    :func:`quantile_spread` of the iteration's scores), on a 2-cycle (plain update) or after
    ``max_iterations``; the update, and the radius returned without convergence (verified on
    ``trajectories`` fresh rollouts of seed ``verify_seed``, default ``seed + 1``), are those of
    the module docstring. ``robust``: the radius deployed next is the quantile at ``1 - alpha +
    eps_i`` (``eps_i``: :func:`score_distance` between iterations ``i`` and ``i - 1``'s scores, the
    open-loop calibration's for ``i = 1``), undamped.

    Guarantee: at a fixed point the calibration rollouts are exchangeable with deployment and
    the calibrator's guarantee holds in closed loop, up to the tolerance; away from it only
    approximately. :func:`certify` measures it on fresh rollouts.
    """
    alpha = check_alpha(alpha)
    if tol is not None:
        check_positive(tol, "tol")
    max_iterations = check_positive_int(max_iterations, "max_iterations")
    check_choice(update, "update", UPDATES)
    check_choice(weighting, "weighting", HorizonCalibrator.WEIGHTINGS)
    if not 0 < beta <= 1:
        raise ConfigError(f"beta must be in (0, 1]; got {beta!r}")
    if calibrator.scores is None:
        raise ConfigError("calibrator must be conformalized (open loop) before recalibrate; got one without scores")
    if robust and calibrator.score == "agent":
        raise ConfigError("robust recalibration needs one score distribution; the agent score has one per history "
                          "length: use robust=False")
    draw_seed = seed if draw_seed is None else draw_seed
    one_step = not calibrator.multi_step  # its regions are applied at every step

    def evaluate(radius, rollouts=seed):
        res, lengths = closed_loop_residuals(scenario, predictor, make_controller(radius), trajectories=trajectories,
                                             seed=rollouts, shard_size=shard_size, one_step=one_step,
                                             executor=executor)
        return calibrator.reconformalized(res, lengths, seed=draw_seed, weighting=weighting)

    fresh = seed + 1 if verify_seed is None else verify_seed
    return iterate(calibrator, alpha, evaluate, tol=tol, max_iterations=max_iterations, update=update, beta=beta,
                   robust=robust, verify=lambda radius: evaluate(radius, fresh))


def _secant(radii: list, targets: list, beta: float) -> np.ndarray:
    """The next radius of the ``"secant"`` update (module docstring), per coordinate: the root of
    the line through the last two ``(R, g = T(R) - R)``, at most ``10 |g|`` away, inside the
    bracket of every iterate's side; the damped step where the slope is unknown. A proposal at
    or below the largest radius seen too small (``T(R) > R``) is the damped step from that radius
    instead, one below 0 (every radius seen large enough) the damped step from ``R``: neither is
    ever negative or known too small."""
    r, t = np.asarray(radii[-1], dtype=float), np.asarray(targets[-1], dtype=float)
    g = t - r
    step = beta * g
    if len(radii) >= 2:
        r0, g0 = np.asarray(radii[-2], dtype=float), np.asarray(targets[-2], dtype=float) - np.asarray(radii[-2])
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            slope = (g - g0) / (r - r0)
            secant = -g / slope
        usable = np.isfinite(secant) & (slope != 0)
        step = np.where(usable, np.clip(secant, -10 * np.abs(g), 10 * np.abs(g)), step)
    with np.errstate(invalid="ignore"):
        proposal = r + step
    rs, ts = np.asarray(radii, dtype=float), np.asarray(targets, dtype=float)
    too_small = np.where(ts > rs, rs, -np.inf)
    small = too_small.max(axis=0)  # the largest radius seen that is too small
    large = np.where(ts <= rs, rs, np.inf).min(axis=0)  # the smallest seen that is large enough
    bracket = np.isfinite(small) & np.isfinite(large) & (small < large)
    outside = bracket & ~((proposal > small) & (proposal < large))
    proposal = np.where(outside, 0.5 * (small + large), proposal)
    t_small = np.take_along_axis(ts, np.argmax(too_small, axis=0)[None], axis=0)[0]  # T at that radius
    with np.errstate(invalid="ignore"):
        low = np.isfinite(small) & (proposal <= small)
        proposal = np.where(low, small + beta * (t_small - small), proposal)
        return np.where(proposal < 0, r + beta * g, proposal)


def iterate(calibrator: ConformalCalibrator, alpha: float, evaluate: Callable[[np.ndarray], ConformalCalibrator], *,
            tol: float | None = None, max_iterations: int = 8, update: str = "secant", beta: float = 0.5,
            robust: bool = False,
            verify: Callable[[np.ndarray], ConformalCalibrator] | None = None) -> RecalibrationResult:
    """The fixed-point iteration of :func:`recalibrate` on any map: ``evaluate(R)`` returns a
    calibrator conformalized on data collected under radius ``R`` (its ``radius(alpha)`` is
    ``T(R)``); ``calibrator`` is the open-loop one (``R_0`` and, for ``robust``, the first
    reference scores); ``verify(R)``, the same on fresh data, checks the radius returned without
    convergence (None: the iterations' own evaluations are the check). Update, tolerance and the
    result without convergence: module docstring."""
    alpha = check_alpha(alpha)
    max_iterations = check_positive_int(max_iterations, "max_iterations")
    check_choice(update, "update", UPDATES)
    radii, images, targets, changes, spreads, eps = [_level_radius(calibrator, alpha)], [], [], [], [], []
    previous = np.asarray(calibrator.scores)
    converged = cycle = False
    current = calibrator
    for i in range(max_iterations):
        current = evaluate(radii[-1])
        image = _level_radius(current, alpha)
        images.append(image)
        if robust:  # the next deployed radius covers a shift as large as the last measured one
            eps.append(score_distance(current.scores, previous))
            targets.append(_robust_radius(current, alpha, eps[-1]))
        else:
            targets.append(image)
        changes.append(relative_change(targets[-1], radii[-1]))
        spreads.append(tol if tol is not None else quantile_spread(current.scores, alpha,
                                                                   getattr(current, "episodes", None)))
        log.info("closed-loop iteration %d: radius %s -> %s (change %.4f, tolerance %.4f)", i + 1,
                 np.round(radii[-1].ravel()[:2], 4), np.round(targets[-1].ravel()[:2], 4), changes[-1], spreads[-1])
        if changes[-1] <= spreads[-1]:
            converged = True
            break
        finite = np.isfinite(radii[-1]) & np.isfinite(targets[-1])  # an infinite radius is taken as is
        if robust or update == "plain":
            proposal = targets[-1]
        elif update == "damped":
            with np.errstate(invalid="ignore"):
                proposal = np.where(finite, radii[-1] + beta * (targets[-1] - radii[-1]), targets[-1])
        else:
            proposal = np.where(finite, _secant(radii, targets, beta), targets[-1])
        previous = np.asarray(current.scores)
        if update == "plain" and not robust and len(radii) >= 2 and relative_change(proposal, radii[-2]) <= spreads[-1]:
            cycle = True  # T(R_i) returns to R_{i-1}: a 2-cycle that plain iteration never leaves
            break
        if i + 1 < max_iterations:
            radii.append(proposal)
    evaluated = radii[:len(targets)]
    checks = []
    if converged:
        radius = targets[-1]
    else:
        radius, checks = _checked_radius(evaluated, targets, alpha, verify)
    return RecalibrationResult(current, radii, images, changes, spreads, converged, cycle, radius, eps, checks)


def _checked_radius(radii: list, targets: list, alpha: float, verify) -> tuple[np.ndarray | None, list]:
    """Without convergence: the smallest iterate ``R`` with ``T(R) <= R`` on the iterations'
    rollouts, then the largest radius seen (iterate or image), each verified by ``verify``
    (``T(R) <= R`` on fresh rollouts) until one holds; without ``verify``, the first alone, checked
    by the iterations' own evaluation. ``(None, checks)`` if none holds."""
    rs, ts = np.asarray(radii, dtype=float), np.asarray(targets, dtype=float)
    met = [i for i in range(len(rs)) if np.all(ts[i] <= rs[i])]
    smallest = min(met, key=lambda i: float(np.sum(rs[i]))) if met else None
    candidates = [] if smallest is None else [rs[smallest]]
    checks = []
    if verify is None:
        if smallest is not None:
            checks = [{"radius": rs[smallest], "image": ts[smallest], "holds": True, "fresh": False}]
    else:
        largest = np.maximum(rs.max(axis=0), ts.max(axis=0))
        if not candidates or not np.array_equal(largest, candidates[0]):
            candidates.append(largest)
        for candidate in candidates:
            image = _level_radius(verify(candidate), alpha)
            checks.append({"radius": candidate, "image": image, "holds": bool(np.all(image <= candidate)),
                           "fresh": True})
            log.info("closed-loop radius %s on fresh rollouts: T(R) = %s, %s", np.round(candidate.ravel()[:2], 4),
                     np.round(image.ravel()[:2], 4), "verified" if checks[-1]["holds"] else "T(R) > R")
            if checks[-1]["holds"]:
                break
    if checks and checks[-1]["holds"]:
        return checks[-1]["radius"], checks
    warnings.warn("closed-loop calibration did not converge and no radius it tried was verified to satisfy "
                  "T(R) <= R; no radius is returned (raise max_iterations or trajectories)", stacklevel=3)
    return None, checks


def certify(scenario: Scenario, controller: Controller, alpha: float, *, episodes: int, seed: int,
            calibration=None, shard_size: int = DEFAULT_SHARD_SIZE, executor=None) -> Certificate:
    """Coverage of ``controller``'s own event (``controller.event``) on ``episodes`` fresh
    closed-loop rollouts (use a seed no calibration iteration used), with a 95 % interval;
    for multi-step regions also the per-episode (``"horizon_agent"``) and pooled
    (``"horizon_pooled"``) events; and the test of :class:`Certificate` against a correct
    calibration on ``calibration`` episodes (for the ``"agent"`` event, the classes' score counts,
    each class tested apart). The rollouts are exchangeable with deployment of
    this fixed controller, so the level is an unbiased estimate of its deployed coverage."""
    alpha = check_alpha(alpha)
    event = getattr(controller, "event", None)
    if event is None:
        raise ConfigError(f"controller {getattr(controller, 'name', controller)!r} names no coverage event "
                          "(built from a calibrator?); certify needs one")
    sim = simulate(scenario, controller, episodes=check_positive_int(episodes, "episodes"), seed=seed,
                   shard_size=shard_size, executor=executor)
    s = sim.summary
    cov = event_coverage(s, event, sim.agents)
    if cov is None:
        raise ConfigError(f"no certification episode had the regions the event {event!r} needs")
    others = {}
    for other in ("horizon_agent", "horizon_pooled", "episode"):
        if other != event:
            c = event_coverage(s, other, sim.agents)
            if c is not None:
                others[other] = {"level": c[0], "interval": list(c[1])}
    counted = int(np.sum((s.region_steps if event in ("episode", "step") else s.horizon_steps) > 0))
    if event == "agent":
        return _agent_certificate(sim, alpha, others, calibration)
    p_value, expected = certificate_p_value(event, cov[0], tuple(cov[1]), counted, alpha, calibration)
    return Certificate(event, sim.episodes, cov[0], tuple(cov[1]), 1 - alpha, float(s.mean_speed.mean()),
                       float(s.collided.mean()), others, calibration, expected, p_value)


def _agent_certificate(sim, alpha: float, others: dict, calibration) -> Certificate:
    """The certificate of the ``"agent"`` event: every history-length class tested apart against its
    own calibration (``calibration``: the classes' score counts, :attr:`sparc.conformal.AgentCalibrator.counts`,
    or None), Bonferroni over the classes (``p_value`` = the smallest class p-value times the number
    of classes, at most 1); ``level``, ``interval`` and ``expected`` are the lowest class's,
    ``others["agent_class_c"]`` each class's."""
    s = sim.summary
    levels = class_coverage(s)
    counts = None if calibration is None else [int(n) for n in np.atleast_1d(calibration)]
    if counts is not None and len(counts) <= max(levels):
        raise ConfigError(f"calibration must give each of the {max(levels) + 1} history-length classes' score "
                          f"counts; got {counts}")
    tests = {}
    for c, (level, interval) in levels.items():
        episodes = int(np.sum(s.class_pairs[:, c] > 0))
        n = None if counts is None or counts[c] == 0 else counts[c]
        tests[c] = certificate_p_value("agent", level, tuple(interval), episodes, alpha, n)
        others[f"agent_class_{c + 1}"] = {"level": level, "interval": list(interval), "episodes": episodes,
                                         "calibration": n, "p_value": tests[c][0]}
    worst = min(levels, key=lambda c: levels[c][0])
    p_value = min(1.0, len(levels) * min(p for p, _ in tests.values()))
    return Certificate("agent", sim.episodes, levels[worst][0], tuple(levels[worst][1]), 1 - alpha,
                       float(s.mean_speed.mean()), float(s.collided.mean()), others,
                       None if counts is None else counts[worst], tests[worst][1], p_value)
