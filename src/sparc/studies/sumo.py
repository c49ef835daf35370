"""``sparc benchmark sumo``: controllers side by side at SUMO's unsignalised crossing, same seeds.

Fit (SUMO rollouts under constant reference speeds drawn uniformly, the paper's collection): the
per-agent coupled forecaster with its vehicle-free fallback, that fallback alone, and constant
velocity; each calibrates the per-pedestrian multi-step ``agent`` event. Controllers, each on ``episodes``
episodes of the same seed (common random numbers up to what the ego's own motion changes in
SUMO): the reference (constant speed, no filter); SUMO's own driver (default speed mode, right of
way by SUMO's junction model, which knows where each person is going: a privileged baseline,
:func:`sparc.integrations.sumo.sumo_driver`); SPARC with the path filter on the coupled regions,
open-loop and closed-loop calibrated (recalibrated on rollouts of itself, certified on fresh
ones); SPARC on decoupled regions (the vehicle-free forecaster alone, calibrated alike) and on
constant-velocity regions; the open-loop coupled rows again with smaller margins
(``margins``: the speed a margin buys). Results: ``OUT/results.json`` (``rows``), ``table.md``
and ``episode.png``; every simulation is stored per shard under ``OUT/shards`` and every fit under
``OUT/fits`` keyed by what made it, so a rerun resumes.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sparc._io import digest, jsonable, write_json
from sparc._validation import check_alpha, check_positive_int
from sparc.closed_loop import ClosedLoopConfig
from sparc.metrics import clopper_pearson, summarise

log = logging.getLogger("sparc")

__all__ = ["SumoBenchmarkConfig", "run"]


def _scenario():
    from sparc.integrations.sumo import SumoScenario

    return SumoScenario()


@dataclass(frozen=True, kw_only=True)
class SumoBenchmarkConfig:
    """Everything the benchmark depends on: ``episodes`` per controller, ``alpha``, the forecasters'
    ``history`` and ``horizon`` (steps), the fit's trajectories, the closed loop's rollouts."""

    episodes: int = 10_000
    alpha: float = 0.1
    history: int = 5
    horizon: int = 15
    train_trajectories: int = 400
    val_trajectories: int = 100
    cal_trajectories: int = 1_000
    closed_loop: ClosedLoopConfig = field(default_factory=lambda: ClosedLoopConfig(trajectories=1_000,
                                                                                   certify_trajectories=2_000))
    seed: int = 0
    scenario: object = field(default_factory=_scenario)
    #: smaller margins (m, the body to the boxes) for the open-loop coupled rows: the speed a margin buys
    margins: tuple[float, ...] = (0.25, 0.1)

    def __post_init__(self):
        for name in ("episodes", "history", "horizon", "train_trajectories", "val_trajectories", "cal_trajectories"):
            check_positive_int(getattr(self, name), f"SumoBenchmarkConfig.{name}")
        check_alpha(self.alpha, "SumoBenchmarkConfig.alpha")

    def fit_config(self, predictor: str):
        from sparc.pipeline import FitConfig

        return FitConfig(predictor=predictor, history=self.history, horizon=self.horizon, seed=self.seed,
                         train_trajectories=self.train_trajectories, val_trajectories=self.val_trajectories,
                         cal_trajectories=self.cal_trajectories)


def _fit(config: SumoBenchmarkConfig, predictor: str, out: Path, executor):
    """The fit of ``predictor``, loaded from ``out/fits`` when one of the same scenario, config and
    sources is there (its name is their digest)."""
    from sparc._io import sources_digest
    from sparc.pipeline import FittedSPARC, fit

    fit_config = config.fit_config(predictor)
    key = digest({"scenario": config.scenario.to_dict(), "config": fit_config.to_dict(), "sources": sources_digest()})
    path = out / "fits" / f"{predictor}-{key[:16]}.sparc"
    if path.exists():
        return FittedSPARC.load(path, scenario=config.scenario)
    log.info("fitting %s on SUMO rollouts", predictor)
    fitted = fit(config.scenario, fit_config, executor=executor, progress=True)
    fitted.save(path)
    return fitted


def _row(name: str, metrics, nominal, extra: dict) -> dict:
    lo, hi = metrics.collision_ci95
    row = {"controller": name, "episodes": metrics.episodes, "collision_rate": metrics.collision_rate,
           "collision_ci": [lo, hi], "mean_speed": metrics.mean_speed, "coverage": metrics.coverage_event,
           "coverage_ci": None if metrics.coverage_event_ci95 is None else list(metrics.coverage_event_ci95),
           "event": metrics.event, "nominal": nominal, "infeasible_steps": metrics.infeasible_steps,
           "collisions_while_stopped": metrics.collisions_while_stopped,
           "collisions_infeasible": metrics.collisions_infeasible,
           "collisions_outside_region": metrics.collisions_outside_region}
    return {**row, **extra}


def run(config: SumoBenchmarkConfig, out: Path, *, executor=None) -> dict:
    """Every controller on ``config.episodes`` episodes; writes and returns ``results.json``'s content."""
    from sparc.control import ReferenceController
    from sparc.integrations.sumo import sumo_driver
    from sparc.pipeline import recalibrate_closed_loop
    from sparc.safety import PathFilter
    from sparc.simulation import simulate

    out = Path(out)
    scenario, start = config.scenario, time.perf_counter()
    timings = {}
    fits = {}
    for predictor in ("coupled", "vehicle_free", "constant_velocity"):
        t0 = time.perf_counter()
        fits[predictor] = _fit(config, predictor, out, executor)
        timings[f"fit_{predictor}"] = time.perf_counter() - t0
    path_filter = scenario.path_filter()
    t0 = time.perf_counter()
    closed = recalibrate_closed_loop(fits["coupled"], scenario, path_filter, "agent", config.alpha,
                                     config.closed_loop, executor=executor)
    timings["closed_loop"] = time.perf_counter() - t0
    coupled_closed = fits["coupled"].with_closed_loop(closed)
    controllers = {
        "reference": ReferenceController(),
        "sparc_coupled_open_loop": fits["coupled"].controller("agent", config.alpha, path_filter, open_loop=True,
                                                              name="sparc_coupled_open_loop"),
        "sparc_coupled_closed_loop": coupled_closed.controller("agent", config.alpha, path_filter,
                                                               name="sparc_coupled_closed_loop"),
        "sparc_decoupled": fits["vehicle_free"].controller("agent", config.alpha, path_filter, name="sparc_decoupled"),
        "sparc_constant_velocity": fits["constant_velocity"].controller("agent", config.alpha, path_filter,
                                                                        name="sparc_constant_velocity"),
    }
    for margin in config.margins:
        name = f"sparc_coupled_open_loop_margin_{margin:g}"
        controllers[name] = fits["coupled"].controller(
            "agent", config.alpha, PathFilter(system=scenario.system, d_safe=margin, footprint=scenario.footprint),
            open_loop=True, name=name)
    rows, figure_runs = [], {}
    reference_rate = None
    for name, controller in controllers.items():
        t0 = time.perf_counter()
        result = simulate(scenario, controller, episodes=config.episodes, seed=config.seed + 1, record=1,
                          progress=True, executor=executor, store=out / "shards" / name)
        timings[name] = time.perf_counter() - t0
        metrics = summarise(result, reference_rate)
        reference_rate = metrics.collision_rate if name == "reference" else reference_rate
        s = result.summary
        passed = s.length < scenario.steps
        rows.append(_row(name, metrics, None if name == "reference" else 1 - config.alpha, {
            "pass_time": float(np.mean(s.length[passed]) * scenario.dt) if passed.any() else None,
            "not_passed": float(1 - passed.mean()),
            "interventions": float(s.active_steps.sum() / max(int(s.length.sum()), 1))}))
        figure_runs[name] = result.trajectories
    t0 = time.perf_counter()
    driver = sumo_driver(scenario, config.episodes, seed=config.seed + 1)
    timings["sumo_driver"] = time.perf_counter() - t0
    k = int(driver["collided"].sum())
    rows.insert(1, {"controller": "sumo_driver", "episodes": config.episodes, "collision_rate": k / config.episodes,
                    "collision_ci": list(clopper_pearson(k, config.episodes)),
                    "sumo_collision_rate": float(driver["sumo_collision"].mean()),
                    "mean_speed": float(driver["mean_speed"].mean()),
                    "pass_time": float(np.nanmean(driver["pass_time"])) if np.isfinite(driver["pass_time"]).any()
                    else None,
                    "not_passed": float(np.isnan(driver["pass_time"]).mean()),
                    "collisions_while_stopped": int(driver["stopped_collision"].sum()),
                    "coverage": None, "coverage_ci": None, "event": None, "nominal": None})
    timings["total"] = time.perf_counter() - start
    certificate = None if closed.certificate is None else jsonable(dataclasses.asdict(closed.certificate))
    results = {"config": jsonable({**dataclasses.asdict(dataclasses.replace(config, scenario=None)),
                                   "scenario": scenario.to_dict()}),
               "rows": rows, "closed_loop": {"converged": closed.converged, "iterations": closed.iterations,
                                             "certificate": certificate},
               "timings_s": timings}
    write_json(out / "results.json", results)
    (out / "table.md").write_text(_table(rows))
    _figure(scenario, figure_runs, out / "episode.png")
    return results


def _cell(value, digits=2, scale=100.0):
    return "" if value is None else f"{scale * value:.{digits}f}"


def _table(rows) -> str:
    lines = ["| controller | collisions % [95 % CI] | of them stopped | mean speed m/s | time to pass s | not passed % "
             "| coverage % [95 % CI] | interventions % | infeasible steps |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        ci = r["coverage_ci"]
        cov = "" if r["coverage"] is None else f"{_cell(r['coverage'])} [{_cell(ci[0])}, {_cell(ci[1])}]"
        pass_time = "" if r.get("pass_time") is None else f"{r['pass_time']:.2f}"
        lines.append(f"| {r['controller']} | {_cell(r['collision_rate'])} [{_cell(r['collision_ci'][0])}, "
                     f"{_cell(r['collision_ci'][1])}] | {r.get('collisions_while_stopped', '')} | "
                     f"{r['mean_speed']:.2f} "
                     f"| {pass_time} | {_cell(r.get('not_passed'), 1)} | {cov} | {_cell(r.get('interventions'), 1)} | "
                     f"{r.get('infeasible_steps', '')} |")
    return "\n".join(lines) + "\n"


def _figure(scenario, runs: dict, path: Path) -> None:
    """The first episode of each controller: persons' paths and the ego's speed over time."""
    from sparc.studies.plotting import pyplot, save_figure

    plt = pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.5))
    net = scenario.network
    left.axhspan(-net.lane_width, net.lane_width, color="0.85")
    left.axvspan(net.crossing_x - 0.5 * net.crossing_width, net.crossing_x + 0.5 * net.crossing_width, color="0.7",
                 alpha=0.5)
    for name, tr in runs.items():
        if tr is None:
            continue
        n = int(tr.length[0]) + 1
        right.plot(np.arange(n - 1) * scenario.dt, tr.vehicle_velocity[0, :n - 1, 0], label=name)
        if name == "sparc_coupled_closed_loop":
            for a in range(tr.agent_position.shape[2]):
                left.plot(tr.agent_position[0, :n, a, 0], tr.agent_position[0, :n, a, 1], lw=0.8)
            left.plot(tr.vehicle_position[0, :n, 0], tr.vehicle_position[0, :n, 1], "k", lw=2, label="ego (SPARC)")
    left.set_xlim(net.crossing_x - 40, net.crossing_x + 20)
    left.set_title("SUMO crossing: persons (episode 1), ego under SPARC")
    left.legend(fontsize=8)
    right.set_xlabel("time (s)")
    right.set_ylabel("ego speed (m/s)")
    right.legend(fontsize=8)
    save_figure(fig, path)
