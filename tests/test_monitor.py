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
    """``sparc study alarm`` draws its null pool as the fit's data were collected: a fit made for
    another pedestrian count, or on data collected at other speeds, is refused with the difference."""
    from sparc.errors import FileFormatError
    from sparc.mlp import TrainConfig
    from sparc.studies import alarm, paper

    config = paper.PaperStudyConfig.default(episodes=20, train_trajectories=30, val_trajectories=5, cal_trajectories=20,
                                            horizon=3, alphas=(0.5,), train=TrainConfig(epochs=1), figures=False,
                                            controllers=("reference",))
    for profile in ("constant", "stop_and_go"):
        paper.run_authors(config, counts=(1,), out=tmp_path / profile, closed_loop=False, collection_profile=profile)
    fitted = tmp_path / "constant" / "authors_1" / "fitted.sparc"
    doc = alarm.run(fitted, reference=20, stream=20, shift=20, runs=3)
    assert [(r["statistic"], r["betting"]) for r in doc["rows"]] == [(s, b) for s in alarm.STATISTICS
                                                                      for b in alarm.BETTINGS]
    assert all(r["runs"] == 3 and r["stream_episodes"] == 20 for r in doc["rows"])
    with pytest.raises(FileFormatError, match="was fitted for another scenario .*pedestrians: stored 1 vs given 2"):
        alarm.run(fitted, pedestrians=2, reference=20, stream=20, shift=20, runs=3)
    with pytest.raises(FileFormatError, match="collected otherwise .*reference_profile: stored 'stop_and_go' vs the "
                                              "study's 'constant'"):
        alarm.run(tmp_path / "stop_and_go" / "authors_1" / "fitted.sparc", reference=20, stream=20, shift=20, runs=3)
