import math
import re

import numpy as np
import pytest
import torch

from sparc.coupled import (
    CoupledConfig,
    CoupledPredictor,
    constant_velocity,
    fit_coupled,
    interaction_features,
    kalman_cv,
    nearest_distance,
)
from sparc.errors import ConfigError, ShapeError
from sparc.gating import choose_gates

DT = 0.1


def walkers(n=600, seed=0, vehicle_effect=0.8):
    """Pedestrians walking at 1.2 m/s along +x who, with a vehicle within ~3 m ahead, slow down over the next
    steps: targets ``(n, k, 2)`` from a known rule, histories ``(n, H, 2)``, one vehicle or none."""
    rng = np.random.default_rng(seed)
    h, k = 6, 5
    v0 = np.column_stack([rng.normal(1.2, 0.1, n), rng.normal(0, 0.05, n)])
    start = rng.uniform(-20, 20, (n, 2))
    history = start[:, None] + DT * np.arange(h)[None, :, None] * v0[:, None]
    gap = rng.uniform(1, 12, n)
    present = rng.random(n) < 0.8
    vehicles = np.full((n, 2, 4), np.nan)
    vehicles[present, 0, :2] = history[present, -1] + np.column_stack([gap[present], np.zeros(present.sum())])
    vehicles[present, 0, 2:] = [0.0, 3.0]
    slow = np.where(present, vehicle_effect * np.exp(-gap / 3), 0.0)
    targets = np.repeat((v0 * (1 - slow[:, None]))[:, None], k, axis=1)
    return history, vehicles, targets


def test_untrained_model_is_constant_velocity():
    history, vehicles, _ = walkers(50)
    model = CoupledPredictor(history=6, horizon=5, dt=DT)
    np.testing.assert_allclose(model.predict_horizon(history, vehicles), constant_velocity(history, 5, DT), atol=1e-5)


def test_kalman_filter_is_exact_on_constant_velocity_and_smooths_noise():
    rng = np.random.default_rng(1)
    v = rng.normal(0, 1, (200, 2))
    clean = DT * np.arange(12)[None, :, None] * v[:, None]
    np.testing.assert_allclose(kalman_cv(clean, 3, DT)[:, 2], v, atol=1e-9)
    noisy = clean + rng.normal(0, 0.02, clean.shape)
    err_kf = np.mean((kalman_cv(noisy, 1, DT, accel_std=0.1, position_std=0.02)[:, 0] - v) ** 2)
    err_cv = np.mean((constant_velocity(noisy, 1, DT)[:, 0] - v) ** 2)
    assert err_kf < 0.2 * err_cv


def test_interaction_features_do_not_depend_on_the_scene_frame():
    history, vehicles, _ = walkers(40, seed=2)
    theta, shift = 0.7, np.array([30.0, -12.0])
    rot = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    moved = vehicles.copy()
    moved[..., :2] = vehicles[..., :2] @ rot.T + shift
    moved[..., 2:] = vehicles[..., 2:] @ rot.T
    f, w = interaction_features(history, vehicles, DT)
    g, u = interaction_features(history @ rot.T + shift, moved, DT)
    np.testing.assert_allclose(f, g, atol=1e-9)
    np.testing.assert_allclose(w, u, atol=1e-12)
    assert np.all(w[:, 1] == 0) and np.all(f[:, 1] == 0)  # the absent second vehicle
    assert np.isinf(nearest_distance(history, np.full((40, 1, 4), np.nan))).all()


def test_coupled_model_learns_the_vehicle_effect_and_the_vehicle_free_model_cannot():
    train, val, test = walkers(1500, 0), walkers(400, 1), walkers(600, 2)
    cfg = CoupledConfig(max_epochs=40, patience=10, hidden=(16, 16))
    free, _ = fit_coupled(*train, val, dt=DT, config=cfg.__class__(vehicle=False, max_epochs=40, hidden=(16, 16)))
    coupled, report = fit_coupled(*train, val, dt=DT, config=cfg)
    choice = coupled.choose_gate(*val, free)
    assert report.val_loss[0] > min(report.val_loss) and min(choice["d_star"]) > 0
    mse = lambda m: np.mean((m.predict_horizon(*test[:2]) - test[2]) ** 2)  # noqa: E731
    cv = np.mean((constant_velocity(test[0], 5, DT) - test[2]) ** 2)
    assert mse(coupled) < 0.3 * mse(free) and mse(free) < 1.05 * cv


def test_errors_name_the_shapes():
    model = CoupledPredictor(history=6, horizon=5, dt=DT)
    with pytest.raises(ShapeError, match=re.escape("history must have shape (S, H, 2) with H >= 2; got (3, 6)")):
        model.predict_horizon(np.zeros((3, 6)))
    with pytest.raises(ShapeError, match=re.escape("vehicles must have shape (3, M, 4); got (3, 2)")):
        model.predict_horizon(np.zeros((3, 6, 2)), np.zeros((3, 2)))
    with pytest.raises(ShapeError, match=re.escape("history must have shape (S, 6, 2); got (3, 4, 2)")):
        model.predict_horizon(np.zeros((3, 4, 2)))
    with pytest.raises(ConfigError, match=re.escape("CoupledConfig.gates must be distances >= 0 (inf allowed) "
                                                    "including 0")):
        CoupledConfig(gates=(-1.0,))


def test_fallback_is_exactly_the_vehicle_free_forecast_beyond_d_star_per_horizon():
    train, val, test = walkers(400, 0), walkers(100, 1), walkers(200, 2)
    free, _ = fit_coupled(*train, val, dt=DT, config=CoupledConfig(vehicle=False, max_epochs=3, hidden=(8,)))
    coupled, _ = fit_coupled(*train, val, dt=DT, config=CoupledConfig(max_epochs=3, hidden=(8,)))
    own = coupled.predict_horizon(*test[:2])  # no fallback set: the vehicle term everywhere
    theirs = free.predict_horizon(*test[:2])
    coupled.set_gate([0.0, math.inf, 5.0, 5.0, math.inf], free)
    mixed = coupled.predict_horizon(*test[:2])
    near = nearest_distance(*test[:2])
    np.testing.assert_array_equal(mixed[:, 0], theirs[:, 0])
    none = ~np.isfinite(near)  # no vehicle: the vehicle-free model at every horizon
    assert none.any() and np.array_equal(mixed[none], theirs[none])
    np.testing.assert_array_equal(mixed[~none, 1], own[~none, 1])
    within = near <= 5.0
    np.testing.assert_array_equal(mixed[within, 2:4], own[within, 2:4])
    np.testing.assert_array_equal(mixed[~within, 2:4], theirs[~within, 2:4])
    assert not np.allclose(own[:, 0], theirs[:, 0])
    with pytest.raises(ValueError, match=re.escape("d_star must be distances >= 0 (inf allowed), one per horizon")):
        coupled.set_gate([-1.0] * 5, free)


def test_choose_gates_pooled_and_every_set_rules():
    """Gate 5 m wins pooled (one large held-out set gains) but loses on the small second set: ``pooled`` takes it,
    ``every_set`` falls back to 0 (the vehicle-free model); equal errors go to the smaller distance."""
    gates = [0.0, 5.0, math.inf]
    counts = np.array([100, 20])
    mse = np.array([[[1.0, 1.0], [0.8, 1.0], [0.9, 1.0]],   # set 0: gate 5 better at j=1, all equal at j=2
                    [[1.0, 1.0], [1.1, 1.0], [1.2, 1.0]]])  # set 1: the vehicle term hurts at j=1
    sse = mse * counts[:, None, None]
    assert choose_gates(sse, counts, gates)["d_star"] == [5.0, 0.0]
    assert choose_gates(sse, counts, gates, rule="every_set")["d_star"] == [0.0, 0.0]
    with pytest.raises(ValueError, match=re.escape("unknown gate rule 'best'; choose one of 'pooled', 'every_set'")):
        choose_gates(sse, counts, gates, rule="best")
    with pytest.raises(ValueError, match=re.escape("gates must include 0 (the vehicle-free model); got [5.0, inf]")):
        choose_gates(sse[:, 1:], counts, gates[1:])
    with pytest.raises(ShapeError, match=re.escape("sse must have shape (T, G, k) = (2, 3, k); got (3, 2)")):
        choose_gates(sse[0], counts, gates)


def test_per_agent_predictor_reads_the_runtime_windows():
    """On joint windows (p, v, Y_1..Y_N) it gives each agent's forecast from its own history with the
    controlled vehicle as context: an untrained model is constant velocity, a trained one equals the
    model on the same histories; agents seen for fewer states get the short-history models."""
    from sparc.prediction import HistoryBuffer, PerAgentPredictor, joint_state

    rng = np.random.default_rng(0)
    model = CoupledPredictor(history=4, horizon=3, dt=DT)
    joint = PerAgentPredictor(model)
    buffer = HistoryBuffer(4)
    for _ in range(4):
        windows = buffer.push(joint_state(rng.normal(size=(5, 2)), rng.normal(size=(5, 2)), rng.normal(size=(5, 2, 2))))
    y = windows[:, :, 4:].reshape(5, 4, 2, 2).astype(np.float64)
    cv = (y[:, -1] - y[:, -2]) / DT  # (5, 2 agents, 2)
    np.testing.assert_allclose(joint.predict_horizon(windows), np.repeat(cv[:, :, None], 3, axis=2), atol=1e-5)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0, 0.1)
    vehicles = np.repeat(windows[:, -1, None, :4].astype(np.float64), 2, axis=0)
    direct = model.predict_horizon(y.transpose(0, 2, 1, 3).reshape(10, 4, 2), vehicles).reshape(5, 2, 3, 2)
    np.testing.assert_allclose(joint.predict_horizon(windows), direct, rtol=1e-6)
    np.testing.assert_array_equal(joint.predict(windows), joint.predict_horizon(windows)[:, :, 0])
    short = joint.predict_agents(windows, np.array([[1, 2]] * 5))  # standing still; constant velocity
    np.testing.assert_array_equal(short[:, 0], 0.0)
    np.testing.assert_allclose(short[:, 1], np.repeat(cv[:, 1, None], 3, axis=1), rtol=1e-6)
    assert np.isnan(joint.predict_agents(windows, np.array([[0, 4]] * 5))[:, 0]).all()  # an empty slot
    with pytest.raises(ShapeError, match=re.escape("windows must be (batch, 4, 4 + 2N) and age (batch, N); got "
                                                   "(5, 4, 6) and (5, 2)")):
        joint.predict_agents(np.zeros((5, 4, 6)), np.ones((5, 2), int))


def test_per_agent_predictor_drives_the_runtime():
    from sparc.control import SPARCController
    from sparc.models import RoadVehicle1D
    from sparc.prediction import PerAgentPredictor
    from sparc.runtime import Runtime
    from sparc.safety import PathFilter

    system = RoadVehicle1D(lane_y=0.0)
    joint = PerAgentPredictor(CoupledPredictor(history=4, horizon=5, dt=DT))
    runtime = Runtime(system, SPARCController(joint, np.full((4, 5, 2), 0.2), PathFilter(system=system, d_safe=1.0),
                                              DT))
    runtime.reset()
    u, step = runtime.act([0.0], [[8.0, 0.0]], [15.0], ids=["person"])  # standing on the road 8 m ahead
    assert step.feasible and u[0] < 15.0
