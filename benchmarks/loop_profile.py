"""Where the crosswalk's closed loop spends its time beside the MLP's forward pass (issue "Speed II").

The setup of ``benchmarks/run.py``'s throughput group (SPARC, paper score, CBF-QP, the paper's
MLP) in one process with one PyTorch thread: ``--episodes`` episodes in shards of 5000, timed
(median of 3, after a warm-up), then profiled once (cProfile); prints the forward pass alone on
the same windows' shape, the loop-to-forward ratio, and each pass's cumulative seconds and share
of the profiled loop, the rest (Python between them) last::

    python benchmarks/loop_profile.py [--episodes 20000]
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import statistics
import time

#: the passes of one closed-loop step, by the function that does them (file suffix, name)
PASSES = {"forward pass (MLPPredictor.predict)": ("mlp.py", "predict"),
          "safety filter (SafetyFilter.__call__)": ("safety.py", "__call__"),
          "regions (SPARCController, BoxRegion)": ("regions.py", "__init__"),
          "pedestrian model (sample_velocity)": ("pedestrians.py", "sample_velocity"),
          "tally (EpisodeTally.step)": ("metrics.py", "step"),
          "collision test (segment_distance)": ("scenarios.py", "segment_distance"),
          "history window (HistoryBuffer.push)": ("prediction.py", "push"),
          "joint state (joint_state)": ("prediction.py", "joint_state"),
          "system step (AlongPath1D.step)": ("systems.py", "step")}


def main(argv=None) -> int:
    import torch

    from _pool import forward_shard
    from run import BenchConfig, make_setup
    from sparc.simulation import simulate

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20_000)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    setup = make_setup(BenchConfig.full())
    scenario, controller, shard = setup.scenario, setup.controller(), 5000
    steps = args.episodes * scenario.steps
    simulate(scenario, controller, episodes=500, shard_size=500)  # untimed: the kernels load
    loop, forward = [], []
    for _ in range(3):
        start = time.perf_counter()
        simulate(scenario, controller, episodes=args.episodes, shard_size=shard)
        loop.append(time.perf_counter() - start)
        forward.append(sum(forward_shard(setup.predictor, min(shard, args.episodes - i), scenario.steps, i)
                           for i in range(0, args.episodes, shard)))
    loop_s, forward_s = statistics.median(loop), statistics.median(forward)
    print(f"closed loop {steps / loop_s:.3g} episode-steps/s, forward pass alone {steps / forward_s:.3g}: "
          f"ratio {forward_s / loop_s:.2f} ({1e6 * loop_s / steps:.3f} vs {1e6 * forward_s / steps:.3f} us per "
          "episode-step)")
    profiler = cProfile.Profile()
    profiler.enable()
    simulate(scenario, controller, episodes=args.episodes, shard_size=shard)
    profiler.disable()
    stats = pstats.Stats(profiler).stats
    total = sum(cumulative for (_, _, name), (_, _, _, cumulative, _) in stats.items() if name == "_run_shard")
    print(f"profiled: {total:.2f} s in the shards")
    rest = total
    for label, (suffix, fn) in PASSES.items():
        seconds = sum(cumulative for (path, _, name), (_, _, _, cumulative, _) in stats.items()
                      if path.endswith(suffix) and name == fn)
        rest -= seconds
        print(f"  {label:40} {seconds:6.3f} s {100 * seconds / total:5.1f} %")
    print(f"  {'the rest (the loop, the controller, numpy)':40} {rest:6.3f} s {100 * rest / total:5.1f} %")
    return 0


if __name__ == "__main__":
    main()
