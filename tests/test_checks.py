import json
import re

import numpy as np
import pytest
import torch

from sparc.checks import check_agent, check_predictor, check_system
from sparc.errors import ConformanceError, ShapeError
from sparc.mlp import MLPPredictor
from sparc.models.pedestrians import CoupledGaussianPedestrian
from sparc.models.social_force import SocialForcePedestrian
from sparc.models.vehicles import DoubleIntegrator2D, RoadVehicle1D
from sparc.prediction import HorizonPredictor
from sparc.systems import FunctionalSystem

# --- FunctionalSystem examples (torch callables, differentiated by torch.func) ----------------------------------


def _di_f(x):
    return torch.cat([x[:, 2:], torch.zeros_like(x[:, 2:])], dim=1)


def _di_g(x):
    return torch.cat([torch.zeros(len(x), 2, 2, dtype=x.dtype), torch.eye(2, dtype=x.dtype).expand(len(x), 2, 2)], 1)


def double_integrator():
    """DoubleIntegrator2D's dynamics, its jacobian and p_ddot left to automatic differentiation."""
    return FunctionalSystem(f=_di_f, g=_di_g, position=lambda x: x[:, :2], u_min=[-6.0, -2.0], u_max=[3.0, 2.0],
                            state_dim=4)


def _unicycle_g(x):
    c, s, zero = x[:, 2].cos(), x[:, 2].sin(), torch.zeros_like(x[:, 2])
    return torch.stack([c, zero, s, zero, zero, zero + 1], -1).reshape(-1, 3, 2)


def _unicycle_position(x):
    return torch.stack([x[:, 0] + 0.1 * x[:, 2].sin(), x[:, 1]], -1)


def unicycle():
    """A unicycle (speed u0 along heading x2, turn rate u1) guarding the point p = (x0 + 0.1 sin x2, x1)."""
    return FunctionalSystem(f=torch.zeros_like, g=_unicycle_g, position=_unicycle_position, u_min=[0.0, -1.0],
                            u_max=[2.0, 1.0], state_dim=3)


def _damped_f(x):
    return torch.cat([x[:, 2:], -0.5 * x[:, 2:]], dim=1)


def _bent_position(x):
    return torch.stack([x[:, 0] + 0.1 * x[:, 1].sin(), x[:, 1]], -1)


def damped_bent():
    """Damped double integrator q_ddot = -0.5 q_dot + u with the nonlinear position p = (q0 + 0.1 sin q1, q1)."""
    return FunctionalSystem(f=_damped_f, g=_di_g, position=_bent_position, u_min=[-1.0, -1.0], u_max=[1.0, 1.0],
                            state_dim=4, fallback_control=lambda x: torch.clamp(-x[:, 2:], -1.0, 1.0))


def point_robot_numpy():
    """The README's point robot, x_dot = u, with numpy callables and its own jacobian."""
    eye = lambda x: np.broadcast_to(np.eye(2), (len(x), 2, 2))  # noqa: E731
    return FunctionalSystem(f=np.zeros_like, g=eye, position=lambda x: x, position_jacobian=eye,
                            u_min=[-1.0, -1.0], u_max=[1.0, 1.0], state_dim=2)


SYSTEMS = {"road_vehicle": RoadVehicle1D, "double_integrator_2d": DoubleIntegrator2D,
           "functional_double_integrator": double_integrator, "functional_unicycle": unicycle,
           "functional_damped_bent": damped_bent, "functional_point_robot_numpy": point_robot_numpy}


@pytest.mark.parametrize("make", SYSTEMS.values(), ids=SYSTEMS.keys())
def test_check_system_passes_builtin_systems(make):
    check_system(make())


@pytest.mark.parametrize("agent", [CoupledGaussianPedestrian(), SocialForcePedestrian()], ids=type)
@pytest.mark.parametrize("agents", [1, 3])
def test_check_agent_passes_builtin_agents(agent, agents):
    check_agent(agent, agents=agents)


@pytest.mark.parametrize("agents,history", [(1, 5), (2, 3)])
def test_check_predictor_passes_the_mlp(agents, history):
    check_predictor(MLPPredictor(history=history, features=4 + 2 * agents, agents=agents), agents=agents)
    base = MLPPredictor(history=history, features=4 + 2 * agents, agents=3 * agents)  # 3 steps ahead
    check_predictor(HorizonPredictor(base, 3), agents=agents)


# --- FunctionalSystem: the mathematics of the autodiff --------------------------------------------------------

def test_autodiff_matches_the_analytic_double_integrator(rng):
    x, u = rng.normal(size=(20, 4)), rng.uniform(-2, 2, size=(20, 2))
    ours, ref = double_integrator(), DoubleIntegrator2D()
    np.testing.assert_allclose(ours.position_jacobian(x), ref.position_jacobian(x), atol=1e-12)
    for a, b in zip(ours.position_acceleration(x), ref.position_acceleration(x)):
        np.testing.assert_allclose(a, b, atol=1e-12)
    np.testing.assert_allclose(ours.step(x, u, 0.1), ref.step(x, u, 0.1), atol=1e-12)  # RK4 is exact here
    np.testing.assert_allclose(ours.velocity(x, u), ref.velocity(x, u), atol=1e-12)


def test_autodiff_jacobian_of_a_nonlinear_position(rng):
    x = rng.normal(size=(20, 3))
    expected = np.zeros((20, 2, 3))
    expected[:, 0, 0] = expected[:, 1, 1] = 1.0
    expected[:, 0, 2] = 0.1 * np.cos(x[:, 2])
    np.testing.assert_allclose(unicycle().position_jacobian(x), expected, atol=1e-12)


def test_autodiff_position_acceleration_of_a_nonlinear_position(rng):
    """p = (q0 + 0.1 sin q1, q1), q_ddot = -0.5 q_dot + u: p_ddot = A0 + A1 u with
    A0 = (-0.1 sin q1 v1^2 - 0.5 (v0 + 0.1 cos q1 v1), -0.5 v1), A1 = [[1, 0.1 cos q1], [0, 1]]."""
    x = rng.normal(size=(20, 4))
    q1, v0, v1 = x[:, 1], x[:, 2], x[:, 3]
    a0, a1 = damped_bent().position_acceleration(x)
    np.testing.assert_allclose(a0[:, 0], -0.1 * np.sin(q1) * v1 ** 2 - 0.5 * (v0 + 0.1 * np.cos(q1) * v1), atol=1e-12)
    np.testing.assert_allclose(a0[:, 1], -0.5 * v1, atol=1e-12)
    np.testing.assert_allclose(a1, np.stack([np.stack([np.ones(20), 0.1 * np.cos(q1)], -1),
                                             np.stack([np.zeros(20), np.ones(20)], -1)], 1), atol=1e-12)


def test_functional_system_in_the_second_order_filter_matches_the_analytic_one(rng):
    from sparc.regions import BoxRegion
    from sparc.safety import SafetyFilter

    x = np.column_stack([rng.uniform(-5, 0, 30), rng.normal(size=30), rng.uniform(0, 5, 30), rng.normal(size=30)])
    region = BoxRegion(rng.normal(size=(30, 1, 2)) + [3.0, 0.0], [0.3, 0.3])
    u_ref = np.tile([3.0, 0.0], (30, 1))
    results = [SafetyFilter(system=s, d_safe=1.0, gamma=1.0, relative_degree=2)(x, u_ref, region)
               for s in (double_integrator(), DoubleIntegrator2D())]
    np.testing.assert_allclose(results[0].u, results[1].u, atol=1e-9)


BAD_FUNCTIONAL = [
    (dict(g=lambda x: x), ShapeError, "g(x) must have shape (batch, n, m) = (3, 2, 1); got (3, 2)"),
    (dict(f=lambda x: x[:, :1]), ShapeError, "f(x) must have shape (batch, n) = (3, 2); got (3, 1)"),
    (dict(position=lambda x: x[0]), ShapeError, "position(x) must have shape (batch, 2) = (3, 2); got (2,)"),
    (dict(u_min=[1.0], u_max=[1.0]), ValueError, "u_min must be < u_max in every input; got u_min=[1.], u_max=[1.]"),
    (dict(u_max=[1.0, 2.0]), ShapeError, "u_max must have shape (1); got (2,)"),
    (dict(state_dim=0), ValueError, "state_dim must be an integer >= 1; got 0"),
    (dict(g=3.0), TypeError, "g must be callable; got float"),
    (dict(f=lambda x: np.zeros((len(x), 2))), TypeError,
     "f(x) must return a torch.Tensor when position_jacobian is not given (the callables are differentiated "
     "with torch); got ndarray"),
    (dict(position=lambda x: torch.as_tensor(np.sin(x.numpy()))), TypeError,
     "position must be differentiable by torch.func (torch operations, out of place) when position_jacobian "
     "is not given; differentiating it failed:"),
    (dict(position_jacobian=lambda x: np.zeros((len(x), 2, 1))), ShapeError,
     "position_jacobian(x) must have shape (batch, 2, n) = (3, 2, 2); got (3, 2, 1)"),
]


@pytest.mark.parametrize("change,error,message", BAD_FUNCTIONAL)
def test_functional_system_probes_its_callables(change, error, message):
    """A 1-D vehicle x = (s, v) with a wrong callable or bound fails at construction with its shapes."""
    kwargs = dict(f=lambda x: torch.stack([x[:, 1], 0 * x[:, 1]], -1), g=lambda x: torch.zeros(len(x), 2, 1),
                  position=lambda x: torch.stack([x[:, 0], 0 * x[:, 0]], -1), u_min=[-1.0], u_max=[1.0], state_dim=2)
    if "position_jacobian" in change:  # numpy mode: every callable gets numpy arrays
        kwargs.update(f=lambda x: np.stack([x[:, 1], 0 * x[:, 1]], -1), g=lambda x: np.zeros((len(x), 2, 1)),
                      position=lambda x: np.stack([x[:, 0], 0 * x[:, 0]], -1))
    with pytest.raises(error, match=re.escape(message)):
        FunctionalSystem(**{**kwargs, **change})


def test_position_acceleration_needs_relative_degree_two_and_autodiff(rng):
    with pytest.raises(ValueError, match=re.escape("position_acceleration needs a position of relative degree two "
                                                   "(dp/dx @ g(x) = 0); got max |dp/dx @ g(x)| = ")):
        unicycle().position_acceleration(rng.normal(size=(4, 3)))
    with pytest.raises(NotImplementedError, match=re.escape("construct it without position_jacobian")):
        point_robot_numpy().position_acceleration(rng.normal(size=(4, 2)))


# --- broken plug-ins: each checker names what failed -----------------------------------------------------------

def _names(cases):
    return [type(case[0]).__name__ for case in cases]


class WrongG(RoadVehicle1D):
    def g(self, x):
        return np.ones((len(x), 1))


class NaNDrift(RoadVehicle1D):
    def f(self, x):
        return np.full_like(x, np.nan)


class WrongJacobian(RoadVehicle1D):
    def position_jacobian(self, x):
        return 2.0 * super().position_jacobian(x)


class WrongVelocity(RoadVehicle1D):
    def velocity(self, x, u):
        return 2.0 * super().velocity(x, u)


class FastStep(RoadVehicle1D):
    def step(self, x, u, dt):
        return x + 2.0 * dt * u


class ReverseFallback(RoadVehicle1D):
    def fallback_control(self, x):
        return np.full((len(x), 1), -1.0)


class InPlacePosition(RoadVehicle1D):
    def position(self, x):
        x += 0.0 * x + 1.0
        return super().position(x)


class WrongAcceleration(DoubleIntegrator2D):
    def position_acceleration(self, x):
        a0, a1 = super().position_acceleration(x)
        return a0, 2.0 * a1


class EqualBounds(RoadVehicle1D):
    @property
    def u_max(self):
        return self.u_min


BROKEN_SYSTEMS = [
    (WrongG(), ShapeError, "WrongG.g(x) must have shape (batch, n, m) = (8, 1, 1); got (8, 1)"),
    (NaNDrift(), ConformanceError, "NaNDrift.f(x) must be finite; got 8 NaN or infinite entries"),
    (WrongJacobian(), ConformanceError, "WrongJacobian.position_jacobian(x) disagrees with central differences of "
                                        "position(x) at batch row 0: expected [[1.0], [0.0]], received [[2.0], [0.0]]"),
    (WrongVelocity(), ConformanceError, "WrongVelocity.velocity(x, u) disagrees with d/dt position(step(x, u, dt)) "
                                        "(forward differences) at batch row 0"),
    (FastStep(), ConformanceError, "FastStep.f(x) + g(x) @ u disagrees with d/dt step(x, u, dt) (forward "
                                   "differences) at batch row 0"),
    (ReverseFallback(), ConformanceError, "ReverseFallback.fallback_control(x) must lie in [u_min, u_max] = "
                                          "[[0.0], [15.0]]; got [-1.0] at batch row 0"),
    (InPlacePosition(), ConformanceError, "InPlacePosition.position(x) must not modify its input arrays in place"),
    (WrongAcceleration(), ConformanceError, "WrongAcceleration.position_acceleration(x): A0 + A1 @ u disagrees with "
                                            "d/dt velocity(step(x, u, dt), u) (forward differences) at batch row 0"),
    (EqualBounds(), ConformanceError, "EqualBounds: u_min must be < u_max in every input, both finite; got "
                                      "u_min=[0.0], u_max=[0.0]"),
    (object(), TypeError, "object must have the attribute 'state_dim' (subclass sparc.systems.ControlAffineSystem"),
]


@pytest.mark.parametrize("system,error,message", BROKEN_SYSTEMS, ids=_names(BROKEN_SYSTEMS))
def test_check_system_names_what_failed(system, error, message):
    with pytest.raises(error, match=re.escape(message)):
        check_system(system)


class FlatVelocity(CoupledGaussianPedestrian):
    def sample_velocity(self, vehicle_position, vehicle_velocity, y, rng):
        return super().sample_velocity(vehicle_position, vehicle_velocity, y, rng)[:, 0]


class GlobalNoise(CoupledGaussianPedestrian):
    def sample_velocity(self, vehicle_position, vehicle_velocity, y, rng):
        return self.mean_velocity(vehicle_position, vehicle_velocity, y) + np.random.standard_normal(y.shape)


class MaskedNoise(CoupledGaussianPedestrian):
    """Noise only for the agents ahead of the vehicle: how much it draws depends on the values."""

    def sample_velocity(self, vehicle_position, vehicle_velocity, y, rng):
        velocity = self.mean_velocity(vehicle_position, vehicle_velocity, y)
        ahead = y[..., 0] > vehicle_position[:, None, 0]
        velocity[ahead] += rng.standard_normal((int(ahead.sum()), 2))
        return velocity


class NaNAgent(CoupledGaussianPedestrian):
    def sample_velocity(self, vehicle_position, vehicle_velocity, y, rng):
        return np.full(y.shape, np.nan)


class OpaqueConfig(CoupledGaussianPedestrian):
    def to_dict(self):
        return {"model": "OpaqueConfig", "config": self.config}


BROKEN_AGENTS = [
    (FlatVelocity(), ShapeError, "FlatVelocity.step(p, v, y, state, rng) velocity must have shape (batch, N, 2) = "
                                 "(8, 2, 2); got (8, 2)"),
    (GlobalNoise(), ConformanceError, "GlobalNoise.step is not reproducible: two generators with the same seed gave "
                                      "velocities differing by up to"),
    (MaskedNoise(), ConformanceError, "MaskedNoise.step must draw the same amount of randomness for the same "
                                      "shapes (common random numbers); with other inputs of shape (8, 2, 2) the "
                                      "generator advanced differently at step 0"),
    (NaNAgent(), ConformanceError, "NaNAgent.step(p, v, y, state, rng) velocity must be finite; got 32 NaN"),
    (OpaqueConfig(), TypeError, "OpaqueConfig.to_dict() must return a JSON-serialisable dict"),
    (object(), TypeError, "object must have the attribute 'initial_state' (subclass sparc.agents.AgentModel"),
]


@pytest.mark.parametrize("agent,error,message", BROKEN_AGENTS, ids=_names(BROKEN_AGENTS))
def test_check_agent_names_what_failed(agent, error, message):
    with pytest.raises(error, match=re.escape(message)):
        check_agent(agent)


def test_check_agent_takes_the_users_inputs(rng):
    p, v = np.array([[40.0, 12.5]]), np.array([[10.0, 0.0]])
    check_agent(CoupledGaussianPedestrian(), vehicle_position=p, vehicle_velocity=v, y=np.array([[[42.0, 3.0]]]))
    with pytest.raises(TypeError, match=re.escape("give all of vehicle_position, vehicle_velocity and y, or none")):
        check_agent(CoupledGaussianPedestrian(), vehicle_position=p)
    assert json.dumps(CoupledGaussianPedestrian().to_dict())


class _Constant:
    history = 2

    def __init__(self, agents=1):
        self.agents = agents

    def predict(self, windows):
        return np.zeros((len(windows), self.agents, 2))


class WrongAgents(_Constant):
    def predict(self, windows):
        return np.zeros((len(windows), 2))


class NaNPredictor(_Constant):
    def predict(self, windows):
        return np.full((len(windows), 1, 2), np.nan)


class Dropout(_Constant):
    def predict(self, windows):
        return np.random.default_rng().normal(size=(len(windows), 1, 2))


class BatchMean(_Constant):
    """Standardises with the batch's own mean: a row's prediction depends on the other rows."""

    def predict(self, windows):
        last = windows[:, -1, 4:6].astype(float)
        return (last - last.mean(axis=0))[:, None, :]


class NoHistory(_Constant):
    history = 0


class ShiftedHorizon(_Constant):
    """predict is not the first step of predict_horizon."""

    horizon = 3

    def predict_horizon(self, windows):
        return np.ones((len(windows), 1, 3, 2))


BROKEN_PREDICTORS = [
    (WrongAgents(), ShapeError, "WrongAgents.predict(windows) must have shape (batch, N, 2) = (8, 1, 2); got (8, 2)"),
    (NaNPredictor(), ConformanceError, "NaNPredictor.predict(windows) must be finite; got 16 NaN or infinite entries"),
    (Dropout(), ConformanceError, "Dropout.predict(windows) called again disagrees with its first call on the same "
                                  "windows at batch row 0"),
    (BatchMean(), ConformanceError, "BatchMean.predict(windows) on rows 1:3 alone disagrees with those rows predicted "
                                    "within the batch at batch row 0"),
    (NoHistory(), TypeError, "NoHistory.history must be an integer >= 1; got 0"),
    (ShiftedHorizon(), ConformanceError, "ShiftedHorizon.predict(windows) disagrees with the first step of "
                                         "predict_horizon(windows) at batch row 0: expected [[1.0, 1.0]], "
                                         "received [[0.0, 0.0]]"),
    (object(), TypeError, "object must have the attribute 'history' (see sparc.prediction.Predictor)"),
]


@pytest.mark.parametrize("predictor,error,message", BROKEN_PREDICTORS, ids=_names(BROKEN_PREDICTORS))
def test_check_predictor_names_what_failed(predictor, error, message):
    with pytest.raises(error, match=re.escape(message)):
        check_predictor(predictor)


def test_check_predictor_takes_the_users_windows_and_agents():
    check_predictor(_Constant(agents=3), agents=3)
    check_predictor(_Constant(), windows=np.zeros((4, 2, 6)))
    with pytest.raises(ShapeError, match=re.escape("windows must have shape (any, 2, 6); got (4, 3, 6)")):
        check_predictor(_Constant(), windows=np.zeros((4, 3, 6)))


def test_check_predictor_checks_per_agent_predictors():
    """A per-agent predictor passes with any ages; one that forecasts empty slots, or reads another
    slot's history, is refused naming what failed."""
    from sparc.coupled import CoupledPredictor
    from sparc.prediction import ConstantVelocity, PerAgentPredictor

    check_predictor(PerAgentPredictor(ConstantVelocity(3, 0.1)), agents=4)
    check_predictor(PerAgentPredictor(CoupledPredictor(history=4, horizon=2, dt=0.1)), agents=3)

    class FillsEmpty(PerAgentPredictor):
        def predict_agents(self, windows, age):
            return np.nan_to_num(super().predict_agents(windows, age))

    with pytest.raises(ConformanceError, match=r"must be NaN exactly for empty slots \(age 0\); at batch row"):
        check_predictor(FillsEmpty(ConstantVelocity(3, 0.1)), agents=4)

    class ReadsItsNeighbour(PerAgentPredictor):
        def predict_agents(self, windows, age):
            out = super().predict_agents(windows, age)
            return out + np.roll(np.nan_to_num(out), 1, axis=1)

    with pytest.raises(ConformanceError, match="with the agents permuted disagrees with the same agents in their"):
        check_predictor(ReadsItsNeighbour(ConstantVelocity(3, 0.1)), agents=4)
