"""Shadow mode: what a fitted SPARC would have done on a recording, step by step, without acting.

Each recorded vehicle in turn is the *ego*, a :class:`sparc.models.RouteVehicle1D` along its own
recorded path (state: arc length ``s_t``; input: the speed along it, ``u_t = (s_{t+1} - s_t) /
dt``); the agents are all pedestrians present at each step, by their track ids. Without a vehicle
(ETH/UCY) the ego is a virtual vehicle on a straight line at a set speed, wrapping to the line's
start after each pass (the crowd never saw it; its fit is vehicle-free). At every step the
deployed filter (:class:`sparc.safety.PathFilter`, its look-ahead along the route) runs on the
recorded state through :class:`sparc.runtime.Runtime`, whose forecaster is told the recorded
speed (``observe(..., applied=)``), and the replay records

* each agent's ``k`` boxes, and whether its realised future (as long as its track lasts) lay in
  them (counted for agent-steps whose agent is seen at the next step: the calibrated event);
* the filter's answer to the recorded speed (an *intervention* where it differs: the recorded
  speed was not admissible) and the largest safe speed (the filter's answer to ``speed_max``);
* feasibility, and the wall time of the step (batch 1).

:func:`shadow` returns a :class:`ShadowResult`, whose :meth:`ShadowResult.summary` is
``summary.json``: counts against the data, coverage with its clip-clustered 95 % interval
(:func:`sparc.metrics.clustered_interval`; by track for a replay of one clip), the spread one
calibration of its size gives, the adaptive (ACI) coverage of the same replay
(:func:`sparc.conformal.aci_misses_stream`, one level per ego episode and history class, an
outcome known ``k`` steps later), areas, interventions, infeasible steps and latencies.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sparc._io import write_json
from sparc._validation import check_alpha, check_positive
from sparc.conformal import aci_misses_stream
from sparc.errors import ConfigError
from sparc.metrics import clustered_interval
from sparc.recorded import Clip, RecordedData
from sparc.regions import BoxRegion
from sparc.routes import Route, RouteVehicle1D
from sparc.runtime import Runtime
from sparc.safety import PathFilter, check_footprint

__all__ = ["ShadowConfig", "Ego", "ShadowResult", "egos", "shadow", "write"]


@dataclass(frozen=True, kw_only=True)
class ShadowConfig:
    """Settings of a replay.

    ``score``, ``alpha``: the fit's calibration deployed (its per-agent ``"agent"`` event by
    default); ``d_safe``: m kept from every box; ``speed_max``: the highest speed the filter may
    answer, m/s (None: 1.5 times the ego's highest recorded speed, at least 1); ``speed``: the
    virtual ego's speed, m/s; ``line``: its line ``(x0, y0, x1, y1)`` m (None: along x through the
    centre of the clip's pedestrian positions, 5 m beyond them on each side); ``aci_gamma``: the
    ACI step size; ``footprint``: the ego's half length and half width (m) for the path filter's
    body (:class:`sparc.safety.PathFilter`), None for a point.
    """

    alpha: float = 0.1
    score: str = "agent"
    d_safe: float = 1.0
    speed_max: float | None = None
    speed: float = 3.0
    line: tuple | None = None
    aci_gamma: float = 0.005
    footprint: tuple | None = None

    def __post_init__(self):
        check_alpha(self.alpha)
        check_positive(self.d_safe, "ShadowConfig.d_safe", allow_zero=True)
        check_positive(self.speed, "ShadowConfig.speed")
        check_positive(self.aci_gamma, "ShadowConfig.aci_gamma")
        if self.speed_max is not None:
            check_positive(self.speed_max, "ShadowConfig.speed_max")
        check_footprint(self.footprint, "ShadowConfig.footprint")
        if self.line is not None and (len(self.line) != 4 or not np.all(np.isfinite(self.line))
                                      or self.line[:2] == self.line[2:]):
            raise ConfigError(f"ShadowConfig.line must be (x0, y0, x1, y1) with two distinct finite ends; got "
                              f"{self.line!r}")


@dataclass(frozen=True)
class Ego:
    """One ego episode of a clip: ``route``, arc lengths ``s: (T,)`` at grid steps ``k: (T,)``
    (consecutive) and the speeds ``u: (T - 1,)`` that move it from each to the next."""

    clip: str
    name: str
    route: Route
    k: np.ndarray
    s: np.ndarray
    u: np.ndarray
    virtual: bool


def _grid_origin(clip: Clip) -> float:
    tr = clip.tracks[0]
    return float(tr.t[0] - tr.k[0] * clip.dt)


def egos(clip: Clip, config: ShadowConfig) -> tuple[list[Ego], list[str]]:
    """The clip's ego episodes and, for each vehicle left out, why (one that never moves has no
    route; a vehicle piece of one state has no step)."""
    skipped = []
    if not clip.tracks:
        return [], [f"{clip.name}: no pedestrian track"]
    if not clip.has_vehicle:
        return [_virtual(clip, config)], skipped
    out, t0 = [], _grid_origin(clip)
    for m, (t, path) in enumerate(clip.vehicle_paths):
        k = np.rint((t - t0) / clip.dt).astype(np.int64)
        for piece, rows in enumerate(np.split(np.arange(len(k)), np.flatnonzero(np.diff(k) != 1) + 1)):
            name = f"vehicle {m}" + (f" piece {piece}" if piece else "")
            if len(rows) < 2:
                skipped.append(f"{clip.name}, {name}: one recorded state, no step")
                continue
            points = path[rows]
            s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))]
            try:
                route = Route(points)
            except ConfigError:
                skipped.append(f"{clip.name}, {name}: never moves (no route to follow)")
                continue
            out.append(Ego(clip.name, name, route, k[rows], s, np.diff(s) / clip.dt, False))
    return out, skipped


def _virtual(clip: Clip, config: ShadowConfig) -> Ego:
    """The virtual ego: along ``config.line`` at ``config.speed`` from the clip's first grid step to one
    past its last, wrapping to the line's start."""
    first = min(int(tr.k[0]) for tr in clip.tracks)
    last = max(int(tr.k[-1]) for tr in clip.tracks)
    if config.line is None:
        points = np.concatenate([tr.position for tr in clip.tracks])
        lo, hi = points.min(axis=0), points.max(axis=0)
        y = 0.5 * (lo[1] + hi[1])
        line = np.array([[lo[0] - 5.0, y], [hi[0] + 5.0, y]])
    else:
        line = np.reshape(np.asarray(config.line, dtype=float), (2, 2))
    route = Route(line)
    k = np.arange(first, last + 2)  # one step past the last state: every pedestrian state gets a region
    s = np.mod(config.speed * clip.dt * np.arange(len(k)), route.length)
    return Ego(clip.name, "virtual", route, k, s, np.full(len(k) - 1, config.speed), True)


@dataclass
class ShadowResult:
    """A replay's records. Per ego step (``E`` of them): ``step_clip`` (index into ``clips``),
    ``step_ego`` (ego episode), ``recorded``, ``filtered``, ``largest`` speeds (m/s), ``feasible``,
    ``latency`` (s), ``agents`` (present). Per agent-step (``A``): ``agent_ego``, ``agent_step``
    (grid step), ``agent_class``, ``covered`` (bool; for those ``judged``: seen at the next step),
    ``score`` (the calibration score of its realised future; NaN where not judged), ``area``
    (mean box area, m^2), ``agent_track`` (index into the clip's tracks), ``centre``, ``half``
    (``(A, k, 2)``, the boxes)."""

    config: ShadowConfig
    fitted: dict
    clips: list[str]
    egos: list[Ego]
    skipped: list[str]
    steps: dict = field(default_factory=dict)
    agent_steps: dict = field(default_factory=dict)
    pedestrian_states: int = 0
    pedestrian_states_with_ego: int = 0
    tracks: int = 0
    horizon: int = 1
    event: str = ""
    aci_miss: np.ndarray | None = None
    calibration_scores: np.ndarray | None = None

    def summary(self) -> dict:
        """``summary.json`` (module docstring): the figures of the whole replay and a row per clip."""
        a, s = self.agent_steps, self.steps
        judged = a["judged"]
        # clip-clustered; a replay of one clip (an ETH/UCY test scene) by track, the only unit left
        by_clip = len(np.unique(a["agent_clip"][judged])) >= 2
        cluster = (a["agent_clip"] if by_clip else a["agent_track"])[judged]
        if judged.any():
            cov, lo, hi = clustered_interval(a["covered"][judged], cluster)
        else:
            cov, lo, hi = float("nan"), float("nan"), float("nan")
        aci = None
        if self.aci_miss is not None and judged.any():
            aci_cov, aci_lo, aci_hi = clustered_interval(~self.aci_miss, cluster)
            aci = {"coverage": aci_cov, "coverage_ci": [aci_lo, aci_hi], "gamma": self.config.aci_gamma}
        latency = 1e3 * s["latency"]
        rows = []
        for i, name in enumerate(self.clips):
            steps, agents = s["step_clip"] == i, a["agent_clip"] == i
            ok = agents & judged
            rows.append({"clip": name, "ego_steps": int(steps.sum()), "agent_steps": int(agents.sum()),
                         "agents": int(len(np.unique(a["agent_track"][agents]))),
                         "max_agents": int(s["agents"][steps].max(initial=0)),
                         "coverage": float(a["covered"][ok].mean()) if ok.any() else None,
                         "region_area_m2": float(a["area"][agents].mean()) if agents.any() else None,
                         "interventions": float(s["intervention"][steps].mean()) if steps.any() else None,
                         "infeasible": float((~s["feasible"][steps]).mean()) if steps.any() else None})
        return {
            "fitted": self.fitted, "score": self.config.score, "event": self.event, "horizon": self.horizon,
            "nominal": 1 - self.config.alpha, "alpha": self.config.alpha, "d_safe": self.config.d_safe,
            "clips": len(self.clips), "egos": len(self.egos), "ego_steps": int(len(s["latency"])),
            "skipped": self.skipped,
            "pedestrian_states": self.pedestrian_states, "pedestrian_states_with_ego": self.pedestrian_states_with_ego,
            "agent_steps": int(len(a["judged"])), "judged_agent_steps": int(judged.sum()),
            "agents": self.tracks, "max_agents": int(s["agents"].max(initial=0)),
            "coverage": cov, "coverage_ci": [lo, hi], "coverage_cluster": "clip" if by_clip else "track",
            "coverage_within_ci": bool(lo <= 1 - self.config.alpha <= hi),
            "aci": aci, "calibration": self._calibration_spread(),
            "region_area_m2": float(a["area"].mean()) if len(a["area"]) else None,
            "interventions": float(s["intervention"].mean()) if len(s["intervention"]) else None,
            "slower_than_recorded": float(s["slower"].mean()) if len(s["slower"]) else None,
            "infeasible": float((~s["feasible"]).mean()) if len(s["feasible"]) else None,
            "latency_ms": {"p50": float(np.percentile(latency, 50)), "p95": float(np.percentile(latency, 95)),
                           "max": float(latency.max())} if len(latency) else None,
            "per_clip": rows}


    def _calibration_spread(self) -> list | None:
        """Per history class of the ``"agent"`` score: its calibration scores ``n``, the agent-steps
        judged with it and the central 95 % of the coverage one calibration of ``n`` scores gives,
        ``Beta(r, n + 1 - r)``, ``r = ceil((n + 1)(1 - alpha))`` (split conformal, continuous
        scores): how far the replay's coverage may sit from nominal from calibration alone."""
        from scipy.stats import beta

        if self.calibration_scores is None:
            return None
        a, rows = self.agent_steps, []
        for c, n in enumerate(self.calibration_scores):
            r = math.ceil((n + 1) * (1 - self.config.alpha) - 1e-12)
            spread = [float(beta.ppf(q, r, n + 1 - r)) for q in (0.025, 0.975)] if 0 < r <= n else None
            rows.append({"class": c + 1, "scores": int(n), "spread": spread,
                         "agent_steps": int((a["judged"] & (a["agent_class"] == c)).sum())})
        return rows


def _agents_at(clip: Clip) -> dict[int, list[tuple[int, int]]]:
    """Grid step -> ``[(track index, row in the track)]`` of every pedestrian present there."""
    at: dict[int, list[tuple[int, int]]] = {}
    for i, tr in enumerate(clip.tracks):
        for row, k in enumerate(tr.k.tolist()):
            at.setdefault(k, []).append((i, row))
    return at


def _present(clip: Clip, at: dict, k) -> tuple[list, list, np.ndarray]:
    """The pedestrians at grid step ``k``: ``(track, row)`` pairs, their ids ``(ped_id, piece)`` and
    positions ``(n, 2)``."""
    here = at.get(int(k), [])
    return (here, [(clip.tracks[i].ped_id, clip.tracks[i].piece) for i, _ in here],
            np.array([clip.tracks[i].position[row] for i, row in here]).reshape(-1, 2))


def shadow(fitted, data: RecordedData, config: ShadowConfig = ShadowConfig(), *, progress: bool = False
           ) -> ShadowResult:
    """Replay every clip of ``data`` with ``fitted`` (a per-agent :class:`sparc.pipeline.FittedSPARC`
    at ``data``'s ``dt``) deployed (module docstring)."""
    if not getattr(fitted.predictor, "per_agent", False):
        raise ConfigError("shadow mode replays agents that come and go: it needs a per-agent fit "
                          "(FitConfig(predictor='coupled' or 'constant_velocity')); this fit's predictor is "
                          f"{type(fitted.predictor).__name__}")
    if abs(fitted.dt - data.dt) > 1e-12:
        raise ConfigError(f"the recording is on a dt={data.dt:g} s grid but the fit's dt is {fitted.dt:g} s; load the "
                          "recording at the fit's dt")
    if config.score not in fitted.calibrators:
        raise ConfigError(f"unknown score {config.score!r}; this fit calibrated {sorted(fitted.calibrators)}")
    calibrator = fitted.calibrators[config.score]
    episodes, skipped = [], []
    for clip in data.clips:
        found, why = egos(clip, config)
        episodes += found
        skipped += why
    for why in skipped:
        warnings.warn(f"shadow: {why}; left out", stacklevel=2)
    names = [c.name for c in data.clips]
    clip_of = {c.name: c for c in data.clips}
    steps = {k: [] for k in ("step_clip", "step_ego", "recorded", "filtered", "largest", "feasible", "latency",
                             "agents")}
    agent = {k: [] for k in ("agent_clip", "agent_ego", "agent_step", "agent_class", "agent_track", "centre",
                             "half")}
    result = ShadowResult(config, {"scenario": fitted.scenario, "config": fitted.config.to_dict()}, names, episodes,
                          skipped, horizon=fitted.predictor.horizon, event=calibrator.event)
    result.pedestrian_states = int(sum(len(tr) for c in data.clips for tr in c.tracks))
    result.tracks = int(sum(len(c.tracks) for c in data.clips))
    total = sum(len(e.u) for e in episodes)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=total, desc="shadow", unit="step", unit_scale=True)
    try:
        for e_index, ego in enumerate(episodes):
            _replay(fitted, config, clip_of[ego.clip], names.index(ego.clip), e_index, ego, steps, agent, result, bar)
    finally:
        if bar is not None:
            bar.close()
    result.steps = {k: np.asarray(v) for k, v in steps.items()}
    result.steps["latency"] = result.steps["latency"].astype(float)
    result.steps["feasible"] = result.steps["feasible"].astype(bool)
    result.steps["intervention"] = result.steps["filtered"] != result.steps["recorded"]
    result.steps["slower"] = result.steps["largest"] < result.steps["recorded"]
    _judge(result, agent, data, calibrator)
    return result


def _replay(fitted, config, clip, clip_index, e_index, ego, steps, agent, result, bar) -> None:
    """One ego episode through a :class:`Runtime`, appending to ``steps`` and ``agent``."""
    top = config.speed_max or max(1.0, 1.5 * float(np.max(ego.u, initial=0.0)))
    system = RouteVehicle1D(route=ego.route, speed_min=0.0, speed_max=top)
    path_filter = PathFilter(system=system, d_safe=config.d_safe, footprint=config.footprint)
    runtime = Runtime(system, fitted.controller(config.score, config.alpha, path_filter))
    at = _agents_at(clip)
    if e_index == 0:  # one untimed step first: the compiled kernels load and the forecaster warms up
        _, ids, y = _present(clip, at, ego.k[0])
        runtime.reset(u_prev=ego.u[:1])
        runtime.act(np.array([ego.s[0]]), y, np.array([min(float(ego.u[0]), top)]), ids=ids)
    runtime.reset(u_prev=ego.u[:1])
    lead = fitted.dt * np.arange(1, fitted.predictor.horizon + 1)  # box j holds its agent j dt ahead
    for t in range(len(ego.u)):
        here, ids, y = _present(clip, at, ego.k[t])
        u_rec = float(ego.u[t])
        start = time.perf_counter()
        u, info = runtime.act(np.array([ego.s[t]]), y, np.array([min(u_rec, top)]), ids=ids)
        elapsed = time.perf_counter() - start
        region = info.action.horizon_region  # (1, N, k, 2) over slots
        k = region.centre.shape[2]
        n = region.centre.shape[1]
        present = np.zeros((1, n), bool)
        present[0, info.slots] = True
        boxes = BoxRegion(region.centre.reshape(1, n * k, 2), np.broadcast_to(region.half_width, region.centre.shape)
                          .reshape(1, n * k, 2))
        largest = path_filter(np.array([[ego.s[t]]]), np.array([[top]]), boxes, np.tile(lead, n),
                              present=np.repeat(present, k, axis=1)).u[0, 0]
        steps["step_clip"].append(clip_index)
        steps["step_ego"].append(e_index)
        steps["recorded"].append(u_rec)
        steps["filtered"].append(float(u[0]))
        steps["largest"].append(float(largest))
        steps["feasible"].append(info.feasible)
        steps["latency"].append(elapsed)
        steps["agents"].append(len(here))
        result.pedestrian_states_with_ego += len(here)
        half = np.broadcast_to(region.half_width, region.centre.shape)
        for row, (i, _) in enumerate(here):
            slot = info.slots[row]
            agent["agent_clip"].append(clip_index)
            agent["agent_ego"].append(e_index)
            agent["agent_step"].append(int(ego.k[t]))
            agent["agent_class"].append(int(info.action.agent_class[0, slot]))
            agent["agent_track"].append(i)
            agent["centre"].append(region.centre[0, slot])
            agent["half"].append(half[0, slot])
        _, ids_next, y_next = _present(clip, at, ego.k[t + 1])
        runtime.observe(y_next, ids=ids_next, applied=np.array([min(u_rec, top)]))
        if bar is not None:
            bar.update()


def _judge(result: ShadowResult, agent: dict, data: RecordedData, calibrator) -> None:
    """Coverage, scores, areas and ACI misses of every agent-step from the tracks' later positions."""
    a = {k: np.asarray(v) for k, v in agent.items() if k not in ("centre", "half")}
    k = result.horizon
    count = len(a["agent_clip"])
    centre = np.asarray(agent["centre"]).reshape(count, k, 2)
    half = np.asarray(agent["half"]).reshape(count, k, 2)
    future = np.full((count, k, 2), np.nan)
    for i in range(count):
        tr = data.clips[a["agent_clip"][i]].tracks[a["agent_track"][i]]
        row = a["agent_step"][i] - int(tr.k[0])
        later = tr.position[row + 1:row + 1 + k]
        future[i, :len(later)] = later
    seen = np.isfinite(future).all(axis=2)  # (A, k): the track lasts to t + j
    judged = seen[:, 0]
    inside = BoxRegion(centre, half).contains(future) | ~seen  # box j of each agent-step against its t + j
    a["covered"] = inside.all(axis=1) & judged
    a["judged"] = judged
    a["area"] = np.prod(2 * half, axis=2).mean(axis=1) if count else np.zeros(0)
    # the calibration score of the realised future: max over seen horizons of |error| / scale
    dt = data.dt
    j = np.arange(1, k + 1)[None, :, None]
    scales = np.asarray(calibrator.scales)[np.clip(a["agent_class"], 0, None)] if count else np.zeros((0, k, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        score = np.abs(future - centre) / (j * dt * scales)
    score = np.where(seen[..., None], score, -np.inf).reshape(count, -1).max(axis=1, initial=-np.inf)
    a["score"] = np.where(judged, score, np.nan)
    a["centre"], a["half"] = centre, half
    result.agent_steps = a
    if calibrator.score != "agent" or not judged.any():
        return
    result.calibration_scores = np.isfinite(calibrator.scores).sum(axis=0)
    miss = np.zeros(int(judged.sum()), bool)
    rows = np.flatnonzero(judged)
    for c in np.unique(a["agent_class"][rows]):  # one ACI level per (ego episode, class) stream
        mine = a["agent_class"][rows] == c
        cal = calibrator.scores[:, c]
        miss[mine] = aci_misses_stream(a["score"][rows][mine], a["agent_step"][rows][mine],
                                       a["agent_ego"][rows][mine], cal[np.isfinite(cal)], result.config.alpha,
                                       result.config.aci_gamma, k)
    result.aci_miss = miss


def write(result: ShadowResult, out) -> Path:
    """``out/summary.json`` (:meth:`ShadowResult.summary`), written atomically."""
    return write_json(Path(out) / "summary.json", result.summary())
