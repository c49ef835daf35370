import re
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils import seeding
from gymnasium.utils.env_checker import check_env

from oracle import OraclePredictor
from sparc.control import ReferenceController, SPARCController
from sparc.models.envs import CrosswalkEnv
from sparc.models.pedestrians import PedestrianConfig
from sparc.models.scenarios import AuthorsScenario, CrosswalkScenario
from sparc.prediction import joint_state
from sparc.safety import SafetyFilter
from sparc.wrappers import SafetyFilterWrapper

# check_env's advice that does not apply: the action box is the vehicle's speed range [0, 15] m/s, Gaussian
# agents have no finite observation box, and there is nothing to render.
EXPECTED_WARNINGS = ("we recommend using a symmetric and normalized space",
                     "observation space minimum value is -infinity", "observation space maximum value is infinity",
                     "Not able to test alternative render modes", "is different from the unwrapped version")


def _sparc(scenario, sigmas=2.0):
    filt = SafetyFilter(system=scenario.system, d_safe=scenario.d_safe, gamma=1.0)
    return SPARCController(OraclePredictor(scenario.agent), sigmas * np.asarray(scenario.pedestrian.sigma), filt,
                           scenario.dt)


class _Still:
    """An agent model that stands still (for OraclePredictor)."""

    def mean_velocity(self, vehicle_position, vehicle_velocity, y):
        return np.zeros_like(y)


def _check_env_quietly(env):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    unexpected = [str(w.message) for w in caught if not any(s in str(w.message) for s in EXPECTED_WARNINGS)]
    assert not unexpected


@pytest.mark.parametrize("scenario", [CrosswalkScenario(), CrosswalkScenario(pedestrians=3), AuthorsScenario()],
                         ids=["crosswalk", "crosswalk_3_pedestrians", "authors_social_force"])
def test_check_env_passes(scenario):
    _check_env_quietly(CrosswalkEnv(scenario))


def test_scenario_end_terminates():
    """The authors' scenario ends when the vehicle has left the 50 m road: 15 m/s for 3.4 s (its lane
    30 m away from the pedestrians)."""
    env = CrosswalkEnv(AuthorsScenario(lane_y=-30.0))
    env.reset(seed=0)
    for t in range(1, 60):
        _, _, terminated, truncated, info = env.step(np.array([15.0]))
        if terminated:
            break
    assert info["finished"] and not info["collision"] and not truncated and t == 34


def test_check_env_passes_behind_the_filter():
    _check_env_quietly(SafetyFilterWrapper(CrosswalkEnv(), _sparc(CrosswalkScenario()), state=CrosswalkEnv.sparc_state))


def _rollout(env, seed, actions):
    obs, info = env.reset(seed=seed)
    out = [obs, info["reference_control"]]
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        out += [obs, reward, terminated, truncated, info["distance"]]
        if terminated or truncated:
            break
    return out


def test_same_seed_same_episode_and_built_on_the_scenario():
    scenario = CrosswalkScenario()
    env = CrosswalkEnv(scenario)
    actions = [np.array([a]) for a in np.linspace(0.0, 15.0, 40)]
    first, again = _rollout(env, 7, actions), _rollout(CrosswalkEnv(scenario), 7, actions)
    other = _rollout(env, 8, actions)
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(first[0], other[0])
    x, y, reference = scenario.sample_initial(1, seeding.np_random(7)[0])  # reset draws the scenario's start
    system = scenario.system
    np.testing.assert_array_equal(first[0], joint_state(system.position(x), system.velocity(x, reference), y)[0])
    np.testing.assert_array_equal(first[1], reference[0])


def test_reward_is_progress_and_a_collision_terminates_with_the_penalty():
    # a pedestrian on the lane 3 m ahead of the vehicle: full speed hits it within the first steps
    scenario = CrosswalkScenario(crosswalk_centre=3.0, crosswalk_width=0.2, start_y=(12.5, 12.5),
                                 pedestrian=PedestrianConfig(walk_speed=0.1, sigma=(0.0, 0.0)))
    env = CrosswalkEnv(scenario, collision_penalty=50.0)
    env.reset(seed=0)
    for _ in range(5):
        s0 = env.x[0]
        _, reward, terminated, truncated, info = env.step(np.array([15.0]))
        if terminated:
            break
        assert reward == pytest.approx(env.x[0] - s0) and reward == pytest.approx(1.5)
    assert terminated and info["collision"] and not truncated
    assert info["distance"].min() < scenario.d_safe
    assert reward == pytest.approx(env.x[0] - s0 - 50.0)


def test_truncated_after_the_scenarios_steps():
    env = CrosswalkEnv(CrosswalkScenario(steps=5))
    env.reset(seed=1)
    flags = [env.step(np.array([0.0]))[2:4] for _ in range(5)]
    assert flags == [(False, False)] * 4 + [(False, True)]


def test_actions_are_validated_and_clipped():
    env = CrosswalkEnv()
    with pytest.raises(gym.error.ResetNeeded, match="call reset before step"):
        env.step(np.array([1.0]))
    env.reset(seed=0)
    env.step(np.array([99.0]))
    assert env.x[0] == pytest.approx(1.5)  # 15 m/s for 0.1 s
    with pytest.raises(ValueError, match=re.escape("action must have shape (1); got (2,)")):
        env.step(np.array([1.0, 2.0]))
    with pytest.raises(ValueError, match=re.escape("action must be finite; got 1 NaN or infinite entries")):
        env.step(np.array([np.nan]))


def test_wrapper_never_leaves_the_bounds_and_reports_the_filter():
    scenario = CrosswalkScenario()
    env = SafetyFilterWrapper(CrosswalkEnv(scenario), _sparc(scenario), state=CrosswalkEnv.sparc_state)
    rng = np.random.default_rng(0)
    low, high = env.action_space.low, env.action_space.high
    active = 0
    for episode in range(10):
        env.reset(seed=episode)
        done = False
        while not done:
            action = rng.uniform(-20.0, 40.0, size=1)  # a policy that ignores the bounds
            _, _, terminated, truncated, info = env.step(action)
            safety = info["safety"]
            assert np.all(low <= safety["u"]) and np.all(safety["u"] <= high) and safety["u"] in env.action_space
            np.testing.assert_array_equal(safety["u_ref"], action)
            assert safety["h"].shape == (1,) and safety["lower"].shape == safety["upper"].shape == (1, 2)
            assert not safety["fault"]
            active += safety["active"]
            done = terminated or truncated
    assert active > 0


def test_wrapper_cuts_the_collisions_of_a_reckless_policy():
    """A constant 7 m/s, the most dangerous constant speed at this crosswalk (it collides in about 28 % of
    episodes; at 15 m/s the vehicle is usually past before the pedestrian arrives), over 200 episodes."""
    scenario = CrosswalkScenario()
    collisions = {}
    for name, env in (("raw", CrosswalkEnv(scenario)),
                      ("filtered", SafetyFilterWrapper(CrosswalkEnv(scenario), _sparc(scenario),
                                                       state=CrosswalkEnv.sparc_state))):
        collisions[name] = 0
        for episode in range(200):
            env.reset(seed=episode)
            done = False
            while not done:
                _, _, terminated, truncated, _ = env.step(np.array([7.0]))
                done = terminated or truncated
            collisions[name] += terminated
    assert collisions["raw"] >= 30, collisions
    assert collisions["filtered"] <= collisions["raw"] / 4, collisions


def test_wrapper_refuses_what_it_cannot_use():
    state = CrosswalkEnv.sparc_state
    with pytest.raises(TypeError, match=re.escape("give system=: CartPoleEnv has no attribute 'system'")):
        SafetyFilterWrapper(gym.make("CartPole-v1"), ReferenceController(), state=state)
    with pytest.raises(TypeError,
                       match=re.escape("controller must be a sparc.control.Controller; got OraclePredictor")):
        SafetyFilterWrapper(CrosswalkEnv(), OraclePredictor(None), state=state)
    with pytest.raises(TypeError, match=re.escape("state must be a callable (env, observation) -> (x, y); got int")):
        SafetyFilterWrapper(CrosswalkEnv(), ReferenceController(), state=3)


def test_wrapper_filters_any_environment_given_a_state_map():
    """A foreign env (no sparc attributes): the vehicle's state and the pedestrian read from its
    observation; the filter keeps the vehicle out of the region as on the crosswalk."""
    from sparc.models import RoadVehicle1D

    class Road(gym.Env):  # a vehicle at x driving at the action's speed toward a pedestrian standing at 30 m
        observation_space = gym.spaces.Box(-np.inf, np.inf, (3,))
        action_space = gym.spaces.Box(0.0, 15.0, (1,))

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.x = 0.0
            return np.array([self.x, 30.0, 12.5]), {}

        def step(self, action):
            self.x += 0.1 * float(action[0])
            return np.array([self.x, 30.0, 12.5]), 0.0, False, False, {}

    system = RoadVehicle1D()
    filt = SafetyFilter(system=system, d_safe=2.0, gamma=1.0)
    controller = SPARCController(OraclePredictor(_Still()), np.zeros(2), filt, 0.1)
    env = SafetyFilterWrapper(Road(), controller, system=system, state=lambda env, obs: (obs[:1], obs[None, 1:]))
    env.reset(seed=0)
    for _ in range(300):
        _, _, _, _, info = env.step(np.array([15.0]))
    assert info["safety"]["h"][0] >= -1e-9 and env.unwrapped.x < 28.0 + 1e-6


def test_importing_sparc_does_not_import_gymnasium():
    code = ("import sys, sparc, sparc.studies.paper, sparc.checks, sparc.systems; "
            "assert 'gymnasium' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_the_wrapper_records_its_arguments_so_the_spec_makes_it_again():
    """``gymnasium.make(env.spec)`` of a wrapped registered env makes the wrapped env again (the
    wrapper records its constructor arguments as Gymnasium's own wrappers do), and it runs."""
    gym.register("SparcCrosswalkSpec-v0", entry_point="sparc.models.envs:CrosswalkEnv")
    try:
        env = SafetyFilterWrapper(gym.make("SparcCrosswalkSpec-v0"), ReferenceController(),
                                  state=CrosswalkEnv.sparc_state)
        (spec,) = env.spec.additional_wrappers
        assert spec.name == "SafetyFilterWrapper" and spec.entry_point == "sparc.wrappers:SafetyFilterWrapper"
        assert (set(spec.kwargs) == {"controller", "state", "system"}
                and spec.kwargs["state"] is CrosswalkEnv.sparc_state)
        again = gym.make(env.spec)
        assert isinstance(again, SafetyFilterWrapper) and isinstance(again.controller, ReferenceController)
        again.reset(seed=0)
        assert again.step(again.action_space.sample())[4]["safety"]["u"].shape == (1,)
    finally:
        gym.registry.pop("SparcCrosswalkSpec-v0")
