import json
import math
import re

import numpy as np
import pytest

from sparc import recorded
from sparc.errors import ConfigError
from sparc.studies import real as real_study
from sparc.studies.real import RealStudyConfig, aci_misses, clustered_interval, paired_bootstrap, run
from test_recorded import synthetic_citr, synthetic_ethucy


def test_clustered_interval_covers_the_mean_of_clustered_coverage():
    """Clips share a random effect: the clustered 95 % interval holds the true rate 0.9 in about 95 % of 400
    draws (band [0.91, 0.99]: about 3.7 sigma of 400 Bernoulli(0.95) trials); the naive binomial one less often."""
    rng = np.random.default_rng(0)
    hits = naive = 0
    for _ in range(400):
        p = 0.9 + rng.uniform(-0.08, 0.08, 30)  # 30 clips, mean rate 0.9
        sizes = rng.integers(5, 15, 30)
        values = np.concatenate([rng.random(n) < q for n, q in zip(sizes, p)]).astype(float)
        clusters = np.repeat(np.arange(30), sizes)
        _, lo, hi = clustered_interval(values, clusters)
        hits += lo <= 0.9 <= hi
        sd = math.sqrt(values.mean() * (1 - values.mean()) / len(values))
        naive += abs(values.mean() - 0.9) <= 1.96 * sd
    assert 0.91 <= hits / 400 <= 0.99 and naive < hits
    assert clustered_interval([1.0, 0.0], [0, 0]) == (0.5, 0.0, 1.0)
    with pytest.raises(ValueError, match=re.escape("clustered_interval needs at least one value; got 0")):
        clustered_interval([], [])


def test_paired_bootstrap_sees_a_shift_and_no_shift():
    rng = np.random.default_rng(1)
    clusters = np.repeat(np.arange(40), 20)
    base = rng.gamma(2, 1, 800)
    d, lo, hi = paired_bootstrap(0.8 * base, base, clusters, draws=500, seed=0)
    assert hi < 0 and lo <= d <= hi
    _, lo, hi = paired_bootstrap(base, base, clusters, draws=500, seed=0)
    assert lo == hi == 0.0


def test_aci_long_run_miss_rate_tracks_alpha_under_a_shift():
    """Test scores twice the calibration's: split conformal misses ~48 % at alpha = 0.1, ACI ~10 %."""
    rng = np.random.default_rng(2)
    cal = np.abs(rng.normal(size=2000))
    test = 2 * np.abs(rng.normal(size=(50, 400)))
    lengths = np.full(50, 400)
    miss = aci_misses(test, lengths, cal, 0.1, 0.05, delay=3)
    assert abs(miss.mean() - 0.1) < 0.02 and np.mean(test > np.quantile(cal, 0.9)) > 0.4
    short = aci_misses(test[:2], np.array([5, 400]), cal, 0.1, 0.05, delay=1)
    assert not short[0, 5:].any()  # padding never counts


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    root = synthetic_citr(tmp_path_factory.mktemp("citr"), clips_per_group=5, peds=4, frames=120)
    out = tmp_path_factory.mktemp("out")
    cfg = RealStudyConfig(data=(("citr", root),), history=3, horizons_s=(0.1, 0.5), epochs=3, folds=5, out=out,
                          bootstrap=50, sample_clips=1)
    return run(cfg), out


def test_study_pools_every_clip_once_and_writes_its_report(study):
    result, out = study
    assert set(result.config.protocols) == {"clips", "scenario"}
    folds = [v for k, v in result.folds.items() if k.startswith("clips/")]
    tested = [c for f in folds for c in f["clips"]["test"]]
    assert len(folds) == 5 and sorted(tested) == sorted(set(tested)) and len(tested) == 10
    for f in folds:
        assert not set(f["clips"]["test"]) & (set(f["clips"]["train"]) | set(f["clips"]["cal"]))
    assert sorted(k for k in result.folds if k.startswith("scenario/")) == ["scenario/grp_a", "scenario/grp_b"]
    doc = json.loads((out / "real_results.json").read_text(), parse_constant=lambda c: pytest.fail(f"non-JSON {c}"))
    assert doc == json.loads(json.dumps(result.to_dict()))
    table = (out / "real_table.md").read_text()
    assert "| clips | 0.5 | all | coupled |" in table and "## Adaptive conformal inference" in table
    (figure,) = out.glob("clip_clips_fold0_*.png")
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = {(r["protocol"], r["predictor"], r["horizon_s"], r["region"], r["calibration"], r["alpha"]): r
            for r in result.regions}
    assert len(rows) == 2 * 4 * 2 * 2 * 2 * 3
    one, multi = rows[("clips", "coupled", 0.5, "one_step", "step", 0.2)], rows[("clips", "coupled", 0.5,
                                                                                  "multi_step", "step", 0.2)]
    assert multi["mean_area_m2"] < one["mean_area_m2"]  # boxes of the nearer steps are smaller
    for r in result.regions:
        lo, hi = r["coverage_ci95"]
        assert 0 <= lo <= r["coverage"] <= hi <= 1
    err = {(e["protocol"], e["predictor"], e["horizon_s"], e["stratum"]): e for e in result.errors}
    cv = err[("clips", "constant_velocity", 0.5, "all")]
    assert cv["ade_m"] <= cv["fde_m"] + 1e-12 and cv["samples"] == sum(f["samples"]["test"] for f in folds)
    assert {d["minus"] for d in result.differences} == {"constant_velocity", "kalman", "vehicle_free"}


def test_study_is_deterministic(study):
    result, _ = study
    again = run(result.config.replace(out=None, protocols=("clips",)))
    assert again.errors == [e for e in result.errors if e["protocol"] == "clips"]


def test_transfer_and_several_data_sets_each_at_its_own_rate(tmp_path):
    citr = synthetic_citr(tmp_path / "a", clips_per_group=4, peds=3, frames=90)
    dut = synthetic_citr(tmp_path / "b", clips_per_group=4, peds=3, frames=90, fps=recorded.DUT_FPS, seed=1)
    result = run(RealStudyConfig(data=(("citr", citr), ("dut", dut)), train_data=(("citr", citr),),
                                 test_data=(("dut", dut),), protocols=("scenario", "transfer"), history=3,
                                 horizons_s=(0.1, 0.3), epochs=2, bootstrap=20, figures=False))
    assert sorted(k for k in result.folds if k.startswith("scenario")) == [
        "scenario/citr/grp_a", "scenario/citr/grp_b", "scenario/dut/grp_a", "scenario/dut/grp_b"]
    assert all(c.startswith("grp") for c in result.folds["transfer/transfer"]["clips"]["test"])
    message = r"its velocity columns imply 23\.9\d frames per second, but it is read at 29\.97"
    with pytest.raises(ValueError, match=message):
        run(RealStudyConfig(data=(("citr", dut),), protocols=("clips",), folds=2, figures=False))


def test_ethucy_leave_one_scene_out(tmp_path):
    root = synthetic_ethucy(tmp_path / "data")
    result = run(RealStudyConfig(data=(("ethucy", root),), scenes=("eth",), history=3, horizons_s=(0.4, 0.8),
                                 epochs=2, bootstrap=20, predictors=("constant_velocity", "vehicle_free")))
    assert list(result.folds) == ["scene/eth"] and not result.differences
    assert {a["group"] for a in result.aci} == {"all", "rec0_test"}


CONFIG_ERRORS = [
    (dict(), "RealStudyConfig needs data or train_data and test_data; got neither"),
    (dict(data=(("csv", "x"),)), "unknown data format 'csv'; choose one of 'citr', 'dut', 'ethucy'"),
    (dict(data=(("citr", "x"),), test_data=(("dut", "y"),)), "RealStudyConfig.train_data and test_data go together"),
    (dict(data=(("citr", "x"),), horizons_s=(0.25,)), "RealStudyConfig.horizons_s must be whole numbers of steps of "
                                                      "dt=0.1 s; got 0.25"),
    (dict(data=(("citr", "x"),), protocols=("scene",)), "protocol 'scene' is ETH/UCY's leave-one-scene-out"),
    (dict(data=(("citr", "x"),), protocols=("transfer",)), "protocol 'transfer' needs train_data and test_data"),
    (dict(data=(("citr", "x"),), predictors=("coupled",)), "predictor 'coupled' falls back to 'vehicle_free'"),
    (dict(data=(("citr", "x"),), predictors=("lstm",)), "unknown predictor 'lstm'"),
    (dict(data=("citr",)), "RealStudyConfig.data must hold (format, path) pairs; got 'citr'"),
]


@pytest.mark.parametrize("kwargs,message", CONFIG_ERRORS)
def test_config_errors(kwargs, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        RealStudyConfig(**kwargs)


def test_config_defaults_and_replace(tmp_path):
    cfg = RealStudyConfig(data=(("citr", tmp_path),))
    assert (cfg.dt, cfg.horizons_s, cfg.steps, cfg.protocols) == (0.1, (0.1, 0.4, 1.0, 2.0), (1, 4, 10, 20),
                                                                  ("clips", "scenario"))
    assert RealStudyConfig(data=(("ethucy", tmp_path),)).steps == (1, 3, 5)
    with pytest.raises(ConfigError, match=re.escape("unknown RealStudyConfig keys ['hstory']")):
        cfg.replace(hstory=3)
    assert cfg.scenes == recorded.ETHUCY_SCENES and cfg.gate_rule == "every_set" and cfg.step_draws == 20


def test_cli(tmp_path, capsys):
    from sparc.cli import _handler, _parser

    root = synthetic_ethucy(tmp_path / "data")
    args = _parser().parse_args(["study", "real", "--data", str(root), "--format", "ethucy",
                                 "--out", str(tmp_path / "o"), "--scenes", "eth", "--history", "3", "--epochs", "1",
                                 "--horizons", "0.4", "--predictors", "constant_velocity", "--no-figures"])
    assert _handler(args)(args) == 0
    assert "results written to" in capsys.readouterr().out and (tmp_path / "o" / "real_table.md").exists()
    for argv, message in ((["--data", str(tmp_path / "none"), "--format", "citr", "--quiet"],
                           f"CITR/DUT data folder not found: {tmp_path / 'none'}"),
                          (["--data", "somewhere"], "data 'somewhere' names no format; write FORMAT:PATH")):
        from sparc.cli import main

        assert main(["study", "real", *argv]) == 2
        assert capsys.readouterr().err.startswith(f"sparc: error: {message}")


def test_aci_stream_carries_the_state_across_short_tracks_of_a_clip():
    """Tracks of 15 steps (as on ETH/UCY), six at once, test scores twice the calibration's, delay 5: reset at
    every track, ACI misses far more than alpha = 0.1 (it never gets going); carried along the clip, within 2 points."""
    rng = np.random.default_rng(3)
    cal = np.abs(rng.normal(size=2000))
    clips, tracks, length = 20, 120, 15
    start = rng.integers(0, 300, (clips, tracks))
    times = (start[..., None] + np.arange(length)).ravel()
    streams = np.repeat(np.arange(clips), tracks * length)
    scores = 2 * np.abs(rng.normal(size=times.shape))
    carried = real_study.aci_misses_stream(scores, times, streams, cal, 0.1, 0.05, delay=5)
    reset = aci_misses(scores.reshape(-1, length), np.full(clips * tracks, length), cal, 0.1, 0.05, delay=5)
    assert abs(carried.mean() - 0.1) < 0.02 and reset.mean() > 0.2
    one = real_study.aci_misses_stream(scores[:length], times[:length], streams[:length], cal, 0.1, 0.05, delay=100)
    np.testing.assert_array_equal(one, scores[:length] > np.sort(cal)[math.ceil(2001 * 0.9) - 1])  # no feedback yet
