"""Agents that come and go: identities, slots, presence and the number of states seen.

At each step a robot sees the agents present as ``(ids, positions)``: any number of them, zero
included, ids hashable and reusable once an agent has left. The core keeps agents in *slots*:
arrays ``(batch, N, 2)`` with a presence mask ``(batch, N)``, NaN in an empty slot.
:class:`AgentSlots` maps ids to slots at batch 1: an agent keeps its slot while it is seen, one
that is not seen at a step has left and is forgotten (its id, if seen again, is a new agent), and
a new agent takes a slot that was empty at the step before, so that a slot present at two
consecutive steps holds one agent. :func:`advance_ages` counts the states each slot's agent has
been seen for (its history length), which decides which forecast and radius it gets.
"""

from __future__ import annotations

import numpy as np

from sparc.errors import ConfigError, ConfigTypeError, ShapeError

__all__ = ["AgentSlots", "advance_ages", "check_agents"]


def check_agents(ids, positions) -> tuple[list, np.ndarray]:
    """The agents present at one step: ``ids`` (a sequence of ``n`` hashable ids, none twice) and
    ``positions: (n, 2)`` finite; returns ``(list of ids, (n, 2) float array)``. A wrong shape, a
    duplicate id or a non-finite position is refused naming the agents."""
    positions = np.asarray(positions, dtype=float)
    if isinstance(ids, (str, bytes)) or not hasattr(ids, "__len__"):
        raise ConfigTypeError(f"ids must be a sequence of the agents' ids (one per row of positions); got "
                              f"{type(ids).__name__}")
    ids = list(ids)
    if positions.size == 0 and not ids:
        return ids, np.empty((0, 2))
    if positions.ndim != 2 or positions.shape[1] != 2 or len(positions) != len(ids):
        raise ShapeError(f"positions must have shape (n, 2) = ({len(ids)}, 2), one row per id; got "
                         f"{positions.shape}")
    try:
        seen: dict = {}
        for i, agent in enumerate(ids):
            seen.setdefault(agent, []).append(i)
    except TypeError:
        raise ConfigTypeError(f"ids must be hashable; got {[type(a).__name__ for a in ids]}") from None
    twice = {agent: rows for agent, rows in seen.items() if len(rows) > 1}
    if twice:
        listed = ", ".join(f"{agent!r} at rows {rows}" for agent, rows in twice.items())
        raise ConfigError(f"ids must be distinct within one step; got {listed}")
    bad = ~np.isfinite(positions).all(axis=1)
    if bad.any():
        listed = ", ".join(f"agent {ids[i]!r} at {positions[i].tolist()}" for i in np.flatnonzero(bad))
        raise ConfigError(f"positions must be finite (each agent present has a position); got {listed}")
    return ids, positions


class AgentSlots:
    """Ids to slots for one robot (batch 1): :meth:`assign` each step with the ids present."""

    def __init__(self):
        self.slot_of: dict = {}  # id -> slot, the agents present at the last step
        self.capacity = 0  # slots in use so far (the width of the arrays)

    def assign(self, ids: list) -> np.ndarray:
        """The slot of each id, ``(n,)`` int: kept for an id present at the last step, else the
        lowest slot empty at the last step (new slots past :attr:`capacity` when none is left).
        Ids of the last step not given have left and are forgotten."""
        kept = {agent: self.slot_of[agent] for agent in ids if agent in self.slot_of}
        busy = set(self.slot_of.values())  # empty at the last step: not busy
        free = (s for s in range(self.capacity + len(ids)) if s not in busy)
        slots = np.empty(len(ids), np.int64)
        for i, agent in enumerate(ids):
            slots[i] = kept[agent] if agent in kept else next(free)
        self.slot_of = dict(zip(ids, slots.tolist()))
        self.capacity = max(self.capacity, int(slots.max()) + 1 if len(slots) else 0)
        return slots


def advance_ages(age: np.ndarray | None, present: np.ndarray) -> np.ndarray:
    """States seen by each slot's agent after a step: ``age + 1`` where present, 0 where empty
    (``age`` None: the first step). ``present: (batch, N)`` bool -> ``(batch, N)`` int."""
    if age is None:
        return present.astype(np.int64)
    return np.where(present, age + 1, 0)
