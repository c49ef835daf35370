"""Predictors of the agents' next velocity from the joint history ``Z_(t-H, t]`` (paper eq. 6).

The joint state at step ``t`` is ``Z_t = (p_t, v_t, Y_t)``: the vehicle's planar position and
velocity and every agent's position, ``F = 4 + 2N`` numbers. A predictor maps a history
window ``(batch, H, F)`` to velocities ``(batch, N, 2)`` in m/s; the window at step ``t`` holds
``Z_{t-H+1} .. Z_t``, with ``Z_0`` repeated where the episode is younger than ``H`` steps.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from sparc._compiled import kernel
from sparc._validation import check_positive, check_positive_int
from sparc.errors import ConfigTypeError, ShapeError

__all__ = ["joint_state", "history_windows", "HistoryBuffer", "Predictor", "HorizonPredictor", "AgentModelForecast",
           "ConstantVelocity", "PerAgentPredictor"]


def joint_state(vehicle_position: np.ndarray, vehicle_velocity: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``Z = (p, v, Y_1, ..., Y_N)``: ``(..., 2), (..., 2), (..., N, 2) -> (..., 4 + 2N)`` (any leading
    axes, e.g. ``(batch,)`` or ``(trajectories, steps)``), of their common dtype."""
    p, v, y = np.asarray(vehicle_position), np.asarray(vehicle_velocity), np.asarray(y)
    lead = p.shape[:-1]
    if p.shape != lead + (2,) or v.shape != p.shape or y.ndim != p.ndim + 1 or y.shape[:-2] != lead or y.shape[-1] != 2:
        raise ShapeError(f"vehicle_position and vehicle_velocity must be (..., 2) and y (..., N, 2) with the same "
                         f"leading axes; got {p.shape}, {v.shape} and {y.shape}")
    rows = int(np.prod(lead, dtype=np.int64))
    out = np.empty(lead + (4 + 2 * y.shape[-2],), np.result_type(p, v, y))
    _joint_rows(p.reshape(rows, 2), v.reshape(rows, 2), y.reshape(rows, -1), out.reshape(rows, -1))
    return out


@kernel
def _joint_rows(p, v, y, out):
    """``out[r] = (p[r], v[r], y[r])``: ``(R, 2), (R, 2), (R, 2N) -> (R, 4 + 2N)`` (one pass;
    ``np.concatenate`` copies each part with inner loops of length 2)."""
    for r in range(out.shape[0]):
        out[r, 0], out[r, 1], out[r, 2], out[r, 3] = p[r, 0], p[r, 1], v[r, 0], v[r, 1]
        for c in range(y.shape[1]):
            out[r, 4 + c] = y[r, c]


def history_windows(z: np.ndarray, history: int) -> np.ndarray:
    """All windows of a batch of joint trajectories: ``(K, T, F) -> (K, T, H, F)``.

    Window ``t`` is ``z[:, max(t - H + 1, 0) ..., t]``, left-padded with ``z[:, 0]``.
    """
    steps = z.shape[1]
    index = np.clip(np.arange(steps)[:, None] - history + 1 + np.arange(history)[None, :], 0, None)
    return z[:, index]


class HistoryBuffer:
    """Rolling window of the last ``history`` joint states, ``(batch, H, F)``, float32.

    Gives the same windows as :func:`history_windows` when fed one step at a time.
    """

    def __init__(self, history: int):
        self.history = check_positive_int(history, "history")
        self.window: np.ndarray | None = None

    def push(self, z: np.ndarray) -> np.ndarray:
        """Append ``z: (batch, F)`` (the first push fills the window) and return the window."""
        z = np.asarray(z)
        if self.window is None:
            self.window = np.repeat(z.astype(np.float32)[:, None, :], self.history, axis=1)
        elif z.shape != (self.window.shape[0], self.window.shape[2]):
            raise ShapeError(f"z must be (batch, F) = ({self.window.shape[0]}, {self.window.shape[2]}) as the first "
                             f"push; got {z.shape}")
        else:
            _shift_in(self.window, z)
        return self.window

    def take(self, rows: np.ndarray) -> None:
        """Keep the windows of the episodes ``rows`` only (indices into the batch)."""
        if self.window is not None:
            self.window = self.window[rows]

    def widen(self, agents: int) -> None:
        """Room for ``agents`` agents (``F = 4 + 2 agents``): new slots hold NaN (no agent yet)."""
        if self.window is not None and 4 + 2 * agents > self.window.shape[2]:
            wide = np.full(self.window.shape[:2] + (4 + 2 * agents,), np.nan, np.float32)
            wide[:, :, :self.window.shape[2]] = self.window
            self.window = wide


@kernel
def _shift_in(window, z):
    """``window[:, :-1] = window[:, 1:]`` then ``window[:, -1] = float32(z)``, one row at a time:
    ``(batch, H, F)`` float32 (C-contiguous), ``z: (batch, F)``."""
    features = window.shape[2]
    rows = window.reshape(window.shape[0], -1)  # each row's window, oldest state first
    last = rows.shape[1] - features
    for b in range(rows.shape[0]):
        for j in range(last):
            rows[b, j] = rows[b, j + features]
        for c in range(features):
            rows[b, last + c] = np.float32(z[b, c])


@runtime_checkable
class Predictor(Protocol):
    """Anything with a ``history`` length and ``predict(windows) -> (batch, N, 2)`` velocities."""

    history: int

    def predict(self, windows: np.ndarray) -> np.ndarray:
        """``(batch, H, F) -> (batch, N, 2)`` predicted agent velocities (m/s)."""


class HorizonPredictor:
    """Forecasts over ``k`` steps from one network with ``N * k`` outputs.

    ``predict_horizon(windows) -> (batch, N, k, 2)``: the mean velocity over the next ``j`` steps,
    ``(Y_{t+j} - Y_t) / (j dt)``, ``j = 1..k``. ``predict`` gives the one-step forecast, so a
    horizon predictor is also a :class:`Predictor`.
    """

    def __init__(self, base: Predictor, horizon: int):
        self.horizon = check_positive_int(horizon, "horizon")
        if base.agents % self.horizon:
            raise ShapeError(f"the base predictor's {base.agents} outputs are not a multiple of horizon={horizon}")
        self.base = base
        self.history = base.history
        self.agents = base.agents // self.horizon

    def predict_horizon(self, windows: np.ndarray) -> np.ndarray:
        """``(batch, H, F) -> (batch, N, k, 2)``."""
        return self.base.predict(windows).reshape(len(windows), self.agents, self.horizon, 2)

    def predict(self, windows: np.ndarray) -> np.ndarray:
        """One-step forecast ``(batch, N, 2)``."""
        return self.predict_horizon(windows)[:, :, 0]




@runtime_checkable
class AgentModelForecast(Protocol):
    """A per-agent forecaster: ``history`` states per agent, ``horizon`` steps, control period
    ``dt``, and ``predict_horizon(history: (S, H, 2), vehicles: (S, M, 4)) -> (S, k, 2)`` mean
    velocities (e.g. :class:`sparc.coupled.CoupledPredictor`, :class:`ConstantVelocity`)."""

    history: int
    horizon: int
    dt: float

    def predict_horizon(self, history: np.ndarray, vehicles: np.ndarray | None = None) -> np.ndarray:
        """``(S, H, 2), (S, M, 4) -> (S, k, 2)``."""


class ConstantVelocity:
    """``v_hat_j = (Y_t - Y_{t-1}) / dt`` for ``j = 1..k``, from the last two states: the
    per-agent forecaster without a model (``history = 2``)."""

    history = 2

    def __init__(self, horizon: int, dt: float):
        self.horizon, self.dt = check_positive_int(horizon, "horizon"), check_positive(dt, "dt")

    def predict_horizon(self, history: np.ndarray, vehicles: np.ndarray | None = None) -> np.ndarray:
        history = np.asarray(history, dtype=float)
        if history.ndim != 3 or history.shape[1] < 2 or history.shape[2] != 2:
            raise ShapeError(f"history must have shape (S, H, 2) with H >= 2; got {history.shape}")
        v = (history[:, -1] - history[:, -2]) / self.dt
        return np.repeat(v[:, None], self.horizon, axis=1)


class PerAgentPredictor:
    """Each agent forecast from its own last positions and the system's state: any set of agents.

    ``model`` (:class:`AgentModelForecast`) forecasts an agent seen for ``a >= H = model.history``
    states from its last ``H`` positions and the system's ``(p, v)`` (one "vehicle" row); one seen
    for fewer gets the model for short histories: ``a = 1``, standing still (``v_hat = 0``);
    ``2 <= a < H``, constant velocity from its last two states. Each history length ``a = 1 ..
    H`` (``H``: every ``a >= H``) has its own calibration
    (:class:`sparc.conformal.AgentCalibrator`). Windows are the joint ones ``(batch, H, 4 + 2N)``
    of the runtime, slots of absent agents NaN; ``age: (batch, N)`` the states each slot's agent has
    been seen for (0: empty slot).
    """

    per_agent = True

    def __init__(self, model: AgentModelForecast):
        if not isinstance(model, AgentModelForecast):
            raise ConfigTypeError(f"model must forecast one agent at a time (history, horizon, dt and "
                                  f"predict_horizon(history, vehicles)); got {type(model).__name__}")
        self.model = model
        self.history, self.horizon, self.dt = model.history, model.horizon, model.dt
        self._still = ConstantVelocity(model.horizon, model.dt)

    @property
    def classes(self) -> int:
        """History lengths calibrated apart: ``1 .. H``."""
        return self.history

    def predict_agents(self, windows: np.ndarray, age: np.ndarray) -> np.ndarray:
        """``windows: (batch, H, 4 + 2N)``, ``age: (batch, N)`` -> ``(batch, N, k, 2)`` mean velocities
        (m/s), NaN for empty slots (``age = 0``)."""
        windows, age = np.asarray(windows), np.asarray(age)
        batch, history = len(windows), self.history
        agents = (windows.shape[2] - 4) // 2 if windows.ndim == 3 else -1
        if windows.ndim != 3 or windows.shape[1] != history or windows.shape[2] != 4 + 2 * agents or (
                age.shape != (batch, agents)):
            raise ShapeError(f"windows must be (batch, {history}, 4 + 2N) and age (batch, N); got {windows.shape} and "
                             f"{age.shape}")
        out = np.full((batch, agents, self.horizon, 2), np.nan)
        tracks = windows[:, :, 4:].reshape(batch, history, agents, 2).transpose(0, 2, 1, 3)  # (batch, N, H, 2)
        full = age >= history
        if full.any():
            rows = np.nonzero(full)
            vehicle = windows[rows[0], -1, None, :4].astype(np.float64)  # (S, 1, 4): the system's p and v
            out[full] = self.model.predict_horizon(tracks[full].astype(np.float64), vehicle)
        short = (age >= 2) & ~full
        if short.any():
            out[short] = self._still.predict_horizon(tracks[short][:, -2:].astype(np.float64))
        out[(age == 1) & ~full] = 0.0
        return out

    def predict_horizon(self, windows: np.ndarray) -> np.ndarray:
        """A fixed set of agents present from the window's first state on: ``(batch, H, F) -> (batch,
        N, k, 2)`` with every agent's full history (:meth:`predict_agents` at age ``H``)."""
        agents = (np.shape(windows)[2] - 4) // 2
        return self.predict_agents(windows, np.full((len(windows), agents), self.history))

    def predict(self, windows: np.ndarray) -> np.ndarray:
        return self.predict_horizon(windows)[:, :, 0]
