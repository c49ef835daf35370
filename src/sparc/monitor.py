"""An online alarm for lost exchangeability: a conformal test martingale over one score per episode.

The calibration scores ``s_1..s_n`` and the live episodes' scores ``s_{n+1}, s_{n+2}, ...`` form one
sequence. Each live score gets the smoothed conformal p-value against every score so far,

    ``p_t = (#{i <= t: s_i > s_t} + theta_t #{i <= t: s_i = s_t}) / t``,   ``theta_t ~ U(0, 1)``,

large scores (worse predictions) giving small p-values. If the whole sequence is exchangeable the
p-values are i.i.d. uniform (Vovk et al. 2003), so ``M_t = prod_i f(p_i)`` with a betting function
``f >= 0``, ``int_0^1 f = 1`` is a nonnegative martingale with ``M_0 = 1`` and, by Ville's
inequality, ``P(sup_t M_t >= 1 / delta) <= delta``: an alarm at ``1 / delta`` is false with
probability at most ``delta`` over the whole (unbounded) run. Feed one score per episode (or per
window once it has closed): scores of overlapping windows of one episode are dependent, and with
them the bound does not hold.

Betting functions (each an average of test martingales, hence one):

* ``"power"`` (default): the mixture power martingale, ``f_eps(p) = eps p^(eps - 1)`` averaged
  over ``eps`` on a grid of (0, 1) (Vovk et al. 2003; Fedorova et al. 2012).
* ``"tail"``: bets that small p-values become more frequent, ``f_{g,l}(p) = 1 - l + l 1[p <= g] / g``,
  averaged over a grid of tail sizes ``g`` and stakes ``l``. On the authors' benchmark it was
  slower than the power mixture (``docs/guarantees.md``); kept for shifts confined to the tail.

What to feed matters more than the bet: one score per episode, but the episode's *mean* score
over its windows has far less variance than one drawn window's and detects a shift several times
sooner (``sparc study alarm``). :func:`episode_scores` gives both from an episode's multi-step
residuals (:data:`EPISODE_STATISTICS`).

The open-loop reference: :class:`OpenLoopMonitor` drives the reference control and only reports
another controller's regions, so the episodes it yields are those the calibration's
exchangeability argument is about (the coverage promised, and the null of the alarm).
"""

from __future__ import annotations

import bisect

import numpy as np

from sparc._validation import as_array, check_alpha, check_choice
from sparc.conformal import draw_windows, window_scores
from sparc.control import Controller
from sparc.errors import ConfigError, ConfigTypeError, ShapeError

__all__ = ["BETTINGS", "EPISODE_STATISTICS", "ConformalTestMartingale", "OpenLoopMonitor", "episode_scores",
           "first_alarm"]

BETTINGS = ("power", "tail")
#: The per-episode statistics of :func:`episode_scores`.
EPISODE_STATISTICS = ("drawn", "mean")


def _logmeanexp(x: np.ndarray) -> float:
    m = float(np.max(x))
    return m + float(np.log(np.mean(np.exp(x - m))))


class ConformalTestMartingale:
    """Sequential test of exchangeability of live scores with ``reference`` (calibration) scores.

    ``reference: (n,)`` scores of calibration episodes; ``delta``: the false-alarm bound (alarm
    at ``M_t >= 1 / delta``); ``betting``: one of :data:`BETTINGS`; ``seed``: the p-values'
    tie-breaking draws. :meth:`update` takes one live episode's score and returns whether the
    alarm is raised (it stays raised); ``log_value`` is ``log M_t``, ``alarm_at`` the number of
    live scores at the first alarm (None before).

    >>> rng = np.random.default_rng(0)
    >>> m = ConformalTestMartingale(rng.normal(size=500), delta=0.01, seed=1)
    >>> m.update_many(rng.normal(size=300) + 2.0) is not None  # shifted scores: alarm
    True
    """

    def __init__(self, reference, *, delta: float = 0.01, betting: str = "power", seed: int | None = None):
        reference = as_array(reference, "reference", ndim=1)
        if len(reference) == 0:
            raise ConfigError("reference must hold at least one calibration score; got an empty array")
        self.delta = check_alpha(delta, "delta")
        self.betting = check_choice(betting, "betting", BETTINGS)
        self._sorted = sorted(float(s) for s in reference)
        self._rng = np.random.default_rng(seed)
        if self.betting == "power":
            self._eps = np.linspace(0.01, 0.99, 99)
            self._log = np.zeros_like(self._eps)
        else:
            g, lam = np.meshgrid([0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.5], [0.05, 0.1, 0.2, 0.35, 0.5, 0.75])
            self._gamma, self._lam = g.ravel(), lam.ravel()
            self._log = np.zeros_like(self._gamma)
        self.log_value = 0.0
        self.seen = 0
        self.alarm_at: int | None = None
        self.p_values: list[float] = []

    @property
    def threshold(self) -> float:
        """``log(1 / delta)``: the alarm level of ``log M_t``."""
        return float(np.log(1.0 / self.delta))

    @property
    def alarm(self) -> bool:
        return self.alarm_at is not None

    def p_value(self, score: float) -> float:
        """Smoothed conformal p-value of ``score`` against every score so far (itself included), then kept."""
        score = float(score)
        if not np.isfinite(score):
            raise ConfigError(f"score must be finite; got {score!r}")
        lo = bisect.bisect_left(self._sorted, score)
        hi = bisect.bisect_right(self._sorted, score)
        greater, equal = len(self._sorted) - hi, hi - lo + 1
        bisect.insort(self._sorted, score)
        theta = 1.0 - self._rng.random()  # (0, 1]
        return (greater + theta * equal) / len(self._sorted)

    def update(self, score: float) -> bool:
        """Bet on one live episode's score; True once the alarm is raised."""
        p = self.p_value(score)
        self.p_values.append(p)
        self.seen += 1
        if self.betting == "power":
            self._log += np.log(self._eps) + (self._eps - 1.0) * np.log(p)
        else:
            self._log += np.log(1.0 - self._lam + self._lam * (p <= self._gamma) / self._gamma)
        self.log_value = _logmeanexp(self._log)
        if self.alarm_at is None and self.log_value >= self.threshold:
            self.alarm_at = self.seen
        return self.alarm

    def update_many(self, scores) -> int | None:
        """:meth:`update` on each of ``scores: (m,)`` in order; the number of live scores at the first
        alarm, or None."""
        for s in as_array(scores, "scores", ndim=1):
            self.update(s)
        return self.alarm_at


def first_alarm(reference, stream, *, delta: float = 0.01, betting: str = "power",
                seed: int | None = None) -> int | None:
    """Episodes of ``stream: (m,)`` until :class:`ConformalTestMartingale` on ``reference`` first alarms, or None."""
    monitor = ConformalTestMartingale(reference, delta=delta, betting=betting, seed=seed)
    for i, s in enumerate(as_array(stream, "stream", ndim=1)):
        if monitor.update(s):
            return i + 1
    return None


def episode_scores(residuals, lengths, scales, statistic: str = "mean", *, seed: int | None = None) -> np.ndarray:
    """One score per episode from its multi-step residuals: the input of :class:`ConformalTestMartingale`.

    ``residuals: (K, W, N, k, 2)`` (m/s; :func:`sparc.data.residuals` of a ``k``-step predictor,
    or :func:`sparc.closed_loop.closed_loop_residuals`), ``lengths: (K,)`` the steps before each
    episode finished, ``scales: (k, 2)`` the ``"horizon_agent"`` calibrator's ``s_{j,c}``
    (:class:`sparc.conformal.HorizonCalibrator`). The window score of agent ``n`` at step ``t``
    is ``S_{t,n} = max_{j,c} |e_{t,n,j,c}| / s_{j,c}``, over the ``W_i = min(L_i, W)`` windows
    before episode ``i`` ended; ``statistic``:

    * ``"drawn"``: ``S`` at one step drawn uniformly from ``t < W_i`` and one agent drawn
      uniformly (from ``seed``, required), the calibration's own score;
    * ``"mean"`` (default): the mean of ``S`` over those windows and every agent.

    Returns ``(K,)``. Any statistic of whole episodes is exchangeable across exchangeable
    episodes, so either keeps the martingale's guarantee; the mean has far less variance than one
    draw and detects a shift sooner.

    >>> res = np.ones((2, 3, 1, 2, 2)); res[1] *= 3.0
    >>> episode_scores(res, [3, 1], np.full((2, 2), 2.0)).tolist()
    [0.5, 1.5]
    """
    res = as_array(residuals, "residuals", ndim=5)
    episodes, windows, agents, horizon = res.shape[:4]
    if res.shape[4] != 2:
        raise ShapeError(f"residuals must have shape (K, W, N, k, 2); got {res.shape}")
    lengths = as_array(lengths, "lengths", shape=(episodes,))
    if np.any(lengths < 1) or np.any(lengths != np.round(lengths)):
        raise ConfigError(f"lengths must be whole numbers of steps >= 1, one per episode; got {lengths.tolist()}")
    scales = as_array(scales, "scales", shape=(horizon, 2))
    statistic = check_choice(statistic, "statistic", EPISODE_STATISTICS)
    per = window_scores(res, scales)  # (K, W, N)
    live = np.minimum(lengths, windows).astype(int)
    if statistic == "drawn":
        if seed is None:
            raise ConfigTypeError("episode_scores(statistic='drawn') needs seed= for its (step, agent) draws; got None")
        step, agent = draw_windows(live, agents, seed)  # as the calibration draws its own
        return per[np.arange(episodes), step, agent]
    valid = np.arange(windows)[None, :] < live[:, None]
    return np.where(valid[:, :, None], per, 0.0).sum(axis=(1, 2)) / (live * agents)


class OpenLoopMonitor(Controller):
    """Drive ``u_ref`` unchanged and report ``inner``'s regions: the calibration's open-loop coverage.

    The vehicle then behaves as in the calibration data (constant speed), so the coverage the
    simulation measures is the one the calibration's exchangeability argument promises. The
    collision rate is the reference controller's. Both regions of ``inner``'s action are passed
    on: the one-step ``region`` and, for multi-step regions, ``horizon_region``. ``reset`` and
    ``observe`` reach ``inner`` (an ACI monitor adapts to the open-loop misses).
    """

    def __init__(self, inner: Controller):
        if not isinstance(inner, Controller):
            raise ConfigTypeError(f"inner must be a sparc.control.Controller; got {type(inner).__name__}")
        self.inner = inner
        self.name = f"{inner.name}_open_loop"
        self.score, self.alpha, self.history = inner.score, inner.alpha, inner.history

    def reset(self, batch):
        self.inner.reset(batch)

    def act(self, obs):
        action = self.inner.act(obs)
        return action._replace(u=obs.u_ref, filter=None)  # its regions (and agents' classes), no filter

    def observe(self, obs, action, y_next):
        self.inner.observe(obs, action, y_next)
