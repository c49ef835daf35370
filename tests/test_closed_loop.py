"""Closed-loop calibration: the fixed-point iteration on maps with a known answer, weighted quantiles,
the pipeline's step and its errors."""

import re

import numpy as np
import pytest

from sparc.closed_loop import ClosedLoopConfig, iterate, quantile_spread, recalibrate, score_distance
from sparc.conformal import ConformalCalibrator, HorizonCalibrator, conformal_quantile, weighted_conformal_quantile
from sparc.control import ReferenceController
from sparc.errors import ConfigError

ALPHA = 0.2
BASE = np.linspace(0.01, 1.2, 199)
BASE = BASE / conformal_quantile(BASE, ALPHA)  # its conformal quantile is exactly 1


def _calibrator(q: float) -> ConformalCalibrator:
    """A joint calibrator (scales 1) whose radius at ALPHA is exactly (q, q)."""
    cal = ConformalCalibrator("joint")
    cal.scales = np.ones(2)
    cal.scores = q * BASE
    return cal


def _map(f):
    return lambda radius: _calibrator(f(float(radius[0])))


def test_a_contraction_converges_to_its_known_fixed_point():
    out = iterate(_calibrator(1.0), ALPHA, _map(lambda r: 3.0 - 0.5 * r), tol=1e-4, update="plain", max_iterations=30)
    assert out.converged and not out.cycle
    np.testing.assert_allclose(out.radius, [2.0, 2.0], rtol=1e-3)
    assert out.changes[-1] <= 1e-4 and out.iterations == len(out.radii)


def test_plain_iteration_detects_a_2_cycle_and_returns_its_larger_radius():
    """T(R) = 4 - R: plain iteration from 1 alternates 1 -> 3 -> 1; the result is the larger, 3,
    whose own closed-loop quantile T(3) = 1 is below it (conservative)."""
    out = iterate(_calibrator(1.0), ALPHA, _map(lambda r: 4.0 - r), tol=1e-6, update="plain", max_iterations=10)
    assert out.cycle and not out.converged and out.iterations == 2
    np.testing.assert_allclose(out.radius, [3.0, 3.0])


def test_damping_turns_the_2_cycle_into_convergence_to_the_fixed_point():
    out = iterate(_calibrator(1.0), ALPHA, _map(lambda r: 4.0 - r), tol=1e-6, update="damped", beta=0.5)
    assert out.converged and out.iterations == 2
    np.testing.assert_allclose(out.radius, [2.0, 2.0])


def test_damping_takes_an_infinite_radius_as_is_and_never_makes_nan():
    """Too few closed-loop scores give an infinite quantile; damping toward or away from it
    (``inf + beta (R - inf)``) was NaN, which the controller then refused."""
    few = ConformalCalibrator("joint")
    few.scales, few.scores = np.ones(2), np.ones(3)  # the 4th smallest of 3 scores: an infinite radius
    assert np.all(few.radius(ALPHA) == np.inf)
    out = iterate(_calibrator(1.0), ALPHA, lambda r: few if r[0] < 10 else _calibrator(2.0), tol=1e-6,
                  update="damped", max_iterations=4)
    assert [float(r[0]) for r in out.radii] == [1.0, np.inf, 2.0, np.inf]
    assert not out.converged and np.all(out.radius == np.inf)


def test_the_iteration_cap_returns_the_larger_of_the_last_radius_and_its_image():
    out = iterate(_calibrator(1.0), ALPHA, _map(lambda r: 3.0 - 0.9 * r), tol=1e-9, update="plain", max_iterations=3)
    assert not out.converged and not out.cycle and out.iterations == 3
    assert np.all(out.radius == np.maximum(out.radii[-1], out.images[-1]))


def test_the_default_tolerance_is_the_quantiles_sampling_spread():
    out = iterate(_calibrator(1.0), ALPHA, _map(lambda r: 1.005 * r), max_iterations=5)
    assert out.converged and out.iterations == 1  # a 0.5 % change is within the quantile's spread
    assert out.spreads[0] == pytest.approx(quantile_spread(1.0 * BASE, ALPHA))
    assert 0.005 < out.spreads[0] < 0.1


def test_the_robust_radius_covers_the_measured_shift():
    """Each deployed radius is the quantile at 1 - alpha + eps, eps the score distance just measured."""
    out = iterate(_calibrator(1.0), ALPHA, _map(lambda r: 1.2 - 0.1 * r), tol=1e-3, robust=True, max_iterations=20)
    assert out.converged and len(out.eps) >= 1 and all(0 < e < ALPHA for e in out.eps)
    assert out.radius[0] > out.images[-1][0]  # above the plain quantile: it covers the last measured shift
    for eps, image_cal_radius in zip(out.eps, out.radii[1:]):
        assert image_cal_radius[0] > 0


def test_score_distance_is_the_kolmogorov_distance():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=400), rng.normal(size=300) + 0.3
    from scipy.stats import ks_2samp

    assert score_distance(a, b) == pytest.approx(ks_2samp(a, b).statistic)


def test_weighted_quantile_with_equal_weights_is_the_conformal_quantile():
    rng = np.random.default_rng(1)
    s = rng.exponential(size=57)
    for alpha in (0.05, 0.15, 0.5):
        assert weighted_conformal_quantile(s, np.ones(57), alpha, 1.0) == float(conformal_quantile(s, alpha))


def test_length_weighted_calibration_covers_the_pooled_pairs():
    """Episodes of random lengths whose errors grow with the length: per-episode scores under-cover the
    pooled (step, agent) pairs, the length-weighted ones reach 1 - alpha (over 200 resplits)."""
    rng, steps, alpha = np.random.default_rng(2), 40, 0.15
    pooled = {"episode": [], "length": []}
    for i in range(200):
        lengths = rng.integers(1, steps + 1, size=300)
        e = rng.normal(size=(300, steps, 1, 1, 2)) * (0.5 + lengths / steps)[:, None, None, None, None]
        for weighting in pooled:
            cal = HorizonCalibrator("horizon_agent", seed=i, weighting=weighting)
            cal.scales = np.ones((1, 2))
            cal.conformalize(e[:200], lengths[:200])
            q = cal.quantile(alpha)
            score = np.abs(e[200:]).max(axis=(2, 3, 4))  # (100, steps) per-pair scores
            live = np.arange(steps)[None] < lengths[200:, None]
            pooled[weighting].append(np.sum((score <= q) & live) / live.sum())
    assert np.mean(pooled["length"]) >= 1 - alpha - 0.005
    assert np.mean(pooled["episode"]) < np.mean(pooled["length"])


def test_recalibrate_passes_episode_lengths_to_horizon_scores():
    """Without lengths the horizon_agent draws fall after the episode ended (zero residuals); with them
    a closed loop that does not shift the data reproduces the open-loop calibration's quantile."""
    from sparc.data import collect, residuals
    from sparc.models.scenarios import AuthorsScenario
    from sparc.prediction import HorizonPredictor

    class Still:  # predicts rest for 3 horizons of one agent: (batch, H, F) -> (batch, 3, 2)
        history, agents = 1, 3

        def predict(self, windows):
            return np.zeros((len(windows), 3, 2))

    scenario = AuthorsScenario(steps=60)
    pred = HorizonPredictor(Still(), 3)
    data = collect(scenario, 80, seed=3)
    res = residuals(pred, data)
    cal = HorizonCalibrator("horizon_agent", seed=4).fit(res).conformalize(res, data.trajectories.length)
    out = recalibrate(scenario, pred, cal, 0.2, lambda r: ReferenceController(), trajectories=80, seed=3,
                      draw_seed=4, tol=1e-9)
    assert out.converged and out.iterations == 1
    np.testing.assert_allclose(out.radius, cal.radius(0.2))


@pytest.mark.parametrize("kwargs, message", [
    (dict(update="newton"), "unknown ClosedLoopConfig.update 'newton'; choose one of 'damped', 'plain'"),
    (dict(beta=0.0), "ClosedLoopConfig.beta must be in (0, 1]; got 0.0"),
    (dict(weighting="steps"), "unknown ClosedLoopConfig.weighting 'steps'; choose one of 'episode', 'length'"),
    (dict(trajectories=0), "ClosedLoopConfig.trajectories must be an integer >= 1; got 0"),
])
def test_closed_loop_config_refuses_bad_settings(kwargs, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        ClosedLoopConfig(**kwargs)


def test_recalibrate_refuses_an_unconformalized_calibrator():
    with pytest.raises(ConfigError, match=re.escape("calibrator must be conformalized (open loop) before recalibrate")):
        recalibrate(None, None, ConformalCalibrator("joint"), 0.1, None, trajectories=1, seed=0)


def test_length_weighting_needs_the_horizon_agent_score_and_lengths():
    with pytest.raises(ValueError, match=re.escape("weighting='length' applies to the 'horizon_agent' score")):
        HorizonCalibrator("horizon", weighting="length")
    cal = HorizonCalibrator("horizon_agent", seed=0, weighting="length")
    cal.scales = np.ones((1, 2))
    with pytest.raises(ValueError, match=re.escape("weighting='length' needs the episodes' lengths")):
        cal.conformalize(np.ones((3, 4, 1, 1, 2)))


def test_the_pipeline_calibrates_in_closed_loop_certifies_and_keeps_it(tmp_path):
    """fit(closed_loop=..., deploy=...) recalibrates the path controller, certifies it on fresh
    rollouts, uses the closed-loop radius in FittedSPARC.controller and saves it with the fit."""
    from sparc.mlp import TrainConfig
    from sparc.models import CrosswalkScenario
    from sparc.pipeline import FitConfig, FittedSPARC, fit
    from sparc.safety import PathFilter

    scenario = CrosswalkScenario(steps=40)
    small = FitConfig(train_trajectories=30, val_trajectories=10, cal_trajectories=60, history=3, horizon=4,
                      train=TrainConfig(epochs=1))
    path = PathFilter(system=scenario.system, d_safe=scenario.d_safe)
    loop = ClosedLoopConfig(trajectories=60, certify_trajectories=80, max_iterations=3, weighting="length")
    fitted = fit(scenario, small, closed_loop=loop, deploy=[("horizon_agent", 0.2, path)])
    result = fitted.closed_loop[("horizon_agent", 0.2)]
    assert 1 <= result.iterations <= 3 and len(result.changes) == result.iterations
    cert = result.certificate
    assert cert.event == "horizon_pooled" and cert.episodes == 80 and cert.interval[0] <= cert.level <= cert.interval[1]
    ctl = fitted.controller("horizon_agent", 0.2, path, scenario.dt)
    np.testing.assert_array_equal(ctl.radius, result.radius)
    assert ctl.event == "horizon_pooled"
    opened = fitted.controller("horizon_agent", 0.2, path, scenario.dt, open_loop=True)
    np.testing.assert_array_equal(opened.radius, fitted.calibrators["horizon_agent"].radius(0.2))
    loaded = FittedSPARC.load(fitted.save(tmp_path / "f.sparc"))
    np.testing.assert_array_equal(loaded.controller("horizon_agent", 0.2, path, scenario.dt).radius, result.radius)
    with pytest.raises(ConfigError, match=re.escape("deploy names controllers to calibrate in closed loop")):
        fit(scenario, small, deploy=[("horizon_agent", 0.2, path)])
