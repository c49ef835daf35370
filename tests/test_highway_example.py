"""examples/highway.py: SPARC in front of a policy in highway-env's highway-fast-v0 (needs the
``highway`` extra; the ``test`` extra includes it)."""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("highway_env")

from sparc.checks import check_system

SCRIPT = Path(__file__).resolve().parents[1] / "examples" / "highway.py"


def _load():
    spec = importlib.util.spec_from_file_location("highway_example", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


hw = _load()


@pytest.fixture(scope="module")
def small_run():
    return hw.run(small=True, seed=0)


def test_ego_is_a_conformant_system():
    states = np.random.default_rng(0).normal([0.0, 0.0, 25.0], [50.0, 10.0, 5.0], size=(8, 3))
    check_system(hw.EGO, states=states)


def test_ego_model_matches_highway_env_within_the_stated_bound():
    """One 0.2 s step of highway-env's ego and of HighwayEgo.step agree to ``a dt^2 / 2`` along the
    road (Euler against the exact double integrator) and exactly across it and in speed; the agents
    are the vehicles within range, with stable ids."""
    env = hw.make_env(10.0, observation="LidarObservation")
    env.reset(seed=3)
    state = hw.VehiclesInRange()
    dt = 1 / hw.FREQUENCY
    for a in (2.0, -3.0, 0.5, -5.0):
        x, y, ids = state(env)
        env.step(np.array([a], dtype=np.float32))
        x_next, y_next, ids_next = state(env)
        predicted = hw.EGO.step(x[None], np.array([[a]]), dt)[0]
        assert abs(x_next[0] - predicted[0]) <= 0.5 * abs(a) * dt ** 2 + 1e-9
        np.testing.assert_allclose(x_next[1:], predicted[1:], atol=1e-9)
        assert 0 < len(ids) == len(y) and y.shape[1] == 2 and len(set(ids)) == len(ids)
        assert np.all(np.hypot(*(y_next - x_next[:2]).T) <= hw.SENSING_RANGE)
        assert len(set(ids) & set(ids_next)) > 0  # the same vehicles keep their ids from step to step
    env.close()


def test_episode_steps_is_where_highway_env_truncates():
    env = hw.make_env(2.0, observation="LidarObservation")
    env.reset(seed=1)
    steps, done = 0, False
    while not done:
        _, _, terminated, truncated, _ = env.step(np.zeros(1, dtype=np.float32))
        steps += 1
        done = terminated or truncated
    env.close()
    assert not terminated and steps == hw.episode_steps(2.0)


def test_small_run_compares_the_policies_on_the_same_seeds(small_run):
    rows, sizes = small_run["rows"], hw.Sizes.small()
    assert len(small_run["seeds"]) == sizes.episodes
    assert [r["filtered"] for r in rows.values()] == [False, True]
    for r in rows.values():
        assert r["episodes"] == sizes.episodes
        assert 0 <= r["collisions_other"] <= r["collisions"] <= r["episodes"]
        low, high = r["ci95"]
        assert low <= r["collisions"] / r["episodes"] <= high
        assert r["distance"] > 0 and 0 < r["mean_speed"] < 40
        assert r["steps"] <= sizes.episodes * hw.episode_steps(sizes.duration)
    alone, behind = rows.values()
    assert alone["collisions"] > 0  # these seeds are dangerous for the policy alone
    assert alone["active"] == alone["infeasible"] == 0
    assert 0 < behind["active"] <= behind["steps"]  # the filter acted
    assert behind["infeasible"] <= behind["active"]
    table = hw.table(rows).splitlines()
    assert len(table) == 2 + len(rows) and all(line.count("|") == table[0].count("|") for line in table)


def test_small_run_filter_collides_no_more_than_the_intervals_allow(small_run):
    alone, behind = small_run["rows"].values()
    assert behind["ci95"][0] <= alone["ci95"][1], (behind, alone)
