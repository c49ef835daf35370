"""A user's own pedestrian model, controller and scenarios, shared by the store-key tests."""

import logging
from dataclasses import dataclass, field

import numpy as np

from sparc.agents import AgentModel
from sparc.control import Action, Controller
from sparc.models.pedestrians import CoupledGaussianPedestrian
from sparc.models.scenarios import CrosswalkScenario
from sparc.models.vehicles import RoadVehicle1D


class Walker(AgentModel):
    """Crosses toward ``+y`` at ``speed`` with noise ``sigma`` (m/s): class-level parameters, as in
    examples/own_system.py; ``Walker(speed=2.0)`` sets one on the instance."""

    speed, sigma = 1.4, 0.3

    def __init__(self, **params):
        vars(self).update(params)

    def sample_velocity(self, vehicle_position, vehicle_velocity, y, rng):
        return np.array([0.0, self.speed]) + self.sigma * rng.standard_normal(y.shape)


class WalkerCrosswalk(CrosswalkScenario):
    """The crosswalk with a :class:`Walker` whose parameters the scenario does not hold."""

    @property
    def agent(self):
        return Walker()


@dataclass(frozen=True, kw_only=True)
class OwnPartsCrosswalk(CrosswalkScenario):
    """The crosswalk with the agent model and the vehicle as scenario parameters."""

    walker: AgentModel = field(default_factory=Walker)
    vehicle: RoadVehicle1D = field(default_factory=RoadVehicle1D)

    @property
    def agent(self):
        return self.walker

    @property
    def system(self):
        return self.vehicle


class Cautious(Controller):
    """The reference control scaled by ``gain``, a class-level parameter."""

    name = "cautious"
    gain = 0.5

    def act(self, obs):
        return Action(u=self.gain * obs.u_ref)


class DriftingPedestrian(CoupledGaussianPedestrian):
    """The library's pedestrian with a parameter of the user's own, ``drift`` (m/s along the road)."""

    def __init__(self, drift: float = 0.0, **kwargs):
        super().__init__(**kwargs)
        self.drift = drift

    def sample_velocity(self, vehicle_position, vehicle_velocity, y, rng):
        return super().sample_velocity(vehicle_position, vehicle_velocity, y, rng) + np.array([self.drift, 0.0])


class StillPredictor:
    """Predicts every agent at ``speed`` (a class-level parameter) along ``+y``: a user's predictor
    held inside the library's controller."""

    history, agents, speed = 1, 1, 0.0

    def predict(self, windows):
        return np.tile([0.0, self.speed], (len(windows), self.agents, 1))


class Logged(Cautious):
    """:class:`Cautious` with a set of class-level ``lanes`` and a logger of its own."""

    lanes = {1, 2}  # described sorted: the same in every process whatever the hash seed

    def __init__(self):
        self.log = logging.getLogger("sparc.test")  # Logger.manager holds every logger of the process
