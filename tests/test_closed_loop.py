"""Closed-loop calibration: the fixed-point iteration on maps with a known answer, weighted quantiles,
the pipeline's step and its errors."""

import re

import numpy as np
import pytest

from sparc.closed_loop import ClosedLoopConfig, iterate, quantile_spread, recalibrate, score_distance
from sparc.conformal import ConformalCalibrator, HorizonCalibrator, conformal_quantile, weighted_conformal_quantile
from sparc.control import ReferenceController
from sparc.errors import ConfigError
from sparc.pipeline import filter_key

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


def test_the_iteration_cap_returns_the_smallest_iterate_checked_to_be_large_enough():
    """T(R) = 3 - 0.9 R from 1: 1 -> 2.1 -> 1.11 -> 2.001. Of the iterates only 2.1 has T(R) <= R."""
    out = iterate(_calibrator(1.0), ALPHA, _map(lambda r: 3.0 - 0.9 * r), tol=1e-9, update="plain", max_iterations=3)
    assert not out.converged and not out.cycle and out.iterations == 3
    np.testing.assert_allclose(out.radius, [2.1, 2.1])
    assert len(out.checks) == 1 and out.checks[0]["holds"] and not out.checks[0]["fresh"]
    np.testing.assert_allclose(out.checks[0]["image"], out.images[1])


@pytest.mark.parametrize("slope", [0.8, -0.5, -2.5])
def test_the_secant_update_finds_the_fixed_point_whichever_way_t_slopes(slope):
    """T(R) = c + s R with its fixed point at 2 (increasing, as where larger regions make pedestrians
    accept gaps, or decreasing, even steeper than the damped update contracts for): the secant step
    reaches it in three iterations; the damped update needs many more where T increases."""
    f = lambda r: 2.0 * (1 - slope) + slope * r  # noqa: E731
    out = iterate(_calibrator(1.0), ALPHA, _map(f), tol=1e-6, max_iterations=10)
    assert out.converged and out.iterations <= 3
    np.testing.assert_allclose(out.radius, [2.0, 2.0], rtol=1e-6)
    if slope > 0:  # the damped update's error shrinks by 1 - (1 - s) / 2 = 0.9 a step
        with pytest.warns(UserWarning, match="no radius it tried was verified"):  # every iterate below 2
            damped = iterate(_calibrator(1.0), ALPHA, _map(f), tol=1e-6, update="damped", max_iterations=10)
        assert not damped.converged and damped.radius is None


def test_the_secant_update_never_proposes_a_negative_radius_or_one_known_too_small():
    """Where the secant line's root lies below 0 (T(R) = max(0, 0.99 R - 0.48), nearly parallel to R,
    every radius too large) the proposal is the damped step from R; where it lies at or below a radius
    already seen too small (g = T(R) - R rising with R up to 2, then falling: the root at 2.55 lies
    above, the secant through the first two points points below 0), the damped step from that radius.
    Before this the crowd benchmark's agent_episode closed loop went to -27 m/s, then halved its way
    below radii known too small and never reached its fixed point."""
    f = lambda r: max(0.0, 0.99 * r - 0.48)  # noqa: E731
    out = iterate(_calibrator(3.0), ALPHA, _map(f), tol=1e-6, max_iterations=4)
    np.testing.assert_allclose([r[0] for r in out.radii], [3.0, 2.745, 2.491275, 2.238818625])  # damped steps
    g = lambda r: r + 0.5 + 0.3 * min(r, 2.0) - 2.0 * max(r - 2.0, 0.0)  # noqa: E731
    out = iterate(_calibrator(0.5), ALPHA, _map(g), tol=1e-6, max_iterations=12)
    assert out.radii[2][0] == pytest.approx(0.825 + 0.5 * (g(0.825) - 0.825))  # from 0.825, not below it
    assert out.converged
    np.testing.assert_allclose(out.radius, [2.55, 2.55], rtol=1e-6)


def test_without_convergence_an_increasing_map_gives_no_radius_that_was_not_checked():
    """T(R) = 0.5 + 0.8 R from 1, two plain steps: 1 -> 1.3 -> 1.54, every iterate too small.
    The old rule (the larger of the last radius and its image, 1.54) is not conservative here:
    T(1.54) = 1.73 > 1.54. Nothing passes its check, so no radius is returned."""
    f = _map(lambda r: 0.5 + 0.8 * r)
    with pytest.warns(UserWarning, match="no radius it tried was verified"):
        out = iterate(_calibrator(1.0), ALPHA, f, tol=1e-9, update="plain", max_iterations=2)
    assert not out.converged and out.radius is None and not out.verified and out.checks == []
    with pytest.warns(UserWarning, match="no radius it tried was verified"):
        out = iterate(_calibrator(1.0), ALPHA, f, tol=1e-9, update="plain", max_iterations=2, verify=f)
    assert out.radius is None and [c["holds"] for c in out.checks] == [False]
    np.testing.assert_allclose(out.checks[0]["radius"], [1.54, 1.54])
    np.testing.assert_allclose(out.checks[0]["image"], [1.732, 1.732])


def test_a_radius_failing_on_fresh_rollouts_gives_way_to_the_largest_seen():
    """A map that jumps (T = 4 below R = 2, 0.5 above), damped from 1: 1 -> 2.5 -> 1.5, images
    4, 0.5, 4. Fresh rollouts (verify) jump at 3 instead: the smallest iterate with T(R) <= R (2.5)
    fails there, the largest radius seen (4, an image) passes and is returned."""
    f = _map(lambda r: 4.0 if r < 2 else 0.5)
    fresh = _map(lambda r: 4.0 if r < 3 else 0.5)
    out = iterate(_calibrator(1.0), ALPHA, f, tol=1e-9, update="damped", max_iterations=3, verify=fresh)
    assert not out.converged
    assert [c["holds"] for c in out.checks] == [False, True]
    np.testing.assert_allclose(out.checks[0]["radius"], [2.5, 2.5])
    np.testing.assert_allclose(out.radius, [4.0, 4.0])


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
    (dict(update="newton"), "unknown ClosedLoopConfig.update 'newton'; choose one of 'secant', 'damped', 'plain'"),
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
    fitted = fit(scenario, small, deploy=[("horizon_agent", 0.2, path, loop)])
    result = fitted.closed_loop[("horizon_agent", 0.2, filter_key(path))]
    assert 1 <= result.iterations <= 3 and len(result.changes) == result.iterations
    assert result.deployment["score"] == "horizon_agent" and result.seconds > 0
    assert fitted.timings["closed_loop"] == result.seconds
    cert = result.certificate
    assert cert.event == "horizon_pooled" and cert.episodes == 80 and cert.interval[0] <= cert.level <= cert.interval[1]
    assert cert.calibration == result.calibrator.episodes == 60 and 0 <= cert.p_value <= 1
    ctl = fitted.controller("horizon_agent", 0.2, path)
    np.testing.assert_array_equal(ctl.radius, result.radius)
    assert ctl.event == "horizon_pooled"
    opened = fitted.controller("horizon_agent", 0.2, path, open_loop=True)
    np.testing.assert_array_equal(opened.radius, fitted.calibrators["horizon_agent"].radius(0.2))
    other = PathFilter(system=scenario.system, d_safe=0.5)  # another filter: another closed loop, not this one
    np.testing.assert_array_equal(fitted.controller("horizon_agent", 0.2, other).radius, opened.radius)
    loaded = FittedSPARC.load(fitted.save(tmp_path / "f.sparc"))
    np.testing.assert_array_equal(loaded.controller("horizon_agent", 0.2, path).radius, result.radius)
    stored = loaded.closed_loop[("horizon_agent", 0.2, filter_key(path))]
    assert stored.certificate == cert and stored.deployment == result.deployment
    np.testing.assert_array_equal(loaded.controller("horizon_agent", 0.2, other).radius, opened.radius)
    with pytest.raises(ConfigError, match=re.escape("each deploy entry must be (score, alpha, safety_filter, "
                                                    "ClosedLoopConfig); got ('horizon_agent', 0.2, PathFilter(")):
        fit(scenario, small, deploy=[("horizon_agent", 0.2, path)])


@pytest.fixture(scope="module")
def multi_step_fit():
    from sparc.mlp import TrainConfig
    from sparc.models import CrosswalkScenario
    from sparc.pipeline import FitConfig, fit

    scenario = CrosswalkScenario(steps=30)
    return scenario, fit(scenario, FitConfig(train_trajectories=30, val_trajectories=10, cal_trajectories=60,
                                             history=3, horizon=3, train=TrainConfig(epochs=1)))


@pytest.mark.parametrize("score, event, shape", [
    ("paper", "episode", (2,)), ("joint", "episode", (2,)), ("horizon", "horizon_episode", (3, 2)),
    ("horizon_agent", "horizon_agent", (3, 2)), ("horizon_pooled", "horizon_pooled", (3, 2))])
def test_every_score_of_a_multi_step_fit_recalibrates_in_closed_loop(multi_step_fit, score, event, shape):
    """The one-step scores on the one-step errors of every step (their regions are applied at every
    step), the horizon ones on the k-step errors of every window."""
    from sparc.pipeline import recalibrate_closed_loop
    from sparc.safety import SafetyFilter

    scenario, fitted = multi_step_fit
    cbf = SafetyFilter(system=scenario.system, d_safe=1.0)
    result = recalibrate_closed_loop(fitted, scenario, cbf, score, 0.2,
                                     ClosedLoopConfig(trajectories=60, certify_trajectories=40, max_iterations=6))
    assert result.radius.shape == shape and result.certificate.event == event
    assert result.calibrator.n == (60 * 28 if score == "horizon_pooled" else 60)  # 30 - 3 + 1 windows each
    assert fitted.with_closed_loop(result).controller(score, 0.2, cbf).event == event


def test_recalibrate_closed_loop_returns_the_result_and_leaves_the_fit_alone(multi_step_fit):
    """Both filters of one score and alpha keep their own closed loop; the call changes nothing in
    the fit it is given (with_closed_loop returns a new one)."""
    from sparc.pipeline import recalibrate_closed_loop
    from sparc.safety import SafetyFilter

    scenario, fitted = multi_step_fit
    loop = ClosedLoopConfig(trajectories=40, certify_trajectories=40, max_iterations=6)
    a, b = (SafetyFilter(system=scenario.system, d_safe=d) for d in (1.0, 0.5))
    ra, rb = (recalibrate_closed_loop(fitted, scenario, f, "joint", 0.2, loop) for f in (a, b))
    assert fitted.closed_loop == {} and "closed_loop" not in fitted.timings
    both = fitted.with_closed_loop(ra).with_closed_loop(rb)
    assert set(both.closed_loop) == {("joint", 0.2, filter_key(a)), ("joint", 0.2, filter_key(b))}
    assert both.timings["closed_loop"] == pytest.approx(ra.seconds + rb.seconds)
    with pytest.raises(ConfigError, match=re.escape("result must come from sparc.pipeline.recalibrate_closed_loop")):
        fitted.with_closed_loop(ra.__class__(ra.calibrator, ra.radii, ra.images, ra.changes, ra.spreads,
                                             ra.converged, ra.cycle, ra.radius))


@pytest.mark.parametrize("event", ["episode", "horizon_agent"])
def test_a_correct_calibration_fails_the_certificate_at_its_level(event):
    """Under the hypothesis the certificate tests, the radius's coverage is Beta(k, n + 1 - k) and the
    certified level its estimate from m fresh episodes: it fails in 5 % of calibrations (exact for the
    per-episode count, a normal approximation for the averaged events), and a coverage 3 points short
    fails it in most. Without the calibration's spread (calibration=None) a correct one fails far
    more often than 5 %."""
    from sparc.closed_loop import certificate_p_value

    rng, n, m, alpha, draws = np.random.default_rng(3), 1000, 2000, 0.1, 4000
    k = int(np.ceil((n + 1) * (1 - alpha)))
    coverage = rng.beta(k, n + 1 - k, size=draws)

    def failures(cov, calibration=n):
        out = 0
        for c in cov:
            x = rng.binomial(m, c)
            level = x / m
            se = np.sqrt(level * (1 - level) / m)
            out += certificate_p_value(event, level, (level - 1.96 * se, level + 1.96 * se), m, alpha,
                                       calibration)[0] < 0.05
        return out / len(cov)

    rate = failures(coverage)
    assert 0.035 <= rate <= 0.058, rate
    assert failures(coverage[:500] - 0.03) >= 0.8
    assert failures(coverage[:500], calibration=None) > 0.12
