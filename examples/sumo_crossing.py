"""SPARC at Eclipse SUMO's unsignalised crossing, through the public API (docs/sumo.md).

Fit the per-agent coupled forecaster on SUMO rollouts at constant reference speeds, deploy SPARC
with the path filter on the per-pedestrian regions, and drive the same episodes with and without it::

    python examples/sumo_crossing.py            # 1 500 rollouts to fit, 1 000 episodes per controller (a few minutes)
    python examples/sumo_crossing.py --small    # a few short episodes (seconds; what the test runs)

Needs the sumo extra: ``pip install -c constraints.txt -e ".[sumo]"``.
"""

from __future__ import annotations

import argparse

from sparc import FitConfig, fit
from sparc.control import ReferenceController
from sparc.integrations.sumo import SumoScenario, sumo_driver
from sparc.metrics import summarise
from sparc.simulation import simulate


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--small", action="store_true", help="a few short episodes")
    args = parser.parse_args(argv)
    if args.small:
        scenario = SumoScenario(steps=40, warmup=8.0, max_batch=10)
        config = FitConfig(predictor="coupled", horizon=10, train_trajectories=20, val_trajectories=10,
                           cal_trajectories=30, coupled={"max_epochs": 2})
        episodes = 10
    else:
        scenario = SumoScenario()
        config = FitConfig(predictor="coupled", horizon=15, train_trajectories=400, val_trajectories=100,
                           cal_trajectories=1_000)
        episodes = 1_000
    fitted = fit(scenario, config)
    sparc = fitted.controller("agent", 0.1 if not args.small else 0.2, scenario.path_filter())
    out = {}
    for controller in (ReferenceController(), sparc):
        m = summarise(simulate(scenario, controller, episodes=episodes, seed=1))
        out[m.name] = {"collision_rate": m.collision_rate, "mean_speed": m.mean_speed}
    driver = sumo_driver(scenario, episodes, seed=1)
    out["sumo_driver"] = {"collision_rate": float(driver["collided"].mean()),
                          "mean_speed": float(driver["mean_speed"].mean())}
    for name, row in out.items():
        print(f"{name:12} collisions {100 * row['collision_rate']:6.2f} %   mean speed {row['mean_speed']:.2f} m/s")
    return out


if __name__ == "__main__":
    main()
