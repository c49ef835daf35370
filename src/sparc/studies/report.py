"""Table I and the written verdicts: ``table.md``, ``table.csv`` and the figures of a study."""

from __future__ import annotations

from pathlib import Path

from sparc._io import atomic_write_text
from sparc.metrics import ControllerMetrics
from sparc.studies.published import AUTHORS_TABLE, PAPER_TABLE
from sparc.studies.tables import csv_text, markdown, percent

__all__ = ["claims", "table_rows", "write_report"]

_COLUMNS = ["controller", "score", "alpha", "collisions", "collision_%", "ci95_%", "relative_%",
            "paper_collision_%", "paper_relative_%", "while_stopped", "outside_region", "infeasible_steps",
            "coverage_step_%", "coverage_episode_%", "event", "coverage_event_%", "open_loop_event_%",
            "closed_loop_same_%", "mean_speed_m_s"]

#: What each coverage event (:data:`sparc.metrics.EVENTS`) says, for the verdicts.
_EVENT_TEXT = {"episode": "every step of an episode covered",
               "step": "a step covered",
               "horizon_episode": "every pedestrian in all its k boxes from every step of an episode",
               "horizon_agent": "a pedestrian in all its k boxes at a uniformly drawn step",
               "horizon_pooled": "a (step, pedestrian) pair in all its k boxes, pooled over every episode"}


def _ol(m: ControllerMetrics, key: str) -> str:
    """Open-/closed-loop coverage of ``m``'s event on the open-loop episodes, ``level [low, high]`` in %."""
    v = (m.open_loop or {}).get(key)
    return "" if v is None else f"{percent(v[0])} [{percent(v[1][0])}, {percent(v[1][1])}]"


_NAMES = {"sparc": "SPARC", "sparc_path": "SPARC with the path filter"}


def _label(m: ControllerMetrics) -> str:
    if m.name == "sparc":
        return f"SPARC (alpha={m.alpha:g})"
    return {"reference": "Random (reference only)", "vanilla_cbf": "Vanilla CBF"}.get(m.name, m.name)


def table_rows(metrics: list[ControllerMetrics], alphas, paper_table: dict) -> list[dict]:
    """Rows of Table I: reference, vanilla CBF, then SPARC per score and alpha in ``alphas``."""
    keep = [m for m in metrics if m.name != "sparc"]
    for score in ("paper", "joint", "horizon", "horizon_agent"):
        keep += [m for m in metrics if m.name == "sparc" and m.score == score and m.alpha in alphas]
    rows = []
    for m in keep:
        paper = paper_table.get((m.name, m.alpha)) if m.score in (None, "paper") else None
        rows.append({
            "controller": _label(m), "score": m.score or "", "alpha": "" if m.alpha is None else f"{m.alpha:g}",
            "collisions": f"{m.collisions}/{m.episodes}", "collision_%": percent(m.collision_rate),
            "ci95_%": f"[{percent(m.collision_ci95[0])}, {percent(m.collision_ci95[1])}]",
            "relative_%": percent(m.relative_collision_rate),
            "paper_collision_%": "" if paper is None else f"{paper[0]:.2f}",
            "paper_relative_%": "" if paper is None else f"{paper[1]:.2f}",
            "while_stopped": str(m.collisions_while_stopped),
            "outside_region": "" if m.coverage_step is None else str(m.collisions_outside_region),
            "infeasible_steps": str(m.infeasible_steps),
            "coverage_step_%": percent(m.coverage_step), "coverage_episode_%": percent(m.coverage_episode),
            "event": m.event or "", "coverage_event_%": percent(m.coverage_event),
            "open_loop_event_%": _ol(m, "open"), "closed_loop_same_%": _ol(m, "closed"),
            "mean_speed_m_s": f"{m.mean_speed:.2f}"})
    return rows


def _interval_verdict(lo: float, hi: float, target: float) -> str:
    return "met" if hi < target else ("MISSED" if lo > target else "inconclusive (alpha lies in the interval)")


def claims(metrics: list[ControllerMetrics], alphas, calibration_size: int) -> list[str]:
    """Plain statements: does each calibrated row meet the paper's claim and its own guarantee?

    The claim (relative collision rate below alpha) is judged on the Monte Carlo interval of the
    collision rate, the reference rate taken as known. The guarantee is judged on the event the
    row's calibration bounds (``m.event``, its coverage ``m.coverage_event``): ``1 - 2 alpha`` for
    the paper's per-coordinate score (the box by the union bound), ``1 - alpha`` for the others.
    It is marginal over calibration sets: one calibration of ``n`` trajectories covers with
    probability ``Beta(k, n + 1 - k)`` distributed around ``k / (n + 1)``, so coverage is "below
    nominal" when the interval lies under the bound but inside that spread, and FAILS only below
    its 0.5 % quantile.
    """
    from sparc.conformal import coverage_floor

    lines = []
    for m in metrics:
        if m.event is None or m.alpha not in alphas:
            continue
        tag = f"{_NAMES.get(m.name, m.name)} ({m.score} score, alpha={m.alpha:g})"
        rel = m.relative_collision_rate
        if rel is not None:
            scale = rel / m.collision_rate if m.collision_rate > 0 else 0.0
            lo, hi = (c * scale for c in m.collision_ci95)
            lines.append(
                f"- {tag}: the paper's claim (relative collision rate below alpha) is "
                f"{_interval_verdict(lo, hi, m.alpha)}: "
                f"{percent(rel)} % [95 % CI {percent(lo)}, {percent(hi)}] vs {percent(m.alpha, 0)} %. "
                f"{m.collisions_while_stopped} of its {m.collisions} collisions happened with the vehicle stopped "
                f"(the pedestrian walked into it), {m.collisions_outside_region} with the pedestrian outside the "
                "region.")
        spread = coverage_floor(calibration_size, m.alpha)
        if m.score == "paper":
            bound, floor, kind = 1 - 2 * m.alpha, 1 - 2 * (1 - spread), "per coordinate, so the box by the union bound"
        else:
            bound, floor, kind = 1 - m.alpha, spread, f"jointly ({m.score} normalised-max score)"
        if m.coverage_event is None:
            lines.append(f"  Guarantee ({m.event}, {kind}): not measured, no episode had the regions it needs.")
            continue
        lo, hi = m.coverage_event_ci95
        verdict = ("holds" if hi >= bound else
                   "below nominal but within the spread of one calibration set" if hi >= floor else "FAILS")
        lines.append(
            f"  Guarantee ({m.event}, {kind}): {_EVENT_TEXT[m.event]} with probability >= "
            f"{percent(max(bound, 0), 0)} %; measured in closed loop {percent(m.coverage_event)} % "
            f"[95 % CI {percent(lo)}, {percent(hi)}]: {verdict}.")
    return lines


def write_report(study, config, predictor, calibrators) -> None:
    """Write ``table.md``, ``table.csv`` and (if ``config.figures``) the figures into ``study.out``."""
    out: Path = study.out
    rows = table_rows(study.metrics, config.alphas, PAPER_TABLE)
    atomic_write_text(out / "table.csv", csv_text(rows, _COLUMNS))
    r = study.results
    text = [f"# Table I: collision probability ({r['episodes']} episodes of {r['steps']} steps, seed {r['seed']})", "",
            markdown(rows, _COLUMNS), "",
            "Percentages of episodes with a collision (vehicle-pedestrian distance below d_safe at any instant). "
            "ci95: exact Clopper-Pearson interval. relative: absolute / reference-only absolute (the paper's "
            "'relative'). while_stopped: collisions with the vehicle at rest (a pedestrian walking into a stopped "
            "vehicle). outside_region: collisions at a step whose true pedestrian position lay outside the region. "
            "coverage_step / coverage_episode: closed-loop fraction of steps / of whole episodes whose true next "
            "pedestrian position lay in the region the controller used. event / coverage_event: the coverage event "
            "the controller's calibration bounds and its closed-loop coverage (episode: every step's box; "
            "horizon_episode: all k boxes from every step of an episode; horizon_agent: a pedestrian's k boxes at a "
            "uniformly drawn step, averaged over episodes; horizon_pooled: every (step, pedestrian) pair pooled). "
            "open_loop_event / closed_loop_same: coverage of the row's event by the same regions with the vehicle "
            "driving its reference (the calibration's own conditions) and in closed loop, on the same first "
            "episodes, with 95 % intervals. Paper columns: the paper's Table I (its "
            "pedestrian model phi is unpublished, so the numbers cannot match digit for digit).", "",
            "## Verdicts", "", *claims(study.metrics, config.alphas, r["calibration_trajectories"]), ""]
    atomic_write_text(out / "table.md", "\n".join(text))
    if config.figures:
        from sparc.studies import plotting

        plotting.write_study_figures(study, config, predictor, calibrators)


def write_pedestrian_table(out: Path, studies: dict, alphas) -> None:
    """One table over pedestrian counts: ``pedestrians_table.md`` and ``.csv``."""
    columns = ["pedestrians"] + _COLUMNS
    rows = [{"pedestrians": str(n), **row} for n, st in studies.items()
            for row in table_rows(st.metrics, alphas, PAPER_TABLE if n == 1 else {})]
    atomic_write_text(out / "pedestrians_table.csv", csv_text(rows, columns))
    atomic_write_text(out / "pedestrians_table.md",
                      "# Collision probability with N pedestrians\n\n" + markdown(rows, columns))


def _pooled_open(m: ControllerMetrics | None) -> str:
    """Open-loop coverage of the pooled (step, pedestrian) pairs (the 'coverage agent' column's event)."""
    if m is None or not m.open_loop:
        return ""
    return _ol(m, "open" if m.event == "horizon_pooled" else "open_loop_horizon_pooled")


def authors_rows(studies: dict) -> list[dict]:
    """Rows of the authors' benchmark table, one per pedestrian count (``studies: {N: StudyResult}``).

    "Ours" is SPARC with the path filter on per-agent multi-step regions (``sparc_path``,
    score ``horizon_agent``) where the study evaluated it, else the paper's one-step SPARC;
    columns of controllers a study did not evaluate are empty. "Beats theirs": our 95 % upper
    bound below their rate at an equal or higher mean speed.
    """
    def cell(m):
        if m is None:
            return ""
        return f"{percent(m.collision_rate)} [{percent(m.collision_ci95[0])}, {percent(m.collision_ci95[1])}]"

    def speed(m):
        return "" if m is None else f"{m.mean_speed:.2f}"

    rows = []
    closed = {n: any(k.startswith("path:horizon_agent@") for k in st.results.get("closed_loop", {}))
              for n, st in studies.items()}
    for n, st in studies.items():
        by = {(m.name, m.score, m.alpha): m for m in st.metrics}
        path = any(k[:2] == ("sparc_path", "horizon_agent") for k in by)
        ours = {a: by.get(("sparc_path", "horizon_agent", a) if path else ("sparc", "paper", a))
                for a in (0.15, 0.25, 0.5)}
        point = by.get(("path_point", None, None) if path else ("vanilla_cbf", None, None))
        theirs = AUTHORS_TABLE.get(n)

        def t(i, theirs=theirs):
            return f"{theirs[i]:.2f}" if theirs else ""

        m15 = ours[0.15]
        beats = ""
        if m15 is not None and theirs:
            lower = 100 * m15.collision_ci95[1] < theirs[1]
            beats = "yes" if lower and m15.mean_speed >= theirs[5] else ("lower rate, slower" if lower else "no")
        one_step = by.get(("sparc", "paper", 0.15))
        rows.append({
            "pedestrians": str(n), "episodes": str(st.metrics[0].episodes),
            "Random ours": cell(by.get(("reference", None, None))), "Random theirs": t(0),
            "SPARC 0.15 ours": cell(m15), "SPARC 0.15 theirs": t(1), "speed 0.15 ours": speed(m15),
            "speed 0.15 theirs": t(5),
            "coverage agent 0.15 ours": percent(m15.coverage_horizon_agent) if m15 and path else "",
            "calibration 0.15": ("closed loop" if closed.get(n) else "open loop") if m15 and path else "",
            "event 0.15": (m15.event or "") if m15 else "",
            "coverage event 0.15 closed / open loop": (f"{_ol(m15, 'closed')} / {_ol(m15, 'open')}"
                                                       if m15 and m15.open_loop else ""),
            "coverage agent 0.15 open loop": _pooled_open(m15) if path else "",
            "coverage step 0.15 ours": percent(m15.coverage_step) if m15 else "",
            "SPARC 0.25 ours": cell(ours[0.25]), "SPARC 0.25 theirs": t(2),
            "SPARC 0.5 ours": cell(ours[0.5]), "SPARC 0.5 theirs": t(3),
            "no conformal ours": cell(point), "no conformal theirs": t(4),
            "one-step SPARC 0.15 ours": cell(one_step) if path else "",
            "speed one-step 0.15 ours": speed(one_step) if path else "",
            "beats theirs at 0.15": beats})
    return rows


AUTHORS_COLUMNS = ["pedestrians", "episodes", "Random ours", "Random theirs", "SPARC 0.15 ours", "SPARC 0.15 theirs",
                   "speed 0.15 ours", "speed 0.15 theirs", "calibration 0.15", "coverage agent 0.15 ours",
                   "coverage agent 0.15 open loop", "event 0.15", "coverage event 0.15 closed / open loop",
                   "coverage step 0.15 ours",
                   "SPARC 0.25 ours", "SPARC 0.25 theirs", "SPARC 0.5 ours", "SPARC 0.5 theirs", "no conformal ours",
                   "no conformal theirs", "one-step SPARC 0.15 ours", "speed one-step 0.15 ours",
                   "beats theirs at 0.15"]

AUTHORS_NOTE = """
Ours: SPARC with the path filter on multi-step regions, each pedestrian's next k steps calibrated
at alpha (score horizon_agent); no conformal: the same filter on the point predictions; one-step
SPARC: the paper's CBF-QP on one-step regions (paper score). 'coverage agent': fraction of
(step, pedestrian) pairs whose next k positions lay in their boxes, in closed loop (the
calibration bounds this event by 1 - alpha for episodes like its own, collected open loop; the
closed loop shifts the distribution and weighs long episodes more); 'coverage step': fraction of
steps whose next positions of every pedestrian lay in the one-step boxes. 'calibration': open loop
(constant-speed data) or closed loop (recalibrated on rollouts of the deployed controller until the
radius settled, sparc.closed_loop; length-weighted for the pooled event, horizon_pooled). 'open loop'
columns: the same regions with the vehicle driving its reference, on the same first episodes
(pooled pairs, and the row's event closed / open loop with 95 % intervals). 'beats theirs': our
95 % upper bound below their rate at an equal or higher mean speed.
"""


def write_authors_table(out: Path, studies: dict, prefix: str = "authors", model: str = "paper") -> None:
    """Our numbers beside the authors' released ones (``model``: the pedestrian model): ``{prefix}_table.md``
    and ``.csv``."""
    rows = authors_rows(studies)
    atomic_write_text(out / f"{prefix}_table.csv", csv_text(rows, AUTHORS_COLUMNS))
    atomic_write_text(out / f"{prefix}_table.md", "# The authors' benchmark: collision % [95 % CI] and mean speed "
                      f"(m/s), {model} pedestrian model\n\n" + markdown(rows, AUTHORS_COLUMNS) + AUTHORS_NOTE)
