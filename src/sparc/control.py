"""Controllers: reference only ("Random" in the paper), vanilla CBF and SPARC.

A controller maps an :class:`Observation` of a batch of episodes to an :class:`Action`: the
control, the region it kept out of (if any) and the filter's diagnostics.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import NamedTuple

import numpy as np

from sparc._validation import as_array, check_alpha, check_positive
from sparc.conformal import ConformalCalibrator
from sparc.errors import ConfigError
from sparc.prediction import Predictor
from sparc.regions import BoxRegion, horizon_boxes
from sparc.safety import FilterResult, PathFilter, SafetyFilter

__all__ = ["Observation", "Action", "Controller", "ReferenceController", "SPARCController"]


class Observation(NamedTuple):
    """What a controller sees at step ``t``: states ``x: (batch, n)``, agents ``y: (batch, N, 2)``,
    the joint history window ``(batch, H, F)`` and the reference control ``u_ref: (batch, m)``;
    for agents that come and go (:mod:`sparc.tracks`), ``present: (batch, N)`` bool (None: every
    slot holds an agent; empty slots are NaN in ``y`` and the window) and ``age: (batch, N)``, the
    states each slot's agent has been seen for, this one included (0: empty; None with ``present``
    None: ``t + 1`` for every agent)."""

    t: int
    x: np.ndarray
    y: np.ndarray
    window: np.ndarray
    u_ref: np.ndarray
    present: np.ndarray | None = None
    age: np.ndarray | None = None


class Action(NamedTuple):
    """``u: (batch, m)``; the one-step region of each agent (or None); the filter's diagnostics;
    for multi-step regions, the boxes of every agent at the next ``k`` steps (centre
    ``(batch, N, k, 2)``, or None); for per-agent regions, each agent's history-length class
    ``(batch, N)`` (``0 .. C - 1``, -1 for an empty slot; :class:`sparc.conformal.AgentCalibrator`)."""

    u: np.ndarray
    region: BoxRegion | None = None
    filter: FilterResult | None = None
    horizon_region: BoxRegion | None = None
    agent_class: np.ndarray | None = None


class Controller(ABC):
    """A batched feedback controller with a display ``name`` and the ``history`` it needs; for a
    calibrated one, its ``score``, ``alpha`` and the coverage ``event`` its calibration bounds
    (:class:`sparc.metrics.ControllerMetrics`)."""

    name: str = "controller"
    score: str | None = None
    alpha: float | None = None
    event: str | None = None
    history: int = 1
    #: True if the action on any subset of the batch's rows is those rows of the action on the
    #: whole batch (no state across episodes or steps, nothing read from ``obs.t`` per row): the
    #: simulator then stops computing it for episodes whose results are final
    #: (:func:`sparc.simulation.simulate`). A subclass is False unless its own body says True.
    rows_independent: bool = False

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "rows_independent" not in cls.__dict__:  # not inherited: a subclass may keep state
            cls.rows_independent = False

    def reset(self, batch: int) -> None:
        """Start ``batch`` new episodes (called at the start of every shard); stateless by default."""

    @abstractmethod
    def act(self, obs: Observation) -> Action:
        """Control for every episode in the batch."""

    def observe(self, obs: Observation, action: Action, y_next: np.ndarray) -> None:
        """Learn from the agents' realised next positions ``y_next: (batch, N, 2)`` (e.g. adaptive
        conformal inference); a no-op by default."""

    def describe(self) -> dict:
        """Identity of the controller for results tables."""
        return {"name": self.name, "score": self.score, "alpha": self.alpha, "event": self.event}


class ReferenceController(Controller):
    """Apply the reference control unchanged (the paper's "Random" row)."""

    name = "reference"
    rows_independent = True

    def act(self, obs):
        return Action(u=obs.u_ref)


class SPARCController(Controller):
    """SPARC: predict, grow the prediction by the conformal radius, filter ``u_ref``.

    Region for agent ``i`` at horizon ``j`` (``j = 1`` for the paper's one-step regions):
    ``Y_t + j dt (v_hat_j + [-R_j, R_j])``, with ``v_hat = predictor(Z window)`` and radius ``R``
    of shape ``(2,)`` or, for a :class:`sparc.prediction.HorizonPredictor`, ``(k, 2)`` (m/s); for
    a :class:`sparc.prediction.PerAgentPredictor` (agents that come and go), ``(H, k, 2)``: agent
    ``i`` seen for ``a`` states gets ``R[min(a, H) - 1]``, and only the agents present are kept
    out of (:class:`sparc.conformal.AgentCalibrator`). The
    filter (the CBF-QP :class:`sparc.safety.SafetyFilter`, or :class:`sparc.safety.PathFilter`,
    which is told that box ``j`` holds its agent ``j dt`` ahead) keeps out of every box;
    ``action.region`` is the one-step box (for coverage). ``R = 0`` is the vanilla CBF on the
    point prediction. ``event``: the coverage event ``radius``'s calibration bounds (``calibrated``
    takes the calibrator's).
    """

    rows_independent = True  # a Predictor maps each window alone, the filters solve each row alone

    def __init__(self, predictor: Predictor, radius, safety_filter: SafetyFilter | PathFilter, dt: float, *,
                 name: str = "sparc", score: str | None = None, alpha: float | None = None,
                 event: str | None = None):
        self.predictor = predictor
        horizon = getattr(predictor, "horizon", 1)
        radius = as_array(radius, "radius", finite=False)
        self.per_agent = getattr(predictor, "per_agent", False)
        if self.per_agent:
            shape = (predictor.classes, horizon, 2)
            if radius.shape != shape:
                raise ConfigError(f"radius must have shape (history lengths, horizon, 2) = {shape} for a per-agent "
                                  f"predictor (one radius per history length); got {radius.shape}")
        elif radius.shape not in ((2,), (horizon, 2)):
            raise ConfigError(f"radius must have shape (2,) or (horizon, 2) = ({horizon}, 2); got {radius.shape}")
        self.radius = radius if self.per_agent else radius.reshape(-1, 2)
        if np.any(np.isnan(self.radius)) or np.any(self.radius < 0):
            raise ConfigError(f"radius must be >= 0 (inf allowed); got {self.radius}")
        self.horizon = self.radius.shape[-2]
        self.filter = safety_filter
        self.dt = check_positive(dt, "dt")
        self.history = predictor.history
        self.name, self.score, self.alpha, self.event = name, score, alpha, event
        self._lead = self.dt * np.arange(1, self.horizon + 1)  # (k,): box j holds its agent j dt ahead

    @classmethod
    def calibrated(cls, predictor: Predictor, calibrator: ConformalCalibrator, alpha: float,
                   safety_filter: SafetyFilter | PathFilter, dt: float, *, name: str = "sparc") -> "SPARCController":
        """SPARC(alpha) with the radius of a conformalized calibrator."""
        alpha = check_alpha(alpha)
        return cls(predictor, calibrator.radius(alpha), safety_filter, dt, name=name, score=calibrator.score,
                   alpha=alpha, event=calibrator.event)

    @classmethod
    def vanilla(cls, predictor: Predictor, safety_filter: SafetyFilter, dt: float) -> "SPARCController":
        """The vanilla CBF: the one-step point prediction as obstacle (``R = 0``)."""
        return cls(predictor, np.zeros(2), safety_filter, dt, name="vanilla_cbf")

    def act(self, obs):
        if self.per_agent:
            return self._act_per_agent(obs)
        if obs.present is not None and not obs.present.all():
            raise ConfigError(f"{type(self.predictor).__name__} forecasts a fixed set of N agents jointly and cannot "
                              "forecast a changing set (some slots are empty at this step); use a per-agent predictor "
                              "(sparc.prediction.PerAgentPredictor, e.g. around sparc.coupled.CoupledPredictor)")
        if self.horizon == 1:
            region = BoxRegion(obs.y + self.dt * self.predictor.predict(obs.window), self.dt * self.radius[0])
            result = self.filter(obs.x, obs.u_ref, region, lead_time=np.full(obs.y.shape[1], self.dt))
            return Action(u=result.u, region=region, filter=result)
        region = horizon_boxes(obs.y, self.predictor.predict_horizon(obs.window), self.dt, self.radius)
        centre, half = region.centre, region.half_width  # (batch, N, k, 2), (k, 2)
        batch, agents = centre.shape[:2]
        boxes = BoxRegion(centre.reshape(batch, agents * self.horizon, 2), np.tile(half, (agents, 1)))
        result = self.filter(obs.x, obs.u_ref, boxes, lead_time=np.tile(self._lead, agents))
        return Action(u=result.u, region=BoxRegion(centre[:, :, 0], half[0]), filter=result, horizon_region=region)

    def _act_per_agent(self, obs):
        """The regions of the agents present, each by its history length (class docstring)."""
        batch, agents = obs.y.shape[:2]
        age = np.full((batch, agents), obs.t + 1) if obs.age is None else obs.age
        present = age > 0
        velocity = self.predictor.predict_agents(obs.window, age)  # (batch, N, k, 2), NaN where empty
        region = horizon_boxes(obs.y, velocity, self.dt, np.zeros((self.horizon, 2)))
        classes = np.clip(np.minimum(age, self.radius.shape[0]) - 1, 0, None)
        half = self._lead[:, None] * self.radius[classes]  # (batch, N, k, 2): j dt R_j of each agent's class
        region = BoxRegion(region.centre, half)
        k = self.horizon
        boxes = BoxRegion(region.centre.reshape(batch, agents * k, 2), half.reshape(batch, agents * k, 2))
        result = self.filter(obs.x, obs.u_ref, boxes, lead_time=np.tile(self._lead, agents),
                             present=np.repeat(present, k, axis=1))
        return Action(u=result.u, region=BoxRegion(region.centre[:, :, 0], half[:, :, 0]), filter=result,
                      horizon_region=region,  # k = 1 too: the per-agent event is counted on it
                      agent_class=np.where(present, classes, -1))
