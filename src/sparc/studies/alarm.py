"""The online alarm measured: false alarms on exchangeable episodes, detection delay under closed-loop shift.

``sparc study alarm --fitted OUT/authors_1/fitted.sparc`` loads a fit of the authors' benchmark
(:class:`sparc.models.scenarios.AuthorsScenario`, data at reference speeds uniform in
``[0, 15]`` m/s) and feeds :class:`sparc.monitor.ConformalTestMartingale` one score per episode:

* **null** (exchangeable): reference and stream are fresh episodes of the calibration's own
  distribution (collected like the calibration data); each run draws a random split of one pool
  into ``reference`` scores and a stream of ``stream`` episodes. The fraction of runs that ever
  alarm is the false-alarm rate (bound ``delta``; runs share the pool, so the interval is indicative).
* **shift**: the stream is closed-loop episodes of SPARC with the path filter on the fit's
  open-loop ``horizon_agent`` regions at 15 m/s (before any recalibration), in a random order per
  run; the number of episodes until the alarm is the detection delay.

Statistics per episode: ``"drawn"``, the calibration's own score (one uniformly drawn (step,
pedestrian) window, :class:`sparc.conformal.HorizonCalibrator`), or ``"mean"``, the mean of the
normalised k-step scores over the episode's windows and pedestrians (any per-episode statistic is
exchangeable across exchangeable episodes; the mean has far less variance than one draw).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from pathlib import Path

import numpy as np

from sparc._io import differences, jsonable
from sparc.closed_loop import closed_loop_residuals
from sparc.control import ReferenceController
from sparc.errors import FileFormatError
from sparc.metrics import clopper_pearson
from sparc.models.scenarios import AuthorsScenario
from sparc.monitor import BETTINGS, first_alarm
from sparc.pipeline import FittedSPARC
from sparc.safety import PathFilter
from sparc.studies.tables import markdown

__all__ = ["STATISTICS", "episode_statistics", "run", "add_parser", "main_from_args"]

log = logging.getLogger("sparc")

STATISTICS = ("drawn", "mean")


def episode_statistics(res: np.ndarray, lengths: np.ndarray, scales: np.ndarray, seed: int) -> dict[str, np.ndarray]:
    """Per-episode statistics of multi-step residuals ``(K, W, N, k, 2)`` with lengths ``(K,)``:
    ``"drawn"`` (one uniform (window, agent) draw from ``seed``) and ``"mean"`` (over the windows
    before the episode ended and the agents) of ``max_{j,c} |e| / s_{j,c}``, each ``(K,)``."""
    per = (np.abs(res) / scales).max(axis=(3, 4))  # (K, W, N)
    k, windows, agents = per.shape
    live = np.minimum(lengths, windows).astype(int)
    rng = np.random.default_rng(seed)
    step, agent = rng.integers(live), rng.integers(agents, size=k)
    valid = np.arange(windows)[None, :] < live[:, None]
    mean = (per * valid[:, :, None]).sum(axis=(1, 2)) / (live * agents)
    return {"drawn": per[np.arange(k), step, agent], "mean": mean}


def _statistics(scenario, fitted, controller, episodes, seed, executor) -> dict[str, np.ndarray]:
    res, lengths = closed_loop_residuals(scenario, fitted.predictor, controller, trajectories=episodes, seed=seed,
                                         executor=executor)
    return episode_statistics(res, lengths, fitted.calibrators["horizon_agent"].scales, seed + 1)


def run(fitted_path, *, pedestrians: int = 1, reference: int = 1000, stream: int = 1000, shift: int = 2000,
        runs: int = 100, delta: float = 0.01, alpha: float = 0.15, seed: int = 0, executor=None) -> dict:
    """False-alarm rate and detection delay of every betting function and statistic (module docstring)."""
    scenario = AuthorsScenario(pedestrians=pedestrians)
    collection = dataclasses.replace(scenario, reference_speed=None)
    fitted = FittedSPARC.load(fitted_path, scenario=scenario)
    if fitted.collection != jsonable(collection.to_dict()):  # the null pool is drawn as its data were
        stored, wanted = fitted.collection or fitted.scenario, jsonable(collection.to_dict())
        diffs = "; ".join(f"{k}: stored {a!r} vs the study's {b!r}" for k, a, b in differences(stored, wanted))
        raise FileFormatError(f"{fitted_path} was fitted on data collected otherwise than at the calibration speeds of "
                              f"the alarm study ({diffs})")
    seeds = [int(s) for s in np.random.SeedSequence(seed).generate_state(3)]
    log.info("null pool: %d episodes at the calibration's speeds", reference + stream)
    pool = _statistics(collection, fitted, ReferenceController(), reference + stream, seeds[0], executor)
    controller = fitted.controller("horizon_agent", alpha, PathFilter(system=scenario.system, d_safe=scenario.d_safe),
                                   scenario.dt, name="sparc_path", open_loop=True)
    log.info("shifted stream: %d closed-loop episodes at 15 m/s", shift)
    shifted = _statistics(scenario, fitted, controller, shift, seeds[1], executor)
    rng = np.random.default_rng(seeds[2])
    rows = []
    for statistic in STATISTICS:
        for betting in BETTINGS:
            false = 0
            delays = []
            for r in range(runs):
                order = rng.permutation(reference + stream)
                ref, live = pool[statistic][order[:reference]], pool[statistic][order[reference:]]
                false += first_alarm(ref, live, delta=delta, betting=betting, seed=2 * r) is not None
                ref0 = pool[statistic][order[:reference]]
                d = first_alarm(ref0, shifted[statistic][rng.permutation(shift)], delta=delta, betting=betting,
                                seed=2 * r + 1)
                delays.append(np.inf if d is None else d)
            delays = np.asarray(delays)
            lo, hi = clopper_pearson(false, runs)
            rows.append({"statistic": statistic, "betting": betting, "delta": delta, "runs": runs,
                         "false_alarms": false, "false_alarm_rate": false / runs, "false_alarm_ci95": [lo, hi],
                         "stream_episodes": stream, "detected": int(np.isfinite(delays).sum()),
                         "median_delay": float(np.quantile(delays, 0.5, method="inverted_cdf")),
                         "delay_quartiles": [float(np.quantile(delays, 0.25, method="inverted_cdf")),
                                           float(np.quantile(delays, 0.75, method="inverted_cdf"))]})
    return {"pedestrians": pedestrians, "reference": reference, "stream": stream, "shift": shift, "alpha": alpha,
            "seed": seed, "rows": rows}


def _table(doc: dict) -> str:
    cols = ["statistic", "betting", "false alarms", "false-alarm rate % [95 % CI]", "detected", "median delay",
            "delay quartiles"]
    rows = [{"statistic": r["statistic"], "betting": r["betting"], "false alarms": f"{r['false_alarms']}/{r['runs']}",
             "false-alarm rate % [95 % CI]": f"{100 * r['false_alarm_rate']:.1f} [{100 * r['false_alarm_ci95'][0]:.1f}, "
                                             f"{100 * r['false_alarm_ci95'][1]:.1f}]",
             "detected": f"{r['detected']}/{r['runs']}", "median delay": f"{r['median_delay']:g}",
             "delay quartiles": f"{r['delay_quartiles'][0]:g}-{r['delay_quartiles'][1]:g}"} for r in doc["rows"]]
    return (f"# Alarm: delta = {doc['rows'][0]['delta']:g}, reference {doc['reference']} episodes, null stream "
            f"{doc['stream']} episodes, shifted pool {doc['shift']} episodes\n\n" + markdown(rows, cols) + "\n")


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``alarm`` command (``sparc study alarm ...``)."""
    p = subparsers.add_parser("alarm", help="the conformal test martingale's false alarms and detection delay",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--fitted", type=Path, required=True, help="a fit of the authors' benchmark (OUT/authors_N/fitted.sparc)")
    p.add_argument("--pedestrians", type=int, default=1, help="pedestrians of that fit (default 1)")
    p.add_argument("--reference", type=int, default=1000, help="reference (calibration) episodes (default 1000)")
    p.add_argument("--stream", type=int, default=1000, help="null stream episodes per run (default 1000)")
    p.add_argument("--shift", type=int, default=2000, help="closed-loop episodes in the shifted pool (default 2000)")
    p.add_argument("--runs", type=int, default=100, help="orderings (default 100)")
    p.add_argument("--delta", type=float, default=0.01, help="false-alarm bound (alarm at 1/delta; default 0.01)")
    p.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    p.add_argument("--out", type=Path, default=Path("sparc-alarm"), help="output directory")
    p.add_argument("--workers", type=int, help="local worker processes for the simulations (default: all CPUs)")
    p.set_defaults(handler=main_from_args)
    return p


def main_from_args(args: argparse.Namespace) -> int:
    from sparc._io import atomic_write_text, write_json
    from sparc.execution import local_executor

    executor = local_executor(args.workers)
    try:
        doc = run(args.fitted, pedestrians=args.pedestrians, reference=args.reference, stream=args.stream,
                  shift=args.shift, runs=args.runs, delta=args.delta, seed=args.seed, executor=executor)
    finally:
        if executor is not None:
            executor.shutdown()
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "alarm.json", doc)
    atomic_write_text(args.out / "alarm.md", _table(doc))
    sys.stdout.write(_table(doc))
    return 0
