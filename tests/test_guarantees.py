import dataclasses
import json
import re

import numpy as np
import pytest
import torch
from scipy.stats import norm

from sparc.conformal import ConformalCalibrator, conformal_rank
from sparc.control import Observation, ReferenceController
from sparc.data import collect, residuals
from sparc.metrics import EpisodeSummary
from sparc.mlp import TrainConfig
from sparc.models.scenarios import AuthorsScenario, CrosswalkScenario, CrosswalkScenario2D
from sparc.monitor import OpenLoopMonitor
from sparc.pipeline import stage_seeds
from sparc.safety import SafetyFilter
from sparc.simulation import simulate
from sparc.studies.baselines import (
    ACIController,
    DecoupledController,
    DecoupledPredictor,
    OneStepCalibrator,
    ReachableSetController,
    StepIndexCalibrator,
    StepIndexSPARC,
    aci_radius,
    calibrated_controller,
    pedestrian_speed_bound,
    reachable_set_coverage,
    recalibrate,
    relative_change,
    train_decoupled,
)
from sparc.studies.guarantees import (
    RECALIBRATION,
    SWEEP_VARIANTS,
    GuaranteeStudyConfig,
    attribute_collisions,
    main_from_args,
    near_vehicle_coverage,
    reference_speeds,
    run,
    step_coverage,
)
from sparc.studies.paper import PaperStudyConfig


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """Small batches on a shared machine: one thread is faster and deterministic."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


class ConstantPredictor:
    """Predicts the same velocity for every agent: ``(batch, H, F) -> (batch, N, 2)``."""

    def __init__(self, velocity=(0.0, 1.4), history=1, agents=1):
        self.velocity, self.history, self.agents = np.asarray(velocity, float), history, agents

    def predict(self, windows):
        return np.broadcast_to(self.velocity, (len(windows), self.agents, 2)).copy()


def _obs(t, y, batch):
    return Observation(t, np.zeros((batch, 1)), y, np.zeros((batch, 1, 6), np.float32), np.full((batch, 1), 5.0))


# ------------------------------------------------------------------------------------------- ACI

def test_aci_update_rule_on_a_hand_sequence():
    """alpha_{t+1} = alpha_t + eta (alpha - miss_t); radius = S_(k), k = ceil((n+1)(1-alpha_t)), inf if k > n."""
    scenario = CrosswalkScenario()
    cal = ConformalCalibrator("joint")
    cal.scales, cal.scores = np.array([1.0, 2.0]), np.arange(1.0, 10.0)  # n = 9
    aci = ACIController(ConstantPredictor((0.0, 0.0)), cal, 0.2, SafetyFilter(system=scenario.system, d_safe=1.0),
                        scenario.dt, eta=0.1)
    with pytest.raises(ValueError, match=re.escape("ACIController.reset(batch) must be called")):
        aci.act(_obs(0, np.zeros((2, 1, 2)), 2))
    aci.reset(2)
    y = np.array([[[40.0, 5.0]], [[40.0, 5.0]]])
    misses = [(True, False), (True, False), (False, False), (False, False), (False, False)]
    alphas = {0: [0.2, 0.12, 0.04, 0.06, 0.08, 0.10], 1: [0.2, 0.22, 0.24, 0.26, 0.28, 0.30]}
    ranks = {0: [8, 9, None, None, None, 9], 1: [8, 8, 8, 8, 8, 7]}  # None: k = 10 > n, the plane
    for t, miss in enumerate(misses + [(False, False)]):
        np.testing.assert_allclose(aci.alpha_t, [alphas[0][t], alphas[1][t]], atol=1e-12)
        action = aci.act(_obs(t, y, 2))
        for e in range(2):
            k = ranks[e][t]
            expected = np.full(2, np.inf) if k is None else scenario.dt * k * np.array([1.0, 2.0])
            np.testing.assert_allclose(action.region.half_width[e, 0], expected)
        if t < len(misses):
            aci.observe(_obs(t, y, 2), action, y + np.array([[[1e3, 0.0]]]) * np.array(miss)[:, None, None])
    aci.reset(3)
    np.testing.assert_array_equal(aci.alpha_t, [0.2, 0.2, 0.2])


def test_aci_radius_clips_and_rejects_per_step_scores():
    sorted_scores = np.array([[1.0, 10.0], [2.0, 20.0], [3.0, 30.0]])  # paper score, n = 3
    np.testing.assert_array_equal(aci_radius(sorted_scores, None, np.array([0.5, 0.2, 1.0, -0.3])),
                                  [[2.0, 20.0], [np.inf, np.inf], [0.0, 0.0], [np.inf, np.inf]])
    cal = StepIndexCalibrator("joint").fit(np.ones((2, 3, 1, 2))).conformalize(np.ones((4, 3, 1, 2)))
    with pytest.raises(TypeError, match="got a StepIndexCalibrator"):
        ACIController(ConstantPredictor(), cal, 0.1, None, 0.1)


def test_aci_time_average_miss_rate_meets_its_deterministic_bound():
    """|mean_t miss_t - alpha| <= (max(alpha, 1 - alpha) + eta) / (eta T) for every episode, any sequence."""
    scenario = CrosswalkScenario()
    rng = np.random.default_rng(3)
    cal = ConformalCalibrator("joint")
    cal.scales, cal.scores = np.array([0.5, 2.0]), np.abs(rng.standard_normal(99)) * 1.5
    aci = ACIController(ConstantPredictor((0.0, 0.0)), cal, 0.1, SafetyFilter(system=scenario.system, d_safe=1.0),
                        scenario.dt, eta=0.05)
    batch, steps = 400, 300
    aci.reset(batch)
    y = np.tile([40.0, 5.0], (batch, 1, 1))
    scale = np.where(np.arange(batch) < batch // 2, 1.0, 3.0)[:, None, None]  # half the episodes shifted
    miss = np.zeros(batch)
    for t in range(steps):
        action = aci.act(_obs(t, y, batch))
        y_next = y + scenario.dt * rng.standard_normal((batch, 1, 2)) * np.array([0.5, 2.0]) * scale
        miss += ~action.region.contains(y_next)[:, 0]
        aci.observe(_obs(t, y, batch), action, y_next)
    assert np.all(np.abs(miss / steps - 0.1) <= aci.miss_rate_bound(steps) + 1e-12)
    assert aci.miss_rate_bound(steps) == pytest.approx((0.9 + 0.05) / (0.05 * steps))


# ------------------------------------------------------------------------------------ recalibration

@pytest.fixture(scope="module")
def short_scenario():
    return CrosswalkScenario(steps=30)


def test_recalibration_settles_at_once_when_the_controller_does_not_shift_the_distribution(short_scenario):
    pred = ConstantPredictor()
    data = collect(short_scenario, 150, seed=5)
    res = residuals(pred, data)
    cal = ConformalCalibrator("joint").fit(res).conformalize(res)
    same = recalibrate(short_scenario, pred, cal, 0.2, lambda r: ReferenceController(), trajectories=150, seed=5,
                       tol=1e-3, update="plain")
    assert (same.iterations, same.converged, same.changes) == (1, True, [0.0])
    np.testing.assert_array_equal(same.radius, cal.radius(0.2))
    other = recalibrate(short_scenario, pred, cal, 0.2, lambda r: ReferenceController(), trajectories=150, seed=6,
                        tol=1e-3, update="plain")
    assert other.iterations == 2 and other.converged and other.changes[1] == 0.0
    assert other.changes[0] < 0.15  # a fresh calibration set of the same distribution: sampling spread only


def test_recalibration_stops_at_the_iteration_cap_and_reports_it(short_scenario):
    pred = ConstantPredictor()
    res = residuals(pred, collect(short_scenario, 60, seed=1))
    cal = ConformalCalibrator("paper").fit(res).conformalize(res)
    given = []
    out = recalibrate(short_scenario, pred, cal, 0.3, lambda r: given.append(r) or ReferenceController(),
                      trajectories=60, seed=2, tol=1e-9, max_iterations=1)
    assert out.iterations == 1 and len(out.images) == 1 and out.converged == (out.changes[0] <= 1e-9)
    np.testing.assert_array_equal(given[0], cal.radius(0.3))  # the iteration's rollouts: the open-loop radius
    # without convergence, the radius returned was deployed on fresh rollouts and checked there
    assert out.converged or [c["radius"].tolist() for c in out.checks] == [r.tolist() for r in given[1:]]
    last = out.checks[-1] if out.checks else None
    assert out.converged or out.radius is None or (last["holds"] and np.all(last["image"] <= out.radius))
    assert relative_change([np.inf, 2.0], [1.0, 2.0]) == np.inf and relative_change([0.0], [0.0]) == 0.0


# ------------------------------------------------------------------------------------ reachable set

def test_reachable_set_region_and_its_speed_bound():
    scenario = CrosswalkScenario()
    agent = scenario.agent
    v_max = pedestrian_speed_bound(agent, 3.0)
    np.testing.assert_allclose(v_max, [1.0 + 1.0 + 0.8 + 3 * 0.5, 1.4 + 3 * 2.0])
    rng = np.random.default_rng(0)
    b = 20000
    p = np.stack([rng.uniform(0, 84, b), np.full(b, scenario.lane_y)], axis=1)
    v = np.stack([rng.uniform(0, 15, b), np.zeros(b)], axis=1)
    y = np.stack([rng.uniform(30, 54, b), rng.uniform(0, 25, b)], axis=1)[:, None, :]
    phi = np.abs(agent.mean_velocity(p, v, y))[:, 0]
    assert np.all(phi <= pedestrian_speed_bound(agent, 0.0) + 1e-12)  # the mean bound holds everywhere
    ctl = ReachableSetController.from_agent(agent, SafetyFilter(system=scenario.system, d_safe=1.0), scenario.dt, k=3.0)
    action = ctl.act(_obs(0, y[:5], 5))
    np.testing.assert_allclose(action.region.lower, y[:5] - scenario.dt * v_max)
    np.testing.assert_allclose(action.region.upper, y[:5] + scenario.dt * v_max)
    # model-based coverage per step: (2 Phi(k) - 1)^2, here checked against the simulated pedestrian
    y_next = y + scenario.dt * agent.sample_velocity(p, v, y, rng)
    covered = np.all(np.abs(y_next - y) <= scenario.dt * v_max, axis=-1).mean()
    per_step, per_episode = reachable_set_coverage(3.0, 100)
    assert per_step == pytest.approx((2 * norm.cdf(3.0) - 1) ** 2)
    assert per_episode == pytest.approx(1 - 100 * (1 - per_step))
    assert covered >= per_step - 4 * np.sqrt(per_step * (1 - per_step) / b)
    with pytest.raises(ValueError, match=re.escape("v_max must have shape (2); got (3,)")):
        ReachableSetController(np.ones(3), None, 0.1)


# ------------------------------------------------------------------------- per-step calibrations

def _residuals(rng, shape, scales=(0.5, 2.0)):
    """Heavy-tailed, correlated in time, non-stationary: exchangeable across trajectories only."""
    e = rng.standard_t(4, size=shape)
    steps = shape[-3]
    e = np.cumsum(e, axis=-3) / np.sqrt(np.arange(1, steps + 1))[:, None, None]
    return e * np.asarray(scales) * (1 + np.arange(steps) / steps)[:, None, None]


def _tolerance(alpha, n, resplits, test, tests, level=0.01):
    k = conformal_rank(n, alpha)
    c = k / (n + 1)
    var_beta = k * (n + 1 - k) / ((n + 1) ** 2 * (n + 2))
    return c, norm.ppf(1 - level / (2 * tests)) * np.sqrt((var_beta + c * (1 - c) / test) / resplits)


@pytest.mark.parametrize("score", ["joint", "paper"])
def test_step_index_calibration_covers_each_step_in_open_loop(score):
    rng = np.random.default_rng(11 if score == "joint" else 12)
    n, test, resplits, steps, alpha = 79, 150, 200, 6, 0.2
    e = _residuals(rng, (resplits, n + test, steps, 1, 2))
    train = _residuals(rng, (40, steps, 1, 2))
    cover = np.zeros((resplits, steps, 2) if score == "paper" else (resplits, steps))
    for r in range(resplits):
        cal = StepIndexCalibrator(score).fit(train).conformalize(e[r, :n])
        inside = np.abs(e[r, n:, :, 0]) <= cal.radius(alpha)  # (test, steps, 2) against (steps, 2)
        cover[r] = inside.mean(axis=0) if score == "paper" else inside.all(axis=-1).mean(axis=0)
    c, tol = _tolerance(alpha, n, resplits, test, tests=cover[0].size)
    np.testing.assert_array_less(np.abs(cover.mean(axis=0) - c), tol)  # each t (each coordinate for paper)
    assert 1 - alpha <= c <= 1 - alpha + 1 / (n + 1)
    assert cal.radius(alpha, t=3).shape == (2,)
    with pytest.raises(ValueError, match=re.escape("step index t must be an integer in [0, 5]")):
        cal.radius(alpha, t=6)


@pytest.mark.parametrize("calibration", ["one_step", "trajectory"])
def test_one_step_and_trajectory_calibrations_cover_in_open_loop(calibration):
    """One-step: a uniformly drawn step (the mean over steps) covered >= 1 - alpha; trajectory: every step."""
    rng = np.random.default_rng(21 if calibration == "one_step" else 22)
    n, test, resplits, steps, alpha = 79, 150, 200, 8, 0.15
    e = _residuals(rng, (resplits, n + test, steps, 1, 2))
    train = _residuals(rng, (40, steps, 1, 2))
    cover = []
    for r in range(resplits):
        cal = (OneStepCalibrator("joint", seed=r) if calibration == "one_step" else ConformalCalibrator("joint"))
        inside = np.all(np.abs(e[r, n:, :, 0]) <= cal.fit(train).conformalize(e[r, :n]).radius(alpha), axis=-1)
        cover.append(inside.mean() if calibration == "one_step" else inside.all(axis=1).mean())
    c, tol = _tolerance(alpha, n, resplits, test, tests=2)
    assert abs(np.mean(cover) - c) < tol, (np.mean(cover), c, tol)


def test_one_step_calibrator_draws_one_step_per_trajectory():
    e = np.arange(3 * 4 * 2, dtype=float).reshape(3, 4, 1, 2) + 1
    cal = OneStepCalibrator("paper", seed=7).fit(e).conformalize(e)
    pick = np.random.default_rng(7).integers(4, size=3)
    np.testing.assert_array_equal(cal.scores, e[np.arange(3), pick, 0])
    again = OneStepCalibrator.from_dict(cal.to_dict())
    assert again.seed == 7 and np.array_equal(again.radius(0.5), cal.radius(0.5))


def test_open_loop_coverage_in_simulation_and_the_matching_controllers(short_scenario):
    """The calibrators on collected data, their regions reported by OpenLoopMonitor on fresh episodes."""
    pred = ConstantPredictor()
    res = residuals(pred, collect(short_scenario, 200, seed=2))
    f = SafetyFilter(system=short_scenario.system, d_safe=1.0)
    alpha, test = 0.2, 3000
    cals = {"trajectory": ConformalCalibrator("joint"), "step_index": StepIndexCalibrator("joint"),
            "one_step": OneStepCalibrator("joint", seed=1)}
    names = {"trajectory": "sparc", "step_index": "sparc_step_index", "one_step": "sparc_one_step"}
    for kind, cal in cals.items():
        cal.fit(res).conformalize(res)
        ctl = calibrated_controller(pred, cal, alpha, f, short_scenario.dt)
        assert ctl.name == names[kind] and isinstance(ctl, StepIndexSPARC) == (kind == "step_index")
        sim = simulate(short_scenario, OpenLoopMonitor(ctl), episodes=test, seed=99)
        s = sim.summary
        cov = np.mean(s.covered_steps == s.region_steps) if kind == "trajectory" else step_coverage(s)[0]
        c, tol = _tolerance(alpha, 200, 1, test, tests=3)
        assert abs(cov - c) < tol, (kind, cov, c, tol)
        ref = simulate(short_scenario, ReferenceController(), episodes=test, seed=99).summary
        np.testing.assert_array_equal(s.collision_step, ref.collision_step)  # the vehicle drove u_ref


# ------------------------------------------------------------------------------------------ decoupled

def test_decoupled_predictor_ignores_the_vehicle():
    rng = np.random.default_rng(0)
    windows = rng.normal(size=(400, 3, 6)).astype(np.float32)
    targets = windows[:, -1, 4:][:, None, :] + 0.1 * rng.normal(size=(400, 1, 2))
    pred, result = train_decoupled(windows, targets, TrainConfig(epochs=2, batch_size=128))
    assert pred.history == 3 and pred.base.features == 2 and result.samples == 400
    moved = windows.copy()
    moved[:, :, :4] += 100.0
    np.testing.assert_array_equal(pred.predict(windows), pred.predict(moved))
    with pytest.raises(ValueError, match=re.escape("windows must have shape (batch, H, 4 + 2N); got (2, 3, 4)")):
        pred.predict(np.zeros((2, 3, 4), np.float32))
    with pytest.raises(TypeError, match="predictor must be a DecoupledPredictor"):
        DecoupledController(ConstantPredictor(), None, 0.1, None, 0.1)
    assert isinstance(DecoupledPredictor(pred.base), DecoupledPredictor)


# ------------------------------------------------------------------------------------ attribution

def _summary(**flags):
    """An EpisodeSummary with the given fields; every other field covered, feasible, zero."""
    n = len(flags["collision_step"])
    base = dict(covered_at_collision=np.ones(n, bool), covered_steps=np.full(n, 10), region_steps=np.full(n, 10),
                mean_speed=np.ones(n), region_area=np.ones(n), length=np.full(n, 10))
    base.update({k: np.asarray(v) for k, v in flags.items()})
    bools = {"stopped_at_collision", "infeasible_at_collision"}
    return EpisodeSummary(**{f: base.get(f, np.zeros(n, bool if f in bools else int))
                             for f in EpisodeSummary.__dataclass_fields__})


def test_collision_attribution_on_constructed_episodes():
    # episodes: no collision, outside+infeasible+stopped, infeasible+stopped, stopped, moving & covered, outside
    s = _summary(collision_step=[-1, 3, 5, 7, 9, 2],
                 covered_at_collision=[False, False, True, True, True, False],
                 infeasible_at_collision=[True, True, True, False, False, False],
                 stopped_at_collision=[True, True, True, True, False, False])
    assert attribute_collisions(s, True) == {"outside_region": 2, "infeasible": 1, "infeasible_at_rest": 1,
                                             "stopped": 1, "other": 1}
    assert attribute_collisions(s, False) == {"outside_region": None, "infeasible": 2, "infeasible_at_rest": 2,
                                              "stopped": 1, "other": 2}


def test_step_coverage_is_pooled_with_an_episode_clustered_interval():
    s = _summary(collision_step=[-1] * 4, covered_steps=[10, 8, 6, 10], region_steps=[10, 10, 10, 10])
    p, (lo, hi) = step_coverage(s)
    f = np.array([1.0, 0.8, 0.6, 1.0])
    se = f.std(ddof=1) / 2
    assert p == pytest.approx(0.85) and (lo, hi) == pytest.approx((0.85 - 1.959964 * se, min(0.85 + 1.959964 * se, 1)))


def test_reference_speeds_are_the_simulated_ones(short_scenario):
    sim = simulate(short_scenario, ReferenceController(), episodes=700, seed=4, shard_size=300, record=700)
    np.testing.assert_array_equal(reference_speeds(short_scenario, 700, 4, 300), sim.trajectories.control[:, 0, 0])


# ------------------------------------------------------------------------------------------ the study

TINY = {"fit.train_trajectories": 40, "fit.val_trajectories": 10, "fit.cal_trajectories": 40, "fit.train.epochs": 1,
        "episodes": 300, "shard_size": 150, "sweep_alphas": (0.15, 0.3), "clear_episodes": 50,
        "recalibration.trajectories": 40}


def test_tiny_study_end_to_end(tmp_path):
    config = GuaranteeStudyConfig.default(**TINY, scenario=CrosswalkScenario(steps=40))
    result = run(config, tmp_path)
    for name in ("guarantees_table.md", "guarantees_table.csv", "guarantees.json", "guarantees_sweep.csv",
                 "calibration_vs_alpha.png", "coupling_vs_speed.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    doc = json.loads((tmp_path / "guarantees.json").read_text())
    closed = {r["variant"]: r for r in doc["rows"]}
    assert set(closed) == {"reference", "vanilla_cbf", "sparc_paper", "sparc_joint", "step_index_paper",
                           "step_index_joint", "one_step_paper", "one_step_joint", "decoupled_paper",
                           "decoupled_joint", "recalibrated_joint", "aci_joint", "robust_reach"}
    assert {(r["variant"], r["alpha"]) for r in doc["sweep"]} == {(v, a) for v in SWEEP_VARIANTS for a in (0.15, 0.3)}
    for r in doc["rows"]:
        assert r["episodes"] == 300
        causes = r["collision_causes"]
        assert causes["infeasible"] + causes["stopped"] + causes["other"] + (causes["outside_region"] or 0) == \
            r["collisions"]
        if r["coverage_step"] is not None:
            assert 0 <= r["coverage_episode"] <= r["coverage_step"] <= 1
            assert r["coverage_step_ci95"][0] <= r["coverage_step"] <= r["coverage_step_ci95"][1]
    ref = closed["reference"]
    assert ref["coverage_step"] is None and ref["collision_causes"]["outside_region"] is None
    events = (closed["sparc_joint"]["guarantee_event"], closed["one_step_joint"]["guarantee_event"])
    assert events == ("episode", "step")
    assert 0 <= ref["cleared"] <= 1 and closed["sparc_joint"]["clear_time_s"] >= ref["clear_time_s"] - 1e-9
    recalibrated = doc["recalibration"]["0.15"]
    assert recalibrated["iterations"] >= 1 and recalibrated["certificate"] is None
    # its rollouts seeded from the run's seed (fit.seed) and the recalibration's own
    assert recalibrated["deployment"]["config"] == {**RECALIBRATION.to_dict(), "trajectories": 40,
                                                    "seed": config.seeds()["recalibrate"]}
    other = config.replace(**{"fit.seed": 1})
    assert other.seeds()["recalibrate"] != config.seeds()["recalibrate"]
    redrawn = other.replace(recalibration=dataclasses.replace(RECALIBRATION, seed=1))
    assert redrawn.seeds()["recalibrate"] != other.seeds()["recalibrate"]
    assert redrawn.seeds()["one_step"] == other.seeds()["one_step"]  # the other stages keep their draws
    assert closed["recalibrated_joint"]["name"] == "sparc_recalibrated"
    assert doc["config"]["fit"]["train"]["epochs"] == 1 and "seed" not in doc["config"]["fit"]["train"]
    assert {c["run"] for c in doc["coupling"]} == {"sparc_joint (closed loop)", "decoupled_joint (closed loop)",
                                                   "sparc_joint (open loop)", "decoupled_joint (open loop)"}
    table = (tmp_path / "guarantees_table.md").read_text()
    assert "| aci_joint |" in table and "## Closed-loop shift" in table
    assert {c["variant"] for c in doc["shift"]} <= set(closed)
    assert [r.variant for r in result.rows[:2]] == ["reference", "vanilla_cbf"]


def test_config_rejects_bad_values_and_unknown_keys():
    with pytest.raises(ValueError, match=re.escape("GuaranteeStudyConfig.alpha must be a number in the open interval")):
        GuaranteeStudyConfig.default(alpha=1.5)
    with pytest.raises(ValueError, match=re.escape("unknown GuaranteeStudyConfig key 'bogus'; known keys: scenario")):
        GuaranteeStudyConfig.default(bogus=1)
    with pytest.raises(ValueError, match=re.escape("GuaranteeStudyConfig.fit.horizon must be 1; got 3")):
        GuaranteeStudyConfig.default(**{"fit.horizon": 3})
    config = GuaranteeStudyConfig.default(episodes=123, aci_eta=0.1)
    assert (config.episodes, config.aci_eta) == (123, 0.1)
    assert config.replace(**{"fit.seed": 3}).fit.seed == 3 and config.replace(**{"fit.seed": 3}).aci_eta == 0.1
    assert config.replace(**{"fit.seed": 3}).seeds()["train"] == stage_seeds(3)["train"]
    full = GuaranteeStudyConfig.full()
    assert (full.episodes, full.fit.train_trajectories, full.fit.train.epochs) == (100_000, 10_000, 50)
    assert full.recalibration == RECALIBRATION and full.fit == PaperStudyConfig.full().fit
    assert (RECALIBRATION.update, RECALIBRATION.tol, RECALIBRATION.max_iterations) == ("plain", 0.01, 10)


@pytest.mark.parametrize("key, scenario, got", [
    ("scenario", AuthorsScenario(), "AuthorsScenario with RoadVehicle1D and SocialForcePedestrian"),
    ("scenario", CrosswalkScenario2D(), "CrosswalkScenario2D with DoubleIntegrator2D and CoupledGaussianPedestrian"),
    ("collection", AuthorsScenario(), "AuthorsScenario with RoadVehicle1D and SocialForcePedestrian"),
])
def test_config_rejects_scenarios_the_study_cannot_run(key, scenario, got):
    with pytest.raises(ValueError, match=re.escape(
            f"GuaranteeStudyConfig.{key} must be a CrosswalkScenario with a RoadVehicle1D and a "
            "CoupledGaussianPedestrian (the study times the crossing")) as info:
        GuaranteeStudyConfig.default(**{key: scenario})
    assert str(info.value).endswith(f"; got {got}")


def test_cli_parser_and_error_path(tmp_path, capsys):
    from sparc.cli import _handler, _parser, main

    args = _parser().parse_args(["study", "guarantees", "--episodes", "0", "--out", str(tmp_path), "--quiet",
                                 "--workers", "1"])
    assert _handler(args) is main_from_args and args.seed == 0 and not args.full

    assert main(["study", "guarantees", "--episodes", "0", "--out", str(tmp_path), "--quiet", "--workers", "1"]) == 2
    assert "sparc: error: --episodes must be an integer >= 1; got 0" in capsys.readouterr().err


def test_near_vehicle_coverage_on_constructed_episodes():
    from types import SimpleNamespace

    # two episodes, two steps; vehicle at x = 0 (episode 0 at rest, episode 1 moving 1 m per step)
    vehicle = np.zeros((2, 3, 2))
    vehicle[1, :, 0] = [0.0, 1.0, 2.0]
    agent = np.zeros((2, 3, 1, 2))
    agent[:, :, 0, 0] = [[1.0, 1.0, 1.0], [7.0, 7.0, 7.0]]  # distances: ep 0 -> 1 m, ep 1 -> 7, 6 m
    lower, upper = agent[:, 1:] - 0.5, agent[:, 1:] + 0.5
    upper[0, 1, 0, 0] = 0.9  # episode 0 misses its second step
    tr = SimpleNamespace(vehicle_position=vehicle, agent_position=agent, region_lower=lower, region_upper=upper)
    out = {b["bin"]: b for b in near_vehicle_coverage(tr, 0.1, 0.05)}
    assert (out["0-2 m"]["steps"], out["0-2 m"]["coverage_step"]) == (2, 0.5)
    assert (out["5-10 m"]["steps"], out["5-10 m"]["coverage_step"]) == (2, 1.0)
    assert out["2-5 m"]["steps"] == 0 and out["2-5 m"]["coverage_step"] is None
    assert (out["at rest within 3 m"]["steps"], out["at rest within 3 m"]["episodes"]) == (2, 1)
