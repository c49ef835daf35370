"""Scenarios: geometry, time step, horizon, initial states, reference control, collision test.

A scenario ties one controlled system to its uncontrollable agents. The paper's case study is
:class:`CrosswalkScenario`.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import is_dataclass
from typing import NamedTuple

import numpy as np

from sparc._compiled import kernel
from sparc._io import describe, jsonable, parameters
from sparc.agents import AgentModel
from sparc.errors import ConfigTypeError, ShapeError
from sparc.systems import ControlAffineSystem

__all__ = ["InitialState", "Scenario", "segment_distance"]


class InitialState(NamedTuple):
    """Sampled episode starts: ``x: (batch, n)``, ``y: (batch, N, 2)`` and ``reference: (batch, r)``,
    the parameters of each episode's reference controller (the 1-D vehicle: its speed)."""

    x: np.ndarray
    y: np.ndarray
    reference: np.ndarray


class Scenario(ABC):
    """A controlled system among ``num_agents`` uncontrollable agents.

    Subclasses are frozen dataclasses holding ``dt`` (s), ``steps``, ``d_safe`` (m) and
    whatever geometry they need; their fields are the configuration stored with every result
    (:meth:`to_dict`), so a subclass that is not a dataclass is refused at construction.
    """

    dt: float
    steps: int
    d_safe: float
    stopped_speed: float = 0.05  # m/s: below this the vehicle counts as stopped
    #: True where agents come and go (:meth:`turnover`): ``num_agents`` is then the number of slots,
    #: an empty slot's position NaN, and the simulator gives the controller a presence mask
    open_world = False
    #: the most episodes one batch may hold (an external simulator's instance), None: any;
    #: :func:`sparc.simulation.simulate` shards no larger
    max_batch: int | None = None

    def __new__(cls, *args, **kwargs):
        if not is_dataclass(cls):
            raise ConfigTypeError(f"{cls.__qualname__} must be a dataclass (decorate it with @dataclass(frozen=True, "
                                  "kw_only=True)): a Scenario's fields are the configuration stored with its results; "
                                  "got a plain class")
        return super().__new__(cls)

    @property
    @abstractmethod
    def system(self) -> ControlAffineSystem:
        """The controlled system."""

    @property
    @abstractmethod
    def agent(self) -> AgentModel:
        """The uncontrollable agents' model."""

    @property
    @abstractmethod
    def num_agents(self) -> int:
        """Number N of uncontrollable agents."""

    @abstractmethod
    def sample_initial(self, batch: int, rng: np.random.Generator) -> InitialState:
        """Draw ``batch`` episode starts and each episode's reference control."""

    def reference_control(self, t: int, x: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """Reference control ``u_ref: (batch, m)`` at step ``t``; by default ``reference`` itself
        (a constant control drawn per episode, as the paper's constant speed)."""
        return reference

    def collided(self, p0, p1, y0, y1) -> np.ndarray:
        """Collision of each agent during a step, ``(batch, N)`` bool: the vehicle and the agent
        (vehicle positions ``p0 -> p1: (batch, 2)``, agents ``y0 -> y1: (batch, N, 2)``) come closer
        than ``d_safe`` at any instant of the step (:func:`segment_distance`)."""
        return segment_distance(p0, p1, y0, y1) < self.d_safe

    def turnover(self, t: int, y_prev: np.ndarray, y: np.ndarray, state, rng: np.random.Generator):
        """Agents leaving and arriving at the end of step ``t`` (an :attr:`open_world` scenario):
        ``(y, state)`` from the positions ``y: (batch, N, 2)`` the agents moved to (NaN in empty
        slots) and the agent model's state, with those who left set to NaN and arrivals placed
        only in slots empty in ``y_prev`` (the positions before the step), so that a slot present
        at two consecutive steps holds one agent. Draws the same amount of randomness whatever
        happens (common random numbers). None leave or arrive, by default."""
        return y, state

    def finished(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Episodes that are over, ``(batch,)`` bool; later steps count nothing. Never, by default."""
        return np.zeros(len(x), bool)

    def to_dict(self) -> dict:
        """Everything the scenario's episodes depend on, JSON-serialisable: its name, its fields
        (:func:`sparc._io.parameters`) and the full descriptions of its ``system`` and its
        ``agent`` model (:func:`sparc._io.describe`), whatever holds their parameters."""
        return jsonable({"scenario": type(self).__name__, **parameters(self), "system": describe(self.system),
                         "agent": describe(self.agent)})


def segment_distance(p0: np.ndarray, p1: np.ndarray, y0: np.ndarray, y1: np.ndarray) -> np.ndarray:
    """Smallest distance between two points moving linearly over one step.

    ``min_{s in [0, 1]} ||(p0 + s (p1 - p0)) - (y0 + s (y1 - y0))||`` for vehicle positions
    ``p0, p1: (batch, 2)`` and agent positions ``y0, y1: (batch, N, 2)``; returns ``(batch, N)`` in
    float64 (other inputs are converted).
    Checking the whole step, not only its ends, catches a fast vehicle passing through the
    collision circle between two samples. Compiled (:func:`_segment_distances`).
    """
    p0, p1, y0, y1 = (np.asarray(a, dtype=float) for a in (p0, p1, y0, y1))
    if p0.ndim != 2 or p0.shape[1] != 2 or p1.shape != p0.shape or y0.ndim != 3 or y0.shape[::2] != p0.shape or (
            y1.shape != y0.shape):
        raise ShapeError(f"p0, p1 must be (batch, 2) and y0, y1 (batch, N, 2) of one batch; got {p0.shape}, "
                         f"{p1.shape}, {y0.shape} and {y1.shape}")
    out = np.empty(y0.shape[:2])
    _segment_distances(p0, p1, y0, y1, out)
    return out


@kernel
def _segment_distances(p0, p1, y0, y1, out):
    """:func:`segment_distance` into ``out: (batch, N)``, with numpy's rounded operations: ``d0 = y0
    - p0``, ``dd = (y1 - p1) - d0``, ``s = clip(-(d0 . dd) / |dd|^2, 0, 1)`` (``/ 1`` where ``|dd|^2
    > 0`` fails; the dot products as written, left to right), ``hypot(d0 + s dd)``."""
    for b in range(y0.shape[0]):
        for i in range(y0.shape[1]):
            d0x, d0y = y0[b, i, 0] - p0[b, 0], y0[b, i, 1] - p0[b, 1]
            ddx, ddy = (y1[b, i, 0] - p1[b, 0]) - d0x, (y1[b, i, 1] - p1[b, 1]) - d0y
            den = ddx * ddx + ddy * ddy
            s = -(d0x * ddx + d0y * ddy) / (den if den > 0 else 1.0)
            s = 1.0 if 1.0 < s else 0.0 if 0.0 > s else s  # np.clip(s, 0.0, 1.0): NaN and -0.0 kept
            out[b, i] = math.hypot(d0x + s * ddx, d0y + s * ddy)
