"""The guarantee, measured: every baseline and calibration variant on the same episodes.

``run(config)`` collects joint trajectories, trains the paper's MLP and a decoupled twin that
sees only the pedestrian's history (same data, seeds and recipe as ``sparc reproduce``),
calibrates every score variant, recalibrates in closed loop, and evaluates on the same episodes
and noise (common random numbers):

* ``reference``, ``vanilla_cbf``;
* SPARC with the trajectory-level score, per coordinate (``sparc_paper``) and joint (``sparc_joint``);
* per-step calibrations, per step index (``step_index_*``) and one step per trajectory (``one_step_*``);
* decoupled conformal (``decoupled_*``), the robust reachable box (``robust_reach``), closed-loop
  recalibration (``recalibrated_joint``) and adaptive conformal inference (``aci_joint``).

Each row is compared with the guarantee its calibration gives (per episode or per step), in
closed loop and in open loop (:class:`sparc.monitor.OpenLoopMonitor`: the vehicle keeps its
reference speed, as in the calibration data). Coverage intervals: Clopper-Pearson for episodes;
for steps a normal interval clustered by episode (steps of one episode are dependent).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import time
from concurrent.futures import Executor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from sparc import __version__
from sparc._io import atomic_write_text, jsonable, sources_digest, write_json
from sparc._validation import check_alpha, check_positive, check_positive_int
from sparc.closed_loop import ClosedLoopConfig
from sparc.conformal import SCORES, ConformalCalibrator, coverage_floor
from sparc.control import Controller, ReferenceController, SPARCController
from sparc.data import residuals
from sparc.errors import ConfigError
from sparc.metrics import Z95, ControllerMetrics, EpisodeSummary, clopper_pearson, summarise
from sparc.models.pedestrians import CoupledGaussianPedestrian
from sparc.models.scenarios import CrosswalkScenario
from sparc.models.vehicles import RoadVehicle1D
from sparc.monitor import OpenLoopMonitor
from sparc.pipeline import (
    FitConfig,
    collect_data,
    collect_splits,
    fit,
    recalibrate_closed_loop,
    stage_seeds,
    training_samples,
)
from sparc.safety import SafetyFilter
from sparc.scenarios import Scenario
from sparc.simulation import DEFAULT_SHARD_SIZE, SimulationResult, shard_seeds, simulate
from sparc.studies.baselines import (
    ACIController,
    DecoupledController,
    OneStepCalibrator,
    ReachableSetController,
    StepIndexCalibrator,
    StepIndexSPARC,
    reachable_set_coverage,
    train_decoupled,
)
from sparc.studies.configs import StudyConfig
from sparc.studies.paper import FULL_SCALE
from sparc.studies.tables import csv_text, interval, markdown, percent

__all__ = ["SWEEP_ALPHAS", "SWEEP_VARIANTS", "GuaranteeStudyConfig", "GuaranteeRow", "GuaranteeStudyResult",
           "attribute_collisions", "clear_steps", "reference_speeds", "step_coverage", "NEAR_BINS",
           "near_vehicle_coverage", "run", "write_report", "plot_calibration", "plot_coupling", "main_from_args",
           "RECALIBRATION"]

log = logging.getLogger("sparc")

SWEEP_ALPHAS = tuple(round(0.05 * i, 2) for i in range(1, 11))
#: Variants run at every alpha of the calibration plot.
SWEEP_VARIANTS = ("sparc_paper", "sparc_joint", "step_index_joint", "one_step_joint", "decoupled_joint",
                  "recalibrated_joint", "aci_joint")


#: The closed-loop recalibration of the ``recalibrated_joint`` row: plain fixed-point iteration,
#: stopped at a relative change of 1 %, at most 10 iterations (no certificate: the table is its check).
RECALIBRATION = ClosedLoopConfig(trajectories=1_000, max_iterations=10, tol=0.01, update="plain")


@dataclass(frozen=True, kw_only=True)
class GuaranteeStudyConfig(StudyConfig):
    """Everything the guarantee study depends on.

    ``scenario``, ``collection``, ``fit``, ``gamma``, ``episodes``, ``shard_size`` as in
    :class:`sparc.studies.paper.PaperStudyConfig`, so the joint predictor is the one ``sparc
    reproduce`` trains (``fit.seed`` is the run's one seed); one-step regions only
    (``fit.horizon`` 1, a first-order barrier), on episodes that run the whole horizon: the
    scenarios must be crosswalks (:class:`CrosswalkScenario`) with the 1-D vehicle and the
    coupled Gaussian pedestrian. ``alpha``: the table's level; ``sweep_alphas``: the calibration
    plot's (on ``sweep_episodes``, default ``episodes``). ``reach_sigmas``: ``k`` of the reachable
    box ``v_max = max |phi| + k sigma``. ``aci_eta``: ACI's step size. ``recalibration``: the
    closed-loop calibration of ``recalibrated_joint`` (:data:`RECALIBRATION`; its rollouts are
    seeded from ``fit.seed`` and its ``seed``, :meth:`seeds`). ``clear_episodes``: episodes recorded per
    controller to measure the time to clear the crosswalk. ``speed_bins``: bins of the reference
    speed for the coupling plot.
    """

    scenario: Scenario = field(default_factory=CrosswalkScenario)
    collection: Scenario | None = None
    fit: FitConfig = field(default_factory=FitConfig)
    gamma: float = 1.0
    episodes: int = 20_000
    shard_size: int = DEFAULT_SHARD_SIZE
    figures: bool = True
    progress: bool = False
    alpha: float = 0.15
    sweep_alphas: tuple[float, ...] = SWEEP_ALPHAS
    sweep_episodes: int | None = None
    reach_sigmas: float = 4.0
    aci_eta: float = 0.05
    recalibration: ClosedLoopConfig = RECALIBRATION
    clear_episodes: int = 5_000
    speed_bins: int = 6

    def __post_init__(self):
        if not isinstance(self.fit, FitConfig):
            raise ConfigError(f"GuaranteeStudyConfig.fit must be a sparc.pipeline.FitConfig; got "
                              f"{type(self.fit).__name__}")
        if not isinstance(self.recalibration, ClosedLoopConfig):
            raise ConfigError(f"GuaranteeStudyConfig.recalibration must be a sparc.closed_loop.ClosedLoopConfig; got "
                              f"{type(self.recalibration).__name__}")
        if self.fit.horizon != 1:
            raise ConfigError("the guarantee study compares one-step regions: GuaranteeStudyConfig.fit.horizon must "
                              f"be 1; got {self.fit.horizon}")
        for name in ("scenario", "collection"):
            _check_crosswalk(getattr(self, name), f"GuaranteeStudyConfig.{name}")
        if not self.gamma > 0:
            raise ConfigError(f"GuaranteeStudyConfig.gamma must be > 0; got {self.gamma!r}")
        check_alpha(self.alpha, "GuaranteeStudyConfig.alpha")
        object.__setattr__(self, "sweep_alphas", tuple(self.sweep_alphas))
        for a in self.sweep_alphas:
            check_alpha(a, "GuaranteeStudyConfig.sweep_alphas entry")
        for name in ("episodes", "shard_size"):
            check_positive_int(getattr(self, name), f"GuaranteeStudyConfig.{name}")
        if self.sweep_episodes is not None:
            check_positive_int(self.sweep_episodes, "GuaranteeStudyConfig.sweep_episodes")
        check_positive(self.reach_sigmas, "GuaranteeStudyConfig.reach_sigmas", allow_zero=True)
        check_positive(self.aci_eta, "GuaranteeStudyConfig.aci_eta")
        check_positive_int(self.clear_episodes, "GuaranteeStudyConfig.clear_episodes", minimum=0)
        check_positive_int(self.speed_bins, "GuaranteeStudyConfig.speed_bins")

    @classmethod
    def full(cls, **changes) -> "GuaranteeStudyConfig":
        """The paper's data sizes, 50 epochs, 1e5 episodes (:data:`sparc.studies.paper.FULL_SCALE`), with
        ``changes``."""
        return cls._preset(FULL_SCALE, changes=changes)

    def safety_filter(self) -> SafetyFilter:
        """The first-order CBF-QP filter of the scenario, class-K gain ``gamma``."""
        return SafetyFilter(system=self.scenario.system, d_safe=self.scenario.d_safe, gamma=self.gamma)

    def seeds(self) -> dict[str, int]:
        """Every stage's seed from the run's one seed ``fit.seed``: the fit's
        (:func:`sparc.pipeline.stage_seeds`), this study's one-step draws and the recalibration's
        rollouts (``recalibrate``, from ``fit.seed`` and ``recalibration.seed``, which picks one
        draw of them for the run)."""
        own = np.random.SeedSequence([self.fit.seed, 4]).generate_state(2)
        recalibrate = np.random.SeedSequence([self.fit.seed, 4, self.recalibration.seed]).generate_state(1)
        return {**stage_seeds(self.fit.seed), "one_step": int(own[0]), "recalibrate": int(recalibrate[0])}


def _check_crosswalk(scenario, name: str) -> None:
    """Refuse a scenario the study cannot run (None: no collection scenario, nothing to check)."""
    if scenario is None or (isinstance(scenario, CrosswalkScenario) and isinstance(scenario.system, RoadVehicle1D)
                            and isinstance(scenario.agent, CoupledGaussianPedestrian)):
        return
    raise ConfigError(
        f"{name} must be a CrosswalkScenario with a RoadVehicle1D and a CoupledGaussianPedestrian (the study times "
        "the crossing, bins the reference speeds, bounds the pedestrian's speed for the reachable-set baseline "
        "and runs whole-horizon episodes under a first-order barrier); got "
        f"{type(scenario).__name__} with {type(scenario.system).__name__} and {type(scenario.agent).__name__}")


# ------------------------------------------------------------------------------------------ metrics

def attribute_collisions(summary: EpisodeSummary, has_region: bool) -> dict[str, int | None]:
    """Why each collision happened: exclusive counts, first matching cause wins.

    ``outside_region``: the true position lay outside the region at the colliding step (the
    calibration's premise failed; None without regions); ``infeasible``: covered, but no input
    within the bounds met the constraint (the system's fallback was applied; for the crosswalk
    vehicle that is a stop, so these are also at rest); ``stopped``: covered, feasible, the
    vehicle at rest (a pedestrian walking into a stopped vehicle); ``other``: covered, feasible,
    moving (the continuous-time barrier sampled every ``dt``). Without regions every collision
    is ``stopped`` or ``other``.
    ``infeasible_at_rest`` (not exclusive): the ``infeasible`` ones with the vehicle at rest.
    """
    hit = summary.collided
    left = hit.copy()
    out: dict[str, int | None] = {}
    if has_region:
        outside = left & ~summary.covered_at_collision
        out["outside_region"] = int(outside.sum())
        left &= ~outside
    else:
        out["outside_region"] = None
    for name, flag in (("infeasible", summary.infeasible_at_collision), ("stopped", summary.stopped_at_collision)):
        mask = left & flag
        out[name] = int(mask.sum())
        if name == "infeasible":
            out["infeasible_at_rest"] = int(np.sum(mask & summary.stopped_at_collision))
        left &= ~mask
    out["other"] = int(left.sum())
    return out


def _ratio(c: np.ndarray, r: np.ndarray, z: float = Z95) -> tuple[float, tuple[float, float]]:
    """``p = sum_i c_i / sum_i r_i`` with a normal interval clustered by episode ``i`` (ratio estimator):
    ``se = sqrt(sum (c_i - p r_i)^2 / (n (n - 1))) / mean(r)``, clipped to ``[0, 1]``."""
    c, r = np.asarray(c, dtype=float), np.asarray(r, dtype=float)
    n = len(c)
    p = c.sum() / r.sum()
    se = np.sqrt(np.sum((c - p * r) ** 2) / max(n * (n - 1), 1)) / r.mean()
    return float(p), (float(max(p - z * se, 0.0)), float(min(p + z * se, 1.0)))


def step_coverage(summary: EpisodeSummary, z: float = Z95) -> tuple[float, tuple[float, float]]:
    """Pooled step coverage ``sum_i c_i / sum_i r_i`` (``c_i, r_i``: covered and region steps of
    episode ``i``) and its normal interval clustered by episode (:func:`_ratio`)."""
    return _ratio(summary.covered_steps, summary.region_steps, z)


#: Vehicle-pedestrian distance bins (m) of :func:`near_vehicle_coverage`.
NEAR_BINS = (0.0, 2.0, 5.0, 10.0, np.inf)


def near_vehicle_coverage(trajectories, dt: float, stopped_speed: float, *, near: float = 3.0,
                          bins=NEAR_BINS) -> list[dict]:
    """Step coverage by the vehicle-pedestrian distance at the start of the step, from recorded episodes.

    A step ``t`` is covered when every agent's ``Y_{t+1}`` lies in its region; its distance is
    ``min_n ||Y_{t,n} - p_t||``. One entry per bin ``[lo, hi)`` and one for steps with the vehicle
    at rest (speed ``||p_{t+1} - p_t|| / dt < stopped_speed``) within ``near`` m, each with the
    number of steps and a clustered interval (:func:`_ratio`).
    """
    y1 = trajectories.agent_position[:, 1:]
    inside = np.all((y1 >= trajectories.region_lower) & (y1 <= trajectories.region_upper), axis=(2, 3))
    gap = trajectories.agent_position[:, :-1] - trajectories.vehicle_position[:, :-1, None, :]
    d = np.sqrt(np.einsum("ktnj,ktnj->ktn", gap, gap)).min(axis=2)
    step = np.diff(trajectories.vehicle_position, axis=1)
    speed = np.sqrt(np.einsum("ktj,ktj->kt", step, step)) / dt
    masks = [(f"{lo:g}-{hi:g} m", (d >= lo) & (d < hi)) for lo, hi in zip(bins[:-1], bins[1:])]
    masks.append((f"at rest within {near:g} m", (d < near) & (speed < stopped_speed)))
    out = []
    for label, m in masks:
        r = m.sum(axis=1)
        keep = r > 0
        entry = {"bin": label, "steps": int(r.sum()), "episodes": int(keep.sum()), "coverage_step": None,
                 "coverage_step_ci95": None}
        if keep.any():
            entry["coverage_step"], entry["coverage_step_ci95"] = _ratio((inside & m).sum(axis=1)[keep], r[keep])
        out.append(entry)
    return out


def clear_steps(vehicle_position: np.ndarray, exit_x: float) -> np.ndarray:
    """First step index at which the vehicle is past ``exit_x`` along the road, -1 if never.

    ``vehicle_position: (K, T + 1, 2)`` -> ``(K,)`` in ``0..T``.

    >>> clear_steps(np.array([[[0.0, 0], [1, 0], [3, 0]], [[0, 0], [0, 0], [0, 0]]]), 2.0).tolist()
    [2, -1]
    """
    past = vehicle_position[:, :, 0] > exit_x
    return np.where(past.any(axis=1), past.argmax(axis=1), -1)


def reference_speeds(scenario, episodes: int, seed: int, shard_size: int) -> np.ndarray:
    """Each episode's reference speed ``u_ref0``, ``(episodes,)``, re-drawn as ``simulate`` draws it.

    Shard ``i`` samples its initial states from ``default_rng(s_i.spawn(2)[0])``,
    ``s_i = shard_seeds(seed, episodes, shard_size)[i]`` (``sparc.simulation._run_shard``); the
    same draw here gives the same speeds without recording any trajectory.
    """
    parts = []
    for seq, size in shard_seeds(seed, episodes, shard_size):
        rng = np.random.default_rng(seq.spawn(2)[0])
        parts.append(scenario.sample_initial(size, rng)[2][:, 0])
    return np.concatenate(parts)


def _spread_floor(n: int, alpha: float, union: bool) -> float:
    """:func:`sparc.conformal.coverage_floor`, for the box by the union bound where ``union``."""
    floor = coverage_floor(n, alpha)
    return 1 - 2 * (1 - floor) if union else floor


@dataclass(frozen=True)
class GuaranteeRow:
    """One controller (or monitor) at one alpha: its metrics and the guarantee it should meet.

    ``metrics``: :func:`sparc.metrics.summarise` of the run. ``guarantee_event``: which coverage
    the guarantee bounds (``"episode"``: every step of an episode; ``"step"``: a step; ``None``:
    no guarantee), ``bound`` its level, ``verdict`` the comparison; ``coverage_step_ci95``: the
    step coverage's interval clustered by episode (:func:`step_coverage`). ``finite_region_area``:
    mean box area over the episodes whose regions stayed finite (``infinite_region_episodes``
    the others). ``cleared``: fraction of the recorded episodes whose vehicle passed the
    crosswalk's far edge within the horizon; ``clear_time_s``: mean time to do so over the
    recorded episodes the reference controller clears, an episode that does not clear counting
    as the horizon (a restricted mean). ``collision_causes``: :func:`attribute_collisions`.
    :meth:`to_dict` gives the metrics' keys beside these.
    """

    variant: str
    loop: str
    metrics: ControllerMetrics
    guarantee: str
    guarantee_event: str | None
    bound: float | None
    verdict: str | None
    coverage_step_ci95: tuple[float, float] | None
    finite_region_area: float | None
    infinite_region_episodes: int
    cleared: float | None
    clear_time_s: float | None
    infeasible_step_rate: float
    collision_causes: dict

    def to_dict(self) -> dict:
        own = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "metrics"}
        return jsonable({**self.metrics.to_dict(), **own})


@dataclass(frozen=True)
class _Variant:
    """How to build a variant at ``alpha`` and which guarantee it carries."""

    make: Callable[[float], Controller]
    event: str | None
    guarantee: str
    bound: Callable[[float], float] | None = None
    floor: Callable[[float], float] | None = None


def _verdict(v: _Variant, alpha, cov: float, ci: tuple[float, float], aci_bound: float | None) -> str | None:
    if v.event is None:
        return None
    bound, hi = v.bound(alpha), ci[1]
    if aci_bound is not None:
        miss = 1 - cov
        return (f"holds: mean miss {miss:.3f} within alpha +- {aci_bound:.2f}" if abs(miss - alpha) <= aci_bound
                else f"FAILS: mean miss {miss:.3f} outside alpha +- {aci_bound:.2f}")
    if hi >= bound:
        return "holds"
    if v.floor is not None and hi >= v.floor(alpha):
        return "below nominal, within one calibration set's spread"
    return "FAILS"


def _row(key: str, loop: str, v: _Variant, sim: SimulationResult, clear: np.ndarray | None,
         ref_clear: np.ndarray | None, dt: float, horizon: int, aci_bound: float | None) -> GuaranteeRow:
    s, metrics = sim.summary, summarise(sim)
    has_region = metrics.coverage_step is not None
    ci_step, area, infinite, verdict = None, None, 0, None
    if has_region:
        ci_step = step_coverage(s)[1]
        finite = np.isfinite(s.region_area)
        infinite = int(np.sum(~finite))
        area = float(np.mean(s.region_area[finite])) if finite.any() else float("inf")
        if v.event is not None:
            cov, ci = ((metrics.coverage_episode, metrics.coverage_episode_ci95) if v.event == "episode"
                       else (metrics.coverage_step, ci_step))
            verdict = _verdict(v, metrics.alpha, cov, ci, aci_bound)
    cleared = clear_time = None
    if clear is not None and len(clear):
        cleared = float(np.mean(clear >= 0))
        if ref_clear is not None and np.any(ref_clear >= 0):
            steps = np.where(clear >= 0, clear, horizon)[ref_clear >= 0]
            clear_time = float(np.mean(steps) * dt)
    return GuaranteeRow(
        variant=key, loop=loop, metrics=metrics, guarantee=v.guarantee,
        guarantee_event=v.event if has_region else None,
        bound=v.bound(metrics.alpha) if v.bound is not None and has_region else None, verdict=verdict,
        coverage_step_ci95=ci_step, finite_region_area=area, infinite_region_episodes=infinite, cleared=cleared,
        clear_time_s=clear_time,
        infeasible_step_rate=float(s.infeasible_steps.sum() / (s.region_steps.sum() if has_region
                                                                else sim.episodes * horizon)),
        collision_causes=attribute_collisions(s, has_region))


# ---------------------------------------------------------------------------------------------- run

@dataclass
class GuaranteeStudyResult:
    """What :func:`run` produced: the results document, the rows and the output directory."""

    results: dict
    rows: list[GuaranteeRow]
    sweep: list[GuaranteeRow]
    out: Path | None

    def to_dict(self) -> dict:
        return self.results


class _Study:
    """The trained predictors, calibrators and variants of one run."""

    def __init__(self, config: GuaranteeStudyConfig, executor: Executor | None):
        self.config, self.executor = config, executor
        self.scenario = config.scenario
        self.seeds = config.seeds()
        self.timings: dict[str, float] = {}
        self.filter = config.safety_filter()
        self.recalibrations: dict[float, object] = {}
        self.near: dict[tuple[str, str], list[dict]] = {}

    def train_and_calibrate(self) -> None:
        """The joint fit of :func:`sparc.pipeline.fit` on the collected data, the decoupled twin
        trained on the same samples with the same recipe and seed, and the calibrations of both."""
        cfg, scenario, fit_config = self.config, self.scenario, self.config.fit
        start = time.perf_counter()
        data = collect_data(scenario, fit_config, collection=cfg.collection, executor=self.executor,
                            progress=cfg.progress)
        collected = time.perf_counter() - start
        self.fitted = fit(scenario, fit_config, collection=cfg.collection, data=data, executor=self.executor,
                          progress=cfg.progress)
        self.joint, self.joint_training = self.fitted.predictor, self.fitted.training
        self.timings.update(self.fitted.timings, collect=collected + self.fitted.timings["collect"])
        start = time.perf_counter()
        parts = collect_splits(scenario, fit_config, data=data)
        x, y = training_samples(parts["train"], fit_config.history)
        xv, yv = training_samples(parts["val"], fit_config.history)
        log.info("training the decoupled predictor on %d samples", len(x))
        self.decoupled, decoupled_training = train_decoupled(x, y, fit_config.train, seed=self.seeds["train"],
                                                             val_inputs=xv, val_targets=yv, progress=cfg.progress)
        self.decoupled_training = decoupled_training.to_dict()
        self.timings["train"] += time.perf_counter() - start
        start = time.perf_counter()
        cal, fitted = {}, self.fitted.calibrators
        for pred_name, pred in (("joint", self.joint), ("decoupled", self.decoupled)):
            train_res, cal_res = residuals(pred, parts["train"]), residuals(pred, parts["cal"])
            for score in SCORES:
                cal[pred_name, "trajectory", score] = (fitted[score] if pred_name == "joint" else
                                                       ConformalCalibrator(score).fit(train_res).conformalize(cal_res))
                if pred_name == "joint":
                    for kind, made in (("step_index", StepIndexCalibrator(score)),
                                       ("one_step", OneStepCalibrator(score, seed=self.seeds["one_step"]))):
                        cal[pred_name, kind, score] = made.fit(train_res).conformalize(cal_res)
        self.calibrators = cal
        self.timings["calibrate"] += time.perf_counter() - start
        self.variants = self._variants()
        self.reach_v_max = ReachableSetController.from_agent(scenario.agent, self.filter, scenario.dt,
                                                             k=cfg.reach_sigmas).v_max

    def _recalibrated(self, alpha: float) -> SPARCController:
        if alpha not in self.recalibrations:
            recalibration = dataclasses.replace(self.config.recalibration, seed=self.seeds["recalibrate"])
            result = recalibrate_closed_loop(self.fitted, self.scenario, self.filter, "joint", alpha,
                                             recalibration, name="sparc_recalibrated",
                                             certify_result=False, executor=self.executor)
            self.recalibrations[alpha] = result
            self.timings["recalibrate"] = self.timings.get("recalibrate", 0.0) + result.seconds
        result = self.recalibrations[alpha]
        if result.radius is None:
            raise ConfigError(f"closed-loop recalibration at alpha={alpha:g} found no verified radius in "
                              f"{self.config.recalibration.max_iterations} iterations; raise "
                              "recalibration.max_iterations")
        return self.fitted.with_closed_loop(result).controller("joint", alpha, self.filter, name="sparc_recalibrated")

    def _variants(self) -> dict[str, _Variant]:
        cal, f, dt, joint = self.calibrators, self.filter, self.scenario.dt, self.joint
        cfg, steps = self.config, self.scenario.steps
        n = cfg.fit.cal_trajectories
        n_recal = cfg.recalibration.trajectories
        one = lambda a: 1 - a  # noqa: E731
        two = lambda a: max(1 - 2 * a, 0.0)  # noqa: E731
        per_step, per_episode = reachable_set_coverage(cfg.reach_sigmas, steps)
        out = {
            "reference": _Variant(lambda a: ReferenceController(), None, "none"),
            "vanilla_cbf": _Variant(lambda a: SPARCController.vanilla(joint, f, dt), None, "none (point prediction)"),
            "robust_reach": _Variant(
                lambda a: ReachableSetController.from_agent(self.scenario.agent, f, dt, k=cfg.reach_sigmas),
                "episode", f"model-based: step >= {per_step:.4f}, episode >= {per_episode:.4f} (union bound)",
                lambda a: per_episode),
        }
        for score in SCORES:
            bound, union = (two, True) if score == "paper" else (one, False)
            what = "box by union bound >= 1 - 2 alpha" if union else "box >= 1 - alpha"
            out[f"sparc_{score}"] = _Variant(
                lambda a, s=score: SPARCController.calibrated(joint, cal["joint", "trajectory", s], a, f, dt),
                "episode", f"per episode, {what}", bound, lambda a, u=union: _spread_floor(n, a, u))
            out[f"step_index_{score}"] = _Variant(
                lambda a, s=score: StepIndexSPARC(joint, cal["joint", "step_index", s], a, f, dt),
                "step", f"per step, each t, {what}", bound, lambda a, u=union: _spread_floor(n, a, u))
            out[f"one_step_{score}"] = _Variant(
                lambda a, s=score: SPARCController(joint, cal["joint", "one_step", s].radius(a), f, dt,
                                                   name="sparc_one_step", score=s, alpha=a),
                "step", f"per step, averaged over t, {what}", bound, lambda a, u=union: _spread_floor(n, a, u))
            out[f"decoupled_{score}"] = _Variant(
                lambda a, s=score: DecoupledController(self.decoupled, cal["decoupled", "trajectory", s], a, f, dt),
                "episode", f"per episode, {what}, marginal over vehicle speeds", bound,
                lambda a, u=union: _spread_floor(n, a, u))
        out["recalibrated_joint"] = _Variant(
            self._recalibrated, "episode", "per episode, box >= 1 - alpha at the fixed point", one,
            lambda a: _spread_floor(n_recal, a, False))
        out["aci_joint"] = _Variant(
            lambda a: ACIController(joint, cal["joint", "one_step", "joint"], a, f, dt, eta=cfg.aci_eta),
            "step", f"time-average miss -> alpha; per episode |mean miss - alpha| <= "
                    f"(max(alpha, 1 - alpha) + eta) / (eta T), eta={cfg.aci_eta:g}", one)
        return out

    def simulate(self, controller: Controller, episodes: int, record: int) -> SimulationResult:
        cfg = self.config
        log.info("evaluating %s score=%s alpha=%s on %d episodes", controller.name, controller.score,
                 controller.alpha, episodes)
        return simulate(self.scenario, controller, episodes=episodes, seed=self.seeds["evaluate"],
                        shard_size=cfg.shard_size, record=record, progress=cfg.progress, executor=self.executor)

    def evaluate(self, key: str, alpha: float, loop: str, episodes: int, ref_clear, *,
                 near: bool = False) -> tuple[GuaranteeRow, SimulationResult, np.ndarray | None]:
        """Run variant ``key`` at ``alpha`` in ``loop`` ("closed" or "open"); the row, the run (its
        trajectories dropped) and the clear steps of the recorded episodes. ``near``: also keep
        :func:`near_vehicle_coverage` in ``self.near[key, loop]``."""
        v = self.variants[key]
        ctl = v.make(alpha)
        if loop == "open":
            ctl = OpenLoopMonitor(ctl)
        record = min(self.config.clear_episodes, episodes) if (loop == "closed" or near) else 0
        sim = self.simulate(ctl, episodes, record)
        scenario = self.scenario
        clear = None
        if sim.trajectories is not None:
            if loop == "closed":
                clear = clear_steps(sim.trajectories.vehicle_position,
                                    scenario.crosswalk_centre + 0.5 * scenario.crosswalk_width)
            if near:
                self.near[key, loop] = near_vehicle_coverage(sim.trajectories, scenario.dt, scenario.stopped_speed)
            sim.trajectories = None
        inner = ctl.inner if isinstance(ctl, OpenLoopMonitor) else ctl
        aci = inner.miss_rate_bound(scenario.steps) if isinstance(inner, ACIController) else None
        row = _row(key, loop, v, sim, clear, ref_clear if ref_clear is not None else clear, scenario.dt,
                   scenario.steps, aci)
        return row, sim, clear


_TABLE_VARIANTS = ("reference", "vanilla_cbf", "sparc_paper", "sparc_joint", "step_index_paper", "step_index_joint",
                   "one_step_paper", "one_step_joint", "decoupled_paper", "decoupled_joint", "recalibrated_joint",
                   "aci_joint", "robust_reach")


def _subset(summary: EpisodeSummary, mask: np.ndarray) -> EpisodeSummary:
    return EpisodeSummary(*(getattr(summary, f)[mask] for f in EpisodeSummary.__dataclass_fields__))


def _coverages(summary: EpisodeSummary) -> dict:
    n = len(summary.collision_step)
    covered = int(np.sum(summary.covered_steps == summary.region_steps))
    step, step_ci = step_coverage(summary)
    return {"coverage_episode": covered / n, "coverage_episode_ci95": clopper_pearson(covered, n),
            "coverage_step": step, "coverage_step_ci95": step_ci}


def _shift(sims: dict[str, SimulationResult], keys) -> list[dict]:
    """Coverage on the episodes where the closed-loop filter intervened, closed loop vs open loop.

    Both runs share the episodes and the noise (common random numbers); they differ only after
    the filter's first intervention, so the gap is the closed-loop shift where it can act.
    """
    out = []
    for key in keys:
        closed, opened = sims[key].summary, sims[f"{key}_open"].summary
        mask = closed.active_steps > 0
        if not mask.any():
            continue
        out.append({"variant": key, "intervened_episodes": int(mask.sum()),
                    "closed": _coverages(_subset(closed, mask)), "open": _coverages(_subset(opened, mask))})
    return out


def _coupling(sims: dict[str, SimulationResult], speeds: np.ndarray, edges: np.ndarray) -> list[dict]:
    """Per speed bin: episode and step coverage and collision rate of each run in ``sims``."""
    out = []
    index = np.clip(np.digitize(speeds, edges[1:-1]), 0, len(edges) - 2)
    for label, sim in sims.items():
        s = sim.summary
        for b in range(len(edges) - 1):
            m = index == b
            n = int(m.sum())
            if n == 0:
                continue
            k = int(s.collided[m].sum())
            out.append({"run": label, "speed_lo": float(edges[b]), "speed_hi": float(edges[b + 1]), "episodes": n,
                        **_coverages(_subset(s, m)), "collision_rate": k / n, "collision_ci95": clopper_pearson(k, n)})
    return out


def run(config: GuaranteeStudyConfig = GuaranteeStudyConfig(), out: str | Path | None = None, *,
        executor: Executor | None = None) -> GuaranteeStudyResult:
    """Train, calibrate, recalibrate, evaluate every variant on the same episodes and (if ``out``) write the report.

    Files in ``out``: ``guarantees_table.md``, ``guarantees_table.csv``, ``guarantees.json``,
    ``guarantees_sweep.csv`` and (if ``config.figures``) ``calibration_vs_alpha.png``,
    ``coupling_vs_speed.png``. Shards run on ``executor`` or in this process.
    """
    out = Path(out) if out is not None else None
    study = _Study(config, executor)
    study.train_and_calibrate()
    scenario, alpha, episodes = study.scenario, config.alpha, config.episodes
    start = time.perf_counter()
    rows, sims = [], {}
    ref_row, sims["reference"], ref_clear = study.evaluate("reference", alpha, "closed", episodes, None)
    rows.append(ref_row)
    for key in _TABLE_VARIANTS[1:]:
        row, sims[key], _ = study.evaluate(key, alpha, "closed", episodes, ref_clear, near=key != "vanilla_cbf")
        rows.append(row)
    open_rows = []
    for key in _TABLE_VARIANTS[2:]:
        row, sims[f"{key}_open"], _ = study.evaluate(key, alpha, "open", episodes, None, near=True)
        open_rows.append(row)
    study.timings["evaluate"] = time.perf_counter() - start

    start = time.perf_counter()
    sweep_episodes = config.sweep_episodes or episodes
    sweep_ref_clear = ref_clear
    if sweep_episodes != episodes:
        _, _, sweep_ref_clear = study.evaluate("reference", alpha, "closed", sweep_episodes, None)
    sweep = []
    for a in config.sweep_alphas:
        for key in SWEEP_VARIANTS:
            if a == alpha and sweep_episodes == episodes:
                sweep.append(next(r for r in rows if r.variant == key))
            else:
                sweep.append(study.evaluate(key, a, "closed", sweep_episodes, sweep_ref_clear)[0])
    study.timings["sweep"] = time.perf_counter() - start

    speeds = reference_speeds(scenario, episodes, study.seeds["evaluate"], config.shard_size)
    edges = np.linspace(scenario.speed_min, scenario.speed_max, config.speed_bins + 1)
    coupling = _coupling({"sparc_joint (closed loop)": sims["sparc_joint"],
                          "decoupled_joint (closed loop)": sims["decoupled_joint"],
                          "sparc_joint (open loop)": sims["sparc_joint_open"],
                          "decoupled_joint (open loop)": sims["decoupled_joint_open"]}, speeds, edges)
    radii = {key: np.asarray(cal.radius(alpha)).tolist() for key, cal in
             ((f"{p}/{kind}/{s}", c) for (p, kind, s), c in study.calibrators.items())}
    results = jsonable({
        "sparc_version": __version__, "sparc_sources": sources_digest(), "seed": config.fit.seed, "episodes": episodes,
        "sweep_episodes": sweep_episodes,
        "steps": scenario.steps, "alpha": alpha, "scenario": scenario.to_dict(), "agent": scenario.agent.to_dict(),
        "config": config.to_dict(), "calibration_trajectories": config.fit.cal_trajectories,
        "radius_m_per_s": radii, "reach_v_max_m_per_s": study.reach_v_max.tolist(),
        "recalibration": {str(a): r.to_dict() for a, r in study.recalibrations.items()},
        "training": {name: {"final_train_loss": t["train_loss"][-1],
                            "final_val_loss": t["val_loss"][-1] if t["val_loss"] else None}
                     for name, t in (("joint", study.joint_training), ("decoupled", study.decoupled_training))},
        "rows": [r.to_dict() for r in rows], "open_loop": [r.to_dict() for r in open_rows],
        "sweep": [r.to_dict() for r in sweep], "coupling": coupling,
        "shift": _shift(sims, _TABLE_VARIANTS[2:]),
        "near_vehicle": [{"variant": k, "loop": loop, "bins": v} for (k, loop), v in study.near.items()],
        "timings_s": study.timings,
    })
    result = GuaranteeStudyResult(results, rows + open_rows, sweep, out)
    if out is not None:
        write_report(result, figures=config.figures)
    return result


# ------------------------------------------------------------------------------------------- report

_COLUMNS = ["variant", "guarantee", "collision_%", "collision_ci95_%", "coverage_step_%", "coverage_step_ci95_%",
            "coverage_episode_%", "coverage_episode_ci95_%", "bound_%", "verdict", "region_area_m2", "mean_speed_m_s",
            "cleared_%", "clear_time_s", "infeasible_steps_%", "outside_region", "infeasible", "stopped", "other"]


def _cells(r: dict) -> dict:
    area, causes = r["finite_region_area"], r["collision_causes"]
    area_text = "" if area is None else f"{area:.3f}" + (f" ({r['infinite_region_episodes']} inf)"
                                                        if r["infinite_region_episodes"] else "")
    return {"variant": r["variant"] + ("" if r["loop"] == "closed" else " (open loop)"), "guarantee": r["guarantee"],
            "collision_%": percent(r["collision_rate"]), "collision_ci95_%": interval(r["collision_ci95"]),
            "coverage_step_%": percent(r["coverage_step"]), "coverage_step_ci95_%": interval(r["coverage_step_ci95"]),
            "coverage_episode_%": percent(r["coverage_episode"]),
            "coverage_episode_ci95_%": interval(r["coverage_episode_ci95"]),
            "bound_%": "" if r["bound"] is None else f"{r['guarantee_event']} >= {percent(r['bound'])}",
            "verdict": r["verdict"] or "", "region_area_m2": area_text, "mean_speed_m_s": f"{r['mean_speed']:.2f}",
            "cleared_%": percent(r["cleared"], 1),
            "clear_time_s": "" if r["clear_time_s"] is None else f"{r['clear_time_s']:.2f}",
            "infeasible_steps_%": percent(r["infeasible_step_rate"]),
            "outside_region": "" if causes["outside_region"] is None else str(causes["outside_region"]),
            "infeasible": f"{causes['infeasible']} ({causes['infeasible_at_rest']} at rest)",
            "stopped": str(causes["stopped"]), "other": str(causes["other"])}


def _radius_text(key: str, radius) -> str:
    radius = np.asarray(radius, dtype=float)
    if radius.ndim == 1:
        return f"{key} {np.round(radius, 3).tolist()}"
    return (f"{key} mean over t {np.round(radius.mean(axis=0), 3).tolist()}, range "
            f"{np.round(radius.min(axis=0), 3).tolist()}-{np.round(radius.max(axis=0), 3).tolist()}")


def write_report(result: GuaranteeStudyResult, *, figures: bool = True) -> None:
    """Write the tables, the results document and (if ``figures``) the plots into ``result.out``."""
    out, r = result.out, result.results
    closed = [_cells(x) for x in r["rows"]]
    opened = [_cells(x) for x in r["open_loop"]]
    atomic_write_text(out / "guarantees_table.csv", csv_text(closed + opened, _COLUMNS))
    atomic_write_text(out / "guarantees_sweep.csv",
                      csv_text([dict(_cells(x), alpha=f"{x['alpha']:g}") for x in r["sweep"]],
                               ["alpha"] + _COLUMNS))
    write_json(out / "guarantees.json", r)
    open_cols = ["variant", "guarantee", "coverage_step_%", "coverage_step_ci95_%", "coverage_episode_%",
                 "coverage_episode_ci95_%", "bound_%", "verdict", "region_area_m2"]
    recal = ["| alpha | open-loop radius (m/s) | recalibrated radius (m/s) | iterations | converged | "
             "relative changes |",
             "|---|---|---|---|---|---|"]
    for a, rc in r["recalibration"].items():
        first, last = np.round(rc["radii"][0], 3).tolist(), np.round(rc["radius"], 3).tolist()
        changes = ", ".join(f"{c:.3f}" for c in rc["changes"])
        recal.append(f"| {float(a):g} | {first} | {last} | {rc['iterations']} | {rc['converged']} | {changes} |")
    coupling = ["| run | speed (m/s) | episodes | episode coverage % [CI] | step coverage % [CI] | collision % [CI] |",
                "|---|---|---|---|---|---|"]
    for c in r["coupling"]:
        coupling.append(f"| {c['run']} | {c['speed_lo']:.1f}-{c['speed_hi']:.1f} | {c['episodes']} | "
                        f"{percent(c['coverage_episode'])} {interval(c['coverage_episode_ci95'])} | "
                        f"{percent(c['coverage_step'])} {interval(c['coverage_step_ci95'])} | "
                        f"{percent(c['collision_rate'])} {interval(c['collision_ci95'])} |")
    shift = ["| variant | intervened episodes | closed-loop episode cov. % [CI] | open-loop episode cov. % [CI] | "
             "closed-loop step cov. % [CI] | open-loop step cov. % [CI] |", "|---|---|---|---|---|---|"]
    for c in r["shift"]:
        cl, op = c["closed"], c["open"]
        shift.append(f"| {c['variant']} | {c['intervened_episodes']} | {percent(cl['coverage_episode'])} "
                     f"{interval(cl['coverage_episode_ci95'])} | {percent(op['coverage_episode'])} "
                     f"{interval(op['coverage_episode_ci95'])} | {percent(cl['coverage_step'])} "
                     f"{interval(cl['coverage_step_ci95'])} | {percent(op['coverage_step'])} "
                     f"{interval(op['coverage_step_ci95'])} |")
    near = []
    if r["near_vehicle"]:
        labels = [b["bin"] for b in r["near_vehicle"][0]["bins"]]
        near = ["| variant | loop | " + " | ".join(f"{b}: step cov. % [CI] (steps)" for b in labels) + " |",
                "|---|---|" + "---|" * len(labels)]
        for c in sorted(r["near_vehicle"], key=lambda c: (_TABLE_VARIANTS.index(c["variant"]), c["loop"])):
            near.append(f"| {c['variant']} | {c['loop']} | " + " | ".join(
                f"{percent(b['coverage_step'])} {interval(b['coverage_step_ci95'])} ({b['steps']})"
                for b in c["bins"]) + " |")
    text = [f"# When does the guarantee hold? ({r['episodes']} episodes of {r['steps']} steps, seed {r['seed']}, "
            f"alpha={r['alpha']:g})", "",
            "## Closed loop", "", markdown(closed, _COLUMNS),
            "collision: episodes with a vehicle-pedestrian distance below d_safe at any instant (Clopper-Pearson 95 % "
            "interval). coverage_step: fraction of steps whose true next pedestrian position lay in the region "
            "(interval clustered by episode); coverage_episode: fraction of episodes covered at every step. bound: the "
            "coverage the variant's calibration guarantees, for the event it bounds; verdict compares the event's "
            "interval with it (\"within one calibration set's spread\": below the bound, but above the 0.5 % quantile "
            "of the coverage a single calibration set of this size gives). region_area: mean box area (m^2) over "
            "episodes with finite regions (episodes with an infinite region counted apart). cleared: recorded "
            f"episodes (first {r['config']['clear_episodes']}) whose vehicle passed the crosswalk's far edge within "
            "the horizon; clear_time_s: restricted mean time to do so over the episodes the reference clears (not "
            "cleared = the horizon). Collisions split (exclusive): outside_region (true position outside the region), "
            "infeasible (no input within the bounds met the constraint; the vehicle braked, so it is also at rest), "
            "stopped (covered, feasible, vehicle at rest: the pedestrian walked into it), other (covered, feasible, "
            "moving).", "",
            "## Open loop (vehicle at its reference speed, as in the calibration data)", "",
            markdown(opened, open_cols),
            "## Closed-loop shift: the episodes where the filter intervened", "",
            "Same episodes and noise in both runs; they differ only after the filter's first intervention.", "",
            "\n".join(shift), "",
            f"## Coverage near the vehicle (first {r['config']['clear_episodes']} episodes, recorded)", "",
            "Step coverage by the vehicle-pedestrian distance at the start of the step; the last column: steps "
            "with the vehicle at rest within 3 m, a state the constant-speed calibration data hardly contains.", "",
            "\n".join(near), "",
            "## Closed-loop recalibration (joint score, trajectory level)", "", "\n".join(recal), "",
            f"## Coverage against the reference speed (alpha={r['alpha']:g})", "",
            "Episodes binned by their reference speed u_ref0, re-drawn from the simulation's shard seeds "
            "(sparc.studies.guarantees.reference_speeds).", "", "\n".join(coupling), "",
            f"Radii (m/s) at alpha={r['alpha']:g}: "
            + "; ".join(_radius_text(k, v) for k, v in r["radius_m_per_s"].items())
            + f"; robust reachable box v_max {np.round(r['reach_v_max_m_per_s'], 3).tolist()} m/s.", ""]
    atomic_write_text(out / "guarantees_table.md", "\n".join(text))
    if figures:
        plot_calibration(r["sweep"], out / "calibration_vs_alpha.png")
        plot_coupling(r["coupling"], r["alpha"], out / "coupling_vs_speed.png")


def plot_calibration(sweep: list[dict], path) -> Path:
    """One panel per variant: collision rate and the miscoverage of its guaranteed event against alpha,
    with 95 % intervals and the guaranteed miscoverage line ``1 - bound(alpha)``."""
    from sparc.studies.plotting import pyplot, save_figure

    plt = pyplot()
    variants = list(dict.fromkeys(r["variant"] for r in sweep))
    cols = 4
    fig, axes = plt.subplots(-(-len(variants) // cols), cols, figsize=(4.2 * cols, 3.4 * -(-len(variants) // cols)),
                             squeeze=False)
    for ax, key in zip(axes.flat, variants):
        rows = sorted((r for r in sweep if r["variant"] == key), key=lambda r: r["alpha"])
        a = np.array([r["alpha"] for r in rows])
        col = np.array([r["collision_rate"] for r in rows])
        cci = np.array([r["collision_ci95"] for r in rows])
        ax.errorbar(a, col, yerr=[col - cci[:, 0], cci[:, 1] - col], marker="o", capsize=3, color="tab:red",
                    label="collision rate")
        event = rows[0]["guarantee_event"]
        if event is not None:
            cov = np.array([r[f"coverage_{event}"] for r in rows])
            ci = np.array([r[f"coverage_{event}_ci95"] for r in rows])
            miss = 1 - cov
            ax.errorbar(a, miss, yerr=[miss - (1 - ci[:, 1]), (1 - ci[:, 0]) - miss], marker="s", capsize=3,
                        color="tab:blue", label=f"{event} miscoverage")
            ax.plot(a, [1 - r["bound"] for r in rows], "k--", label=f"guaranteed {event} miscoverage")
        ax.plot(a, a, color="0.6", ls=":", label="y = alpha")
        ax.set_title(key, fontsize=10)
        ax.set_xlabel("alpha")
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(variants):]:
        ax.axis("off")
    fig.suptitle("Closed loop: collision rate and miscoverage against alpha (95 % intervals)")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_coupling(coupling: list[dict], alpha: float, path):
    """Episode coverage (left) and closed-loop collision rate (right) of the decoupled and the joint
    calibration against the episode's reference speed, with 95 % intervals."""
    from sparc.studies.plotting import pyplot, save_figure

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    colours = {"sparc_joint": "tab:blue", "decoupled_joint": "tab:orange"}
    for label in dict.fromkeys(c["run"] for c in coupling):
        rows = [c for c in coupling if c["run"] == label]
        x = np.array([(c["speed_lo"] + c["speed_hi"]) / 2 for c in rows])
        colour, closed = colours[label.split(" ")[0]], "closed" in label
        panels = ((axes[0], "coverage_episode"),) + (((axes[1], "collision_rate"),) if closed else ())
        for ax, field_name in panels:
            v = np.array([c[field_name] for c in rows])
            ci = np.array([c[f"{field_name}_ci95" if field_name != "collision_rate" else "collision_ci95"]
                           for c in rows])
            ax.errorbar(x, v, yerr=[v - ci[:, 0], ci[:, 1] - v], color=colour, ls="-" if closed else "--",
                        marker="o", capsize=3, label=label)
    axes[0].axhline(1 - alpha, color="k", ls=":", label=f"guarantee 1 - alpha = {1 - alpha:g} (marginal)")
    axes[0].set_ylabel("episode coverage")
    axes[1].set_ylabel("collision rate (closed loop)")
    for ax in axes:
        ax.set_xlabel("reference speed of the episode (m/s)")
        ax.legend(fontsize=7)
    fig.suptitle(f"Coupling: the joint and the decoupled calibration by vehicle speed (alpha={alpha:g})")
    return save_figure(fig, path)


def main_from_args(args: argparse.Namespace) -> int:
    """``sparc study guarantees`` (declared in :mod:`sparc.cli`): the config from parsed ``args``, then :func:`run`."""
    from sparc.execution import local_executor, set_threads

    changes = {"fit.seed": args.seed, "figures": not args.no_figures, "progress": not args.quiet}
    if args.episodes is not None:
        changes["episodes"] = args.episodes
    config = (GuaranteeStudyConfig.full if args.full else GuaranteeStudyConfig.default)(**changes)
    set_threads(args.threads)
    executor = local_executor(args.workers)
    try:
        run(config, args.out, executor=executor)
    finally:
        if executor is not None:
            executor.shutdown()
    if not args.quiet:
        sys.stdout.write((args.out / "guarantees_table.md").read_text() + f"\nresults written to {args.out}/\n")
    return 0
