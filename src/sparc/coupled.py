"""Forecasts of a pedestrian's next ``k`` steps from its own history and every vehicle near it.

All forecasters map a pedestrian history ``Y: (S, H, 2)`` (m, ``Y[:, -1] = Y_t``) and the vehicles
present at ``t``, ``vehicles: (S, M, 4)`` rows ``(x, y, v_x, v_y)`` (m, m/s; NaN rows absent), to
mean velocities ``v_hat: (S, k, 2)`` over the next ``j = 1..k`` steps, ``v_j = (Y_{t+j} - Y_t) / (j dt)``
(the convention of :class:`sparc.prediction.HorizonPredictor`).

* :func:`constant_velocity`: ``v_hat_j = v_cv = (Y_t - Y_{t-1}) / dt``.
* :func:`kalman_cv`: a constant-velocity Kalman filter run along the window, ``v_hat_j`` its velocity.
* :class:`CoupledPredictor`: a learned correction to constant velocity,

  ``v_hat_j = v_cv + R^T [ b(u)_j + sum_m w(d_m) psi(f_m)_j ]`` where ``d_min <= d_star_j``,

  in the pedestrian's own frame ``R`` (rotation taking the window's mean velocity to the x axis),
  with ``u: (2(H-1),)`` the rotated step velocities of the window, ``b`` an MLP on them (the
  pedestrian's own history), ``f_m`` the scene-invariant interaction features of vehicle ``m``
  (:func:`interaction_features`), ``psi`` an MLP shared by the vehicles, pooled by a sum gated by
  nearness ``w(d) = exp(-d / ell)``, and the fallback rule per horizon ``j``: where the nearest
  vehicle is farther than ``d_star_j`` (or none is present) the forecast ``v_hat_j`` is the separately trained
  vehicle-free model's, exactly (``d_star_j = 0``: the vehicle-free model at that horizon;
  ``d_star_j`` chosen on held-out data by :func:`sparc.gating.choose_gates`, e.g. held-out scenario types, and
  set by :meth:`CoupledPredictor.set_gate`). The last layers start at zero, so an untrained model
  *is* constant velocity. Trained by :func:`fit_coupled` (AdamW with weight decay, early stopping
  on held-out clips). ``vehicle=False`` leaves out the vehicle term: the vehicle-free model.

PyTorch is imported here only, the module that holds these MLPs.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from sparc._validation import check_positive, check_positive_int
from sparc.errors import ConfigError, ShapeError
from sparc.gating import choose_gates
from sparc.prediction import ConstantVelocity

__all__ = ["INTERACTION_FEATURES", "constant_velocity", "kalman_cv", "ego_rotation", "interaction_features",
           "nearest_distance", "CoupledConfig", "CoupledPredictor", "FitReport", "fit_coupled", "fit_gated"]

#: Names of the per-vehicle features ``f_m`` (fixed scalings, no fitted statistics).
INTERACTION_FEATURES = ("distance/10m", "time_to_closest/tau_max", "closest_distance/10m", "w*direction_x",
                        "w*direction_y", "w*relative_velocity_x/5", "w*relative_velocity_y/5", "vehicle_speed/5")


def _check(history: np.ndarray, vehicles: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    history = np.asarray(history, dtype=np.float64)
    if history.ndim != 3 or history.shape[1] < 2 or history.shape[2] != 2:
        raise ShapeError(f"history must have shape (S, H, 2) with H >= 2; got {history.shape}")
    if vehicles is None:
        vehicles = np.full((len(history), 0, 4), np.nan)
    vehicles = np.asarray(vehicles, dtype=np.float64)
    if vehicles.ndim != 3 or vehicles.shape[0] != len(history) or vehicles.shape[2] != 4:
        raise ShapeError(f"vehicles must have shape ({len(history)}, M, 4); got {vehicles.shape}")
    return history, vehicles


def constant_velocity(history: np.ndarray, horizon: int, dt: float) -> np.ndarray:
    """``v_hat_j = (Y_t - Y_{t-1}) / dt`` for ``j = 1..k``: ``(S, H, 2) -> (S, k, 2)``
    (:class:`sparc.prediction.ConstantVelocity`)."""
    return ConstantVelocity(horizon, dt).predict_horizon(history)


def kalman_cv(history: np.ndarray, horizon: int, dt: float, *, accel_std: float = 1.0,
              position_std: float = 0.05) -> np.ndarray:
    """Constant-velocity Kalman filter along the window, forecast ``v_hat_j = v_{t|t}``: ``(S, H, 2) -> (S, k, 2)``.

    Per axis, state ``(y, v)``, ``x_{i+1} = [[1, dt], [0, 1]] x_i + w_i`` with white-acceleration
    noise ``Q = a^2 [[dt^4/4, dt^3/2], [dt^3/2, dt^2]]`` (``a = accel_std``, m/s^2), measurement
    ``y_i + N(0, position_std^2)``, started at ``(Y_{t-H+1}, (Y_{t-H+2} - Y_{t-H+1}) / dt)`` with
    covariance ``diag(r^2, 2 r^2 / dt^2)``. The gains do not depend on the data, so the filter is
    one linear map of the window, the same for every sample.
    """
    history, _ = _check(history, None)
    a, r = check_positive(accel_std, "accel_std"), check_positive(position_std, "position_std")
    dt = check_positive(dt, "dt")
    f = np.array([[1.0, dt], [0.0, 1.0]])
    q = a * a * np.array([[dt ** 4 / 4, dt ** 3 / 2], [dt ** 3 / 2, dt ** 2]])
    x = np.stack([history[:, 0], (history[:, 1] - history[:, 0]) / dt], axis=1)  # (S, 2 state, 2 axes)
    p = np.diag([r * r, 2 * r * r / dt ** 2])
    for i in range(1, history.shape[1]):
        x = np.einsum("ab,sbc->sac", f, x)
        p = f @ p @ f.T + q
        gain = p[:, 0] / (p[0, 0] + r * r)
        x = x + gain[None, :, None] * (history[:, i] - x[:, 0])[:, None, :]
        p = p - np.outer(gain, p[0])
    return np.repeat(x[:, 1][:, None], check_positive_int(horizon, "horizon"), axis=1)


def ego_rotation(history: np.ndarray) -> np.ndarray:
    """``R: (S, 2, 2)`` rotating the window's mean velocity ``Y_t - Y_{t-H+1}`` onto the x axis (identity at rest)."""
    d = history[:, -1] - history[:, 0]
    theta = np.arctan2(d[:, 1], d[:, 0])
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], axis=1)


def nearest_distance(history: np.ndarray, vehicles: np.ndarray) -> np.ndarray:
    """Centre-to-centre distance from ``Y_t`` to the nearest present vehicle, ``inf`` if none: ``(S,)`` m."""
    history, vehicles = _check(history, vehicles)
    d = np.linalg.norm(vehicles[:, :, :2] - history[:, -1, None], axis=-1)
    return np.min(np.where(np.isfinite(d), d, np.inf), axis=1, initial=np.inf)


def interaction_features(history: np.ndarray, vehicles: np.ndarray, dt: float, *, length_scale: float = 5.0,
                         tau_max: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """Scene-invariant features ``f: (S, M, 8)`` (:data:`INTERACTION_FEATURES`) and nearness weights ``w: (S, M)``.

    In the pedestrian's frame ``R`` (:func:`ego_rotation`): ``r = R (p_m - Y_t)``, ``d = |r|``,
    relative velocity ``u = R (v_m - v_cv)``, time of closest approach under constant velocity
    ``tau = clip(-r . u / |u|^2, 0, tau_max)``, its distance ``|r + tau u|``, vehicle speed ``|v_m|``
    and ``w = exp(-d / ell)``. Nothing depends on absolute positions or headings; absent vehicles
    have ``f = 0`` and ``w = 0``.
    """
    history, vehicles = _check(history, vehicles)
    rot = ego_rotation(history)
    v_cv = (history[:, -1] - history[:, -2]) / check_positive(dt, "dt")
    present = np.isfinite(vehicles).all(axis=-1)
    veh = np.where(present[..., None], vehicles, 0.0)
    r = np.einsum("sab,smb->sma", rot, veh[..., :2] - history[:, -1, None])
    u = np.einsum("sab,smb->sma", rot, veh[..., 2:4] - v_cv[:, None])
    d = np.linalg.norm(r, axis=-1)
    tau = np.clip(-np.sum(r * u, -1) / np.maximum(np.sum(u * u, -1), 1e-9), 0.0, tau_max)
    closest = np.linalg.norm(r + tau[..., None] * u, axis=-1)
    w = np.where(present, np.exp(-d / length_scale), 0.0)
    direction = r / np.maximum(d, 1e-6)[..., None]
    f = np.concatenate([(d / 10)[..., None], (tau / tau_max)[..., None], (closest / 10)[..., None],
                        w[..., None] * direction, w[..., None] * u / 5,
                        (np.linalg.norm(veh[..., 2:4], axis=-1) / 5)[..., None]], axis=-1)
    return np.where(present[..., None], f, 0.0), w


def _mlp(inputs: int, hidden: tuple[int, ...], outputs: int) -> nn.Sequential:
    layers, width = [], inputs
    for h in hidden:
        layers += [nn.Linear(width, h), nn.Tanh()]
        width = h
    last = nn.Linear(width, outputs)
    nn.init.zeros_(last.weight)
    nn.init.zeros_(last.bias)
    return nn.Sequential(*layers, last)


@dataclass(frozen=True, kw_only=True)
class CoupledConfig:
    """Architecture and training of :class:`CoupledPredictor`.

    ``vehicle``: include the vehicle term (False: the vehicle-free model). ``length_scale``: ``ell``
    of ``w(d)`` (m). ``weight_decay``: AdamW's decoupled decay. ``patience``: epochs without a
    better held-out loss before stopping; the best epoch's weights are kept. ``gates``: the
    candidate fallback distances ``d_star_j`` (m; ``0`` = never use the vehicle, ``inf`` = always; 0 required).
    """

    vehicle: bool = True
    hidden: tuple[int, ...] = (32, 32)
    length_scale: float = 5.0
    lr: float = 3e-3
    weight_decay: float = 1e-2
    batch_size: int = 256
    max_epochs: int = 60
    patience: int = 8
    gates: tuple[float, ...] = (0.0, 3.0, 5.0, 10.0, math.inf)
    seed: int = 0

    def __post_init__(self):
        for name in ("batch_size", "max_epochs", "patience"):
            check_positive_int(getattr(self, name), f"CoupledConfig.{name}")
        for name in ("length_scale", "lr"):
            check_positive(getattr(self, name), f"CoupledConfig.{name}")
        check_positive(self.weight_decay, "CoupledConfig.weight_decay", allow_zero=True)
        if not self.gates or any(not g >= 0 for g in self.gates) or 0 not in self.gates:
            raise ConfigError(f"CoupledConfig.gates must be distances >= 0 (inf allowed) including 0, the "
                              f"vehicle-free model; got {self.gates!r}")


class CoupledPredictor(nn.Module):
    """``v_hat_j = v_cv + R^T [b(u)_j + sum_m w(d_m) psi(f_m)_j]`` where ``d_min <= d_star_j``, else the
    fallback's ``v_hat_j`` (module docstring); ``(S, k, 2)``."""

    def __init__(self, *, history: int, horizon: int, dt: float, config: CoupledConfig = CoupledConfig()):
        super().__init__()
        self.history = check_positive_int(history, "history", minimum=2)
        self.horizon = check_positive_int(horizon, "horizon")
        self.dt = check_positive(dt, "dt")
        self.config = config
        self.gate = np.full(self.horizon, math.inf)
        self.fallback: CoupledPredictor | None = None
        with torch.random.fork_rng():
            torch.manual_seed(config.seed)
            self.base = _mlp(2 * (self.history - 1), config.hidden, 2 * self.horizon)
            self.interaction = _mlp(len(INTERACTION_FEATURES), config.hidden, 2 * self.horizon)

    def _inputs(self, history, vehicles):
        history, vehicles = _check(history, vehicles)
        if history.shape[1] != self.history:
            raise ShapeError(f"history must have shape (S, {self.history}, 2); got {history.shape}")
        rot = ego_rotation(history)
        u = np.einsum("sab,shb->sha", rot, np.diff(history, axis=1) / self.dt).reshape(len(history), -1)
        f, w = interaction_features(history, vehicles, self.dt, length_scale=self.config.length_scale)
        as_t = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
        return (as_t(u), as_t(f), as_t(w), as_t(rot), as_t(history[:, -1] - history[:, -2]) / self.dt,
                nearest_distance(history, vehicles))

    def forward(self, u, f, w, rot, v_cv):
        """Tensors from :meth:`_inputs` -> ``(S, k, 2)`` velocities, the vehicle term everywhere."""
        s = len(u)
        correction = self.base(u).reshape(s, self.horizon, 2)
        if self.config.vehicle:
            correction = correction + (w[..., None] * self.interaction(f)).sum(dim=1).reshape(s, self.horizon, 2)
        return v_cv[:, None, :] + torch.einsum("sba,skb->ska", rot, correction)

    def predict_horizon(self, history: np.ndarray, vehicles: np.ndarray | None = None) -> np.ndarray:
        """``history: (S, H, 2)``, ``vehicles: (S, M, 4)`` -> ``(S, k, 2)`` mean velocities (m/s).

        Where a fallback is set (:meth:`set_gate`) and the nearest vehicle is farther than
        ``d_star_j`` (:attr:`gate`, ``(k,)``) or none is present, ``v_hat_j`` is the fallback's
        forecast, exactly."""
        u, f, w, rot, v_cv, nearest = self._inputs(history, vehicles)
        with torch.no_grad():
            out = self(u, f, w, rot, v_cv).numpy().astype(np.float64)
        if self.fallback is not None:
            far = (nearest[:, None] > self.gate[None, :]) | ~np.isfinite(nearest)[:, None]  # (S, k)
            rows = far.any(axis=1)
            if rows.any():
                theirs = self.fallback.predict_horizon(np.asarray(history)[rows], np.asarray(vehicles)[rows])
                out[rows] = np.where(far[rows, :, None], theirs, out[rows])
        return out

    def set_gate(self, d_star, fallback: "CoupledPredictor") -> "CoupledPredictor":
        """Use ``fallback`` (the vehicle-free model) at horizon ``j`` beyond ``d_star[j]`` m:
        ``d_star: (k,)`` or scalar."""
        d_star = np.broadcast_to(np.asarray(d_star, dtype=float), (self.horizon,)).copy()
        if not np.all(d_star >= 0):
            raise ConfigError(f"d_star must be distances >= 0 (inf allowed), one per horizon; got {d_star}")
        if not isinstance(fallback, CoupledPredictor) or fallback.horizon != self.horizon:
            raise ConfigError(f"fallback must be a CoupledPredictor of horizon {self.horizon}; got {fallback!r}")
        self.gate, self.fallback = d_star, fallback
        return self

    def gate_errors(self, history, vehicles, targets, fallback: "CoupledPredictor") -> np.ndarray:
        """Summed squared displacement errors ``sum_s |j dt (v_hat_j - v_j)|^2`` of every candidate
        ``d_star`` of ``config.gates`` (sorted) at every horizon: ``(G, k)`` m^2, on ``history: (S, H, 2)``,
        ``vehicles: (S, M, 4)``, ``targets: (S, k, 2)``; the gate of ``self`` is ignored."""
        near = nearest_distance(history, vehicles)
        saved, self.fallback = self.fallback, None
        try:
            mine = self.predict_horizon(history, vehicles)
        finally:
            self.fallback = saved
        theirs = fallback.predict_horizon(history, vehicles)
        j = self.dt * np.arange(1, self.horizon + 1)[None, :, None]
        sq_mine = np.sum((j * (mine - targets)) ** 2, axis=-1)  # (S, k)
        sq_theirs = np.sum((j * (theirs - targets)) ** 2, axis=-1)
        return np.stack([np.where(((near <= g) & np.isfinite(near))[:, None], sq_mine, sq_theirs).sum(axis=0)
                         for g in sorted(self.config.gates)])

    def choose_gate(self, history, vehicles, targets, fallback: "CoupledPredictor") -> dict:
        """Set ``d_star_j`` by :func:`sparc.gating.choose_gates` on one held-out set (:meth:`gate_errors`) and
        ``fallback`` beyond it. Returns the choice and every candidate's MSE."""
        sse = self.gate_errors(history, vehicles, targets, fallback)
        choice = choose_gates(sse[None], np.array([len(targets)]), sorted(self.config.gates))
        self.set_gate(choice["d_star"], fallback)
        return choice

    def state(self) -> tuple[dict, dict]:
        r"""``(architecture, weights)`` of this model and its fallback, for a saved fit: JSON-ready
        settings (history, horizon, dt, config, gate) and the tensors' ``state_dict``\ s."""
        def settings(m):
            return {"history": m.history, "horizon": m.horizon, "dt": m.dt,
                    "config": {**dataclasses.asdict(m.config), "hidden": list(m.config.hidden),
                               "gates": [float(g) for g in m.config.gates]}}
        meta = {**settings(self), "gate": self.gate.tolist(),
                "fallback": None if self.fallback is None else settings(self.fallback)}
        return meta, self.state_dict()  # the fallback, a submodule, included

    @classmethod
    def from_state(cls, meta: dict, weights: dict) -> "CoupledPredictor":
        """Inverse of :meth:`state`."""
        def build(m):
            config = CoupledConfig(**{**m["config"], "hidden": tuple(m["config"]["hidden"]),
                                      "gates": tuple(m["config"]["gates"])})
            return cls(history=m["history"], horizon=m["horizon"], dt=m["dt"], config=config)
        model = build(meta)
        if meta["fallback"] is not None:
            model.set_gate(np.asarray(meta["gate"], dtype=float), build(meta["fallback"]))
        model.load_state_dict(weights)
        return model.eval()


@dataclass(frozen=True)
class FitReport:
    """Per-epoch training and held-out loss (displacement MSE, m^2), the epoch kept, wall time."""

    train_loss: list
    val_loss: list
    best_epoch: int
    seconds: float
    samples: int

    def to_dict(self) -> dict:
        return {"train_loss": self.train_loss, "val_loss": self.val_loss, "best_epoch": self.best_epoch,
                "seconds": self.seconds, "samples": self.samples}


def fit_coupled(history, vehicles, targets, val: tuple, *, dt: float, config: CoupledConfig = CoupledConfig()
                ) -> tuple[CoupledPredictor, FitReport]:
    """Train on ``history: (S, H, 2)``, ``vehicles: (S, M, 4)``, ``targets: (S, k, 2)``; stop early on
    ``val = (history, vehicles, targets)`` of held-out clips.

    Loss: the mean over samples and horizons of the squared displacement error
    ``|j dt (v_hat_j - v_j)|^2`` (m^2), the quantity ADE averages.
    """
    targets = np.asarray(targets, dtype=np.float64)
    if targets.ndim != 3 or targets.shape[0] != len(history) or targets.shape[2] != 2:
        raise ShapeError(f"targets must have shape ({len(history)}, k, 2); got {targets.shape}")
    model = CoupledPredictor(history=np.shape(history)[1], horizon=targets.shape[1], dt=dt, config=config)
    j = torch.as_tensor(dt * np.arange(1, targets.shape[1] + 1), dtype=torch.float32)[None, :, None]
    train = model._inputs(history, vehicles)
    held = model._inputs(val[0], val[1])
    t_train = torch.as_tensor(targets, dtype=torch.float32)
    t_held = torch.as_tensor(val[2], dtype=torch.float32)
    loss = lambda out, t: torch.mean(torch.sum((j * (out - t)) ** 2, dim=-1))  # noqa: E731
    optim = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    generator = torch.Generator().manual_seed(config.seed)
    n = len(t_train)
    best, best_state, best_epoch, curve, val_curve = math.inf, copy.deepcopy(model.state_dict()), 0, [], []
    start = time.perf_counter()
    with torch.no_grad():
        best = float(loss(model(*held[:5]), t_held))  # epoch 0: constant velocity
    val_curve.append(best)
    for epoch in range(1, config.max_epochs + 1):
        model.train()
        order = torch.randperm(n, generator=generator)
        total = 0.0
        for i in range(0, n, config.batch_size):
            b = order[i:i + config.batch_size]
            optim.zero_grad(set_to_none=True)
            value = loss(model(*(a[b] for a in train[:5])), t_train[b])
            value.backward()
            optim.step()
            total += float(value.detach()) * len(b)
        curve.append(total / n)
        model.eval()
        with torch.no_grad():
            val_curve.append(float(loss(model(*held[:5]), t_held)))
        if val_curve[-1] < best:
            best, best_state, best_epoch = val_curve[-1], copy.deepcopy(model.state_dict()), epoch
        elif epoch - best_epoch >= config.patience:
            break
    model.load_state_dict(best_state)
    model.eval()
    return model, FitReport(curve, val_curve, best_epoch, time.perf_counter() - start, n)


def fit_gated(train: tuple, val: tuple, *, dt: float, config: CoupledConfig = CoupledConfig()
              ) -> tuple[CoupledPredictor, dict]:
    """The coupled model with its vehicle-free fallback: both trained on ``train = (history, vehicles,
    targets)`` with early stopping on ``val`` (held-out trajectories), the fallback distances
    ``d_star_j`` chosen on ``val`` (:meth:`CoupledPredictor.choose_gate`). Returns the gated model
    and the two fits' reports with the gate choice. Where no training sample has a vehicle
    present (ETH/UCY, a recording without one), the vehicle-free model alone: a coupled model
    trained on none would meet a vehicle with untrained weights."""
    free, free_report = fit_coupled(*train, val, dt=dt, config=dataclasses.replace(config, vehicle=False))
    if not np.isfinite(np.asarray(train[1], dtype=float)).all(axis=-1).any():
        return free, {"vehicle_free": free_report.to_dict(), "gate": None}
    model, report = fit_coupled(*train, val, dt=dt, config=dataclasses.replace(config, vehicle=True))
    choice = model.choose_gate(*val, fallback=free)
    return model, {"coupled": report.to_dict(), "vehicle_free": free_report.to_dict(),
                   "gate": {k: np.asarray(v).tolist() for k, v in choice.items()}}
