"""SPARC online: the one act/observe loop, for one robot (batch 1) or a batch of simulated episodes.

Each step, the runtime appends the joint state ``Z_t = (p(x_t), v(x_t, u_{t-1}), Y_t)`` to the
history, asks the controller for the control given the reference ``u_ref`` and, once the agents'
next positions are known, lets the controller learn from them::

    >>> import numpy as np
    >>> from sparc.control import ReferenceController
    >>> from sparc.models import RoadVehicle1D
    >>> runtime = Runtime(RoadVehicle1D(), ReferenceController())
    >>> runtime.reset()
    >>> u, step = runtime.act(np.array([0.0]), np.array([[40.0, 10.0]]), np.array([8.0]))
    >>> u, step.feasible
    (array([8.]), True)
    >>> runtime.observe(np.array([[40.0, 10.1]]))

Agents that come and go are given with their ids (any number, zero included; :mod:`sparc.tracks`):
each keeps its history under its id, a new one is forecast and bounded by its own history length::

    >>> runtime.reset()
    >>> u, step = runtime.act(np.array([0.0]), np.array([[40.0, 10.0], [45.0, 3.0]]), np.array([8.0]),
    ...                       ids=["ann", "bob"])
    >>> step.ids
    ['ann', 'bob']

The batched simulator (:func:`sparc.simulation.simulate`) drives the same object with every
argument carrying a leading batch axis (:meth:`Runtime.act_batch`), agents in slots with a
presence mask.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from sparc._validation import check_positive_int
from sparc.control import Action, Controller, Observation
from sparc.errors import ConfigError, ConfigTypeError, IncorrectOrderError, ShapeError
from sparc.prediction import HistoryBuffer, joint_state
from sparc.systems import ControlAffineSystem
from sparc.tracks import AgentSlots, advance_ages, check_agents

__all__ = ["Runtime", "StepInfo"]


class StepInfo(NamedTuple):
    """One robot's step: the region kept out of (``lower, upper: (N, 2)``, or None), the barrier's
    margin ``h: (N,)`` (``(N k,)`` for ``k`` boxes per agent; or None), whether the filter changed
    ``u_ref`` (``active``), found an admissible input (``feasible``; False: the fallback control was
    applied and the guarantee is void at this step) and saw a non-finite input (``fault``);
    ``action`` is the controller's whole answer (batch 1, agents in slots). With ``ids``, the
    rows are the agents given, in their order, and ``slots`` their slots in ``action``'s arrays."""

    lower: np.ndarray | None
    upper: np.ndarray | None
    margin: np.ndarray | None
    active: bool
    feasible: bool
    fault: bool
    action: Action
    ids: list | None = None
    slots: np.ndarray | None = None


class Runtime:
    """Runs ``controller`` on ``system``: ``reset``, then ``act`` and ``observe`` every step.

    The controller sees :class:`sparc.control.Observation` ``(t, x, Y, window, u_ref)``; its
    window of the last ``controller.history`` joint states is kept here. ``u_prev`` (the control
    applied before the first step, default the first reference) sets the vehicle velocity in the
    first joint state.
    """

    def __init__(self, system: ControlAffineSystem, controller: Controller):
        if not isinstance(system, ControlAffineSystem):
            raise ConfigTypeError(f"system must be a sparc.systems.ControlAffineSystem; got {type(system).__name__}")
        if not isinstance(controller, Controller):
            raise ConfigTypeError(f"controller must be a sparc.control.Controller; got {type(controller).__name__}")
        self.system, self.controller = system, controller
        self._buffer: HistoryBuffer | None = None
        self._pending: tuple[Observation, Action, np.ndarray | None] | None = None
        self._u_prev: np.ndarray | None = None
        self._agents: int | None = None
        self._age: np.ndarray | None = None
        self._slots: AgentSlots | None = None  # set by the first act with ids
        self.t = 0

    @classmethod
    def from_fit(cls, fitted, score: str, alpha: float, safety_filter, **options) -> Runtime:
        """The runtime of a fit's controller in one call: ``fitted.controller(score, alpha,
        safety_filter, **options)`` (:meth:`sparc.pipeline.FittedSPARC.controller`; its ``dt`` from
        the fit) on the filter's own system."""
        system = getattr(safety_filter, "system", None)
        if not isinstance(system, ControlAffineSystem):
            raise ConfigTypeError(f"safety_filter must be a filter with a system (sparc.safety.SafetyFilter or "
                                  f"PathFilter); got {type(safety_filter).__name__}")
        return cls(system, fitted.controller(score, alpha, safety_filter, **options))

    def reset(self, batch: int = 1, u_prev=None) -> None:
        """Start ``batch`` episodes; ``u_prev: (batch, m)`` or ``(m,)`` for batch 1 (optional)."""
        batch = check_positive_int(batch, "batch")
        self.controller.reset(batch)
        self._buffer = HistoryBuffer(max(1, self.controller.history))
        self._pending = None
        self._u_prev = None if u_prev is None else self.system.check_input(np.reshape(u_prev, (batch, -1)), "u_prev")
        self._age, self._slots, self._agents = None, None, None
        self.t = 0

    def act_batch(self, x: np.ndarray, y: np.ndarray, u_ref: np.ndarray, *, rows: np.ndarray | None = None,
                  present: np.ndarray | None = None) -> Action:
        """Controls for ``x: (batch, n)``, agents ``y: (batch, N, 2)``, references ``u_ref: (batch, m)``.

        ``present: (batch, N)`` bool (default: every slot, every step): the slots holding an agent
        at this step; an empty slot's ``y`` is not read (NaN from here on), and a slot empty at the
        step before holds a new agent. ``rows`` (sorted episode indices, for a controller with
        ``rows_independent``): the controller acts for those episodes only and the others keep
        ``u_ref``; the action's ``u`` is then ``(batch, m)`` and its region, filter and horizon
        region cover ``rows``.
        """
        if self._buffer is None:
            raise IncorrectOrderError("Incorrect method order: call reset before act.")
        if rows is not None:
            rows = self._check_rows(rows, len(x))
        y = np.asarray(y)
        if self.t == 0:
            self._agents = y.shape[1] if y.ndim == 3 else None
        elif y.shape[1:] != (self._agents, 2) or len(y) != len(x):
            raise ShapeError(f"y must have shape (batch, N, 2) = ({len(x)}, {self._agents}, 2): the {self._agents} "
                             f"agents of this episode's first step, in the same order; got {y.shape} (for agents that "
                             "come and go, give act their ids, or act_batch a presence mask over fixed slots)")
        if self.t > 0 and (present is None) != (self._age is None):
            raise ConfigError("give present at every step of an episode or at none; this episode's first step had "
                              f"{'none' if self._age is None else 'a presence mask'}")
        if present is not None:
            present = np.asarray(present)
            if present.shape != y.shape[:2] or present.dtype != bool:
                raise ShapeError(f"present must be a bool array (batch, N) = {y.shape[:2]}, one flag per agent slot; "
                                 f"got {present.dtype} {present.shape}")
            y = np.where(present[..., None], y, np.nan)
            self._age = advance_ages(self._age, present)  # a closed world's ages are t + 1 (Observation.age None)
        u_prev = u_ref if self._u_prev is None else self._u_prev
        window = self._buffer.push(joint_state(self.system.position(x), self.system.velocity(x, u_prev), y))
        age = self._age
        if rows is None:
            obs = Observation(self.t, x, y, window, u_ref, present, age)
            action = self.controller.act(obs)
            u = action.u
        else:
            obs = Observation(self.t, x[rows], y[rows], window[rows], u_ref[rows],
                              None if present is None else present[rows], None if age is None else age[rows])
            action = self.controller.act(obs)
            u = u_ref.astype(np.result_type(u_ref, action.u))
            u[rows] = action.u
        self._pending, self._u_prev = (obs, action, rows), u
        self.t += 1
        return action if rows is None else action._replace(u=u)

    def _check_rows(self, rows, batch: int) -> np.ndarray:
        if not self.controller.rows_independent:
            raise ConfigError(f"controller {self.controller.name!r} is not rows_independent; it must act for every "
                              "episode of the batch (rows=None)")
        rows = np.asarray(rows)
        if (rows.ndim != 1 or rows.dtype.kind not in "iu" or (rows.size and (rows[0] < 0 or rows[-1] >= batch))
                or np.any(np.diff(rows) <= 0)):
            raise ConfigError(f"rows must be increasing episode indices in [0, {batch}); got {rows!r}")
        return rows

    def take(self, rows: np.ndarray) -> None:
        """Run the episodes ``rows`` (increasing indices into the batch) only from the next
        :meth:`act_batch` on, e.g. those still running: their history windows and last controls
        are kept, the others dropped. For a ``rows_independent`` controller, between an observe and
        the next act."""
        if self._pending is not None:
            raise IncorrectOrderError("Incorrect method order: call observe before take.")
        if self._u_prev is None or self._slots is not None:
            raise IncorrectOrderError("take needs a batch that has acted (act_batch), not a robot's agents by id")
        rows = self._check_rows(rows, len(self._u_prev))
        self._buffer.take(rows)
        self._u_prev = self._u_prev[rows]
        if self._age is not None:
            self._age = self._age[rows]

    def observe_batch(self, y_next: np.ndarray, applied: np.ndarray | None = None) -> None:
        """The agents' positions ``y_next: (batch, N, 2)`` after the last :meth:`act_batch` (the
        shape of its ``y``); ``applied: (batch, m)``, the control the system actually ran (default
        the one act returned; a replay of a recording, :mod:`sparc.shadow`, gives the recorded
        one), which sets the vehicle velocity of the next joint state."""
        if self._pending is None:
            raise IncorrectOrderError("Incorrect method order: call act before observe.")
        obs, action, rows = self._pending
        expected = (len(self._u_prev),) + obs.y.shape[1:]
        if np.shape(y_next) != expected:
            raise ShapeError(f"y_next must have the shape (batch, N, 2) = {expected} of the last act's agents; got "
                             f"{np.shape(y_next)}")
        if applied is not None:
            applied = self.system.check_input(np.asarray(applied, float), "applied")
            if applied.shape != self._u_prev.shape:
                raise ShapeError(f"applied must have the shape (batch, m) = {self._u_prev.shape} of the last act's "
                                 f"control; got {applied.shape}")
        self.controller.observe(obs, action, y_next if rows is None else y_next[rows])
        self._pending = None
        if applied is not None:
            self._u_prev = applied

    def act(self, x, y, u_ref, *, ids=None) -> tuple[np.ndarray, StepInfo]:
        """One robot: ``x: (n,)``, ``y: (N, 2)``, ``u_ref: (m,)`` -> ``u: (m,)`` and :class:`StepInfo`.

        ``ids`` (one per row of ``y``, hashable; from the first step of an episode on): the agents
        present now, any number; each keeps its history by id, in any order, and one not given has
        left (:class:`sparc.tracks.AgentSlots`). Duplicate ids and non-finite positions are refused
        naming the agents. Without ``ids`` the agents are the same ``N``, in the same order, every step.
        """
        x = self.system.check_state(np.asarray(x, float)[None], "x")
        u_ref = self.system.check_input(np.asarray(u_ref, float)[None], "u_ref")
        if self._buffer is not None and self.t > 0 and (ids is None) != (self._slots is None):
            raise ConfigError("give ids at every step of an episode or at none; this episode's first step had "
                              f"{'none' if self._slots is None else 'ids'}")
        if ids is None:
            y = np.asarray(y, float)
            if y.ndim != 2 or y.shape[1] != 2:
                raise ShapeError(f"y must have shape (N, 2) (one robot's agents); got {y.shape}")
            action = self.act_batch(x, y[None], u_ref)
            return action.u[0].copy(), self._step_info(action, slice(None), None)
        ids, positions = check_agents(ids, y)
        if self._slots is None:
            self._slots = AgentSlots()
        slots = self._slots.assign(ids)
        width = self._slots.capacity
        if self.t > 0 and width > self._agents:  # room for more agents than ever before
            self._buffer.widen(width)
            self._age = np.pad(self._age, ((0, 0), (0, width - self._agents)))
            self._agents = width
        y_slots = np.full((1, width if self.t == 0 else self._agents, 2), np.nan)
        present = np.zeros(y_slots.shape[:2], bool)
        y_slots[0, slots], present[0, slots] = positions, True
        action = self.act_batch(x, y_slots, u_ref, present=present)
        return action.u[0].copy(), self._step_info(action, slots, ids)

    @staticmethod
    def _step_info(action: Action, slots, ids) -> StepInfo:
        region, result = action.region, action.filter
        margin = None
        if result is not None:
            margin = result.h[0]
            if ids is not None:  # k boxes per slot
                k = 1 if action.horizon_region is None else action.horizon_region.centre.shape[2]
                margin = margin.reshape(-1, k)[slots].ravel()
        return StepInfo(
            lower=None if region is None else region.lower[0][slots],
            upper=None if region is None else region.upper[0][slots],
            margin=margin,
            active=bool(result is not None and result.active[0]),
            feasible=bool(result is None or result.feasible[0]),
            fault=bool(result is not None and result.fault[0]),
            action=action, ids=ids, slots=None if ids is None else np.asarray(slots))

    def observe(self, y_next, *, ids=None, applied=None) -> None:
        """One robot: the agents' positions ``y_next: (N, 2)`` after the last :meth:`act`, finite;
        with ``ids`` (the episode's acts had ids), those of any agents seen now: an agent of the last
        act not among them has left (NaN to the controller), one new since is seen at the next act.
        ``applied: (m,)``: the control actually run, if not act's (:meth:`observe_batch`)."""
        applied = None if applied is None else np.asarray(applied, float)[None]
        if ids is not None or self._slots is not None:
            if self._pending is None:
                raise IncorrectOrderError("Incorrect method order: call act before observe.")
            if ids is None or self._slots is None:
                raise ConfigError(f"give observe ids exactly where the episode's acts had them; its acts had "
                                  f"{'ids' if self._slots is not None else 'none'}, observe got "
                                  f"{'none' if ids is None else 'ids'}")
            ids, positions = check_agents(ids, y_next)
            slot_of = self._slots.slot_of
            y_slots = np.full((1, self._agents, 2), np.nan)
            seen = [i for i, agent in enumerate(ids) if agent in slot_of]
            y_slots[0, [slot_of[ids[i]] for i in seen]] = positions[seen]
            self.observe_batch(y_slots, applied)
            return
        y_next = np.asarray(y_next, float)
        if self._pending is not None and y_next.shape != self._pending[0].y.shape[1:]:
            raise ShapeError(f"y_next must have shape (N, 2) = {self._pending[0].y.shape[1:]}, the last act's agents; "
                             f"got {y_next.shape}")
        if not np.all(np.isfinite(y_next)):
            bad = np.flatnonzero(~np.isfinite(y_next).all(axis=-1)) if y_next.ndim == 2 else []
            raise ConfigError(f"y_next must be finite (the agents' observed positions); got non-finite positions for "
                              f"agents {list(map(int, bad))}")
        self.observe_batch(y_next[None], applied)
