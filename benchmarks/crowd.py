"""A crowd that comes and goes at the crosswalk: SPARC's per-agent regions in closed loop.

    python benchmarks/crowd.py [--episodes N] [--quick] [--out FILE]

:class:`sparc.models.CrowdScenario` (8 slots, Poisson arrivals at 0.5/s, pedestrians leaving past the
lane) is fitted with the per-agent coupled forecaster (``FitConfig(predictor="coupled")``) and with
constant velocity, calibrated per history length (:class:`sparc.conformal.AgentCalibrator`, event
``"agent"``), and driven on the same seeds by: the reference (constant speed, no filter), SPARC with
the path filter on the open-loop radii, SPARC on the closed-loop radii
(:func:`sparc.pipeline.recalibrate_closed_loop`, certified on fresh rollouts), SPARC with constant
velocity in place of the coupled model, and SPARC on the ``"agent_episode"`` score (every agent at
every step of an episode, jointly), open and closed loop. Printed per controller: collision rate with its exact 95 %
interval, coverage of its calibrated event with its 95 % interval (``"agent"``: the lowest history
length's, each averaged per episode over the (step, agent) pairs of agents present at the step whose
next positions were seen, then each history length's; ``"horizon_episode"``: episodes), the nominal
level, infeasible steps, mean speed and the mean area of the one-step boxes of the agents present.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from sparc.closed_loop import ClosedLoopConfig
from sparc.control import ReferenceController
from sparc.metrics import class_coverage, summarise
from sparc.models import CrowdScenario
from sparc.pipeline import FitConfig, fit, recalibrate_closed_loop
from sparc.safety import PathFilter
from sparc.simulation import simulate

ALPHA = 0.1
HORIZON = 10


def _by_history_length(summary, controller) -> dict:
    """``{"1": [level, [low, high]], ..., "5+": ...}``: the agent event's coverage per states seen
    (the controller's classes; empty for one without per-agent regions)."""
    last = controller.radius.shape[0] if getattr(controller, "per_agent", False) else 0
    return {f"{c + 1}{'+' if c + 1 == last else ''}": [level, list(ci)]
            for c, (level, ci) in class_coverage(summary).items()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=10_000, help="evaluation episodes per controller")
    parser.add_argument("--quick", action="store_true", help="tiny sizes: checks the script, says nothing")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    args = parser.parse_args(argv)
    quick = args.quick
    scenario = CrowdScenario()
    sizes = dict(train_trajectories=40, val_trajectories=10, cal_trajectories=100) if quick else dict(
        train_trajectories=400, val_trajectories=100, cal_trajectories=1_000)
    closed = ClosedLoopConfig(trajectories=100 if quick else 1_000, certify_trajectories=100 if quick else 2_000)
    episodes = 200 if quick else args.episodes
    path = PathFilter(system=scenario.system, d_safe=scenario.d_safe)
    start = time.perf_counter()
    fits = {name: fit(scenario, FitConfig(**sizes, horizon=HORIZON, predictor=name, seed=args.seed,
                                          coupled={"max_epochs": 2 if quick else 30, "batch_size": 1024}))
            for name in ("coupled", "constant_velocity")}
    fit_seconds = time.perf_counter() - start
    start = time.perf_counter()
    recal = recalibrate_closed_loop(fits["coupled"], scenario, path, "agent", ALPHA, closed)
    recal_seconds = time.perf_counter() - start
    recal_episode = recalibrate_closed_loop(fits["coupled"], scenario, path, "agent_episode", ALPHA, closed)
    controllers = {"reference": ReferenceController(),
                   "sparc_path coupled, open loop": fits["coupled"].controller("agent", ALPHA, path, open_loop=True),
                   "sparc_path constant velocity, open loop": fits["constant_velocity"].controller("agent", ALPHA,
                                                                                                    path),
                   "sparc_path coupled agent_episode, open loop": fits["coupled"].controller("agent_episode", ALPHA,
                                                                                             path)}
    for score, result in (("agent", recal), ("agent_episode", recal_episode)):
        if result.radius is not None:
            label = "coupled" if score == "agent" else "coupled agent_episode"
            controllers[f"sparc_path {label}, closed loop"] = fits["coupled"].with_closed_loop(result).controller(
                score, ALPHA, path)
    rows = {}
    for name, controller in controllers.items():
        sim = simulate(scenario, controller, episodes=episodes, seed=args.seed + 1000)
        m = summarise(sim)
        rows[name] = {"collision_rate": m.collision_rate, "collision_ci95": list(m.collision_ci95),
                      "coverage": m.coverage_event, "coverage_ci95": None if m.coverage_event_ci95 is None
                      else list(m.coverage_event_ci95), "nominal": None if m.alpha is None else 1 - m.alpha,
                      "infeasible_steps": m.infeasible_steps, "mean_speed": m.mean_speed,
                      "mean_region_area_m2": m.mean_region_area, "episodes": m.episodes, "event": m.event,
                      "coverage_by_history_length": _by_history_length(sim.summary, controller)}
    print(f"CrowdScenario: {scenario.pedestrians} slots, arrivals {scenario.arrival_rate}/s, {scenario.steps} steps; "
          f"alpha {ALPHA}, k = {HORIZON}; fits {fit_seconds:.0f} s, closed-loop calibration {recal_seconds:.0f} s "
          f"({recal.iterations} iterations, converged {recal.converged}); {episodes} episodes per controller")
    radius = fits["coupled"].calibrators["agent"].radius(ALPHA)
    print(f"coupled open-loop radius (m/s) at j = 1 per history length: {radius[:, 0].round(3).tolist()}")
    if recal.radius is not None:
        print(f"closed-loop radius at j = 1: {recal.radius[:, 0].round(3).tolist()}")
    for result in (recal, recal_episode):
        if result.certificate is not None:
            c = result.certificate
            print(f"certificate ({c.event}, {c.episodes} fresh episodes, {result.iterations} iterations): "
                  f"{100 * c.level:.2f} % [{100 * c.interval[0]:.2f}, {100 * c.interval[1]:.2f}], p = {c.p_value:.3f}, "
                  f"holds {c.holds}")
    print(f"{'controller':46s} {'collisions %':>22s} {'event':>16s} {'coverage %':>22s} {'infeasible':>10s} "
          f"{'speed':>6s} {'area m2':>8s}")
    for name, r in rows.items():
        lo, hi = r["collision_ci95"]
        cov = "" if r["coverage"] is None else (f"{100 * r['coverage']:.2f} [{100 * r['coverage_ci95'][0]:.2f}, "
                                                 f"{100 * r['coverage_ci95'][1]:.2f}]")
        area = "" if r["mean_region_area_m2"] is None else f"{r['mean_region_area_m2']:.3f}"
        print(f"{name:46s} {100 * r['collision_rate']:6.2f} [{100 * lo:5.2f}, {100 * hi:5.2f}] {r['event'] or '':>16s} "
              f"{cov:>22s} {r['infeasible_steps']:10d} {r['mean_speed']:6.2f} {area:>8s}")
    for name, r in rows.items():
        if r["coverage_by_history_length"]:
            print(f"{name}: agent coverage % by states seen: " + ", ".join(
                f"{a}: {100 * v[0]:.2f} [{100 * v[1][0]:.2f}, {100 * v[1][1]:.2f}]"
                for a, v in r["coverage_by_history_length"].items()))
    if args.out is not None:
        args.out.write_text(json.dumps({"scenario": scenario.to_dict(), "rows": rows, "alpha": ALPHA,
                                        "horizon": HORIZON, "recalibration": recal.to_dict(),
                                        "recalibration_agent_episode": recal_episode.to_dict()}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
