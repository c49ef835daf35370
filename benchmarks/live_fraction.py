"""How much of the authors' benchmark's stepping is on finished episodes (issue "Speed II").

For N = 1, 3, 9 pedestrians, one shard of ``--episodes`` episodes of :class:`AuthorsScenario` under the
reference and under SPARC (path filter, ``horizon_agent`` at alpha 0.15, a small fit): the shard's
wall time (median of 3, after an untimed warm-up), the loop's steps, the rows it stepped (the batch
at each step, summed) and the live share of those (episode-steps before the episode finished), and
under cProfile the cumulative seconds of each pass that runs on every row still stepped (agent
model, system step, collision test, history window, tally) against the controller's, which acts on
the rows that can still change a result only; the last column is ``(1 - live)`` times the every-row
passes, what stepping only live rows could still save. Run it on older code beside the current one
(``git worktree add /tmp/old REV; PYTHONPATH=/tmp/old/src python benchmarks/live_fraction.py``) to
compare::

    python benchmarks/live_fraction.py [--episodes 5000] [--counts 1,3,9] [--bisections 8]
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import statistics
import time

from sparc import FitConfig, fit
from sparc.control import ReferenceController
from sparc.mlp import TrainConfig
from sparc.models import AuthorsScenario
from sparc.safety import PathFilter
from sparc.simulation import simulate

#: the passes over every row, by the function that does them (file suffix, name)
PASSES = {"agent model": ("social_force.py", "step"), "system step": ("systems.py", "step"),
          "collision test": ("scenarios.py", "collided"), "history window": ("prediction.py", "push"),
          "tally": ("metrics.py", "step"), "controller": ("control.py", "act"),
          "its path filter": ("safety.py", "__call__")}
#: the passes of the controller, which acts on the rows that can still change a result only
CONTROLLER = ("controller", "its path filter")


def profile(scenario, controller, episodes: int) -> tuple[float, float, int, int, dict]:
    """``(seconds, live share of stepped rows, loops, stepped rows, {pass: cumulative s})`` of one shard."""
    from sparc.runtime import Runtime

    simulate(scenario, controller, episodes=64, seed=12)  # untimed: the compiled kernels load
    seconds = []
    for _ in range(3):
        start = time.perf_counter()
        simulate(scenario, controller, episodes=episodes, seed=11, shard_size=episodes)
        seconds.append(time.perf_counter() - start)
    act_batch, stepped = Runtime.act_batch, []

    def counted(self, x, *args, **kwargs):
        stepped.append(len(x))
        return act_batch(self, x, *args, **kwargs)

    Runtime.act_batch = counted
    profiler = cProfile.Profile()
    try:
        profiler.enable()
        result = simulate(scenario, controller, episodes=episodes, seed=11, shard_size=episodes)
        profiler.disable()
    finally:
        Runtime.act_batch = act_batch
    times = {}
    for (path, _, name), (_, _, _, cumulative, _) in pstats.Stats(profiler).stats.items():
        for label, (suffix, fn) in PASSES.items():
            if path.endswith(suffix) and name == fn:
                times[label] = times.get(label, 0.0) + cumulative
    rows = sum(stepped)
    return statistics.median(seconds), float(result.summary.length.sum()) / rows, len(stepped), rows, times


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=5000)
    parser.add_argument("--counts", default="1,3,9", help="pedestrian counts (default 1,3,9)")
    parser.add_argument("--bisections", type=int, default=PathFilter.bisections,
                        help="the path filter's bisections on the margin where no input keeps d_safe (default "
                             f"{PathFilter.bisections}; 0 shows what the bisection costs)")
    args = parser.parse_args(argv)
    print(f"{'N':>2} {'controller':10} {'shard s':>7} {'steps':>5} {'rows stepped':>12} {'live %':>6} "
          + " ".join(f"{k:>15}" for k in PASSES) + f" {'on dead rows s':>14}")
    for n in (int(c) for c in args.counts.split(",")):
        scenario = AuthorsScenario(pedestrians=n)
        fitted = fit(scenario, FitConfig(horizon=15, train_trajectories=300, val_trajectories=50, cal_trajectories=500,
                                         train=TrainConfig(epochs=5)),
                     collection=AuthorsScenario(pedestrians=n, reference_speed=None))
        sparc = fitted.controller("horizon_agent", 0.15, PathFilter(system=scenario.system, d_safe=scenario.d_safe,
                                                                  bisections=args.bisections))
        for name, controller in (("reference", ReferenceController()), ("sparc", sparc)):
            seconds, live, loops, rows, times = profile(scenario, controller, args.episodes)
            every_row = sum(v for k, v in times.items() if k not in CONTROLLER)
            print(f"{n:2d} {name:10} {seconds:7.3f} {loops:5d} {rows:12d} {100 * live:6.1f} "
                  + " ".join(f"{times.get(k, 0.0):14.2f}s" for k in PASSES) + f" {(1 - live) * every_row:14.2f}")
    return 0


if __name__ == "__main__":
    main()
