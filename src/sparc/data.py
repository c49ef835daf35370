"""Joint-trajectory data sets: collection under constant-speed vehicles, split by trajectory.

A :class:`TrajectoryDataset` holds whole episodes (never loose steps), so that training and
calibration sets are split by trajectory and the calibration scores stay exchangeable
(DESIGN 3.4).
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass

import numpy as np

from sparc._compiled import kernel
from sparc._io import read_checked, write_checked
from sparc._validation import check_positive, check_positive_int
from sparc.conformal import AgentResiduals
from sparc.control import ReferenceController
from sparc.errors import ConfigError, FileFormatError
from sparc.scenarios import Scenario
from sparc.simulation import Trajectories, simulate
from sparc.tracks import advance_ages

__all__ = ["TrajectoryDataset", "agent_ages", "agent_residuals", "agent_samples", "collect", "residual_rms",
           "residuals"]

DATASET_VERSION = 1
#: trajectories per piece where a pass over a split's windows need not hold them all at once
#: (:meth:`TrajectoryDataset.chunks`): at 9 agents and 15 steps, 400 MB of targets
CHUNK_TRAJECTORIES = 1000


@dataclass
class TrajectoryDataset:
    """Whole joint trajectories with the configs they were collected under."""

    trajectories: Trajectories
    dt: float
    scenario: dict
    agent: dict

    def __post_init__(self):
        self.dt = check_positive(self.dt, "TrajectoryDataset.dt")

    def __len__(self) -> int:
        return len(self.trajectories)

    @property
    def steps(self) -> int:
        return self.trajectories.control.shape[1]

    def windows(self, history: int) -> tuple[np.ndarray, np.ndarray]:
        """Predictor samples: windows ``(K, T, H, F)`` (float32) and next velocities ``(K, T, N, 2)``."""
        windows, targets = self.horizon_windows(history, 1)
        return windows, targets[..., 0, :]

    def horizon_windows(self, history: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """Windows ``(K, T - k + 1, H, F)`` and the mean velocities over the next ``j = 1..k`` steps,
        ``(Y_{t+j} - Y_t) / (j dt)``: ``(K, T - k + 1, N, k, 2)``."""
        horizon = check_positive_int(horizon, "horizon")
        if horizon > self.steps:
            raise ConfigError(f"horizon must be <= the trajectories' {self.steps} steps; got {horizon}")
        history = check_positive_int(history, "history")
        z, y = self.trajectories.joint_states(), self.trajectories.agent_position
        starts = self.steps - horizon + 1
        windows = np.empty((len(z), starts, history, z.shape[2]), np.float32)
        targets = np.empty((len(z), starts, y.shape[2], horizon, 2))
        _horizon_samples(z, y, float(self.dt), windows, targets)
        return windows, targets

    def chunks(self, size: int | None = None):
        """``(slice, dataset)`` of the trajectories in consecutive pieces of at most ``size``
        (default :data:`CHUNK_TRAJECTORIES`); an empty dataset is its one piece."""
        size = check_positive_int(CHUNK_TRAJECTORIES if size is None else size, "size")
        if not len(self):
            yield slice(0, 0), self
        for start in range(0, len(self), size):
            rows = slice(start, min(start + size, len(self)))
            yield rows, TrajectoryDataset(self.trajectories.take(rows), self.dt, self.scenario, self.agent)

    def split(self, sizes: dict[str, int], seed: int = 0) -> dict[str, "TrajectoryDataset"]:
        """Disjoint random subsets of whole trajectories, e.g. ``{"train": 900, "cal": 100}``."""
        total = sum(sizes.values())
        if any(check_positive_int(n, f"split size {k!r}") <= 0 for k, n in sizes.items()) or total > len(self):
            raise ConfigError(f"split sizes {sizes} need {total} trajectories; the dataset has {len(self)}")
        order = np.random.default_rng(seed).permutation(len(self))
        out, start = {}, 0
        for name, n in sizes.items():
            out[name] = TrajectoryDataset(self.trajectories.take(np.sort(order[start:start + n])),
                                          self.dt, self.scenario, self.agent)
            start += n
        return out

    def save(self, path) -> None:
        """Checksummed ``.npz`` with the configs as JSON, written atomically."""
        buf = io.BytesIO()
        fields = {f: getattr(self.trajectories, f) for f in Trajectories.__dataclass_fields__}
        meta = json.dumps({"dt": self.dt, "scenario": self.scenario, "agent": self.agent})
        np.savez_compressed(buf, meta=np.array(meta), **fields)
        write_checked(path, "dataset", DATASET_VERSION, buf.getvalue())

    @classmethod
    def load(cls, path) -> "TrajectoryDataset":
        payload = read_checked(path, "dataset", DATASET_VERSION)
        with np.load(io.BytesIO(payload), allow_pickle=False) as npz:
            try:
                meta = json.loads(str(npz["meta"]))
                traj = Trajectories(*(npz[f] for f in Trajectories.__dataclass_fields__))
            except KeyError as exc:
                raise FileFormatError(f"{path} lacks the dataset field {exc}") from None
        return cls(traj, meta["dt"], meta["scenario"], meta["agent"])


def collect(scenario: Scenario, trajectories: int, *, seed: int = 0, progress: bool = False,
            executor=None) -> TrajectoryDataset:
    """Roll out ``trajectories`` episodes with the vehicle at its constant reference speed.

    The speed is the scenario's draw (uniform in ``[speed_min, speed_max]`` for the crosswalk)
    and is held for the whole trajectory, as in the paper's data collection.
    """
    trajectories = check_positive_int(trajectories, "trajectories")
    result = simulate(scenario, ReferenceController(), episodes=trajectories, seed=seed,
                      record=trajectories, progress=progress, executor=executor)
    return TrajectoryDataset(result.trajectories, scenario.dt, scenario.to_dict(), scenario.agent.to_dict())


def residuals(predictor, dataset: TrajectoryDataset, *, one_step: bool = False) -> np.ndarray | AgentResiduals:
    """Prediction errors ``dY/dt - predictor(window)`` over whole trajectories: ``(K, T, N, 2)``,
    or for a :class:`sparc.prediction.HorizonPredictor` ``(K, T - k + 1, N, k, 2)`` (with
    ``one_step``: its one-step forecasts' errors at every step, ``(K, T, N, 2)``); zero at steps
    after an episode finished. For a per-agent predictor (agents that come and go), its
    :func:`agent_residuals`."""
    if getattr(predictor, "per_agent", False):
        return agent_residuals(predictor, dataset)
    horizon = None if one_step else getattr(predictor, "horizon", None)
    if horizon is None:
        windows, targets = dataset.windows(predictor.history)
        predict = predictor.predict
    else:
        windows, targets = dataset.horizon_windows(predictor.history, horizon)
        predict = predictor.predict_horizon
    k, t = windows.shape[:2]
    predicted = predict(windows.reshape(k * t, *windows.shape[2:]))
    del windows
    errors = np.subtract(targets, predicted.reshape(targets.shape), out=targets)  # in place: big horizons
    del predicted
    # steps after an episode finished count nothing: a zero error never raises a sup score
    errors[~dataset.trajectories.valid()[:, :t]] = 0.0
    return errors


def residual_rms(predictor, dataset: TrajectoryDataset, *, one_step: bool = False) -> np.ndarray:
    """``sqrt(mean(e^2))`` over trajectories, steps and agents of ``e = residuals(predictor, dataset,
    one_step=...)``: ``(2,)``, or ``(k, 2)`` for a :class:`sparc.prediction.HorizonPredictor`, the
    scales of :meth:`sparc.conformal.ConformalCalibrator.fit` to the bit, from the residuals of
    :meth:`TrajectoryDataset.chunks` (numpy sums leading axes row after row, so each piece's sum
    starts from the last's) without holding them all (4 GB for 10000 trajectories at 9 agents and
    15 steps)."""
    total, count = None, 0
    for _, part in dataset.chunks():
        errors = residuals(predictor, part, one_step=one_step)
        squares = np.square(errors, out=errors).reshape(-1, *errors.shape[3:])
        if total is not None:
            squares[0] += total
        total, count = np.add.reduce(squares, axis=0), count + len(squares)
    return np.sqrt(total / count)


@kernel
def _horizon_samples(z, y, dt, windows, targets):
    """:meth:`TrajectoryDataset.horizon_windows` into ``windows: (K, S, H, F)`` float32 and ``targets:
    (K, S, N, k, 2)``, for joint states ``z: (K, T+1, F)`` and agent positions ``y: (K, T+1, N, 2)``:
    window ``t`` holds ``z[max(t - H + 1 + i, 0)]``, ``i = 0..H-1`` (:func:`sparc.prediction.history_windows`),
    and ``targets[t, n, j - 1] = (y[t + j, n] - y[t, n]) / (j dt)``, the rounded operations of the
    numpy formulas; one pass, no float64 copy of the windows."""
    history, horizon = windows.shape[2], targets.shape[3]
    for k in range(windows.shape[0]):
        for t in range(windows.shape[1]):
            for i in range(history):
                source = max(t - history + 1 + i, 0)
                for f in range(windows.shape[3]):
                    windows[k, t, i, f] = np.float32(z[k, source, f])
            for n in range(targets.shape[2]):
                for j in range(1, horizon + 1):
                    for a in range(2):
                        targets[k, t, n, j - 1, a] = (y[k, t + j, n, a] - y[k, t, n, a]) / (j * dt)


def agent_ages(agent_position: np.ndarray) -> np.ndarray:
    """States each slot's agent has been seen for at every step, ``(K, T+1, N)`` (0: empty slot,
    NaN position), from ``agent_position: (K, T+1, N, 2)``: a slot present at consecutive steps
    holds one agent (:meth:`sparc.scenarios.Scenario.turnover`)."""
    present = np.isfinite(agent_position).all(axis=3)
    age = np.zeros(present.shape, np.int64)
    for t in range(present.shape[1]):
        age[:, t] = advance_ages(age[:, t - 1] if t else None, present[:, t])
    return age


def _agent_windows(dataset: TrajectoryDataset, history: int, horizon: int):
    """Windows ``(K, W, H, F)``, targets ``(K, W, N, k, 2)`` (NaN where the agent was not seen at every
    step up to ``t + j``, or after the episode finished) and ages ``(K, W, N)``, ``W = T - k + 1``."""
    windows, targets = dataset.horizon_windows(history, horizon)
    traj = dataset.trajectories
    age = agent_ages(traj.agent_position)
    starts = windows.shape[1]
    # the agent at t is still the same j steps on iff its age grew by j
    later = np.stack([age[:, j:j + starts] for j in range(1, horizon + 1)], axis=3)  # (K, W, N, k)
    same = later == age[:, :starts, :, None] + np.arange(1, horizon + 1)
    same &= (age[:, :starts] > 0)[..., None] & traj.valid()[:, :starts, None, None]
    targets[~same] = np.nan
    return windows, targets, age[:, :starts]


def agent_residuals(predictor, dataset: TrajectoryDataset) -> AgentResiduals:
    """Per-agent ``k``-step errors of a :class:`sparc.prediction.PerAgentPredictor` over whole
    trajectories whose agents come and go (:class:`sparc.conformal.AgentResiduals`): each agent
    forecast by the model for its history length at every window, its error NaN at horizons at
    which it was no longer seen."""
    windows, targets, age = _agent_windows(dataset, predictor.history, predictor.horizon)
    k, w = windows.shape[:2]
    predicted = predictor.predict_agents(windows.reshape(k * w, *windows.shape[2:]), age.reshape(k * w, -1))
    return AgentResiduals(targets - predicted.reshape(targets.shape), age)


def agent_samples(dataset: TrajectoryDataset, history: int, horizon: int):
    """Training samples of a per-agent forecaster: every agent seen for at least ``history``
    states and for the next ``horizon`` steps, ``(history (S, H, 2), vehicles (S, 1, 4), targets
    (S, k, 2))``, the vehicle row the system's ``(p, v)`` at the window's last step."""
    windows, targets, age = _agent_windows(dataset, history, horizon)
    keep = (age >= history) & np.isfinite(targets).all(axis=(3, 4))  # (K, W, N)
    episode, window, agent = np.nonzero(keep)
    chosen = windows[episode, window]  # (S, H, F)
    tracks = chosen[:, :, 4:].reshape(len(chosen), history, -1, 2)[np.arange(len(chosen)), :, agent]
    return (tracks.astype(np.float64), chosen[:, -1, None, :4].astype(np.float64),
            targets[episode, window, agent])
