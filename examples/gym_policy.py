"""A Gymnasium policy behind the SPARC safety filter, on the paper's crosswalk.

The policy knows nothing about pedestrians: it cruises at a constant 7 m/s, the most dangerous
constant speed at this crosswalk. SPARC's pipeline (:func:`sparc.pipeline.fit`: collect at constant speeds, train the
MLP, calibrate) builds the filter; :class:`sparc.wrappers.SafetyFilterWrapper`
puts it between the policy and :class:`sparc.models.envs.CrosswalkEnv`, and reports in ``info["safety"]``
what it did. The same seeds are run with and without the filter. Any Gymnasium policy (a trained
RL agent) plugs in where ``cruise`` is.

    python examples/gym_policy.py           # 2000 trajectories, 20 epochs, 500 episodes (a minute or two)
    python examples/gym_policy.py --small   # seconds

Needs gymnasium: pip install "sparc[gym]".
"""

from __future__ import annotations

import argparse

import numpy as np

from sparc.control import SPARCController
from sparc.mlp import TrainConfig
from sparc.models.envs import CrosswalkEnv
from sparc.models.scenarios import CrosswalkScenario
from sparc.pipeline import FitConfig, fit
from sparc.safety import SafetyFilter
from sparc.wrappers import SafetyFilterWrapper


def cruise(observation: np.ndarray) -> np.ndarray:
    """The policy: observation ``Z = (p, v, Y)`` -> speed ``(1,)``, ignoring the pedestrian."""
    return np.array([7.0])


def sparc_controller(scenario: CrosswalkScenario, *, small: bool, seed: int, alpha: float) -> SPARCController:
    """Collect, train, calibrate: SPARC(alpha) with the jointly valid score."""
    n_train, n_cal, epochs = (200, 100, 3) if small else (2000, 1000, 20)
    fitted = fit(scenario, FitConfig(train_trajectories=n_train, val_trajectories=n_train // 10,
                                     cal_trajectories=n_cal, train=TrainConfig(epochs=epochs), seed=seed))
    safety_filter = SafetyFilter(system=scenario.system, d_safe=scenario.d_safe, gamma=1.0)
    return fitted.controller("joint", alpha, safety_filter)


def run(*, small: bool, seed: int = 0, alpha: float = 0.15) -> dict:
    """Episodes of ``cruise`` with and without the filter; returns the counts per environment."""
    scenario = CrosswalkScenario()
    episodes = 40 if small else 500
    envs = {"policy alone": CrosswalkEnv(scenario),
            f"behind SPARC({alpha})": SafetyFilterWrapper(CrosswalkEnv(scenario),
                                                          sparc_controller(scenario, small=small, seed=seed,
                                                                           alpha=alpha),
                                                          state=CrosswalkEnv.sparc_state)}
    results = {}
    for name, env in envs.items():
        collisions, total_reward, steps, active, infeasible = 0, 0.0, 0, 0, 0
        for episode in range(episodes):
            observation, info = env.reset(seed=seed + episode)
            done = False
            while not done:
                observation, reward, terminated, truncated, info = env.step(cruise(observation))
                total_reward += reward
                steps += 1
                safety = info.get("safety", {})
                active += safety.get("active", False)
                infeasible += not safety.get("feasible", True)
                done = terminated or truncated
            collisions += terminated
        results[name] = dict(collisions=collisions, episodes=episodes, mean_return=total_reward / episodes,
                             active_steps=active, infeasible_steps=infeasible, steps=steps)
        line = f"{name:>20}: collisions {collisions}/{episodes}, mean return {total_reward / episodes:7.1f}"
        if isinstance(env, SafetyFilterWrapper):
            line += f", filter active in {active}/{steps} steps, infeasible (braked, no guarantee) in {infeasible}"
        print(line)
    return results


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--small", action="store_true", help="tiny data, training and evaluation (seconds)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    run(small=args.small, seed=args.seed)


if __name__ == "__main__":
    main()
