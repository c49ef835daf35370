"""The paper's pedestrian: Gaussian velocity noise around a mean that reacts to the vehicle."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from sparc._compiled import kernel
from sparc.agents import AgentModel
from sparc.errors import ConfigError, ShapeError

__all__ = ['PedestrianConfig', 'CoupledGaussianPedestrian', 'BrakeReactivePedestrian']


@dataclass(frozen=True, kw_only=True)
class PedestrianConfig:
    """Behaviour of the coupled Gaussian pedestrian (speeds in m/s, lengths in m).

    The crosswalk geometry and the vehicle's top speed belong to the scenario, which passes
    them to :class:`CoupledGaussianPedestrian`.
    """

    walk_speed: float = 1.4          # v_w: free crossing speed
    slow_down: float = 0.6           # c_s: fraction of v_w given up at full threat
    evade_speed: float = 1.0         # c_e: sideways evasion speed at full threat
    reaction_length: float = 15.0    # L: distance over which the threat decays
    cutoff_length: float = 0.5       # w: softness of "the vehicle has passed"
    centre_speed: float = 0.8        # c_c: pull back to the crosswalk's centre line
    keep_away_speed: float = 1.0     # c_p: step aside from a vehicle close by, moving or not
    personal_space: float = 1.0      # l_p: distance over which keeping away decays
    sigma: tuple[float, float] = (0.5, 2.0)  # noise std (parallel, perpendicular), m/s
    crossing_direction: float = 1.0  # +1: walks toward larger y

    def __post_init__(self):
        for name in ("walk_speed", "reaction_length", "cutoff_length", "personal_space"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"PedestrianConfig.{name} must be > 0; got {getattr(self, name)!r}")
        if len(self.sigma) != 2 or not all(s >= 0 for s in self.sigma):
            raise ConfigError(f"PedestrianConfig.sigma must be two numbers >= 0; got {self.sigma!r}")
        if self.crossing_direction not in (1.0, -1.0):
            raise ConfigError(f"PedestrianConfig.crossing_direction must be +1 or -1; got {self.crossing_direction!r}")


class CoupledGaussianPedestrian(AgentModel):
    r"""The paper's pedestrian, ``dY / dt ~ N(phi(X, Y), Sigma)``, ``Sigma = diag(sigma_par^2, sigma_perp^2)``.

    The paper does not give ``phi``; this is ours. With vehicle position ``(s, y_v)`` and speed
    ``v >= 0`` along the road, pedestrian ``Y = (Y_par, Y_perp)``, and the gap
    ``g = Y_par - s`` (how far the pedestrian is ahead of the vehicle), the *threat* is

        ``tau = (v / v_max) * exp(-max(g, 0) / L) * sigmoid(g / w)``  in ``[0, 1]``:

    high for a fast, near, still-approaching vehicle, zero once it has passed. Then

        ``phi_perp = d * v_w * (1 - c_s * tau)``      (cautious, slower crossing)
        ``phi_par  = (c_e * tau + c_p * exp(-r / l_p)) * tanh(g / 1 m) - c_c * tanh(e^3)``

    with ``e = (Y_par - x_c) / (w_c / 2)`` and ``r = ||Y - p_vehicle||``: evasion away from the
    vehicle, stronger for a fast approach and, even for a stopped vehicle, when it is close
    (people step around a car rather than into it); and steering back toward the crosswalk's
    centre line ``x_c``, weak near the centre and strong at its edges ``|e| = 1``. ``d`` is the
    crossing direction.
    """

    def __init__(self, config: PedestrianConfig | None = None, *, crosswalk_centre: float = 42.0,
                 crosswalk_width: float = 4.0, vehicle_speed_max: float = 15.0):
        if not crosswalk_width > 0 or not vehicle_speed_max > 0:
            raise ConfigError("crosswalk_width and vehicle_speed_max must be > 0; "
                              f"got {crosswalk_width!r} and {vehicle_speed_max!r}")
        self.config = config or PedestrianConfig()
        self.crosswalk_centre = float(crosswalk_centre)
        self.crosswalk_width = float(crosswalk_width)
        self.vehicle_speed_max = float(vehicle_speed_max)
        self._sigma = np.asarray(self.config.sigma, dtype=float)

    def mean_velocity(self, vehicle_position, vehicle_velocity, y):
        """``phi(X, Y)``: ``(batch, 2), (batch, 2), (batch, N, 2) -> (batch, N, 2)``, in float64
        (other inputs are converted).

        Two compiled passes (:func:`_threat_arguments`, :func:`_mean_from`) around numpy's ``tanh``
        and ``exp`` on one buffer each (numpy's vectorised versions; libm's, which a compiled loop
        would call, differ from them in the last bit)."""
        c = self.config
        p, v, y = (np.asarray(a, dtype=float) for a in (vehicle_position, vehicle_velocity, y))
        if p.ndim != 2 or p.shape[1] != 2 or v.shape != p.shape or y.ndim != 3 or y.shape[::2] != p.shape:
            raise ShapeError(f"vehicle_position, vehicle_velocity must be (batch, 2) and y (batch, N, 2); got "
                             f"{p.shape}, {v.shape} and {y.shape}")
        tanh_of, exp_of = np.empty((3,) + y.shape[:2]), np.empty((2,) + y.shape[:2])
        _threat_arguments(p, y, 0.5 / c.cutoff_length, -1.0 / c.reaction_length, -1.0 / c.personal_space,
                          self.crosswalk_centre, 2.0 / self.crosswalk_width, tanh_of, exp_of)
        np.tanh(tanh_of, out=tanh_of)
        np.exp(exp_of, out=exp_of)
        out = np.empty(y.shape)
        _mean_from(v, 1.0 / self.vehicle_speed_max, tanh_of, exp_of, c.evade_speed, c.keep_away_speed, c.centre_speed,
                   c.crossing_direction * c.walk_speed, c.slow_down, out)
        return out

    def sample_velocity(self, vehicle_position, vehicle_velocity, y, rng):
        velocity = self.mean_velocity(vehicle_position, vehicle_velocity, y)
        velocity += rng.standard_normal(y.shape) * self._sigma
        return velocity

    def to_dict(self) -> dict:
        return self._description(**asdict(self.config), crosswalk_centre=self.crosswalk_centre,
                                 crosswalk_width=self.crosswalk_width, vehicle_speed_max=self.vehicle_speed_max)


@kernel
def _threat_arguments(p, y, sigmoid_scale, reach_scale, near_scale, centre, edge_scale, tanh_of, exp_of):
    """The arguments of :meth:`CoupledGaussianPedestrian.mean_velocity`'s ``tanh`` and ``exp``, as
    its numpy formulas round them: with the gap ``g = Y_par - s`` and ``r = hypot(g, Y_perp - y_v)``,
    ``tanh_of = (g / (2 w), g, e^3)``, ``e = (Y_par - x_c) (2 / width)``, and ``exp_of = (max(g, 0)
    (-1 / L), r (-1 / l_p))``; ``p: (batch, 2)``, ``y: (batch, N, 2)``, outputs ``(3 or 2, batch, N)``."""
    for b in range(y.shape[0]):
        for i in range(y.shape[1]):
            gap, rel_y = y[b, i, 0] - p[b, 0], y[b, i, 1] - p[b, 1]
            e = (y[b, i, 0] - centre) * edge_scale
            tanh_of[0, b, i], tanh_of[1, b, i], tanh_of[2, b, i] = sigmoid_scale * gap, gap, e * e * e
            # np.maximum(g, 0.0), but -0.0 where g is -0.0 (numpy: 0.0): exp(-0.0 s) = exp(0.0 s) = 1
            ahead = gap if gap >= 0.0 or math.isnan(gap) else 0.0
            exp_of[0, b, i], exp_of[1, b, i] = ahead * reach_scale, math.hypot(gap, rel_y) * near_scale


@kernel
def _mean_from(v, speed_scale, tanh_of, exp_of, evade, keep_away, centre_speed, walk, slow_down, out):
    """``phi`` from the ``tanh`` and ``exp`` of :func:`_threat_arguments`: ``speed = clip(v_x /
    v_max, 0, 1)``, ``tau = speed sigmoid exp(-max(g, 0) / L)``, ``phi_par = (c_e tau + c_p
    exp(-r / l_p)) tanh(g) - c_c tanh(e^3)``, ``phi_perp = d v_w (1 - c_s tau)``, into ``out: (batch,
    N, 2)``, with the numpy formulas' rounded operations."""
    for b in range(out.shape[0]):
        speed = v[b, 0] * speed_scale
        speed = 1.0 if 1.0 < speed else 0.0 if 0.0 > speed else speed  # np.clip(speed, 0.0, 1.0)
        for i in range(out.shape[1]):
            tau = speed * (0.5 + 0.5 * tanh_of[0, b, i]) * exp_of[0, b, i]
            out[b, i, 0] = ((evade * tau + keep_away * exp_of[1, b, i]) * tanh_of[1, b, i]
                            - centre_speed * tanh_of[2, b, i])
            out[b, i, 1] = walk * (1.0 - slow_down * tau)


class BrakeReactivePedestrian(CoupledGaussianPedestrian):
    """The paper's pedestrian, who hurries across once it has seen the vehicle brake.

    Each step it compares the vehicle's speed along the road with the one it saw the step before;
    a drop of more than ``brake_drop`` (m/s per step) reads as "the vehicle is yielding", and from
    then on, for the rest of the episode, it crosses at ``rush_speed`` (m/s, in its crossing
    direction) instead of its cautious ``phi_perp`` (the parallel part and the noise are the paper
    pedestrian's). A vehicle at a constant speed never triggers it, so data collected at constant
    speeds are the paper pedestrian's, while a controller that brakes shifts the distribution of
    the pedestrians it brakes for: a closed-loop shift that open-loop calibration cannot see.
    State: the last speed seen ``(batch,)`` and who is rushing ``(batch, N)``.
    """

    def __init__(self, config: PedestrianConfig | None = None, *, brake_drop: float = 0.1, rush_speed: float = 3.0,
                 **geometry):
        super().__init__(config, **geometry)
        if not brake_drop > 0 or not rush_speed > 0:
            raise ConfigError(f"brake_drop and rush_speed must be > 0; got {brake_drop!r} and {rush_speed!r}")
        self.brake_drop, self.rush_speed = float(brake_drop), float(rush_speed)

    def initial_state(self, y0, rng):
        return None, np.zeros(y0.shape[:2], bool)

    def step(self, vehicle_position, vehicle_velocity, y, state, rng):
        seen, rushing = state
        speed = np.asarray(vehicle_velocity, dtype=float)[:, 0]
        if seen is not None:
            rushing = rushing | (seen - speed > self.brake_drop)[:, None]
        velocity = self.mean_velocity(vehicle_position, vehicle_velocity, y)
        velocity[..., 1] = np.where(rushing, self.config.crossing_direction * self.rush_speed, velocity[..., 1])
        velocity += rng.standard_normal(y.shape) * self._sigma  # the draws of sample_velocity
        return velocity, (speed, rushing)
