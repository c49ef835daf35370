"""How much of the authors' benchmark's stepping is on finished episodes (issue "Speed II", measure first).

For N = 1, 3, 9 pedestrians, one shard of ``--episodes`` episodes of :class:`AuthorsScenario` under the
reference and under SPARC (path filter, ``horizon_agent`` at alpha 0.15, a small fit), profiled:
the fraction of stepped episode-steps that are live (before the episode finished), and the time of
each pass that runs on every row of the shard to its end (agent model, system step, collision
test, history window, tally; cumulative seconds under cProfile, after an untimed warm-up) against
the controller's, which already acts on live rows only; the last column is ``(1 - live)`` times the
every-row passes, what compaction could save at most::

    python benchmarks/live_fraction.py [--episodes 5000]
"""

from __future__ import annotations

import argparse
import cProfile
import pstats

from sparc import FitConfig, fit
from sparc.control import ReferenceController
from sparc.mlp import TrainConfig
from sparc.models import AuthorsScenario
from sparc.safety import PathFilter
from sparc.simulation import simulate

#: the passes over every row, by the function that does them (file suffix, name)
PASSES = {"agent model": ("social_force.py", "step"), "system step": ("systems.py", "step"),
          "collision test": ("scenarios.py", "collided"), "history window": ("prediction.py", "push"),
          "tally": ("metrics.py", "step"), "controller": ("control.py", "act")}


def profile(scenario, controller, episodes: int) -> tuple[float, dict, int]:
    simulate(scenario, controller, episodes=64, seed=12)  # untimed: the compiled kernels load
    profiler = cProfile.Profile()
    profiler.enable()
    result = simulate(scenario, controller, episodes=episodes, seed=11, shard_size=episodes)
    profiler.disable()
    stats = pstats.Stats(profiler).stats
    times, loops = {}, 0
    for (path, _, name), (_, calls, _, cumulative, _) in stats.items():
        for label, (suffix, fn) in PASSES.items():
            if path.endswith(suffix) and name == fn:
                times[label] = times.get(label, 0.0) + cumulative
                if label == "tally":
                    loops = max(loops, calls)
    live = float(result.summary.length.sum()) / (episodes * loops)
    return live, times, loops


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=5000)
    args = parser.parse_args(argv)
    print(f"{'N':>2} {'controller':10} {'steps run':>9} {'live %':>7} " + " ".join(f"{k:>15}" for k in PASSES)
          + f" {'on dead rows s':>14}")
    for n in (1, 3, 9):
        scenario = AuthorsScenario(pedestrians=n)
        fitted = fit(scenario, FitConfig(horizon=15, train_trajectories=300, val_trajectories=50, cal_trajectories=500,
                                         train=TrainConfig(epochs=5)),
                     collection=AuthorsScenario(pedestrians=n, reference_speed=None))
        sparc = fitted.controller("horizon_agent", 0.15, PathFilter(system=scenario.system, d_safe=scenario.d_safe))
        for name, controller in (("reference", ReferenceController()), ("sparc", sparc)):
            live, times, loops = profile(scenario, controller, args.episodes)
            every_row = sum(v for k, v in times.items() if k != "controller")
            print(f"{n:2d} {name:10} {loops:9d} {100 * live:7.1f} "
                  + " ".join(f"{times.get(k, 0.0):14.2f}s" for k in PASSES) + f" {(1 - live) * every_row:14.2f}")
    return 0


if __name__ == "__main__":
    main()
