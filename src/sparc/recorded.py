"""Recorded pedestrians: ETH/UCY and CITR/DUT files as joint trajectories for the predictor.

Conventions, fixed here once for every format:

* **Units.** Metres, seconds, m/s. A file's frame id ``f`` is at time ``f / fps``.
* **Axes.** x right, **y up**. ETH/UCY world coordinates are used as given. CITR/DUT files are in
  image axes (origin top-left, y down); the loader flips them once: ``y = -y_image``,
  ``psi = -psi_image``, ``v_y = -v_y_image``.
* **Time grid.** Every clip is resampled onto ``t_k = t_0 + k dt`` with ``t_0`` the clip's earliest
  frame time, by linear interpolation in time within each track; two consecutive rows of a track
  farther apart than ``max_gap`` seconds are never interpolated across: the track is split there
  into *pieces* (each a :class:`Track`). Headings are unwrapped before interpolation.
* **Vehicles.** A vehicle file may hold several vehicle ids (DUT: up to 7 per clip, entering and
  leaving mid-clip). Each vehicle's state (position, heading ``psi``, speed ``s`` and planar
  velocity ``v = s (cos psi, sin psi)``, all from the file) is interpolated onto the same grid, and
  **every vehicle present at ``t_k`` is context for every pedestrian at ``t_k``**:
  :attr:`Track.vehicles` ``(T, M, 6)`` holds all ``M`` vehicles of the clip, NaN where one is
  absent. Pedestrian states with no vehicle present are kept (no context). Clips without a
  vehicle file (ETH/UCY, CITR ``p2p_*``) have ``M = 0``; :attr:`Clip.has_vehicle` tells them apart.
* **Joint state.** ``Z_t = (p_t, v_t, Y_t)`` (the *nearest present* vehicle's position and
  velocity, zeros when none is present, and the pedestrian position), ``F = 6``, as
  :func:`sparc.prediction.joint_state` with ``N = 1``; the target at step ``t`` is the
  pedestrian's mean velocity over the next ``j`` steps ``(Y_{t+j} - Y_t) / (j dt)`` in m/s,
  ``j = 1..k``.
* **Frame rate.** Each named format has its own (:data:`FORMAT_FPS`). Where the files carry their
  own velocity columns (CITR/DUT pedestrian files: ``vx_est, vy_est``), the loader checks the rate:
  the least-squares ``fps_hat = sum(v . d) / sum(d . d)`` over consecutive rows, ``d`` the position
  change per frame id, must lie within :data:`FPS_TOLERANCE` of the rate used, else
  :class:`FileFormatError` names both (a 23.976 fps folder read at 29.97 fps would make every
  speed 1.25x too high).

Nothing is dropped silently: exact duplicate rows, track pieces without a grid point and
pedestrian samples outside the vehicle's recorded times are reported with :func:`warnings.warn`;
conflicting duplicates and malformed or partial files raise :class:`FileFormatError`
(a ``ValueError``) naming the file, the line, what was expected and what was received.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import re
import warnings
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from sparc._validation import check_positive, check_positive_int
from sparc.errors import ConfigError, FileFormatError, ShapeError
from sparc.prediction import history_windows, joint_state

__all__ = ["CITR_FPS", "DUT_FPS", "ETHUCY_FPS", "FORMAT_FPS", "FORMAT_DEFAULTS", "FPS_TOLERANCE", "ETHUCY_SCENES",
           "CITR_PED_HEADER", "CITR_VEH_HEADER", "Track", "Clip", "RecordedData", "Samples", "resample",
           "read_citr_csv", "read_ethucy_txt", "load_citr", "load_ethucy_file", "load_ethucy_scene", "load_recorded",
           "parse_source", "pool", "split_by_clip", "clip_digest", "track_dataset", "fit_splits"]

CITR_FPS = 29.97
DUT_FPS = 23.976
#: ETH/UCY frame ids count video frames at 25 fps; annotations every 10 ids = 0.4 s.
ETHUCY_FPS = 25.0
#: Frame ids per second of each named format.
FORMAT_FPS = {"citr": CITR_FPS, "dut": DUT_FPS, "ethucy": ETHUCY_FPS}
#: Each named format's default grid: ``dt`` and ``max_gap`` (s; 0.4 s is ETH/UCY's annotation step).
FORMAT_DEFAULTS = {"citr": {"dt": 0.1, "max_gap": 0.1}, "dut": {"dt": 0.1, "max_gap": 0.1},
                   "ethucy": {"dt": 0.4, "max_gap": 0.4}}
#: Largest relative mismatch ``|fps_hat / fps - 1|`` between the rate the velocity columns imply and
#: the rate used. The filtered CITR files imply 28.5-29.6 fps against 29.97 (the filter lags by a few
#: per cent); DUT read as CITR implies about 0.77 of the rate used.
FPS_TOLERANCE = 0.1
ETHUCY_SCENES = ("eth", "hotel", "univ", "zara1", "zara2")
CITR_PED_HEADER = ("id", "frame", "label", "x_est", "y_est", "vx_est", "vy_est")
CITR_VEH_HEADER = ("id", "frame", "label", "x_est", "y_est", "psi_est", "vel_est")
_PED_SUFFIX, _VEH_SUFFIX = "_traj_ped_filtered.csv", "_traj_veh_filtered.csv"
_ETHUCY_FIELDS = ("frame", "ped_id", "x", "y")
_ETHUCY_FOLDERS = {"train": "train", "cal": "val", "test": "test"}
_GRID_TOL = 1e-6  # in units of dt: a row this close to a grid time is on it


@dataclass(frozen=True)
class Track:
    """One pedestrian track piece on its clip's time grid, joined with every vehicle of the clip.

    ``k: (T,)`` grid indices (consecutive), ``t: (T,)`` s; ``position: (T, 2)`` m;
    ``vehicles: (T, M, 6)`` the clip's ``M`` vehicles ``(x, y, v_x, v_y, psi, s)`` (m, m/s, rad in
    ``[-pi, pi)``, m/s), NaN where vehicle ``m`` is not present at that step.
    """

    clip: str
    ped_id: int
    piece: int
    k: np.ndarray
    t: np.ndarray
    position: np.ndarray
    vehicles: np.ndarray

    def __len__(self) -> int:
        return len(self.k)

    def _nearest(self) -> np.ndarray:
        """The nearest present vehicle's state at each step, zeros where none: ``(T, 6)``."""
        d = np.linalg.norm(self.vehicles[:, :, :2] - self.position[:, None, :], axis=-1)
        present = np.isfinite(d)
        pick = np.argmin(np.where(present, d, np.inf), axis=1) if self.vehicles.shape[1] else np.zeros(len(self), int)
        out = np.zeros((len(self), 6))
        rows = np.flatnonzero(present.any(axis=1))
        out[rows] = self.vehicles[rows, pick[rows]]
        return out

    @property
    def vehicle_present(self) -> np.ndarray:
        """``(T,)`` bool: some vehicle is present at the step."""
        return np.isfinite(self.vehicles[:, :, 0]).any(axis=1)

    @property
    def vehicle_position(self) -> np.ndarray:
        """The nearest present vehicle's position ``(T, 2)`` m (zeros where none)."""
        return self._nearest()[:, 0:2]

    @property
    def vehicle_velocity(self) -> np.ndarray:
        """The nearest present vehicle's velocity ``(T, 2)`` m/s (zeros where none)."""
        return self._nearest()[:, 2:4]

    @property
    def vehicle_heading(self) -> np.ndarray:
        """The nearest present vehicle's heading ``(T,)`` rad (zeros where none)."""
        return self._nearest()[:, 4]

    @property
    def vehicle_speed(self) -> np.ndarray:
        """The nearest present vehicle's speed ``(T,)`` m/s (zeros where none)."""
        return self._nearest()[:, 5]

    def joint_states(self) -> np.ndarray:
        """``Z_t = (p_t, v_t, Y_t)`` for every step: ``(T, 6)``."""
        return joint_state(self.vehicle_position, self.vehicle_velocity, self.position[:, None, :])

    def velocity(self, dt: float) -> np.ndarray:
        """Next-step pedestrian velocity ``(Y_{t+1} - Y_t) / dt``: ``(T - 1, 2)`` m/s."""
        return np.diff(self.position, axis=0) / dt


@dataclass(frozen=True)
class Clip:
    """One recording: its pedestrian tracks on the grid and (if any) the vehicle's own path.

    ``group``: the CITR scenario folder (e.g. ``vci_front``), the DUT scene type (``intersection``,
    ``roundabout``: the clip name without its number) or the ETH/UCY recording name, used to
    stratify splits. ``vehicle_paths``: per vehicle id ``(t: (V,), path: (V, 2))`` on the grid, for
    figures (empty without a vehicle).
    """

    name: str
    group: str
    files: tuple[str, ...]
    dt: float
    has_vehicle: bool
    tracks: tuple[Track, ...]
    vehicle_paths: tuple[tuple[np.ndarray, np.ndarray], ...] = ()


@dataclass(frozen=True)
class Samples:
    """Predictor samples of whole tracks, grouped by track in step order.

    ``windows: (S, H, 6)`` float32 joint states ``Z_{t-H+1} .. Z_t`` (absolute coordinates, the
    nearest vehicle); ``targets: (S, k, 2)`` mean pedestrian velocities ``(Y_{t+j} - Y_t) / (j dt)``
    over the next ``j = 1..k`` steps (m/s); ``track: (S,)`` index into ``tracks``; ``step: (S,)``
    the step ``t`` within its track; ``has_vehicle: (S,)`` some vehicle present at ``t``;
    ``vehicles: (S, M, 6)`` every vehicle of the sample's clip at ``t`` (NaN where absent; ``M``
    the most vehicles of any clip).
    """

    windows: np.ndarray
    targets: np.ndarray
    track: np.ndarray
    step: np.ndarray
    has_vehicle: np.ndarray
    tracks: tuple[Track, ...]
    vehicles: np.ndarray

    def __len__(self) -> int:
        return len(self.track)

    def by_track(self, values: np.ndarray) -> np.ndarray:
        """Per-sample ``values: (S, ...)`` as whole tracks ``(K, T_max, ...)``, zero-padded.

        ``K`` counts the tracks that have samples, in order. Zero padding leaves any score that is
        a maximum of absolute errors over the steps unchanged.
        """
        ids, start, counts = np.unique(self.track, return_index=True, return_counts=True)
        out = np.zeros((len(ids), int(counts.max()) if len(ids) else 0, *values.shape[1:]), dtype=values.dtype)
        for row, (s, c) in enumerate(zip(start, counts)):
            out[row, :c] = values[s:s + c]
        return out


@dataclass(frozen=True)
class RecordedData:
    """Clips of one format resampled at one ``dt``."""

    format: str
    dt: float
    clips: tuple[Clip, ...]

    @property
    def tracks(self) -> tuple[Track, ...]:
        return tuple(tr for clip in self.clips for tr in clip.tracks)

    def select(self, names) -> "RecordedData":
        """The clips called ``names`` (in this data's order)."""
        names = set(names)
        unknown = names - {c.name for c in self.clips}
        if unknown:
            raise ConfigError(f"unknown clips {sorted(unknown)}; this data holds {[c.name for c in self.clips]}")
        return RecordedData(self.format, self.dt, tuple(c for c in self.clips if c.name in names))

    def samples(self, history: int, horizon: int = 1) -> Samples:
        """Windows with ``H = history`` recorded states and their ``k = horizon`` targets, from every track.

        Step ``t`` of a track with ``T`` states gives a sample for ``H - 1 <= t <= T - 1 - k``, so
        every window and target holds recorded states only (no padding); tracks with
        ``T < H + k`` give none and are reported with a warning.
        """
        history = check_positive_int(history, "history")
        horizon = check_positive_int(horizon, "horizon")
        tracks = self.tracks
        width = max((tr.vehicles.shape[1] for tr in tracks), default=0)
        need = history + horizon
        windows, targets, index, steps, vehicles = [], [], [], [], []
        short = 0
        j = np.arange(1, horizon + 1)
        for i, tr in enumerate(tracks):
            if len(tr) < need:
                short += 1
                continue
            t = np.arange(history - 1, len(tr) - horizon)
            z = tr.joint_states()[None]
            windows.append(history_windows(z, history)[0, t].astype(np.float32))
            targets.append((tr.position[t[:, None] + j] - tr.position[t, None]) / (j[:, None] * self.dt))
            index.append(np.full(len(t), i))
            steps.append(t)
            v = np.full((len(t), width, 6), np.nan)
            v[:, :tr.vehicles.shape[1]] = tr.vehicles[t]
            vehicles.append(v)
        if short:
            warnings.warn(f"{short} of {len(tracks)} tracks have fewer than history + horizon = {need} states at "
                          f"dt={self.dt:g} s and give no samples", stacklevel=2)
        if not windows:
            raise ConfigError(f"no track has history + horizon = {need} states at dt={self.dt:g} s; "
                              f"got {len(tracks)} tracks of at most {max(map(len, tracks), default=0)} states")
        vehicles = np.concatenate(vehicles)
        return Samples(np.concatenate(windows), np.concatenate(targets), np.concatenate(index),
                       np.concatenate(steps), np.isfinite(vehicles[:, :, 0]).any(axis=1), tracks, vehicles)

    def summary(self) -> dict:
        """Counts: clips, clips with a vehicle, tracks, grid states."""
        return {"clips": len(self.clips), "clips_with_vehicle": sum(c.has_vehicle for c in self.clips),
                "tracks": len(self.tracks), "states": int(sum(len(t) for t in self.tracks))}


# ----------------------------------------------------------------------------------------- resampling

def resample(t, values, *, dt: float, t0: float, max_gap: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Linear interpolation of ``values: (n, d)`` at strictly increasing times ``t: (n,)`` onto
    ``t0 + k dt``, never across a gap ``t[i+1] - t[i] > max_gap``.

    Returns one ``(k: (m,), values: (m, d))`` per piece between gaps that holds a grid time
    (``m >= 1``); a piece between two grid times gives none.

    >>> k, v = resample([0.0, 1.0, 3.0, 4.0], [[0.0], [1.0], [3.0], [4.0]], dt=0.5, t0=0.0, max_gap=1.0)[1]
    >>> k.tolist(), v[:, 0].tolist()
    ([6, 7, 8], [3.0, 3.5, 4.0])
    """
    t = np.asarray(t, dtype=float)
    values = np.asarray(values, dtype=float)
    if values.ndim != 2 or values.shape[0] != t.shape[0] or t.ndim != 1:
        raise ShapeError(f"values must have shape (n, d) with n = len(t) = {t.shape[0]}; got {values.shape}")
    if np.any(np.diff(t) <= 0):
        raise ConfigError("times t must be strictly increasing")
    pieces = []
    for seg in np.split(np.arange(len(t)), _cuts(t, max_gap)):
        ta, tb = t[seg[0]], t[seg[-1]]
        k_lo = math.ceil((ta - t0) / dt - _GRID_TOL)
        k_hi = math.floor((tb - t0) / dt + _GRID_TOL)
        if k_hi < k_lo:
            continue
        k = np.arange(k_lo, k_hi + 1)
        grid = np.clip(t0 + k * dt, ta, tb)
        pieces.append((k, np.stack([np.interp(grid, t[seg], values[seg, j]) for j in range(values.shape[1])], 1)))
    return pieces


def _cuts(t: np.ndarray, max_gap: float) -> np.ndarray:
    """Indices where a new piece starts: after every gap ``t[i+1] - t[i] > max_gap``."""
    return np.flatnonzero(np.diff(t) > max_gap * (1 + 1e-9)) + 1


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2 * np.pi) - np.pi


# -------------------------------------------------------------------------------------------- parsing

def _number(path, lineno: int, name: str, text: str, integer: bool) -> float:
    try:
        value = float(text)
    except ValueError:
        raise FileFormatError(f"{path}, line {lineno}: field {name!r} must be a number; got {text!r}") from None
    if not math.isfinite(value):
        raise FileFormatError(f"{path}, line {lineno}: field {name!r} must be finite; got {text!r}")
    if integer and value != int(value):
        raise FileFormatError(f"{path}, line {lineno}: field {name!r} must be an integer; got {text!r}")
    return value


def _rows(path, sep: str | None, fields: tuple[str, ...], *, header: bool, integer: tuple[str, ...],
          label: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Validated numeric rows ``(n, len(fields))`` (the label column, if any, as NaN) and their line numbers.

    ``sep``: the field separator, ``None`` for any run of whitespace (as :meth:`str.split`).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise FileNotFoundError(f"recorded data file not found: {path}") from None
    except UnicodeDecodeError as exc:
        raise FileFormatError(f"{path} is not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    lines = text.splitlines()
    shown = "comma" if sep == "," else "tab- or space"
    start = 0
    if header:
        if not lines:
            raise FileFormatError(f"{path} is empty; expected the header line {','.join(fields)!r}")
        got = tuple(f.strip() for f in lines[0].split(sep))
        if got != fields:
            raise FileFormatError(f"{path}, line 1: expected the header {','.join(fields)!r}; got {lines[0]!r}")
        start = 1
    rows, numbers = [], []
    for lineno, line in enumerate(lines[start:], start + 1):
        if not line.strip():
            continue
        parts = line.split(sep)
        if len(parts) != len(fields):
            raise FileFormatError(f"{path}, line {lineno}: expected {len(fields)} {shown}-separated fields "
                                  f"({', '.join(fields)}); got {len(parts)} in {line!r}")
        row = []
        for name, part in zip(fields, parts):
            part = part.strip()
            if name == "label":
                if part != label:
                    raise FileFormatError(f"{path}, line {lineno}: field 'label' must be {label!r}; got {part!r}")
                row.append(math.nan)
            else:
                row.append(_number(path, lineno, name, part, name in integer))
        rows.append(row)
        numbers.append(lineno)
    if not rows:
        raise FileFormatError(f"{path} holds no data rows; expected lines of {', '.join(fields)}")
    return np.array(rows), np.array(numbers)


def _by_track(path, ids: np.ndarray, frames: np.ndarray, values: np.ndarray, lines: np.ndarray):
    """``{id: (frames (n,), values (n, d))}`` sorted by frame; exact duplicates warned and skipped."""
    out, skipped = {}, 0
    for i in np.unique(ids):
        sel = np.flatnonzero(ids == i)
        sel = sel[np.argsort(frames[sel], kind="stable")]
        same = np.flatnonzero(np.diff(frames[sel]) == 0)
        keep = np.ones(len(sel), dtype=bool)
        for j in same:
            a, b = sel[j], sel[j + 1]
            if not np.array_equal(values[a], values[b]):
                raise FileFormatError(f"{path}, lines {lines[a]} and {lines[b]}: track {int(i)} has two different "
                                      f"rows for frame {int(frames[a])}; expected one row per track and frame")
            keep[j + 1] = False
        skipped += int((~keep).sum())
        out[int(i)] = (frames[sel[keep]], values[sel[keep]])
    if skipped:
        warnings.warn(f"{path}: skipped {skipped} exact duplicate rows (same track, frame and values)", stacklevel=3)
    return out


def read_citr_csv(path, kind: str) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """One CITR/DUT ``*_traj_ped_filtered.csv`` (``kind="ped"``) or ``*_traj_veh_filtered.csv`` (``"veh"``).

    Returns ``{id: (frames (n,), values (n, 4))}`` in **image axes** as stored: ``(x, y, vx, vy)``
    for pedestrians, ``(x, y, psi, vel)`` for the vehicle.
    """
    if kind not in ("ped", "veh"):
        raise ConfigError(f"unknown kind {kind!r}; choose one of 'ped', 'veh'")
    fields = CITR_PED_HEADER if kind == "ped" else CITR_VEH_HEADER
    rows, lines = _rows(path, ",", fields, header=True, integer=("id", "frame"), label=kind)
    return _by_track(path, rows[:, 0], rows[:, 1], rows[:, 3:], lines)


def read_ethucy_txt(path) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """One ETH/UCY ``frame ped_id x y`` file (tab- or space-separated, no header): ``{id: (frames, (n, 2))}``."""
    rows, lines = _rows(path, None, _ETHUCY_FIELDS, header=False, integer=("frame", "ped_id"))
    return _by_track(path, rows[:, 1], rows[:, 0], rows[:, 2:], lines)


# -------------------------------------------------------------------------------------- building clips

def _check_grid(dt, fps, max_gap) -> tuple[float, float, float]:
    dt, fps, max_gap = check_positive(dt, "dt"), check_positive(fps, "fps"), check_positive(max_gap, "max_gap")
    if max_gap < 1 / fps:
        raise ConfigError(f"max_gap must be >= one frame, 1/fps = {1 / fps:.4g} s; got {max_gap!r}")
    return dt, fps, max_gap


def _build_clip(name: str, group: str, files: tuple[str, ...], peds: dict, vehicles: dict, *, dt: float,
                fps: float, max_gap: float) -> Clip:
    """Resample the pedestrians ``{id: (frames, (n, 2) positions)}`` and the vehicles
    ``{id: (frames, (n, 4) x, y, psi, speed)}`` (empty without a vehicle), already in y-up axes, and
    join every vehicle present at a grid time to every pedestrian state at that time."""
    starts = [f[0] for f, _ in peds.values()] + [f[0] for f, _ in vehicles.values()]
    t0 = min(starts) / fps
    grids: list[dict[int, np.ndarray]] = []
    paths = []
    for frames, v in vehicles.values():
        psi = np.unwrap(v[:, 2])
        state = np.column_stack([v[:, 0], v[:, 1], v[:, 3] * np.cos(psi), v[:, 3] * np.sin(psi), psi, v[:, 3]])
        pieces = resample(frames / fps, state, dt=dt, t0=t0, max_gap=max_gap)
        grids.append({kk: row for k, s in pieces for kk, row in zip(k.tolist(), s)})
        if pieces:
            paths.append((t0 + np.concatenate([k for k, _ in pieces]) * dt,
                          np.concatenate([s[:, :2] for _, s in pieces])))
    tracks, empty = [], 0
    missing = np.full(6, np.nan)
    for ped_id, (frames, pos) in peds.items():
        pieces = resample(frames / fps, pos, dt=dt, t0=t0, max_gap=max_gap)
        empty += len(_cuts(frames / fps, max_gap)) + 1 - len(pieces)
        for piece, (k, p) in enumerate(pieces):
            context = np.stack([[g.get(kk, missing) for g in grids]
                                for kk in k.tolist()]).reshape(len(k), len(grids), 6)
            context[..., 4] = _wrap(context[..., 4])
            tracks.append(Track(name, ped_id, piece, k, t0 + k * dt, p, context))
    if empty:
        warnings.warn(f"{files[0]}: {empty} track pieces hold no time of the dt={dt:g} s grid and are left out",
                      stacklevel=3)
    return Clip(name, group, files, dt, bool(vehicles), tuple(tracks), tuple(paths))


def _implied_fps(tracks: dict) -> float:
    """Least-squares rate ``sum(v . d) / sum(d . d)`` of CITR/DUT pedestrian rows ``{id: (frames, (n, 4))}``
    over pairs of rows one frame id apart, ``d`` their position change and ``v`` the mean of their
    velocity columns; NaN without such pairs or motion."""
    num = den = 0.0
    for frames, v in tracks.values():
        one = np.flatnonzero(np.diff(frames) == 1)
        d = v[one + 1, :2] - v[one, :2]
        num += float(np.sum(0.5 * (v[one + 1, 2:4] + v[one, 2:4]) * d))
        den += float(np.sum(d * d))
    return num / den if den > 0 else math.nan


def _check_fps(path, tracks: dict, fps: float, format: str) -> None:
    implied = _implied_fps(tracks)
    if math.isfinite(implied) and abs(implied / fps - 1) > FPS_TOLERANCE:
        known = ", ".join(f"{k} {v:g}" for k, v in FORMAT_FPS.items())
        raise FileFormatError(f"{path}: its velocity columns imply {implied:.2f} frames per second, but it is read at "
                              f"{fps:g} fps (format {format!r}); expected a rate within {100 * FPS_TOLERANCE:g} % "
                              f"of the one used. Choose the format recorded at that rate ({known}) or pass its fps")


def _group(ped_file: Path, root: Path, name: str) -> str:
    """The scenario folder, or for a flat folder (DUT) the clip name without its number and suffix."""
    if ped_file.parent != root:
        return str(ped_file.parent.relative_to(root))
    match = re.match(r"(.*?)_\d+(_|$)", name)
    return match.group(1) if match else ""


def load_citr(root, *, dt: float = 0.1, fps: float = CITR_FPS, max_gap: float = 0.1,
              format: str = "citr") -> RecordedData:
    """Every CITR/DUT clip under ``root``: each ``<clip>_traj_ped_filtered.csv`` (searched
    recursively) with, if present beside it, ``<clip>_traj_veh_filtered.csv`` (any number of vehicle ids).

    Converted to y up (module docstring). ``fps``: 29.97 for CITR, 23.976 (:data:`DUT_FPS`) for DUT,
    checked against each pedestrian file's velocity columns; ``format`` names the data in messages
    and in :attr:`RecordedData.format`. ``max_gap``: s (default 0.1 s, three frames). DUT's layout,
    one flat folder of ``intersection_NN_*`` / ``roundabout_NN_*`` clips, takes the scene type as
    the group. Vehicle files without a pedestrian file are reported and skipped.
    """
    dt, fps, max_gap = _check_grid(dt, fps, max_gap)
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"CITR/DUT data folder not found: {root}")
    ped_files = sorted(root.rglob(f"*{_PED_SUFFIX}"))
    if not ped_files:
        raise FileNotFoundError(f"no '*{_PED_SUFFIX}' files under {root}")
    orphans = sorted(str(v) for v in root.rglob(f"*{_VEH_SUFFIX}")
                     if not v.with_name(v.name[:-len(_VEH_SUFFIX)] + _PED_SUFFIX).exists())
    if orphans:
        warnings.warn(f"vehicle files without a pedestrian file are ignored: {orphans}", stacklevel=2)
    flip_ped = np.array([1.0, -1.0])  # (x, y) -> (x, -y)
    flip_veh = np.array([1.0, -1.0, -1.0, 1.0])  # (x, y, psi, vel) -> (x, -y, -psi, vel)
    clips = []
    for ped_file in ped_files:
        name = ped_file.name[:-len(_PED_SUFFIX)]
        veh_file = ped_file.with_name(name + _VEH_SUFFIX)
        rows = read_citr_csv(ped_file, "ped")
        _check_fps(ped_file, rows, fps, format)
        peds = {i: (f, v[:, :2] * flip_ped) for i, (f, v) in rows.items()}
        vehicles, files = {}, (str(ped_file),)
        if veh_file.exists():
            vehicles = {i: (f, v * flip_veh) for i, (f, v) in read_citr_csv(veh_file, "veh").items()}
            files += (str(veh_file),)
        clips.append(_build_clip(name, _group(ped_file, root, name), files, peds, vehicles, dt=dt, fps=fps,
                                 max_gap=max_gap))
    return RecordedData(format, dt, tuple(clips))


def load_ethucy_file(path, *, dt: float = 0.4, fps: float = ETHUCY_FPS, max_gap: float = 0.4) -> Clip:
    """One ETH/UCY recording as a clip without vehicle (zeros for the vehicle part).

    ``max_gap``: s (default 0.4 s, one annotation step: a missing annotation splits the track).
    """
    dt, fps, max_gap = _check_grid(dt, fps, max_gap)
    path = Path(path)
    peds = read_ethucy_txt(path)
    return _build_clip(path.stem, path.stem.removesuffix("_train").removesuffix("_val"), (str(path),), peds, {},
                       dt=dt, fps=fps, max_gap=max_gap)


def load_ethucy_scene(root, scene: str, *, dt: float = 0.4, fps: float = ETHUCY_FPS,
                      max_gap: float = 0.4) -> dict[str, RecordedData]:
    """The leave-one-scene-out split of ``scene``: ``{"train", "cal", "test"}`` from
    ``root/<scene>/{train,val,test}/*.txt`` (``val`` is used for calibration)."""
    if scene not in ETHUCY_SCENES:
        raise ConfigError(f"unknown ETH/UCY scene {scene!r}; choose one of {', '.join(map(repr, ETHUCY_SCENES))}")
    base = Path(root) / scene
    out = {}
    for part, folder in _ETHUCY_FOLDERS.items():
        files = sorted((base / folder).glob("*.txt"))
        if not files:
            raise FileNotFoundError(f"ETH/UCY scene folder {base / folder} holds no '*.txt' files; expected "
                                    f"the layout <root>/<scene>/{{train,val,test}}/*.txt")
        out[part] = RecordedData("ethucy", float(dt), tuple(load_ethucy_file(f, dt=dt, fps=fps, max_gap=max_gap)
                                                            for f in files))
    return out


def load_recorded(root, format: str, *, dt: float, max_gap: float, fps: float | None = None) -> RecordedData:
    """One data set of a named format (:data:`FORMAT_FPS`) at its own frame rate (``fps`` overrides it).

    ``citr``, ``dut``: :func:`load_citr`. ``ethucy``: every ``*.txt`` recording directly in ``root``
    (e.g. ``raw/all_data``), one clip each; its leave-one-scene-out folders are
    :func:`load_ethucy_scene`.
    """
    if format not in FORMAT_FPS:
        raise ConfigError(f"unknown format {format!r}; choose one of {', '.join(map(repr, FORMAT_FPS))}")
    fps = FORMAT_FPS[format] if fps is None else fps
    if format != "ethucy":
        return load_citr(root, dt=dt, fps=fps, max_gap=max_gap, format=format)
    files = sorted(Path(root).glob("*.txt"))
    if not files:
        raise FileNotFoundError(f"ETH/UCY folder {root} holds no '*.txt' recordings")
    return RecordedData("ethucy", float(dt), tuple(load_ethucy_file(f, dt=dt, fps=fps, max_gap=max_gap)
                                                   for f in files))


# ---------------------------------------------------------------------------------------------- splits

def split_by_clip(data: RecordedData, fractions: dict[str, float], *, seed: int = 0) -> dict[str, RecordedData]:
    """Disjoint random sets of whole clips, e.g. ``{"train": 0.5, "cal": 0.25, "test": 0.25}``.

    Stratified by :attr:`Clip.group`: the clips of each group are shuffled (``seed``) and the groups
    dealt in turn, one stream across groups, each clip to the split furthest below its share:
    clip ``i`` (0-based, over all groups) goes to the split ``n`` with the largest
    ``f_n (i + 1) - count_n`` (ties to the one with fewer clips, then to the first named). So a group
    of one or two clips still goes where the running shares need it, every split draws from every
    group large enough to reach it, and each split receives ``round(f_n N)`` clips up to one. No
    clip's frames are ever in two splits. A split that would receive no clip (``f_n N`` too small)
    raises a ``ValueError`` naming it, the clip count and the fractions.
    """
    names = list(fractions)
    values = [check_positive(fractions[n], f"fraction {n!r}") for n in names]
    total = Fraction(sum(Fraction(repr(v)) for v in values))
    if total != 1:
        raise ConfigError(f"fractions must sum to 1; got {dict(fractions)} (sum {float(total):g})")
    rng = np.random.default_rng(seed)
    order = []
    for group in sorted({c.group for c in data.clips}):
        clips = [c.name for c in data.clips if c.group == group]
        order += [clips[i] for i in rng.permutation(len(clips))]
    chosen: dict[str, list[str]] = {n: [] for n in names}
    share = np.array(values)
    count = np.zeros(len(names))
    for i, clip in enumerate(order):
        deficit = np.round(share * (i + 1) - count, 9)
        n = max(range(len(names)), key=lambda m: (deficit[m], -count[m], -m))
        chosen[names[n]].append(clip)
        count[n] += 1
    empty = [n for n in names if not chosen[n]]
    if empty:
        raise ConfigError(f"splits {empty} would receive no clip: {len(data.clips)} clips are too few for fractions "
                          f"{dict(fractions)}; each split needs about fraction * clips >= 1")
    return {n: data.select(chosen[n]) for n in names}


# ------------------------------------------------------------------------------ sources and pooling

def parse_source(text: str, default_format: str | None = None) -> tuple[str, Path]:
    """``"FORMAT:PATH"`` (or ``PATH`` with ``default_format``) -> ``(format, path)``; an unknown or
    missing format is refused naming the choices."""
    head, sep, tail = str(text).partition(":")
    if sep and head in FORMAT_FPS:
        return head, Path(tail)
    if default_format is None:
        raise ConfigError(f"data {text!r} names no format; write FORMAT:PATH with FORMAT one of "
                          f"{', '.join(FORMAT_FPS)}")
    if default_format not in FORMAT_FPS:
        raise ConfigError(f"unknown format {default_format!r}; choose one of {', '.join(map(repr, FORMAT_FPS))}")
    return default_format, Path(text)


def pool(parts) -> RecordedData:
    """Several data sets at one ``dt`` as one: clips in order; with more than one, every clip's name
    and group prefixed by its format (``citr:vci_front_01``), so names from two sets never meet."""
    parts = list(parts)
    if not parts:
        raise ConfigError("pool needs at least one data set; got none")
    dts = {d.dt for d in parts}
    if len(dts) > 1:
        raise ConfigError(f"data sets to pool must share dt; got {sorted(dts)}")
    if len(parts) == 1:
        return parts[0]
    clips = tuple(dataclasses.replace(c, name=f"{d.format}:{c.name}", group=f"{d.format}/{c.group}",
                                      tracks=tuple(dataclasses.replace(tr, clip=f"{d.format}:{c.name}")
                                                   for tr in c.tracks))
                  for d in parts for c in d.clips)
    names = [c.name for c in clips]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ConfigError(f"clips {twice} appear in more than one data set; give each recording once")
    return RecordedData("+".join(d.format for d in parts), parts[0].dt, clips)


# ------------------------------------------------------------------------------ recordings for a fit

def track_dataset(data: RecordedData, scenario: dict):
    """Every pedestrian track piece as one episode of one agent (:class:`sparc.data.TrajectoryDataset`).

    The system is the nearest present vehicle (:attr:`Track.vehicle_position`, its recorded
    velocity; NaN where none is present, so a per-agent forecaster uses its vehicle-free model
    there), the control its recorded speed; episode ``i`` holds track ``i``'s ``T_i`` states, NaN
    beyond them, and ``length = T_i - 1``. Splitting episodes splits tracks: split the clips first
    (:func:`fit_splits`). ``scenario``: the description the fit records (:func:`fit_splits`'s).
    """
    from sparc.data import TrajectoryDataset
    from sparc.simulation import Trajectories

    tracks = data.tracks
    if not tracks:
        raise ConfigError(f"no pedestrian track in the clips {[c.name for c in data.clips]}")
    steps = max(max(len(tr) for tr in tracks) - 1, 1)  # one step at least: tracks of one state have none
    k = len(tracks)
    vehicle_position, vehicle_velocity = np.full((k, steps + 1, 2), np.nan), np.full((k, steps + 1, 2), np.nan)
    agent_position, control = np.full((k, steps + 1, 1, 2), np.nan), np.full((k, steps, 1), np.nan)
    length = np.zeros(k, np.int64)
    for i, tr in enumerate(tracks):
        n, seen = len(tr), tr.vehicle_present
        near = tr._nearest()
        vehicle_position[i, :n] = np.where(seen[:, None], near[:, 0:2], np.nan)
        vehicle_velocity[i, :n] = np.where(seen[:, None], near[:, 2:4], np.nan)
        control[i, :n - 1, 0] = np.where(seen[:-1], near[:-1, 5], np.nan)
        agent_position[i, :n, 0] = tr.position
        length[i] = n - 1
    empty = np.full((k, steps, 1, 2), np.nan)
    return TrajectoryDataset(Trajectories(vehicle_position, vehicle_velocity, agent_position, control, empty,
                                          empty.copy(), length), data.dt, scenario, {"recorded": data.format})


def clip_digest(clip: Clip) -> str:
    """SHA-256 over the clip's files (names and bytes): the recording a fit was made from."""
    h = hashlib.sha256()
    for name in clip.files:
        h.update(Path(name).name.encode() + b"\0" + Path(name).read_bytes())
    return h.hexdigest()


def fit_splits(data: RecordedData, fractions: dict[str, float] | None = None, *, test: float = 0.0,
               seed: int = 0) -> dict:
    r"""``{"train", "val", "cal"}`` :func:`track_dataset`\ s of disjoint clips (:func:`split_by_clip`,
    default fractions 0.6, 0.2, 0.2), for :func:`sparc.pipeline.fit`: training, the validation
    clips that stop training and choose the gates, and the calibration clips. ``test``: the
    fraction of clips held out first (none of their frames is fitted on; :mod:`sparc.shadow`
    replays them). Each split records the same description: the format, ``dt``, every split's
    clips (``test`` included) and each clip's :func:`clip_digest`."""
    fractions = {"train": 0.6, "val": 0.2, "cal": 0.2} if fractions is None else dict(fractions)
    if set(fractions) != {"train", "val", "cal"}:
        raise ConfigError(f"fractions must name train, val and cal; got {sorted(fractions)}")
    if not 0 <= test < 1:
        raise ConfigError(f"test must be a fraction of the clips in [0, 1); got {test!r}")
    content = {c.name: clip_digest(c) for c in data.clips}  # every clip's, the held-out ones too
    held = {"test": ()}
    if test > 0:
        first = split_by_clip(data, {"fit": 1 - test, "test": test}, seed=seed)
        data, held = first["fit"], {"test": first["test"].clips}
    parts = split_by_clip(data, fractions, seed=seed)
    clips = {name: [c.name for c in part.clips] for name, part in parts.items()}
    clips["test"] = [c.name for c in held["test"]]
    scenario = {"recording": {"format": data.format, "dt": data.dt, "split_seed": seed, "clips": clips,
                              "content": content}}
    return {name: track_dataset(part, scenario) for name, part in parts.items()}
