"""Batch-1 latency of SPARC online (:class:`sparc.runtime.Runtime`), beside the SPARC authors' controller.

For ``N`` pedestrians of the authors' scenario, one robot drives closed-loop episodes with the
runtime deciding every step: the paper's one-step CBF filter, and the path filter on 15-step
per-pedestrian regions. Every ``Runtime.act`` call is timed (``perf_counter_ns``): median and 95th
percentile. The predictors are MLPs of the paper's shape (history 5, hidden 64-64) with their
initial weights and the radius is fixed: the time of a call does not depend on either.

The authors' released controller (``cbf_controller_multi_pedestrian`` of their
``cbf/current_cbf_controller.py``, repository ``Yangming911/Conformal_Tube_MPC``) is timed on the
same states when a checkout of their code is given and cvxpy and pandas are installed: as released
(it loads its network from disk at every call) and with the network loaded once. Their trained
network is not in their repository, so a network of their architecture (``WalkerSpeedPredictor``,
7-128-128-64-2) with its initial weights is written to a temporary file; its time does not depend
on the weights either. Without the checkout that column is skipped with a message.
"""

from __future__ import annotations

import contextlib
import importlib
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

#: (name, horizon k) of the filters timed
FILTERS = (("cbf", 1), ("path", 15))


def _controller(scenario, kind: str, horizon: int):
    from sparc.control import SPARCController
    from sparc.mlp import MLPPredictor
    from sparc.prediction import HorizonPredictor
    from sparc.safety import PathFilter, SafetyFilter

    n = scenario.num_agents
    base = MLPPredictor(history=5, features=4 + 2 * n, agents=n * horizon)
    predictor = base if horizon == 1 else HorizonPredictor(base, horizon)
    filt = (SafetyFilter(system=scenario.system, d_safe=scenario.d_safe) if kind == "cbf"
            else PathFilter(system=scenario.system, d_safe=scenario.d_safe))
    return SPARCController(predictor, np.full((horizon, 2), 0.3), filt, scenario.dt)


def episodes(scenario, controller, steps: int, seed: int):
    """Drive batch-1 episodes until ``steps`` decisions, timing each ``Runtime.act``: the latencies
    ``(steps,)`` in s and the state before each decision, ``(x, y, agent velocity, u_prev, u_ref)``."""
    from sparc.runtime import Runtime

    rng = np.random.default_rng(seed)
    runtime = Runtime(scenario.system, controller)
    system, agent, dt = scenario.system, scenario.agent, scenario.dt
    latencies, states = [], []
    while len(latencies) < steps:
        x, y, reference = scenario.sample_initial(1, rng)
        agent_state = agent.initial_state(y, rng)
        u_prev = scenario.reference_control(0, x, reference)
        velocity = np.zeros_like(y)
        runtime.reset(1, u_prev=u_prev)
        for t in range(scenario.steps):
            u_ref = scenario.reference_control(t, x, reference)
            states.append((x[0].copy(), y[0].copy(), velocity[0].copy(), float(u_prev[0, 0]), float(u_ref[0, 0])))
            start = time.perf_counter_ns()
            u, _ = runtime.act(x[0], y[0], u_ref[0])
            latencies.append((time.perf_counter_ns() - start) * 1e-9)
            p, v = system.position(x), system.velocity(x, u_prev)
            velocity, agent_state = agent.step(p, v, y, agent_state, rng)
            y = y + dt * velocity
            runtime.observe(y[0])
            x, u_prev = system.step(x, u[None], dt), u[None]
            if scenario.finished(x, y)[0] or len(latencies) >= steps:
                break
    return np.array(latencies), states


class AuthorsController:
    """Their ``cbf_controller_multi_pedestrian`` imported from a checkout at ``repo``, with a network
    of their architecture in a temporary file; ``cached=True`` loads it once instead of at every call."""

    def __init__(self, repo: Path, workdir: Path):
        import torch

        self.repo = Path(repo)
        sys.path.insert(0, str(self.repo))
        self.module = importlib.import_module("cbf.current_cbf_controller")
        self._collided = importlib.import_module("envs.simulator")._is_collision_multi_pedestrian
        model_def = importlib.import_module("models.model_def")
        self.model_path = str(workdir / "walker_speed_predictor.pth")
        net = model_def.WalkerSpeedPredictor()
        torch.save({"model_state_dict": net.state_dict(), "config": {"model_name": "WalkerSpeedPredictor"}},
                   self.model_path)
        self._released = self.module.WalkerActionPredictor

    @contextlib.contextmanager
    def cached(self):
        """Their controller with the network loaded once (their code builds it at every call)."""
        loaded = self._released(model_path=self.model_path, device="cpu")
        self.module.WalkerActionPredictor = lambda *args, **kwargs: loaded
        try:
            yield
        finally:
            self.module.WalkerActionPredictor = self._released

    @staticmethod
    def state(x, y, velocity, u_prev) -> dict:
        """Their state dictionary for our vehicle state, pedestrians and their velocities."""
        return {"car_x": float(x[0]), "car_y": 12.0, "car_v": u_prev, "walker_x": list(map(float, y[:, 0])),
                "walker_y": list(map(float, y[:, 1])), "walker_vx": list(map(float, velocity[:, 0])),
                "walker_vy": list(map(float, velocity[:, 1]))}

    def decides(self, state: dict) -> bool:
        """Their controller computes a control here (it returns 0 at once where it sees a collision)."""
        return not self._collided(state)

    def __call__(self, state: dict) -> float:
        return self.module.cbf_controller_multi_pedestrian(state, d_safe=2.5, model_path=self.model_path,
                                                           device="cpu")

    def close(self) -> None:
        sys.path.remove(str(self.repo))
        for name in [m for m in sys.modules if m.split(".")[0] in ("cbf", "models", "envs", "utils")]:
            del sys.modules[name]


def _time_authors(controller: AuthorsController, states, calls: int) -> np.ndarray:
    """Their controller on the first ``calls`` states where it decides (not those it answers at once)."""
    theirs = [s for s in (controller.state(x, y, v, u) for x, y, v, u, _ in states) if controller.decides(s)][:calls]
    out = []
    for state in theirs:
        start = time.perf_counter_ns()
        controller(state)
        out.append((time.perf_counter_ns() - start) * 1e-9)
    return np.array(out)


def bench_latency(counts=(1, 3, 9), steps: int = 2000, authors_calls: int = 300, authors_repo=None,
                  figure=None, target_ms: float = 0.5) -> list[dict]:
    """Median and p95 of one ``Runtime.act`` (ms) per filter and pedestrian count; the authors'
    controller on the first ``authors_calls`` of the same states where ``authors_repo`` is given."""
    import torch

    from sparc.models.scenarios import AuthorsScenario

    torch.set_num_threads(1)
    figures = []
    authors = None
    with tempfile.TemporaryDirectory() as tmp:
        if authors_repo is not None:
            try:
                authors = AuthorsController(Path(authors_repo), Path(tmp))
            except ImportError as exc:
                print(f"latency: skipping the authors' controller ({exc}; it needs cvxpy and pandas)", file=sys.stderr)
        else:
            print("latency: skipping the authors' controller (give --authors-repo PATH, a checkout of "
                  "Yangming911/Conformal_Tube_MPC)", file=sys.stderr)
        for n in counts:
            scenario = AuthorsScenario(pedestrians=n)
            states = None
            for kind, horizon in FILTERS:
                controller = _controller(scenario, kind, horizon)
                episodes(scenario, controller, 50, seed=1)  # warm-up: compilation, caches
                latencies, states_k = episodes(scenario, controller, steps, seed=2)
                states = states if states is not None else states_k
                med, p95 = np.median(latencies) * 1e3, np.percentile(latencies, 95) * 1e3
                target = f"p95 <= {target_ms} ms" if (kind, n) == ("path", 3) else None
                figures.append(figure(f"latency_{kind}_N{n}", p95, "ms", median_ms=med, p95_ms=p95,
                                      calls=len(latencies), horizon=horizon, pedestrians=n, target=target,
                                      met=None if target is None else bool(p95 <= target_ms)))
            if authors is not None:
                released = _time_authors(authors, states, authors_calls)
                with authors.cached():
                    cached = _time_authors(authors, states, authors_calls)
                ours = next(f for f in figures if f["name"] == f"latency_cbf_N{n}")
                for name, times in (("released", released), ("model_loaded_once", cached)):
                    median = float(np.median(times) * 1e3)
                    figures.append(figure(f"latency_authors_{name}_N{n}", float(np.percentile(times, 95) * 1e3), "ms",
                                          median_ms=median, calls=len(times), pedestrians=n,
                                          compared_to=ours["name"], ratio=median / ours["median_ms"]))
        if authors is not None:
            authors.close()
    return figures


def _crowd_controller(kind: str, horizon: int, dt: float, d_safe: float, system):
    """SPARC with the per-agent coupled forecaster (history 5, its initial weights: the time of a call
    does not depend on them) and a fixed radius per history length."""
    from sparc.control import SPARCController
    from sparc.coupled import CoupledPredictor
    from sparc.prediction import PerAgentPredictor
    from sparc.safety import PathFilter, SafetyFilter

    predictor = PerAgentPredictor(CoupledPredictor(history=5, horizon=horizon, dt=dt))
    filt = SafetyFilter(system=system, d_safe=d_safe) if kind == "cbf" else PathFilter(system=system, d_safe=d_safe)
    return SPARCController(predictor, np.full((5, horizon, 2), 0.3), filt, dt)


def crowd_episode(controller, system, agents: int, steps: int, seed: int) -> np.ndarray:
    """``steps`` batch-1 decisions among ``agents`` pedestrians walking across a 25 m road at 1.4 m/s
    (x uniform in [0, 84] m), each leaving at the far side and replaced by a new id at the near one:
    the seconds of each ``Runtime.act`` with ids, ``(steps,)``."""
    from sparc.runtime import Runtime

    rng = np.random.default_rng(seed)
    runtime = Runtime(system, controller)
    runtime.reset(1, u_prev=np.array([10.0]))
    y = np.column_stack([rng.uniform(0, 84, agents), rng.uniform(0, 25, agents)])
    ids, born = list(range(agents)), agents
    x, out = np.zeros(1), []
    for _ in range(steps):
        start = time.perf_counter_ns()
        u, _ = runtime.act(x, y, [10.0], ids=ids)
        out.append((time.perf_counter_ns() - start) * 1e-9)
        y = y + 0.1 * np.column_stack([rng.normal(0, 0.3, agents), 1.4 + rng.normal(0, 0.6, agents)])
        for i in np.flatnonzero(y[:, 1] > 25):  # crossed: gone, a new person at the near kerb
            y[i] = rng.uniform(0, 84), 0.0
            ids[i], born = born, born + 1
        x = np.asarray(system.step(x[None], u[None], 0.1))[0] % 84
    return np.array(out)


def bench_crowd_latency(counts=(1, 10, 30, 100), steps: int = 1000, figure=None, ratio_target: float = 12.0):
    """Median and p95 of one ``Runtime.act`` with ids (ms) against the number of agents present, per
    filter (one-step CBF, path filter on 15-step regions), with the per-agent coupled forecaster; the
    target ``t(100) <= 12 t(10)`` on medians."""
    import torch

    from sparc.models import RoadVehicle1D

    torch.set_num_threads(1)
    system, figures = RoadVehicle1D(lane_y=12.5), []
    for kind, horizon in FILTERS:
        medians = {}
        for n in counts:
            controller = _crowd_controller(kind, horizon, 0.1, 1.0, system)
            crowd_episode(controller, system, n, 50, seed=1)  # warm-up: compilation, caches
            latencies = crowd_episode(controller, system, n, steps, seed=2)
            medians[n] = med = float(np.median(latencies) * 1e3)
            p95 = float(np.percentile(latencies, 95) * 1e3)
            figures.append(figure(f"crowd_latency_{kind}_N{n}", med, "ms", median_ms=med, p95_ms=p95,
                                  calls=len(latencies), horizon=horizon, agents=n))
        if 10 in medians and 100 in medians:
            ratio = medians[100] / medians[10]
            figures.append(figure(f"crowd_latency_{kind}_ratio_100_10", ratio, "x",
                                  compared_to=f"crowd_latency_{kind}_N10", ratio=ratio,
                                  target=f"t(100) <= {ratio_target:g} t(10)", met=bool(ratio <= ratio_target)))
    return figures
