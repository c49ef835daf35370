"""Agents that come and go: ids and slots, per-agent forecasts and radii by history length, filters with
a presence mask, a crowd scenario run batched and at batch 1, fits that save and load."""

import re

import numpy as np
import pytest

from sparc.conformal import AgentCalibrator, conformal_rank
from sparc.control import SPARCController
from sparc.data import agent_ages, agent_residuals, collect
from sparc.errors import ConfigError, ShapeError
from sparc.metrics import summarise
from sparc.models import CrowdScenario, RoadVehicle1D
from sparc.pipeline import FitConfig, FittedSPARC, fit
from sparc.prediction import ConstantVelocity, PerAgentPredictor
from sparc.regions import BoxRegion
from sparc.runtime import Runtime
from sparc.safety import PathFilter, SafetyFilter
from sparc.simulation import simulate
from sparc.tracks import AgentSlots

DT = 0.1
SYSTEM = RoadVehicle1D(lane_y=12.5)
FILTERS = {"path": PathFilter(system=SYSTEM, d_safe=1.0), "cbf": SafetyFilter(system=SYSTEM, d_safe=1.0)}


def _controller(name: str, horizon: int = 5, classes: int = 2) -> SPARCController:
    predictor = PerAgentPredictor(ConstantVelocity(horizon, DT))
    radius = np.linspace(0.5, 1.5, classes * horizon * 2).reshape(classes, horizon, 2)
    return SPARCController(predictor, radius, FILTERS[name], DT)


@pytest.mark.parametrize("name", sorted(FILTERS))
def test_agents_enter_and_leave_at_every_step(name):
    """A different random set each step (zero agents included, ids reused): every agent given gets a
    region, in the order given, and the control is admissible."""
    rng = np.random.default_rng(0)
    runtime = Runtime(SYSTEM, _controller(name))
    runtime.reset()
    x, pool = np.array([0.0]), [f"p{i}" for i in range(12)]
    for t in range(40):
        ids = list(rng.choice(pool, size=rng.integers(0, 9), replace=False))
        y = np.column_stack([rng.uniform(0, 80, len(ids)), rng.uniform(0, 25, len(ids))])
        u, step = runtime.act(x, y, [10.0], ids=ids)
        assert step.ids == ids and step.lower.shape == (len(ids), 2) and step.margin.shape == (5 * len(ids),)
        assert np.all(step.lower <= step.upper) and 0.0 <= u[0] <= 15.0
        runtime.observe(y + 0.1, ids=ids)
        x = x + DT * u
    assert runtime._slots.capacity <= 12  # slots are reused, not one per id ever seen


@pytest.mark.parametrize("name", sorted(FILTERS))
def test_no_agent_keeps_the_reference(name):
    runtime = Runtime(SYSTEM, _controller(name))
    runtime.reset()
    for _ in range(3):
        u, step = runtime.act([0.0], np.empty((0, 2)), [9.0], ids=[])
        assert u[0] == 9.0 and step.feasible and not step.active and step.lower.shape == (0, 2)
    result = FILTERS[name](np.zeros((2, 1)), np.array([[3.0], [20.0]]), BoxRegion(np.zeros((2, 0, 2)), np.ones(2)),
                           lead_time=np.zeros(0) + 0.1)
    np.testing.assert_array_equal(result.u, [[3.0], [15.0]])  # clipped to the input bounds, nothing else
    assert result.feasible.all() and result.h.shape == (2, 0)


def test_a_reused_id_is_a_new_agent():
    """An agent that left is forgotten: its id seen again starts a new history (age 1: standing still)."""
    runtime = Runtime(SYSTEM, _controller("path"))
    runtime.reset()
    runtime.act([0.0], [[40.0, 5.0]], [5.0], ids=["a"])
    _, walking = runtime.act([0.0], [[40.0, 5.5]], [5.0], ids=["a"])  # 5 m/s across: constant velocity
    runtime.act([0.0], np.empty((0, 2)), [5.0], ids=[])  # "a" left
    _, back = runtime.act([0.0], [[40.0, 6.0]], [5.0], ids=["a"])
    centre = lambda s: 0.5 * (s.lower + s.upper)  # noqa: E731
    np.testing.assert_allclose(centre(walking), [[40.0, 6.0]])
    np.testing.assert_allclose(centre(back), [[40.0, 6.0]])  # no velocity from its old track
    assert back.action.horizon_region.half_width[0, 0, 0, 0] == pytest.approx(DT * 0.5)  # the first class's radius


def test_duplicate_and_non_finite_agents_are_refused_naming_them():
    runtime = Runtime(SYSTEM, _controller("path"))
    runtime.reset()
    with pytest.raises(ConfigError, match=re.escape("ids must be distinct within one step; got 'b' at rows [1, 2]")):
        runtime.act([0.0], np.zeros((3, 2)), [5.0], ids=["a", "b", "b"])
    with pytest.raises(ConfigError, match=re.escape("got agent 'b' at [nan, 1.0]")):
        runtime.act([0.0], [[0.0, 0.0], [np.nan, 1.0]], [5.0], ids=["a", "b"])
    with pytest.raises(ShapeError, match=re.escape("positions must have shape (n, 2) = (2, 2), one row per id; got "
                                                   "(3, 2)")):
        runtime.act([0.0], np.zeros((3, 2)), [5.0], ids=["a", "b"])
    runtime.act([0.0], np.zeros((1, 2)), [5.0], ids=["a"])
    with pytest.raises(ConfigError, match="give ids at every step of an episode or at none"):
        runtime.act([0.0], np.zeros((1, 2)), [5.0])


@pytest.mark.parametrize("name", sorted(FILTERS))
def test_permuting_the_agents_changes_nothing(name):
    rng = np.random.default_rng(3)
    tracks = {i: np.column_stack([rng.uniform(20, 60), rng.uniform(0, 10)]) for i in range(6)}
    runs = []
    for order in (list(range(6)), [4, 1, 5, 0, 3, 2]):
        runtime = Runtime(SYSTEM, _controller(name))
        runtime.reset()
        x, out = np.array([0.0]), []
        for t in range(15):
            ids = [i for i in order if (i + t) % 4]  # agents come and go
            y = np.concatenate([tracks[i] + [0.0, 0.4 * t] for i in ids])
            u, step = runtime.act(x, y, [12.0], ids=ids)
            out.append((u[0], {i: step.lower[k].tolist() for k, i in enumerate(ids)}))
            x = x + DT * u
        runs.append(out)
    assert runs[0] == runs[1]


def test_presence_mask_is_the_filter_on_the_agents_present():
    """Oracle: a box flagged absent gives the answer of the region without it (both filters, random
    boxes, some rows with none present): the same clearances and feasibility, the same input (to the
    bit for the path filter)."""
    rng = np.random.default_rng(1)
    batch, agents = 200, 6
    centre = np.column_stack([rng.uniform(0, 30, batch * agents), rng.uniform(8, 17, batch * agents)]).reshape(
        batch, agents, 2)
    half = rng.uniform(0.1, 2.0, (batch, agents, 2))
    present = rng.random((batch, agents)) < 0.5
    x, u_ref = rng.uniform(0, 20, (batch, 1)), rng.uniform(0, 15, (batch, 1))
    for name, filt in FILTERS.items():
        masked = filt(x, u_ref, BoxRegion(np.where(present[..., None], centre, np.nan), half), np.full(agents, 0.3),
                      present=present)
        for b in range(batch):
            keep = present[b]
            alone = filt(x[b:b + 1], u_ref[b:b + 1], BoxRegion(centre[b:b + 1, keep], half[b:b + 1, keep]),
                         np.full(int(keep.sum()), 0.3))
            # the exact CBF solves one constraint in closed form and several by their tightest bound: equal
            # answers, rounded apart
            assert masked.u[b, 0] == pytest.approx(alone.u[0, 0], rel=1e-14, abs=1e-14), (name, b)
            assert masked.feasible[b] == alone.feasible[0], (name, b)
            np.testing.assert_array_equal(masked.h[b, keep], alone.h[0])
            assert np.all(masked.h[b, ~keep] == np.inf)
            if name == "path":
                assert masked.u[b, 0] == alone.u[0, 0]
        assert not masked.fault.any()


def test_slots_hold_one_agent_across_consecutive_steps():
    slots = AgentSlots()
    np.testing.assert_array_equal(slots.assign(["a", "b"]), [0, 1])
    np.testing.assert_array_equal(slots.assign(["c", "b"]), [2, 1])  # a left: its slot waits a step
    np.testing.assert_array_equal(slots.assign(["d", "c", "e"]), [0, 2, 3])
    assert slots.capacity == 4


@pytest.fixture(scope="module")
def crowd():
    scenario = CrowdScenario(steps=60)
    data = collect(scenario, 400, seed=2)
    return scenario, data


def test_crowd_scenario_comes_and_goes(crowd):
    """Arrivals and departures happen, a slot is empty for at least one step between agents, and the
    agents' ages count consecutive presence."""
    scenario, data = crowd
    y = data.trajectories.agent_position
    present = np.isfinite(y).all(axis=3)
    assert present.shape[2] == scenario.pedestrians
    arrived, left = (~present[:, :-1] & present[:, 1:]).sum(), (present[:, :-1] & ~present[:, 1:]).sum()
    assert arrived > 400 and left > 100
    age = agent_ages(y)
    assert np.array_equal(age > 0, present) and np.all(age[:, 1:][present[:, 1:] & present[:, :-1]]
                                                       == age[:, :-1][present[:, 1:] & present[:, :-1]] + 1)


def test_the_joint_mlp_refuses_a_changing_set(crowd):
    scenario, data = crowd
    config = FitConfig(train_trajectories=50, val_trajectories=10, cal_trajectories=50, horizon=3)
    with pytest.raises(ConfigError, match="a fixed set of N agents and cannot learn from data in which agents come"):
        fit(scenario, config, data=data)


def test_short_history_coverage_per_history_length(crowd):
    """Each history length's radius covers its drawn pairs of fresh episodes at k/(n+1): the new agents
    (one state, two states) as well as those seen for the full window."""
    scenario, data = crowd
    predictor = PerAgentPredictor(ConstantVelocity(5, scenario.dt))
    predictor.history = predictor.model.history = 3  # classes 1, 2 and 3+ (constant velocity reads two states)
    parts = data.split({"train": 50, "cal": 150, "test": 200}, seed=0)
    cal = AgentCalibrator(3, seed=1).fit(agent_residuals(predictor, parts["train"]))
    cal.conformalize(agent_residuals(predictor, parts["cal"]))
    alpha, test = 0.2, agent_residuals(predictor, parts["test"])
    radius = cal.radius(alpha)
    for seed in range(5):  # the test pairs drawn as the calibration draws them
        drawn = AgentCalibrator(3, seed=100 + seed)
        drawn.scales = cal.scales
        drawn.conformalize(test)
        for c in range(3):
            q = radius[c, 0, 0] / cal.scales[c, 0, 0]
            scores = drawn.scores[:, c][np.isfinite(drawn.scores[:, c])]
            n = int(cal.counts[c])
            expected = conformal_rank(n, alpha) / (n + 1)
            sd = np.sqrt(expected * (1 - expected) * (1 / len(scores) + 1 / (n + 2)))
            assert abs(np.mean(scores <= q) - expected) < 4 * sd, (c, seed)


def test_batch_and_batch_one_agree_step_for_step(crowd):
    """The batched simulator with presence masks and the runtime at batch 1 with ids (a new id for each
    arrival) give the same controls and regions, step for step."""
    scenario = crowd[0]
    controller = _controller("path", classes=2)
    sim = simulate(scenario, controller, episodes=6, seed=4, record=6)
    traj = sim.trajectories
    for e in range(6):
        runtime = Runtime(scenario.system, controller)
        runtime.reset(u_prev=traj.control[e, 0])
        arrivals = np.zeros(scenario.pedestrians, int)
        present_before = np.zeros(scenario.pedestrians, bool)
        x = np.zeros(1)
        for t in range(scenario.steps):
            y = traj.agent_position[e, t]
            present = np.isfinite(y).all(axis=1)
            arrivals += present & ~present_before
            ids = [f"slot{s}-{arrivals[s]}" for s in np.flatnonzero(present)]
            u, step = runtime.act(x, y[present], traj.control[e, t], ids=ids)
            assert u[0] == traj.control[e, t, 0], (e, t)
            np.testing.assert_array_equal(step.lower, traj.region_lower[e, t][present])
            x, present_before = x + DT * u, present


def test_coupled_and_constant_velocity_fits_save_and_load(crowd, tmp_path):
    scenario, data = crowd
    for predictor in ("constant_velocity", "coupled"):
        config = FitConfig(train_trajectories=60, val_trajectories=20, cal_trajectories=100, horizon=4,
                           predictor=predictor, coupled={"max_epochs": 2, "batch_size": 512})
        fitted = fit(scenario, config, data=data)
        classes = 2 if predictor == "constant_velocity" else 5  # constant velocity reads two states, the model five
        assert sorted(fitted.calibrators) == ["agent", "agent_episode"]
        assert fitted.calibrators["agent"].radius(0.1).shape == (classes, 4, 2)
        np.testing.assert_array_equal(fitted.calibrators["agent_episode"].scales, fitted.calibrators["agent"].scales)
        loaded = FittedSPARC.load(fitted.save(tmp_path / f"{predictor}.sparc"), scenario=scenario)
        assert loaded.config == config
        windows = np.random.default_rng(0).normal(size=(7, classes, 4 + 2 * 3)).astype(np.float32)
        age = np.array([[0, 1, 5]] * 7)
        np.testing.assert_array_equal(loaded.predictor.predict_agents(windows, age),
                                      fitted.predictor.predict_agents(windows, age))
        for score in ("agent", "agent_episode"):
            np.testing.assert_array_equal(loaded.calibrators[score].radius(0.1), fitted.calibrators[score].radius(0.1))
        summary = summarise(simulate(scenario, loaded.controller("agent", 0.1, FILTERS["path"]), episodes=20, seed=1))
        assert summary.event == "agent" and summary.coverage_event is not None


def test_closed_loop_recalibration_on_a_changing_set(crowd):
    from sparc.closed_loop import ClosedLoopConfig
    from sparc.pipeline import recalibrate_closed_loop

    scenario, data = crowd
    fitted = fit(scenario, FitConfig(train_trajectories=60, val_trajectories=20, cal_trajectories=200, horizon=4,
                                     predictor="constant_velocity"), data=data)
    result = recalibrate_closed_loop(fitted, scenario, FILTERS["path"], "agent", 0.2,
                                     ClosedLoopConfig(trajectories=200, certify_trajectories=200, max_iterations=3))
    assert result.radius is None or result.radius.shape == (2, 4, 2)
    assert result.certificate is None or result.certificate.event == "agent"


def test_the_tally_counts_what_the_calibration_scores(crowd):
    """Oracle linking the two sides: on recorded closed-loop episodes, the simulator's pairs and their
    coverage (each box while its agent is seen) are exactly the calibration's pairs (finite scores) and
    those scoring <= q, for the radius q s_c the controller used; and an episode is covered iff its
    largest score is <= q (the agent_episode score)."""
    from sparc.data import TrajectoryDataset

    scenario, data = crowd
    predictor = PerAgentPredictor(ConstantVelocity(4, scenario.dt))
    parts = data.split({"train": 100, "cal": 200}, seed=1)
    cal = AgentCalibrator(2, score="agent_episode").fit(agent_residuals(predictor, parts["train"]))
    cal.conformalize(agent_residuals(predictor, parts["cal"]))
    controller = SPARCController(predictor, cal.radius(0.3), FILTERS["path"], DT, score=cal.score, alpha=0.3,
                                 event=cal.event)
    sim = simulate(scenario, controller, episodes=40, seed=9, record=40)
    recorded = TrajectoryDataset(sim.trajectories, scenario.dt, scenario.to_dict(), {})
    scores, _ = cal.pair_scores(agent_residuals(predictor, recorded))
    q = cal.radius(0.3)[0, 0, 0] / cal.scales[0, 0, 0]
    s = sim.summary
    np.testing.assert_array_equal(s.horizon_pairs, np.isfinite(scores).sum(axis=(1, 2)))
    np.testing.assert_array_equal(s.horizon_agent_covered, (scores <= q).sum(axis=(1, 2)))
    covered = np.nanmax(np.where(np.isfinite(scores), scores, 0.0), axis=(1, 2)) <= q
    np.testing.assert_array_equal(s.horizon_covered == s.horizon_steps, covered)
    assert 0 < covered.sum() < 40  # both kinds of episode occur
    traj = sim.trajectories  # the boxes' area: of the agents present only (an empty slot's box is NaN)
    area = np.nansum(np.prod(traj.region_upper - traj.region_lower, axis=3), axis=2).mean(axis=1)
    np.testing.assert_allclose(s.region_area, area, rtol=1e-12)


def test_episode_coverage_of_the_agent_episode_score(crowd):
    """Every agent at every window of a fresh episode in its boxes with probability k/(n+1)."""
    scenario, data = crowd
    predictor = PerAgentPredictor(ConstantVelocity(5, scenario.dt))
    parts = data.split({"train": 50, "cal": 150, "test": 200}, seed=2)
    cal = AgentCalibrator(2, score="agent_episode").fit(agent_residuals(predictor, parts["train"]))
    cal.conformalize(agent_residuals(predictor, parts["cal"]))
    test = AgentCalibrator(2, score="agent_episode")
    test.scales = cal.scales
    test.conformalize(agent_residuals(predictor, parts["test"]))
    alpha = 0.2
    q = cal.radius(alpha)[0, 0, 0] / cal.scales[0, 0, 0]
    expected = conformal_rank(150, alpha) / 151
    sd = np.sqrt(expected * (1 - expected) * (1 / 200 + 1 / 152))
    assert abs(np.mean(test.scores <= q) - expected) < 4 * sd


def test_the_agent_event_is_certified_per_history_length(crowd):
    """The simulator counts each class's pairs apart; the agent event's coverage is the lowest class's,
    and the certificate tests every class against its own calibration count (Bonferroni)."""
    from sparc.closed_loop import certify
    from sparc.metrics import class_coverage

    scenario, data = crowd
    fitted = fit(scenario, FitConfig(train_trajectories=60, val_trajectories=20, cal_trajectories=300, horizon=4,
                                     predictor="constant_velocity"), data=data)
    controller = fitted.controller("agent", 0.2, FILTERS["path"])
    sim = simulate(scenario, controller, episodes=100, seed=3)
    s = sim.summary
    assert s.class_pairs.shape == (100, 2) and np.array_equal(s.class_pairs.sum(axis=1), s.horizon_pairs)
    levels = class_coverage(s)
    assert summarise(sim).coverage_event == min(level for level, _ in levels.values())
    counts = fitted.calibrators["agent"].counts
    cert = certify(scenario, controller, 0.2, episodes=100, seed=3, calibration=counts)
    assert cert.event == "agent" and set(cert.others) >= {"agent_class_1", "agent_class_2"}
    assert cert.level == min(v["level"] for k, v in cert.others.items() if k.startswith("agent_class"))
    assert cert.p_value == min(1.0, 2 * min(v["p_value"] for k, v in cert.others.items()
                                              if k.startswith("agent_class")))
    with pytest.raises(ConfigError, match="calibration must give each of the 2 history-length classes' score counts"):
        certify(scenario, controller, 0.2, episodes=20, seed=3, calibration=[300])


def test_a_rare_history_length_does_not_stop_recalibration_at_once():
    """A class too rare for alpha (its radius infinite every iteration) is left out of the tolerance."""
    from sparc.closed_loop import quantile_spread

    rng = np.random.default_rng(0)
    scores = rng.random((1000, 3))
    scores[5:, 0] = np.nan  # class 1 in five episodes only
    assert quantile_spread(scores, 0.1) == quantile_spread(scores[:, 1:], 0.1) < 0.05


def test_mixing_ids_or_presence_within_an_episode_is_refused():
    runtime = Runtime(SYSTEM, _controller("path"))
    runtime.reset()
    runtime.act([0.0], [[40.0, 5.0]], [5.0])
    with pytest.raises(ConfigError, match="give observe ids exactly where the episode's acts had them; its acts had "
                                          "none, observe got ids"):
        runtime.observe([[40.0, 5.1]], ids=["a"])
    runtime.reset()
    runtime.act_batch(np.zeros((1, 1)), np.zeros((1, 2, 2)), np.full((1, 1), 5.0), present=np.ones((1, 2), bool))
    with pytest.raises(ConfigError, match="give present at every step of an episode or at none"):
        runtime.act_batch(np.zeros((1, 1)), np.zeros((1, 2, 2)), np.full((1, 1), 5.0))


def test_a_non_finite_state_is_a_fault_with_no_agent_present():
    for filt in FILTERS.values():
        region = BoxRegion(np.full((2, 1, 2), np.nan), np.ones(2))
        result = filt(np.array([[np.nan], [1.0]]), np.full((2, 1), 5.0), region, np.full(1, 0.1),
                      present=np.zeros((2, 1), bool))
        np.testing.assert_array_equal(result.fault, [True, False])
        assert result.u[0, 0] == 0.0 and result.u[1, 0] == 5.0  # the fallback brakes; nothing else to keep out of


def test_the_closed_world_per_agent_coverage_keeps_its_rounding():
    """horizon_agent in a closed world: each episode's (covered / N) / steps, as before agents could come
    and go (N = 3 rounds differently from covered / (N steps))."""
    from sparc.metrics import EpisodeSummary, event_coverage

    rng = np.random.default_rng(0)
    k, n = 50, 3
    steps = rng.integers(5, 20, k)
    covered = rng.integers(0, 3 * steps + 1)
    fields = {f: np.zeros(k, np.int64) for f in EpisodeSummary.__dataclass_fields__}
    fields.update(horizon_steps=steps, horizon_agent_covered=covered, horizon_pairs=n * steps,
                  class_pairs=np.zeros((k, 0), np.int64), class_covered=np.zeros((k, 0), np.int64))
    level, _ = event_coverage(EpisodeSummary(**fields), "horizon_agent", n)
    assert level == float(((covered / n) / steps).mean())
