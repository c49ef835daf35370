"""The online alarm measured: false alarms on exchangeable episodes, detection delay under closed-loop shift.

``sparc study alarm --fitted F`` loads a multi-step fit (horizon > 1, e.g.
``OUT/authors_1/fitted.sparc`` of ``sparc benchmark authors``) and feeds
:class:`sparc.monitor.ConformalTestMartingale` one score per episode (:func:`sparc.monitor.episode_scores`):

* **null** (exchangeable): reference and stream are fresh episodes rolled out as the fit's data
  were collected (its collection scenario under the reference control: for the authors'
  benchmark, reference speeds uniform in ``[0, 15]`` m/s); each run draws a random split of one
  pool into ``reference`` scores and a stream of ``stream`` episodes. The fraction of runs that
  ever alarm is the false-alarm rate (bound ``delta``; runs share the pool, so the interval is
  indicative).
* **shift**: the stream is closed-loop episodes, in the deployment scenario, of SPARC on the fit's
  open-loop ``horizon_agent`` regions at ``alpha`` (before any recalibration; the path filter for
  a vehicle with a scalar input, the second-order CBF for the double integrator), in a random
  order per run; the number of episodes until the alarm is the detection delay.

The deployment scenario is the one the fit was made for (rebuilt from the description the fit
records), or a shipped scenario by name (``--scenario``: :data:`SCENARIOS`), with
``--pedestrians`` (and, for the authors' scenario, ``--pedestrian-model``) where given. A fit made
for another scenario is refused with the differences, unless ``--allow-shift``: then the null
pool is still drawn as the fit's data were, and the stream measures the closed loop together with
the change of scenario.

Statistics per episode (:data:`sparc.monitor.EPISODE_STATISTICS`): ``"drawn"``, the calibration's
own score (one uniformly drawn (step, pedestrian) window, :class:`sparc.conformal.HorizonCalibrator`),
or ``"mean"``, the mean of the normalised k-step scores over the episode's windows and pedestrians
(any per-episode statistic is exchangeable across exchangeable episodes; the mean has far less
variance than one draw).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from typing import TYPE_CHECKING

import numpy as np

from sparc._io import describe, differences, jsonable
from sparc._validation import check_alpha, check_positive_int
from sparc.closed_loop import closed_loop_residuals
from sparc.control import ReferenceController
from sparc.errors import ConfigError, ConfigTypeError, FileFormatError
from sparc.metrics import clopper_pearson
from sparc.models.scenarios import AuthorsScenario, CrosswalkScenario, CrosswalkScenario2D
from sparc.models.vehicles import DoubleIntegrator2D
from sparc.monitor import BETTINGS, EPISODE_STATISTICS, episode_scores, first_alarm
from sparc.safety import PathFilter, SafetyFilter
from sparc.scenarios import Scenario
from sparc.studies.tables import markdown

if TYPE_CHECKING:
    from sparc.pipeline import FittedSPARC

__all__ = ["SCENARIOS", "STATISTICS", "default_filter", "recorded_scenario", "run", "main_from_args"]

log = logging.getLogger("sparc")

#: The shipped scenarios the study deploys in, by their ``--scenario`` name.
SCENARIOS = {"authors": AuthorsScenario, "crosswalk": CrosswalkScenario, "crosswalk2d": CrosswalkScenario2D}
#: The per-episode statistics, in the table's order (those of :func:`sparc.monitor.episode_scores`).
STATISTICS = EPISODE_STATISTICS
_CLASSES = {cls.__name__: cls for cls in SCENARIOS.values()}
_OWN = "for your own scenario or agent model, pass the scenario objects to sparc.studies.alarm.run"


def _field_value(current, stored):
    """The value of a field whose description (:func:`sparc._io.describe`) is ``stored``, of ``current``'s kind."""
    if jsonable(describe(current)) == stored:
        return current
    if dataclasses.is_dataclass(current) and isinstance(stored, dict):
        return dataclasses.replace(current, **{f.name: _field_value(getattr(current, f.name), stored[f.name])
                                               for f in dataclasses.fields(current) if f.name in stored})
    if isinstance(current, tuple) and isinstance(stored, list):
        return tuple(stored)
    return stored


def recorded_scenario(record: dict, like: Scenario | None = None, *, what: str = "scenario") -> Scenario:
    """The scenario a fit's description ``record`` (:meth:`Scenario.to_dict`) was made of.

    Of ``like``'s class (its other values kept where ``record`` agrees) if ``record`` names it, else
    of the shipped class it names (:data:`SCENARIOS`), with every field ``record`` holds. Raises
    :class:`sparc.errors.FileFormatError` when no such scenario gives ``record`` back exactly (another
    class, your own agent model, a parameter not held in a field), naming the differences.
    """
    name = record.get("scenario") if isinstance(record, dict) else None
    if like is not None and name == type(like).__name__:
        base = like
    elif name in _CLASSES:
        base = _CLASSES[name]()
    else:
        shipped = ", ".join(_CLASSES) + ("" if like is None else f" or {type(like).__name__}")
        raise FileFormatError(f"the fit's {what} is {name!r}, not one the study can rebuild ({shipped}); {_OWN}")
    try:
        changes = {f.name: _field_value(getattr(base, f.name), record[f.name])
                   for f in dataclasses.fields(base) if f.name in record}
        rebuilt = dataclasses.replace(base, **changes)
    except (ValueError, TypeError) as exc:
        raise FileFormatError(f"the fit's {what} ({name}) cannot be rebuilt from its description ({exc}); "
                              f"{_OWN}") from None
    diffs = differences(record, jsonable(rebuilt.to_dict()))
    if diffs:
        listed = "; ".join(f"{k}: stored {a!r} vs rebuilt {b!r}" for k, a, b in diffs)
        raise FileFormatError(f"the fit's {what} ({name}) cannot be rebuilt from its description ({listed}); {_OWN}")
    return rebuilt


def default_filter(scenario: Scenario) -> PathFilter | SafetyFilter:
    """The filter the shifted stream deploys: the path filter for a scalar input (the road
    vehicles, as in the authors' benchmark), the second-order CBF of ``sparc study vehicle2d``
    (``gamma = gamma2 = 1``) for the double integrator."""
    system = scenario.system
    if system.input_dim == 1:
        return PathFilter(system=system, d_safe=scenario.d_safe)
    if isinstance(system, DoubleIntegrator2D):
        return SafetyFilter(system=system, d_safe=scenario.d_safe, gamma=1.0, gamma2=1.0, relative_degree=2)
    raise ConfigError(f"the alarm study has no default safety filter for {type(system).__name__} (input_dim="
                      f"{system.input_dim}); pass safety_filter=")


def _check_agents(fitted: FittedSPARC, scenario: Scenario, what: str) -> None:
    agents = getattr(fitted.predictor, "agents", None)
    if agents is not None and agents != scenario.num_agents:
        raise ConfigError(f"the fit's predictor forecasts {agents} agents jointly; the {what} has "
                          f"{scenario.num_agents} (refit for that count)")


def _scores(scenario, fitted, controller, episodes, seed, executor) -> dict[str, np.ndarray]:
    res, lengths = closed_loop_residuals(scenario, fitted.predictor, controller, trajectories=episodes, seed=seed,
                                         executor=executor)
    scales = fitted.calibrators["horizon_agent"].scales
    return {s: episode_scores(res, lengths, scales, s, seed=seed + 1) for s in STATISTICS}


def run(fitted_path, *, scenario: Scenario | None = None, pedestrians: int | None = None,
        collection: Scenario | None = None, allow_shift: bool = False, safety_filter=None, reference: int = 1000,
        stream: int = 1000, shift: int = 2000, runs: int = 100, delta: float = 0.01, alpha: float = 0.15,
        seed: int = 0, executor=None) -> dict:
    """False-alarm rate and detection delay of every betting function and statistic (module docstring).

    ``scenario``: the deployment scenario (default: the one the fit was made for,
    :func:`recorded_scenario`), with ``pedestrians`` agents where given; a fit made for another is
    refused unless ``allow_shift`` (:meth:`FittedSPARC.load`). ``collection``: the scenario the fit's
    data were rolled out in (default: rebuilt from the fit's description); the null pool is drawn
    there. ``safety_filter``: the shifted stream's filter (default :func:`default_filter`). Every
    argument is checked before any simulation.
    """
    from sparc.pipeline import FittedSPARC  # PyTorch: not at import, which building the CLI's parser does

    sizes = {name: check_positive_int(value, name) for name, value in
             (("reference", reference), ("stream", stream), ("shift", shift), ("runs", runs))}
    delta, alpha = check_alpha(delta, "delta"), check_alpha(alpha, "alpha")
    seed = check_positive_int(seed, "seed", minimum=0)
    if pedestrians is not None:
        pedestrians = check_positive_int(pedestrians, "pedestrians")
    if scenario is not None and not isinstance(scenario, Scenario):
        raise ConfigTypeError(f"scenario must be a sparc.scenarios.Scenario or None; got {type(scenario).__name__}")
    fitted = FittedSPARC.load(fitted_path)
    if "horizon_agent" not in fitted.calibrators:
        raise ConfigError(f"{fitted_path} was fitted with horizon {fitted.config.horizon}; the alarm study needs a "
                          "multi-step fit (horizon > 1: its per-episode scores are normalised by the "
                          "'horizon_agent' scales), e.g. one of `sparc benchmark authors`")
    deployed = recorded_scenario(fitted.scenario, what="scenario") if scenario is None else scenario
    if pedestrians is not None:
        deployed = dataclasses.replace(deployed, pedestrians=pedestrians)
    hint = "pass allow_shift=True (`sparc study alarm --allow-shift`) to deploy it there anyway"
    if fitted.scenario.get("scenario") != type(deployed).__name__ and not allow_shift:
        raise FileFormatError(f"{fitted_path} was fitted for {fitted.scenario.get('scenario')}, not "
                              f"{type(deployed).__name__}; {hint}")
    try:
        fitted = FittedSPARC.load(fitted_path, scenario=deployed, allow_shift=allow_shift)
    except FileFormatError as exc:
        raise FileFormatError(str(exc).replace("pass allow_shift=True to deploy it there anyway", hint)) from None
    record = fitted.collection if fitted.collection is not None else fitted.scenario
    if collection is None:  # rebuilt as the fit records it, from the deployed scenario where of its class
        collection = recorded_scenario(record, deployed, what="data collection")
    elif jsonable(collection.to_dict()) != record:
        diffs = "; ".join(f"{k}: stored {a!r} vs given {b!r}"
                          for k, a, b in differences(record, jsonable(collection.to_dict())))
        raise FileFormatError(f"{fitted_path} was fitted on data collected otherwise than in the given collection "
                              f"scenario ({diffs})")
    _check_agents(fitted, deployed, "deployment scenario")
    safety_filter = default_filter(deployed) if safety_filter is None else safety_filter
    controller = fitted.controller("horizon_agent", alpha, safety_filter, deployed.dt,
                                   name="sparc_path" if isinstance(safety_filter, PathFilter) else "sparc",
                                   open_loop=True)
    reference, stream, shift, runs = (sizes[k] for k in ("reference", "stream", "shift", "runs"))
    seeds = [int(s) for s in np.random.SeedSequence(seed).generate_state(3)]
    log.info("null pool: %d episodes rolled out as the fit's data were (%s)", reference + stream,
             type(collection).__name__)
    pool = _scores(collection, fitted, ReferenceController(), reference + stream, seeds[0], executor)
    log.info("shifted stream: %d closed-loop episodes of %s in %s", shift, controller.name, type(deployed).__name__)
    shifted = _scores(deployed, fitted, controller, shift, seeds[1], executor)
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
                d = first_alarm(ref, shifted[statistic][rng.permutation(shift)], delta=delta, betting=betting,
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
    return {"pedestrians": deployed.num_agents, "reference": reference, "stream": stream, "shift": shift,
            "alpha": alpha, "seed": seed, "scenario": jsonable(deployed.to_dict()),
            "collection": jsonable(collection.to_dict()), "controller": controller.name,
            "filter": describe(safety_filter),
            "scenario_shift": [{"key": k, "fitted": a, "deployed": b} for k, a, b in fitted.shift], "rows": rows}


def _table(doc: dict) -> str:
    cols = ["statistic", "betting", "false alarms", "false-alarm rate % [95 % CI]", "detected", "median delay",
            "delay quartiles"]
    rows = [{"statistic": r["statistic"], "betting": r["betting"], "false alarms": f"{r['false_alarms']}/{r['runs']}",
             "false-alarm rate % [95 % CI]": f"{100 * r['false_alarm_rate']:.1f} "
                                             f"[{100 * r['false_alarm_ci95'][0]:.1f}, "
                                             f"{100 * r['false_alarm_ci95'][1]:.1f}]",
             "detected": f"{r['detected']}/{r['runs']}", "median delay": f"{r['median_delay']:g}",
             "delay quartiles": f"{r['delay_quartiles'][0]:g}-{r['delay_quartiles'][1]:g}"} for r in doc["rows"]]
    shifted = doc.get("scenario_shift") or []
    where = doc.get("scenario", {}).get("scenario", "?")
    note = "" if not shifted else (" (deployed in a scenario other than the fit's: " + "; ".join(
        f"{s['key']} {s['fitted']!r} -> {s['deployed']!r}" for s in shifted) + ")")
    return (f"# Alarm: delta = {doc['rows'][0]['delta']:g}, reference {doc['reference']} episodes, null stream "
            f"{doc['stream']} episodes, shifted pool {doc['shift']} episodes of {doc.get('controller', 'sparc')} "
            f"(alpha = {doc['alpha']:g}) in {where} with {doc['pedestrians']} pedestrian(s){note}\n\n"
            + markdown(rows, cols) + "\n")


def main_from_args(args: argparse.Namespace) -> int:
    """``sparc study alarm`` (declared in :mod:`sparc.cli`): :func:`run` on parsed ``args``, then the table."""
    from sparc._io import atomic_write_text, write_json
    from sparc.execution import local_executor

    scenario = None
    if args.scenario is not None:
        options = {} if args.pedestrian_model is None else {"pedestrian_model": args.pedestrian_model}
        scenario = SCENARIOS[args.scenario](**options)
    executor = local_executor(args.workers)
    try:
        doc = run(args.fitted, scenario=scenario, pedestrians=args.pedestrians, allow_shift=args.allow_shift,
                  reference=args.reference, stream=args.stream, shift=args.shift, runs=args.runs, delta=args.delta,
                  alpha=args.alpha, seed=args.seed, executor=executor)
    finally:
        if executor is not None:
            executor.shutdown()
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "alarm.json", doc)
    atomic_write_text(args.out / "alarm.md", _table(doc))
    if not args.quiet:
        sys.stdout.write(_table(doc))
    return 0
