"""The conformal test martingale: valid under exchangeability (Ville's bound), powerful under shift."""

import re

import numpy as np
import pytest

from sparc.monitor import ConformalTestMartingale, first_alarm

RUNS = 400


@pytest.mark.parametrize("betting", ["tail", "power"])
def test_false_alarms_stay_below_delta_on_exchangeable_scores(betting):
    """Reference and stream from one distribution (with ties): the fraction of runs that ever alarm
    is at most delta, up to 3 binomial standard deviations over the runs."""
    rng, delta = np.random.default_rng(0), 0.1
    alarms = 0
    for i in range(RUNS):
        scores = np.round(rng.exponential(size=500), 1)  # ties: the smoothed p-values stay exact
        alarms += first_alarm(scores[:200], scores[200:], delta=delta, betting=betting, seed=i) is not None
    assert alarms / RUNS <= delta + 3 * np.sqrt(delta * (1 - delta) / RUNS)


@pytest.mark.parametrize("betting", ["tail", "power"])
def test_p_values_are_uniform_under_exchangeability(betting):
    rng = np.random.default_rng(1)
    m = ConformalTestMartingale(rng.normal(size=100), betting=betting, seed=2)
    m.update_many(rng.normal(size=3000))
    p = np.asarray(m.p_values)
    assert 0 < p.min() and p.max() <= 1
    from scipy.stats import kstest

    assert kstest(p, "uniform").pvalue > 0.001


@pytest.mark.parametrize("betting", ["tail", "power"])
def test_a_shift_of_the_upper_tail_raises_the_alarm(betting):
    """15 % -> 30 % of scores above the reference's 85 % quantile: alarmed in every run, within a few
    hundred episodes, and the martingale grows."""
    rng = np.random.default_rng(3)
    delays = []
    for i in range(40):
        ref = rng.uniform(size=1000)
        stream = np.where(rng.uniform(size=600) < 0.3, rng.uniform(0.85, 1.0, 600), rng.uniform(0, 0.85, 600))
        delays.append(first_alarm(ref, stream, delta=0.01, betting=betting, seed=i))
    assert all(d is not None for d in delays)
    assert np.median(delays) < 300


def test_alarm_stays_raised_and_reports_when():
    m = ConformalTestMartingale(np.zeros(10) + np.arange(10), delta=0.05, seed=0)
    for _ in range(200):
        m.update(100.0)
    assert m.alarm and 1 <= m.alarm_at <= 200 and m.log_value >= m.threshold


@pytest.mark.parametrize("kwargs, message", [
    (dict(reference=[]), "reference must hold at least one calibration score; got an empty array"),
    (dict(reference=[1.0], delta=1.5), "delta must be a number in the open interval (0, 1); got 1.5"),
    (dict(reference=[1.0], betting="kelly"), "unknown betting 'kelly'; choose one of 'power', 'tail'"),
])
def test_bad_input_is_refused_with_its_message(kwargs, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        ConformalTestMartingale(**kwargs)


def test_a_non_finite_score_is_refused():
    with pytest.raises(ValueError, match=re.escape("score must be finite; got nan")):
        ConformalTestMartingale([1.0]).update(float("nan"))


def test_alarm_study_runs_on_a_fit_of_its_scenario_and_refuses_any_other(tmp_path):
    """``sparc study alarm`` draws its null pool as the fit's data were collected and deploys in the
    fit's own scenario: a fit of the authors' benchmark at either collection profile runs; another
    pedestrian count, a collection scenario that differs from the fit's, or a horizon-1 fit are
    refused with the difference; a crosswalk fit runs in its own scenario and is refused in the
    authors' unless ``allow_shift``, which records the shift."""
    from sparc.errors import ConfigError, FileFormatError
    from sparc.mlp import TrainConfig
    from sparc.models.scenarios import AuthorsScenario, CrosswalkScenario
    from sparc.pipeline import FitConfig, fit
    from sparc.studies import alarm, paper

    config = paper.PaperStudyConfig.default(episodes=20, fit=FitConfig(train_trajectories=30, val_trajectories=5,
                                                                       cal_trajectories=20, horizon=3,
                                                                       train=TrainConfig(epochs=1)),
                                            alphas=(0.5,), figures=False, controllers=("reference",))
    for profile in ("constant", "stop_and_go"):
        paper.run_authors(config, counts=(1,), out=tmp_path / profile, closed_loop=False, collection_profile=profile)
    sizes = dict(reference=20, stream=20, shift=20, runs=3)
    fitted = tmp_path / "constant" / "authors_1" / "fitted.sparc"
    doc = alarm.run(fitted, **sizes)
    assert [(r["statistic"], r["betting"]) for r in doc["rows"]] == [(s, b) for s in alarm.STATISTICS
                                                                      for b in alarm.BETTINGS]
    assert all(r["runs"] == 3 and r["stream_episodes"] == 20 for r in doc["rows"])
    assert doc["scenario"]["scenario"] == "AuthorsScenario" and doc["scenario_shift"] == []
    assert doc["collection"]["reference_speed"] is None and doc["controller"] == "sparc_path"
    with pytest.raises(FileFormatError, match="was fitted for another scenario .*pedestrians: stored 1 vs given 2"):
        alarm.run(fitted, pedestrians=2, **sizes)
    with pytest.raises(ConfigError, match="forecasts 1 agents jointly; the deployment scenario has 2"):
        alarm.run(fitted, pedestrians=2, allow_shift=True, **sizes)
    stop_and_go = tmp_path / "stop_and_go" / "authors_1" / "fitted.sparc"
    assert alarm.run(stop_and_go, **sizes)["collection"]["reference_profile"] == "stop_and_go"
    with pytest.raises(FileFormatError, match="collected otherwise .*reference_profile: stored 'stop_and_go' vs given "
                                              "'constant'"):
        alarm.run(stop_and_go, collection=AuthorsScenario(reference_speed=None), **sizes)

    small = dict(train_trajectories=20, val_trajectories=5, cal_trajectories=20, history=3, train=TrainConfig(epochs=1))
    for horizon in (1, 3):
        fit(CrosswalkScenario(), FitConfig(horizon=horizon, **small)).save(tmp_path / f"crosswalk_{horizon}.sparc")
    with pytest.raises(ConfigError, match="fitted with horizon 1; the alarm study needs a multi-step fit"):
        alarm.run(tmp_path / "crosswalk_1.sparc", **sizes)
    doc = alarm.run(tmp_path / "crosswalk_3.sparc", **sizes)
    assert doc["scenario"]["scenario"] == doc["collection"]["scenario"] == "CrosswalkScenario"
    with pytest.raises(FileFormatError, match="was fitted for CrosswalkScenario, not AuthorsScenario; pass "
                                              "allow_shift=True"):
        alarm.run(tmp_path / "crosswalk_3.sparc", scenario=AuthorsScenario(), **sizes)
    shifted = alarm.run(tmp_path / "crosswalk_3.sparc", scenario=AuthorsScenario(), allow_shift=True, **sizes)
    assert shifted["scenario"]["scenario"] == "AuthorsScenario" and shifted["scenario_shift"]
    assert shifted["collection"]["scenario"] == "CrosswalkScenario"  # the null pool as the fit's data were


def test_episode_scores_against_a_hand_count():
    """``max_{j,c} |e| / s`` per window, averaged over the windows before each episode ended and
    the agents (``"mean"``), or one drawn (window, agent) of those (``"drawn"``); bad input named."""
    from sparc.errors import ShapeError
    from sparc.monitor import episode_scores

    rng = np.random.default_rng(3)
    res = rng.normal(size=(4, 5, 2, 3, 2))
    scales = rng.uniform(0.5, 2.0, (3, 2))
    lengths = np.array([5, 2, 9, 1])
    per = np.array([[[max(abs(res[i, t, n, j, c]) / scales[j, c] for j in range(3) for c in range(2))
                      for n in range(2)] for t in range(5)] for i in range(4)])
    mean = [per[i, :min(L, 5)].mean() for i, L in enumerate(lengths)]
    np.testing.assert_allclose(episode_scores(res, lengths, scales), mean)
    drawn = episode_scores(res, lengths, scales, "drawn", seed=7)
    assert all(any(np.isclose(d, per[i, :min(L, 5)]).ravel()) for i, (d, L) in enumerate(zip(drawn, lengths)))
    np.testing.assert_array_equal(drawn, episode_scores(res, lengths, scales, "drawn", seed=7))
    with pytest.raises(TypeError, match="needs seed="):
        episode_scores(res, lengths, scales, "drawn")
    with pytest.raises(ValueError, match=re.escape("lengths must be whole numbers of steps >= 1, one per episode; "
                                                   "got [5.0, 0.0, 9.0, 1.0]")):
        episode_scores(res, [5, 0, 9, 1], scales)
    with pytest.raises(ShapeError, match=re.escape("residuals must have shape (K, W, N, k, 2); got (4, 5, 2, 3, 1)")):
        episode_scores(res[..., :1], lengths, scales)
