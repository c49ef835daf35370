"""Routes, the path filter along a route, recordings to a fit, and shadow mode (sparc fit / sparc shadow)."""

import json
import math

import numpy as np
import pytest

from sparc.cli import main
from sparc.errors import ConfigError
from sparc.models import RoadVehicle1D
from sparc.recorded import Clip, fit_splits, load_recorded, parse_source, track_dataset
from sparc.regions import BoxRegion
from sparc.routes import Route, RouteVehicle1D
from sparc.safety import PathFilter
from sparc.shadow import ShadowConfig, egos

CITR_FPS = 29.97


# ------------------------------------------------------------------------------------------ routes

def test_route_positions_tangents_and_ends_in_closed_form():
    route = Route([[0.0, 0.0], [3.0, 0.0], [3.0, 0.0], [3.0, 4.0]])  # a repeated point (a stop) is merged
    assert route.length == 7.0 and route.segments == 2
    np.testing.assert_allclose(route.position(np.array([-1.0, 0.0, 3.0, 5.0, 9.0])),
                               [[-1, 0], [0, 0], [3, 0], [3, 2], [3, 6]])
    np.testing.assert_allclose(route.tangent(np.array([1.0, 3.0, 8.0])), [[1, 0], [0, 1], [0, 1]])
    with pytest.raises(ConfigError, match="a route needs two distinct points; got 1 distinct of 3"):
        Route([[1.0, 2.0]] * 3)


def test_route_vehicle_moves_along_its_route():
    system = RouteVehicle1D(route=Route([[0.0, 0.0], [0.0, 10.0]]), speed_max=5.0)
    x = np.array([[2.0]])
    np.testing.assert_allclose(system.position(x), [[0.0, 2.0]])
    np.testing.assert_allclose(system.velocity(x, np.array([[3.0]])), [[0.0, 3.0]])
    np.testing.assert_allclose(system.step(x, np.array([[3.0]]), 0.5), [[3.5]])


def test_straight_route_filter_equals_the_road_vehicle_filter():
    """A route along the road lane: the route filter and the exact straight-path filter agree."""
    rng = np.random.default_rng(0)
    route = Route([[-100.0, 12.5], [0.0, 12.5], [50.0, 12.5], [300.0, 12.5]])
    on_route = PathFilter(system=RouteVehicle1D(route=route, speed_max=15.0), d_safe=1.0)
    on_road = PathFilter(system=RoadVehicle1D(speed_max=15.0), d_safe=1.0)
    tau = np.tile(np.arange(1, 4) * 0.5, 2)
    for _ in range(100):
        x = rng.uniform(-10, 40, (4, 1))
        region = BoxRegion(rng.uniform([-5, 5], [80, 20], (4, 6, 2)), rng.uniform(0.1, 3, (4, 6, 2)))
        u_ref = rng.uniform(0, 15, (4, 1))
        a, b = on_route(x + 100, u_ref, region, tau), on_road(x, u_ref, region, tau)
        np.testing.assert_allclose(a.u, b.u, atol=1e-7)
        np.testing.assert_array_equal(a.feasible, b.feasible)


def _grid_oracle(route, s, tau, centre, half, d, u_ref, top, n=40001):
    """The admissible speed nearest ``u_ref`` on a dense grid of ``[0, top]`` (None: none)."""
    grid = np.linspace(0.0, top, n)
    point = route.position(s + grid[:, None] * tau[None])
    dist = BoxRegion(np.broadcast_to(centre, point.shape), np.broadcast_to(half, point.shape)).distance(point)[0]
    ok = (dist >= d).all(axis=1)
    return grid[ok][np.argmin(abs(grid[ok] - u_ref))] if ok.any() else None, grid[1] - grid[0]


def test_route_filter_against_a_dense_grid_on_curved_routes():
    """Random curved routes with boxes along them (tight, blocked and clear): the filter's speed is
    admissible along the true route, and none on a dense grid is nearer the reference; infeasible
    exactly where the grid admits nothing."""
    rng = np.random.default_rng(1)
    kinds = {"feasible": 0, "infeasible": 0, "changed": 0}
    for _ in range(150):
        heading = np.cumsum(rng.normal(0, 0.6, 25))
        route = Route(np.cumsum(np.c_[np.cos(heading), np.sin(heading)] * rng.uniform(0.2, 2, (25, 1)), axis=0))
        top, k = 5.0, 8
        f = PathFilter(system=RouteVehicle1D(route=route, speed_max=top), d_safe=0.5)
        s = rng.uniform(0, 0.7 * route.length)
        tau = np.arange(1, k + 1) * 0.3
        centre = route.position(s + rng.uniform(0, top, k) * tau) + rng.normal(0, 1.5, (k, 2))
        half = rng.uniform(0.05, 1.0, (k, 2))
        u_ref = rng.uniform(0, top)
        result = f(np.array([[s]]), np.array([[u_ref]]), BoxRegion(centre[None], half[None]), tau)
        best, step = _grid_oracle(route, s, tau, centre, half, 0.5, u_ref, top)
        if best is None:
            assert not result.feasible[0]
            kinds["infeasible"] += 1
            continue
        assert result.feasible[0]
        assert result.h[0].min() >= -1e-9
        assert abs(result.u[0, 0] - u_ref) <= abs(best - u_ref) + step
        kinds["feasible"] += 1
        kinds["changed"] += bool(result.active[0])
    assert min(kinds.values()) >= 10, kinds


def test_route_filter_at_a_joint_and_tight():
    """A box whose grown region holds the route's corner: the corner's speed is excluded (the
    intervals of the two segments overlap there); a box exactly d_safe from the path admits it."""
    route = Route([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    f = PathFilter(system=RouteVehicle1D(route=route, speed_max=20.0), d_safe=1.0)
    tau = np.array([1.0])
    # the corner (10, 0) at u = 10 is 0.71 m from the box [10.5, 10.9] x [-0.9, -0.5]: excluded, though it
    # ends both segments' open intervals
    corner = f(np.array([[0.0]]), np.array([[10.0]]), BoxRegion(np.array([[[10.7, -0.7]]]), np.array([0.2, 0.2])), tau)
    assert corner.u[0, 0] != 10.0 and corner.feasible[0]
    assert corner.h[0, 0] >= -1e-9
    tight = f(np.array([[0.0]]), np.array([[5.0]]), BoxRegion(np.array([[[5.0, 1.5]]]), np.array([0.5, 0.5])), tau)
    assert tight.u[0, 0] == 5.0 and tight.feasible[0] and abs(tight.h[0, 0]) < 1e-12


def test_route_filter_faults_and_absent_boxes():
    route = Route([[0.0, 0.0], [10.0, 0.0]])
    f = PathFilter(system=RouteVehicle1D(route=route, speed_max=5.0), d_safe=1.0)
    region = BoxRegion(np.array([[[3.0, 0.0], [np.nan, np.nan]]]), np.array([0.5, 0.5]))
    tau = np.array([1.0, 1.0])
    absent = f(np.array([[0.0]]), np.array([[4.0]]), region, tau, present=np.array([[False, False]]))
    assert absent.u[0, 0] == 4.0 and absent.feasible[0] and np.isinf(absent.h).all()
    fault = f(np.array([[0.0]]), np.array([[4.0]]), region, tau)
    assert fault.fault[0] and not fault.feasible[0] and fault.u[0, 0] == 0.0 and np.isnan(fault.h).all()


# ---------------------------------------------------------------------------------- small recordings

def _write_citr(folder, clips: int, seed: int = 0, stop: bool = True):
    """CITR-like clips under ``folder/vci_front``: a vehicle along x (stopping for a second if
    ``stop``) and 4 pedestrians crossing its path, in image axes (y down), velocity columns at 29.97 fps."""
    rng = np.random.default_rng(seed)
    root = folder / "vci_front"
    root.mkdir(parents=True)
    frames = np.arange(0, 150)
    for c in range(clips):
        name = f"front_interaction_{c + 1:02d}"
        speed = np.full(len(frames), rng.uniform(1.5, 3.0)) / CITR_FPS
        if stop:
            speed[50:80] = 0.0
        x = np.cumsum(speed)
        lines = ["id,frame,label,x_est,y_est,psi_est,vel_est"]
        lines += [f"0,{f},veh,{x[i]:.6f},{-0.0:.6f},0.0,{speed[i] * CITR_FPS:.6f}" for i, f in enumerate(frames)]
        (root / f"{name}_traj_veh_filtered.csv").write_text("\n".join(lines) + "\n")
        lines = ["id,frame,label,x_est,y_est,vx_est,vy_est"]
        for p in range(4):
            start = rng.integers(0, 40)
            walk = rng.uniform(0.8, 1.5) / CITR_FPS
            x0, y0 = rng.uniform(3, 8), rng.uniform(-6, -3)  # y up: below the road, walking up
            for f in frames[start:]:
                n = f - start
                y_up = y0 + walk * n + 0.02 * math.sin(0.1 * n + p)
                sway = x0 + 0.05 * math.sin(0.07 * n + 2 * p)
                vx = 0.0035 * math.cos(0.07 * n + 2 * p) * CITR_FPS
                lines.append(f"{p + 1},{f},ped,{sway:.6f},{-y_up:.6f},{vx:.6f},{-walk * CITR_FPS:.6f}")
        (root / f"{name}_traj_ped_filtered.csv").write_text("\n".join(lines) + "\n")
    return folder


def _write_ethucy(folder, files: int, seed: int = 0, lonely: bool = False):
    """ETH/UCY-like ``frame ped_id x y`` recordings (one annotation every 10 frame ids), pedestrians
    arriving and leaving; ``lonely``: one more pedestrian annotated once (a track of one state)."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True)
    for i in range(files):
        rows = []
        for p in range(12):
            start, length = rng.integers(0, 30), rng.integers(12, 30)
            pos, vel = rng.uniform(0, 10, 2), rng.normal(0, 1.2, 2)
            for n in range(length):
                pos = pos + 0.4 * vel + rng.normal(0, 0.03, 2)
                rows.append((10 * (start + n), p, pos[0], pos[1]))
        if lonely:
            rows.append((100, 99, 5.0, 5.0))
        rows.sort()
        (folder / f"scene{i}.txt").write_text("".join(f"{f}\t{p}\t{x:.4f}\t{y:.4f}\n" for f, p, x, y in rows))
    return folder


def test_track_dataset_one_episode_per_track_and_the_vehicle_where_present(tmp_path):
    data = load_recorded(_write_citr(tmp_path / "citr", 1), "citr", dt=0.1, max_gap=0.1)
    ds = track_dataset(data, {"recording": "test"})
    assert len(ds) == len(data.tracks) == 4
    traj = ds.trajectories
    for i, tr in enumerate(data.tracks):
        np.testing.assert_array_equal(traj.agent_position[i, :len(tr), 0], tr.position)
        assert np.isnan(traj.agent_position[i, len(tr):]).all() and traj.length[i] == len(tr) - 1
        np.testing.assert_array_equal(traj.vehicle_position[i, :len(tr)], tr.vehicle_position)


def test_fit_splits_hold_out_test_clips_and_key_the_content(tmp_path):
    root = _write_citr(tmp_path / "citr", 6)
    data = load_recorded(root, "citr", dt=0.1, max_gap=0.1)
    parts = fit_splits(data, test=1 / 3, seed=0)
    clips = parts["train"].scenario["recording"]["clips"]
    named = [c for v in clips.values() for c in v]
    assert len(clips["test"]) == 2 and sorted(named) == sorted(c.name for c in data.clips)  # disjoint, all
    assert all(p.scenario == parts["train"].scenario for p in parts.values())
    digest = parts["train"].scenario["recording"]["content"]
    assert sorted(digest) == sorted(c.name for c in data.clips)
    ped = next(root.rglob("*_ped_filtered.csv"))
    text = ped.read_text().rstrip("\n")
    ped.write_text(text[:-1] + ("1" if text[-1] != "1" else "2") + "\n")  # the last velocity digit
    changed = fit_splits(load_recorded(root, "citr", dt=0.1, max_gap=0.1), test=1 / 3, seed=0)
    assert changed["train"].scenario["recording"]["content"] != digest


def test_egos_of_a_clip_without_pedestrians_or_moving_vehicle():
    empty = Clip("c", "g", ("f",), 0.1, True, (), ((np.arange(3) * 0.1, np.zeros((3, 2))),))
    found, why = egos(empty, ShadowConfig())
    assert found == [] and why == ["c: no pedestrian track"]


def test_parse_source_refuses_unknown_formats():
    assert parse_source("citr:/a/b") == ("citr", parse_source("/a/b", "citr")[1])
    with pytest.raises(ConfigError, match="data 'xyz:/a' names no format; write FORMAT:PATH with FORMAT one of"):
        parse_source("xyz:/a")


# ------------------------------------------------------------------------------ the two commands

def _run(argv, capsys):
    code = main(argv)
    return code, capsys.readouterr()


def test_sparc_fit_and_shadow_on_vehicle_clips(tmp_path, capsys):
    """CITR-like clips with a vehicle that stops: fit on 6, replay the 2 held out; every pedestrian
    state at an ego step gets a region, the filter's speeds are within bounds, latencies recorded."""
    root = _write_citr(tmp_path / "citr", 8)
    fitted = tmp_path / "f.sparc"
    code, out = _run(["fit", "--data", f"citr:{root}", "--test-fraction", "0.25", "--horizon-s", "1.0",
                      "--epochs", "2", "--out", str(fitted), "--quiet"], capsys)
    assert code == 0, out.err
    code, out = _run(["shadow", "--fitted", str(fitted), "--data", f"citr:{root}", "--alpha", "0.2",
                      "--out", str(tmp_path / "shadow"), "--quiet"], capsys)
    assert code == 0, out.err
    summary = json.loads((tmp_path / "shadow" / "summary.json").read_text())
    assert summary["clips"] == 2 and summary["egos"] == 2  # the held-out clips only
    assert summary["agent_steps"] == summary["pedestrian_states_with_ego"] > 0
    assert summary["max_agents"] == 4 and summary["agents"] == 8
    assert 0 <= summary["coverage_ci"][0] <= summary["coverage"] <= summary["coverage_ci"][1] <= 1
    assert summary["nominal"] == 0.8 and summary["horizon"] == 10
    assert set(summary["latency_ms"]) == {"p50", "p95", "max"}
    assert summary["aci"] is not None and len(summary["per_clip"]) == 2
    assert (tmp_path / "shadow" / "shadow.png").stat().st_size > 0
    code, out = _run(["shadow", "--fitted", str(fitted), "--data", f"citr:{root}", "--include-seen", "--alpha", "0.2",
                      "--out", str(tmp_path / "all"), "--quiet"], capsys)
    assert code == 0 and json.loads((tmp_path / "all" / "summary.json").read_text())["clips"] == 8
    code, out = _run(["shadow", "--fitted", str(fitted), "--data", f"citr:{root}", "--alpha", "0.2", "--footprint",
                      "1.2", "0.6", "--out", str(tmp_path / "body"), "--quiet"], capsys)
    body = json.loads((tmp_path / "body" / "summary.json").read_text())
    assert code == 0 and body["interventions"] >= summary["interventions"]  # a body is harder to keep clear


def test_shadow_replays_the_recorded_speed_and_stops(tmp_path):
    """The ego's state is the recorded arc length; where the vehicle stood still its recorded speed is 0."""
    from sparc.pipeline import FitConfig, fit
    from sparc.shadow import shadow

    root = _write_citr(tmp_path / "citr", 5)
    data = load_recorded(root, "citr", dt=0.1, max_gap=0.1)
    fitted = fit(None, FitConfig(predictor="constant_velocity", history=4, horizon=5), data=fit_splits(data, seed=1))
    result = shadow(fitted, data.select([data.clips[0].name]), ShadowConfig(alpha=0.2))
    ego = result.egos[0]
    assert (ego.u == 0).sum() >= 8 and np.all(ego.u >= 0)
    np.testing.assert_allclose(ego.route.position(ego.s), data.clips[0].vehicle_paths[0][1], atol=1e-9)
    steps = result.steps
    assert np.all((steps["filtered"] >= 0) & (steps["filtered"] <= ego.route.length))
    assert np.all(steps["largest"] >= 0)


def test_sparc_fit_and_shadow_without_vehicles(tmp_path, capsys):
    """ETH/UCY-like scenes: the vehicle-free fit, a virtual ego, agents arriving and leaving, a track of one state."""
    train = _write_ethucy(tmp_path / "train", 4, seed=0)
    test = _write_ethucy(tmp_path / "test", 1, seed=5, lonely=True)
    fitted = tmp_path / "f.sparc"
    code, out = _run(["fit", "--data", f"ethucy:{train}", "--horizon-s", "1.2", "--history", "4", "--epochs", "2",
                      "--out", str(fitted), "--quiet"], capsys)
    assert code == 0, out.err
    from sparc.pipeline import FittedSPARC

    loaded = FittedSPARC.load(fitted)
    assert loaded.predictor.model.fallback is None and not loaded.predictor.model.config.vehicle  # vehicle-free
    code, out = _run(["shadow", "--fitted", str(fitted), "--data", f"ethucy:{test}", "--alpha", "0.2", "--speed",
                      "4", "--out", str(tmp_path / "shadow"), "--quiet"], capsys)
    assert code == 0, out.err
    summary = json.loads((tmp_path / "shadow" / "summary.json").read_text())
    assert summary["agent_steps"] == summary["pedestrian_states"] == summary["pedestrian_states_with_ego"]
    assert summary["agents"] == 13 and summary["judged_agent_steps"] < summary["agent_steps"]
    assert 1 <= summary["max_agents"] < 13  # they come and go
    assert summary["calibration"][0]["class"] == 1


@pytest.mark.parametrize("argv, message", [
    (["fit", "--data", "nope:/x", "--out", "f.sparc"], "data 'nope:/x' names no format; write FORMAT:PATH"),
    (["fit", "--data", "citr:/does/not/exist", "--out", "f.sparc"],
     "--data 'citr:/does/not/exist': citr folder not found: '/does/not/exist'"),
    (["fit", "--data", "citr:.", "--out", "f.sparc", "--test-fraction", "1.5"], "--test-fraction must be in [0, 1)"),
    (["shadow", "--fitted", "missing.sparc", "--data", "citr:.", "--out", "o"], "--fitted must be a saved fit"),
    (["shadow", "--fitted", "missing.sparc", "--data", "citr:.", "--out", "o", "--alpha", "2"], "alpha"),
])
def test_bad_recording_commands_are_refused_in_one_line(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, out = _run(argv, capsys)
    assert code == 2 and out.err.count("\n") == 1 and message in out.err, out.err


def test_vehicle_free_fit_never_sees_the_vehicle(tmp_path, capsys):
    """``--predictor vehicle_free``: the coupled model's fallback alone, on data with a vehicle."""
    from sparc.pipeline import FittedSPARC

    root = _write_citr(tmp_path / "citr", 5)
    fitted = tmp_path / "f.sparc"
    code, out = _run(["fit", "--data", f"citr:{root}", "--predictor", "vehicle_free", "--horizon-s", "0.5",
                      "--epochs", "2", "--out", str(fitted), "--quiet"], capsys)
    assert code == 0, out.err
    model = FittedSPARC.load(fitted).predictor.model
    assert model.fallback is None and not model.config.vehicle


def test_track_dataset_of_tracks_of_one_state():
    """Tracks of one state: one episode each, of no step, the state kept."""
    from sparc.recorded import RecordedData, Track

    track = Track("c", 1, 0, np.array([3]), np.array([0.3]), np.array([[1.0, 2.0]]), np.full((1, 0, 6), np.nan))
    ds = track_dataset(RecordedData("ethucy", 0.4, (Clip("c", "g", ("f",), 0.4, False, (track,)),)), {})
    traj = ds.trajectories
    assert traj.length.tolist() == [0] and traj.agent_position.shape == (1, 2, 1, 2)
    np.testing.assert_array_equal(traj.agent_position[0, 0, 0], [1.0, 2.0])
    assert np.isnan(traj.agent_position[0, 1]).all() and np.isnan(traj.vehicle_position).all()
