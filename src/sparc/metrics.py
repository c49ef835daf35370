"""Collision rates with exact intervals, relative rates, closed-loop coverage."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.stats import binomtest

from .simulation import SimulationResult

__all__ = ["clopper_pearson", "ControllerMetrics", "summarise"]


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper-Pearson) two-sided interval for a binomial proportion ``k / n``.

    >>> [round(v, 4) for v in clopper_pearson(0, 10)]
    [0.0, 0.3085]
    """
    if n <= 0 or not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n and n > 0; got k={k}, n={n}")
    ci = binomtest(int(k), int(n)).proportion_ci(confidence_level=level, method="exact")
    return float(ci.low), float(ci.high)


@dataclass(frozen=True)
class ControllerMetrics:
    """One row of Table I, with what the paper leaves out.

    ``coverage_step``: fraction of steps whose true next agent positions lay in the regions;
    ``coverage_episode``: fraction of episodes covered at every step (the event the
    trajectory-level score bounds). ``None`` for controllers without regions. With multi-step
    regions, ``coverage_horizon``: fraction of steps whose boxes held every agent at each of the
    next ``k`` steps; ``coverage_horizon_agent``: the same per agent (the event the
    ``"horizon_agent"`` score bounds); ``None`` otherwise.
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

    def to_dict(self) -> dict:
        d = asdict(self)
        d["collision_ci95"] = list(self.collision_ci95)
        if self.coverage_episode_ci95 is not None:
            d["coverage_episode_ci95"] = list(self.coverage_episode_ci95)
        return d


def summarise(result: SimulationResult, reference_rate: float | None = None) -> ControllerMetrics:
    """Metrics of one closed-loop run; ``reference_rate`` gives the paper's relative rate."""
    s, n = result.summary, result.episodes
    hit = s.collided
    k = int(hit.sum())
    rate = k / n
    has_region = bool(np.any(s.region_steps > 0))
    episode_covered = int(np.sum(s.covered_steps == s.region_steps)) if has_region else None
    windows, agents = int(s.horizon_steps.sum()), result.agents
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
        coverage_horizon_agent=float(s.horizon_agent_covered.sum() / (windows * agents)) if windows else None,
    )
