"""The paper's crosswalk (1-D and 2-D vehicles), a crowd that comes and goes at it, and the SPARC authors'
benchmark scenario."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sparc._validation import check_choice, check_positive, check_positive_int
from sparc.agents import AgentModel
from sparc.errors import ConfigError
from sparc.models.pedestrians import CoupledGaussianPedestrian, PedestrianConfig
from sparc.models.vehicles import DoubleIntegrator2D, RoadVehicle1D
from sparc.scenarios import InitialState, Scenario

__all__ = ['CrosswalkScenario', 'CrosswalkScenario2D', 'CrowdScenario', 'AuthorsScenario']


def _check_agent_model(model, scenario: str) -> None:
    if model is not None and not isinstance(model, AgentModel):
        raise ConfigError(f"{scenario}.agent_model must be a sparc.agents.AgentModel or None; got "
                          f"{type(model).__name__}")


@dataclass(frozen=True, kw_only=True)
class CrosswalkScenario(Scenario):
    """The paper's crosswalk (Section V; DESIGN section 2).

    A straight road ``[0, road_length] x [0, road_width]`` (m). The vehicle drives along the
    lane ``y = road_width / 2`` from the midpoint of the starting line ``(0, road_width / 2)``,
    with a reference speed drawn uniformly from ``[speed_min, speed_max]`` and held. A crosswalk
    of width ``crosswalk_width`` is centred at ``x = crosswalk_centre``. Each pedestrian starts
    at ``x`` uniform across the crosswalk and ``y`` uniform in ``start_y`` (on the near side of
    the lane) and crosses toward larger ``y``. A collision is a vehicle-pedestrian distance
    below ``d_safe`` at any instant of a step.

    ``start_y = (0, 8)`` makes reference-only control collide in about 11 % of episodes, as in
    the paper (measured by ``sparc reproduce``). The pedestrians follow the paper's model
    (:class:`CoupledGaussianPedestrian` with ``pedestrian``), or ``agent_model``, your own
    :class:`sparc.agents.AgentModel`, where given.
    """

    road_length: float = 84.0
    road_width: float = 25.0
    crosswalk_centre: float = 42.0
    crosswalk_width: float = 4.0
    start_y: tuple[float, float] = (0.0, 8.0)
    dt: float = 0.1
    steps: int = 100
    d_safe: float = 1.0
    speed_min: float = 0.0
    speed_max: float = 15.0
    pedestrians: int = 1
    pedestrian: PedestrianConfig = field(default_factory=PedestrianConfig)
    agent_model: AgentModel | None = None

    def __post_init__(self):
        _check_agent_model(self.agent_model, type(self).__name__)
        for name in ("road_length", "road_width", "crosswalk_width", "dt", "d_safe"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value > 0):
                raise ConfigError(f"CrosswalkScenario.{name} must be a number > 0; got {value!r}")
        check_positive_int(self.steps, "CrosswalkScenario.steps")
        check_positive_int(self.pedestrians, "CrosswalkScenario.pedestrians")
        lo, hi = self.start_y
        if not 0 <= lo <= hi <= self.road_width:
            raise ConfigError(f"CrosswalkScenario.start_y must satisfy 0 <= lo <= hi <= road_width="
                              f"{self.road_width}; got {self.start_y!r}")
        if not 0 <= self.speed_min < self.speed_max:
            raise ConfigError(f"CrosswalkScenario needs 0 <= speed_min < speed_max; got "
                              f"{self.speed_min!r}, {self.speed_max!r}")

    @property
    def lane_y(self) -> float:
        """Lateral position of the vehicle's lane, the road's centre line."""
        return 0.5 * self.road_width

    @property
    def system(self) -> RoadVehicle1D:
        return RoadVehicle1D(lane_y=self.lane_y, speed_min=self.speed_min, speed_max=self.speed_max)

    @property
    def agent(self) -> AgentModel:
        if self.agent_model is not None:
            return self.agent_model
        return CoupledGaussianPedestrian(self.pedestrian, crosswalk_centre=self.crosswalk_centre,
                                         crosswalk_width=self.crosswalk_width,
                                         vehicle_speed_max=self.speed_max)

    @property
    def num_agents(self) -> int:
        return self.pedestrians

    def sample_initial(self, batch, rng):
        n = self.pedestrians
        u_ref = rng.uniform(self.speed_min, self.speed_max, size=(batch, 1))
        half = 0.5 * self.crosswalk_width
        y = np.stack([rng.uniform(self.crosswalk_centre - half, self.crosswalk_centre + half, (batch, n)),
                      rng.uniform(*self.start_y, (batch, n))], axis=-1)
        return InitialState(x=np.zeros((batch, 1)), y=y, reference=u_ref)


@dataclass(frozen=True, kw_only=True)
class CrosswalkScenario2D(CrosswalkScenario):
    """The crosswalk with a vehicle that cannot stop instantly (:class:`DoubleIntegrator2D`).

    The vehicle starts in its lane at its reference speed ``v_ref`` (uniform in
    ``[speed_min, speed_max]``); the reference controller tracks the speed and the lane,
    ``a_x = k_speed (v_ref - v_x)``, ``a_y = -k_lane (p_y - lane_y) - k_damp v_y``, clipped to
    the input bounds. Pedestrians, geometry and the collision test are those of the crosswalk.
    """

    accel: float = 3.0
    brake: float = 6.0
    lateral: float = 2.0
    k_speed: float = 1.0
    k_lane: float = 1.0
    k_damp: float = 2.0

    @property
    def system(self) -> DoubleIntegrator2D:
        return DoubleIntegrator2D(accel=self.accel, brake=self.brake, lateral=self.lateral)

    def sample_initial(self, batch, rng):
        start = super().sample_initial(batch, rng)
        speed = start.reference[:, 0]
        x = np.stack([np.zeros(batch), np.full(batch, self.lane_y), speed, np.zeros(batch)], axis=1)
        return InitialState(x=x, y=start.y, reference=start.reference)

    def reference_control(self, t, x, reference):
        u = np.stack([self.k_speed * (reference[:, 0] - x[:, 2]),
                      -self.k_lane * (x[:, 1] - self.lane_y) - self.k_damp * x[:, 3]], axis=1)
        system = self.system
        return np.clip(u, system.u_min, system.u_max)


@dataclass(frozen=True, kw_only=True)
class CrowdScenario(CrosswalkScenario):
    """The crosswalk with pedestrians who arrive and leave: agents that come and go.

    ``pedestrians`` is the number of slots (the most present at once). Each slot that is empty
    receives a pedestrian as a Poisson process of rate ``arrival_rate / pedestrians`` (1/s): with
    probability ``1 - exp(-rate dt)`` per step, at ``x`` uniform across the crosswalk and ``y``
    uniform in ``arrival_y`` (the near kerb); a pedestrian leaves once past ``exit_y`` (the far
    side of the lane). At the start each slot holds a pedestrian with probability ``occupied``, ``x``
    uniform across the crosswalk and ``y`` uniform between the kerb and ``exit_y`` (a crossing under
    way; ``start_y`` is not used). The pedestrians are the crosswalk's
    (:class:`CoupledGaussianPedestrian`, memoryless) with calmer noise than the paper's one
    pedestrian, ``sigma = (0.3, 0.6)`` m/s (the paper's 2 m/s across the road would fill the lane
    with boxes at eight people); an empty slot is NaN and the controller is given who is present
    (:attr:`sparc.scenarios.Scenario.open_world`). With the defaults, reference-only control
    collides in about a quarter of the episodes.
    """

    open_world = True
    pedestrians: int = 8
    arrival_rate: float = 0.5
    arrival_y: tuple[float, float] = (0.0, 2.0)
    exit_y: float = 17.0
    occupied: float = 0.3
    pedestrian: PedestrianConfig = field(default_factory=lambda: PedestrianConfig(sigma=(0.3, 0.6)))

    def __post_init__(self):
        super().__post_init__()
        check_positive(self.arrival_rate, "CrowdScenario.arrival_rate", allow_zero=True)
        lo, hi = self.arrival_y
        if not 0 <= lo <= hi < self.exit_y <= self.road_width:
            raise ConfigError(f"CrowdScenario needs 0 <= arrival_y[0] <= arrival_y[1] < exit_y <= road_width = "
                              f"{self.road_width}; got arrival_y {self.arrival_y!r} and exit_y {self.exit_y!r}")
        if not 0 <= self.occupied <= 1:
            raise ConfigError(f"CrowdScenario.occupied must be a probability in [0, 1]; got {self.occupied!r}")

    def sample_initial(self, batch, rng):
        start = super().sample_initial(batch, rng)
        walked = rng.uniform(self.arrival_y[0], self.exit_y, start.y.shape[:2])  # a crossing under way
        empty = rng.random(start.y.shape[:2]) >= self.occupied
        y = np.stack([start.y[..., 0], walked], axis=-1)
        return start._replace(y=np.where(empty[..., None], np.nan, y))

    def turnover(self, t, y_prev, y, state, rng):
        batch, slots = y.shape[:2]
        draw, half = rng.random((batch, slots)), 0.5 * self.crosswalk_width
        place = np.stack([rng.uniform(self.crosswalk_centre - half, self.crosswalk_centre + half, (batch, slots)),
                          rng.uniform(*self.arrival_y, (batch, slots))], axis=-1)
        with np.errstate(invalid="ignore"):
            gone = y[..., 1] >= self.exit_y
        arrive = np.isnan(y_prev).any(axis=2) & (draw < -np.expm1(-self.arrival_rate / slots * self.dt))
        y = np.where(gone[..., None], np.nan, y)
        return np.where(arrive[..., None], place, y), state


@dataclass(frozen=True, kw_only=True)
class AuthorsScenario(Scenario):
    """The SPARC authors' released evaluation, with social-force pedestrians.

    Road ``x`` in ``[0, road_length]``; the vehicle (:class:`RoadVehicle1D`) starts at ``x = 0``
    in the lane ``y = lane_y`` with reference speed ``reference_speed`` (15 m/s; ``None`` draws it
    uniformly from ``[0, speed_max]`` per episode, as for data collection). ``reference_profile``
    ``"constant"`` holds that speed; ``"stop_and_go"`` (data that cover the states a filter drives
    the loop into) brakes to 0 at a step drawn uniformly in ``[0, steps / 2)``, waits a time drawn
    uniformly in ``[0, max_wait]`` s and restarts at the same speed. Each pedestrian starts
    at rest at ``x = start_x`` with ``y`` uniform in ``[0, goal_y]`` and heads for ``y = goal_y``;
    ``pedestrian_model`` ``"paper"`` is the social-force model of the paper
    (:class:`sparc.models.social_force.SocialForcePedestrian`), ``"released"`` the one of the authors'
    released code (:class:`sparc.models.social_force.ReleasedSocialForcePedestrian`), and
    ``social_force`` overrides fields of that model's config; ``agent_model``, if given, is your own
    pedestrian model instead (an :class:`sparc.agents.AgentModel`). The episode ends when the vehicle passes
    ``road_length`` or every pedestrian has reached ``goal_y``, at the latest after ``steps``.
    A collision is a pedestrian centre inside the vehicle rectangle (``vehicle_rear`` 1.2 m behind
    the vehicle's point, ``vehicle_front`` 1.0 m ahead, ``vehicle_width`` 1.2 m; the social-force
    pedestrians see the same body) grown by ``collision_margin`` (1 m), at a sampling instant. ``d_safe`` (2.5 m) is
    the barrier's margin, as in their CBF.
    """

    road_length: float = 50.0
    lane_y: float = 12.0
    start_x: float = 30.0
    goal_y: float = 20.0
    dt: float = 0.1
    steps: int = 200
    d_safe: float = 2.5
    collision_margin: float = 1.0
    speed_max: float = 15.0
    reference_speed: float | None = 15.0
    reference_profile: str = "constant"
    max_wait: float = 3.0
    pedestrians: int = 1
    pedestrian_model: str = "paper"
    social_force: dict = field(default_factory=dict)
    agent_model: AgentModel | None = None
    vehicle_rear: float = 1.2
    vehicle_front: float = 1.0
    vehicle_width: float = 1.2

    def __post_init__(self):
        _check_agent_model(self.agent_model, type(self).__name__)
        check_choice(self.pedestrian_model, "AuthorsScenario.pedestrian_model", ("paper", "released"))
        check_choice(self.reference_profile, "AuthorsScenario.reference_profile", ("constant", "stop_and_go"))
        check_positive(self.max_wait, "AuthorsScenario.max_wait", allow_zero=True)
        body = sorted({"vehicle_rear", "vehicle_front", "vehicle_width"} & set(self.social_force))
        if body:
            raise ConfigError(f"the vehicle's body belongs to the scenario: set AuthorsScenario.{body[0]}, not "
                              f"social_force[{body[0]!r}] (the collision test and the pedestrians use the same body)")
        check_positive_int(self.steps, "AuthorsScenario.steps")
        check_positive_int(self.pedestrians, "AuthorsScenario.pedestrians")
        if self.reference_speed is not None and not 0 <= self.reference_speed <= self.speed_max:
            raise ConfigError(f"AuthorsScenario.reference_speed must be in [0, {self.speed_max}] or None; "
                              f"got {self.reference_speed!r}")
        self.agent  # validates the social-force overrides

    @property
    def system(self) -> RoadVehicle1D:
        return RoadVehicle1D(lane_y=self.lane_y, speed_min=0.0, speed_max=self.speed_max)

    @property
    def agent(self):
        from sparc.models.social_force import (
            ReleasedSocialForceConfig,
            ReleasedSocialForcePedestrian,
            SocialForceConfig,
            SocialForcePedestrian,
        )

        if self.agent_model is not None:
            return self.agent_model
        scene = {"dt": self.dt, "goal_y": self.goal_y, "vehicle_rear": self.vehicle_rear,
                 "vehicle_front": self.vehicle_front, "vehicle_width": self.vehicle_width}
        if self.pedestrian_model == "paper":
            return SocialForcePedestrian(SocialForceConfig(**{**scene, **self.social_force}))
        # the released pedestrian also heads for x = its start
        return ReleasedSocialForcePedestrian(ReleasedSocialForceConfig(**{**scene, "goal_x": self.start_x,
                                                                          **self.social_force}))

    @property
    def num_agents(self) -> int:
        return self.pedestrians

    def sample_initial(self, batch, rng):
        if self.reference_speed is None:
            speed = rng.uniform(0.0, self.speed_max, (batch, 1))
        else:
            speed = np.full((batch, 1), float(self.reference_speed))
        y = np.stack([np.full((batch, self.pedestrians), self.start_x),
                      rng.uniform(0.0, self.goal_y, (batch, self.pedestrians))], axis=-1)
        if self.reference_profile == "stop_and_go":  # drawn after the starts: constant-profile draws unchanged
            stop = rng.integers(0, max(self.steps // 2, 1), (batch, 1))
            go = stop + np.round(rng.uniform(0.0, self.max_wait, (batch, 1)) / self.dt)
            speed = np.concatenate([speed, stop, go], axis=1)
        return InitialState(x=np.zeros((batch, 1)), y=y, reference=speed)

    def reference_control(self, t, x, reference):
        """The drawn speed ``(batch, 1)``; with ``"stop_and_go"`` 0 from its stop step until its restart step."""
        if self.reference_profile == "constant":
            return reference
        waiting = (t >= reference[:, 1]) & (t < reference[:, 2])
        return np.where(waiting, 0.0, reference[:, 0])[:, None]

    def collided(self, p0, p1, y0, y1):
        rel = y1 - p1[:, None, :]
        m = self.collision_margin
        return ((rel[..., 0] >= -self.vehicle_rear - m) & (rel[..., 0] <= self.vehicle_front + m)
                & (np.abs(rel[..., 1]) <= 0.5 * self.vehicle_width + m))

    def finished(self, x, y):
        return (x[:, 0] > self.road_length) | np.all(y[..., 1] >= self.goal_y, axis=1)
