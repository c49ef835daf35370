import re

import numpy as np
import pytest

from oracle import OraclePredictor
from sparc.control import Action, Controller, ReferenceController, SPARCController
from sparc.errors import ConfigError, ConfigTypeError, IncorrectOrderError, ShapeError
from sparc.models import RoadVehicle1D
from sparc.runtime import Runtime
from sparc.safety import SafetyFilter


class _Recording(Controller):
    """Remembers what it saw: every observation and every observed next position."""

    history = 3

    def __init__(self):
        self.seen, self.observed = [], []

    def act(self, obs):
        self.seen.append(obs._replace(window=obs.window.copy()))  # the runtime reuses its window array
        return Action(u=obs.u_ref)

    def observe(self, obs, action, y_next):
        self.observed.append((obs.t, y_next.copy()))


class _Still:
    def mean_velocity(self, vehicle_position, vehicle_velocity, y):
        return np.zeros_like(y)


def test_runtime_keeps_the_joint_history_and_passes_observations_on():
    """The window holds Z = (p(x), v(x, u_prev), Y) of the last H steps; observe reaches the controller."""
    system, controller = RoadVehicle1D(lane_y=0.0), _Recording()
    runtime = Runtime(system, controller)
    runtime.reset(u_prev=[2.0])
    for t in range(4):
        u, step = runtime.act([float(t)], [[10.0, float(t)]], [5.0 + t])
        np.testing.assert_array_equal(u, [5.0 + t])
        runtime.observe([[10.0, t + 0.5]])
    last = controller.seen[-1]
    assert last.t == 3 and last.window.shape == (1, 3, 6)
    # the last three joint states: vehicle (t, 0), velocity of the previous control, pedestrian (10, t)
    np.testing.assert_allclose(last.window[0, :, 0], [1.0, 2.0, 3.0])
    np.testing.assert_allclose(last.window[0, :, 2], [5.0, 6.0, 7.0])  # u_prev of steps 1..3
    np.testing.assert_allclose(last.window[0, :, 5], [1.0, 2.0, 3.0])
    assert [t for t, _ in controller.observed] == [0, 1, 2, 3]
    assert controller.seen[0].window[0, -1, 2] == 2.0  # the first step's velocity: the u_prev given at reset


def test_batch_one_is_the_batched_path():
    system = RoadVehicle1D(lane_y=0.0)
    filt = SafetyFilter(system=system, d_safe=1.0)
    make = lambda: SPARCController(OraclePredictor(_Still()), np.full(2, 0.5), filt, 0.1)  # noqa: E731
    one, many = Runtime(system, make()), Runtime(system, make())
    one.reset(), many.reset(2)
    x, y, u_ref = np.array([[0.0], [5.0]]), np.array([[[8.0, 0.0]], [[30.0, 3.0]]]), np.array([[15.0], [15.0]])
    u, step = one.act(x[0], y[0], u_ref[0])
    batch = many.act_batch(x, y, u_ref)
    np.testing.assert_array_equal(u, batch.u[0])
    np.testing.assert_array_equal(step.margin, batch.filter.h[0])
    assert step.feasible and step.active and u[0] < 15.0
    np.testing.assert_array_equal(step.lower, batch.region.lower[0])


def test_runtime_errors_name_what_is_wrong():
    runtime = Runtime(RoadVehicle1D(), ReferenceController())
    with pytest.raises(IncorrectOrderError, match=re.escape("Incorrect method order: call reset before act.")):
        runtime.act([0.0], [[1.0, 1.0]], [1.0])
    runtime.reset()
    with pytest.raises(IncorrectOrderError, match=re.escape("Incorrect method order: call act before observe.")):
        runtime.observe([[1.0, 1.0]])
    with pytest.raises(ShapeError, match=re.escape("y must have shape (N, 2) (one robot's agents); got (2,)")):
        runtime.act([0.0], [1.0, 1.0], [1.0])
    with pytest.raises(ShapeError, match=re.escape("u_ref must have shape (any, 1); got (1, 2)")):
        runtime.act([0.0], [[1.0, 1.0]], [1.0, 2.0])
    with pytest.raises(TypeError, match=re.escape("controller must be a sparc.control.Controller; got str")):
        Runtime(RoadVehicle1D(), "sparc")


@pytest.mark.parametrize("batch", [0, -1, 1.5, True])
def test_reset_refuses_a_batch_that_is_not_a_positive_integer(batch):
    runtime = Runtime(RoadVehicle1D(), SPARCController(OraclePredictor(_Still()), np.full(2, 0.5),
                                                       SafetyFilter(system=RoadVehicle1D(), d_safe=1.0), 0.1))
    with pytest.raises(ValueError, match=re.escape(f"batch must be an integer >= 1; got {batch!r}")):
        runtime.reset(batch)


@pytest.mark.parametrize("y_next, error, message", [
    ([[1.0, 1.0], [2.0, 2.0]], ShapeError, "y_next must have shape (N, 2) = (1, 2), the last act's agents; got (2, 2)"),
    (np.zeros((5, 7, 3)), ShapeError, "y_next must have shape (N, 2) = (1, 2), the last act's agents; got (5, 7, 3)"),
    ([[np.nan, 1.0]], ValueError, "y_next must be finite (the agents' observed positions); got non-finite positions "
                                  "for agents [0]"),
])
def test_observe_refuses_positions_that_are_not_the_agents_of_the_last_act(y_next, error, message):
    runtime = Runtime(RoadVehicle1D(), ReferenceController())
    runtime.reset()
    runtime.act([0.0], [[10.0, 1.0]], [5.0])
    with pytest.raises(error, match=re.escape(message)):
        runtime.observe(y_next)
    runtime.observe([[10.0, 1.1]])  # the step is still waiting for its observation


def test_act_refuses_another_number_of_agents_than_the_first_step():
    runtime = Runtime(RoadVehicle1D(), ReferenceController())
    runtime.reset()
    runtime.act([0.0], [[10.0, 1.0]], [5.0])
    runtime.observe([[10.0, 1.1]])
    with pytest.raises(ShapeError, match=re.escape("y must have shape (batch, N, 2) = (1, 1, 2): the 1 agents of this "
                                                   "episode's first step, in the same order; got (1, 2, 2)")):
        runtime.act([0.1], [[10.0, 1.1], [3.0, 3.0]], [5.0])


def test_a_runtime_from_a_fit_and_a_filter_in_one_call():
    """``Runtime.from_fit``: the fit's controller (its dt from the fit) on the filter's own system,
    through the front door; a filter without a system is refused by name."""
    import sparc
    from sparc.models import CrosswalkScenario

    scenario = CrosswalkScenario()
    fitted = sparc.fit(scenario, sparc.FitConfig(train_trajectories=20, val_trajectories=5, cal_trajectories=20,
                                                 train=sparc.TrainConfig(epochs=1)))
    safety_filter = sparc.SafetyFilter(system=scenario.system, d_safe=scenario.d_safe)
    runtime = sparc.Runtime.from_fit(fitted, "joint", 0.1, safety_filter)
    assert runtime.system is safety_filter.system and runtime.controller.dt == fitted.dt == scenario.dt
    assert runtime.controller.score == "joint" and runtime.controller.alpha == 0.1
    runtime.reset()
    u, step = runtime.act(x=[30.0], y=[[42.0, 10.0]], u_ref=[15.0])
    assert step.feasible and u[0] < 15.0
    with pytest.raises(ConfigTypeError, match="safety_filter must be a filter with a system .*; got str"):
        sparc.Runtime.from_fit(fitted, "joint", 0.1, "cbf")
    with pytest.raises(ConfigError, match="refit SPARC for the new control period"):
        sparc.Runtime.from_fit(fitted, "joint", 0.1, safety_filter, dt=0.2)


class _RecordingRows(_Recording):
    rows_independent = True  # what it remembers is for the test, not for its actions


def test_take_keeps_the_rows_windows_and_last_controls():
    """After take(rows) the runtime runs those episodes only, as if it had never held the others."""
    system = RoadVehicle1D(lane_y=0.0)
    both, kept = _RecordingRows(), _RecordingRows()
    all_rows, one_row = Runtime(system, both), Runtime(system, kept)
    all_rows.reset(3, u_prev=[[1.0], [2.0], [3.0]]), one_row.reset(1, u_prev=[[2.0]])
    x, y, u_ref = np.zeros((3, 1)), np.zeros((3, 1, 2)), np.array([[4.0], [5.0], [6.0]])
    all_rows.act_batch(x, y, u_ref), one_row.act_batch(x[1:2], y[1:2], u_ref[1:2])
    with pytest.raises(IncorrectOrderError, match="call observe before take"):
        all_rows.take(np.array([1]))
    all_rows.observe_batch(y + 1.0), one_row.observe_batch(y[1:2] + 1.0)
    all_rows.take(np.array([1]))
    for runtime in (all_rows, one_row):
        runtime.act_batch(x[1:2] + 1.0, y[1:2] + 1.0, u_ref[1:2] + 1.0)
    np.testing.assert_array_equal(both.seen[-1].window, kept.seen[-1].window)


def test_take_refuses_rows_that_are_not_increasing_indices_and_a_stateful_controller():
    runtime = Runtime(RoadVehicle1D(lane_y=0.0), ReferenceController())
    with pytest.raises(IncorrectOrderError, match="take needs a batch that has acted"):
        runtime.take(np.array([0]))
    runtime.reset(2)
    runtime.act_batch(np.zeros((2, 1)), np.zeros((2, 1, 2)), np.ones((2, 1)))
    runtime.observe_batch(np.zeros((2, 1, 2)))
    with pytest.raises(ConfigError, match=re.escape("increasing episode indices in [0, 2); got array([1, 0])")):
        runtime.take(np.array([1, 0]))
    stateful = Runtime(RoadVehicle1D(lane_y=0.0), _Recording())
    stateful.reset(2)
    stateful.act_batch(np.zeros((2, 1)), np.zeros((2, 1, 2)), np.ones((2, 1)))
    stateful.observe_batch(np.zeros((2, 1, 2)))
    with pytest.raises(ConfigError, match="is not rows_independent"):
        stateful.take(np.array([0]))
