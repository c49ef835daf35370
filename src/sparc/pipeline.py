"""One path from a scenario to a fitted SPARC: collect, split by trajectory, train, calibrate.

:func:`fit` returns a :class:`FittedSPARC` (the predictor, its calibrators for every score, and
the descriptions of what they were made for), which saves and loads as one checksummed file and
builds the controller for any score and ``alpha``::

    fitted = fit(scenario, FitConfig(horizon=15))
    controller = fitted.controller("horizon_agent", 0.15, PathFilter(system=scenario.system, d_safe=1.0))
    fitted.save("fitted.sparc")

Closed-loop calibration (:func:`recalibrate_closed_loop`, or ``fit(..., closed_loop=ClosedLoopConfig(),
deploy=[(score, alpha, safety_filter)])``) recalibrates a score on rollouts of the deployed
controller until the radius settles and certifies it on fresh rollouts; ``controller`` then uses
the closed-loop radius::

    result = recalibrate_closed_loop(fitted, scenario, path_filter, "horizon_agent", 0.15)
    result.converged, result.radius, result.certificate.level, result.certificate.interval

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
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sparc._io import differences, jsonable, read_checked, sources_digest, write_checked
from sparc._validation import check_alpha, check_positive_int
from sparc.closed_loop import ClosedLoopConfig, RecalibrationResult, certify, recalibrate
from sparc.conformal import SCORES, ConformalCalibrator, HorizonCalibrator
from sparc.control import SPARCController
from sparc.data import TrajectoryDataset, collect, residuals
from sparc.errors import ConfigError, FileFormatError
from sparc.mlp import MLPPredictor, TrainConfig, train_mlp
from sparc.prediction import HorizonPredictor, Predictor
from sparc.safety import PathFilter, SafetyFilter
from sparc.scenarios import Scenario

__all__ = [
    "ClosedLoopConfig",
    "FitConfig",
    "FittedSPARC",
    "calibrate",
    "collect_splits",
    "fit",
    "recalibrate_closed_loop",
    "stage_seeds",
    "training_samples",
]

log = logging.getLogger("sparc")

FITTED_VERSION = 1
STAGES = ("collect", "split", "train", "evaluate", "calibrate")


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
    calibrated (``k``; ``k > 1`` adds the multi-step scores of :class:`HorizonCalibrator`).
    """

    train_trajectories: int = 2_000
    val_trajectories: int = 200
    cal_trajectories: int = 1_000
    history: int = 5
    horizon: int = 1
    train: TrainConfig = field(default_factory=lambda: TrainConfig(epochs=20))
    seed: int = 0

    def __post_init__(self):
        for name in ("train_trajectories", "val_trajectories", "cal_trajectories", "history", "horizon"):
            check_positive_int(getattr(self, name), f"FitConfig.{name}")
        check_positive_int(self.seed, "FitConfig.seed", minimum=0)
        if not isinstance(self.train, TrainConfig):
            raise ConfigError(f"FitConfig.train must be a sparc.mlp.TrainConfig; got {type(self.train).__name__}")

    @property
    def sizes(self) -> dict[str, int]:
        """Trajectories of each split: ``{"train": .., "val": .., "cal": ..}``."""
        return {"train": self.train_trajectories, "val": self.val_trajectories, "cal": self.cal_trajectories}

    @property
    def scores(self) -> tuple[str, ...]:
        """The scores calibrated: the paper's and the joint one, and for ``horizon > 1`` the two
        multi-step scores."""
        return SCORES + (HorizonCalibrator.SCORES if self.horizon > 1 else ())

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class FittedSPARC:
    """A trained predictor with its conformalized calibrators, and what they were made for.

    ``calibrators``: score name -> conformalized calibrator; ``scenario``: the description
    (:meth:`Scenario.to_dict`) of the scenario fitted for, ``collection`` of the one its data were
    rolled out in (None: the same); ``training``: the loss curves; ``timings``: seconds per stage;
    ``closed_loop``: ``(score, alpha)`` -> the closed-loop calibration of that controller
    (:func:`recalibrate_closed_loop`; its radius replaces the open-loop one in :meth:`controller`);
    ``sources``: the digest of the library's sources that made it (:func:`sparc._io.sources_digest`;
    None for a file saved before it was recorded).
    """

    predictor: Predictor
    calibrators: dict[str, ConformalCalibrator]
    scenario: dict
    config: FitConfig
    collection: dict | None = None
    training: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    closed_loop: dict = field(default_factory=dict)
    sources: str | None = field(default_factory=sources_digest)

    def controller(self, score: str, alpha: float, safety_filter: SafetyFilter | PathFilter, dt: float, *,
                   name: str = "sparc", open_loop: bool = False) -> SPARCController:
        """SPARC(alpha) on the calibrator of ``score``: with the closed-loop radius if
        :func:`recalibrate_closed_loop` made one for ``(score, alpha)`` (unless ``open_loop``)."""
        if score not in self.calibrators:
            raise ConfigError(f"unknown score {score!r}; this fit calibrated {sorted(self.calibrators)}")
        alpha = check_alpha(alpha)
        closed = None if open_loop else self.closed_loop.get((score, alpha))
        if closed is None:
            return SPARCController.calibrated(self.predictor, self.calibrators[score], alpha, safety_filter, dt,
                                              name=name)
        return SPARCController(self.predictor, closed.radius, safety_filter, dt, name=name, score=score, alpha=alpha,
                               event=closed.calibrator.event)

    def save(self, path) -> Path:
        """One checksummed file (written atomically): weights, standardisation, calibration scores,
        and the scenario, config and training they came from."""
        import torch

        base = getattr(self.predictor, "base", self.predictor)
        meta = {"predictor": base.state(), "horizon": getattr(self.predictor, "horizon", 1),
                "calibrators": {k: c.to_dict() for k, c in self.calibrators.items()},
                "scenario": self.scenario, "collection": self.collection, "config": self.config.to_dict(),
                "training": self.training, "timings": self.timings, "sources": self.sources,
                "closed_loop": [{"score": k[0], "alpha": k[1], "radius": np.asarray(r.radius).tolist(),
                                 "event": r.calibrator.event, "result": r.to_dict()}
                                for k, r in self.closed_loop.items()]}
        buf = io.BytesIO()
        torch.save({"meta": json.dumps(jsonable(meta)), "weights": base.network.state_dict()}, buf)
        return write_checked(path, "fitted", FITTED_VERSION, buf.getvalue())

    @classmethod
    def load(cls, path, *, scenario: Scenario | None = None) -> FittedSPARC:
        """Read :meth:`save`'s file; with ``scenario``, refuse a fit made for another one (naming
        every differing key)."""
        import torch

        blob = torch.load(io.BytesIO(read_checked(path, "fitted", FITTED_VERSION)), weights_only=True)
        meta = json.loads(blob["meta"])
        if scenario is not None and meta["scenario"] != jsonable(scenario.to_dict()):
            diffs = "; ".join(f"{k}: stored {a!r} vs given {b!r}"
                              for k, a, b in differences(meta["scenario"], jsonable(scenario.to_dict())))
            raise FileFormatError(f"{path} was fitted for another scenario ({diffs})")
        state = meta["predictor"]
        base = MLPPredictor(**state)
        base.network.load_state_dict(blob["weights"])
        base.network.eval()
        predictor = base if meta["horizon"] == 1 else HorizonPredictor(base, meta["horizon"])
        calibrators = {k: (HorizonCalibrator if k in HorizonCalibrator.SCORES else ConformalCalibrator).from_dict(s)
                       for k, s in meta["calibrators"].items()}
        config = meta["config"]
        train = {**config["train"], "hidden": tuple(config["train"]["hidden"])}
        config = FitConfig(**{**config, "train": TrainConfig(**train)})
        fitted = cls(predictor, calibrators, meta["scenario"], config, meta["collection"], meta["training"],
                     meta["timings"], sources=meta.get("sources"))
        for item in meta.get("closed_loop", []):
            fitted.closed_loop[(item["score"], float(item["alpha"]))] = _stored_recalibration(item, calibrators)
        return fitted


def _stored_recalibration(item: dict, calibrators: dict) -> RecalibrationResult:
    """A loaded closed-loop calibration: its radii, changes and certificate as stored (the
    iterations' scores are not kept; the calibrator is the open-loop one with the stored event)."""
    r = item["result"]
    cal = copy.copy(calibrators[item["score"]])
    if isinstance(cal, HorizonCalibrator) and item["event"] == "horizon_pooled":
        cal.weighting = "length"
    out = RecalibrationResult(cal, [np.asarray(x) for x in r["radii"]], [np.asarray(x) for x in r["images"]],
                              r["changes"], r["spreads"], r["converged"], r["cycle"], np.asarray(item["radius"]),
                              r["eps"])
    out.stored_certificate = r["certificate"]
    return out


def collect_splits(scenario: Scenario, config: FitConfig, *, collection: Scenario | None = None,
                   executor=None, progress: bool = False) -> dict[str, TrajectoryDataset]:
    """``config``'s training, validation and calibration sets of whole trajectories, rolled out in
    ``collection`` (default ``scenario``) under the reference control (seeds: :func:`stage_seeds`)."""
    seeds, total = stage_seeds(config.seed), sum(config.sizes.values())
    log.info("collecting %d joint trajectories", total)
    data = collect(collection or scenario, total, seed=seeds["collect"], progress=progress, executor=executor)
    return data.split(config.sizes, seed=seeds["split"])


def training_samples(part: TrajectoryDataset, history: int, horizon: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The samples of every step before its episode ended: windows ``(S, H, F)`` (float32) and
    the mean velocities over the next ``j = 1..k`` steps as ``N k`` outputs, ``(S, N k, 2)``."""
    x, y = part.horizon_windows(history, horizon)
    live = part.trajectories.valid()[:, :x.shape[1]].reshape(-1)
    x = x.reshape(-1, *x.shape[2:])[live]
    y = y.reshape(-1, *y.shape[2:])[live]
    return x, y.reshape(len(y), -1, 2)


def calibrate(predictor: Predictor, train: TrajectoryDataset, cal: TrajectoryDataset, *, horizon: int = 1,
              seed: int = 0) -> dict[str, ConformalCalibrator]:
    """Every score: scales fitted on ``train``'s residuals, conformalized on ``cal``'s (whole
    trajectories; the multi-step scores with the episodes' lengths, ``"horizon_agent"``'s draws
    from ``seed``)."""
    train_res = residuals(predictor, train)
    one_step = train_res if horizon == 1 else train_res[..., 0, :]
    out = {s: ConformalCalibrator(s).fit(one_step) for s in SCORES}
    if horizon > 1:
        out.update({s: HorizonCalibrator(s, seed=seed).fit(train_res) for s in HorizonCalibrator.SCORES})
    del train_res, one_step  # the training split's residuals only fix the scales
    cal_res = residuals(predictor, cal)
    for score, calibrator in out.items():
        if score in HorizonCalibrator.SCORES:
            calibrator.conformalize(cal_res, cal.trajectories.length)
        else:
            calibrator.conformalize(cal_res if horizon == 1 else cal_res[..., 0, :])
    return out


def fit(scenario: Scenario | None, config: FitConfig = FitConfig(), *, collection: Scenario | None = None,
        data: TrajectoryDataset | None = None, closed_loop: ClosedLoopConfig | None = None, deploy=(),
        executor=None, progress: bool = False) -> FittedSPARC:
    """Collect, split by trajectory, train and calibrate SPARC for ``scenario``.

    The data are rolled out in ``collection`` (default ``scenario``; e.g. reference speeds drawn
    for data, a fixed one for deployment) under the reference control, or given as ``data``
    (whole trajectories of ``scenario``; ``scenario=None`` for data SPARC did not simulate, e.g. a
    third-party simulator's rollouts: the fit is then described by ``data.scenario``). Every
    random stage draws from :func:`stage_seeds` of ``config.seed``. With ``closed_loop``, every
    ``(score, alpha, safety_filter)`` of ``deploy`` is then calibrated in closed loop in
    ``scenario`` (:func:`recalibrate_closed_loop`).
    """
    if deploy and closed_loop is None:
        raise ConfigError("deploy names controllers to calibrate in closed loop; pass closed_loop=ClosedLoopConfig()")
    if not isinstance(config, FitConfig):
        raise ConfigError(f"config must be a sparc.pipeline.FitConfig; got {type(config).__name__}")
    if scenario is None and (data is None or deploy):
        raise ConfigError("fit needs a scenario to collect data or to calibrate in closed loop; scenario=None "
                          f"takes data= and no deploy= (got data={'given' if data is not None else None}, "
                          f"{len(deploy)} controllers to deploy)")
    seeds, timings = stage_seeds(config.seed), {}
    start = time.perf_counter()
    if data is None:
        parts = collect_splits(scenario, config, collection=collection, executor=executor, progress=progress)
    else:
        parts = data.split(config.sizes, seed=seeds["split"])
    timings["collect"] = time.perf_counter() - start

    start = time.perf_counter()
    x, y = training_samples(parts["train"], config.history, config.horizon)
    xv, yv = training_samples(parts["val"], config.history, config.horizon)
    log.info("training on %d samples for %d epochs", len(x), config.train.epochs)
    base, training = train_mlp(x, y, dataclasses.replace(config.train, seed=seeds["train"]), val_inputs=xv,
                               val_targets=yv, progress=progress)
    del x, y, xv, yv  # several GB with many agents and a long horizon
    predictor = base if config.horizon == 1 else HorizonPredictor(base, config.horizon)
    timings["train"] = time.perf_counter() - start

    start = time.perf_counter()
    calibrators = calibrate(predictor, parts["train"], parts["cal"], horizon=config.horizon, seed=seeds["calibrate"])
    timings["calibrate"] = time.perf_counter() - start
    fitted = FittedSPARC(predictor, calibrators, data.scenario if scenario is None else scenario.to_dict(), config,
                         None if collection is None else collection.to_dict(), training.to_dict(), timings)
    for score, alpha, safety_filter in deploy:
        recalibrate_closed_loop(fitted, scenario, safety_filter, score, alpha, closed_loop, executor=executor)
    return fitted


def recalibrate_closed_loop(fitted: FittedSPARC, scenario: Scenario, safety_filter: SafetyFilter | PathFilter,
                            score: str, alpha: float, config: ClosedLoopConfig = ClosedLoopConfig(), *,
                            name: str = "sparc", controller_factory=None, certify_result: bool = True,
                            executor=None) -> RecalibrationResult:
    """Calibrate ``fitted``'s ``score`` at ``alpha`` on rollouts of the deployed controller in
    ``scenario`` until the radius settles (:func:`sparc.closed_loop.recalibrate`), then certify
    it on ``config.certify_trajectories`` fresh rollouts (:func:`sparc.closed_loop.certify`).

    The controller is SPARC with ``safety_filter`` (or ``controller_factory(radius)``). The result
    (iterations, radii, convergence, certificate) is kept in ``fitted.closed_loop[(score, alpha)]``
    and used by :meth:`FittedSPARC.controller`; its time is added to ``fitted.timings``.
    """
    if not isinstance(config, ClosedLoopConfig):
        raise ConfigError(f"config must be a sparc.closed_loop.ClosedLoopConfig; got {type(config).__name__}")
    if score not in fitted.calibrators:
        raise ConfigError(f"unknown score {score!r}; this fit calibrated {sorted(fitted.calibrators)}")
    alpha = check_alpha(alpha)
    calibrator = fitted.calibrators[score]
    if config.weighting == "length" and score != "horizon_agent":
        raise ConfigError(f"ClosedLoopConfig.weighting='length' applies to the 'horizon_agent' score; got {score!r}")
    event = (calibrator.event if config.weighting == "episode" or score != "horizon_agent" else "horizon_pooled")

    def make(radius):
        if controller_factory is not None:
            return controller_factory(radius)
        return SPARCController(fitted.predictor, radius, safety_filter, scenario.dt, name=name, score=score,
                               alpha=alpha, event=event)

    seeds = config.seeds()
    start = time.perf_counter()
    result = recalibrate(scenario, fitted.predictor, calibrator, alpha, make, trajectories=config.trajectories,
                         seed=seeds["iterate"], tol=config.tol, max_iterations=config.max_iterations,
                         update=config.update, beta=config.beta, weighting=config.weighting, robust=config.robust,
                         draw_seed=seeds["draws"], executor=executor)
    if certify_result:
        result.certificate = certify(scenario, make(result.radius), alpha, episodes=config.certify_trajectories,
                                     seed=seeds["certify"], executor=executor)
    seconds = time.perf_counter() - start
    fitted.timings["closed_loop"] = fitted.timings.get("closed_loop", 0.0) + seconds
    fitted.closed_loop[(score, alpha)] = result
    log.info("closed-loop calibration of %s at alpha=%g: %d iterations, converged %s, radius %s -> %s%s (%.0f s)",
             score, alpha, result.iterations, result.converged, np.round(result.radii[0].ravel()[:2], 4),
             np.round(np.asarray(result.radius).ravel()[:2], 4),
             "" if result.certificate is None else
             f", certified {result.certificate.event} {result.certificate.level:.4f} "
             f"[{result.certificate.interval[0]:.4f}, {result.certificate.interval[1]:.4f}]", seconds)
    return result
