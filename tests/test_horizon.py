"""Multi-step calibration (both horizon scores), closed-loop horizon coverage, and the controller
families of a study, including the authors' benchmark end to end."""

import re

import numpy as np
import pytest

from sparc.conformal import HorizonCalibrator, conformal_rank
from sparc.control import Action, Controller, Observation, SPARCController
from sparc.data import collect, residuals
from sparc.errors import ShapeError
from sparc.metrics import summarise
from sparc.mlp import TrainConfig
from sparc.models.scenarios import AuthorsScenario, CrosswalkScenario
from sparc.monitor import OpenLoopMonitor
from sparc.pipeline import FitConfig, FittedSPARC
from sparc.regions import BoxRegion, horizon_boxes
from sparc.safety import SafetyFilter
from sparc.simulation import simulate
from sparc.studies.paper import PaperStudyConfig, _controllers
from sparc.studies.report import claims, table_rows

K_STEPS, AGENTS, STEPS = 3, 2, 12


def _residuals(rng, trajectories):
    return rng.normal(size=(trajectories, STEPS, AGENTS, K_STEPS, 2)) * np.array([0.5, 2.0])


@pytest.mark.parametrize("score", ["horizon", "horizon_agent"])
def test_horizon_scores_cover_at_the_exact_conformal_rate(score):
    """i.i.d. scores: the coverage of a new trajectory's score is exactly k / (n + 1) on average."""
    rng = np.random.default_rng(3)
    n, alpha, resplits, tests = 79, 0.2, 300, 40
    cal = HorizonCalibrator(score, seed=0).fit(_residuals(rng, 500))
    hits = []
    for r in range(resplits):
        lengths = rng.integers(1, STEPS + 1, size=n + tests)
        cal.seed = r
        scores = cal.score_trajectories(_residuals(rng, n + tests), lengths)
        q = np.sort(scores[:n])[conformal_rank(n, alpha) - 1]
        hits.append(np.mean(scores[n:] <= q))
    exact = conformal_rank(n, alpha) / (n + 1)
    se = np.std(hits) / np.sqrt(resplits)
    assert abs(np.mean(hits) - exact) < 4 * se + 1e-3


def test_horizon_agent_coverage_is_marginal_over_the_draws():
    """Agents of unequal noise, n = 49, alpha = 0.2: over 2000 resplits the exact coverage of a new
    (step, agent) draw sits in the conformal band [k / (n + 1), k / (n + 1) + 1 / (n + 1)] = [0.80, 0.82]
    with fresh (step, agent) draws per calibration, and not with one draw pattern (seed 0) reused."""
    from scipy.stats import norm

    rng = np.random.default_rng(0)
    sigma = np.array([0.2, 2.0])[:, None, None]          # per agent: (N, k, 2)
    n, alpha, resplits = 49, 0.2, 2000
    draw = lambda m: rng.standard_normal((m, 3, 2, 1, 2)) * sigma  # noqa: E731  (K, T, N, k, 2)
    cal = HorizonCalibrator("horizon_agent", seed=0).fit(draw(500))
    k = conformal_rank(n, alpha)
    lo, hi = k / (n + 1), (k + 1) / (n + 1)

    def mean_coverage(seeds):
        cover = []
        for seed in seeds:
            cal.seed = seed
            q = np.sort(cal.score_trajectories(draw(n)))[k - 1]
            # P(max_c |e_c| / s_c <= q) for a uniformly drawn agent, exact for Gaussian residuals
            cover.append(np.prod(2 * norm.cdf(q * cal.scales / sigma) - 1, axis=(1, 2)).mean())
        return np.mean(cover), np.std(cover) / np.sqrt(resplits)

    fresh, se = mean_coverage(range(1, resplits + 1))
    assert lo - 4 * se <= fresh <= hi + 4 * se, (fresh, se)
    fixed, se = mean_coverage([0] * resplits)
    assert not lo - 4 * se <= fixed <= hi + 4 * se, (fixed, se)


def test_horizon_agent_needs_a_seed():
    with pytest.raises(TypeError, match=re.escape("HorizonCalibrator('horizon_agent') needs seed= for its (step, "
                                                  "agent) draws, derived from the run's seed")):
        HorizonCalibrator("horizon_agent")
    assert HorizonCalibrator("horizon").seed is None     # the whole-episode score draws nothing


def test_horizon_predict_region_gives_the_controllers_multi_step_boxes():
    rng = np.random.default_rng(7)
    cal = HorizonCalibrator("horizon").fit(_residuals(rng, 40)).conformalize(_residuals(rng, 40))
    position, velocity, dt = rng.normal(size=(4, AGENTS, 2)), rng.normal(size=(4, AGENTS, K_STEPS, 2)), 0.1
    region = cal.predict_region(position, velocity, dt, 0.2)
    assert region.centre.shape == region.lower.shape == (4, AGENTS, K_STEPS, 2)
    j = np.arange(1, K_STEPS + 1)[:, None]
    np.testing.assert_allclose(region.centre, position[:, :, None] + j * dt * velocity)
    np.testing.assert_allclose(region.half_width, j * dt * cal.radius(0.2))

    class Fixed:  # a horizon predictor returning ``velocity``
        history, horizon = 1, K_STEPS

        def predict_horizon(self, windows):
            return velocity

    scenario = CrosswalkScenario(pedestrians=AGENTS)
    ctl = SPARCController.calibrated(Fixed(), cal, 0.2, SafetyFilter(system=scenario.system, d_safe=1.0), dt)
    x = np.zeros((4, 1))
    action = ctl.act(Observation(0, x, position, np.zeros((4, 1, 4 + 2 * AGENTS)), np.ones((4, 1))))
    np.testing.assert_allclose(action.horizon_region.lower, region.lower)
    np.testing.assert_allclose(action.horizon_region.upper, region.upper)
    with pytest.raises(ShapeError, match=re.escape(f"velocity must have shape (batch, N, k, 2) = (4, {AGENTS}, "
                                                   f"{K_STEPS}, 2), the mean velocities over the next j = 1..{K_STEPS} "
                                                   f"steps; got (4, {AGENTS}, 2)")):
        cal.predict_region(position, velocity[:, :, 0], dt, 0.2)

    class TooMany(Fixed):  # more agents than the scene: their boxes would be read past the positions' end
        def predict_horizon(self, windows):
            return np.concatenate([velocity, velocity], axis=1)

    ctl = SPARCController.calibrated(TooMany(), cal, 0.2, SafetyFilter(system=scenario.system, d_safe=1.0), dt)
    with pytest.raises(ShapeError, match=re.escape(f"got (4, {2 * AGENTS}, {K_STEPS}, 2)")):
        ctl.act(Observation(0, x, position, np.zeros((4, 1, 4 + 2 * AGENTS)), np.ones((4, 1))))
    with pytest.raises(ShapeError, match=re.escape(f"(batch, N, k, 2) = (4, {AGENTS}, 1, 2)")):
        horizon_boxes(position, velocity, dt, cal.radius(0.2)[:1])  # a radius of a shorter horizon


def test_horizon_agent_draws_only_steps_before_the_episode_finished():
    rng = np.random.default_rng(4)
    res = _residuals(rng, 200)
    res[:, 5:] = 1e6                     # after each episode finished: must never be drawn
    train = _residuals(rng, 200)
    cal = HorizonCalibrator("horizon_agent", seed=1).fit(train).conformalize(res, np.full(200, 5))
    assert cal.scores.max() < 100
    assert HorizonCalibrator("horizon").fit(train).conformalize(res).scores.min() > 1e5  # sup over every step


def test_horizon_agent_radius_is_below_the_whole_episode_one():
    rng = np.random.default_rng(5)
    train, res = _residuals(rng, 300), _residuals(rng, 300)
    radii = {s: HorizonCalibrator(s, seed=1).fit(train).conformalize(res).radius(0.15)
             for s in HorizonCalibrator.SCORES}
    assert radii["horizon_agent"].shape == (K_STEPS, 2)
    assert np.all(radii["horizon_agent"] < radii["horizon"])


def test_horizon_calibrator_round_trip_and_errors():
    rng = np.random.default_rng(6)
    cal = HorizonCalibrator("horizon_agent", seed=7).fit(_residuals(rng, 30)).conformalize(_residuals(rng, 30))
    back = HorizonCalibrator.from_dict(cal.to_dict())
    assert (back.score, back.seed) == ("horizon_agent", 7)
    np.testing.assert_array_equal(back.radius(0.2), cal.radius(0.2))
    with pytest.raises(ValueError, match="unknown score 'per_agent'; choose one of 'horizon', 'horizon_agent'"):
        HorizonCalibrator("per_agent")
    with pytest.raises(ValueError, match="lengths must be whole numbers of steps >= 1"):
        cal.score_trajectories(_residuals(rng, 2), np.array([0, 3]))
    with pytest.raises(ValueError, match="lengths"):
        cal.score_trajectories(_residuals(rng, 2), np.array([3]))


class _Boxes(Controller):
    """Reference control, with k-step boxes of half-width ``half`` around the agents' present positions."""

    name = "boxes"

    def __init__(self, half):
        self.half = half

    def act(self, obs):
        centre = np.repeat(obs.y[:, :, None, :], K_STEPS, axis=2)
        return Action(u=obs.u_ref, horizon_region=BoxRegion(centre, np.full((K_STEPS, 2), self.half)))


def test_closed_loop_horizon_coverage_counts_complete_windows():
    scenario = CrosswalkScenario(steps=20)
    wide = summarise(simulate(scenario, _Boxes(np.inf), episodes=30, seed=1))
    assert wide.coverage_horizon == 1.0 and wide.coverage_horizon_agent == 1.0
    point = summarise(simulate(scenario, _Boxes(0.0), episodes=30, seed=1))
    assert point.coverage_horizon == 0.0                  # the pedestrians move: never exactly where they were
    for scen in (scenario, AuthorsScenario(pedestrians=2)):  # fixed length; episodes ending at different steps
        s = simulate(scen, _Boxes(np.inf), episodes=30, seed=1).summary
        # every live step's window completes, whichever episodes share the shard, except the
        # last k - 1 steps of a run of scenario.steps (their positions are never simulated)
        np.testing.assert_array_equal(s.horizon_steps, np.minimum(s.length, scen.steps - K_STEPS + 1))
    assert summarise(simulate(scenario, _Boxes(0.5), episodes=30, seed=1)).coverage_horizon_agent > 0.0


def test_open_loop_monitor_passes_the_multi_step_regions_on():
    scenario = CrosswalkScenario(steps=20)
    inner = summarise(simulate(scenario, _Boxes(0.5), episodes=30, seed=1))
    monitored = summarise(simulate(scenario, OpenLoopMonitor(_Boxes(0.5)), episodes=30, seed=1))
    assert monitored.coverage_horizon is not None
    # _Boxes drives the reference control itself: the monitor sees the same episodes and boxes
    assert (monitored.coverage_horizon, monitored.coverage_horizon_agent) == (inner.coverage_horizon,
                                                                              inner.coverage_horizon_agent)


class _HeldOracle:
    """The true mean velocity phi at the present joint state, held as the mean velocity of every horizon."""

    history, horizon = 1, K_STEPS

    def __init__(self, agent):
        self.agent = agent

    def predict_horizon(self, windows):
        z = windows[:, -1].astype(np.float64)
        phi = self.agent.mean_velocity(z[:, 0:2], z[:, 2:4], z[:, 4:].reshape(len(z), -1, 2))
        return np.repeat(phi[:, :, None], self.horizon, axis=2)

    def predict(self, windows):
        return self.predict_horizon(windows)[:, :, 0]


@pytest.mark.parametrize("score", HorizonCalibrator.SCORES)
def test_summarise_and_the_report_judge_the_calibrated_event(score):
    scenario = CrosswalkScenario(steps=30, pedestrians=AGENTS)
    predictor = _HeldOracle(scenario.agent)
    train, cal = (collect(scenario, 100, seed=s) for s in (1, 2))
    calibrator = HorizonCalibrator(score, seed=3).fit(residuals(predictor, train))
    calibrator.conformalize(residuals(predictor, cal), cal.trajectories.length)
    ctl = SPARCController.calibrated(predictor, calibrator, 0.2, SafetyFilter(system=scenario.system, d_safe=1.0),
                                     scenario.dt)
    result = simulate(scenario, ctl, episodes=200, seed=4)
    s, m = result.summary, summarise(result)
    if score == "horizon":  # every pedestrian in all k boxes from every step of the episode
        expected, event = np.mean(s.horizon_covered == s.horizon_steps), "horizon_episode"
    else:                   # a pedestrian's k boxes at a step, averaged over each episode's pairs
        expected, event = np.mean(s.horizon_agent_covered / (s.horizon_steps * AGENTS)), "horizon_agent"
        assert m.coverage_event > m.coverage_episode + 0.1  # not the one-step box over all steps
    assert (m.event, m.coverage_event) == (event, pytest.approx(expected))
    lo, hi = m.coverage_event_ci95
    assert lo <= m.coverage_event <= hi
    (verdict,) = claims([m], (0.2,), calibrator.n)
    assert f"Guarantee ({event}, jointly" in verdict and f"in closed loop {100 * m.coverage_event:.2f} %" in verdict
    (row,) = table_rows([m], (0.2,), {})
    assert (row["event"], row["coverage_event_%"]) == (event, f"{100 * m.coverage_event:.2f}")


def test_controller_families_of_a_study():
    auto = PaperStudyConfig(scenario=AuthorsScenario(), fit=FitConfig(horizon=4))
    assert auto.families == ("reference", "vanilla", "cbf:paper", "cbf:joint", "cbf:horizon", "path:horizon",
                             "path:horizon_agent", "path:none")
    assert PaperStudyConfig.vehicle2d().families[-1] == "cbf:horizon"       # no path filter: two inputs
    assert PaperStudyConfig().families == ("reference", "vanilla", "cbf:paper", "cbf:joint")
    with pytest.raises(ValueError, match="controllers must name some of"):
        PaperStudyConfig(controllers=("reference", "mpc"))
    one_step = PaperStudyConfig(controllers=("reference", "path:horizon_agent"))
    with pytest.raises(ValueError, match="needs the 'horizon_agent' calibration.*fit.horizon=1"):
        _controllers(one_step, predictor=None, calibrators={})


@pytest.mark.parametrize("model, prefix", [("paper", "authors"), ("released", "authors_released")])
def test_authors_benchmark_end_to_end(tmp_path, model, prefix):
    import json

    from sparc.cli import main

    out = tmp_path / "authors"
    assert main(["benchmark", "authors", "--pedestrians", "2", "--episodes", "60", "--train-trajectories", "40",
                 "--epochs", "1", "--horizon", "4", "--alphas", "0.15,0.5", "--out", str(out), "--quiet",
                 "--workers", "1", "--pedestrian-model", model]) == 0
    table = (out / f"{prefix}_table.md").read_text()
    assert "coverage agent 0.15 ours" in table and f"{model} pedestrian model" in table
    row = [line for line in table.splitlines() if line.startswith("| 2 |")][0].split(" | ")
    assert row[1] == "60" and "[" in row[4]              # episodes, our SPARC 0.15 with its interval
    fitted = FittedSPARC.load(out / f"{prefix}_2" / "fitted.sparc")
    assert fitted.calibrators["horizon_agent"].seed == PaperStudyConfig().seeds()["calibrate"]  # from the run's seed
    results = json.loads((out / f"{prefix}_2" / "results.json").read_text())
    assert results["scenario"]["pedestrian_model"] == model           # fitted and simulated results keyed on it
    assert json.loads((out / f"{prefix}.json").read_text())["pedestrian_model"] == model


def test_authors_benchmark_bad_alphas(tmp_path, capsys):
    from sparc.cli import main

    assert main(["benchmark", "authors", "--alphas", "0.15,x", "--out", str(tmp_path)]) == 2
    assert "--alphas must be comma-separated numbers such as 0.15,0.5; got '0.15,x'" in capsys.readouterr().err


def test_authors_benchmark_fits_beside_evaluation_with_the_same_results(tmp_path, monkeypatch):
    """On a pool, each count's fit runs in a background thread while the count before it is
    evaluated: every result equals the one-after-the-other run's (timings apart), and a fit
    that fails reaches the caller with its own error."""
    import json

    from sparc.cli import main
    from sparc.studies import paper

    args = ["benchmark", "authors", "--pedestrians", "1,2", "--episodes", "40", "--train-trajectories", "30",
            "--epochs", "1", "--horizon", "3", "--alphas", "0.5", "--open-loop-episodes", "0",
            "--closed-loop-trajectories", "20", "--quiet", "--no-figures"]
    docs = {}
    for workers in ("1", "2"):
        assert main([*args, "--workers", workers, "--out", str(tmp_path / workers)]) == 0
        docs[workers] = json.loads((tmp_path / workers / "authors.json").read_text())
    for n in ("1", "2"):
        serial, pooled = (docs[w]["studies"][n] for w in ("1", "2"))
        untimed = [{key: {k: v for k, v in cl.items() if k != "seconds"} for key, cl in doc["closed_loop"].items()}
                   for doc in (serial, pooled)]
        assert serial["controllers"] == pooled["controllers"] and untimed[0] == untimed[1]
        assert set(serial["timings_s"]) == set(pooled["timings_s"])

    fit, progress = paper._fit, {}

    def failing_fit(config, executor):
        progress[config.scenario.pedestrians] = config.progress
        if config.scenario.pedestrians == 2:
            raise RuntimeError("the second fit fails")
        return fit(config, executor)

    monkeypatch.setattr(paper, "_fit", failing_fit)
    with pytest.raises(RuntimeError, match="the second fit fails"):
        paper.run_authors(paper.PaperStudyConfig.default(episodes=40, fit=FitConfig(
            train_trajectories=30, val_trajectories=5, cal_trajectories=20, horizon=3, train=TrainConfig(epochs=1)),
                                                         alphas=(0.5,), figures=False, progress=True),
                          counts=(1, 2), closed_loop=False, executor=_Serial())
    assert progress == {1: True, 2: False}  # the fit beside an evaluation draws no progress bars


class _Serial:
    """An executor that runs each task at once, in the calling thread."""

    def submit(self, fn, /, *args, **kwargs):
        from concurrent.futures import Future

        future = Future()
        future.set_result(fn(*args, **kwargs))
        return future


def test_the_whole_episode_score_checks_the_lengths_it_is_given():
    """``lengths`` are checked by every score, also ``"horizon"``, which counts every window."""
    rng = np.random.default_rng(0)
    cal = HorizonCalibrator("horizon").fit(rng.normal(size=(4, 6, 1, 3, 2)))
    with pytest.raises(ValueError, match=re.escape("lengths must be whole numbers of steps >= 1; got min 0.0")):
        cal.conformalize(rng.normal(size=(2, 6, 1, 3, 2)), [0, 3])
    assert cal.conformalize(rng.normal(size=(2, 6, 1, 3, 2)), [6, 3]).n == 2
