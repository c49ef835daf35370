"""The paper's crosswalk study (Section V, Table I, Figures 3-5) as one config and ``run(config)``.

``run`` collects joint trajectories at constant vehicle speeds, trains the MLP, calibrates the
paper's per-coordinate score and the jointly valid normalised-max score, evaluates every
controller on the same episodes (common random numbers) and writes the report.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from concurrent.futures import Executor, Future
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sparc import __version__
from sparc._io import jsonable, sources_digest, write_json, write_results
from sparc._validation import check_alpha, check_positive_int
from sparc.closed_loop import ClosedLoopConfig
from sparc.conformal import SCORES, ConformalCalibrator, HorizonCalibrator
from sparc.control import Controller, ReferenceController, SPARCController
from sparc.errors import ConfigError, FileFormatError
from sparc.metrics import ControllerMetrics, EpisodeSummary, event_coverage, summarise
from sparc.mlp import MLPPredictor
from sparc.models.scenarios import AuthorsScenario, CrosswalkScenario, CrosswalkScenario2D
from sparc.pipeline import FitConfig, FittedSPARC, fit, recalibrate_closed_loop, stage_seeds
from sparc.safety import PathFilter, SafetyFilter
from sparc.scenarios import Scenario
from sparc.simulation import DEFAULT_SHARD_SIZE, SimulationResult, simulate
from sparc.studies.configs import StudyConfig
from sparc.studies.published import AUTHORS_TABLE

__all__ = ["FULL_SCALE", "PaperStudyConfig", "StudyResult", "run", "evaluate", "run_pedestrians", "run_authors",
           "authors_closed_loop", "CALIBRATED_FAMILIES"]

log = logging.getLogger("sparc")

FITTED_FILE = "fitted.sparc"  # the run's fit (sparc.pipeline.FittedSPARC), reused by a rerun of the same config
#: The paper's scale, as changes of a study config (:meth:`PaperStudyConfig.full`): 1e6 training /
#: 1e5 calibration samples (trajectories of 100 steps), 50 epochs, 1e5 episodes.
FULL_SCALE = {"fit.train_trajectories": 10_000, "fit.val_trajectories": 1_000, "fit.cal_trajectories": 1_000,
              "fit.train.epochs": 50, "episodes": 100_000}
#: The crosswalk with a vehicle that cannot stop instantly (:meth:`PaperStudyConfig.vehicle2d`).
VEHICLE2D = {"scenario": CrosswalkScenario2D(), "fit.horizon": 10, "relative_degree": 2, "episodes": 10_000,
             "alpha_sweep": ()}


@dataclass(frozen=True, kw_only=True)
class PaperStudyConfig(StudyConfig):
    """Everything the crosswalk study depends on. ``default()`` runs in minutes, ``full()`` is the paper's scale.

    ``fit``: the data sizes (whole trajectories of ``scenario.steps`` steps: the paper's 1e6
    training and 1e5 calibration samples are 10 000 and 1 000 trajectories of 100 steps),
    history, horizon, training and the run's one seed (``fit.seed``; every stage's seed derives
    from it, :meth:`seeds`). ``collection`` is the scenario the data are collected in, if not
    ``scenario`` (e.g. reference speeds drawn uniformly for data, a fixed speed for evaluation).
    Changes by field or dotted name: :meth:`replace` (``**{"fit.train.epochs": 5}``).
    """

    scenario: Scenario = field(default_factory=CrosswalkScenario)
    collection: Scenario | None = None
    fit: FitConfig = field(default_factory=FitConfig)
    gamma: float = 1.0
    gamma2: float = 1.0
    relative_degree: int = 1
    alphas: tuple[float, ...] = (0.15, 0.25, 0.5)
    alpha_sweep: tuple[float, ...] = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5)
    episodes: int = 20_000
    controllers: tuple[str, ...] | None = None
    shard_size: int = DEFAULT_SHARD_SIZE
    record: int = 200
    figures: bool = True
    progress: bool = False
    closed_loop: ClosedLoopConfig | None = None
    closed_loop_families: tuple[str, ...] | None = None
    open_loop_episodes: int | None = 5_000

    def __post_init__(self):
        if not isinstance(self.fit, FitConfig):
            raise ConfigError(f"PaperStudyConfig.fit must be a sparc.pipeline.FitConfig; got {type(self.fit).__name__}")
        for name in ("episodes", "shard_size"):
            check_positive_int(getattr(self, name), f"PaperStudyConfig.{name}")
        check_positive_int(self.record, "PaperStudyConfig.record", minimum=0)
        for a in self.alphas + self.alpha_sweep:
            check_alpha(a, "PaperStudyConfig alpha")
        for name in ("gamma", "gamma2"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"PaperStudyConfig.{name} must be > 0; got {getattr(self, name)!r}")
        if self.relative_degree not in (1, 2):
            raise ConfigError(f"PaperStudyConfig.relative_degree must be 1 or 2; got {self.relative_degree!r}")
        if self.closed_loop is not None and not isinstance(self.closed_loop, ClosedLoopConfig):
            raise ConfigError(f"PaperStudyConfig.closed_loop must be a sparc.closed_loop.ClosedLoopConfig or None; "
                              f"got {type(self.closed_loop).__name__}")
        if self.closed_loop_families is not None:
            bad = set(self.closed_loop_families) - set(CALIBRATED_FAMILIES)
            if bad:
                raise ConfigError("PaperStudyConfig.closed_loop_families must name some of "
                                  f"{list(CALIBRATED_FAMILIES)}; got {sorted(bad)}")
        if self.open_loop_episodes is not None:
            check_positive_int(self.open_loop_episodes, "PaperStudyConfig.open_loop_episodes", minimum=0)
        if self.controllers is not None:
            unknown = set(self.controllers) - set(CONTROLLER_FAMILIES)
            if unknown or not self.controllers:
                raise ConfigError(f"PaperStudyConfig.controllers must name some of {list(CONTROLLER_FAMILIES)}; "
                                  f"got {list(self.controllers)!r}")

    @classmethod
    def full(cls, **changes) -> "PaperStudyConfig":
        """The paper's scale (:data:`FULL_SCALE`), with ``changes``."""
        return cls._preset(FULL_SCALE, changes=changes)

    @classmethod
    def vehicle2d(cls, **changes) -> "PaperStudyConfig":
        """The crosswalk with a vehicle that cannot stop instantly (:class:`CrosswalkScenario2D`):
        second-order barrier and joint regions over a 1 s horizon (10 steps) (:data:`VEHICLE2D`),
        with ``changes`` (``vehicle2d(**FULL_SCALE)`` at the paper's scale)."""
        return cls._preset(VEHICLE2D, changes=changes)

    def closed_loop_applies(self, family: str) -> bool:
        """Whether ``family``'s controllers are calibrated in closed loop (``closed_loop`` set and
        the family among ``closed_loop_families``, by default every calibrated one; at the table's
        ``alphas`` only, the sweep's stay open loop)."""
        if self.closed_loop is None or family not in CALIBRATED_FAMILIES:
            return False
        return self.closed_loop_families is None or family in self.closed_loop_families

    @property
    def scores(self) -> tuple[str, ...]:
        """Score variants this study calibrates: the paper's, the joint one, and with a horizon
        ``k > 1`` the two scores over the ``k`` steps (:class:`HorizonCalibrator`)."""
        return SCORES + (HorizonCalibrator.SCORES if self.fit.horizon > 1 else ())

    @property
    def families(self) -> tuple[str, ...]:
        """The controller families this study evaluates (:data:`CONTROLLER_FAMILIES`): those of
        ``controllers``, or by default the reference, the vanilla CBF, the CBF on the paper's and
        the joint score and, with a horizon ``k > 1``, the CBF on the whole-episode horizon score
        and (for a scalar input) the path filter on both horizon scores and on the point
        predictions. ``cbf:horizon_agent`` runs only when named."""
        if self.controllers is not None:
            return tuple(self.controllers)
        out = ("reference", "vanilla", "cbf:paper", "cbf:joint")
        if self.fit.horizon > 1:
            out += ("cbf:horizon",)
            if self.scenario.system.input_dim == 1:
                out += ("path:horizon", "path:horizon_agent", "path:none")
        return out

    def safety_filter(self) -> SafetyFilter:
        """The CBF-QP filter of this study's scenario and class-K parameters."""
        scenario = self.scenario
        return SafetyFilter(system=scenario.system, d_safe=scenario.d_safe, gamma=self.gamma, gamma2=self.gamma2,
                            relative_degree=self.relative_degree)

    def seeds(self) -> dict[str, int]:
        """Every stage's seed, from the run's one seed ``fit.seed`` (:func:`sparc.pipeline.stage_seeds`)."""
        return stage_seeds(self.fit.seed)


@dataclass
class StudyResult:
    """What ``run`` produced: the results document, the metric rows and the simulations."""

    results: dict
    metrics: list[ControllerMetrics]
    simulations: list[SimulationResult]
    out: Path | None

    def to_dict(self) -> dict:
        return self.results


#: Controller families a study can evaluate: ``reference`` (the reference control), ``vanilla``
#: (CBF on the point prediction), ``cbf:SCORE`` (SPARC: CBF-QP on the regions of a score, every
#: alpha), ``path:SCORE`` (SPARC with :class:`sparc.safety.PathFilter` on the multi-step regions)
#: and ``path:none`` (the path filter on the point predictions).
CONTROLLER_FAMILIES = ("reference", "vanilla", "cbf:paper", "cbf:joint", "cbf:horizon", "cbf:horizon_agent",
                       "path:horizon", "path:horizon_agent", "path:none")
#: The families whose regions come from a calibration (and can be calibrated in closed loop).
CALIBRATED_FAMILIES = tuple(f for f in CONTROLLER_FAMILIES if f.startswith(("cbf:", "path:")) and f != "path:none")


def _controllers(config: PaperStudyConfig, predictor: MLPPredictor, calibrators: dict[str, ConformalCalibrator],
                 fitted: FittedSPARC | None = None, closed: dict | None = None,
                 executor: Executor | None = None) -> list[Controller]:
    """Every controller of ``config.families``; with ``config.closed_loop``, those of the closed-loop
    families get their closed-loop radius (:func:`sparc.pipeline.recalibrate_closed_loop`, the
    result kept in ``closed["family@alpha"]``)."""
    scenario, families = config.scenario, config.families
    alphas = sorted(set(config.alphas) | set(config.alpha_sweep))
    cbf = config.safety_filter()
    path = (PathFilter(system=scenario.system, d_safe=scenario.d_safe)
            if any(f.startswith("path") for f in families) else None)
    out: list[Controller] = []
    for family in families:
        kind, _, score = family.partition(":")
        if family == "reference":
            out.append(ReferenceController())
        elif family == "vanilla":
            out.append(SPARCController.vanilla(predictor, cbf, scenario.dt))
        elif family == "path:none":
            out.append(SPARCController(predictor, np.zeros((config.fit.horizon, 2)), path, scenario.dt,
                                       name="path_point"))
        else:
            if score not in calibrators:
                raise ConfigError(f"controller family {family!r} needs the {score!r} calibration, which a study "
                                  f"with fit.horizon={config.fit.horizon} does not make")
            filt = cbf if kind == "cbf" else path
            name = "sparc" if kind == "cbf" else "sparc_path"
            for a in alphas:
                if config.closed_loop_applies(family) and fitted is not None and a in config.alphas:
                    result = recalibrate_closed_loop(fitted, scenario, filt, score, a, config.closed_loop, name=name,
                                                     executor=executor)
                    closed[f"{family}@{a:g}"] = result
                    if result.radius is None:
                        log.warning("%s at alpha=%g: no verified closed-loop radius; its row uses the open-loop one",
                                    family, a)
                    out.append(fitted.with_closed_loop(result).controller(score, a, filt, name=name,
                                                                          open_loop=result.radius is None))
                else:
                    out.append(SPARCController.calibrated(predictor, calibrators[score], a, filt, scenario.dt,
                                                          name=name))
    return out


def _open_loop(config: PaperStudyConfig, ctl: Controller, closed_loop: ControllerMetrics, sim: SimulationResult,
               seed: int, executor) -> ControllerMetrics:
    """``closed_loop`` with the open-loop coverage of ``ctl``'s own event on the same episodes (its
    regions reported while the vehicle drives the reference: :class:`OpenLoopMonitor`), and the
    closed-loop coverage restricted to those episodes."""
    from sparc.monitor import OpenLoopMonitor

    n = config.episodes if not config.open_loop_episodes else min(config.open_loop_episodes, config.episodes)
    opened = simulate(config.scenario, OpenLoopMonitor(ctl), episodes=n, seed=seed, shard_size=config.shard_size,
                      executor=executor)
    agents, event = sim.agents, ctl.event
    first = EpisodeSummary(*(getattr(sim.summary, f)[:n] for f in EpisodeSummary.__dataclass_fields__))
    cov_open, cov_closed = event_coverage(opened.summary, event, agents), event_coverage(first, event, agents)
    pooled = {}
    if event in ("horizon_agent", "horizon_pooled"):
        other = "horizon_pooled" if event == "horizon_agent" else "horizon_agent"
        pooled = {"open_loop_" + other: event_coverage(opened.summary, other, agents),
                  "closed_loop_" + other: event_coverage(first, other, agents)}
    return dataclasses.replace(closed_loop, open_loop={
        "episodes": n, "event": event, "open": None if cov_open is None else [cov_open[0], list(cov_open[1])],
        "closed": None if cov_closed is None else [cov_closed[0], list(cov_closed[1])],
        **{k: None if v is None else [v[0], list(v[1])] for k, v in pooled.items()}})


def _evaluate(config: PaperStudyConfig, predictor, calibrators, timings: dict, out: Path | None,
              executor: Executor | None, fitted: FittedSPARC | None = None) -> StudyResult:
    scenario = config.scenario
    seed = config.seeds()["evaluate"]
    closed: dict = {}
    start = time.perf_counter()
    controllers = _controllers(config, predictor, calibrators, fitted, closed, executor)
    if closed:
        timings["closed_loop"] = time.perf_counter() - start
    start = time.perf_counter()
    sims = []
    for ctl in controllers:
        log.info("evaluating %s score=%s alpha=%s on %d episodes", ctl.name, ctl.score, ctl.alpha, config.episodes)
        sims.append(simulate(scenario, ctl, episodes=config.episodes, seed=seed, shard_size=config.shard_size,
                             record=min(config.record, config.episodes), progress=config.progress,
                             executor=executor, store=None if out is None else out / "shards"))
    reference_rate = summarise(sims[0]).collision_rate
    metrics = [summarise(s, reference_rate) for s in sims]
    if config.open_loop_episodes != 0:
        metrics = [m if ctl.event is None or m.alpha not in config.alphas
                   else _open_loop(config, ctl, m, sim, seed, executor)
                   for ctl, m, sim in zip(controllers, metrics, sims)]
    timings["evaluate"] = time.perf_counter() - start
    results = jsonable({
        "sparc_version": __version__, "sparc_sources": sources_digest(), "seed": config.fit.seed,
        "episodes": config.episodes, "steps": scenario.steps,
        "scenario": scenario.to_dict(), "agent": scenario.agent.to_dict(), "config": config.to_dict(),
        "radius_m_per_s": {score: {str(a): calibrators[score].radius(a).tolist()
                                    for a in sorted(set(config.alphas) | set(config.alpha_sweep))}
                           for score in config.scores},
        "calibration_trajectories": calibrators["paper"].n,
        "closed_loop": {k: r.to_dict() for k, r in closed.items()},
        "controllers": [m.to_dict() for m in metrics],
        "timings_s": timings,
    })
    study = StudyResult(results, metrics, sims, out)
    if out is not None:
        from sparc.studies.report import write_report

        write_report(study, config, predictor, calibrators)
    return study


def run(config: PaperStudyConfig = PaperStudyConfig(), out: str | Path | None = None, *,
        executor: Executor | None = None) -> StudyResult:
    """Collect, train, calibrate, evaluate every controller and (if ``out``) write the report there.

    Simulation shards run on ``executor`` (e.g. :func:`sparc.execution.local_executor`) or, if
    None, in this process; the results do not depend on it. With ``out``, the run is resumable:
    the fit of an earlier run of the same config (``out/fitted.sparc``) is reused and finished
    simulation shards (``out/shards``) are loaded, so a killed run restarted with the same
    command continues where it stopped and gives the same results.
    """
    out = Path(out) if out is not None else None
    return _study(config, _fitted(config, out, executor), out, executor)


def _fitted(config: PaperStudyConfig, out: Path | None, executor) -> FittedSPARC:
    """The fit of ``config``: an earlier run's from ``out`` (:func:`_load_fitted`), else a new one
    (saved to ``out``)."""
    fitted = _load_fitted(config, out) if out is not None else None
    if fitted is None:
        fitted = _fit(config, executor)
        if out is not None:
            _save_fitted(config, out, fitted)
    return fitted


def _study(config: PaperStudyConfig, fitted: FittedSPARC, out: Path | None, executor) -> StudyResult:
    """Evaluate every controller of ``config`` with ``fitted`` (``run`` after its fit)."""
    training = fitted.training
    study = _evaluate(config, fitted.predictor, fitted.calibrators, dict(fitted.timings), out, executor, fitted)
    study.results["training"] = {"samples": training["samples"], "epochs": len(training["train_loss"]),
                                 "final_train_loss": training["train_loss"][-1],
                                 "final_val_loss": training["val_loss"][-1] if training["val_loss"] else None}
    if out is not None:
        write_results(out / "results.json", study.results)
    return study


def _run_each(configs: dict, outs: dict, executor) -> dict:
    """``{key: run(configs[key], outs[key])}`` in order. With an ``executor``, each fit
    (collection, training, calibration) is made in a background thread while the study before it
    is evaluated: training runs in this process and would leave the executor's workers idle,
    evaluation runs on them. The results are those of one ``run`` after the other (every stage
    draws from its own seeds); the stages' times in ``timings_s`` then overlap. A fit beside an
    evaluation shows no progress bars (two would share the terminal's line)."""
    if executor is None or not configs:
        return {key: run(config, outs[key]) for key, config in configs.items()}
    keys, studies = list(configs), {}
    pending = _in_background(_fitted, configs[keys[0]], outs[keys[0]], executor)
    for key, after in zip(keys, keys[1:] + [None]):
        fitted = pending.result()
        if after is not None:
            log.info("fitting N = %s in the background while N = %s is evaluated", after, key)
            pending = _in_background(_fitted, dataclasses.replace(configs[after], progress=False), outs[after],
                                     executor)
        studies[key] = _study(configs[key], fitted, outs[key], executor)
    return studies


def _in_background(fn, *args) -> Future:
    """``fn(*args)`` in a new daemon thread (one that does not hold up the interpreter's exit when
    the main thread fails), as a future."""
    future = Future()

    def target():
        try:
            future.set_result(fn(*args))
        except BaseException as exc:  # handed to the caller by future.result()
            future.set_exception(exc)

    threading.Thread(target=target, name="sparc-fit", daemon=True).start()
    return future


def _fit(config: PaperStudyConfig, executor) -> FittedSPARC:
    return fit(config.scenario, config.fit, collection=config.collection, executor=executor,
               progress=config.progress)


def _save_fitted(config: PaperStudyConfig, out: Path, fitted: FittedSPARC) -> None:
    fitted.save(out / FITTED_FILE)
    write_json(out / "training.json", fitted.training)
    if config.figures:
        from sparc.studies.plotting import plot_training

        plot_training(fitted.training, out / "training_loss.png")


def _load_fitted(config: PaperStudyConfig, out: Path) -> FittedSPARC | None:
    """The fit an earlier run of this config left in ``out`` (same scenario, collection, sizes,
    training, seed and library sources), or None."""
    path = out / FITTED_FILE
    if not path.exists():
        return None
    try:
        fitted = FittedSPARC.load(path, scenario=config.scenario)
    except FileFormatError as exc:
        log.warning("not reusing the fitted model in %s: %s", out, exc)
        return None
    collection = None if config.collection is None else jsonable(config.collection.to_dict())
    if (fitted.config != config.fit or fitted.collection != collection
            or not set(config.scores) <= set(fitted.calibrators)):
        return None
    if fitted.sources != sources_digest():
        log.info("not reusing the fitted model in %s: other library sources made it", out)
        return None
    log.info("reusing the fitted model in %s", path)
    return fitted


def evaluate(config: PaperStudyConfig, fitted, out: str | Path | None = None, *,
             executor: Executor | None = None) -> StudyResult:
    """Evaluate every controller with a saved fit (the path of a :meth:`FittedSPARC.save` file), no training."""
    fitted = FittedSPARC.load(fitted, scenario=config.scenario)
    config = config.replace(fit=fitted.config)
    out = Path(out) if out is not None else None
    study = _evaluate(config, fitted.predictor, fitted.calibrators, {"collect": 0.0, "train": 0.0, "calibrate": 0.0},
                      out, executor, fitted)
    if out is not None:
        write_results(out / "results.json", study.results)
    return study


def run_pedestrians(config: PaperStudyConfig, counts=(1, 3, 9), out: str | Path | None = None, *,
                    executor: Executor | None = None) -> dict:
    """The crosswalk study with ``N`` pedestrians for each ``N`` in ``counts``.

    Each ``N`` is a full study (``run``) on ``scenario.pedestrians = N`` independent pedestrians:
    one region and one barrier per pedestrian, a collision with any counts, and calibration
    scores taken over all pedestrians (max over pedestrians and steps), so the guarantee covers
    all of them at once. Writes ``pedestrians_table.md`` / ``.csv`` / ``.json`` and one folder per ``N``.
    """
    from sparc.studies.report import write_pedestrian_table

    out = Path(out) if out is not None else None
    subs = {check_positive_int(n, "pedestrian count"): config.replace(
        scenario=dataclasses.replace(config.scenario, pedestrians=n), figures=False) for n in counts}
    studies = _run_each(subs, {n: None if out is None else out / f"pedestrians_{n}" for n in subs}, executor)
    doc = {"counts": list(counts), "episodes": config.episodes,
           "studies": {str(n): {"controllers": st.results["controllers"], "timings_s": st.results["timings_s"],
                                "closed_loop": st.results["closed_loop"]}
                       for n, st in studies.items()}}
    if out is not None:
        write_json(out / "pedestrians.json", doc)
        write_pedestrian_table(out, studies, config.alphas)
    return doc


#: The controllers of the authors' benchmark: the reference ("Random"), the paper's SPARC
#: (one-step regions, CBF-QP) with and without conformal radius, and SPARC with the path filter
#: on per-agent multi-step regions, with and without conformal radius.
AUTHORS_CONTROLLERS = ("reference", "vanilla", "cbf:paper", "path:horizon_agent", "path:none")


def authors_closed_loop(config: PaperStudyConfig) -> ClosedLoopConfig:
    """The authors' benchmark's default closed-loop calibration of its path-filter rows: as many
    rollouts per iteration as the open-loop calibration has trajectories, length-weighted for
    the pooled (step, pedestrian) event its table shows, seeded from the study's seed."""
    n = config.fit.cal_trajectories
    return ClosedLoopConfig(trajectories=n, certify_trajectories=2 * n, weighting="length",
                            seed=int(np.random.SeedSequence(config.fit.seed).generate_state(8)[7]))


def authors_prefix(pedestrian_model: str) -> str:
    """Name stem of the authors' benchmark outputs for a pedestrian model: ``authors`` (paper), ``authors_released``."""
    return "authors" if pedestrian_model == "paper" else f"authors_{pedestrian_model}"


def run_authors(config: PaperStudyConfig, counts=(1, 3, 5, 7, 9), out: str | Path | None = None, *,
                closed_loop: bool = True, collection_profile: str = "constant",
                executor: Executor | None = None) -> dict:
    """The authors' released benchmark (:class:`AuthorsScenario`, social-force pedestrians) for
    each pedestrian count, beside their reported numbers (:data:`AUTHORS_TABLE`).

    Each count's scenario is ``config.scenario`` with ``pedestrians = N`` if that is an
    :class:`AuthorsScenario` (e.g. ``AuthorsScenario(pedestrian_model="released")``), else
    ``AuthorsScenario(pedestrians=N)``. Data are collected with reference speeds uniform in
    ``[0, 15]`` m/s (held, or with ``collection_profile="stop_and_go"`` braking, waiting and
    restarting once per episode), evaluation uses 15 m/s; everything else is ``config`` (alphas, sizes,
    episodes, horizon, controllers; by default :data:`AUTHORS_CONTROLLERS`). "No conformal" is
    the radius-0 version of each filter. With ``closed_loop`` (default) and no
    ``config.closed_loop``, the path-filter rows are calibrated in closed loop
    (:func:`authors_closed_loop`; its time counts in ``timings_s``). Results go to ``out/authors_N``
    and ``authors.json`` / ``authors_table.*`` for the paper's pedestrian model,
    ``authors_released_N`` and ``authors_released.json`` / ``authors_released_table.*`` for the
    released one.
    """
    if config.controllers is None:
        config = config.replace(controllers=AUTHORS_CONTROLLERS)
    if closed_loop and config.closed_loop is None:
        config = config.replace(closed_loop=authors_closed_loop(config),
                                closed_loop_families=("path:horizon_agent", "path:horizon"))
    from sparc.studies.report import write_authors_table

    template = config.scenario if isinstance(config.scenario, AuthorsScenario) else AuthorsScenario()
    prefix = authors_prefix(template.pedestrian_model)
    out = Path(out) if out is not None else None
    subs = {}
    for n in counts:
        scenario = dataclasses.replace(template, pedestrians=check_positive_int(n, "pedestrian count"))
        collection = dataclasses.replace(scenario, reference_speed=None, reference_profile=collection_profile)
        subs[n] = config.replace(scenario=scenario, collection=collection, figures=False)
    log.info("authors' benchmark with %s pedestrians (%s model)", list(subs), template.pedestrian_model)
    studies = _run_each(subs, {n: None if out is None else out / f"{prefix}_{n}" for n in subs}, executor)
    doc = {"counts": list(counts), "episodes": config.episodes, "pedestrian_model": template.pedestrian_model,
           "authors_table": {str(k): v for k, v in AUTHORS_TABLE.items()},
           "studies": {str(n): {"controllers": st.results["controllers"], "timings_s": st.results["timings_s"],
                                "closed_loop": st.results["closed_loop"]}
                       for n, st in studies.items()}}
    if out is not None:
        write_json(out / f"{prefix}.json", doc)
        write_authors_table(out, studies, prefix, template.pedestrian_model)
    return doc
