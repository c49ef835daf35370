"""Bring your own system: a unicycle robot among people crossing its path, kept safe by SPARC.

The README's example hands a planar robot to the safety filter for a single step. This script
closes the loop with everything of your own:

* the robot, a unicycle ``(p_x, p_y, theta)`` with speed and turn-rate inputs, written as torch
  callables for :class:`sparc.systems.FunctionalSystem`, which differentiates its guarded point
  (0.2 m ahead of the axle) automatically;
* the person, an :class:`sparc.agents.AgentModel` that walks across and steps away from the robot;
* the scenario, a :class:`sparc.scenarios.Scenario` with its starts and reference controller.

It checks the plug-ins (:mod:`sparc.checks`), fits SPARC (:func:`sparc.pipeline.fit`: collects
joint trajectories, trains the MLP, calibrates the conformal scores), and compares the reference
controller with SPARC over many closed-loop episodes.

    python examples/own_system.py           # 2000 trajectories, 20 epochs, 5000 episodes (under a minute)
    python examples/own_system.py --small   # seconds
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np
import torch

from sparc.agents import AgentModel
from sparc.checks import check_agent, check_predictor, check_system
from sparc.control import ReferenceController
from sparc.metrics import summarise
from sparc.mlp import TrainConfig
from sparc.pipeline import FitConfig, fit
from sparc.safety import SafetyFilter
from sparc.scenarios import InitialState, Scenario
from sparc.simulation import simulate
from sparc.systems import FunctionalSystem

LOOK_AHEAD = 0.2  # m: the guarded point ahead of the axle, where both inputs act (J g is invertible)


def unicycle_f(x):
    """No drift: ``f(x) = 0``, ``(batch, 3)``."""
    return torch.zeros_like(x)


def unicycle_g(x):
    """``(p_x, p_y, theta)_dot = (v cos theta, v sin theta, omega)``: ``g(x): (batch, 3, 2)``."""
    c, s, zero = x[:, 2].cos(), x[:, 2].sin(), torch.zeros_like(x[:, 2])
    return torch.stack([c, zero, s, zero, zero, zero + 1.0], dim=-1).reshape(-1, 3, 2)


def unicycle_position(x):
    """The guarded point ``p = (p_x + l cos theta, p_y + l sin theta)``: ``(batch, 2)``."""
    return torch.stack([x[:, 0] + LOOK_AHEAD * x[:, 2].cos(), x[:, 1] + LOOK_AHEAD * x[:, 2].sin()], dim=-1)


ROBOT = FunctionalSystem(f=unicycle_f, g=unicycle_g, position=unicycle_position, state_dim=3,
                         u_min=[0.0, -1.5], u_max=[1.5, 1.5])  # speed (m/s), turn rate (rad/s); stops by default


class CrossingPerson(AgentModel):
    """``dY/dt ~ N(phi, sigma^2 I)``, ``phi = (0, walk) + push * exp(-r / l) (Y - p) / r``: walks toward
    ``+y`` and steps away from the robot at ``p`` when it is within a few ``l`` (r = ||Y - p||)."""

    walk, push, length, sigma = 0.8, 1.0, 0.7, 0.3

    def mean_velocity(self, vehicle_position, vehicle_velocity, y):
        away = y - vehicle_position[:, None, :]
        r = np.maximum(np.linalg.norm(away, axis=-1, keepdims=True), 1e-6)
        return np.array([0.0, self.walk]) + self.push * np.exp(-r / self.length) * away / r

    def sample_velocity(self, vehicle_position, vehicle_velocity, y, rng):
        return self.mean_velocity(vehicle_position, vehicle_velocity, y) + self.sigma * rng.standard_normal(y.shape)


@dataclass(frozen=True, kw_only=True)
class CorridorScenario(Scenario):
    """The robot drives from the origin along ``+x`` at a speed drawn per episode in ``[0.5, 1.5]`` m/s,
    holding its heading (``omega = -2 theta``); one person starts at ``x`` in ``[3, 7]`` m, ``y`` in
    ``[-4, -1]`` m and crosses. Collision: closer than ``d_safe``."""

    dt: float = 0.1
    steps: int = 80
    d_safe: float = 0.5

    @property
    def system(self):
        return ROBOT

    @property
    def agent(self):
        return CrossingPerson()

    @property
    def num_agents(self):
        return 1

    def sample_initial(self, batch, rng):
        speed = rng.uniform(0.5, 1.5, batch)
        y = np.stack([rng.uniform(3.0, 7.0, batch), rng.uniform(-4.0, -1.0, batch)], axis=-1)[:, None, :]
        return InitialState(np.zeros((batch, 3)), y, np.stack([speed, np.zeros(batch)], axis=1))

    def reference_control(self, t, x, reference):
        return np.clip(np.stack([reference[:, 0], -2.0 * x[:, 2]], axis=1), ROBOT.u_min, ROBOT.u_max)


def run(*, small: bool, seed: int = 0, alpha: float = 0.1) -> dict:
    """Check, collect, train, calibrate and evaluate; returns the collision rates and what SPARC did."""
    scenario = CorridorScenario()
    check_system(ROBOT)
    check_agent(scenario.agent, agents=1)

    n_train, n_cal, epochs, episodes = (150, 100, 3, 400) if small else (2000, 1000, 20, 5000)
    fitted = fit(scenario, FitConfig(train_trajectories=n_train, val_trajectories=max(n_train // 10, 1),
                                     cal_trajectories=n_cal, train=TrainConfig(epochs=epochs), seed=seed))
    check_predictor(fitted.predictor, agents=1)
    calibrator = fitted.calibrators["joint"]

    safety_filter = SafetyFilter(system=ROBOT, d_safe=scenario.d_safe, gamma=2.0)
    controllers = [ReferenceController(), fitted.controller("joint", alpha, safety_filter)]
    rows = {}
    for controller in controllers:
        m = summarise(simulate(scenario, controller, episodes=episodes, seed=seed + 1))
        rows[controller.name] = m
        coverage = "" if m.coverage_episode is None else f", episodes covered {m.coverage_episode:.1%}"
        print(f"{controller.name:>9}: collisions {m.collisions}/{m.episodes} = {m.collision_rate:.2%} "
              f"(95% CI {m.collision_ci95[0]:.2%}-{m.collision_ci95[1]:.2%}), mean speed {m.mean_speed:.2f} m/s"
              f"{coverage}")
    print(f"SPARC(alpha={alpha}) velocity box half-widths R = {np.round(calibrator.radius(alpha), 3)} m/s, "
          f"calibrated on {calibrator.n} trajectories")
    return rows


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--small", action="store_true", help="tiny data, training and evaluation (seconds)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    run(small=args.small, seed=args.seed)


if __name__ == "__main__":
    main()
