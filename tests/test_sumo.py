"""SPARC in Eclipse SUMO: the crossing network, the ego driven through libsumo, persons that come and go."""

import numpy as np
import pytest

from sparc.control import ReferenceController
from sparc.errors import ConfigError
from sparc.regions import BoxRegion
from sparc.safety import PathFilter
from sparc.simulation import simulate

pytest.importorskip("libsumo")

from sparc.integrations.sumo import PersonModel, SumoError, SumoScenario, sumo_driver  # noqa: E402

SHORT = dict(steps=40, warmup=8.0, max_batch=4)


def test_the_ego_moves_in_sumo_exactly_as_sparc_steps_it():
    scenario = SumoScenario(**SHORT)
    rng = np.random.default_rng(0)
    x, y, reference = scenario.sample_initial(3, rng)
    world = scenario.agent.initial_state(y, rng)
    speeds = np.array([2.0, 5.0, 9.0])
    for t in range(20):
        world.drive(speeds)
        world.positions()
    front = world.ego_front()
    np.testing.assert_allclose(front - 0.5 * scenario.ego_length, x[:, 0] + 20 * scenario.dt * speeds, atol=1e-9)


def test_short_episodes_run_with_persons_coming_and_going_and_repeat_on_a_seed():
    scenario = SumoScenario(**SHORT)
    a = simulate(scenario, ReferenceController(), episodes=6, seed=3, record=6)
    b = simulate(scenario, ReferenceController(), episodes=6, seed=3, record=6)
    present = np.isfinite(a.trajectories.agent_position[..., 0])
    assert present.any() and (present[:, 1:] != present[:, :-1]).any()  # persons arrive and leave
    np.testing.assert_array_equal(np.nan_to_num(a.trajectories.agent_position, nan=-1.0),
                                  np.nan_to_num(b.trajectories.agent_position, nan=-1.0))
    np.testing.assert_array_equal(a.summary.collided, b.summary.collided)


def test_more_persons_than_slots_is_an_error_naming_the_seed():
    scenario = SumoScenario(**SHORT, slots=1, persons=PersonModel(rate=2.0))
    with pytest.raises(SumoError, match=r"crossing \d+ has more than slots = 1 persons present .* seeded \d+"):
        simulate(scenario, ReferenceController(), episodes=2, seed=0)


def test_footprint_collision_in_closed_form():
    scenario = SumoScenario(**SHORT)
    p = np.array([[50.0, -1.6]])
    half_length, half_width = scenario.footprint
    r = 0.5 * scenario.persons.width
    beside = np.array([[[50.0, -1.6 - half_width - r + 0.01], [50.0, -1.6 - half_width - r - 0.01],
                        [50.0 + half_length + r - 0.01, -1.6], [np.nan, np.nan]]])
    np.testing.assert_array_equal(scenario.collided(p, p, beside, beside), [[True, False, True, False]])


def test_sumo_driver_runs_the_same_episodes():
    scenario = SumoScenario(**SHORT)
    out = sumo_driver(scenario, 5, seed=3)
    assert set(out) == {"collided", "stopped_collision", "sumo_collision", "mean_speed", "pass_time", "steps"}
    assert out["collided"].shape == (5,) and np.all(out["mean_speed"] >= 0) and np.all(out["steps"] > 0)


def test_scenario_options_are_checked():
    with pytest.raises(ConfigError, match="SumoScenario.start must lie before the crossing"):
        SumoScenario(start=(10.0, 80.0))
    with pytest.raises(ConfigError, match="at most max_batch = 4 crossings at once; got a batch of 5"):
        SumoScenario(**SHORT).sample_initial(5, np.random.default_rng(0))


def test_path_filter_footprint_is_boxes_grown_by_the_body():
    """A vehicle moving along x: the footprint (a, b) gives the answers of boxes grown by (a, b)."""
    from sparc.models import RoadVehicle1D

    rng = np.random.default_rng(2)
    system = RoadVehicle1D(speed_max=12.0)
    body = PathFilter(system=system, d_safe=0.5, footprint=(2.25, 0.9))
    point = PathFilter(system=system, d_safe=0.5)
    tau = np.arange(1, 6) * 0.3
    for _ in range(50):
        centre = rng.uniform([0, 5], [60, 20], (3, 5, 2))
        half = rng.uniform(0.1, 1.5, (3, 5, 2))
        x, u_ref = rng.uniform(0, 30, (3, 1)), rng.uniform(0, 12, (3, 1))
        a = body(x, u_ref, BoxRegion(centre, half), tau)
        b = point(x, u_ref, BoxRegion(centre, half + np.array([2.25, 0.9])), tau)
        np.testing.assert_array_equal(a.u, b.u)
    with pytest.raises(ConfigError, match=r"footprint must be \(half length, half width\) >= 0 in m; got \(1.0,\)"):
        PathFilter(system=system, d_safe=0.5, footprint=(1.0,))


def test_benchmark_writes_its_rows_and_resumes(tmp_path):
    """``sparc benchmark sumo``'s run at toy sizes: every controller's row with the fields a reader
    needs, and a second run reuses the stored fits and shards."""
    import json

    from sparc.closed_loop import ClosedLoopConfig
    from sparc.studies.sumo import SumoBenchmarkConfig, run

    config = SumoBenchmarkConfig(episodes=8, alpha=0.3, history=3, horizon=5, train_trajectories=12,
                                 val_trajectories=6, cal_trajectories=24, scenario=SumoScenario(**SHORT),
                                 margins=(0.2,),
                                 closed_loop=ClosedLoopConfig(trajectories=12, certify_trajectories=12,
                                                              max_iterations=2))
    first = run(config, tmp_path)
    rows = {r["controller"]: r for r in first["rows"]}
    assert list(rows) == ["reference", "sumo_driver", "sparc_coupled_open_loop", "sparc_coupled_closed_loop",
                          "sparc_decoupled", "sparc_constant_velocity", "sparc_coupled_open_loop_margin_0.2"]
    for r in rows.values():
        assert {"controller", "collision_rate", "collision_ci", "mean_speed", "coverage", "coverage_ci",
                "nominal"} <= set(r)
    assert rows["reference"]["nominal"] is None and rows["sparc_coupled_open_loop"]["nominal"] == 0.7
    assert json.loads((tmp_path / "results.json").read_text())["rows"] == first["rows"]
    assert (tmp_path / "episode.png").exists() and (tmp_path / "table.md").read_text().count("\n") == 9
    fits = sorted(p.name for p in (tmp_path / "fits").iterdir())
    again = run(config, tmp_path)
    assert again["rows"] == first["rows"] and sorted(p.name for p in (tmp_path / "fits").iterdir()) == fits
    assert again["timings_s"]["fit_coupled"] < first["timings_s"]["fit_coupled"]
