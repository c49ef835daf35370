"""One path from a scenario to a fitted SPARC: collect, split by trajectory, train, calibrate.

:func:`fit` returns a :class:`FittedSPARC` (the predictor, its calibrators for every score, and
the descriptions of what they were made for), which saves and loads as one checksummed file and
builds the controller for any score and ``alpha`` (here at tiny sizes; the defaults are the
study's)::

    >>> import tempfile
    >>> from pathlib import Path
    >>> from sparc.mlp import TrainConfig
    >>> from sparc.models import CrosswalkScenario
    >>> from sparc.safety import SafetyFilter
    >>> scenario = CrosswalkScenario()
    >>> config = FitConfig(train_trajectories=20, val_trajectories=5, cal_trajectories=30, horizon=3,
    ...                    train=TrainConfig(epochs=1))
    >>> fitted = fit(scenario, config)
    >>> sorted(fitted.calibrators)
    ['horizon', 'horizon_agent', 'horizon_pooled', 'joint', 'paper']
    >>> cbf = SafetyFilter(system=scenario.system, d_safe=scenario.d_safe)
    >>> controller = fitted.controller("joint", 0.2, cbf)  # dt from the fit
    >>> controller.dt == fitted.dt == scenario.dt
    True
    >>> path = fitted.save(Path(tempfile.mkdtemp()) / "fitted.sparc")

Closed-loop calibration (:func:`recalibrate_closed_loop`, or ``fit(..., deploy=[(score, alpha,
safety_filter, ClosedLoopConfig())])``) recalibrates a score on rollouts of the deployed
controller until the radius settles and certifies it on fresh rollouts; the fit with that
result (:meth:`FittedSPARC.with_closed_loop`) builds that controller with the closed-loop radius::

    >>> result = recalibrate_closed_loop(fitted, scenario, cbf, "joint", 0.2,
    ...                                  ClosedLoopConfig(trajectories=30, certify_trajectories=30))
    >>> result.radius.shape, result.certificate.episodes
    ((2,), 30)
    >>> fitted = fitted.with_closed_loop(result)

Training samples are windows of ``H`` joint states and, for each of the next ``k`` steps, the
mean velocity ``(Y_{t+j} - Y_t) / (j dt)``, ``j = 1..k`` (targets ``(samples, N k, 2)``); steps
after an episode has finished are left out of training and count zero in calibration.
"""

from __future__ import annotations

import copy
import dataclasses
import io
import json
import logging
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sparc._io import describe, differences, digest, jsonable, read_checked, sources_digest, write_checked
from sparc._validation import check_alpha, check_choice, check_positive, check_positive_int
from sparc.closed_loop import Certificate, ClosedLoopConfig, RecalibrationResult, certify, recalibrate
from sparc.conformal import SCORES, AgentCalibrator, ConformalCalibrator, HorizonCalibrator, calibrator_from_dict
from sparc.control import SPARCController
from sparc.data import TrajectoryDataset, agent_samples, collect, residual_rms, residuals
from sparc.errors import ConfigError, FileFormatError
from sparc.mlp import MLPPredictor, TrainConfig, train_mlp
from sparc.prediction import ConstantVelocity, HorizonPredictor, PerAgentPredictor, Predictor
from sparc.safety import PathFilter, SafetyFilter
from sparc.scenarios import Scenario

__all__ = [
    "ClosedLoopConfig",
    "FitConfig",
    "FittedSPARC",
    "POOLED",
    "calibrate",
    "collect_data",
    "collect_splits",
    "filter_key",
    "fit",
    "recalibrate_closed_loop",
    "stage_seeds",
    "training_samples",
]

log = logging.getLogger("sparc")

FITTED_VERSION = 4  # 4: per-agent predictors (FitConfig.predictor) and the "agent" calibration
#: the name, in a fit, of the length-weighted ``"horizon_agent"`` calibration (the pooled (step,
#: agent) event; :class:`sparc.conformal.HorizonCalibrator` ``weighting="length"``)
POOLED = "horizon_pooled"
STAGES = ("collect", "split", "train", "evaluate", "calibrate")
#: a fit's splits of whole trajectories (:attr:`FitConfig.sizes`)
SPLITS = ("train", "val", "cal")
#: :attr:`FitConfig.predictor`'s choices
PREDICTORS = ("mlp", "coupled", "vehicle_free", "constant_velocity")


def stage_seeds(seed: int) -> dict[str, int]:
    """Independent seeds of every stage of a run, from one ``seed``: ``collect``, ``split``,
    ``train``, ``evaluate`` and ``calibrate`` (the ``"horizon_agent"`` score's draws of one step
    and one agent per calibration trajectory)."""
    values = np.random.SeedSequence(check_positive_int(seed, "seed", minimum=0)).generate_state(len(STAGES))
    return {n: int(v) for n, v in zip(STAGES, values)}


@dataclass(frozen=True, kw_only=True)
class FitConfig:
    """Sizes (whole trajectories) and settings of :func:`fit`.

    ``history``: joint states per window (``H``); ``horizon``: steps ahead predicted and
    calibrated (``k``; ``k > 1`` adds the multi-step scores of :class:`HorizonCalibrator`);
    ``seed``: the run's one seed, split into every stage's (:func:`stage_seeds`).

    ``predictor``: ``"mlp"``, the paper's joint MLP over a fixed set of ``N`` agents (``train``
    its recipe); or, per agent, for agents that come and go (:class:`PerAgentPredictor`, the
    ``"agent"`` calibration per history length, :class:`sparc.conformal.AgentCalibrator`):
    ``"coupled"``, :class:`sparc.coupled.CoupledPredictor` with its vehicle-free fallback
    (:func:`sparc.coupled.fit_gated`; ``coupled`` overrides fields of its
    :class:`sparc.coupled.CoupledConfig`, whose seed is the train stage's), ``"vehicle_free"``,
    that fallback alone (the decoupled forecaster: it never sees the system), or
    ``"constant_velocity"`` (no model).
    """

    train_trajectories: int = 2_000
    val_trajectories: int = 200
    cal_trajectories: int = 1_000
    history: int = 5
    horizon: int = 1
    train: TrainConfig = field(default_factory=lambda: TrainConfig(epochs=20))
    seed: int = 0
    predictor: str = "mlp"
    coupled: dict = field(default_factory=dict)

    def __post_init__(self):
        for name in ("train_trajectories", "val_trajectories", "cal_trajectories", "history", "horizon"):
            check_positive_int(getattr(self, name), f"FitConfig.{name}")
        check_positive_int(self.seed, "FitConfig.seed", minimum=0)
        if not isinstance(self.train, TrainConfig):
            raise ConfigError(f"FitConfig.train must be a sparc.mlp.TrainConfig; got {type(self.train).__name__}")
        check_choice(self.predictor, "FitConfig.predictor", PREDICTORS)
        if not isinstance(self.coupled, dict) or {"vehicle", "seed"} & set(self.coupled):
            raise ConfigError(f"FitConfig.coupled must be a dict of sparc.coupled.CoupledConfig fields other than "
                              f"vehicle and seed (both models are trained, from the run's seed); got {self.coupled!r}")
        if self.predictor in ("coupled", "vehicle_free") and self.history < 2:
            raise ConfigError(f"FitConfig.history must be >= 2 for the {self.predictor} predictor; got {self.history}")

    @property
    def per_agent(self) -> bool:
        """The predictor forecasts each agent alone (agents may come and go)."""
        return self.predictor != "mlp"

    @property
    def sizes(self) -> dict[str, int]:
        """Trajectories of each split: ``{"train": .., "val": .., "cal": ..}``."""
        return {"train": self.train_trajectories, "val": self.val_trajectories, "cal": self.cal_trajectories}

    @property
    def scores(self) -> tuple[str, ...]:
        """The calibrations made: the paper's and the joint one-step scores, and for ``horizon >
        1`` the two multi-step scores and the length-weighted ``"horizon_agent"`` (:data:`POOLED`);
        for a per-agent predictor, ``"agent"`` and ``"agent_episode"``
        (:class:`sparc.conformal.AgentCalibrator`)."""
        if self.per_agent:
            return AgentCalibrator.SCORES
        return SCORES + (HorizonCalibrator.SCORES + (POOLED,) if self.horizon > 1 else ())

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def filter_key(safety_filter) -> str:
    """A short digest of ``safety_filter``'s full description (:func:`sparc._io.describe`: its
    class, parameters and system), which keys a closed-loop calibration: another filter, another
    closed loop."""
    return digest(describe(safety_filter))[:16]


@dataclass
class FittedSPARC:
    """A trained predictor with its conformalized calibrators, and what they were made for.

    ``calibrators``: name (:attr:`FitConfig.scores`) -> conformalized calibrator; ``scenario``: the
    description (:meth:`Scenario.to_dict`) of the scenario fitted for, ``collection`` of the one
    its data were rolled out in (None: the same); ``dt``: its control period (s), which the
    predictor's velocities and the radii are per; ``training``: the loss curves; ``timings``:
    seconds per stage; ``closed_loop``: ``(score, alpha, filter_key(filter))`` -> the closed-loop
    calibration of that controller (:meth:`with_closed_loop`; its radius replaces the open-loop
    one in :meth:`controller`); ``sources``: the digest of the library's sources that made it
    (:func:`sparc._io.sources_digest`); ``shift``: where it was loaded for another scenario
    (:meth:`load` with ``allow_shift``), the ``(key, fitted, deployed)`` differences, else empty.
    """

    predictor: Predictor
    calibrators: dict[str, ConformalCalibrator]
    scenario: dict
    config: FitConfig
    dt: float
    collection: dict | None = None
    training: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    closed_loop: dict = field(default_factory=dict)
    sources: str | None = field(default_factory=sources_digest)
    shift: list = field(default_factory=list)

    def __post_init__(self):
        self.dt = check_positive(self.dt, "FittedSPARC.dt")

    def controller(self, score: str, alpha: float, safety_filter: SafetyFilter | PathFilter, dt: float | None = None,
                   *, name: str = "sparc", open_loop: bool = False) -> SPARCController:
        """SPARC(alpha) on the calibration ``score``, at the fit's ``dt``: with the closed-loop radius
        if :meth:`with_closed_loop` added one for ``(score, alpha, safety_filter)`` (unless
        ``open_loop``). ``dt`` need not be given; one that differs from the fit's is refused (the
        predictor and the radii are per step of the fit's period: refit for another)."""
        if score not in self.calibrators:
            raise ConfigError(f"unknown score {score!r}; this fit calibrated {sorted(self.calibrators)}")
        alpha = check_alpha(alpha)
        if dt is not None and check_positive(dt, "dt") != self.dt:
            raise ConfigError(f"dt={dt!r} differs from the fit's dt={self.dt!r} s (its predictor and radii are per "
                              "step of that period); refit SPARC for the new control period")
        calibrator = self.calibrators[score]
        closed = None if open_loop else self.closed_loop.get((score, alpha, filter_key(safety_filter)))
        if closed is None:
            return SPARCController(self.predictor, calibrator.radius(alpha), safety_filter, self.dt, name=name,
                                   score=score, alpha=alpha, event=calibrator.event)
        if closed.radius is None:
            raise ConfigError(f"the closed-loop calibration of {score!r} at alpha={alpha:g} with this filter found no "
                              "verified radius (it did not converge); recalibrate with more iterations or "
                              "trajectories, or pass open_loop=True for the open-loop radius")
        return SPARCController(self.predictor, closed.radius, safety_filter, self.dt, name=name, score=score,
                               alpha=alpha, event=closed.calibrator.event)

    def with_closed_loop(self, result: RecalibrationResult) -> FittedSPARC:
        """A copy that deploys ``result`` (of :func:`recalibrate_closed_loop`) for the score, alpha
        and filter it was made for, replacing any earlier one for them; its time is added to
        ``timings["closed_loop"]``."""
        deployment = result.deployment
        if deployment is None or set(deployment) < {"score", "alpha", "filter_key"}:
            raise ConfigError("result must come from sparc.pipeline.recalibrate_closed_loop (it names the score, alpha "
                              f"and filter it deploys); got deployment {deployment!r}")
        if deployment["score"] not in self.calibrators:
            raise ConfigError(f"result is for score {deployment['score']!r}; this fit calibrated "
                              f"{sorted(self.calibrators)}")
        key = (deployment["score"], float(deployment["alpha"]), deployment["filter_key"])
        timings = {**self.timings, "closed_loop": self.timings.get("closed_loop", 0.0) + result.seconds}
        return dataclasses.replace(self, closed_loop={**self.closed_loop, key: result}, timings=timings)

    def save(self, path) -> Path:
        """One checksummed file (written atomically): weights, standardisation, calibration scores,
        the closed-loop calibrations, and the scenario, config and training they came from."""
        import torch

        kind, state, weights = _predictor_state(self.predictor)
        meta = {"kind": kind, "predictor": state, "horizon": getattr(self.predictor, "horizon", 1), "dt": self.dt,
                "calibrators": {k: c.to_dict() for k, c in self.calibrators.items()},
                "scenario": self.scenario, "collection": self.collection, "config": self.config.to_dict(),
                "training": self.training, "timings": self.timings, "sources": self.sources,
                "closed_loop": [{"key": list(k), "event": r.calibrator.event, "result": r.to_dict()}
                                for k, r in self.closed_loop.items()]}
        buf = io.BytesIO()
        torch.save({"meta": json.dumps(jsonable(meta)), "weights": weights}, buf)
        return write_checked(path, "fitted", FITTED_VERSION, buf.getvalue())

    @classmethod
    def load(cls, path, *, scenario: Scenario | None = None, allow_shift: bool = False) -> FittedSPARC:
        """Read :meth:`save`'s file. With ``scenario``, a fit made for another one is refused
        (naming every differing key), unless ``allow_shift``: then it loads, warns, and records the
        differences in ``shift`` (deploying a fit in a changed world, as a shift study does)."""
        import pickle

        import torch

        payload = read_checked(path, "fitted", FITTED_VERSION)
        try:
            blob = torch.load(io.BytesIO(payload), weights_only=True)
            meta = json.loads(blob["meta"])
            weights = blob["weights"]
        except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, TypeError, KeyError) as exc:
            raise FileFormatError(f"{path} has a valid checksum but its content is not a fit: {exc}") from None
        missing = [k for k in ("kind", "predictor", "horizon", "dt", "calibrators", "scenario", "collection", "config",
                               "training", "timings", "closed_loop") if not isinstance(meta, dict) or k not in meta]
        if missing:
            raise FileFormatError(f"{path} is not a complete fit: its metadata lacks {', '.join(missing)}")
        shift = []
        if scenario is not None and meta["scenario"] != jsonable(scenario.to_dict()):
            shift = differences(meta["scenario"], jsonable(scenario.to_dict()))
            diffs = "; ".join(f"{k}: stored {a!r} vs given {b!r}" for k, a, b in shift)
            if not allow_shift:
                raise FileFormatError(f"{path} was fitted for another scenario ({diffs}); pass allow_shift=True to "
                                      "deploy it there anyway")
            warnings.warn(f"{path} was fitted for another scenario; deployed anyway (allow_shift): {diffs}",
                          stacklevel=2)
        try:
            predictor = _predictor_from(meta["kind"], meta["predictor"], weights, meta["horizon"])
            calibrators = {k: calibrator_from_dict(state) for k, state in meta["calibrators"].items()}
            config = meta["config"]
            train = {**config["train"], "hidden": tuple(config["train"]["hidden"])}
            config = FitConfig(**{**config, "train": TrainConfig(**train)})
            closed = {(item["key"][0], float(item["key"][1]), item["key"][2]):
                      _stored_recalibration(item, calibrators) for item in meta["closed_loop"]}
        except (KeyError, TypeError, RuntimeError) as exc:
            raise FileFormatError(f"{path} holds a malformed fit ({type(exc).__name__}: {exc})") from None
        return cls(predictor, calibrators, meta["scenario"], config, meta["dt"], meta["collection"], meta["training"],
                   meta["timings"], closed, sources=meta.get("sources"), shift=shift)


def _predictor_state(predictor) -> tuple[str, dict, dict]:
    """``(kind, JSON-ready state, weights)`` of a fit's predictor, for :meth:`FittedSPARC.save`."""
    if getattr(predictor, "per_agent", False):
        model = predictor.model
        if isinstance(model, ConstantVelocity):
            return "constant_velocity", {"horizon": model.horizon, "dt": model.dt}, {}
        state, weights = model.state()
        return "coupled", state, weights
    base = getattr(predictor, "base", predictor)
    return "mlp", base.state(), base.network.state_dict()


def _predictor_from(kind: str, state: dict, weights: dict, horizon: int):
    """Inverse of :func:`_predictor_state`."""
    if kind == "constant_velocity":
        return PerAgentPredictor(ConstantVelocity(state["horizon"], state["dt"]))
    if kind == "coupled":
        from sparc.coupled import CoupledPredictor

        return PerAgentPredictor(CoupledPredictor.from_state(state, weights))
    if kind != "mlp":
        raise KeyError(f"unknown predictor kind {kind!r}")
    base = MLPPredictor(**state)
    base.network.load_state_dict(weights)
    base.network.eval()
    return base if horizon == 1 else HorizonPredictor(base, horizon)


def _stored_recalibration(item: dict, calibrators: dict) -> RecalibrationResult:
    """A loaded closed-loop calibration: its radii, changes, checks and certificate as stored (the
    iterations' scores are not kept; the calibrator is the open-loop one with the stored event)."""
    r = item["result"]
    cal = copy.copy(calibrators[item["key"][0]])
    if item["event"] == "horizon_pooled":  # the length-weighted horizon_agent calibration
        cal.weighting = "length"
    certificate = None
    if r["certificate"] is not None:
        stored = {k: v for k, v in r["certificate"].items() if k != "holds"}
        certificate = Certificate(**{**stored, "interval": tuple(stored["interval"])})
    return RecalibrationResult(cal, [np.asarray(x) for x in r["radii"]], [np.asarray(x) for x in r["images"]],
                               r["changes"], r["spreads"], r["converged"], r["cycle"],
                               None if r["radius"] is None else np.asarray(r["radius"]), r["eps"],
                               [{**c, "radius": np.asarray(c["radius"]), "image": np.asarray(c["image"])}
                                for c in r["checks"]], certificate, r["seconds"], r["deployment"])


def collect_data(scenario: Scenario, config: FitConfig, *, collection: Scenario | None = None, executor=None,
                 progress: bool = False) -> TrajectoryDataset:
    """The collect stage: the ``sum(config.sizes.values())`` whole trajectories of a fit, rolled out
    in ``collection`` (default ``scenario``) under the reference control (seed: :func:`stage_seeds`)."""
    total = sum(config.sizes.values())
    log.info("collecting %d joint trajectories", total)
    return collect(collection or scenario, total, seed=stage_seeds(config.seed)["collect"], progress=progress,
                   executor=executor)


def collect_splits(scenario: Scenario | None, config: FitConfig, *, collection: Scenario | None = None,
                   data: TrajectoryDataset | dict | None = None, executor=None,
                   progress: bool = False) -> dict[str, TrajectoryDataset]:
    """``config``'s training, validation and calibration sets of whole trajectories, split by
    trajectory (seed: :func:`stage_seeds`) from ``data``, by default :func:`collect_data`'s; or
    ``data`` already split, ``{"train", "val", "cal"}`` (recordings split by clip,
    :func:`sparc.recorded.fit_splits`), as given."""
    if isinstance(data, dict):
        if set(data) != set(SPLITS) or not all(isinstance(v, TrajectoryDataset) for v in data.values()):
            raise ConfigError(f"data split in advance must map {', '.join(SPLITS)} to TrajectoryDatasets; got "
                              f"{ {k: type(v).__name__ for k, v in data.items()} }")
        dts = {k: v.dt for k, v in data.items()}
        if len(set(dts.values())) > 1:
            raise ConfigError(f"the splits' dt must agree; got {dts}")
        return {k: data[k] for k in SPLITS}
    if data is None:
        data = collect_data(scenario, config, collection=collection, executor=executor, progress=progress)
    return data.split(config.sizes, seed=stage_seeds(config.seed)["split"])


def training_samples(part: TrajectoryDataset, history: int, horizon: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The samples of every step before its episode ended: windows ``(S, H, F)`` (float32) and
    the mean velocities over the next ``j = 1..k`` steps as ``N k`` outputs, ``(S, N k, 2)``."""
    x = y = None
    at = 0  # a piece of the split at a time: its windows and targets, then the live ones kept
    for _, piece in part.chunks():
        windows, targets = piece.horizon_windows(history, horizon)
        keep = piece.trajectories.valid()[:, :windows.shape[1]].reshape(-1)
        if x is None:  # as many samples as the split's live steps
            total = int(part.trajectories.valid()[:, :windows.shape[1]].sum())
            x = np.empty((total,) + windows.shape[2:], np.float32)
            y = np.empty((total, targets.shape[2] * targets.shape[3], 2))
        n = int(keep.sum())
        x[at:at + n] = windows.reshape(-1, *windows.shape[2:])[keep]
        y[at:at + n] = targets.reshape(len(keep), -1, 2)[keep]
        at += n
    return x, y


def calibrate(predictor: Predictor, train: TrajectoryDataset, cal: TrajectoryDataset, *, horizon: int = 1,
              seed: int = 0) -> dict[str, ConformalCalibrator]:
    """Every score of :attr:`FitConfig.scores`: scales fitted on ``train``'s residuals,
    conformalized on ``cal``'s (whole trajectories). The one-step scores (``"paper"``,
    ``"joint"``) take the one-step errors of every step, whatever ``horizon``, since their regions
    are applied at every step; the multi-step ones the ``k``-step errors of every window, with the
    episodes' lengths (``"horizon_agent"``'s draws from ``seed``; :data:`POOLED` is
    ``"horizon_agent"`` length-weighted, for the pooled (step, agent) event)."""
    rms = residual_rms(predictor, train, one_step=True)  # the training split fixes the scales only
    out = {s: ConformalCalibrator(s).fit_scales(rms) for s in SCORES}
    if horizon > 1:
        rms = residual_rms(predictor, train)
        out.update({s: HorizonCalibrator(s, seed=seed).fit_scales(rms) for s in HorizonCalibrator.SCORES})
        out[POOLED] = HorizonCalibrator("horizon_agent", seed=seed, weighting="length").fit_scales(rms)
    one_step = residuals(predictor, cal, one_step=True)  # every step the one-step regions are applied at
    for score in SCORES:
        out[score].conformalize(one_step)
    del one_step
    if horizon > 1:
        cal_res = residuals(predictor, cal)
        for score in HorizonCalibrator.SCORES + (POOLED,):
            out[score].conformalize(cal_res, cal.trajectories.length)
    return out


def fit(scenario: Scenario | None, config: FitConfig = FitConfig(), *, collection: Scenario | None = None,
        data: TrajectoryDataset | None = None, deploy=(), executor=None, progress: bool = False) -> FittedSPARC:
    """Collect, split by trajectory, train and calibrate SPARC for ``scenario``.

    The data are rolled out in ``collection`` (default ``scenario``; e.g. reference speeds drawn
    for data, a fixed one for deployment) under the reference control, or given as ``data``
    (whole trajectories of ``scenario``; ``scenario=None`` for data SPARC did not simulate, e.g. a
    third-party simulator's rollouts or recordings: the fit is then described by ``data.scenario``),
    or as ``data = {"train", "val", "cal"}`` already split (recordings, by clip). Every
    random stage draws from :func:`stage_seeds` of ``config.seed``. Every ``(score, alpha,
    safety_filter, closed_loop_config)`` of ``deploy`` is then calibrated in closed loop in
    ``scenario`` (:func:`recalibrate_closed_loop`) and added to the fit (:meth:`FittedSPARC.with_closed_loop`).
    """
    if not isinstance(config, FitConfig):
        raise ConfigError(f"config must be a sparc.pipeline.FitConfig; got {type(config).__name__}")
    deploy = list(deploy)
    for entry in deploy:
        if not isinstance(entry, tuple) or len(entry) != 4 or not isinstance(entry[3], ClosedLoopConfig):
            raise ConfigError("each deploy entry must be (score, alpha, safety_filter, ClosedLoopConfig); got "
                              f"{entry!r}")
    if scenario is None and (data is None or deploy):
        raise ConfigError("fit needs a scenario to collect data or to calibrate in closed loop; scenario=None "
                          f"takes data= and no deploy= (got data={'given' if data is not None else None}, "
                          f"{len(deploy)} controllers to deploy)")
    seeds, timings = stage_seeds(config.seed), {}
    start = time.perf_counter()
    parts = collect_splits(scenario, config, collection=collection, data=data, executor=executor, progress=progress)
    dt = parts["train"].dt
    if scenario is not None and scenario.dt != dt:
        raise ConfigError(f"the data's dt={dt!r} s differs from the scenario's dt={scenario.dt!r} s")
    timings["collect"] = time.perf_counter() - start

    start = time.perf_counter()
    if config.per_agent:
        predictor, training = _train_per_agent(parts, config, dt, seeds["train"])
    else:
        if np.isnan(parts["train"].trajectories.agent_position).any():
            raise ConfigError("the paper's joint MLP (FitConfig.predictor='mlp') forecasts a fixed set of N agents and "
                              "cannot learn from data in which agents come and go (empty slots); use "
                              "FitConfig(predictor='coupled') or 'constant_velocity', per agent")
        x, y = training_samples(parts["train"], config.history, config.horizon)
        xv, yv = training_samples(parts["val"], config.history, config.horizon)
        log.info("training on %d samples for %d epochs", len(x), config.train.epochs)
        base, result = train_mlp(x, y, config.train, seed=seeds["train"], val_inputs=xv, val_targets=yv,
                                 progress=progress)
        del x, y, xv, yv  # several GB with many agents and a long horizon
        predictor, training = base if config.horizon == 1 else HorizonPredictor(base, config.horizon), result.to_dict()
    timings["train"] = time.perf_counter() - start

    start = time.perf_counter()
    if config.per_agent:
        calibrators = _calibrate_per_agent(predictor, parts["train"], parts["cal"], seeds["calibrate"])
    else:
        calibrators = calibrate(predictor, parts["train"], parts["cal"], horizon=config.horizon,
                                seed=seeds["calibrate"])
    timings["calibrate"] = time.perf_counter() - start
    described = parts["train"].scenario if scenario is None else scenario.to_dict()
    fitted = FittedSPARC(predictor, calibrators, described, config,
                         dt, None if collection is None else collection.to_dict(), training, timings)
    for score, alpha, safety_filter, closed_loop in deploy:
        fitted = fitted.with_closed_loop(recalibrate_closed_loop(fitted, scenario, safety_filter, score, alpha,
                                                                 closed_loop, executor=executor))
    return fitted


def _calibrate_per_agent(predictor: PerAgentPredictor, train: TrajectoryDataset, cal: TrajectoryDataset,
                         seed: int) -> dict[str, AgentCalibrator]:
    """Both per-agent scores (:class:`sparc.conformal.AgentCalibrator`), scales from ``train``'s
    errors, conformalized on ``cal``'s (``"agent"``'s draws from ``seed``)."""
    scales = AgentCalibrator(predictor.classes, score="agent_episode").fit(residuals(predictor, train)).scales
    cal_res = residuals(predictor, cal)
    out = {}
    for score in AgentCalibrator.SCORES:
        out[score] = AgentCalibrator(predictor.classes, score=score, seed=seed)
        out[score].scales = scales
        out[score].conformalize(cal_res)
    return out


def _train_per_agent(parts: dict, config: FitConfig, dt: float, seed: int) -> tuple[PerAgentPredictor, dict]:
    """The per-agent predictor of ``config.predictor`` (:class:`FitConfig`) and its training record:
    the coupled model and its fallback (or the fallback alone, ``"vehicle_free"``) trained on
    every agent of the training split seen for ``history`` states and the next ``horizon`` steps,
    stopped early and gated on the validation split's."""
    if config.predictor == "constant_velocity":
        return PerAgentPredictor(ConstantVelocity(config.horizon, dt)), {}
    from sparc.coupled import CoupledConfig, fit_coupled, fit_gated

    train = agent_samples(parts["train"], config.history, config.horizon)
    val = agent_samples(parts["val"], config.history, config.horizon)
    log.info("training the %s predictor on %d agent samples", config.predictor, len(train[2]))
    coupled = CoupledConfig(**{**config.coupled, "seed": seed % 2 ** 31})
    if config.predictor == "vehicle_free":
        model, report = fit_coupled(*train, val, dt=dt, config=dataclasses.replace(coupled, vehicle=False))
        return PerAgentPredictor(model), {"vehicle_free": report.to_dict(), "gate": None}
    model, training = fit_gated(train, val, dt=dt, config=coupled)
    return PerAgentPredictor(model), training


def recalibrate_closed_loop(fitted: FittedSPARC, scenario: Scenario, safety_filter: SafetyFilter | PathFilter,
                            score: str, alpha: float, config: ClosedLoopConfig = ClosedLoopConfig(), *,
                            name: str = "sparc", controller_factory=None, certify_result: bool = True,
                            executor=None) -> RecalibrationResult:
    """Calibrate ``fitted``'s ``score`` at ``alpha`` on rollouts of the deployed controller in
    ``scenario`` until the radius settles (:func:`sparc.closed_loop.recalibrate`), then certify
    it on ``config.certify_trajectories`` fresh rollouts (:func:`sparc.closed_loop.certify`).

    The controller is SPARC with ``safety_filter`` (or ``controller_factory(radius)``). Returns the
    result (iterations, radii, convergence, certificate, time, and the deployment it was made
    for); ``fitted`` is not changed: ``fitted.with_closed_loop(result)`` deploys it.
    """
    if not isinstance(config, ClosedLoopConfig):
        raise ConfigError(f"config must be a sparc.closed_loop.ClosedLoopConfig; got {type(config).__name__}")
    if score not in fitted.calibrators:
        raise ConfigError(f"unknown score {score!r}; this fit calibrated {sorted(fitted.calibrators)}")
    alpha = check_alpha(alpha)
    if scenario.dt != fitted.dt:
        raise ConfigError(f"the scenario's dt={scenario.dt!r} s differs from the fit's dt={fitted.dt!r} s; refit "
                          "SPARC for the new control period")
    calibrator = fitted.calibrators[score]
    if config.weighting == "length" and calibrator.score != "horizon_agent":
        raise ConfigError(f"ClosedLoopConfig.weighting='length' applies to the 'horizon_agent' score; got {score!r}")
    pooled = config.weighting == "length" or getattr(calibrator, "weighting", None) == "length"
    event = "horizon_pooled" if pooled else calibrator.event

    def make(radius):
        if controller_factory is not None:
            return controller_factory(radius)
        return SPARCController(fitted.predictor, radius, safety_filter, fitted.dt, name=name, score=score,
                               alpha=alpha, event=event)

    seeds = config.seeds()
    start = time.perf_counter()
    result = recalibrate(scenario, fitted.predictor, calibrator, alpha, make, trajectories=config.trajectories,
                         seed=seeds["iterate"], tol=config.tol, max_iterations=config.max_iterations,
                         update=config.update, beta=config.beta, weighting=config.weighting, robust=config.robust,
                         draw_seed=seeds["draws"], verify_seed=seeds["verify"], executor=executor)
    if certify_result and result.radius is not None:
        n = (result.calibrator.episodes if pooled else result.calibrator.counts if calibrator.score == "agent"
             else result.calibrator.n)
        result.certificate = certify(scenario, make(result.radius), alpha, episodes=config.certify_trajectories,
                                     seed=seeds["certify"], calibration=n, executor=executor)
    result.seconds = time.perf_counter() - start
    result.deployment = {"score": score, "alpha": alpha, "filter": describe(safety_filter),
                         "filter_key": filter_key(safety_filter), "config": config.to_dict()}
    log.info("closed-loop calibration of %s at alpha=%g: %d iterations, converged %s, radius %s -> %s%s (%.0f s)",
             score, alpha, result.iterations, result.converged, np.round(result.radii[0].ravel()[:2], 4),
             None if result.radius is None else np.round(np.asarray(result.radius).ravel()[:2], 4),
             "" if result.certificate is None else
             f", certified {result.certificate.event} {result.certificate.level:.4f} "
             f"[{result.certificate.interval[0]:.4f}, {result.certificate.interval[1]:.4f}]", result.seconds)
    return result
