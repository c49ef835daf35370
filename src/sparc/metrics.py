"""Collision rates with exact intervals, relative rates, closed-loop coverage."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.stats import binomtest

from sparc._compiled import kernel
from sparc.errors import ConfigError, ShapeError
from sparc.regions import BoxRegion

if TYPE_CHECKING:
    from sparc.control import Action

__all__ = ["EVENTS", "Z95", "ControllerMetrics", "class_coverage", "clopper_pearson", "clustered_interval",
           "event_coverage", "summarise"]

#: the standard normal's 97.5 % quantile: a two-sided 95 % normal interval is ``mean +- Z95 * se``
Z95 = 1.959964

#: The coverage events a calibration bounds (:attr:`ControllerMetrics.event`).
EVENTS = ("episode", "step", "horizon_episode", "horizon_agent", "horizon_pooled", "agent")


@dataclass
class EpisodeSummary:
    """Per-episode results, each ``(episodes,)``.

    ``collision_step`` is -1 without collision. ``stopped_at_collision``: the vehicle's speed
    was below the scenario's ``stopped_speed`` during the colliding step (braking cannot help).
    ``covered_at_collision``: every agent's true position was inside its region at that step.
    ``covered_steps`` / ``region_steps``: steps whose true next positions lay in the regions /
    steps with a region. ``infeasible_steps``: QP infeasible or faulty (fallback used);
    ``fault_steps``: of those, steps whose filter inputs were not finite. ``length``: steps
    before the scenario declared the episode finished; ``mean_speed`` is over those steps, and
    nothing is counted after them. For multi-step regions (``action.horizon_region``, ``k``
    boxes per agent): ``horizon_steps`` counts the steps before the episode finished whose next
    ``k`` positions were simulated (all but the last ``k - 1`` of a run of ``scenario.steps``),
    ``horizon_covered`` those where every agent lay in its box at each of the ``k`` steps,
    ``horizon_agent_covered`` the agents that did (summed over those steps) and ``horizon_pairs``
    the ``(step, agent)`` pairs counted (``N`` per step; where agents come and go, those present at
    the step and the next, each covered when in its boxes at every step it was still seen). For
    per-agent regions (``action.agent_class``), ``class_pairs`` and ``class_covered: (episodes, C)``
    split those pairs by the agents' history-length class (``(episodes, 0)`` otherwise).
    """

    collision_step: np.ndarray
    stopped_at_collision: np.ndarray
    covered_at_collision: np.ndarray
    infeasible_at_collision: np.ndarray
    covered_steps: np.ndarray
    region_steps: np.ndarray
    infeasible_steps: np.ndarray
    fault_steps: np.ndarray
    active_steps: np.ndarray
    mean_speed: np.ndarray
    region_area: np.ndarray
    length: np.ndarray
    horizon_steps: np.ndarray
    horizon_covered: np.ndarray
    horizon_agent_covered: np.ndarray
    horizon_pairs: np.ndarray
    class_pairs: np.ndarray
    class_covered: np.ndarray

    @property
    def collided(self) -> np.ndarray:
        return self.collision_step >= 0

    @staticmethod
    def concatenate(parts: list["EpisodeSummary"]) -> "EpisodeSummary":
        """The episodes of every part (the class counts padded with zeros to the most classes seen)."""
        classes = max(p.class_pairs.shape[1] for p in parts)
        pad = lambda a: np.pad(a, ((0, 0), (0, classes - a.shape[1]))) if a.ndim == 2 else a  # noqa: E731
        return EpisodeSummary(*(np.concatenate([pad(getattr(p, f)) for p in parts])
                                for f in EpisodeSummary.__dataclass_fields__))


class EpisodeTally:
    """Counts one shard's episodes step by step into an :class:`EpisodeSummary`.

    Each :meth:`step` takes the episodes still live before it, the vehicle's planar velocity over
    the step ``(batch, 2)``, the collision test ``(batch, N)``, the agents' next positions
    ``(batch, N, 2)`` and the controller's action; multi-step regions wait until their ``k``
    positions are known (a ring of the last ``k`` positions). Where agents come and go, ``present``
    and ``present_next: (batch, N)`` mark the slots holding an agent before and after the step: a
    region counts for the agents present at its step, each box while its agent is still seen.
    After :meth:`take`, a step's arrays hold the episodes still counted only.
    """

    def __init__(self, batch: int, agents: int, stopped_speed: float):
        self.stopped_speed = stopped_speed
        zeros = lambda dtype=np.int64: np.zeros(batch, dtype)  # noqa: E731
        self.collision_step = np.full(batch, -1)
        self.stopped, self.covered_hit, self.infeasible_hit = zeros(bool), zeros(bool), zeros(bool)
        self.covered, self.regions, self.infeasible, self.faults, self.active = (zeros() for _ in range(5))
        self.speed_sum, self.area_sum, self.live_steps = zeros(float), zeros(float), zeros()
        self.horizon_steps, self.horizon_covered, self.horizon_agent_covered = (zeros() for _ in range(3))
        self.horizon_pairs = zeros()
        self.class_pairs, self.class_covered = np.zeros((batch, 0), np.int64), np.zeros((batch, 0), np.int64)
        self._pending = []  # regions waiting for positions: [region, step made, live, rows, present, classes]
        self._ring = None  # the last k positions, step t in slot t % k: (batch, N, k, 2)
        self._seen = None  # agents come and go: who was present at each of the last k steps, (batch, N, k)
        self._index = None  # the episodes a step's rows are (after take), None: all, in order
        self._all = np.arange(batch)

    def take(self, rows: np.ndarray) -> None:
        """Count the episodes ``rows`` only from the next step on (increasing positions among the
        rows of the last step): the others' counts are final (live no more, no window open)."""
        self._index = np.asarray(rows) if self._index is None else self._index[rows]

    def open_windows(self) -> bool:
        """Some live step's multi-step region still waits for positions."""
        return any(item[2].any() for item in self._pending)

    def step(self, t: int, live: np.ndarray, velocity: np.ndarray, collided: np.ndarray, y_next: np.ndarray,
             action: "Action", rows: np.ndarray | None = None, *, present: np.ndarray | None = None,
             present_next: np.ndarray | None = None) -> None:
        """``rows``: the rows of this step the action's region, filter and horizon region cover
        (sorted indices, every live one among them; None: all)."""
        index, velocity = self._index, np.asarray(velocity, dtype=float)
        batch = len(self.collision_step) if index is None else len(index)
        if (np.shape(live) != (batch,) or velocity.shape != (batch, 2)
                or np.ndim(collided) != 2 or len(collided) != batch):
            raise ShapeError(f"a tally of {batch} episodes needs live ({batch},), velocity ({batch}, 2) and collided "
                             f"({batch}, N); got {np.shape(live)}, {velocity.shape} and {np.shape(collided)}")
        new = np.empty(batch, bool)
        _count_motion(t, live, velocity, collided, self.stopped_speed, self._all if index is None else index,
                      self.collision_step, self.stopped, self.speed_sum, self.live_steps, new)
        loc = slice(None) if rows is None else rows  # the action's rows among this step's
        sel = loc if index is None else index[loc]  # those rows' episodes
        live_sel = live[loc]
        first = np.flatnonzero(new[loc])  # new collisions, as positions in loc
        at = first if rows is None and index is None else sel[first]
        if action.region is not None:
            inside = action.region.contains(y_next[loc])
            if present is not None:  # only agents there at both ends of the step count
                inside |= ~(present[loc] & present_next[loc])
            inside = np.all(inside, axis=1)
            self.covered[sel] += inside & live_sel
            self.regions[sel] += live_sel
            self.covered_hit[at] = inside[first]
            area = np.broadcast_to(action.region.area(), live_sel.shape + y_next.shape[1:2])
            if present is not None:  # the boxes of the agents there
                area = np.where(present[loc], area, 0.0)
            self.area_sum[sel] += area.sum(axis=1) * live_sel
        if action.horizon_region is not None:
            self._pending.append([action.horizon_region, t, live_sel, sel, None if present is None else present[loc],
                                  action.agent_class])
            if self._ring is None:
                self._ring = np.empty(self.collision_step.shape + action.horizon_region.centre.shape[1:])
                if present is not None:
                    self._seen = np.zeros(self._ring.shape[:3], bool)
        if self._ring is not None:  # y_next is the position for box j of the region made at step t - j
            episodes = slice(None) if index is None else index
            self._ring[episodes, :, t % self._ring.shape[2]] = y_next
            if self._seen is not None:
                self._seen[episodes, :, t % self._ring.shape[2]] = present_next
        while self._pending and t - self._pending[0][1] + 1 == self._pending[0][0].centre.shape[2]:
            region, made, was_live, made_sel, there, agent_class = self._pending.pop(0)
            if there is None:
                inside_all = region.contains_ring(self._ring[made_sel], made)
                counted = np.ones(inside_all.shape, bool)
            else:
                inside_all, counted = _seen_boxes(region, self._ring[made_sel], self._seen[made_sel], made, there)
            self.horizon_steps[made_sel] += was_live
            self.horizon_covered[made_sel] += np.all(inside_all, axis=1) & was_live
            self.horizon_agent_covered[made_sel] += (inside_all & counted).sum(axis=1) * was_live
            self.horizon_pairs[made_sel] += counted.sum(axis=1) * was_live
            if agent_class is not None:
                self._count_classes(made_sel, was_live, agent_class, counted, inside_all & counted)
        if action.filter is not None:
            bad = ~action.filter.feasible
            self.infeasible[sel] += bad & live_sel
            self.faults[sel] += action.filter.fault & live_sel
            self.active[sel] += action.filter.active & live_sel
            self.infeasible_hit[at] = bad[first]

    def _count_classes(self, sel, live, agent_class, counted, covered) -> None:
        """Add each class's counted and covered pairs: ``agent_class, counted, covered: (rows, N)``."""
        classes = int(agent_class.max(initial=-1)) + 1
        if classes > self.class_pairs.shape[1]:
            grow = ((0, 0), (0, classes - self.class_pairs.shape[1]))
            self.class_pairs, self.class_covered = np.pad(self.class_pairs, grow), np.pad(self.class_covered, grow)
        for c in range(classes):
            of_c = (agent_class == c) & live[:, None]
            self.class_pairs[sel, c] += (counted & of_c).sum(axis=1)
            self.class_covered[sel, c] += (covered & of_c).sum(axis=1)

    def summary(self) -> EpisodeSummary:
        live = np.maximum(self.live_steps, 1)
        return EpisodeSummary(self.collision_step, self.stopped, self.covered_hit, self.infeasible_hit, self.covered,
                              self.regions, self.infeasible, self.faults, self.active, self.speed_sum / live,
                              np.where(self.regions > 0, self.area_sum / np.maximum(self.regions, 1), np.nan),
                              self.live_steps, self.horizon_steps, self.horizon_covered, self.horizon_agent_covered,
                              self.horizon_pairs, self.class_pairs, self.class_covered)


def _seen_boxes(region, ring: np.ndarray, seen: np.ndarray, made: int, there: np.ndarray):
    """For agents that come and go: ``(covered, counted)``, each ``(batch, N)``, of the ``k`` boxes
    of the region made at step ``made`` (centre ``(batch, N, k, 2)``) against the positions held in
    the ``ring`` (box ``j`` in slot ``(made + j) % k``) and who was present there (``seen``). An
    agent present at ``made`` (``there``) counts if still seen at the next step; it is covered if it
    lay in every box ``j`` up to the first step it was not seen (it left: a later one in its slot
    is another agent), an agent not counted vacuously."""
    batch, agents, k = region.centre.shape[:3]
    order = (made + np.arange(k)) % k
    points, alive = ring[:, :, order], np.cumprod(seen[:, :, order], axis=2).astype(bool) & there[:, :, None]
    flat = (batch, agents * k, 2)  # one box per (agent, step), as BoxRegion.contains takes them
    half = np.broadcast_to(region.half_width, region.centre.shape)
    boxes = BoxRegion(region.centre.reshape(flat), half.reshape(flat))
    inside = boxes.contains(points.reshape(flat)).reshape(batch, agents, k)
    return np.all(inside | ~alive, axis=2), alive[:, :, 0]


@kernel
def _count_motion(t, live, velocity, collided, stopped_speed, episode, collision_step, stopped, speed_sum, live_steps,
                  new):
    """The first step of :meth:`EpisodeTally.step`, row ``b`` (episode ``e = episode[b]``) by row:
    ``speed = sqrt(0 + v_x^2 + v_y^2)`` (as numpy's einsum and sqrt), ``new[b]``: a first collision
    of a live episode (any of ``collided: (batch, N)``), which records ``t`` and whether ``speed <
    stopped_speed``; ``speed_sum[e] += speed * live``, ``live_steps[e] += live``."""
    for b in range(live.size):
        e = episode[b]
        speed = math.sqrt(0.0 + velocity[b, 0] * velocity[b, 0] + velocity[b, 1] * velocity[b, 1])
        hit = False
        for i in range(collided.shape[1]):
            hit = hit or collided[b, i]
        new[b] = hit and live[b] and collision_step[e] < 0
        if new[b]:
            collision_step[e], stopped[e] = t, speed < stopped_speed
        speed_sum[e] += speed * (1.0 if live[b] else 0.0)
        live_steps[e] += live[b]


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper-Pearson) two-sided interval for a binomial proportion ``k / n``.

    >>> [round(v, 4) for v in clopper_pearson(0, 10)]
    [0.0, 0.3085]
    """
    if n <= 0 or not 0 <= k <= n:
        raise ConfigError(f"need 0 <= k <= n and n > 0; got k={k}, n={n}")
    ci = binomtest(int(k), int(n)).proportion_ci(confidence_level=level, method="exact")
    return float(ci.low), float(ci.high)


@dataclass(frozen=True)
class ControllerMetrics:
    """One row of Table I, with what the paper leaves out.

    ``coverage_step``: fraction of steps whose true next agent positions lay in the regions;
    ``coverage_episode``: fraction of episodes covered at every step (the event the
    trajectory-level score bounds). ``None`` for controllers without regions. With multi-step
    regions, ``coverage_horizon``: fraction of steps whose boxes held every agent at each of the
    next ``k`` steps; ``coverage_horizon_agent``: the same per agent, pooled over the
    ``(step, agent)`` pairs of all episodes; ``None`` otherwise.

    ``event``: the coverage event the controller's calibration bounds (None without one), and
    ``coverage_event`` its closed-loop coverage with a 95 % interval (:func:`event_coverage`):
    ``"episode"`` (trajectory-level scores): every step's one-step boxes held every agent;
    ``"step"`` (per-step scores): a step's boxes held every agent; ``"horizon_episode"``
    (``"horizon"`` score): from every step whose next ``k`` positions were simulated, every
    agent lay in all its ``k`` boxes; ``"horizon_agent"``: at a uniformly drawn such step, a
    uniformly drawn agent lay in all its ``k`` boxes; ``"horizon_pooled"``: the fraction of all
    ``(step, agent)`` pairs that did.

    ``open_loop`` (set by the studies): the same regions' coverage of ``event`` with the vehicle
    driving its reference (``open``) next to the closed loop's (``closed``) on the same
    ``episodes``, each ``[level, [low, high]]``.
    """

    name: str
    score: str | None
    alpha: float | None
    episodes: int
    collisions: int
    collision_rate: float
    collision_ci95: tuple[float, float]
    relative_collision_rate: float | None
    collisions_while_stopped: int
    collisions_outside_region: int
    collisions_infeasible: int
    infeasible_steps: int
    fault_steps: int
    coverage_step: float | None
    coverage_episode: float | None
    coverage_episode_ci95: tuple[float, float] | None
    mean_speed: float
    mean_region_area: float | None
    coverage_horizon: float | None = None
    coverage_horizon_agent: float | None = None
    event: str | None = None
    coverage_event: float | None = None
    coverage_event_ci95: tuple[float, float] | None = None
    open_loop: dict | None = None

    def to_dict(self) -> dict:
        d = asdict(self)
        for name in ("collision_ci95", "coverage_episode_ci95", "coverage_event_ci95"):
            if d[name] is not None:
                d[name] = list(d[name])
        return d


def clustered_interval(values, clusters, level_z: float = Z95) -> tuple[float, float, float]:
    """Mean of ``values: (n,)`` (e.g. 0/1 coverage) and its cluster-robust interval over ``clusters: (n,)``.

    ``p = sum(v) / n``, ``Var = C / (C - 1) sum_c (y_c - p n_c)^2 / n^2`` with ``y_c`` the sum and
    ``n_c`` the count of cluster ``c``; returns ``(p, max(0, p - z sd), min(1, p + z sd))``; with one
    cluster the interval is ``(0, 1)``.
    """
    values = np.asarray(values, dtype=float)
    _, inverse = np.unique(np.asarray(clusters), return_inverse=True)
    n, c = len(values), int(inverse.max()) + 1 if len(values) else 0
    if n == 0:
        raise ConfigError("clustered_interval needs at least one value; got 0")
    p = float(values.mean())
    if c < 2:
        return p, 0.0, 1.0
    y = np.bincount(inverse, weights=values, minlength=c)
    m = np.bincount(inverse, minlength=c)
    sd = math.sqrt(c / (c - 1) * float(np.sum((y - p * m) ** 2))) / n
    return p, max(0.0, p - level_z * sd), min(1.0, p + level_z * sd)


def _mean_ci(values: np.ndarray, z: float = Z95) -> tuple[float, tuple[float, float]]:
    """Mean of per-episode values ``(episodes,)`` in [0, 1] and its normal interval, clipped to [0, 1]."""
    mean = float(values.mean())
    se = float(values.std(ddof=1) / np.sqrt(len(values))) if len(values) > 1 else np.inf
    return mean, (max(mean - z * se, 0.0), min(mean + z * se, 1.0))


def _ratio_ci(covered: np.ndarray, total: np.ndarray, z: float = Z95) -> tuple[float, tuple[float, float]]:
    """Pooled ratio ``sum covered / sum total`` over episodes and its normal interval clustered by
    episode (linearised: residuals ``covered_i - r total_i``), clipped to [0, 1]."""
    r = float(covered.sum() / total.sum())
    n = len(total)
    if n < 2:
        return r, (0.0, 1.0)
    se = float(np.sqrt(np.sum((covered - r * total) ** 2) / (n * (n - 1))) / total.mean())
    return r, (max(r - z * se, 0.0), min(r + z * se, 1.0))


def event_coverage(summary: EpisodeSummary, event: str, agents: int) -> tuple[float, tuple[float, float]] | None:
    """Closed-loop coverage of ``event`` (one of :data:`EVENTS`) with a 95 % interval, or None
    where no episode has the regions it needs.

    Per episode: ``"episode"`` and ``"horizon_episode"`` count covered episodes (Clopper-Pearson
    interval); ``"step"`` and ``"horizon_agent"`` average each episode's fraction of covered
    steps / ``(step, agent)`` pairs (the calibration draws one per episode), with a normal
    interval over episodes; ``"horizon_pooled"`` pools the ``(step, agent)`` pairs of all
    episodes (long episodes count more; the length-weighted calibration bounds it), with a
    ratio interval clustered by episode; ``"agent"``, the lowest of the history-length classes'
    coverages (:func:`class_coverage`). ``agents``: the number ``N`` of agents (slots).
    """
    s = summary
    if event in ("episode", "step"):
        has, covered, total = s.region_steps > 0, s.covered_steps, s.region_steps
    elif event == "horizon_pooled":
        has = s.horizon_pairs > 0
        if not has.any():
            return None
        return _ratio_ci(s.horizon_agent_covered[has].astype(float), s.horizon_pairs[has].astype(float))
    elif event == "agent":  # the worst history length's (each is calibrated apart)
        levels = class_coverage(s)
        return None if not levels else min(levels.values())
    elif event == "horizon_agent":
        has = s.horizon_pairs > 0
        if np.array_equal(s.horizon_pairs, s.horizon_steps * agents):  # every agent at every step
            covered, total = s.horizon_agent_covered / agents, s.horizon_steps
        else:
            covered, total = s.horizon_agent_covered, s.horizon_pairs
    elif event == "horizon_episode":
        has, covered, total = s.horizon_steps > 0, s.horizon_covered, s.horizon_steps
    else:
        raise ConfigError(f"unknown event {event!r}; choose one of {', '.join(map(repr, EVENTS))}")
    n = int(has.sum())
    if n == 0:
        return None
    if event in ("episode", "horizon_episode"):
        k = int(np.sum(covered[has] == total[has]))
        return k / n, clopper_pearson(k, n)
    return _mean_ci(covered[has] / total[has])


def class_coverage(summary: EpisodeSummary) -> dict[int, tuple[float, tuple[float, float]]]:
    """Coverage of the ``"agent"`` event per history-length class ``c`` (key; ``c + 1`` states seen,
    the last class and more), with a 95 % interval: each episode's fraction of its class-``c`` pairs
    covered, averaged over the episodes with such pairs (the calibration draws one per episode)."""
    out = {}
    for c in range(summary.class_pairs.shape[1]):
        has = summary.class_pairs[:, c] > 0
        if has.any():
            out[c] = _mean_ci(summary.class_covered[has, c] / summary.class_pairs[has, c])
    return out


def summarise(result, reference_rate: float | None = None) -> ControllerMetrics:
    """Metrics of one closed-loop run, a :class:`sparc.simulation.SimulationResult` (its
    ``summary``, ``episodes``, ``agents`` and ``controller``); ``reference_rate`` gives the paper's
    relative rate."""
    s, n = result.summary, result.episodes
    hit = s.collided
    k = int(hit.sum())
    rate = k / n
    has_region = bool(np.any(s.region_steps > 0))
    episode_covered = int(np.sum(s.covered_steps == s.region_steps)) if has_region else None
    windows, agents = int(s.horizon_steps.sum()), result.agents
    event = result.controller.get("event")
    cov_event = None if event is None else event_coverage(s, event, agents)
    return ControllerMetrics(
        name=result.controller["name"], score=result.controller["score"], alpha=result.controller["alpha"],
        episodes=n, collisions=k, collision_rate=rate, collision_ci95=clopper_pearson(k, n),
        relative_collision_rate=(rate / reference_rate) if reference_rate else None,
        collisions_while_stopped=int(np.sum(hit & s.stopped_at_collision)),
        collisions_outside_region=int(np.sum(hit & ~s.covered_at_collision)) if has_region else k,
        collisions_infeasible=int(np.sum(hit & s.infeasible_at_collision)),
        infeasible_steps=int(s.infeasible_steps.sum()),
        fault_steps=int(s.fault_steps.sum()),
        coverage_step=float(s.covered_steps.sum() / s.region_steps.sum()) if has_region else None,
        coverage_episode=episode_covered / n if has_region else None,
        coverage_episode_ci95=clopper_pearson(episode_covered, n) if has_region else None,
        mean_speed=float(s.mean_speed.mean()),
        mean_region_area=float(np.nanmean(s.region_area)) if has_region else None,
        coverage_horizon=float(s.horizon_covered.sum() / windows) if windows else None,
        coverage_horizon_agent=(float(s.horizon_agent_covered.sum() / s.horizon_pairs.sum())
                                if s.horizon_pairs.sum() else None),
        event=event, coverage_event=None if cov_event is None else cov_event[0],
        coverage_event_ci95=None if cov_event is None else cov_event[1],
    )
