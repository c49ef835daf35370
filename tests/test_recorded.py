import math
import re
import warnings
from pathlib import Path

import numpy as np
import pytest

from sparc.errors import ConfigError, FileFormatError
from sparc.prediction import history_windows
from sparc.recorded import (
    CITR_FPS,
    DUT_FPS,
    load_citr,
    load_ethucy_file,
    load_ethucy_scene,
    load_recorded,
    read_citr_csv,
    resample,
    split_by_clip,
)

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
PED_HEADER = "id,frame,label,x_est,y_est,vx_est,vy_est"
VEH_HEADER = "id,frame,label,x_est,y_est,psi_est,vel_est"


# ------------------------------------------------------------------------------- synthetic file writers

def write_citr(folder: Path, clip: str, peds: dict, vehicle=None, fps: float = CITR_FPS) -> Path:
    """``peds: {id: (frames, xy_image (n, 2))}``; ``vehicle: (frames, xy_image, psi_image, speed)``."""
    folder.mkdir(parents=True, exist_ok=True)
    lines = [PED_HEADER]
    for i, (frames, xy) in peds.items():
        v = np.gradient(xy, np.asarray(frames, float), axis=0) * fps if len(frames) > 1 else np.zeros_like(xy)
        lines += [",".join([str(i), str(int(f)), "ped"] + [repr(float(a)) for a in (*p, *q)])
                  for f, p, q in zip(frames, xy, v)]
    (folder / f"{clip}_traj_ped_filtered.csv").write_text("\n".join(lines) + "\n")
    if vehicle is not None:
        frames, xy, psi, speed = vehicle
        lines = [VEH_HEADER] + [",".join(["1", str(int(f)), "veh"] + [repr(float(a)) for a in (*p, h, s)])
                                for f, p, h, s in zip(frames, xy, psi, speed)]
        (folder / f"{clip}_traj_veh_filtered.csv").write_text("\n".join(lines) + "\n")
    return folder / f"{clip}_traj_ped_filtered.csv"


def write_ethucy(path: Path, tracks: dict) -> Path:
    """``tracks: {ped_id: (frames, xy (n, 2))}`` as ``frame\\tped_id\\tx\\ty`` rows sorted by frame."""
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = sorted((int(f), pid, x, y) for pid, (frames, xy) in tracks.items() for f, (x, y) in zip(frames, xy))
    path.write_text("".join(f"{f}\t{pid:.1f}\t{x:.4f}\t{y:.4f}\n" for f, pid, x, y in rows))
    return path


def linear_clip(tmp_path, psi=-0.5, speed=2.0):
    """One pedestrian ``x = 1 + 0.5 t, y_img = 10 - 0.2 t`` and a vehicle at constant heading and speed."""
    frames = np.arange(30, 121)
    t = frames / CITR_FPS
    ped = np.column_stack([1 + 0.5 * t, 10 - 0.2 * t])
    veh = np.column_stack([20 + speed * np.cos(psi) * t, 5 + speed * np.sin(psi) * t])
    write_citr(tmp_path, "lin_01", {7: (frames, ped)}, (frames, veh, np.full(len(t), psi), np.full(len(t), speed)))
    return load_citr(tmp_path, dt=0.1)


def synthetic_citr(root: Path, clips_per_group=4, peds=4, frames=150, seed=0, fps=CITR_FPS):
    """Clips in two scenario folders, recorded at ``fps``: pedestrians slow down when the vehicle is near,
    plus noise."""
    rng = np.random.default_rng(seed)
    for g in ("grp_a", "grp_b"):
        for c in range(clips_per_group):
            f = np.arange(10, 10 + frames)
            t = (f - f[0]) / fps
            speed = rng.uniform(1, 3)
            veh = np.column_stack([2 + speed * t, np.full(len(t), 8.0)])
            people = {}
            for i in range(peds):
                pos = np.array([rng.uniform(5, 12), rng.uniform(2, 4)])
                track = []
                for k in range(len(t)):
                    near = np.exp(-np.linalg.norm(veh[k] - pos) / 3)
                    pos = pos + np.array([0.0, 1.2 * (1 - near)]) / fps + rng.normal(0, 0.002, 2)
                    track.append(pos.copy())
                people[i + 1] = (f, np.array(track))
            write_citr(root / g, f"{g}_clip_{c:02d}", people, (f, veh, np.zeros(len(t)), np.full(len(t), speed)),
                       fps=fps)
    return root


def synthetic_ethucy(root: Path, scene="eth", seed=0):
    rng = np.random.default_rng(seed)
    for folder, files in (("train", 2), ("val", 2), ("test", 1)):
        for n in range(files):
            tracks = {}
            for pid in range(12):
                start = 10 * rng.integers(0, 20)
                frames = start + 10 * np.arange(15)
                v = rng.normal(0, 1, 2)
                tracks[pid + 1] = (frames, rng.uniform(0, 5, 2) + 0.4 * np.arange(15)[:, None] * v
                                   + rng.normal(0, 0.03, (15, 2)))
            write_ethucy(root / scene / folder / f"rec{n}_{folder}.txt", tracks)
    return root


# -------------------------------------------------------------------------------------- parsing, grid

def test_read_citr_returns_tracks_in_image_axes(tmp_path):
    path = write_citr(tmp_path, "c", {3: ([5, 6], np.array([[1.0, 2.0], [1.5, 2.5]]))})
    tracks = read_citr_csv(path, "ped")
    assert list(tracks) == [3]
    frames, values = tracks[3]
    np.testing.assert_array_equal(frames, [5, 6])
    np.testing.assert_allclose(values[:, :2], [[1.0, 2.0], [1.5, 2.5]])


def test_resampling_is_exact_on_linear_motion_and_flips_y(tmp_path):
    data = linear_clip(tmp_path)
    (clip,) = data.clips
    (track,) = clip.tracks
    t0 = 30 / CITR_FPS
    np.testing.assert_allclose(track.t, t0 + 0.1 * np.arange(len(track)), atol=1e-12)
    assert track.t[-1] <= 120 / CITR_FPS + 1e-9 and len(track) == 31
    np.testing.assert_allclose(track.position[:, 0], 1 + 0.5 * track.t, atol=1e-12)
    np.testing.assert_allclose(track.position[:, 1], -(10 - 0.2 * track.t), atol=1e-12)  # y up
    np.testing.assert_allclose(track.velocity(data.dt), np.tile([0.5, 0.2], (30, 1)), atol=1e-9)


def test_vehicle_state_is_joined_at_the_same_times_in_y_up_axes(tmp_path):
    psi, speed = -0.5, 2.0  # image axes: moving right and up the screen (y_image decreasing)
    (track,) = linear_clip(tmp_path, psi, speed).clips[0].tracks
    expected = np.column_stack([20 + speed * np.cos(psi) * track.t, -(5 + speed * np.sin(psi) * track.t)])
    np.testing.assert_allclose(track.vehicle_position, expected, atol=1e-12)
    np.testing.assert_allclose(track.vehicle_heading, 0.5)
    np.testing.assert_allclose(track.vehicle_speed, speed)
    np.testing.assert_allclose(track.vehicle_velocity, np.tile([2 * math.cos(0.5), 2 * math.sin(0.5)], (31, 1)))
    # the velocity from heading and speed is the derivative of the position: one convention for both
    np.testing.assert_allclose(np.diff(track.vehicle_position, axis=0) / 0.1, track.vehicle_velocity[:-1], atol=1e-9)


def test_heading_is_interpolated_through_the_wrap(tmp_path):
    frames = np.arange(0, 61)
    t = frames / CITR_FPS
    psi_img = (3.0 + 0.2 * t + np.pi) % (2 * np.pi) - np.pi  # crosses +pi -> -pi
    ped = np.column_stack([t, t])
    veh = np.column_stack([t, t])
    write_citr(tmp_path, "wrap", {1: (frames, ped)}, (frames, veh, psi_img, np.ones(len(t))))
    (track,) = load_citr(tmp_path, dt=0.1).clips[0].tracks
    expected = -(3.0 + 0.2 * track.t)
    np.testing.assert_allclose(np.cos(track.vehicle_heading), np.cos(expected), atol=1e-9)
    np.testing.assert_allclose(np.sin(track.vehicle_heading), np.sin(expected), atol=1e-9)
    assert np.all(track.vehicle_heading >= -np.pi) and np.all(track.vehicle_heading < np.pi)


def test_tracks_are_split_at_gaps_and_never_interpolated_across(tmp_path):
    frames = np.r_[np.arange(0, 31), np.arange(61, 91)]
    xy = np.column_stack([frames / CITR_FPS, np.zeros(len(frames))])
    write_citr(tmp_path, "gap", {1: (frames, xy)})
    tracks = load_citr(tmp_path, dt=0.1, max_gap=0.1).clips[0].tracks
    assert [tr.piece for tr in tracks] == [0, 1]
    assert tracks[0].t[-1] <= 30 / CITR_FPS + 1e-9 and tracks[1].t[0] >= 61 / CITR_FPS - 1e-9
    # with a tolerance above the gap the track stays whole
    assert len(load_citr(tmp_path, dt=0.1, max_gap=1.5).clips[0].tracks) == 1


def test_resample_pieces_and_grid_alignment():
    pieces = resample([0.0, 0.4, 0.8, 2.0, 2.4], np.arange(5.0)[:, None], dt=0.4, t0=0.0, max_gap=0.4)
    assert [k.tolist() for k, _ in pieces] == [[0, 1, 2], [5, 6]]
    assert [v[:, 0].tolist() for _, v in pieces] == [[0.0, 1.0, 2.0], [3.0, 4.0]]
    assert resample([0.05], [[1.0]], dt=0.1, t0=0.0, max_gap=0.1) == []  # between two grid times


def test_clip_without_vehicle_has_zero_vehicle_part(tmp_path):
    write_citr(tmp_path, "p2p_01", {1: (np.arange(40), np.column_stack([np.arange(40) / 30, np.zeros(40)]))})
    (clip,) = load_citr(tmp_path).clips
    assert not clip.has_vehicle and clip.files == (str(tmp_path / "p2p_01_traj_ped_filtered.csv"),)
    z = clip.tracks[0].joint_states()
    assert z.shape == (len(clip.tracks[0]), 6) and np.all(z[:, :4] == 0)


def test_ethucy_at_its_native_step_keeps_every_row_and_interpolates_finer(tmp_path):
    frames = 780 + 10 * np.arange(6)
    xy = np.column_stack([np.arange(6) * 0.5, np.arange(6) * -0.2])
    path = write_ethucy(tmp_path / "rec.txt", {1: (frames, xy), 2: (frames[2:], xy[2:] + 1)})
    clip = load_ethucy_file(path)
    assert [len(tr) for tr in clip.tracks] == [6, 4] and not clip.has_vehicle
    np.testing.assert_allclose(clip.tracks[0].position, xy, atol=1e-12)
    np.testing.assert_allclose(clip.tracks[1].t, frames[2:] / 25.0, atol=1e-12)
    fine = load_ethucy_file(path, dt=0.2)
    np.testing.assert_allclose(fine.tracks[0].position[1], (xy[0] + xy[1]) / 2, atol=1e-12)
    np.testing.assert_allclose(fine.tracks[0].velocity(0.2), np.tile([1.25, -0.5], (10, 1)), atol=1e-9)


def test_samples_are_windows_of_recorded_joint_states(tmp_path):
    data = linear_clip(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a long enough track gives no warning
        s = data.samples(4)
    (track,) = data.tracks
    assert s.windows.shape == (len(track) - 4, 4, 6) and s.targets.shape == (len(track) - 4, 1, 2)
    z = track.joint_states()
    np.testing.assert_allclose(s.windows, history_windows(z[None, :-1], 4)[0, 3:], atol=1e-5)
    np.testing.assert_array_equal(s.step, np.arange(3, len(track) - 1))
    np.testing.assert_allclose(s.windows[:, -1], z[3:-1], atol=1e-5)  # the window ends at Z_t
    assert s.by_track(s.targets).shape == (1, len(track) - 4, 1, 2)
    with pytest.warns(UserWarning, match=re.escape("1 of 1 tracks have fewer than history + horizon = 41 states")):
        with pytest.raises(ValueError, match=re.escape("no track has history + horizon = 41 states")):
            data.samples(40)


def test_multi_step_targets_are_mean_velocities_over_the_next_steps(tmp_path):
    data = linear_clip(tmp_path)
    s = data.samples(4, horizon=5)
    (track,) = data.tracks
    assert s.targets.shape == (len(track) - 4 - 4, 5, 2)  # steps t = 3 .. T - 6
    np.testing.assert_allclose(s.targets, np.broadcast_to([0.5, 0.2], s.targets.shape), atol=1e-9)
    t = s.step[-1]
    np.testing.assert_allclose(track.position[t] + 5 * 0.1 * s.targets[-1, 4], track.position[-1], atol=1e-12)


# ------------------------------------------------------------------------------------------------ split

def test_split_by_clip_is_disjoint_complete_stratified_and_seeded(tmp_path):
    data = load_citr(synthetic_citr(tmp_path, frames=40), dt=0.1)
    parts = split_by_clip(data, {"train": 0.5, "cal": 0.25, "test": 0.25}, seed=3)
    names = {k: {c.name for c in v.clips} for k, v in parts.items()}
    assert not (names["train"] & names["cal"]) and not (names["train"] & names["test"]) \
        and not (names["cal"] & names["test"])
    assert set().union(*names.values()) == {c.name for c in data.clips}
    for k, n in (("train", 2), ("cal", 1), ("test", 1)):  # 4 clips per scenario folder
        assert [c.group for c in parts[k].clips].count("grp_a") == n
    for part in parts.values():  # a clip's tracks all stay with it
        assert {tr.clip for tr in part.tracks} == {c.name for c in part.clips}
    again = split_by_clip(data, {"train": 0.5, "cal": 0.25, "test": 0.25}, seed=3)
    assert {k: {c.name for c in v.clips} for k, v in again.items()} == names
    other = split_by_clip(data, {"train": 0.5, "cal": 0.25, "test": 0.25}, seed=4)
    assert {k: {c.name for c in v.clips} for k, v in other.items()} != names


def test_split_errors(tmp_path):
    data = load_citr(synthetic_citr(tmp_path, clips_per_group=1, frames=40), dt=0.1)
    with pytest.raises(ValueError, match=re.escape("fractions must sum to 1; got {'train': 0.5, 'test': 0.4}")):
        split_by_clip(data, {"train": 0.5, "test": 0.4})
    with pytest.raises(ValueError, match=re.escape("splits ['cal'] would receive no clip: 2 clips are too few for "
                                                   "fractions {'train': 0.5, 'cal': 0.1, 'test': 0.4}; each split "
                                                   "needs about fraction * clips >= 1")):
        split_by_clip(data, {"train": 0.5, "cal": 0.1, "test": 0.4})


def test_split_by_clip_deals_groups_of_one_or_two_clips_across_splits(tmp_path):
    """Two groups of one clip each: the old per-group rounding gave both to train (0.75 rounds to 1) and cal
    nothing; dealt as one stream, each split gets one. Groups of 1 and 2 clips at 3/4, 1/4 likewise."""
    one = load_citr(synthetic_citr(tmp_path / "a", clips_per_group=1, frames=40), dt=0.1)
    parts = split_by_clip(one, {"train": 0.75, "cal": 0.25}, seed=0)
    assert (len(parts["train"].clips), len(parts["cal"].clips)) == (1, 1)
    three = load_citr(synthetic_citr(tmp_path / "b", clips_per_group=2, frames=40), dt=0.1)
    three = three.select([c.name for c in three.clips][1:])  # groups of 1 and 2 clips
    for seed in range(5):
        parts = split_by_clip(three, {"train": 0.75, "cal": 0.25}, seed=seed)
        assert (len(parts["train"].clips), len(parts["cal"].clips)) == (2, 1)


# ----------------------------------------------------------------------------------------------- errors

BAD_PED_FILES = [
    ("", "{path} is empty; expected the header line 'id,frame,label,x_est,y_est,vx_est,vy_est'"),
    ("id,frame,x,y\n1,2,3,4\n", "{path}, line 1: expected the header 'id,frame,label,x_est,y_est,vx_est,vy_est'; "
                                "got 'id,frame,x,y'"),
    (PED_HEADER + "\n", "{path} holds no data rows; expected lines of id, frame, label, x_est, y_est, vx_est, vy_est"),
    (PED_HEADER + "\n1,1,ped,1.0,2.0,0.1,0.1\n1,2,ped,1.1,2.0\n",
     "{path}, line 3: expected 7 comma-separated fields (id, frame, label, x_est, y_est, vx_est, vy_est); "
     "got 5 in '1,2,ped,1.1,2.0'"),
    (PED_HEADER + "\n1,1,ped,abc,2.0,0.1,0.1\n", "{path}, line 2: field 'x_est' must be a number; got 'abc'"),
    (PED_HEADER + "\n1,1,ped,1.0,nan,0.1,0.1\n", "{path}, line 2: field 'y_est' must be finite; got 'nan'"),
    (PED_HEADER + "\n1,1.5,ped,1.0,2.0,0.1,0.1\n", "{path}, line 2: field 'frame' must be an integer; got '1.5'"),
    (PED_HEADER + "\n1,1,veh,1.0,2.0,0.1,0.1\n", "{path}, line 2: field 'label' must be 'ped'; got 'veh'"),
    (PED_HEADER + "\n1,1,ped,1.0,2.0,0.1,0.1\n1,2,ped,1.0,2.0,0.1,0.1\n1,1,ped,9.0,2.0,0.1,0.1\n",
     "{path}, lines 2 and 4: track 1 has two different rows for frame 1; expected one row per track and frame"),
]


@pytest.mark.parametrize("content,message", BAD_PED_FILES)
def test_bad_citr_files_name_file_line_expected_and_received(tmp_path, content, message):
    path = tmp_path / "x_traj_ped_filtered.csv"
    path.write_text(content)
    with pytest.raises(FileFormatError, match=re.escape(message.format(path=path))):
        load_citr(tmp_path)


def test_bad_vehicle_files(tmp_path):
    write_citr(tmp_path, "c", {1: (np.arange(5), np.zeros((5, 2)))})
    veh = tmp_path / "c_traj_veh_filtered.csv"
    veh.write_text(PED_HEADER + "\n1,1,veh,1,2,0,1\n")
    with pytest.raises(FileFormatError, match=re.escape(f"{veh}, line 1: expected the header '{VEH_HEADER}'")):
        load_citr(tmp_path)


@pytest.mark.parametrize("content,message", [
    ("780\t1.0\t8.46\n", "{path}, line 1: expected 4 tab- or space-separated fields (frame, ped_id, x, y); got 3 in "
                         "'780\\t1.0\\t8.46'"),
    ("780\t1.0\t8.46\t3.59\n790\t1.5\t8.5\t3.6\n", "{path}, line 2: field 'ped_id' must be an integer; got '1.5'"),
    ("780\t1.0\t8.46\t3.5x\n", "{path}, line 1: field 'y' must be a number; got '3.5x'"),
    ("\n\n", "{path} holds no data rows; expected lines of frame, ped_id, x, y"),
])
def test_bad_ethucy_files(tmp_path, content, message):
    path = tmp_path / "rec.txt"
    path.write_text(content)
    with pytest.raises(FileFormatError, match=re.escape(message.format(path=path))):
        load_ethucy_file(path)


def test_exact_duplicates_are_skipped_with_a_warning(tmp_path):
    path = tmp_path / "rec.txt"
    path.write_text("780\t1.0\t8.0\t3.0\n790\t1.0\t8.5\t3.0\n790\t1.0\t8.5\t3.0\n")
    with pytest.warns(UserWarning, match=re.escape(f"{path}: skipped 1 exact duplicate rows (same track, frame")):
        clip = load_ethucy_file(path)
    assert len(clip.tracks[0]) == 2


def test_missing_data_and_grid_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match=re.escape(f"CITR/DUT data folder not found: {tmp_path / 'nope'}")):
        load_citr(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match=re.escape(f"no '*_traj_ped_filtered.csv' files under {tmp_path}")):
        load_citr(tmp_path)
    with pytest.raises(FileNotFoundError, match=re.escape(f"ETH/UCY scene folder {tmp_path / 'eth' / 'train'} holds "
                                                          "no '*.txt' files")):
        load_ethucy_scene(tmp_path, "eth")
    with pytest.raises(ValueError, match=re.escape("unknown ETH/UCY scene 'paris'; choose one of 'eth'")):
        load_ethucy_scene(tmp_path, "paris")
    with pytest.raises(ConfigError, match=re.escape("max_gap must be >= one frame, 1/fps = 0.03337 s; got 0.01")):
        load_citr(tmp_path, max_gap=0.01)
    with pytest.raises(ValueError, match=re.escape("dt must be a finite number > 0; got -0.1")):
        load_citr(tmp_path, dt=-0.1)


def test_orphan_vehicle_file_is_reported(tmp_path):
    write_citr(tmp_path, "c", {1: (np.arange(5), np.zeros((5, 2)))})
    (tmp_path / "lonely_traj_veh_filtered.csv").write_text(VEH_HEADER + "\n1,1,veh,1,2,0,1\n")
    with pytest.warns(UserWarning, match=re.escape("vehicle files without a pedestrian file are ignored")):
        load_citr(tmp_path)


def test_pedestrian_states_after_the_vehicle_left_are_kept_without_context(tmp_path):
    f = np.arange(0, 61)
    write_citr(tmp_path, "c", {1: (f, np.zeros((61, 2)))}, (f[:31], np.zeros((31, 2)), np.zeros(31), np.ones(31)))
    (track,) = load_citr(tmp_path).clips[0].tracks
    assert len(track) == 21 and track.vehicles.shape == (21, 1, 6)
    np.testing.assert_array_equal(track.vehicle_present, track.t <= 30 / CITR_FPS + 1e-9)
    assert np.all(track.vehicle_speed[~track.vehicle_present] == 0)  # the nearest-vehicle view: zeros


def write_dut(folder: Path, clip: str, peds: dict, vehicles: dict) -> None:
    """A DUT-layout clip: ``vehicles: {id: (frames, xy_image (n, 2))}`` in one vehicle file, speeds from the path."""
    write_citr(folder, clip, peds, fps=DUT_FPS)
    lines = [VEH_HEADER]
    for i, (frames, xy) in vehicles.items():
        v = np.gradient(xy, np.asarray(frames, float), axis=0) * DUT_FPS
        psi = np.arctan2(v[:, 1], v[:, 0])
        lines += [",".join([str(i), str(int(f)), "veh"] + [repr(float(a)) for a in (*p, h, np.hypot(*q))])
                  for f, p, h, q in zip(frames, xy, psi, v)]
    (folder / f"{clip}_traj_veh_filtered.csv").write_text("\n".join(lines) + "\n")


def test_dut_layout_several_vehicles_entering_and_leaving(tmp_path):
    f = np.arange(0, 240)  # 10 s at 23.976 fps
    t = f / DUT_FPS
    ped = np.column_stack([1 + 0.8 * t, 5 + 0 * t])
    cars = {i: (f[20 * i:20 * i + 100], np.column_stack([30 - 3 * t[20 * i:20 * i + 100], np.full(100, 2.0 + i)]))
            for i in range(1, 8)}  # 7 ids, up to 5 at once, entering and leaving
    write_dut(tmp_path, "intersection_01", {1: (f, ped)}, cars)
    write_dut(tmp_path, "roundabout_02", {4: (f, ped)}, {3: cars[3]})
    write_dut(tmp_path, "roundabout_03", {4: (f, ped)}, {})
    (tmp_path / "roundabout_03_traj_veh_filtered.csv").unlink()
    (tmp_path / "intersection_04_traj_veh_filtered.csv").write_text(VEH_HEADER + "\n1,1,veh,1,2,0,1\n")
    with pytest.warns(UserWarning, match=re.escape("vehicle files without a pedestrian file are ignored")):
        data = load_recorded(tmp_path, "dut", dt=0.1, max_gap=0.1)
    assert data.format == "dut" and [c.group for c in data.clips] == ["intersection", "roundabout", "roundabout"]
    assert [c.has_vehicle for c in data.clips] == [True, True, False]
    (track,) = data.clips[0].tracks
    assert track.vehicles.shape == (len(track), 7, 6) and len(data.clips[0].vehicle_paths) == 7
    present = np.isfinite(track.vehicles[:, :, 0])
    for m in range(7):  # vehicle m + 1 is present exactly in its frames
        start, stop = (20 * (m + 1)) / DUT_FPS, (20 * (m + 1) + 99) / DUT_FPS
        np.testing.assert_array_equal(present[:, m], (track.t >= start - 1e-9) & (track.t <= stop + 1e-9))
    assert present.sum(axis=1).max() == 5
    np.testing.assert_allclose(track.velocity(0.1), np.tile([0.8, 0.0], (len(track) - 1, 1)), atol=1e-9)
    # the nearest present vehicle: the lowest lane (smallest y distance to the pedestrian at y_up = -5)
    s = data.samples(3)
    assert s.vehicles.shape == (len(s), 7, 6) and s.has_vehicle.any() and not s.has_vehicle.all()
    row = np.flatnonzero(s.has_vehicle)[0]
    d = np.linalg.norm(s.vehicles[row, :, :2] - s.windows[row, -1, 4:6], axis=1)
    np.testing.assert_allclose(s.windows[row, -1, :2], s.vehicles[row, np.nanargmin(d), :2], atol=1e-5)
    np.testing.assert_allclose(track.vehicles[present][:, 2], -3.0, atol=1e-6)  # v_x from heading and speed


def test_frame_rate_is_checked_against_the_velocity_columns(tmp_path):
    """Issue 13 item 7: a 23.976 fps folder read as CITR (29.97 fps) used to load with speeds 1.25x too high."""
    f = np.arange(0, 100)
    write_citr(tmp_path, "x_01", {1: (f, np.column_stack([f / DUT_FPS, 0 * f]))}, fps=DUT_FPS)
    path = tmp_path / "x_01_traj_ped_filtered.csv"
    with pytest.raises(FileFormatError, match=re.escape(
            f"{path}: its velocity columns imply 23.98 frames per second, but it is read at 29.97 fps (format "
            "'citr'); expected a rate within 10 % of the one used. Choose the format recorded at that rate (citr "
            "29.97, dut 23.976, ethucy 25) or pass its fps")):
        load_citr(tmp_path)
    with pytest.raises(FileFormatError, match=re.escape("imply 23.98 frames per second, but it is read at 29.97 fps")):
        load_recorded(tmp_path, "citr", dt=0.1, max_gap=0.1)
    (track,) = load_recorded(tmp_path, "dut", dt=0.1, max_gap=0.1).tracks
    np.testing.assert_allclose(track.velocity(0.1), np.tile([1.0, 0.0], (len(track) - 1, 1)), atol=1e-9)


def test_load_recorded_formats(tmp_path):
    write_ethucy(tmp_path / "rec.txt", {1: (10 * np.arange(6), np.zeros((6, 2)))})
    assert load_recorded(tmp_path, "ethucy", dt=0.4, max_gap=0.4).clips[0].name == "rec"
    with pytest.raises(ValueError, match=re.escape("unknown format 'csv'; choose one of 'citr', 'dut', 'ethucy'")):
        load_recorded(tmp_path, "csv", dt=0.1, max_gap=0.1)
    with pytest.raises(FileNotFoundError, match=re.escape(f"ETH/UCY folder {tmp_path / 'eth'} holds no '*.txt'")):
        load_recorded(tmp_path / "eth", "ethucy", dt=0.4, max_gap=0.4)


# ------------------------------------------------------------------------------------------- real data

def _shared(sub: str) -> Path:
    path = SHARED / sub
    if not path.is_dir():
        pytest.skip(f"recorded data not found at {path}")
    return path


def test_real_citr_clips_and_axis_convention():
    data = load_citr(_shared("citr/trajectories_filtered"), dt=0.1)
    assert data.summary()["clips"] == 38 and data.summary()["clips_with_vehicle"] == 26
    vehicle_clips = [c for c in data.clips if c.has_vehicle]
    assert all(len({tr.ped_id for tr in c.tracks}) == 8 for c in vehicle_clips)
    assert not any(c.has_vehicle for c in data.clips if c.group.startswith("p2p"))
    # y up: the velocity from the file's heading and speed agrees in sign with the position's derivative
    for clip in vehicle_clips:
        tr = clip.tracks[0]
        slope = np.gradient(tr.vehicle_position, 0.1, axis=0)
        big = np.abs(slope) > 0.5
        assert np.mean(np.sign(slope[big]) == np.sign(tr.vehicle_velocity[big])) > 0.9, clip.name


def test_real_ethucy_eth_scene_keeps_every_row_at_dt_0_4():
    root = _shared("ethucy")
    parts = load_ethucy_scene(root, "eth")
    assert [c.name for c in parts["test"].clips] == ["biwi_eth"]
    assert parts["test"].summary() == {"clips": 1, "clips_with_vehicle": 0, "tracks": 360, "states": 5492}
    raw = np.loadtxt(root / "eth" / "test" / "biwi_eth.txt")
    tr = parts["test"].clips[0].tracks[0]
    rows = raw[raw[:, 1] == tr.ped_id]
    np.testing.assert_allclose(tr.position, rows[:, 2:], atol=1e-12)
    np.testing.assert_allclose(tr.t, rows[:, 0] / 25.0, atol=1e-9)
