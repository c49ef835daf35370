"""Open-loop forecasting and conformal study on recorded pedestrians: ``RealStudyConfig`` and ``run``.

``run(config)`` cuts the clips of ``config.data`` into (train, cal, test) folds by protocol
(:data:`PROTOCOLS`: leave-clips-out, leave-one-scenario-type-out, ETH/UCY leave-one-scene-out,
transfer), fits each predictor of :data:`PREDICTORS` on the training clips, calibrates
split-conformal boxes (:class:`sparc.conformal.HorizonCalibrator`; :data:`REGIONS`,
:data:`CALIBRATIONS`) on the calibration clips and measures on the test clips: errors at each
horizon (also by distance to the nearest vehicle, :data:`STRATA`), paired clip-bootstrap
differences, clip-clustered coverage intervals and adaptive conformal inference. Returns a
:class:`RealStudyResult` (written by :func:`write_report`). The protocols, scores and intervals
in full: docs/real_data.md. Bad configs raise :class:`sparc.errors.ConfigError`. Heavy modules
(torch, matplotlib) are imported inside the functions that need them.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import logging
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sparc._io import atomic_write_bytes, atomic_write_text, write_json
from sparc._validation import check_alpha, check_choice, check_positive, check_positive_int
from sparc.conformal import aci_misses_stream
from sparc.errors import ConfigError
from sparc.gating import GATE_RULES, choose_gates
from sparc.metrics import clustered_interval
from sparc.recorded import ETHUCY_SCENES, FORMAT_DEFAULTS, parse_source
from sparc.studies.tables import interval, markdown, percent

__all__ = ["FORMATS", "PREDICTORS", "DEFAULT_PREDICTORS", "REGIONS", "CALIBRATIONS", "PROTOCOLS", "STRATA",
           "RealStudyConfig", "RealStudyResult", "clustered_interval", "paired_bootstrap", "aci_misses",
           "aci_misses_stream", "run",
           "write_report", "main_from_args"]

log = logging.getLogger("sparc")

FORMATS = ("citr", "dut", "ethucy")
PREDICTORS = ("constant_velocity", "kalman", "vehicle_free", "coupled", "paper_mlp")
DEFAULT_PREDICTORS = ("constant_velocity", "kalman", "vehicle_free", "coupled")
REGIONS = ("one_step", "multi_step")
CALIBRATIONS = ("trajectory", "step")
PROTOCOLS = ("clips", "scenario", "scene", "transfer")
#: Distance strata (m) to the nearest vehicle at the prediction time; "all" also counts samples without one.
STRATA = {"all": (-math.inf, math.inf), "<5m": (0.0, 5.0), "5-10m": (5.0, 10.0), ">10m": (10.0, math.inf)}
_KALMAN_ACCEL = (0.25, 0.5, 1.0, 2.0, 4.0)  # m/s^2, chosen on the training clips


def _specs(value, name: str) -> tuple[tuple[str, Path], ...]:
    out = []
    for item in value:
        if not (isinstance(item, (tuple, list)) and len(item) == 2):
            raise ConfigError(f"RealStudyConfig.{name} must hold (format, path) pairs; got {item!r}")
        out.append((check_choice(item[0], f"{name} format", FORMATS), Path(item[1])))
    return tuple(out)


@dataclass(frozen=True, kw_only=True)
class RealStudyConfig:
    """Everything the recorded-data study depends on.

    ``data``: ``(format, path)`` pairs, one data set each, every one at its format's frame rate
    (:data:`sparc.recorded.FORMAT_FPS`); their clips are pooled (groups prefixed by the format when
    there are several). ``train_data``, ``test_data``: the ``transfer`` protocol's pairs.
    ``protocols``: ``None`` picks ``clips`` and ``scenario`` for vehicle data, ``scene`` for
    ETH/UCY, ``transfer`` when ``test_data`` is given. ``dt`` (s) and ``max_gap`` (s): ``None`` takes
    the first data set's default (0.1 citr/dut, 0.4 ethucy); all data sets share the grid.
    ``horizons_s``: ``None`` gives (one step, 0.4, 1.0, 2.0) at dt = 0.1 and (0.4, 1.2, 2.0) at
    dt = 0.4; each must be a whole number of steps. ``require_vehicle``: leave out clips without a
    vehicle file (not for ETH/UCY). ``epochs``: most epochs of the learned models. ``step_draws``:
    independent per-step calibrations (one uniformly drawn time per calibration track each); the
    step rows report their mean area and mean coverage, i.e. the expected size and the marginal
    coverage of one such calibration.
    """

    data: tuple = ()
    train_data: tuple = ()
    test_data: tuple = ()
    protocols: tuple[str, ...] | None = None
    dt: float | None = None
    max_gap: float | None = None
    horizons_s: tuple[float, ...] | None = None
    history: int = 8
    alphas: tuple[float, ...] = (0.05, 0.10, 0.20)
    predictors: tuple[str, ...] = DEFAULT_PREDICTORS
    folds: int = 5
    epochs: int = 60
    seed: int = 0
    scenes: tuple[str, ...] = ETHUCY_SCENES
    require_vehicle: bool = True
    aci_gamma: float = 0.05
    step_draws: int = 20
    gate_rule: str = "every_set"
    bootstrap: int = 2000
    out: Path | None = None
    figures: bool = True
    sample_clips: int = 2

    def __post_init__(self):
        for name in ("data", "train_data", "test_data"):
            object.__setattr__(self, name, _specs(getattr(self, name), name))
        if bool(self.train_data) != bool(self.test_data):
            raise ConfigError("RealStudyConfig.train_data and test_data go together; got only one of them")
        if not (self.data or self.train_data):
            raise ConfigError("RealStudyConfig needs data or train_data and test_data; got neither")
        every = self.data + self.train_data + self.test_data
        first = every[0][0]
        if self.protocols is None:
            auto = (("scene",) if first == "ethucy" else ("clips", "scenario")) if self.data else ()
            object.__setattr__(self, "protocols", auto + (("transfer",) if self.test_data else ()))
        object.__setattr__(self, "protocols", tuple(self.protocols))
        for p in self.protocols:
            check_choice(p, "protocol", PROTOCOLS)
        if "transfer" in self.protocols and not self.test_data:
            raise ConfigError("protocol 'transfer' needs train_data and test_data")
        if "scene" in self.protocols and any(f != "ethucy" for f, _ in self.data):
            raise ConfigError("protocol 'scene' is ETH/UCY's leave-one-scene-out; every data set must be ethucy")
        for name in ("dt", "max_gap"):
            if getattr(self, name) is None:
                object.__setattr__(self, name, FORMAT_DEFAULTS[first][name])
            check_positive(getattr(self, name), f"RealStudyConfig.{name}")
        if self.horizons_s is None:
            base = (0.4, 1.0, 2.0) if abs(self.dt - 0.1) < 1e-12 else (0.4, 1.2, 2.0)
            object.__setattr__(self, "horizons_s", tuple(sorted({round(self.dt, 9), *base})))
        object.__setattr__(self, "horizons_s", tuple(float(h) for h in self.horizons_s))
        for h in self.horizons_s:
            if not h > 0 or abs(h / self.dt - round(h / self.dt)) > 1e-6:
                raise ConfigError(f"RealStudyConfig.horizons_s must be whole numbers of steps of dt={self.dt:g} s; "
                                  f"got {h!r}")
        check_positive_int(self.history, "RealStudyConfig.history", minimum=2)
        for name in ("folds", "epochs", "bootstrap", "step_draws"):
            check_positive_int(getattr(self, name), f"RealStudyConfig.{name}", minimum=2 if name == "folds" else 1)
        check_positive_int(self.seed, "RealStudyConfig.seed", minimum=0)
        check_positive_int(self.sample_clips, "RealStudyConfig.sample_clips", minimum=0)
        check_positive(self.aci_gamma, "RealStudyConfig.aci_gamma")
        check_choice(self.gate_rule, "gate rule", GATE_RULES)
        object.__setattr__(self, "alphas", tuple(self.alphas))
        if not self.alphas:
            raise ConfigError("RealStudyConfig.alphas must hold at least one alpha; got ()")
        for a in self.alphas:
            check_alpha(a, "RealStudyConfig alpha")
        object.__setattr__(self, "predictors", tuple(self.predictors))
        for p in self.predictors:
            check_choice(p, "predictor", PREDICTORS)
        if "coupled" in self.predictors and "vehicle_free" not in self.predictors:
            raise ConfigError("predictor 'coupled' falls back to 'vehicle_free'; add it to predictors")
        object.__setattr__(self, "scenes", tuple(self.scenes))
        for s in self.scenes:
            check_choice(s, "ETH/UCY scene", ETHUCY_SCENES)
        if self.out is not None:
            object.__setattr__(self, "out", Path(self.out))

    @property
    def steps(self) -> tuple[int, ...]:
        """The horizons in steps ``K = h / dt``."""
        return tuple(int(round(h / self.dt)) for h in self.horizons_s)

    def replace(self, **changes) -> "RealStudyConfig":
        """A copy with ``changes``; unknown keys are rejected."""
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise ConfigError(f"unknown RealStudyConfig keys {sorted(unknown)}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        for name in ("data", "train_data", "test_data"):
            d[name] = [[f, str(p)] for f, p in getattr(self, name)]
        d["out"] = None if self.out is None else str(self.out)
        return d


@dataclass(frozen=True)
class RealStudyResult:
    """What :func:`run` produced: error rows, RMSE differences, region rows, ACI rows (lists of dicts,
    one per protocol x horizon x ...), per-fold facts (clips, samples, fits, fallback choices), wall times."""

    config: RealStudyConfig
    errors: list
    differences: list
    regions: list
    aci: list
    folds: dict
    timings_s: dict
    out: Path | None = None

    def to_dict(self) -> dict:
        from sparc import __version__
        from sparc._io import sources_digest

        return _strict_json({"sparc_version": __version__, "sparc_sources": sources_digest(),
                          "config": self.config.to_dict(), "errors": self.errors,
                          "differences": self.differences, "regions": self.regions, "aci": self.aci,
                          "folds": self.folds, "timings_s": self.timings_s})


def _strict_json(obj):
    """``obj`` with non-finite floats as ``None`` (strict JSON)."""
    if isinstance(obj, dict):
        return {str(k): _strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_strict_json(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, (np.integer, np.bool_)):
        return obj.item()
    return obj


# ------------------------------------------------------------------------------------------ statistics

def paired_bootstrap(sq_a, sq_b, clusters, *, draws: int, seed: int) -> tuple[float, float, float]:
    """``RMSE_a - RMSE_b`` of squared errors ``sq_a, sq_b: (n,)`` on the same samples, with a 95 %
    percentile interval from ``draws`` resamples of whole clusters (clips) with replacement."""
    _, inverse = np.unique(np.asarray(clusters), return_inverse=True)
    c = int(inverse.max()) + 1
    sa, sb = np.bincount(inverse, sq_a, c), np.bincount(inverse, sq_b, c)
    m = np.bincount(inverse, minlength=c).astype(float)
    weights = np.random.default_rng(seed).multinomial(c, np.full(c, 1 / c), size=draws).astype(float)
    den = weights @ m
    ok = den > 0
    diff = np.sqrt((weights @ sa)[ok] / den[ok]) - np.sqrt((weights @ sb)[ok] / den[ok])
    point = math.sqrt(sa.sum() / m.sum()) - math.sqrt(sb.sum() / m.sum())
    return point, float(np.quantile(diff, 0.025)), float(np.quantile(diff, 0.975))


def aci_misses(scores: np.ndarray, lengths: np.ndarray, cal_scores: np.ndarray, alpha: float, gamma: float,
               delay: int) -> np.ndarray:
    """Adaptive conformal inference along tracks: miss indicators ``(K, T)`` (padding ``False``).

    ``scores: (K, T)`` test scores of tracks with ``lengths: (K,)`` steps; at step ``t`` the region is
    the quantile of ``cal_scores`` at level ``alpha_t = alpha + gamma sum_{s <= t - delay} (alpha - err_s)``
    (rank ``ceil((n + 1)(1 - alpha_t))``; the whole plane when above ``n``, empty when below 1), and
    ``err_t = score_t > q_t``. The error of the prediction at ``s`` is known ``delay`` steps later.
    """
    sorted_cal = np.sort(np.asarray(cal_scores, dtype=float))
    n = len(sorted_cal)
    k_tracks, steps = scores.shape
    err = np.zeros((k_tracks, steps), dtype=bool)
    credit = np.zeros(k_tracks)
    for t in range(steps):
        if t - delay >= 0:
            credit += np.where(t - delay < lengths, alpha - err[:, t - delay], 0.0)
        level = alpha + gamma * credit
        rank = np.ceil((n + 1) * (1 - level) - 1e-12).astype(int)
        q = np.where(rank > n, np.inf, np.where(rank < 1, -np.inf, sorted_cal[np.clip(rank, 1, n) - 1]))
        err[:, t] = (scores[:, t] > q) & (t < lengths)
    return err


def _load(config: RealStudyConfig, specs) -> "object":
    from sparc import recorded

    parts = []
    for fmt, path in specs:
        data = recorded.load_recorded(path, fmt, dt=config.dt, max_gap=config.max_gap)
        if config.require_vehicle and fmt != "ethucy":
            data = data.select([c.name for c in data.clips if c.has_vehicle])
        parts.append(data)
    return recorded.pool(parts)


def _fold_ids(data, folds: int, seed: int) -> dict[str, int]:
    """Clip name -> fold, clips of each group shuffled and dealt round-robin (one stream across groups)."""
    rng, out, offset = np.random.default_rng(seed), {}, 0
    for group in sorted({c.group for c in data.clips}):
        names = [c.name for c in data.clips if c.group == group]
        for i, j in enumerate(rng.permutation(len(names))):
            out[names[j]] = (offset + i) % folds
        offset += len(names)
    return out


def _folds(config: RealStudyConfig):
    """Yield ``(protocol, fold name, train, cal, test)``."""
    from sparc import recorded

    quarter = {"train": 0.75, "cal": 0.25}
    for protocol in config.protocols:
        seed = int(np.random.SeedSequence([config.seed, PROTOCOLS.index(protocol)]).generate_state(1)[0])
        if protocol == "scene":
            for scene in config.scenes:
                parts = recorded.load_ethucy_scene(config.data[0][1], scene, dt=config.dt, max_gap=config.max_gap)
                yield protocol, scene, parts["train"], parts["cal"], parts["test"]
        elif protocol == "transfer":
            source = recorded.split_by_clip(_load(config, config.train_data), quarter, seed=seed)
            yield protocol, "transfer", source["train"], source["cal"], _load(config, config.test_data)
        elif protocol == "clips":
            data = _load(config, config.data)
            fold = _fold_ids(data, config.folds, seed)
            for i in range(config.folds):
                pick = lambda k: data.select([n for n, f in fold.items() if f == k])  # noqa: E731
                rest = [n for n, f in fold.items() if f not in (i, (i + 1) % config.folds)]
                yield protocol, f"fold{i}", data.select(rest), pick((i + 1) % config.folds), pick(i)
        else:
            data = _load(config, config.data)
            groups = sorted({c.group for c in data.clips})
            if len(groups) < 2:
                raise ConfigError(f"protocol 'scenario' needs clips of at least two scenario groups; got {groups}")
            for g in groups:
                rest = recorded.split_by_clip(data.select([c.name for c in data.clips if c.group != g]), quarter,
                                              seed=seed)
                yield protocol, g, rest["train"], rest["cal"], data.select([c.name for c in data.clips
                                                                              if c.group == g])


# ----------------------------------------------------------------------------------------- predictors

def _inputs(samples) -> tuple[np.ndarray, np.ndarray]:
    """Pedestrian history ``(S, H, 2)`` and vehicles at ``t`` ``(S, M, 4)``."""
    return samples.windows[:, :, 4:6].astype(np.float64), samples.vehicles[:, :, :4]


def _centred(samples) -> np.ndarray:
    """Joint windows ``(S, H, 6)`` relative to ``Y_t`` (the vehicle's only where one is present), for the
    paper's MLP."""
    w = samples.windows.copy()
    y_t = w[:, -1:, 4:6].copy()
    w[..., 4:6] -= y_t
    w[samples.has_vehicle, :, 0:2] -= y_t[samples.has_vehicle]
    return w


def _split_held(train, seed: int):
    """``(fit, held)`` clips of ``train``: a random fifth (at least one) held out for early stopping."""
    names = [c.name for c in train.clips]
    if len(names) < 2:
        raise ConfigError(f"the learned predictors hold out training clips for early stopping; got {len(names)} clip")
    held = set(np.random.default_rng(seed).permutation(names)[:max(1, round(0.2 * len(names)))].tolist())
    return train.select([n for n in names if n not in held]), train.select(held)


def _fit_pair(config: RealStudyConfig, train, seed: int, info: dict | None = None):
    """The vehicle-free and the coupled model fitted on ``train`` (early stopping on a held-out fifth of its clips)."""
    from sparc import coupled

    k, dt = max(config.steps), config.dt
    fit_data, held = _split_held(train, seed)
    fit, val = fit_data.samples(config.history, k), held.samples(config.history, k)
    models = {}
    for name, vehicle in (("vehicle_free", False), ("coupled", True)):
        cfg = coupled.CoupledConfig(vehicle=vehicle, max_epochs=config.epochs, seed=seed % 2 ** 31)
        models[name], report = coupled.fit_coupled(*_inputs(fit), fit.targets, (*_inputs(val), val.targets),
                                                   dt=dt, config=cfg)
        if info is not None:
            info[f"{name}_fit"] = {"best_epoch": report.best_epoch, "epochs": len(report.train_loss),
                                   "val_loss_cv": report.val_loss[0], "val_loss_best": min(report.val_loss),
                                   "seconds": report.seconds, "samples": report.samples}
    return models, fit, val


def _choose_gate(config: RealStudyConfig, train, models, val, seed: int) -> dict:
    """The coupled model's fallback distances ``d_star_j``, chosen on held-out scenario types (nested).

    With at least two scenario groups among the training clips, each group in turn is held out:
    a vehicle-free and a coupled model are fitted on the other groups (as the outer ones are),
    and their errors on the held-out group enter :func:`sparc.gating.choose_gates` (rule
    ``config.gate_rule``). With one group, the held-out
    training clips ``val`` are the one held-out set. No vehicle in the training clips: ``d_star = 0``.
    """

    k = max(config.steps)
    coupled, free = models["coupled"], models["vehicle_free"]
    gates = sorted(coupled.config.gates)
    fit_all = train.samples(config.history, k)
    if not fit_all.has_vehicle.any():
        coupled.set_gate(0.0, free)
        return {"held_out_by": "no vehicle in the training clips", "d_star": [0.0] * k}
    groups = sorted({c.group for c in train.clips})
    sse, counts, held_sets = [], [], []
    if len(groups) >= 2 and all(sum(c.group != g for c in train.clips) >= 2 for g in groups):
        for i, g in enumerate(groups):
            inner = train.select([c.name for c in train.clips if c.group != g])
            out = train.select([c.name for c in train.clips if c.group == g]).samples(config.history, k)
            inner_seed = int(np.random.SeedSequence([seed, i]).generate_state(1)[0])
            m, _, _ = _fit_pair(config, inner, inner_seed)
            sse.append(m["coupled"].gate_errors(*_inputs(out), out.targets, m["vehicle_free"]))
            counts.append(len(out))
            held_sets.append(g)
        rule = "leave one training scenario type out"
    else:
        sse.append(coupled.gate_errors(*_inputs(val), val.targets, free))
        counts.append(len(val))
        held_sets.append("held-out training clips")
        rule = "held-out training clips (one scenario type)"
    choice = choose_gates(np.stack(sse), np.array(counts), gates, rule=config.gate_rule)
    coupled.set_gate(choice["d_star"], free)
    return {**choice, "held_out_by": rule, "held_out": held_sets}


def _fit(config: RealStudyConfig, train, seed: int, info: dict) -> dict:
    """``{predictor: samples -> (S, k, 2)}`` fitted on the ``train`` clips (a random fifth of them, at least
    one, held out for early stopping and the Kalman filter's noise; the coupled model's fallback chosen on
    held-out training scenario types, :func:`_choose_gate`)."""
    from sparc import coupled
    from sparc.mlp import TrainConfig, train_mlp
    from sparc.prediction import HorizonPredictor

    k, dt = max(config.steps), config.dt
    fit_data, _ = _split_held(train, seed)
    fit = fit_data.samples(config.history, k)
    out = {}
    if "constant_velocity" in config.predictors:
        out["constant_velocity"] = lambda s: coupled.constant_velocity(_inputs(s)[0], k, dt)
    if "kalman" in config.predictors:
        h_fit = _inputs(fit)[0]
        mse = {a: float(np.mean((coupled.kalman_cv(h_fit, k, dt, accel_std=a) - fit.targets) ** 2))
               for a in _KALMAN_ACCEL}
        accel = min(mse, key=mse.get)
        info["kalman_accel_std"] = accel
        out["kalman"] = lambda s: coupled.kalman_cv(_inputs(s)[0], k, dt, accel_std=accel)
    models = {}
    if "vehicle_free" in config.predictors:
        pair, _, val = _fit_pair(config, train, seed, info)
        models["vehicle_free"] = pair["vehicle_free"]
        if "coupled" in config.predictors:
            models["coupled"] = pair["coupled"]
            info["coupled_gate"] = _choose_gate(config, train, pair, val, seed)
        else:
            info.pop("coupled_fit", None)
    for name, model in models.items():
        out[name] = lambda s, m=model: m.predict_horizon(*_inputs(s))
    if "paper_mlp" in config.predictors:
        base, _ = train_mlp(_centred(fit), fit.targets, TrainConfig(epochs=config.epochs, batch_size=256), seed=seed)
        mlp = HorizonPredictor(base, k)
        out["paper_mlp"] = lambda s: mlp.predict_horizon(_centred(s))[:, 0]
    return {p: out[p] for p in config.predictors}


# ---------------------------------------------------------------------------------------------- study

def _region_sets(steps: tuple[int, ...]):
    """``(K, region, J)`` with ``J`` the 0-based horizon indices of the region."""
    for K in steps:
        for region in REGIONS:
            yield K, region, (np.arange(K) if region == "multi_step" else np.array([K - 1]))


def _calibrators(config, residuals, samples, K, seed: int):
    """The library's calibrators of one predictor's region (residuals ``(S, |J|, 2)`` per split, m/s).

    ``trajectory``: :class:`sparc.conformal.HorizonCalibrator` ``"horizon"`` on whole calibration
    tracks ``(tracks, T, 1, |J|, 2)`` (zero padding leaves the sup unchanged); ``step``:
    ``"horizon_agent"``, one uniformly drawn time per calibration track, ``config.step_draws``
    independent draws (seeds from ``seed``). Scales ``s_{j,c}``: RMS of the training residuals.
    Returns ``{"trajectory": [cal], "step": [cal, ...]}``.
    """
    from sparc.conformal import HorizonCalibrator

    train = residuals["train"][:, None, None]
    tracks = samples["cal"].by_track(residuals["cal"])[:, :, None]
    starts = np.flatnonzero(np.r_[True, samples["cal"].track[1:] != samples["cal"].track[:-1]])
    lengths = np.diff(np.r_[starts, len(samples["cal"])])
    seeds = np.random.SeedSequence([seed, K]).generate_state(config.step_draws)
    return {"trajectory": [HorizonCalibrator("horizon").fit(train).conformalize(tracks)],
            "step": [HorizonCalibrator("horizon_agent", seed=int(sd)).fit(train).conformalize(tracks, lengths)
                     for sd in seeds]}


def _regions_for(config, rec, name, figures, pred, K, region, J, res, samples, starts, lengths, track_cluster,
                 clip_of, group_of, seed):
    """Coverage, areas and ACI of one predictor's region ``J`` (0-based horizon indices) in one fold."""
    dt = config.dt
    residuals = {p: r[:, J] for p, r in res.items()}
    calibrators = _calibrators(config, residuals, samples, K, seed)
    steps = dt * (J[:, None] + 1)  # (|J|, 1): j dt
    e_test = np.abs(residuals["test"])
    for calibration, cals in calibrators.items():
        for alpha in config.alphas:
            per_track, areas = 0.0, []
            for cal in cals:
                radius = cal.radius(alpha)  # (|J|, 2) m/s
                areas.append(float(np.mean(np.prod(2 * steps * radius, axis=1))))
                covered = np.all(e_test <= radius, axis=(1, 2))
                per_track = per_track + (np.logical_and.reduceat(covered, starts) if calibration == "trajectory"
                                         else np.add.reduceat(covered.astype(float), starts) / lengths)
            key = (pred, K, region, calibration, alpha)
            if name in figures and (K, region, calibration, alpha) == _figure_key(config):
                figures[name].setdefault("half", {})[pred] = dt * K * cals[0].radius(alpha)[0]
            rec["cov"].setdefault(key, []).append((per_track / len(cals), track_cluster))
            rec["area"].setdefault(key, []).append(float(np.mean(areas)))
    if region != "multi_step":
        return
    # ACI on per-sample scores: each sample scored as a one-step "trajectory" by the trajectory calibrator
    scorer = calibrators["trajectory"][0]
    score = {p: scorer.score_trajectories(residuals[p][:, None, None]) for p in ("cal", "test")}
    test_s = samples["test"]
    tracks_scores = test_s.by_track(score["test"][:, None])[:, :, 0]
    groups = np.array([group_of[c] for c in clip_of[starts]])
    times = np.array([test_s.tracks[i].k[t] for i, t in zip(test_s.track, test_s.step)])
    for alpha in config.alphas:
        miss = aci_misses(tracks_scores, lengths, score["cal"], alpha, config.aci_gamma, K)
        rec["aci"].setdefault((pred, K, alpha, "track"), []).append((miss.sum(axis=1), lengths, groups))
        miss = aci_misses_stream(score["test"], times, clip_of, score["cal"], alpha, config.aci_gamma, K)
        rec["aci"].setdefault((pred, K, alpha, "clip"), []).append((np.add.reduceat(miss.astype(float), starts),
                                                                    lengths, groups))


def _evaluate_fold(config, protocol, name, train, cal, test, seed, store, figures):
    from sparc.coupled import nearest_distance

    k, dt = max(config.steps), config.dt
    fit_seed, step_seed = (int(s) for s in np.random.SeedSequence([seed]).generate_state(2))
    info = {"clips": {"train": [c.name for c in train.clips], "cal": [c.name for c in cal.clips],
                      "test": [c.name for c in test.clips]}}
    start = time.perf_counter()
    predictors = _fit(config, train, fit_seed, info)
    info["fit_seconds"] = time.perf_counter() - start
    samples = {"train": train.samples(config.history, k), "cal": cal.samples(config.history, k),
               "test": test.samples(config.history, k)}
    info["samples"] = {p: len(s) for p, s in samples.items()}
    test_s = samples["test"]
    clip_of = np.array([test_s.tracks[i].clip for i in test_s.track])
    group_of = {c.name: c.group for c in test.clips}
    cluster = np.array([f"{c}#{i}" for c, i in zip(clip_of, test_s.track)]) if test.format == "ethucy" else clip_of
    near = nearest_distance(*_inputs(test_s))
    j = dt * np.arange(1, k + 1)[:, None]
    rec = store.setdefault(protocol, {"cluster": [], "group": [], "near": [], "err": {}, "cov": {}, "aci": {},
                                      "area": {}})
    rec["cluster"].append(cluster)
    rec["group"].append(np.array([group_of[c] for c in clip_of]))
    rec["near"].append(near)
    starts = np.flatnonzero(np.r_[True, test_s.track[1:] != test_s.track[:-1]])
    track_cluster = cluster[starts]
    lengths = np.diff(np.r_[starts, len(test_s)])
    for pred, predict in predictors.items():
        out = {p: predict(s) for p, s in samples.items()}
        res = {p: samples[p].targets - out[p] for p in samples}
        rec["err"].setdefault(pred, []).append(np.linalg.norm(j * res["test"], axis=-1))  # (S, k) m
        if pred in ("constant_velocity", "vehicle_free", "coupled") and name in figures:
            figures[name].setdefault("pred", {})[pred] = out["test"]
        for K, region, J in _region_sets(config.steps):
            _regions_for(config, rec, name, figures, pred, K, region, J, res, samples, starts, lengths,
                         track_cluster, clip_of, group_of, step_seed)
    if name in figures:
        figures[name].update(data=test, samples=test_s)
    return info


def _errors_and_differences(config, store):
    errors, differences = [], []
    for protocol, rec in store.items():
        cluster, near = np.concatenate(rec["cluster"]), np.concatenate(rec["near"])
        err = {p: np.concatenate(v) for p, v in rec["err"].items()}
        for K, horizon in zip(config.steps, config.horizons_s):
            for stratum, (lo, hi) in STRATA.items():
                sel = (near >= lo) & (near < hi) if stratum != "all" else np.ones(len(near), bool)
                if not sel.any():
                    continue
                for pred, e in err.items():
                    errors.append({"protocol": protocol, "horizon_s": horizon, "stratum": stratum, "predictor": pred,
                                   "samples": int(sel.sum()), "clusters": int(len(np.unique(cluster[sel]))),
                                   "rmse_m": float(np.sqrt(np.mean(e[sel, K - 1] ** 2))),
                                   "ade_m": float(np.mean(e[sel, :K])), "fde_m": float(np.mean(e[sel, K - 1]))})
                if "coupled" not in err or len(np.unique(cluster[sel])) < 2:
                    continue
                for other in err:
                    if other == "coupled":
                        continue
                    seed = int(np.random.SeedSequence([config.seed, K, len(differences)]).generate_state(1)[0])
                    d, lo_d, hi_d = paired_bootstrap(err["coupled"][sel, K - 1] ** 2, err[other][sel, K - 1] ** 2,
                                                     cluster[sel], draws=config.bootstrap, seed=seed)
                    differences.append({"protocol": protocol, "horizon_s": horizon, "stratum": stratum,
                                        "minus": other, "rmse_difference_m": d, "ci95": [lo_d, hi_d],
                                        "verdict": "coupled better" if hi_d < 0 else
                                        "coupled worse" if lo_d > 0 else "no significant difference"})
    return errors, differences


def _regions_and_aci(config, store):
    regions, aci = [], []
    for protocol, rec in store.items():
        for (pred, K, region, calibration, alpha), parts in rec["cov"].items():
            values = np.concatenate([v for v, _ in parts])
            p, lo, hi = clustered_interval(values, np.concatenate([c for _, c in parts]))
            nominal = 1 - alpha
            tolerance = max(0.05, (hi - lo) / 2)
            regions.append({"protocol": protocol, "predictor": pred, "horizon_s": K * config.dt, "region": region,
                            "calibration": calibration, "alpha": alpha,
                            "mean_area_m2": float(np.mean(rec["area"][(pred, K, region, calibration, alpha)])),
                            "coverage": p, "coverage_ci95": [lo, hi], "test_tracks": len(values),
                            "within_tolerance": bool(abs(p - nominal) <= tolerance or p >= nominal),
                            "significantly_under": bool(hi < nominal)})
        for (pred, K, alpha, state), parts in rec["aci"].items():
            misses = np.concatenate([m for m, _, _ in parts])
            lengths = np.concatenate([n for _, n, _ in parts])
            groups = np.concatenate([g for _, _, g in parts])
            for group in ["all", *sorted(set(groups))]:
                sel = np.ones(len(groups), bool) if group == "all" else groups == group
                rate = float(misses[sel].sum() / lengths[sel].sum())
                aci.append({"protocol": protocol, "predictor": pred, "horizon_s": K * config.dt, "alpha": alpha,
                            "state": state, "group": group, "steps": int(lengths[sel].sum()), "miss_rate": rate,
                            "within_2_points": bool(abs(rate - alpha) <= 0.02)})
    return regions, aci


def run(config: RealStudyConfig) -> RealStudyResult:
    """Every protocol's folds: fit, calibrate, measure, pool; if ``config.out`` is set, write
    ``real_results.json``, ``real_table.md`` and (``figures``) ``clip_<protocol>_<fold>_<clip>.png``."""
    start = time.perf_counter()
    store, folds, figures = {}, {}, {}
    for index, (protocol, name, train, cal, test) in enumerate(_folds(config)):
        log.info("%s %s: %d train, %d cal, %d test clips", protocol, name, len(train.clips), len(cal.clips),
                 len(test.clips))
        key = f"{protocol}/{name}"
        if config.figures and config.out is not None and protocol in ("clips", "transfer", "scene") and \
                not any(k.startswith(protocol) for k in figures):
            figures[key] = {}
        seed = int(np.random.SeedSequence([config.seed, 1000 + index]).generate_state(1)[0])
        folds[key] = _evaluate_fold(config, protocol, key, train, cal, test, seed, store, figures)
    errors, differences = _errors_and_differences(config, store)
    regions, aci = _regions_and_aci(config, store)
    result = RealStudyResult(config, errors, differences, regions, aci, folds,
                             {"total": time.perf_counter() - start}, config.out)
    if config.out is not None:
        write_report(result)
        for key, fig in figures.items():
            _plot_fold(result, key, fig)
    return result


# --------------------------------------------------------------------------------------------- report

def _markdown(result: RealStudyResult) -> str:
    cfg = result.config
    specs = ", ".join(f"{f}:{p}" for f, p in cfg.data + cfg.train_data) + \
        (f" -> {', '.join(f'{f}:{p}' for f, p in cfg.test_data)}" if cfg.test_data else "")
    errors = [{"protocol": e["protocol"], "horizon s": f"{e['horizon_s']:g}", "stratum": e["stratum"],
               "predictor": e["predictor"], "samples": e["samples"], "clips": e["clusters"],
               "RMSE": f"{e['rmse_m']:.3f}", "ADE": f"{e['ade_m']:.3f}", "FDE": f"{e['fde_m']:.3f}"}
              for e in result.errors]
    differences = [{"protocol": d["protocol"], "horizon s": f"{d['horizon_s']:g}", "stratum": d["stratum"],
                    "minus": d["minus"],
                    "difference [95 % CI]": f"{d['rmse_difference_m']:+.4f} {interval(d['ci95'], 4, 1.0)}",
                    "verdict": d["verdict"]} for d in result.differences]
    regions = [{"protocol": r["protocol"], "horizon s": f"{r['horizon_s']:g}", "region": r["region"],
                "calibration": r["calibration"], "alpha": f"{r['alpha']:g}", "predictor": r["predictor"],
                "area": f"{r['mean_area_m2']:.3g}",
                "coverage": f"{percent(r['coverage'], 1)} {interval(r['coverage_ci95'], 1)}",
                "verdict": "under (significant)" if r["significantly_under"] else
                ("ok" if r["within_tolerance"] else "off by > tolerance")} for r in result.regions]
    aci = [{"protocol": a["protocol"], "horizon s": f"{a['horizon_s']:g}", "alpha": f"{a['alpha']:g}",
            "predictor": a["predictor"], "state": a["state"], "group": a["group"], "steps": a["steps"],
            "miss rate": percent(a["miss_rate"], 1), "within 2 points": "yes" if a["within_2_points"] else "no"}
           for a in result.aci]
    lines = [f"# Recorded pedestrians ({specs}; dt={cfg.dt:g} s, H={cfg.history}, seed {cfg.seed})", "",
             "## Displacement errors (m), pooled over folds", "", markdown(errors, list(errors[0]) if errors else []),
             "## Coupled minus other: RMSE difference (m), paired clip-bootstrap 95 % interval", "",
             markdown(differences, list(differences[0]) if differences else []),
             "## Regions: mean box area (m^2) and test coverage % [clip-clustered 95 % CI]", "",
             markdown(regions, list(regions[0]) if regions else []),
             f"## Adaptive conformal inference (gamma={cfg.aci_gamma:g}, multi-step region, per-step scores, "
             "feedback delayed by the horizon): long-run miss rate %; state per track (reset at each track) or per "
             "clip (carried across the clip's tracks in time order)", "", markdown(aci, list(aci[0]) if aci else [])]
    lines += ["## Coupled model's fallback distance d_star per fold and horizon (m; 0 = the vehicle-free model)",
              ""]
    for key, info in result.folds.items():
        if "coupled_gate" in info:
            gate = info["coupled_gate"]
            shown = ", ".join(f"{K * cfg.dt:g} s: {gate['d_star'][K - 1]:g}" for K in cfg.steps)
            lines.append(f"- {key}: {shown} ({gate['held_out_by']}, rule {gate.get('rule', '-')}); best epochs coupled "
                         f"{info['coupled_fit']['best_epoch']}, vehicle-free {info['vehicle_free_fit']['best_epoch']}")
    lines += ["", "coverage: trajectory calibration = test tracks covered at every prediction time; step "
              "calibration = the track-averaged fraction of covered times (mean over the step draws; area "
              "likewise). ok: within max(5 points, the interval's half-width) of 1 - alpha, or above it.", ""]
    return "\n".join(lines)


def write_report(result: RealStudyResult, out: Path | None = None) -> list[Path]:
    """Write ``real_results.json`` and ``real_table.md`` into ``out`` (default ``result.out``); returns the paths."""
    out = Path(out if out is not None else result.out)
    return [write_json(out / "real_results.json", result.to_dict()),
            atomic_write_text(out / "real_table.md", _markdown(result))]


def _figure_key(config: RealStudyConfig) -> tuple:
    """The region drawn in the figures: one-step boxes about 1 s ahead, trajectory-level, alpha nearest 0.1."""
    return (min(config.steps, key=lambda s: abs(s * config.dt - 1.0)), "one_step", "trajectory",
            min(config.alphas, key=lambda a: abs(a - 0.1)))


def _plot_fold(result: RealStudyResult, key: str, fig: dict) -> list[Path]:
    """``clip_<protocol>_<fold>_<clip>.png`` for the first ``sample_clips`` test clips of the fold."""
    paths = []
    K, _, _, alpha = _figure_key(result.config)
    for clip in fig["data"].clips[:result.config.sample_clips]:
        path = result.out / f"clip_{key.replace('/', '_')}_{clip.name.replace(':', '_')}.png"
        paths.append(_plot_clip(path, clip, fig["samples"], fig.get("pred", {}), fig.get("half", {}),
                                result.config.dt, K, alpha))
    return paths


def _plot_clip(path, clip, samples, predictions: dict, half: dict, dt: float, K: int, alpha: float) -> Path:
    """One test clip: every track (grey), every vehicle path, and for the two tracks with most samples the
    fold's one-step boxes ``Y_t + K dt (v_hat_K +- q s_K)`` of constant velocity, the vehicle-free and the
    coupled model every ~0.8 s, with the true positions ``Y_{t+K}`` (dots)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    index = {id(t): i for i, t in enumerate(samples.tracks)}
    mine = [index[id(t)] for t in clip.tracks]
    focus = sorted((i for i in mine if np.any(samples.track == i)), key=lambda i: -np.sum(samples.track == i))[:2]
    fig, ax = plt.subplots(figsize=(7, 5.5))
    for i in mine:
        ax.plot(samples.tracks[i].position[:, 0], samples.tracks[i].position[:, 1], color="0.75", lw=0.7)
    for n, (_, p) in enumerate(clip.vehicle_paths):
        ax.plot(p[:, 0], p[:, 1], color="k", lw=2, label="vehicle path" if n == 0 else None)
    colours = {"constant_velocity": "tab:green", "vehicle_free": "tab:blue", "coupled": "tab:orange"}
    stride = max(1, round(0.8 / dt))
    for n, i in enumerate(focus):
        rows = np.flatnonzero(samples.track == i)[::stride]
        y_t = samples.windows[rows, -1, 4:6].astype(float)
        truth = y_t + K * dt * samples.targets[rows, K - 1]
        ax.plot(samples.tracks[i].position[:, 0], samples.tracks[i].position[:, 1], color="tab:red", lw=1.2,
                label="pedestrian (boxed)" if n == 0 else None)
        ax.plot(truth[:, 0], truth[:, 1], ".", color="tab:red", ms=5)
        for pred, colour in colours.items():
            if pred not in predictions or not np.all(np.isfinite(half.get(pred, np.inf))):
                continue
            h = half[pred]
            for c in y_t + K * dt * predictions[pred][rows, K - 1]:
                ax.add_patch(Rectangle(tuple(c - h), *(2 * h), fill=False, color=colour, lw=0.8))
            ax.plot([], [], color=colour, label=f"{pred} ({4 * h[0] * h[1]:.2f} m^2)" if n == 0 else None)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m, up)")
    ax.set_title(f"{clip.name}: one-step boxes {K * dt:g} s ahead, trajectory-level, alpha={alpha:g}, every "
                 f"{stride * dt:.1f} s", fontsize=8)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


# ------------------------------------------------------------------------------------------------ CLI

def main_from_args(args: argparse.Namespace) -> int:
    """``sparc study real`` (declared in :mod:`sparc.cli`): the config from parsed ``args``, then :func:`run`."""
    from sparc.execution import set_threads

    config = RealStudyConfig(data=tuple(parse_source(d, args.format) for d in args.data),
                             train_data=tuple(parse_source(d, args.format) for d in args.train_data),
                             test_data=tuple(parse_source(d, args.format) for d in args.test_data),
                             protocols=None if args.protocols is None else tuple(args.protocols),
                             predictors=tuple(args.predictors), dt=args.dt,
                             horizons_s=None if args.horizons is None else tuple(args.horizons),
                             history=args.history, alphas=tuple(args.alphas), folds=args.folds,
                             epochs=args.epochs, seed=args.seed, scenes=tuple(args.scenes), out=args.out,
                             figures=not args.no_figures)
    set_threads(args.threads)
    run(config)
    if not args.quiet:
        sys.stdout.write((config.out / "real_table.md").read_text() + f"\nresults written to {config.out}/\n")
    return 0
