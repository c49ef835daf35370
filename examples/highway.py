"""A third-party client: SPARC in front of a policy in highway-env's ``highway-fast-v0``.

The policy cruises toward 30 m/s and ignores the traffic. The simulator's vehicles (IDM car
following, MOBIL lane changes, 21-24 m/s) react to the ego: those behind brake for it, those beside
it change into its lane only where it need not brake hard. SPARC follows every vehicle within
sensing range of the ego by identity, vehicles coming into range and leaving it, predicts each from
its own history and the ego's state, calibrates boxes around the predictions, and filters the
policy's acceleration so that the ego keeps out of them. The same seeds are driven with and without
the filter. Everything goes through the public API: :func:`sparc.pipeline.fit` on a
:class:`sparc.data.TrajectoryDataset` of highway-env rollouts, :class:`sparc.safety.SafetyFilter`,
and :class:`sparc.wrappers.SafetyFilterWrapper` with the state map :class:`VehiclesInRange`.

    python examples/highway.py           # 110 rollouts to fit, 60 seeds per policy (about 5 minutes)
    python examples/highway.py --small   # 10 s episodes, a few rollouts (seconds; what the test runs)

Needs highway-env: ``pip install "sparc[highway]"``.

**The environment.** ``highway-fast-v0`` as registered (3 lanes, 20 vehicles, 30 s, simulated at
5 Hz) with two settings changed: the action is ``ContinuousAction`` with longitudinal control only,
rescaled (:class:`gymnasium.wrappers.RescaleAction`) to the ego's acceleration in m/s^2 (highway-env's
range, ``[-5, 5]``); and the policy decides at 5 Hz, the simulation's own rate, instead of once a
second. A barrier function constrains the input at the sampling instants and holds it in between;
at 1 Hz the ego would drive 25 m on one unchecked input, five car lengths.

**Why no steering.** highway-env steers a kinematic bicycle, ``p_dot = v (cos(psi + beta), sin(psi
+ beta))`` with ``beta = arctan(tan(delta) / 2)``, which is not control-affine in the steering angle
``delta``. Linearised, steering acts on the position at relative degree one and the acceleration at
relative degree two, and :class:`sparc.safety.SafetyFilter` takes one relative degree for all inputs
(at degree one it would only steer, never brake); steering also needs barriers for the road's edges
and the ego's heading. Without it the ego keeps its lane, which is exact on this straight road
(zero steering holds the heading at 0).

**The system** (:class:`HighwayEgo`): a double integrator along the lane in a frame moving at
``c = 20`` m/s, ``x = (s, l, v)``, ``s_dot = v - c``, ``l_dot = 0``, ``v_dot = u``, position
``p = (s, l)``: ``s`` is the distance along the road from where the ego started less ``c t``, ``l``
the lateral position scaled by 2.5. Its approximations of highway-env's kinematics:

* highway-env moves a vehicle by explicit Euler at 0.2 s (the position by the old speed, then the
  speed by the acceleration); the model is the exact double integrator, ``a dt^2 / 2 <= 0.1`` m per
  step apart.
* highway-env soft-clips speeds to ``[-40, 40]`` m/s; the model has no bound on ``v`` (the speeds
  here stay in ``[0, 31]``). The fallback brakes to a stop, not into reverse.
* Cars are 5 m x 2 m rectangles and collide when they overlap; SPARC keeps a point ``d_safe`` from a
  box. With the lateral coordinate scaled by 2.5, the overlap of two cars in line, ``|dx| < 5`` and
  ``|dy| < 2`` m, is the square ``|ds|, |dl| < 5``, which the disc ``d_safe = 8`` covers (corner at
  7.07, the rest for headings up to about 0.15 rad in a lane change), while a car in the next lane
  (4 m away, ``l`` 10 apart) lies outside it; the calibrated box of a car alongside may reach into the
  disc, as a lane change starting within 0.2 s would.
* The frame is Galilean, so the dynamics are exact in it; what the frame changes is the barrier.
  :class:`sparc.safety.SafetyFilter` treats every box as standing still (it has no term for an
  agent's velocity) and compares the ego now with the box its agent will be in one step later (paper
  eq. 19). In the road's own frame every car ahead would be a wall 25 m/s the ego must stop for; in
  a frame moving at the traffic's mean speed, a car braking ahead closes in faster than the barrier
  assumes (with ``c = 25`` the filtered policy crashed in 14 of 20 trial seeds). At ``c = 20``, the
  low end of the traffic's speeds, the cars ahead move away from the ego in the frame unless they
  brake below 20 m/s, so "standing still" errs on the safe side for them (no crash in 20 seeds at
  ``c`` = 15, 18 or 20); cars behind faster than ``c`` close in faster than assumed, and IDM makes
  them brake for the ego. The one-step lag costs at most ``(v - c) dt = 2`` m at 30 m/s.

**The agents** (:class:`VehiclesInRange`): every vehicle within :data:`SENSING_RANGE` of the ego (in
``(s, l)``, 60 m: about 2 s ahead and behind at the speed differences here), with its identity
(highway-env's vehicle object). A vehicle that comes into range is a new agent, one that leaves it is
forgotten (:meth:`sparc.runtime.Runtime.act` with ``ids``; in the data, slots with a NaN where empty,
:mod:`sparc.tracks`); each keeps its own history, so no vehicle's past enters another's forecast.
Collisions with vehicles out of range count all the same, and the table says how many there were.

**Prediction and calibration**: :func:`sparc.pipeline.fit` on rollouts of a data-collection driver
(IDM toward a random desired speed in ``[18, 32]`` m/s with a random time gap in ``[0.2, 2]`` s,
plus noise), the per-agent coupled forecaster (``FitConfig(predictor="coupled")``: each vehicle's
last ``H = 5`` positions (1 s) and the ego's position and velocity, with its ego-free fallback), and
the ``"agent_episode"`` score at ``alpha = 0.1``: every vehicle in range, at every step of an
episode, in its box, jointly (the paper's trajectory-level guarantee, for a changing set), with
box shapes per history length: a vehicle seen for one state stands still in the forecast, for two
to four moves at constant velocity, from five on the model's. (The per-pair ``"agent"`` score
covers 90 % of (step, vehicle) pairs; lane changes are rare among them, so its boxes are a few
centimetres wide.) The guarantee is for episodes
exchangeable with the calibration rollouts; the filtered policy's are not (it follows closer and
brakes differently), as in the paper's closed loop. The filter is the second-order CBF
(``relative_degree=2``: the barrier is on the position, the input an acceleration).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from dataclasses import dataclass

import gymnasium as gym
import highway_env  # noqa: F401  (registers highway-fast-v0)
import numpy as np
from gymnasium.wrappers import RescaleAction

from sparc.data import TrajectoryDataset
from sparc.metrics import clopper_pearson
from sparc.pipeline import FitConfig, fit
from sparc.safety import SafetyFilter
from sparc.scenarios import Scenario
from sparc.simulation import Trajectories
from sparc.systems import ControlAffineSystem
from sparc.tracks import AgentSlots
from sparc.wrappers import SafetyFilterWrapper

ENV_ID = "highway-fast-v0"
FREQUENCY = 5  # Hz: decisions per second, highway-fast-v0's simulation frequency
ACCEL = 5.0  # m/s^2: highway-env's ContinuousAction.ACCELERATION_RANGE is (-5, 5)
FRAME_SPEED = 20.0  # m/s: c, the frame's speed along the road (the low end of the traffic's speeds)
LATERAL_SCALE = 2.5  # l = 2.5 y: a car's width (2 m) becomes its length (5 m)
D_SAFE = 8.0  # covers the overlap square |ds|, |dl| < 5 (corner 7.07) with room for small headings
CRUISE_SPEED = 30.0  # m/s: what the policy drives toward
SENSING_RANGE = 60.0  # m in (s, l): the vehicles this close to the ego are its agents
SCORE = "agent_episode"  # every vehicle in range at every step of an episode, jointly
ALPHA = 0.1


def env_config(duration: float) -> dict:
    """highway-fast-v0's settings changed here: longitudinal continuous action, 5 Hz decisions."""
    return {"action": {"type": "ContinuousAction", "lateral": False, "longitudinal": True},
            "policy_frequency": FREQUENCY, "duration": duration}


def episode_steps(duration: float) -> int:
    """Steps of an episode that is not cut short: highway-env adds ``1 / FREQUENCY`` to its clock
    each step and truncates once the clock reaches ``duration`` (151 steps for 30 s: the float sum
    of 150 fifths falls just short of 30)."""
    clock, steps = 0.0, 0
    while not clock >= duration:
        clock += 1 / FREQUENCY
        steps += 1
    return steps


def make_env(duration: float, *, observation: str | None = None) -> gym.Env:
    """highway-fast-v0 with :func:`env_config`, its action the ego's acceleration in m/s^2."""
    config = env_config(duration)
    if observation is not None:
        config["observation"] = {"type": observation}
    bound = np.full(1, ACCEL, dtype=np.float32)
    return RescaleAction(gym.make(ENV_ID, config=config), -bound, bound)


@dataclass(frozen=True, kw_only=True)
class HighwayEgo(ControlAffineSystem):
    """The ego in its lane, in a frame moving at ``frame_speed`` ``c``: ``x = (s, l, v)``,
    ``x_dot = f(x) + g(x) u`` with ``f(x) = (v - c, 0, 0)``, ``g(x) = (0, 0, 1)``, ``u`` the
    acceleration in ``[-accel, accel]`` m/s^2; position ``p(x) = (s, l)``, ``p_ddot = (u, 0)``.
    Shapes: ``x: (batch, 3)``, ``u: (batch, 1)``."""

    frame_speed: float = FRAME_SPEED
    accel: float = ACCEL
    brake_time: float = 0.2  # s: the fallback brakes to a stop at up to ``accel``, not beyond
    state_dim: int = 3

    @property
    def u_min(self) -> np.ndarray:
        return np.array([-self.accel])

    @property
    def u_max(self) -> np.ndarray:
        return np.array([self.accel])

    def f(self, x):
        out = np.zeros_like(x)
        out[:, 0] = x[:, 2] - self.frame_speed
        return out

    def g(self, x):
        out = np.zeros((len(x), 3, 1))
        out[:, 2, 0] = 1.0
        return out

    def position(self, x):
        return x[:, :2].copy()

    def position_jacobian(self, x):
        return np.broadcast_to(np.eye(2, 3), (len(x), 2, 3)).copy()

    def position_acceleration(self, x):
        """``p_ddot = A0 + A1 u``: ``A0 = 0: (batch, 2)``, ``A1 = (1, 0): (batch, 2, 1)``."""
        a1 = np.zeros((len(x), 2, 1))
        a1[:, 0, 0] = 1.0
        return np.zeros((len(x), 2)), a1

    def fallback_control(self, x):
        """Brake toward a stop: ``clip(-v / brake_time, -accel, accel)``, ``(batch, 1)``."""
        return np.clip(-x[:, 2:3] / self.brake_time, -self.accel, self.accel)


EGO = HighwayEgo()


class VehiclesInRange:
    """The state map ``(env, observation) -> (x: (3,), y: (n, 2), ids)``: the :class:`HighwayEgo` state
    and the ``(s, l)`` of every vehicle within ``sensing_range`` of the ego, with its identity (the
    ``id`` of highway-env's vehicle object, unique while the episode's road lives); read from
    ``env.unwrapped`` (highway-env's road), not from the observation."""

    def __init__(self, sensing_range: float = SENSING_RANGE, system: HighwayEgo = EGO):
        self.sensing_range, self.system = float(sensing_range), system
        self.ids: list = []  # the agents of the last call
        self._road, self._origin = None, 0.0

    def __call__(self, env: gym.Env, observation=None) -> tuple[np.ndarray, np.ndarray, list]:
        sim = env.unwrapped
        ego = sim.vehicle
        if sim.road is not self._road:  # a new episode (highway-env builds a new road): a new frame
            self._road, self._origin = sim.road, float(ego.position[0])
        shift = self._origin + self.system.frame_speed * sim.steps / sim.config["simulation_frequency"]
        x = np.array([ego.position[0] - shift, LATERAL_SCALE * ego.position[1], ego.speed * np.cos(ego.heading)])
        others = [v for v in sim.road.vehicles if v is not ego]
        y = np.array([[v.position[0] - shift, LATERAL_SCALE * v.position[1]] for v in others]).reshape(-1, 2)
        near = np.hypot(y[:, 0] - x[0], y[:, 1] - x[1]) <= self.sensing_range
        self.ids = [id(v) for v, keep in zip(others, near) if keep]
        return x, y[near], list(self.ids)

    def crashed_out_of_range(self, env: gym.Env) -> bool:
        """Whether the ego crashed into a vehicle that was not among its agents at the last step."""
        sim = env.unwrapped
        return any(v.crashed and v is not sim.vehicle and id(v) not in self.ids for v in sim.road.vehicles)


def cruise(observation: np.ndarray) -> np.ndarray:
    """The policy: highway-env's Kinematics observation ``(5, 5)`` -> acceleration ``(1,)`` m/s^2
    toward :data:`CRUISE_SPEED`, whatever is ahead (row 0 is the ego, ``vx`` normalised by 80 m/s)."""
    speed = 80.0 * float(observation[0, 3])
    return np.array([np.clip(0.5 * (CRUISE_SPEED - speed), -ACCEL, ACCEL)], dtype=np.float32)


def collection_driver(rng: np.random.Generator):
    """A data-collection driver ``env -> acceleration (1,)``: IDM toward a desired speed in
    ``[18, 32]`` m/s with a time gap in ``[0.2, 2]`` s and a jam gap in ``[2, 10]`` m, plus
    acceleration noise (AR(1), 1 m/s^2, about 1 s correlation)."""
    v0, gap_time, jam = rng.uniform(18.0, 32.0), rng.uniform(0.2, 2.0), rng.uniform(2.0, 10.0)
    noise = [0.0]

    def act(env: gym.Env) -> np.ndarray:
        sim = env.unwrapped
        ego = sim.vehicle
        front, _ = sim.road.neighbour_vehicles(ego)
        a = 3.0 * (1.0 - (ego.speed / v0) ** 4)
        if front is not None:
            gap = max(front.position[0] - ego.position[0] - ego.LENGTH, 0.1)
            wanted = jam + ego.speed * gap_time + ego.speed * (ego.speed - front.speed) / (2.0 * np.sqrt(15.0))
            a -= 3.0 * (max(wanted, 0.0) / gap) ** 2
        noise[0] = 0.8 * noise[0] + 0.6 * rng.standard_normal()
        return np.array([np.clip(a + noise[0], -ACCEL, ACCEL)])

    return act


@dataclass(frozen=True, kw_only=True)
class HighwayDescription(Scenario):
    """What the fit is for: highway-fast-v0 with :func:`env_config`, the vehicles within
    ``sensing_range`` as agents that come and go (``slots``: the most in range at once in the data),
    :class:`HighwayEgo`. Only its description is used: :func:`sparc.pipeline.fit` takes a
    :class:`sparc.scenarios.Scenario` even when it is given the data, and highway-env, not SPARC,
    simulates these episodes, so this scenario cannot roll one out (``agent``, ``sample_initial``)."""

    open_world = True
    dt: float = 1 / FREQUENCY
    steps: int = episode_steps(30.0)
    d_safe: float = D_SAFE
    sensing_range: float = SENSING_RANGE
    slots: int = 0
    duration: float = 30.0

    @property
    def system(self) -> HighwayEgo:
        return EGO

    @property
    def agent(self):
        raise NotImplementedError("highway-env simulates the vehicles (IDM/MOBIL)")

    @property
    def num_agents(self) -> int:
        return self.slots

    def sample_initial(self, batch, rng):
        raise NotImplementedError("highway-env draws the episodes' starts")

    def to_dict(self) -> dict:
        return {"scenario": type(self).__name__, "env": ENV_ID, "config": env_config(self.duration), "dt": self.dt,
                "steps": self.steps, "d_safe": self.d_safe, "sensing_range": self.sensing_range, "slots": self.slots,
                "lateral_scale": LATERAL_SCALE, "system": {"class": type(EGO).__name__, **vars(EGO)},
                "agent": {"model": "highway-env IDMVehicle"}}


def rollout(env: gym.Env, state: VehiclesInRange, driver, seed: int, steps: int) -> dict:
    """One episode of ``driver`` from ``seed``: ego states ``x: (steps + 1, 3)``, the agents in range
    at each step in slots, ``y: (steps + 1, slots, 2)`` (NaN where a slot is empty;
    :class:`sparc.tracks.AgentSlots`), controls ``u: (steps, 1)`` and ``length``, the steps before a
    crash or the time limit (later entries repeat the last state and count nothing). The step of a
    crash is left out: the motion in it is the simulator's impact, not behaviour."""
    env.reset(seed=seed)
    slots = AgentSlots()
    x, y, ids = state(env)
    xs, ys, us, length = [x], [(slots.assign(ids), y)], [], steps
    for t in range(steps):
        u = driver(env)
        _, _, terminated, truncated, _ = env.step(u)
        us.append(u)
        if terminated:
            length = t
            break
        x, y, ids = state(env)
        xs.append(x)
        ys.append((slots.assign(ids), y))
        if truncated:
            length = t + 1
            break
    ys += [ys[-1]] * (steps + 1 - len(xs))
    xs += [xs[-1]] * (steps + 1 - len(xs))
    agents = np.full((steps + 1, max(slots.capacity, 1), 2), np.nan)
    for t, (where, positions) in enumerate(ys):
        agents[t, where] = positions
    return {"x": np.stack(xs), "y": agents, "u": np.concatenate([us, np.zeros((steps - len(us), 1))]),
            "length": length}


def collect(scenario: HighwayDescription, seeds, rng: np.random.Generator) -> TrajectoryDataset:
    """Rollouts of :func:`collection_driver` from ``seeds`` as a :class:`TrajectoryDataset` of
    :class:`HighwayDescription` with as many slots as the most vehicles in range at once."""
    # the driver and the state map read the simulator, not the observation: LiDAR is the cheapest one
    env = make_env(scenario.duration, observation="LidarObservation")
    state = VehiclesInRange(scenario.sensing_range)
    runs = [rollout(env, state, collection_driver(rng), int(s), scenario.steps) for s in seeds]
    env.close()
    width = max(r["y"].shape[1] for r in runs)
    agents = np.stack([np.pad(r["y"], ((0, 0), (0, width - r["y"].shape[1]), (0, 0)), constant_values=np.nan)
                       for r in runs])
    x = np.stack([r["x"] for r in runs])  # (K, T + 1, 3)
    k, t1 = x.shape[:2]
    flat = x.reshape(k * t1, 3)
    no_region = np.full((k, scenario.steps, width, 2), np.nan)
    trajectories = Trajectories(
        vehicle_position=EGO.position(flat).reshape(k, t1, 2),
        vehicle_velocity=EGO.velocity(flat, np.zeros((k * t1, 1))).reshape(k, t1, 2),
        agent_position=agents, control=np.stack([r["u"] for r in runs]),
        region_lower=no_region, region_upper=no_region.copy(), length=np.array([r["length"] for r in runs]))
    description = dataclasses.replace(scenario, slots=width).to_dict()
    return TrajectoryDataset(trajectories, scenario.dt, description, description["agent"])


def drive(env: gym.Env, policy, seed: int, state: VehiclesInRange) -> dict:
    """One episode of ``policy`` from ``seed``: whether the ego crashed (and into a vehicle out of
    range), the distance (m) and time (s) it drove, the filter's active and infeasible steps and the
    most agents in range at once."""
    observation, _ = env.reset(seed=seed)
    state(env)  # the frame of this episode (the wrapper's first step asks again, for the same road)
    sim = env.unwrapped
    start, steps, active, infeasible, most, done = float(sim.vehicle.position[0]), 0, 0, 0, 0, False
    while not done:
        most = max(most, len(state(env)[2]))
        observation, _, terminated, truncated, info = env.step(policy(observation))
        steps += 1
        safety = info.get("safety", {})
        active += bool(safety.get("active", False))
        infeasible += not safety.get("feasible", True)
        done = terminated or truncated
    crashed = bool(sim.vehicle.crashed)
    return {"collided": crashed, "other": crashed and state.crashed_out_of_range(env),
            "distance": float(sim.vehicle.position[0]) - start, "time": steps / FREQUENCY, "steps": steps,
            "active": active, "infeasible": infeasible, "most_in_range": most}


@dataclass(frozen=True, kw_only=True)
class Sizes:
    """Rollouts to fit (train / validation / calibration), training epochs, seeds per policy, episode length (s)."""

    train: int
    val: int
    cal: int
    epochs: int
    episodes: int
    duration: float

    @classmethod
    def default(cls) -> Sizes:
        return cls(train=50, val=10, cal=50, epochs=20, episodes=60, duration=30.0)

    @classmethod
    def small(cls) -> Sizes:
        return cls(train=6, val=2, cal=10, epochs=5, episodes=8, duration=10.0)


def run(*, small: bool = False, seed: int = 0, sensing_range: float = SENSING_RANGE, alpha: float = ALPHA) -> dict:
    """Fit SPARC on highway-env rollouts, then drive :func:`cruise` with and without it from the
    same seeds; prints and returns the table's rows (per policy: counts, the collision rate's exact
    95 % interval, progress, the filter's activity), the seeds and the calibrated radius."""
    sizes = Sizes.small() if small else Sizes.default()
    scenario = HighwayDescription(sensing_range=sensing_range, duration=sizes.duration,
                                  steps=episode_steps(sizes.duration))
    collect_seq, driver_seq, eval_seq = np.random.SeedSequence(seed).spawn(3)
    n_fit = sizes.train + sizes.val + sizes.cal
    start = time.perf_counter()
    data = collect(scenario, np.random.default_rng(collect_seq).integers(2**31, size=n_fit),
                   np.random.default_rng(driver_seq))
    config = FitConfig(train_trajectories=sizes.train, val_trajectories=sizes.val, cal_trajectories=sizes.cal,
                       history=5, predictor="coupled", coupled={"max_epochs": sizes.epochs, "batch_size": 512},
                       seed=seed)
    scenario = dataclasses.replace(scenario, slots=data.trajectories.agent_position.shape[2])
    fitted = fit(scenario, config, data=data)
    fit_seconds = time.perf_counter() - start
    safety_filter = SafetyFilter(system=EGO, d_safe=D_SAFE, gamma=1.0, relative_degree=2, gamma2=1.0)
    controller = fitted.controller(SCORE, alpha, safety_filter)

    seeds = [int(s) for s in np.random.default_rng(eval_seq).integers(2**31, size=sizes.episodes)]
    alone, behind = VehiclesInRange(sensing_range), VehiclesInRange(sensing_range)
    envs = {"policy alone": (make_env(sizes.duration), alone),
            f"behind SPARC (alpha = {alpha})": (SafetyFilterWrapper(make_env(sizes.duration), controller,
                                                                     state=behind, system=EGO), behind)}
    rows = {}
    start = time.perf_counter()
    for name, (env, state) in envs.items():
        runs = [drive(env, cruise, s, state) for s in seeds]
        filtered = isinstance(env, SafetyFilterWrapper)
        env.close()
        collisions, steps = sum(r["collided"] for r in runs), sum(r["steps"] for r in runs)
        rows[name] = {"filtered": filtered, "episodes": len(runs), "collisions": collisions,
                      "ci95": clopper_pearson(collisions, len(runs)),
                      "collisions_other": sum(r["other"] for r in runs),
                      "distance": float(np.mean([r["distance"] for r in runs])),
                      "mean_speed": sum(r["distance"] for r in runs) / sum(r["time"] for r in runs),
                      "active": sum(r["active"] for r in runs), "infeasible": sum(r["infeasible"] for r in runs),
                      "steps": steps, "most_in_range": max(r["most_in_range"] for r in runs)}
    radius = controller.radius[-1, 0]  # agents seen for the full history, one step ahead
    print(table(rows))
    most = max(r["most_in_range"] for r in rows.values())
    print(f"\nSeeds {sizes.episodes} per policy, {sizes.duration:g} s episodes, the vehicles within "
          f"{sensing_range:g} m followed (up to {most} at once). "
          f"Fit: {n_fit} rollouts, {fit_seconds:.0f} s; driving: {time.perf_counter() - start:.0f} s. Boxes dt R = "
          f"{scenario.dt * radius[0]:.2f} m along, {scenario.dt * radius[1] / LATERAL_SCALE:.2f} m across the road, "
          f"for vehicles seen for 5 states, calibrated on {sizes.cal} rollouts (score {SCORE!r}).")
    return {"rows": rows, "seeds": seeds, "radius": radius.tolist(), "fitted": fitted}


def table(rows: dict) -> str:
    """The markdown table of :func:`run`'s rows."""
    header = ("| policy | episodes | collisions | collision % [95 % CI] | of them with a vehicle out of range "
              "| distance m / episode | mean speed m/s | filter active / infeasible steps |")
    lines = [header, "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, r in rows.items():
        low, high = r["ci95"]
        filtered = f"{r['active']} / {r['infeasible']} of {r['steps']}" if r["filtered"] else ""
        lines.append(f"| {name} | {r['episodes']} | {r['collisions']} | {100 * r['collisions'] / r['episodes']:.1f} "
                     f"[{100 * low:.1f}, {100 * high:.1f}] | {r['collisions_other']} | {r['distance']:.0f} | "
                     f"{r['mean_speed']:.2f} | {filtered} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--small", action="store_true", help="10 s episodes, a few rollouts (seconds)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--range", type=float, default=SENSING_RANGE, dest="sensing_range",
                        help="the vehicles within this distance (m) of the ego are its agents")
    args = parser.parse_args(argv)
    run(small=args.small, seed=args.seed, sensing_range=args.sensing_range)


if __name__ == "__main__":
    main()
