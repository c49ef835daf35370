"""Faults in the loop: the filter never outputs a non-finite or out-of-bounds control."""

import numpy as np
import pytest

from oracle import OraclePredictor
from sparc.control import SPARCController
from sparc.models.scenarios import CrosswalkScenario
from sparc.safety import SafetyFilter
from sparc.simulation import simulate


class _Faulty(OraclePredictor):
    """Returns ``value`` for every third episode at odd steps (detected by a step counter)."""

    def __init__(self, agent, value):
        super().__init__(agent)
        self.value, self.calls = value, 0

    def predict(self, windows):
        out = super().predict(windows)
        if self.calls % 2:
            out[::3] = self.value
        self.calls += 1
        return out


class _Corrupting(SPARCController):
    """Corrupts the observation (a dropped sensor reading or a bad reference) before acting."""

    def __init__(self, *args, field, **kwargs):
        super().__init__(*args, **kwargs)
        self.field = field

    def act(self, obs):
        if obs.t % 2:
            changes = ({"u_ref": obs.u_ref.copy()} if self.field == "u_ref"
                       else {"y": obs.y.copy(), "window": obs.window.copy()})
            if self.field == "u_ref":
                changes["u_ref"][::3] = np.inf
            else:  # the pedestrian's observation is missing for this step
                changes["y"][::3] = np.nan
                changes["window"][::3, -1, 4:] = np.nan
            obs = obs._replace(**changes)
        return super().act(obs)


EPISODES = 300


def _run(ctl, scenario):
    result = simulate(scenario, ctl, episodes=EPISODES, seed=2, record=EPISODES, shard_size=EPISODES)
    u = result.trajectories.control
    system = scenario.system
    assert np.all(np.isfinite(u))
    assert np.all(u >= system.u_min) and np.all(u <= system.u_max)
    return result


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_predictions_fall_back_to_braking(value):
    scenario = CrosswalkScenario()
    filt = SafetyFilter(system=scenario.system, d_safe=scenario.d_safe)
    ctl = SPARCController(_Faulty(scenario.agent, value), np.array([1.5, 6.0]), filt, scenario.dt)
    result = _run(ctl, scenario)
    faulty = np.arange(EPISODES) % 3 == 0
    expected = scenario.steps // 2  # odd steps of every third episode
    assert np.all(result.summary.fault_steps[faulty] == expected)
    assert np.all(result.summary.fault_steps[~faulty] == 0)
    odd = np.arange(1, scenario.steps, 2)
    np.testing.assert_array_equal(result.trajectories.control[faulty][:, odd], 0.0)  # braked


@pytest.mark.parametrize("field", ["y", "u_ref"])
def test_missing_observation_and_bad_reference_are_flagged(field):
    scenario = CrosswalkScenario()
    filt = SafetyFilter(system=scenario.system, d_safe=scenario.d_safe)
    ctl = _Corrupting(OraclePredictor(scenario.agent), np.array([1.5, 6.0]), filt, scenario.dt, field=field)
    result = _run(ctl, scenario)
    faulty = np.arange(EPISODES) % 3 == 0
    assert np.all(result.summary.fault_steps[faulty] == scenario.steps // 2)
    assert np.all(result.summary.fault_steps[~faulty] == 0)
    assert np.all(result.summary.infeasible_steps >= result.summary.fault_steps)
