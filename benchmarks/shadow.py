"""Recordings to a deployed filter: ``sparc fit`` then ``sparc shadow``, on CITR and ETH/UCY, side by side.

CITR: the 26 clips with a vehicle, two thirds fitted on (``--test-fraction 1/3``), the rest
replayed with each clip's vehicle as the ego. ETH/UCY: leave one scene out, each of the five in
turn (fit on ``<scene>/train`` and ``<scene>/val``, the other four scenes; replay ``<scene>/test``
with a virtual ego). Both predictors (the coupled model with its vehicle-free fallback, and
constant velocity). Prints one row per run from its ``summary.json``, then CITR's coverage over
other splits of its clips (``--citr-seeds``): one calibration of 3 clips scatters, their mean is the
marginal coverage split conformal promises::

    python benchmarks/shadow.py [--data ../shared/data] [--out shadow-benchmark] [--seed 0] [--citr-seeds 1,2,3,4]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

SCENES = ("eth", "hotel", "univ", "zara1", "zara2")
PREDICTORS = ("coupled", "constant_velocity")


def sparc(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "sparc.cli", *args, "--quiet"], check=True)


def runs(data: Path):
    citr = f"citr:{data / 'citr' / 'trajectories_filtered'}"
    yield "citr", [citr, "--vehicle-clips", "--test-fraction", "0.3333333333333333"], [citr, "--vehicle-clips"]
    for scene in SCENES:
        root = data / "ethucy" / scene
        yield scene, [f"ethucy:{root / 'train'}", f"ethucy:{root / 'val'}"], [f"ethucy:{root / 'test'}"]


def run(args, name: str, fit_data, shadow_data, predictor: str, seed: int) -> dict:
    """``sparc fit`` then ``sparc shadow`` into ``args.out / name``; the summary."""
    out = args.out / name
    fitted = out / "fitted.sparc"
    sparc("fit", "--data", *fit_data, "--predictor", predictor, "--seed", str(seed), "--out", str(fitted))
    sparc("shadow", "--fitted", str(fitted), "--data", *shadow_data, "--alpha", str(args.alpha), "--out", str(out))
    return json.loads((out / "summary.json").read_text())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[1].parent / "shared" / "data")
    parser.add_argument("--out", type=Path, default=Path("shadow-benchmark"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--alpha", type=float, default=0.1)
    parser.add_argument("--citr-seeds", default="1,2,3,4", help="more CITR splits (comma-separated seeds; '' none)")
    args = parser.parse_args(argv)
    rows = []
    for name, fit_data, shadow_data in runs(args.data):
        for predictor in PREDICTORS:
            rows.append((name, predictor, run(args, f"{name}-{predictor}", fit_data, shadow_data, predictor,
                                              args.seed)))
    head = (f"{'data':6} {'predictor':17} {'clips':>5} {'agent-steps':>11} {'of states':>9} {'agents':>6} {'max':>4} "
            f"{'coverage [95% CI]':>24} {'by':>5} {'ACI':>6} {'area m2':>7} {'interv.':>7} {'infeas.':>7} "
            f"{'p50 ms':>6} {'p95 ms':>6}")
    print(head)
    for name, predictor, s in rows:
        lo, hi = s["coverage_ci"]
        aci = s["aci"]["coverage"] if s["aci"] else float("nan")
        print(f"{name:6} {predictor:17} {s['clips']:5d} {s['agent_steps']:11d} {s['pedestrian_states']:9d} "
              f"{s['agents']:6d} {s['max_agents']:4d} {s['coverage']:10.4f} [{lo:.4f}, {hi:.4f}] "
              f"{s['coverage_cluster']:>5} {aci:6.4f} {s['region_area_m2']:7.3f} {s['interventions']:7.4f} "
              f"{s['infeasible']:7.4f} {s['latency_ms']['p50']:6.2f} {s['latency_ms']['p95']:6.2f}")
    seeds = [int(s) for s in args.citr_seeds.split(",") if s.strip()]
    if seeds:
        name, fit_data, shadow_data = next(runs(args.data))
        print(f"\nCITR coverage over splits of its clips (seed {args.seed} above, then {seeds}):")
        for predictor in PREDICTORS:
            covers = [next(s for n, p, s in rows if n == name and p == predictor)["coverage"]]
            covers += [run(args, f"{name}-{predictor}-seed{seed}", fit_data, shadow_data, predictor, seed)["coverage"]
                       for seed in seeds]
            mean = sum(covers) / len(covers)
            print(f"  {predictor:17} " + " ".join(f"{c:.4f}" for c in covers) + f"   mean {mean:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
