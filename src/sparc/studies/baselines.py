"""Baselines and calibration variants against which SPARC's guarantee is measured.

Every controller here keeps the vehicle out of a box region with the same CBF-QP filter as
SPARC (:class:`sparc.safety.SafetyFilter`); they differ in the region and in the guarantee it
carries (DESIGN 3.4, 3.5, 3.8):

* :class:`DecoupledController` (decoupled conformal; Lindemann et al. 2023, Yu et al. 2023): the
  predictor and its calibration see the pedestrian's own history only, no vehicle state.
* :class:`ReachableSetController` (robust worst-case CBF): the box ``Y_t +- dt * v_max``, no learning.
* :class:`StepIndexCalibrator`, :class:`OneStepCalibrator` (per-step scores) next to the
  trajectory-level :class:`sparc.conformal.ConformalCalibrator`; :func:`calibrated_controller`
  builds the matching controller for any of the three.
* closed-loop recalibration lives in the core (:mod:`sparc.closed_loop`, used by the fit pipeline);
  its names are re-exported here for the studies that compare it with the baselines.
* :class:`ACIController` (adaptive conformal inference; Gibbs & Candes 2021, Dixit et al. 2023).
* the open-loop reference, :class:`sparc.monitor.OpenLoopMonitor`, lives in the core.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import norm

from sparc._validation import as_array, check_alpha, check_positive, check_positive_int
from sparc.closed_loop import RecalibrationResult, closed_loop_residuals, recalibrate, relative_change
from sparc.conformal import ConformalCalibrator, check_residuals, conformal_quantile, conformal_rank
from sparc.control import Action, Controller, Observation, SPARCController
from sparc.errors import ConfigError, ConfigTypeError, IncorrectOrderError, ShapeError
from sparc.mlp import TrainConfig, TrainResult, train_mlp
from sparc.models.pedestrians import CoupledGaussianPedestrian
from sparc.prediction import Predictor
from sparc.regions import BoxRegion
from sparc.safety import SafetyFilter

__all__ = [
    "VEHICLE_FEATURES",
    "ACIController",
    "DecoupledController",
    "DecoupledPredictor",
    "OneStepCalibrator",
    "ReachableSetController",
    "RecalibrationResult",
    "StepIndexCalibrator",
    "StepIndexSPARC",
    "aci_radius",
    "calibrated_controller",
    "closed_loop_residuals",
    "pedestrian_speed_bound",
    "reachable_set_coverage",
    "recalibrate",
    "relative_change",
    "step_scores",
    "train_decoupled",
]

#: Columns of the vehicle in a joint state ``Z = (p, v, Y_1, ..., Y_N)`` (``sparc.prediction.joint_state``).
VEHICLE_FEATURES = 4


# ------------------------------------------------------------------------------------- (a) decoupled

class DecoupledPredictor:
    """A predictor that sees the agents' own history only: ``predict(W) = base(W[:, :, 4:])``.

    Takes the same joint windows ``(batch, H, 4 + 2N)`` as SPARC's predictor and drops the
    vehicle's columns (position and velocity) before calling ``base``, a predictor trained on
    windows ``(batch, H, 2N)`` (see :func:`train_decoupled`). Returns ``(batch, N, 2)`` (m/s).
    """

    def __init__(self, base: Predictor):
        if not isinstance(base, Predictor):
            raise ConfigTypeError(f"base must be a Predictor (history, predict); got {type(base).__name__}")
        self.base = base
        self.history = base.history

    def predict(self, windows: np.ndarray) -> np.ndarray:
        """``(batch, H, 4 + 2N) -> (batch, N, 2)``: ``base`` on the agents' columns."""
        if windows.ndim != 3 or windows.shape[2] <= VEHICLE_FEATURES:
            raise ShapeError(f"windows must have shape (batch, H, {VEHICLE_FEATURES} + 2N); got {windows.shape}")
        return self.base.predict(windows[:, :, VEHICLE_FEATURES:])


def train_decoupled(inputs: np.ndarray, targets: np.ndarray, config: TrainConfig = TrainConfig(), *, seed: int = 0,
                    val_inputs: np.ndarray | None = None, val_targets: np.ndarray | None = None,
                    progress: bool = False) -> tuple[DecoupledPredictor, TrainResult]:
    """Train the paper's MLP on the agents' columns of joint windows ``inputs: (S, H, 4 + 2N)``.

    Same recipe and data as SPARC's predictor (:func:`sparc.mlp.train_mlp`); only the
    vehicle's columns are withheld. ``targets: (S, N, 2)`` velocities (m/s).
    """
    inputs = as_array(inputs, "inputs", ndim=3, dtype=np.float32)
    if inputs.shape[2] <= VEHICLE_FEATURES:
        raise ShapeError(f"inputs must have shape (S, H, {VEHICLE_FEATURES} + 2N); got {inputs.shape}")
    val = None if val_inputs is None else as_array(val_inputs, "val_inputs", ndim=3)[:, :, VEHICLE_FEATURES:]
    base, result = train_mlp(inputs[:, :, VEHICLE_FEATURES:], targets, config, seed=seed, val_inputs=val,
                             val_targets=val_targets, progress=progress)
    return DecoupledPredictor(base), result


class DecoupledController(SPARCController):
    """Decoupled conformal control: SPARC's filter around a :class:`DecoupledPredictor`'s box.

    Region ``Y_t + dt * (v_hat(Y history) + [-R, R])`` with ``R`` from a calibrator conformalized
    on the decoupled predictor's residuals. Guarantee: the calibrator's (trajectory-level by
    default: per episode, jointly for the ``"joint"`` score, per coordinate for ``"paper"``), but
    only while the vehicle behaves as in the calibration data; the region ignores how the
    vehicle's own state changes the pedestrian's motion (the coupling), so it is valid on
    average over the calibration's vehicle speeds, not for each speed.
    """

    def __init__(self, predictor: DecoupledPredictor, calibrator: ConformalCalibrator, alpha: float,
                 safety_filter: SafetyFilter, dt: float):
        if not isinstance(predictor, DecoupledPredictor):
            raise ConfigTypeError(f"predictor must be a DecoupledPredictor; got {type(predictor).__name__}")
        alpha = check_alpha(alpha)
        super().__init__(predictor, calibrator.radius(alpha), safety_filter, dt, name="decoupled",
                         score=calibrator.score, alpha=alpha, event=calibrator.event)


# -------------------------------------------------------------------------------- (b) reachable set

def pedestrian_speed_bound(agent: CoupledGaussianPedestrian, k: float) -> np.ndarray:
    """Per-axis speed bound ``v_max = max |phi| + k sigma`` (m/s), shape ``(2,)``.

    From the model's equations (:class:`sparc.models.pedestrians.CoupledGaussianPedestrian`; ``|tanh| <= 1``,
    ``tau, exp(-r / l_p)`` in ``[0, 1]``): ``|phi_par| <= c_e + c_p + c_c`` and
    ``|phi_perp| <= v_w max(1, |1 - c_s|)``. The noise is Gaussian, so no finite bound holds
    surely: ``k`` standard deviations are added and each axis stays inside with
    ``P = 2 Phi(k) - 1``.

    >>> pedestrian_speed_bound(CoupledGaussianPedestrian(), 4.0).round(6).tolist()
    [4.8, 9.4]
    """
    if not isinstance(agent, CoupledGaussianPedestrian):
        raise ConfigTypeError(f"agent must be a CoupledGaussianPedestrian (its mean bound is derived from its "
                              f"equations); got {type(agent).__name__}")
    k = check_positive(k, "k", allow_zero=True)
    c = agent.config
    mean = np.array([c.evade_speed + c.keep_away_speed + c.centre_speed,
                     c.walk_speed * max(1.0, abs(1.0 - c.slow_down))])
    return mean + k * np.asarray(c.sigma, dtype=float)


def reachable_set_coverage(k: float, steps: int) -> tuple[float, float]:
    """Model-based coverage of the ``k``-sigma reachable box: ``(per step, per episode)``.

    Per step ``(2 Phi(k) - 1)^2`` (independent axes); per episode of ``steps`` steps, by the
    union bound, ``1 - steps (1 - (2 Phi(k) - 1)^2)`` (floored at 0).

    >>> [round(v, 4) for v in reachable_set_coverage(4.0, 100)]
    [0.9999, 0.9873]
    """
    per_step = float((2 * norm.cdf(k) - 1) ** 2)
    return per_step, max(0.0, 1.0 - check_positive_int(steps, "steps") * (1.0 - per_step))


class ReachableSetController(Controller):
    """Robust worst-case CBF: keep out of the one-step reachable box ``Y_t +- dt * v_max``.

    No prediction and no calibration: ``v_max: (2,)`` (m/s) is a stated bound on the agent's
    speed per axis (e.g. :func:`pedestrian_speed_bound`). Guarantee: none from data; if the
    agent's speed stays within ``v_max`` the box always covers. For the Gaussian pedestrian
    with ``v_max`` from :func:`pedestrian_speed_bound` the coverage is that of
    :func:`reachable_set_coverage` (model-based: it needs the model, which the other methods do not).
    """

    name = "robust_reach"

    def __init__(self, v_max, safety_filter: SafetyFilter, dt: float):
        self.v_max = as_array(v_max, "v_max", shape=(2,))
        if np.any(self.v_max < 0):
            raise ConfigError(f"v_max must be >= 0 per axis; got {self.v_max}")
        self.filter = safety_filter
        self.dt = check_positive(dt, "dt")

    @classmethod
    def from_agent(cls, agent: CoupledGaussianPedestrian, safety_filter: SafetyFilter, dt: float, *,
                   k: float = 4.0) -> ReachableSetController:
        """With ``v_max = pedestrian_speed_bound(agent, k)``."""
        return cls(pedestrian_speed_bound(agent, k), safety_filter, dt)

    def act(self, obs: Observation) -> Action:
        region = BoxRegion(obs.y, self.dt * self.v_max)
        result = self.filter(obs.x, obs.u_ref, region)
        return Action(u=result.u, region=region, filter=result)


# ---------------------------------------------------------------------------- (c) per-step scores

def step_scores(residuals: np.ndarray, score: str, scales: np.ndarray | None = None) -> np.ndarray:
    """Score of every step: ``(K, T, N, 2) -> (K, T, 2)`` (paper: ``max_n |e_{t,n,j}|``) or
    ``(K, T)`` (joint: ``max_{n,j} |e_{t,n,j}| / s_j``)."""
    e = np.abs(residuals)
    if score == "paper":
        return e.max(axis=2)
    if score == "joint":
        if scales is None:
            raise ConfigError("the joint score needs the scales s_j fixed by fit; got None")
        return (e / scales).max(axis=(2, 3))
    raise ConfigError(f"unknown score {score!r}; choose one of 'paper', 'joint'")


def _checked(calibrator: ConformalCalibrator, residuals) -> np.ndarray:
    if calibrator.scales is None:
        raise IncorrectOrderError("Incorrect method order: call fit before conformalize.")
    return check_residuals(residuals, "residuals")


class StepIndexCalibrator(ConformalCalibrator):
    """A separate split-conformal calibration for each step index ``t`` of the episode.

    Scores ``S_{k,t}`` (:func:`step_scores`) of the ``K`` calibration trajectories at step ``t``
    are exchangeable with a new trajectory's score at the same ``t``, so
    ``R_t(alpha) = k-th smallest of S_{1,t} .. S_{K,t}``, ``k = ceil((K + 1)(1 - alpha))``.

    Guarantee (per step, marginal, for every fixed ``t``): ``P(Y_{t+1} in O_t) >= 1 - alpha``
    jointly (``"joint"``) or per coordinate (``"paper"``, the box by the union bound
    ``1 - 2 alpha``). Not per episode: an episode may miss at some step with probability up to
    ``T alpha``. ``radius(alpha)`` is ``(T, 2)``; a controller reads row ``obs.t``
    (:class:`StepIndexSPARC`).
    """

    event = "step"

    def score_trajectories(self, residuals, lengths=None) -> np.ndarray:
        """Per-step scores: ``(K, T, N, 2) -> (K, T, 2)`` (paper) or ``(K, T)`` (joint); ``lengths``
        checked only (a step after its episode finished has residual 0)."""
        residuals = _checked(self, residuals)
        self._lengths(residuals, lengths)
        return step_scores(residuals, self.score, self.scales)

    @property
    def steps(self) -> int:
        """Number of calibrated step indices ``T``."""
        if self.scores is None:
            raise IncorrectOrderError("Incorrect method order: call conformalize before using the calibration.")
        return int(self.scores.shape[1])

    def radius(self, alpha: float, t: int | None = None, *, on_infinite: str = "inf") -> np.ndarray:
        """Half-widths ``R_t(alpha)`` (m/s): ``(2,)`` at step ``t``, ``(T, 2)`` for every step if ``t`` is None."""
        steps = self.steps
        flat = self.scores.reshape(self.n, -1)
        q = conformal_quantile(flat, alpha, on_infinite=on_infinite).reshape(self.scores.shape[1:])
        table = q if self.score == "paper" else q[:, None] * self.scales
        if t is None:
            return table
        if isinstance(t, bool) or not isinstance(t, (int, np.integer)) or not 0 <= t < steps:
            raise ConfigError(f"step index t must be an integer in [0, {steps - 1}] (the calibrated steps); got {t!r}")
        return table[t]

    def predict_region(self, position, velocity, dt: float, alpha: float, t: int = 0) -> BoxRegion:
        """Region for the next position at step ``t``: ``position + dt * velocity +- dt * R_t(alpha)``."""
        return BoxRegion(position + dt * velocity, dt * self.radius(alpha, t))


class OneStepCalibrator(ConformalCalibrator):
    """Split conformal on one uniformly drawn step per calibration trajectory.

    Trajectory ``k`` contributes the score of its step ``t_k ~ U{0..T-1}`` (drawn from ``seed``),
    so the ``K`` scores are i.i.d. and exchangeable with a new trajectory's score at an
    independent uniform step (steps of one trajectory are never pooled; DESIGN 3.4).

    Guarantee (per step, marginal, averaged over the step index): for a new trajectory and a
    uniformly drawn step, ``P(Y_{t+1} in O) >= 1 - alpha`` (joint; per coordinate for
    ``"paper"``), i.e. the expected fraction of covered steps is ``>= 1 - alpha``. Not per
    episode, and not for every ``t`` separately. ``radius(alpha)`` is ``(2,)``, as for the
    trajectory-level calibrator.
    """

    event = "step"

    def __init__(self, score: str = "joint", *, seed: int = 0):
        super().__init__(score)
        self.seed = check_positive_int(seed, "seed", minimum=0)

    def score_trajectories(self, residuals, lengths=None) -> np.ndarray:
        """Score at one random step of each trajectory: ``(K, T, N, 2) -> (K, 2)`` or ``(K,)``
        (``lengths`` checked only, as the trajectory-level calibrator's)."""
        residuals = _checked(self, residuals)
        self._lengths(residuals, lengths)
        per_step = step_scores(residuals, self.score, self.scales)
        k, steps = per_step.shape[:2]
        pick = np.random.default_rng(self.seed).integers(steps, size=k)
        return per_step[np.arange(k), pick]

    def to_dict(self) -> dict:
        return {**super().to_dict(), "seed": self.seed}

    @classmethod
    def from_dict(cls, state: dict) -> OneStepCalibrator:
        cal = super().from_dict(state)
        cal.seed = int(state["seed"])
        return cal


class _BoxFilterController(Controller):
    """Predict, grow the prediction by ``_radius(obs)`` (m/s, broadcastable to ``(batch, N, 2)``), filter."""

    def __init__(self, predictor: Predictor, safety_filter: SafetyFilter, dt: float, *, score, alpha):
        self.predictor = predictor
        self.filter = safety_filter
        self.dt = check_positive(dt, "dt")
        self.history = predictor.history
        self.score, self.alpha = score, check_alpha(alpha)

    def _radius(self, obs: Observation) -> np.ndarray:
        raise NotImplementedError

    def act(self, obs: Observation) -> Action:
        velocity = self.predictor.predict(obs.window)
        region = BoxRegion(obs.y + self.dt * velocity, self.dt * self._radius(obs))
        result = self.filter(obs.x, obs.u_ref, region)
        return Action(u=result.u, region=region, filter=result)


class StepIndexSPARC(_BoxFilterController):
    """SPARC with a per-step-index radius: region ``Y_t + dt * (v_hat + [-R_t, R_t])``, ``R_t`` of
    a :class:`StepIndexCalibrator` at ``obs.t``. Guarantee: the calibrator's (per step, each ``t``)."""

    name = "sparc_step_index"

    def __init__(self, predictor: Predictor, calibrator: StepIndexCalibrator, alpha: float,
                 safety_filter: SafetyFilter, dt: float):
        super().__init__(predictor, safety_filter, dt, score=calibrator.score, alpha=alpha)
        self.event = calibrator.event
        self.radii = calibrator.radius(self.alpha)  # (T, 2)

    def _radius(self, obs):
        if not 0 <= obs.t < len(self.radii):
            raise ConfigError(f"step index t must be in [0, {len(self.radii) - 1}] (the calibrated steps); got {obs.t}")
        return self.radii[obs.t]


def calibrated_controller(predictor: Predictor, calibrator: ConformalCalibrator, alpha: float,
                          safety_filter: SafetyFilter, dt: float) -> Controller:
    """The controller matching a calibrator's kind, named after it.

    :class:`StepIndexCalibrator` -> :class:`StepIndexSPARC` (``"sparc_step_index"``);
    :class:`OneStepCalibrator` -> SPARC named ``"sparc_one_step"``; a trajectory-level
    :class:`~sparc.conformal.ConformalCalibrator` -> SPARC (``"sparc"``); a
    :class:`DecoupledPredictor` with a trajectory-level calibrator -> :class:`DecoupledController`.
    """
    alpha = check_alpha(alpha)
    if isinstance(calibrator, StepIndexCalibrator):
        return StepIndexSPARC(predictor, calibrator, alpha, safety_filter, dt)
    if isinstance(calibrator, OneStepCalibrator):
        return SPARCController(predictor, calibrator.radius(alpha), safety_filter, dt, name="sparc_one_step",
                               score=calibrator.score, alpha=alpha, event=calibrator.event)
    if isinstance(predictor, DecoupledPredictor):
        return DecoupledController(predictor, calibrator, alpha, safety_filter, dt)
    return SPARCController.calibrated(predictor, calibrator, alpha, safety_filter, dt)


# ---------------------------------------------------------------------------------------- (e) ACI

def aci_radius(sorted_scores: np.ndarray, scales: np.ndarray | None, alpha_t: np.ndarray) -> np.ndarray:
    """Radius at level ``1 - alpha_t`` for each episode: ``(batch,) -> (batch, 2)`` (m/s).

    ``sorted_scores``: ascending calibration scores ``(n,)`` (joint, times ``scales``) or
    ``(n, 2)`` (paper, each column sorted). Rank ``k_t`` = :func:`sparc.conformal.conformal_rank`;
    ``k_t > n`` gives ``inf`` (the plane) and
    ``k_t <= 0`` gives 0 (the point prediction, which a continuous agent misses almost surely:
    ACI's empty set).

    >>> aci_radius(np.arange(1.0, 10.0), np.array([1.0, 2.0]), np.array([0.2, 0.05, 1.2])).tolist()
    [[8.0, 16.0], [inf, inf], [0.0, 0.0]]
    """
    n = sorted_scores.shape[0]
    k = conformal_rank(n, np.asarray(alpha_t, dtype=float))
    picked = sorted_scores[np.clip(k, 1, n) - 1]
    radius = picked[:, None] * scales if sorted_scores.ndim == 1 else picked
    radius = np.where((k > n)[:, None], np.inf, radius)
    return np.where((k <= 0)[:, None], 0.0, radius)


class ACIController(_BoxFilterController):
    """Adaptive conformal inference, run per episode from ``alpha_0 = alpha``.

    ``alpha_{t+1} = alpha_t + eta (alpha - miss_t)``, ``miss_t = 1[Y_{t+1} not in O_t]`` (read
    in :meth:`observe` from the agents' true next positions); the region at step ``t`` is
    SPARC's box with radius :func:`aci_radius` of ``calibrator``'s scores at ``alpha_t``
    (use per-step scores, e.g. :class:`OneStepCalibrator`, so that ``alpha_0`` starts at the
    right level). ``alpha_t`` restarts at every :meth:`reset`.

    Guarantee: a long-run time-average miss rate, not a per-episode coverage. For every episode
    and any agent behaviour, ``|mean_t miss_t - alpha| <= (max(alpha, 1 - alpha) + eta) / (eta T)``
    (Gibbs & Candes 2021, Prop. 4.1), which tends to 0 as ``T -> inf``; with 100-step episodes
    and ``eta = 0.05`` it is ``0.18`` at ``alpha = 0.15``. See :meth:`miss_rate_bound`.
    """

    name = "aci"

    def __init__(self, predictor: Predictor, calibrator: ConformalCalibrator, alpha: float,
                 safety_filter: SafetyFilter, dt: float, *, eta: float = 0.05):
        super().__init__(predictor, safety_filter, dt, score=calibrator.score, alpha=alpha)
        self.eta = check_positive(eta, "eta")
        if isinstance(calibrator, StepIndexCalibrator):
            raise ConfigTypeError("ACI needs one score per calibration trajectory (a trajectory-level or "
                                  "OneStepCalibrator); got a StepIndexCalibrator")
        if calibrator.scores is None:
            raise IncorrectOrderError("Incorrect method order: call conformalize before building an ACIController.")
        self.sorted_scores = np.sort(np.asarray(calibrator.scores, dtype=float), axis=0)
        self.scales = None if calibrator.score == "paper" else np.asarray(calibrator.scales, dtype=float)
        self.alpha_t: np.ndarray | None = None

    def miss_rate_bound(self, steps: int) -> float:
        """``(max(alpha, 1 - alpha) + eta) / (eta T)``: the per-episode bound on ``|mean miss - alpha|``."""
        return (max(self.alpha, 1 - self.alpha) + self.eta) / (self.eta * check_positive_int(steps, "steps"))

    def reset(self, batch: int) -> None:
        self.alpha_t = np.full(check_positive_int(batch, "batch"), self.alpha)

    def _radius(self, obs):
        if self.alpha_t is None or len(self.alpha_t) != len(obs.x):
            raise ConfigError(f"ACIController.reset(batch) must be called for this batch of {len(obs.x)} episodes "
                              f"before act; got state for {None if self.alpha_t is None else len(self.alpha_t)}")
        return aci_radius(self.sorted_scores, self.scales, self.alpha_t)[:, None, :]

    def observe(self, obs, action, y_next):
        miss = ~np.all(action.region.contains(y_next), axis=1)
        self.alpha_t = self.alpha_t + self.eta * (self.alpha - miss)

    def describe(self) -> dict:
        return {**super().describe(), "eta": self.eta}
