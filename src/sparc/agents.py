"""Uncontrollable agents whose motion depends on the vehicle: ``dY ~ D(X, Y)``.

Convention (DESIGN 3.6): a model returns the agent's *velocity* over the next control period,
in m/s; the simulation moves the agent by ``dY = dt * velocity``. Arrays are batched over
episodes and agents: agent positions ``y: (batch, N, 2)``, vehicle position and velocity
``(batch, 2)``.
"""

from __future__ import annotations

import inspect
from abc import ABC

import numpy as np

from sparc._io import jsonable, parameters
from sparc.errors import ConfigTypeError

__all__ = ["AgentModel"]


class AgentModel(ABC):
    """Interface of an uncontrollable-agent model: give :meth:`sample_velocity` (memoryless) or
    :meth:`step` with :meth:`initial_state` (a model that carries a state between steps).

    ``sees_control``: False (default) gives :meth:`step` the vehicle's velocity under the control
    of the previous step (the agents react to what they saw); True, under the control applied in
    this very step (they react to it at once).
    """

    sees_control: bool = False

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if (not inspect.isabstract(cls) and cls.step is AgentModel.step
                and cls.sample_velocity is AgentModel.sample_velocity):
            raise ConfigTypeError(f"{cls.__name__} must define sample_velocity (a memoryless model) or step "
                                  "(a model with a state)")

    def sample_velocity(self, vehicle_position: np.ndarray, vehicle_velocity: np.ndarray,
                        y: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Draw ``dY / dt`` for every agent: ``(batch, 2), (batch, 2), (batch, N, 2) -> (batch, N, 2)``.

        Must draw the same amount of randomness for the same shapes, so that controllers
        compared on one seed see the same noise (common random numbers).
        """
        raise NotImplementedError(
            f"{type(self).__name__} carries a state between steps; use state = initial_state(y0, rng) once, then "
            "velocity, state = step(vehicle_position, vehicle_velocity, y, state, rng) every period")

    def initial_state(self, y0: np.ndarray, rng: np.random.Generator):
        """State an agent model carries between steps for agents at ``y0: (batch, N, 2)`` (e.g.
        their velocities, or traits drawn from ``rng`` per agent); None for memoryless models."""
        return None

    def step(self, vehicle_position, vehicle_velocity, y, state, rng: np.random.Generator):
        """``(dY/dt: (batch, N, 2), next state)``; memoryless models draw from
        :meth:`sample_velocity` and keep the state."""
        return self.sample_velocity(vehicle_position, vehicle_velocity, y, rng), state

    def take(self, state, rows: np.ndarray):
        """The state of the episodes ``rows`` only (sorted indices into the batch): the simulator
        stops stepping episodes whose results are final (:func:`sparc.simulation.simulate`). By
        default arrays are indexed on their leading (batch) axis, tuples, lists and dicts item by
        item, None and other values kept; a model whose state holds the batch otherwise (e.g. an
        external simulator's world) raises ``NotImplementedError``, and every episode is stepped."""
        if isinstance(state, np.ndarray) and state.ndim:
            return state[rows]
        if isinstance(state, (tuple, list)):
            return type(state)(self.take(item, rows) for item in state)
        if isinstance(state, dict):
            return {key: self.take(item, rows) for key, item in state.items()}
        return state

    def mean_velocity(self, vehicle_position, vehicle_velocity, y) -> np.ndarray:
        """Noise-free velocity ``phi(X, Y)`` where the model has one (for figures)."""
        raise NotImplementedError(f"{type(self).__name__} has no closed-form mean velocity")

    def to_dict(self) -> dict:
        """The model's name and every parameter it holds (:func:`sparc._io.parameters`: class-level
        ones of your own classes, then instance attributes), JSON-serialisable: stored beside data,
        fitted models and simulation shards, which are reused only for an equal description."""
        return jsonable({"model": type(self).__name__, **parameters(self)})

    def _description(self, **fields) -> dict:
        """:meth:`to_dict` of a model that describes itself by ``fields`` (e.g. its config's, flat):
        those, then every public parameter a subclass of yours adds, class-level or instance
        (``config`` aside, which ``fields`` spell out; a name of ``fields`` keeps its value there),
        so that it too keys stored results."""
        added = parameters(self, keep=lambda name: not name.startswith("_") and name != "config" and name not in fields)
        return jsonable({"model": type(self).__name__, **fields, **added})


