import re

import numpy as np
import pytest

from oracle import OraclePredictor
from sparc import _io
from sparc.control import ReferenceController, SPARCController
from sparc.errors import ShapeError
from sparc.metrics import clopper_pearson, summarise
from sparc.models.pedestrians import CoupledGaussianPedestrian
from sparc.models.scenarios import CrosswalkScenario
from sparc.models.vehicles import RoadVehicle1D
from sparc.prediction import HistoryBuffer, history_windows
from sparc.safety import SafetyFilter
from sparc.scenarios import InitialState, Scenario, segment_distance
from sparc.simulation import ShardStore, simulate
from user_models import Cautious, DriftingPedestrian, Logged, OwnPartsCrosswalk, StillPredictor, Walker, WalkerCrosswalk


def test_reference_collides_about_as_often_as_in_the_paper(scenario):
    result = simulate(scenario, ReferenceController(), episodes=20_000, seed=3)
    m = summarise(result)
    lo, hi = m.collision_ci95
    assert 0.08 <= lo and hi <= 0.15, m.collision_rate


def test_history_buffer_gives_the_training_windows(rng):
    z = rng.normal(size=(4, 12, 6)).astype(np.float32)
    buf = HistoryBuffer(5)
    expected = history_windows(z, 5)
    for t in range(12):
        np.testing.assert_array_equal(buf.push(z[:, t]), expected[:, t])


def test_segment_distance_against_dense_sampling(rng):
    p0, p1 = rng.normal(size=(200, 2)) * 3, rng.normal(size=(200, 2)) * 3
    y0, y1 = rng.normal(size=(200, 2, 2)) * 3, rng.normal(size=(200, 2, 2)) * 3
    s = np.linspace(0, 1, 20001)[:, None, None, None]
    rel = (y0 + s * (y1 - y0)) - (p0 + s[..., 0] * (p1 - p0))[:, :, None, :]
    brute = np.linalg.norm(rel, axis=-1).min(axis=0)
    np.testing.assert_allclose(segment_distance(p0, p1, y0, y1), brute, atol=1e-6)


def test_same_seed_same_episodes_and_common_random_numbers(scenario):
    a = simulate(scenario, ReferenceController(), episodes=3000, seed=11, shard_size=1000, record=50)
    b = simulate(scenario, ReferenceController(), episodes=3000, seed=11, shard_size=1000, record=50)
    np.testing.assert_array_equal(a.summary.collision_step, b.summary.collision_step)
    np.testing.assert_array_equal(a.trajectories.agent_position, b.trajectories.agent_position)
    c = simulate(scenario, ReferenceController(), episodes=3000, seed=12, shard_size=1000)
    assert not np.array_equal(a.summary.collision_step, c.summary.collision_step)


class _BoundedPedestrian(CoupledGaussianPedestrian):
    """The paper's pedestrian with uniform noise in [-sqrt(3) sigma, sqrt(3) sigma]: bounded, same variance."""

    def sample_velocity(self, vehicle_position, vehicle_velocity, y, rng):
        bound = np.sqrt(3.0) * np.asarray(self.config.sigma)
        return self.mean_velocity(vehicle_position, vehicle_velocity, y) + rng.uniform(-1, 1, y.shape) * bound


class _BoundedScenario(CrosswalkScenario):
    @property
    def agent(self):
        return _BoundedPedestrian(self.pedestrian, crosswalk_centre=self.crosswalk_centre,
                                  crosswalk_width=self.crosswalk_width, vehicle_speed_max=self.speed_max)


def test_perfect_prediction_and_covering_region_leave_only_unpreventable_collisions():
    """With a region that always holds the next position, SPARC has no collision the vehicle could
    have prevented: every collision happens with the vehicle stopped (the pedestrian walked into it)."""
    scenario = _BoundedScenario()
    agent = scenario.agent
    radius = np.sqrt(3.0) * np.asarray(scenario.pedestrian.sigma)
    filt = SafetyFilter(system=scenario.system, d_safe=scenario.d_safe, gamma=1.0)
    ctl = SPARCController(OraclePredictor(agent), radius, filt, scenario.dt)
    result = simulate(scenario, ctl, episodes=5000, seed=5)
    s = result.summary
    assert np.all(s.covered_steps == s.region_steps)
    reference = simulate(scenario, ReferenceController(), episodes=5000, seed=5)
    assert reference.summary.collided.sum() > 300  # the episodes do hold real conflicts
    assert np.all(s.stopped_at_collision[s.collided])
    assert s.collided.sum() < reference.summary.collided.sum() / 3


def test_clopper_pearson_known_values():
    lo, hi = clopper_pearson(5, 10)
    assert abs(lo - 0.187086) < 1e-5 and abs(hi - 0.812914) < 1e-5
    with pytest.raises(ValueError, match="need 0 <= k <= n and n > 0; got k=3, n=2"):
        clopper_pearson(3, 2)


def test_shard_store_misses_when_anything_the_shards_depend_on_changes(tmp_path, monkeypatch):
    base = dict(directory=tmp_path, scenario=OwnPartsCrosswalk(), controller=Cautious(), seed=0, episodes=100,
                shard_size=50, record=0)

    def key(**changes):
        return ShardStore(**{**base, **changes}).directory

    assert key() == key(scenario=OwnPartsCrosswalk(), controller=Cautious())
    keys = [key(), key(scenario=OwnPartsCrosswalk(walker=Walker(speed=2.0))),       # an agent parameter
            key(scenario=OwnPartsCrosswalk(d_safe=1.5)),                           # the scenario
            key(scenario=OwnPartsCrosswalk(vehicle=RoadVehicle1D(speed_max=10.0))),  # the system
            key(controller=ReferenceController()), key(seed=1), key(episodes=101), key(shard_size=25),
            key(record=5)]
    for cls, name, value in ((Walker, "sigma", 0.6), (Cautious, "gain", 0.7)):  # the user edits a class attribute
        with monkeypatch.context() as m:
            m.setattr(cls, name, value)
            keys.append(key())
    with monkeypatch.context() as m:  # the library's sources changed
        m.setattr(_io, "sources_digest", lambda: "edited")
        keys.append(key())
    # a parameter of the user's own in a subclass of a library model, and in a user's predictor
    # held by the library's controller (class-level)
    keys += [key(scenario=CrosswalkScenario(agent_model=DriftingPedestrian(drift=d))) for d in (0.0, 0.5)]
    sparc = lambda: SPARCController(StillPredictor(), np.ones(2), SafetyFilter(system=RoadVehicle1D(),  # noqa: E731
                                                                                 d_safe=1.0), 0.1)
    keys.append(key(controller=sparc()))
    with monkeypatch.context() as m:
        m.setattr(StillPredictor, "speed", 1.0)
        keys.append(key(controller=sparc()))
    assert len(set(keys)) == len(keys)


def test_a_controllers_fingerprint_sees_sets_and_not_the_standard_librarys_state(monkeypatch):
    import logging

    from sparc._io import fingerprint

    before = fingerprint(Logged())
    logging.getLogger("sparc.test.another").addHandler(logging.NullHandler())
    assert fingerprint(Logged()) == before
    monkeypatch.setattr(Logged, "lanes", {1, 3})
    assert fingerprint(Logged()) != before


def test_stored_shards_are_not_reused_after_the_pedestrian_model_changed(tmp_path, monkeypatch):
    """The issue's example: one parameter of a user's pedestrian model changed, the same store."""
    run = lambda store: simulate(WalkerCrosswalk(), ReferenceController(), episodes=400, seed=2,  # noqa: E731
                                 shard_size=200, store=store).summary.collision_step
    first = run(tmp_path)
    monkeypatch.setattr(Walker, "speed", 3.0)
    again = run(tmp_path)
    np.testing.assert_array_equal(again, run(None))
    assert not np.array_equal(again, first)


class _PlainScenario(Scenario):
    """A scenario written as a plain class: its configuration could not be stored with its results."""

    dt, steps, d_safe = 0.1, 10, 1.0
    system, agent, num_agents = RoadVehicle1D(), Walker(), 1

    def sample_initial(self, batch, rng):
        return InitialState(np.zeros((batch, 1)), rng.uniform(0, 5, (batch, 1, 2)), np.ones((batch, 1)))


def test_a_scenario_must_be_a_dataclass():
    with pytest.raises(TypeError, match=re.escape("_PlainScenario must be a dataclass (decorate it with "
                                                  "@dataclass(frozen=True, kw_only=True))")):
        _PlainScenario()


from dataclasses import dataclass  # noqa: E402


@dataclass(frozen=True, kw_only=True)
class _FollowerScenario(Scenario):
    """One agent far off the road, the vehicle at the controller's speed for 10 steps."""

    model: object
    dt: float = 0.1
    steps: int = 10
    d_safe: float = 1.0

    @property
    def system(self):
        return RoadVehicle1D(lane_y=0.0)

    @property
    def agent(self):
        return self.model

    @property
    def num_agents(self):
        return 1

    def sample_initial(self, batch, rng):
        return InitialState(np.zeros((batch, 1)), np.full((batch, 1, 2), 50.0), np.ones((batch, 1)))


def test_agents_may_see_the_control_of_the_current_step():
    """An agent that moves at the vehicle's velocity: with sees_control it matches the control applied in
    the same step, without it the previous step's (the default, as the paper's pedestrian)."""
    from sparc.agents import AgentModel
    from sparc.control import Action, Controller

    class Follower(AgentModel):
        def sample_velocity(self, vehicle_position, vehicle_velocity, y, rng):
            return np.repeat(vehicle_velocity[:, None, :], y.shape[1], axis=1)

    class SeesNow(Follower):
        sees_control = True

    class Ramp(Controller):  # speed t at step t
        def act(self, obs):
            return Action(u=np.full((len(obs.x), 1), float(obs.t)))

    for model, lag in ((Follower(), 1), (SeesNow(), 0)):
        scenario = _FollowerScenario(model=model)
        result = simulate(scenario, Ramp(), episodes=2, seed=0, record=2)
        steps = np.diff(result.trajectories.agent_position[0, :, 0, 0]) / scenario.dt  # the agent's speed per step
        expected = np.maximum(np.arange(scenario.steps) - lag, 0.0)
        np.testing.assert_allclose(steps[1:], expected[1:], atol=1e-9)


def test_an_agent_model_must_say_how_it_moves():
    from sparc.agents import AgentModel

    with pytest.raises(TypeError, match=re.escape("Nothing must define sample_velocity (a memoryless model) or step")):
        class Nothing(AgentModel):
            pass


def test_scenarios_take_your_agent_model_and_own_the_collision_body():
    from sparc.errors import ConfigError
    from sparc.models.scenarios import AuthorsScenario

    walker = Walker()
    for scenario in (CrosswalkScenario(agent_model=walker), AuthorsScenario(agent_model=walker)):
        assert scenario.agent is walker and scenario.to_dict()["agent"]["model"] == "Walker"
        result = simulate(scenario, ReferenceController(), episodes=20, seed=0)
        assert result.summary.length.min() >= 1
    with pytest.raises(ConfigError, match=re.escape("CrosswalkScenario.agent_model must be a sparc.agents.AgentModel "
                                                    "or None; got str")):
        CrosswalkScenario(agent_model="walker")
    wide = AuthorsScenario(vehicle_width=4.0)
    assert wide.agent.config.vehicle_width == 4.0  # the pedestrians see the body the collision test uses
    y = np.array([[[0.0, 14.5]]])  # 2.5 m beside the vehicle's point: inside the wide body's margin only
    p = np.array([[0.0, 12.0]])
    assert wide.collided(p, p, y, y)[0, 0] and not AuthorsScenario().collided(p, p, y, y)[0, 0]
    with pytest.raises(ConfigError, match=re.escape("set AuthorsScenario.vehicle_width, not "
                                                    "social_force['vehicle_width']")):
        AuthorsScenario(social_force={"vehicle_width": 2.0})


def test_stop_and_go_collection_brakes_waits_and_restarts():
    from sparc.models.scenarios import AuthorsScenario

    scenario = AuthorsScenario(reference_speed=None, reference_profile="stop_and_go", max_wait=2.0)
    x, y, reference = scenario.sample_initial(500, np.random.default_rng(0))
    speeds = np.stack([scenario.reference_control(t, x, reference)[:, 0] for t in range(scenario.steps)], axis=1)
    stop, go = reference[:, 1].astype(int), reference[:, 2].astype(int)
    assert np.all((0 <= stop) & (stop < 100) & (go - stop <= 20))
    for i in range(500):
        np.testing.assert_array_equal(speeds[i, stop[i]:go[i]], 0.0)
        np.testing.assert_array_equal(np.delete(speeds[i], np.arange(stop[i], go[i])), reference[i, 0])
    constant = AuthorsScenario(reference_speed=None)
    np.testing.assert_array_equal(constant.sample_initial(500, np.random.default_rng(0))[0:2][1], y)  # same starts
    with pytest.raises(ValueError, match="unknown AuthorsScenario.reference_profile 'wobbly'; choose one of"):
        AuthorsScenario(reference_profile="wobbly")
    with pytest.raises(ValueError, match=re.escape("AuthorsScenario.max_wait must be a finite number >= 0; got -1.0")):
        AuthorsScenario(max_wait=-1.0)


def _authors_controllers(agents: int, pedestrian_model: str = "released"):
    """An untrained one-step MLP under the CBF-QP and a 15-step one under the path filter (the
    speed of the closed loop does not depend on training; the bookkeeping is what is tested)."""
    from sparc.mlp import MLPPredictor
    from sparc.models.scenarios import AuthorsScenario
    from sparc.prediction import HorizonPredictor
    from sparc.safety import PathFilter

    scenario = AuthorsScenario(pedestrians=agents, pedestrian_model=pedestrian_model)
    features, k = 4 + 2 * agents, 15
    one = MLPPredictor(history=5, features=features, agents=agents)
    many = HorizonPredictor(MLPPredictor(history=5, features=features, agents=agents * k), k)
    cbf = SafetyFilter(system=scenario.system, d_safe=scenario.d_safe)
    path = PathFilter(system=scenario.system, d_safe=scenario.d_safe)
    radius = np.tile([0.3, 1.0], (k, 1))
    return scenario, [SPARCController(one, [0.3, 1.0], cbf, scenario.dt),
                      SPARCController(many, radius, path, scenario.dt, name="sparc_path")]


@pytest.mark.parametrize("agents, pedestrian_model", [(1, "released"), (3, "released"), (3, "paper")])
def test_episodes_whose_results_are_final_are_dropped_without_changing_a_number(agents, pedestrian_model, monkeypatch):
    """Rows-independent controllers stop acting for episodes that finished (and whose last
    multi-step region was scored), and the batch shrinks to the episodes still needed: every
    summary and recorded trajectory stays bit-identical."""
    from sparc.runtime import Runtime

    scenario, controllers = _authors_controllers(agents, pedestrian_model)  # the paper's draws noise
    sizes, batches = [], []
    act_batch = Runtime.act_batch

    def spy(self, x, y, u_ref, *, rows=None, present=None):
        sizes.append(len(x) if rows is None else len(rows))
        batches.append(len(x))
        return act_batch(self, x, y, u_ref, rows=rows, present=present)

    monkeypatch.setattr(Runtime, "act_batch", spy)
    for ctl in controllers:
        sizes.clear(), batches.clear()
        dropped = simulate(scenario, ctl, episodes=600, seed=5, shard_size=300, record=12)
        assert min(sizes) < 300, "no episode was dropped: the test tests nothing"
        assert min(batches) <= 150, "the batch never shrank: the test tests nothing"
        ctl.rows_independent = False  # the same controller acting for every episode, as before
        sizes.clear(), batches.clear()
        full = simulate(scenario, ctl, episodes=600, seed=5, shard_size=300, record=12)
        assert min(sizes) == min(batches) == 300
        for f in full.summary.__dataclass_fields__:
            np.testing.assert_array_equal(getattr(dropped.summary, f), getattr(full.summary, f), err_msg=f)
        for f in full.trajectories.__dataclass_fields__:
            np.testing.assert_array_equal(getattr(dropped.trajectories, f), getattr(full.trajectories, f), err_msg=f)


@dataclass(frozen=True, kw_only=True)
class _ChasedScenario(_FollowerScenario):
    """Episodes that finish at different steps (the vehicle past x = 2 at a speed in [1, 3]) while
    the agent, at the vehicle's velocity plus noise, keeps depending on its control."""

    steps: int = 30

    def sample_initial(self, batch, rng):
        return InitialState(np.zeros((batch, 1)), np.zeros((batch, 1, 2)), rng.uniform(1.0, 3.0, (batch, 1)))

    def finished(self, x, y):
        return x[:, 0] > 2.0


def test_a_dropped_episode_is_one_whose_last_region_was_scored():
    """The control of an episode that finished still moves the agents its last multi-step region
    is scored on; dropping it one step too early changes the horizon coverage counts."""
    from sparc.agents import AgentModel
    from sparc.control import Action, Controller
    from sparc.regions import BoxRegion

    class NoisyFollower(AgentModel):
        sees_control = True

        def sample_velocity(self, vehicle_position, vehicle_velocity, y, rng):
            return vehicle_velocity[:, None, :] + 0.5 * rng.standard_normal(y.shape)

    class HalfSpeed(Controller):  # half the reference, 4-step boxes on the agent's path at that speed
        rows_independent = True
        lead = 0.1 * np.arange(1, 5)

        def act(self, obs):
            u = 0.5 * obs.u_ref
            centre = obs.y[:, :, None, :] + self.lead[:, None] * np.stack([u, np.zeros_like(u)], -1)[:, :, None]
            half = np.c_[0.05 * np.arange(1, 5), np.full(4, 10.0)]
            return Action(u=u, region=BoxRegion(centre[:, :, 0], half[0]), horizon_region=BoxRegion(centre, half))

    scenario, ctl = _ChasedScenario(model=NoisyFollower()), HalfSpeed()
    dropped = simulate(scenario, ctl, episodes=400, seed=2, shard_size=400).summary
    ctl.rows_independent = False
    full = simulate(scenario, ctl, episodes=400, seed=2, shard_size=400).summary
    assert len(set(full.length)) > 3 and full.horizon_steps.sum() > 0
    for f in full.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(dropped, f), getattr(full, f), err_msg=f)


def test_agent_state_is_taken_by_rows_and_a_model_that_cannot_is_stepped_whole():
    """AgentModel.take indexes arrays on the batch axis, containers item by item; a model whose
    take raises NotImplementedError keeps every episode stepped, with the same numbers."""
    from sparc.agents import AgentModel
    from sparc.models.social_force import ReleasedSocialForcePedestrian

    state = (np.arange(6.0).reshape(3, 2), {"v": np.arange(3), "k": 2.0}, None)
    taken = AgentModel.take(ReleasedSocialForcePedestrian(), state, np.array([0, 2]))
    np.testing.assert_array_equal(taken[0], [[0.0, 1.0], [4.0, 5.0]])
    np.testing.assert_array_equal(taken[1]["v"], [0, 2])
    assert taken[1]["k"] == 2.0 and taken[2] is None

    class Whole(ReleasedSocialForcePedestrian):
        def take(self, state, rows):
            raise NotImplementedError

    from sparc.models.scenarios import AuthorsScenario

    scenario, (_, path) = _authors_controllers(3)
    whole = AuthorsScenario(pedestrians=3, pedestrian_model="released", agent_model=Whole(scenario.agent.config))
    a = simulate(scenario, path, episodes=300, seed=4, shard_size=300).summary
    b = simulate(whole, path, episodes=300, seed=4, shard_size=300).summary
    for f in a.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)


def test_draws_after_a_compaction_are_the_shards_and_other_draws_are_refused():
    from sparc.simulation import _Draws

    rows = np.array([1, 3])
    draws = _Draws(np.random.default_rng(0), 4, rows)
    full = np.random.default_rng(0).standard_normal((4, 2, 2))
    np.testing.assert_array_equal(draws.standard_normal((2, 2, 2)), full[rows])
    out = np.empty((2, 2, 2))
    assert draws.standard_normal(out=out) is out
    np.testing.assert_array_equal(out, np.random.default_rng(0).standard_normal((2, 4, 2, 2))[1][rows])
    with pytest.raises(ShapeError, match=re.escape("a size led by the batch axis (2 episodes still stepped); got size "
                                                   "(3,)")):
        draws.uniform(size=(3,))
    with pytest.raises(ShapeError, match="scalar parameters"):
        draws.normal(np.zeros(2), 1.0, (2,))
    with pytest.raises(AttributeError, match="got 'exponential'"):
        draws.exponential(1.0, (2,))


def test_rows_to_act_keeps_live_episodes_open_windows_recorded_ones_and_a_minimum():
    from sparc.simulation import MIN_ROWS, _rows_to_act

    first_dead = np.full(200, 100)
    first_dead[:150] = 10  # 150 episodes not live from step 10 on
    assert _rows_to_act(9, first_dead.copy(), 1, 0) is None  # all live
    # 50 live ones and the first 14 others up to MIN_ROWS = 64
    np.testing.assert_array_equal(_rows_to_act(10, first_dead.copy(), 1, 0),
                                  np.r_[np.arange(MIN_ROWS - 50), np.arange(150, 200)])
    assert _rows_to_act(12, first_dead.copy(), 4, 0) is None  # step 12 still moves the window made at step 9
    np.testing.assert_array_equal(_rows_to_act(13, first_dead.copy(), 4, 70), np.r_[np.arange(70), np.arange(150, 200)])


def test_only_a_rows_independent_controller_may_act_for_some_rows():
    from sparc.runtime import Runtime

    class Counting(ReferenceController):
        rows_independent = False

    runtime = Runtime(RoadVehicle1D(), Counting())
    runtime.reset(4)
    with pytest.raises(ValueError, match="'reference' is not rows_independent"):
        runtime.act_batch(np.zeros((4, 1)), np.zeros((4, 1, 2)), np.ones((4, 1)), rows=np.array([0, 2]))


def test_rows_independent_is_not_inherited_and_rows_are_checked_before_anything_changes():
    from sparc.runtime import Runtime

    class Subclass(ReferenceController):  # may keep state: must say rows_independent itself
        pass

    assert ReferenceController.rows_independent and not Subclass.rows_independent
    runtime = Runtime(RoadVehicle1D(), ReferenceController())
    runtime.reset(4)
    for rows in (np.array([2, 0]), np.array([0, 0]), np.array([0, 4]), np.array([True, False, True, False])):
        with pytest.raises(ValueError, match=r"rows must be increasing episode indices in \[0, 4\)"):
            runtime.act_batch(np.zeros((4, 1)), np.zeros((4, 1, 2)), np.ones((4, 1)), rows=rows)
    assert runtime._buffer.window is None  # refused before the history moved
    action = runtime.act_batch(np.zeros((4, 1)), np.zeros((4, 1, 2)), np.full((4, 1), 2, np.float32),
                               rows=np.array([1, 3]))
    assert action.u.dtype == np.float32 and action.u.shape == (4, 1)


def test_compiled_segment_distance_is_numpys_to_the_last_bit():
    """segment_distance against its numpy formula on random motions with zeros, signed zeros,
    NaN, infinities, huge and tiny values and agents moving with the vehicle (``dd = 0``)."""
    from sparc.scenarios import segment_distance

    def numpy_formula(p0, p1, y0, y1):
        d0 = y0 - p0[:, None, :]
        dd = (y1 - p1[:, None, :]) - d0
        d0x, d0y, ddx, ddy = d0[..., 0], d0[..., 1], dd[..., 0], dd[..., 1]
        den = ddx * ddx + ddy * ddy
        s = np.clip(-(d0x * ddx + d0y * ddy) / np.where(den > 0, den, 1.0), 0.0, 1.0)
        return np.hypot(d0x + s * ddx, d0y + s * ddy)

    rng = np.random.default_rng(5)
    special = np.array([0.0, -0.0, 1.0, np.nan, np.inf, -np.inf, 1e-300, 1e300])

    def draw(shape):
        a = rng.normal(size=shape) * 10.0 ** rng.integers(-5, 5, shape)
        odd = rng.random(shape) < 0.05
        a[odd] = rng.choice(special, odd.sum())
        return a

    p0, p1, y0, y1 = draw((20_000, 2)), draw((20_000, 2)), draw((20_000, 3, 2)), draw((20_000, 3, 2))
    y1[:500] = y0[:500] + (p1[:500] - p0[:500])[:, None]
    with np.errstate(all="ignore"):
        got, want = segment_distance(p0, p1, y0, y1), numpy_formula(p0, p1, y0, y1)
    np.testing.assert_array_equal(*(np.where(np.isnan(a), np.nan, a).view(np.uint64) for a in (got, want)))
    with pytest.raises(ShapeError, match=r"p0, p1 must be \(batch, 2\) and y0, y1 \(batch, N, 2\)"):
        segment_distance(p0, p1, y0[:10], y1)


def test_compiled_tally_counts_motion_as_numpy():
    """EpisodeTally's compiled first pass (speed, first collisions, stopped, speed sums, live steps)
    against its numpy formulas over steps with NaN and infinite velocities and dying episodes."""
    from sparc.control import Action
    from sparc.metrics import EpisodeTally

    rng = np.random.default_rng(8)
    batch, agents = 5000, 3
    tally = EpisodeTally(batch, agents, stopped_speed=0.5)
    step, stopped, speed_sum, live_steps = (np.full(batch, -1), np.zeros(batch, bool), np.zeros(batch),
                                            np.zeros(batch, int))
    death = rng.integers(0, 40, batch)
    for t in range(40):
        live = t < death
        velocity = rng.normal(size=(batch, 2)) * rng.choice([0.1, 1.0, 10.0], (batch, 1))
        velocity[rng.random(batch) < 0.01, 0] = rng.choice([np.nan, np.inf])
        collided = rng.random((batch, agents)) < 0.01
        tally.step(t, live, velocity, collided, np.zeros((batch, agents, 2)), Action(u=np.zeros((batch, 1))))
        speed = np.sqrt(np.einsum("bk,bk->b", velocity, velocity))
        new = np.any(collided, axis=1) & live & (step < 0)
        step[new], stopped[new] = t, speed[new] < 0.5
        with np.errstate(invalid="ignore"):
            speed_sum += speed * live
        live_steps += live
    np.testing.assert_array_equal(tally.collision_step, step)
    np.testing.assert_array_equal(tally.stopped, stopped)
    # a NaN's sign apart
    bits = [np.where(np.isnan(a), np.nan, a).view(np.uint64) for a in (tally.speed_sum, speed_sum)]
    np.testing.assert_array_equal(*bits)
    assert np.isnan(speed_sum).any() and np.isfinite(speed_sum).any()
    np.testing.assert_array_equal(tally.live_steps, live_steps)
    with pytest.raises(ShapeError, match=re.escape("a tally of 5000 episodes needs live (5000,), velocity (5000, 2) "
                                                   "and collided (5000, N); got (5000,), (5000, 1) and (5000, 3)")):
        tally.step(40, live, velocity[:, :1], collided, np.zeros((batch, agents, 2)), Action(u=np.zeros((batch, 1))))


def test_trajectories_of_disagreeing_shapes_are_refused():
    """The compiled readers (training windows, joint states) index without bounds checks: every
    array's shape must agree with the others', on construction and so on loading."""
    from sparc.simulation import Trajectories

    k, t, n = 2, 4, 1
    arrays = dict(vehicle_position=np.zeros((k, t + 1, 2)), vehicle_velocity=np.zeros((k, t + 1, 2)),
                  agent_position=np.zeros((k, t + 1, n, 2)), control=np.zeros((k, t, 1)),
                  region_lower=np.zeros((k, t, n, 2)), region_upper=np.zeros((k, t, n, 2)), length=np.full(k, t))
    Trajectories(**arrays)
    short = dict(arrays, vehicle_position=np.zeros((k, t, 2)), agent_position=np.zeros((k, t, n, 2)))
    with pytest.raises(ShapeError, match=re.escape("trajectories of K = 2 episodes, T = 4 steps and N = 1 agents need "
                                                   "vehicle_position (2, 5, 2), agent_position (2, 5, 1, 2); got "
                                                   "vehicle_position (2, 4, 2), agent_position (2, 4, 1, 2)")):
        Trajectories(**short)
    with pytest.raises(ShapeError, match=re.escape("need control (K, T, m) and agent_position (K, T+1, N, 2); got "
                                                   "(2, 4) and (2, 5, 1, 2)")):
        Trajectories(**dict(arrays, control=np.zeros((k, t))))


def test_compiled_pedestrian_mean_is_the_numpy_formula():
    """CoupledGaussianPedestrian.mean_velocity (two compiled passes around numpy's tanh and exp)
    against its numpy formula, value for value, over batch sizes and pedestrian counts whose buffers
    end mid-vector, with far, near, tiny and huge gaps, NaN and infinite inputs."""
    def numpy_formula(ped, p, v, y):
        c = ped.config
        rel_x, rel_y = y[..., 0] - p[:, None, 0], y[..., 1] - p[:, None, 1]
        speed = np.clip(v[:, None, 0] * (1.0 / ped.vehicle_speed_max), 0.0, 1.0)
        passed = 0.5 + 0.5 * np.tanh((0.5 / c.cutoff_length) * rel_x)
        tau = speed * passed * np.exp(np.maximum(rel_x, 0.0) * (-1.0 / c.reaction_length))
        near = np.exp(np.hypot(rel_x, rel_y) * (-1.0 / c.personal_space))
        e = (y[..., 0] - ped.crosswalk_centre) * (2.0 / ped.crosswalk_width)
        out = np.empty(y.shape)
        out[..., 0] = ((c.evade_speed * tau + c.keep_away_speed * near) * np.tanh(rel_x)
                       - c.centre_speed * np.tanh(e * e * e))
        out[..., 1] = (c.crossing_direction * c.walk_speed) * (1.0 - c.slow_down * tau)
        return out

    rng = np.random.default_rng(9)
    ped = CoupledGaussianPedestrian()
    for batch, agents in ((1, 1), (7, 3), (2001, 1), (333, 9)):
        p = np.stack([rng.uniform(-10, 90, batch), np.full(batch, 12.5)], 1)
        v = np.stack([rng.uniform(-2, 17, batch), np.zeros(batch)], 1)
        y = np.stack([rng.uniform(30, 54, (batch, agents)), rng.uniform(-5, 30, (batch, agents))], -1)
        y *= rng.choice([1.0, 1.0, 1e-3, 1e3], (batch, agents, 1))
        y[0, 0, 0], v[-1, 0] = np.nan, np.inf
        with np.errstate(all="ignore"):
            got, want = ped.mean_velocity(p, v, y), numpy_formula(ped, p, v, y)
        np.testing.assert_array_equal(*(np.where(np.isnan(a), np.nan, a).view(np.uint64) for a in (got, want)))
    with pytest.raises(ShapeError, match=r"y \(batch, N, 2\); got \(3, 2\), \(3, 2\) and \(2, 1, 2\)"):
        ped.mean_velocity(np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((2, 1, 2)))


def test_the_brake_reactive_pedestrian_is_the_paper_one_until_the_vehicle_brakes():
    """At a constant vehicle speed it is the paper's pedestrian, draw for draw; once the speed it sees
    drops by more than brake_drop in a step it crosses at rush_speed for the rest of the episode."""
    from sparc.checks import check_agent
    from sparc.models import BrakeReactivePedestrian, CoupledGaussianPedestrian

    agent, paper = BrakeReactivePedestrian(), CoupledGaussianPedestrian()
    check_agent(agent)
    p, y = np.array([[30.0, 12.5], [30.0, 12.5]]), np.array([[[42.0, 5.0]], [[42.0, 5.0]]])
    state = agent.initial_state(y, np.random.default_rng(0))
    a, b = np.random.default_rng(1), np.random.default_rng(1)
    for speed in (10.0, 10.0):
        v = np.array([[speed, 0.0], [speed, 0.0]])
        velocity, state = agent.step(p, v, y, state, a)
        np.testing.assert_array_equal(velocity, paper.sample_velocity(p, v, y, b))
    v = np.array([[10.0, 0.0], [9.5, 0.0]])  # the second episode's vehicle brakes
    velocity, state = agent.step(p, v, y, state, a)
    noise = paper.sample_velocity(p, v, y, b) - paper.mean_velocity(p, v, y)
    np.testing.assert_allclose(velocity[1, 0, 1] - noise[1, 0, 1], 3.0)
    np.testing.assert_array_equal(velocity[0], (paper.mean_velocity(p, v, y) + noise)[0])
    velocity, state = agent.step(p, np.array([[10.0, 0.0], [9.5, 0.0]]), y, state, a)  # it keeps rushing
    assert state[1].tolist() == [[False], [True]]
