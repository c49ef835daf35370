"""Guarantees measured: does every printed coverage hold as printed, and does the certificate test what it says?

    python benchmarks/guarantees.py [--quick] [--only recalibration,certificate] [--out FILE]

Prints one JSON object per figure and a table, and writes them to ``--out`` (default
``benchmarks/results/guarantees.json``). Groups:

* ``recalibration``: on :class:`AuthorsScenario` and :class:`CrosswalkScenario`, one fit through
  the public route ``fit(scenario, FitConfig(horizon=15))`` (data at the fit's collection: for the
  authors' scenario reference speeds uniform in [0, 15] m/s), then a pool of fresh trajectories of
  the calibration's distribution; each of ``recalibrations`` random splits of the pool calibrates
  the one-step scores with ``sparc.pipeline.calibrate`` on ``n`` trajectories and counts, on the
  rest, the trajectories whose one-step boxes held the pedestrians at **every step with a
  region** (every step before the episode finished; the ``"episode"`` event the tables print):
  the ``joint`` box, and each coordinate of the ``paper`` box. Split conformal holds given the
  pool, so the mean coverage over splits is ``k / (n + 1)`` exactly; one split's test coverage
  follows the beta-binomial law of ``m`` test trajectories around a ``Beta(k, n + 1 - k)``
  coverage, whose central 95 % is the band printed.
* ``certificate``: the false-failure rate of :class:`sparc.closed_loop.Certificate` on
  ``seeds`` independent calibrations of a crosswalk whose pedestrians ignore the vehicle (open
  loop and closed loop are then one distribution: every calibration is correct in closed loop),
  with its 95 % interval; and its failure rate with the same open-loop calibration deployed among
  :class:`BrakeReactivePedestrian` s, who hurry across once the vehicle brakes (closed-loop shift,
  recalibration switched off).

``--quick`` runs tiny sizes: its figures say nothing, it checks that the script runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.stats import betabinom

from sparc._io import write_json
from sparc.closed_loop import certify
from sparc.conformal import conformal_rank
from sparc.control import SPARCController
from sparc.data import TrajectoryDataset, collect
from sparc.metrics import clopper_pearson
from sparc.mlp import TrainConfig
from sparc.models import AuthorsScenario, BrakeReactivePedestrian, CrosswalkScenario, PedestrianConfig
from sparc.pipeline import FitConfig, calibrate, fit
from sparc.safety import SafetyFilter

HERE = Path(__file__).resolve().parent
ALPHAS = (0.1, 0.2)


@dataclasses.dataclass(frozen=True)
class Sizes:
    fit: FitConfig = FitConfig(horizon=15)
    pool: int = 3_000
    n: int = 1_000
    recalibrations: int = 200
    seeds: int = 400
    shifted_seeds: int = 100
    certify_episodes: int = 2_000
    steps: int = 100

    @classmethod
    def quick(cls) -> Sizes:
        return cls(fit=FitConfig(train_trajectories=40, val_trajectories=10, cal_trajectories=50, horizon=15,
                                 train=TrainConfig(epochs=1)), pool=120, n=50, recalibrations=5, seeds=4,
                   shifted_seeds=2, certify_episodes=60, steps=30)


def _one_step_coverage(scenario, collection, sizes: Sizes, seed: int) -> list[dict]:
    """The ``recalibration`` group's figures for one scenario (module docstring)."""
    start = time.perf_counter()
    fitted = fit(scenario, dataclasses.replace(sizes.fit, seed=seed), collection=collection)
    train = collect(collection or scenario, 50, seed=seed + 1)  # only fixes the scales of calibrate()
    pool = collect(collection or scenario, sizes.pool, seed=seed + 2)
    traj, dt = pool.trajectories, pool.dt
    windows, _ = pool.windows(fitted.config.history)
    velocity = fitted.predictor.predict(windows.reshape(-1, *windows.shape[2:])).reshape(*windows.shape[:2], -1, 2)
    y, live = traj.agent_position, traj.valid()
    rng = np.random.default_rng(seed + 3)
    found = {(score, a): [] for score in ("joint", "paper") for a in ALPHAS}
    for _ in range(sizes.recalibrations):
        order = rng.permutation(len(pool))
        part = TrajectoryDataset(traj.take(np.sort(order[:sizes.n])), dt, pool.scenario, pool.agent)
        test = order[sizes.n:]
        cals = calibrate(fitted.predictor, train, part, horizon=fitted.config.horizon, seed=0)
        for (score, a), out in found.items():
            region = cals[score].predict_region(y[test, :-1].reshape(-1, y.shape[2], 2),
                                                velocity[test].reshape(-1, y.shape[2], 2), dt, a)
            nxt = y[test, 1:].reshape(-1, y.shape[2], 2)
            inside = ((region.lower <= nxt) & (nxt <= region.upper)).all(axis=1)  # every agent, per coordinate
            inside = inside.reshape(len(test), -1, 2) | ~live[test][..., None]  # (test, T, 2)
            every_step = inside.all(axis=1)
            out.append(every_step.all(axis=1).mean() if score == "joint" else every_step.mean(axis=0))
    seconds = time.perf_counter() - start
    rows = []
    m = sizes.pool - sizes.n
    for (score, a), values in found.items():
        values = np.asarray(values)
        k = conformal_rank(sizes.n, a)
        expected = k / (sizes.n + 1)
        lo, hi = (betabinom.ppf(q, m, k, sizes.n + 1 - k) / m for q in (0.025, 0.975))
        for c, column in enumerate([values] if score == "joint" else [values[:, 0], values[:, 1]]):
            what = "box" if score == "joint" else ("x", "y")[c]
            inside = float(np.mean((column >= lo) & (column <= hi)))
            rows.append({"name": f"coverage_{type(scenario).__name__}_{score}_{what}_alpha{a:g}",
                         "scenario": type(scenario).__name__, "score": score, "coverage": what, "alpha": a,
                         "nominal": 1 - a, "expected": expected, "mean": float(column.mean()),
                         "min": float(column.min()), "max": float(column.max()), "band95": [lo, hi],
                         "within_band": inside, "recalibrations": len(column), "n": sizes.n, "test": m,
                         "met": bool(abs(column.mean() - expected) <= 0.005), "seconds": seconds})
    return rows


def bench_recalibration(sizes: Sizes) -> list[dict]:
    authors = AuthorsScenario()
    collection = dataclasses.replace(authors, reference_speed=None)
    return (_one_step_coverage(authors, collection, sizes, seed=11)
            + _one_step_coverage(CrosswalkScenario(), None, sizes, seed=12))


def _certificate_failures(scenario, collection, predictor, sizes: Sizes, seeds: int, alpha: float) -> dict:
    """How often :func:`sparc.closed_loop.certify` fails the open-loop joint radius of ``seeds``
    independent calibrations (``n`` trajectories of ``collection`` each) deployed in ``scenario``."""
    cbf = SafetyFilter(system=scenario.system, d_safe=scenario.d_safe)
    train = collect(collection, 50, seed=1)
    failures, levels, pvalues = 0, [], []
    for s in range(seeds):
        cal = calibrate(predictor, train, collect(collection, sizes.n, seed=1000 + 2 * s), seed=0)["joint"]
        ctl = SPARCController(predictor, cal.radius(alpha), cbf, scenario.dt, score="joint", alpha=alpha,
                              event=cal.event)
        cert = certify(scenario, ctl, alpha, episodes=sizes.certify_episodes, seed=1001 + 2 * s, calibration=cal.n)
        failures += not cert.holds
        levels.append(cert.level)
        pvalues.append(cert.p_value)
    lo, hi = clopper_pearson(failures, seeds)
    return {"seeds": seeds, "failures": failures, "rate": failures / seeds, "rate_ci95": [lo, hi],
            "mean_level": float(np.mean(levels)), "nominal": 1 - alpha,
            "expected": conformal_rank(sizes.n, alpha) / (sizes.n + 1)}


def bench_certificate(sizes: Sizes) -> list[dict]:
    alpha = 0.1
    ignoring = PedestrianConfig(slow_down=0.0, evade_speed=0.0, keep_away_speed=0.0)  # phi independent of the vehicle
    unshifted = CrosswalkScenario(steps=sizes.steps, pedestrian=ignoring)
    small = FitConfig(train_trajectories=300, val_trajectories=50, cal_trajectories=50, train=TrainConfig(epochs=5))
    start = time.perf_counter()
    predictor = fit(unshifted, small).predictor
    null = _certificate_failures(unshifted, unshifted, predictor, sizes, sizes.seeds, alpha)
    null_seconds = time.perf_counter() - start
    reactive = CrosswalkScenario(steps=sizes.steps, agent_model=BrakeReactivePedestrian())
    start = time.perf_counter()
    predictor = fit(reactive, small).predictor
    shifted = _certificate_failures(reactive, reactive, predictor, sizes, sizes.shifted_seeds, alpha)
    return [{"name": "certificate_false_failure_rate", "value": null["rate"], "target": "interval contains 0.05",
             "met": null["rate_ci95"][0] <= 0.05 <= null["rate_ci95"][1], "seconds": null_seconds, **null},
            {"name": "certificate_failure_rate_shifted", "value": shifted["rate"], "target": ">= 0.95",
             "met": shifted["rate"] >= 0.95, "seconds": time.perf_counter() - start, **shifted}]


GROUPS = {"recalibration": bench_recalibration, "certificate": bench_certificate}


def _table(rows: list[dict]) -> str:
    lines = []
    cov = [r for r in rows if r["name"].startswith("coverage_")]
    if cov:
        lines += ["| scenario | score | coverage | alpha | mean % | expected k/(n+1) % | 95 % band of one split % | "
                  "splits in band % | within 0.5 pt |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        lines += [f"| {r['scenario']} | {r['score']} | {r['coverage']} | {r['alpha']:g} | {100 * r['mean']:.2f} | "
                  f"{100 * r['expected']:.2f} | [{100 * r['band95'][0]:.2f}, {100 * r['band95'][1]:.2f}] | "
                  f"{100 * r['within_band']:.1f} | {r['met']} |" for r in cov]
    for r in rows:
        if r["name"].startswith("certificate_"):
            lines.append(f"{r['name']}: {r['failures']}/{r['seeds']} = {100 * r['rate']:.1f} % "
                         f"[{100 * r['rate_ci95'][0]:.1f}, {100 * r['rate_ci95'][1]:.1f}] (target {r['target']}; "
                         f"mean certified level {100 * r['mean_level']:.2f} %)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny sizes: checks that the script runs")
    parser.add_argument("--only", default=",".join(GROUPS), help=f"comma-separated groups: {', '.join(GROUPS)}")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "guarantees.json")
    args = parser.parse_args(argv)
    groups = args.only.split(",")
    unknown = [g for g in groups if g not in GROUPS]
    if unknown:
        parser.error(f"unknown group(s) {unknown!r} in --only; choose from {', '.join(GROUPS)}")
    sizes = Sizes.quick() if args.quick else Sizes()
    rows = []
    for group in groups:
        for row in GROUPS[group](sizes):
            print(json.dumps(row), flush=True)
            rows.append(row)
        write_json(args.out, {"quick": args.quick, "figures": rows})
    print(_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
