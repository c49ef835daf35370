import re

import pytest

from sparc._io import read_results
from sparc.cli import main
from sparc.errors import ConfigError, FileFormatError
from sparc.pipeline import FitConfig
from sparc.studies.paper import PaperStudyConfig, evaluate, run

TINY = {"fit.train_trajectories": 60, "fit.val_trajectories": 10, "fit.cal_trajectories": 60, "fit.train.epochs": 2,
        "episodes": 600, "alpha_sweep": (0.1, 0.3), "record": 20, "shard_size": 250}

CONTRACT = {"name", "score", "alpha", "episodes", "collisions", "collision_rate", "collision_ci95",
            "relative_collision_rate", "collisions_while_stopped", "infeasible_steps", "coverage_step",
            "coverage_episode", "mean_speed"}


def _strip_timings(doc):
    """The results without wall times and without the figures switch."""
    doc = dict(doc, config=dict(doc["config"]))
    doc.pop("timings_s")
    doc.pop("sha256", None)
    doc["config"].pop("figures")
    return doc


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    return run(PaperStudyConfig.default(**TINY), out=out), out


def test_report_files_and_results_contract(study):
    result, out = study
    for name in ("results.json", "table.md", "table.csv", "fig3_map.png", "fig4_scores.png", "fig5_prediction.png",
                 "collision_vs_alpha.png", "episodes.gif", "fitted.sparc", "training_loss.png"):
        assert (out / name).stat().st_size > 0, name
    doc = read_results(out / "results.json")
    assert doc["format"] == "sparc-results" and doc["format_version"] == 2
    assert {"sparc_version", "seed", "episodes", "steps", "scenario", "controllers", "timings_s"} <= set(doc)
    assert set(doc["timings_s"]) == {"collect", "train", "calibrate", "evaluate"}
    names = {(c["name"], c["score"], c["alpha"]) for c in doc["controllers"]}
    assert {("reference", None, None), ("vanilla_cbf", None, None), ("sparc", "paper", 0.15),
            ("sparc", "joint", 0.5)} <= names
    for c in doc["controllers"]:
        assert CONTRACT <= set(c)
        lo, hi = c["collision_ci95"]
        assert lo <= c["collision_rate"] <= hi
        if c["name"] == "sparc":
            assert 0 <= c["coverage_episode"] <= c["coverage_step"] <= 1
    table = (out / "table.md").read_text()
    assert "SPARC (alpha=0.15) | paper" in table and "| 1.62 | 14.46 |" in table
    assert "the paper's claim" in table


def test_the_episodes_gif_is_each_frame_of_a_full_draw(study, tmp_path):
    """The GIF's frames are blitted (the still parts drawn once): one per recorded step and episode
    at the stride, the same pixels as a full draw of that frame but for antialiasing at a few edges."""
    import io

    import numpy as np
    from PIL import Image, ImageSequence

    from sparc.studies.plotting import animate_episodes, pyplot

    result, out = study
    sims = {(s.controller["name"], s.controller["score"]): s for s in result.simulations}
    runs = {"SPARC": sims[("sparc", "paper")], "Vanilla CBF": sims[("vanilla_cbf", None)]}
    scenario, steps = PaperStudyConfig.default(**TINY).scenario, result.results["steps"]
    path = animate_episodes(scenario, runs, [1, 3], tmp_path / "a.gif", stride=10)
    frames = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(Image.open(path))]
    assert len(frames) == 2 * (steps // 10 + 1) and not np.array_equal(frames[0], frames[-1])
    plt = pyplot()  # the last frame drawn whole: the figure of animate_episodes, every artist at once
    drawn = {}
    original = plt.close
    plt.close = lambda fig: drawn.setdefault("fig", fig)
    try:
        animate_episodes(scenario, runs, [1, 3], tmp_path / "b.gif", stride=10)
    finally:
        plt.close = original
    fig = drawn["fig"]
    for artist in fig.findobj(lambda a: a.get_animated()):
        artist.set_animated(False)
    buf = io.BytesIO()
    fig.savefig(buf, format="rgba", dpi=fig.dpi)
    plt.close(fig)
    whole = np.frombuffer(buf.getvalue(), np.uint8).reshape(frames[-1].shape[0], frames[-1].shape[1], 4)[..., :3]
    quantised = np.asarray(Image.fromarray(np.ascontiguousarray(whole)).quantize().convert("RGB")).astype(int)
    differ = np.abs(quantised - frames[-1]).max(axis=2) > 16
    assert differ.mean() < 1e-3, differ.mean()


def test_same_seed_gives_identical_results(study, tmp_path):
    result, out = study
    run(PaperStudyConfig.default(**TINY, figures=False), out=tmp_path)
    assert _strip_timings(read_results(tmp_path / "results.json")) == _strip_timings(read_results(out / "results.json"))


def test_evaluate_reuses_the_fit(study, tmp_path):
    result, out = study
    config = PaperStudyConfig.default(**TINY, figures=False)
    again = evaluate(config, out / "fitted.sparc", out=tmp_path)
    assert again.results["controllers"] == result.results["controllers"]


def test_evaluate_takes_the_fit_config_of_the_fit(study):
    """The evaluated config is the study's with the stored fit's config: its seed (hence the same
    episodes), sizes, history and horizon, not the ones of the config given."""
    result, out = study
    other = PaperStudyConfig.default(**TINY, figures=False).replace(**{"fit.seed": 5, "fit.train_trajectories": 30})
    again = evaluate(other, out / "fitted.sparc")
    assert again.results["config"]["fit"] == result.results["config"]["fit"]
    assert again.results["seed"] == 0 and again.results["controllers"] == result.results["controllers"]


def test_a_stored_fit_serves_exactly_the_study_of_its_fit_config(study, monkeypatch):
    """``fitted.config == config.fit`` decides reuse: the same fit config reuses it, one epoch more refits."""
    from sparc.pipeline import FittedSPARC
    from sparc.studies import paper

    _, out = study
    stored = FittedSPARC.load(out / "fitted.sparc").sources
    monkeypatch.setattr(paper, "sources_digest", lambda: stored)  # sources edited since the fixture: not the point
    config = PaperStudyConfig.default(**TINY, figures=False)
    assert paper._load_fitted(config, out) is not None
    assert paper._load_fitted(config.replace(**{"fit.train.epochs": 3}), out) is None
    assert paper._load_fitted(config.replace(**{"fit.seed": 1}), out) is None


def test_evaluate_refuses_a_fit_for_another_scenario(study):
    _, out = study
    from sparc.models.scenarios import CrosswalkScenario

    config = PaperStudyConfig.default(**TINY, scenario=CrosswalkScenario(d_safe=2.0))
    message = "was fitted for another scenario (d_safe: stored 1.0 vs given 2.0)"
    with pytest.raises(ValueError, match=re.escape(message)):
        evaluate(config, out / "fitted.sparc")


def test_cli_reproduce_and_bad_input(tmp_path, capsys):
    assert main(["reproduce", "--episodes", "0", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["sparc: error: --episodes must be an integer >= 1; got 0"]
    assert main(["evaluate", "--fitted", str(tmp_path / "missing.sparc"), "--out", str(tmp_path), "--quiet"]) == 2
    assert "fitted file not found" in capsys.readouterr().err


@pytest.mark.parametrize("changes, msg", [
    ({"alphas": (0.15, 1.0)}, "PaperStudyConfig alpha must be a number in the open interval (0, 1); got 1.0"),
    ({"fit.history": 0}, "FitConfig.history must be an integer >= 1; got 0"),
    ({"gamma": -1.0}, "PaperStudyConfig.gamma must be > 0; got -1.0"),
    ({"fit": {"seed": 1}}, "PaperStudyConfig.fit must be a sparc.pipeline.FitConfig; got dict"),
    ({"gamma.rate": 1}, "gamma holds no nested config (float); got the keys gamma.rate"),
])
def test_config_errors(changes, msg):
    with pytest.raises(ValueError, match=re.escape(msg)):
        PaperStudyConfig.default(**changes)


@pytest.mark.parametrize("make", [PaperStudyConfig.default, PaperStudyConfig.full, PaperStudyConfig.vehicle2d,
                                  PaperStudyConfig.default().replace])
def test_config_rejects_unknown_keys(make):
    with pytest.raises(ConfigError, match=re.escape("unknown PaperStudyConfig key 'epochs'; known keys: scenario, "
                                                    "collection, fit, gamma")):
        make(epochs=3)
    with pytest.raises(ConfigError, match=re.escape("unknown FitConfig key 'fit.epochs'; known keys of fit: "
                                                    "train_trajectories, val_trajectories")):
        make(**{"fit.epochs": 3})


def test_presets_are_changes_of_the_defaults():
    """One home per value: the presets change the defaults' nested fields, a preset's changes come
    before the caller's, and the paper's scale composes with the 2-D vehicle's preset."""
    from sparc.studies.paper import FULL_SCALE

    full = PaperStudyConfig.full()
    assert (full.fit.train_trajectories, full.fit.train.epochs, full.episodes) == (10_000, 50, 100_000)
    assert full.fit.train.batch_size == FitConfig().train.batch_size and full.fit.seed == 0
    assert PaperStudyConfig.full(**{"fit.train.epochs": 2}).fit.train.epochs == 2
    both = PaperStudyConfig.vehicle2d(**FULL_SCALE)
    assert (both.fit.horizon, both.fit.train.epochs, both.episodes, both.relative_degree) == (10, 50, 100_000, 2)
    assert PaperStudyConfig.default().seeds() == PaperStudyConfig.default(**{"fit.train.epochs": 1}).seeds()
    assert PaperStudyConfig.default().seeds() != PaperStudyConfig.default(**{"fit.seed": 1}).seeds()


def test_results_of_the_previous_format_are_refused_by_their_version(study, tmp_path):
    """Results of format 1 (flat configs, three seeds) are refused loudly, not misread."""
    import hashlib
    import json

    from sparc._io import _canonical

    _, out = study
    doc = json.loads((out / "results.json").read_text())
    doc["format_version"] = 1
    doc["sha256"] = hashlib.sha256(_canonical({k: v for k, v in doc.items() if k != "sha256"})).hexdigest()
    (tmp_path / "old.json").write_text(json.dumps(doc))
    with pytest.raises(FileFormatError, match="has results format version 1; this SPARC reads 2"):
        read_results(tmp_path / "old.json")


def test_results_file_refuses_corruption(study, tmp_path):
    _, out = study
    text = (out / "results.json").read_text()
    (tmp_path / "edited.json").write_text(text.replace('"collisions": ', '"collisions": 1', 1))
    with pytest.raises(FileFormatError, match="is corrupt: its checksum does not match its content"):
        read_results(tmp_path / "edited.json")
    (tmp_path / "cut.json").write_text(text[: len(text) // 2])
    with pytest.raises(FileFormatError, match="is not valid JSON"):
        read_results(tmp_path / "cut.json")


def test_nothing_is_reused_through_the_same_out_after_the_library_sources_changed(tmp_path, monkeypatch, caplog):
    """A ``git pull`` or an edit of the library between two runs into one directory: the fit and
    every shard are made again (the digest of the sources is in their keys)."""
    from sparc import _io
    from sparc.studies import paper

    small = dict(TINY, **{"fit.train_trajectories": 30}, episodes=100, alphas=(0.15,), alpha_sweep=(), figures=False)
    config = PaperStudyConfig.default(**small, controllers=("reference", "cbf:joint"))
    first = run(config, out=tmp_path)
    shards = {p.name for p in (tmp_path / "shards").iterdir()}
    assert first.results["sparc_sources"] == _io.sources_digest()
    for module in (_io, paper):
        monkeypatch.setattr(module, "sources_digest", lambda: "edited")
    caplog.set_level("INFO", logger="sparc")
    again = run(config, out=tmp_path)
    assert "not reusing the fitted model" in caplog.text and "other library sources made it" in caplog.text
    assert len(shards) == 2 and len(list((tmp_path / "shards").iterdir())) == 4  # each controller's shards anew
    assert again.results["controllers"] == first.results["controllers"]  # the same code in fact: the same numbers


def test_changed_pedestrian_model_is_not_reused_through_the_same_out(tmp_path, monkeypatch):
    """The issue's example through run(config, out=...): neither the fitted model nor any row, the
    reference row included, survives a change to the user's pedestrian model."""
    from user_models import Walker, WalkerCrosswalk

    small = dict(TINY, **{"fit.train_trajectories": 30}, episodes=300, alphas=(0.15,), alpha_sweep=(), figures=False)
    config = PaperStudyConfig.default(**small, scenario=WalkerCrosswalk(), controllers=("reference", "cbf:joint"))
    first = run(config, out=tmp_path).results["controllers"]
    monkeypatch.setattr(Walker, "speed", 3.0)
    again = run(config, out=tmp_path).results["controllers"]
    assert again == run(config).results["controllers"]
    assert again[0]["collisions"] != first[0]["collisions"]


class _Stop(Exception):
    pass


@pytest.mark.parametrize("module, config", [("paper", "PaperStudyConfig"), ("guarantees", "GuaranteeStudyConfig")])
def test_each_study_hands_its_own_fit_config_to_the_fit(module, config, monkeypatch):
    """No translation on the way: ``pipeline.fit`` receives the study config's ``fit`` object itself."""
    import importlib

    studies = importlib.import_module(f"sparc.studies.{module}")
    config, seen = getattr(studies, config).default(**{"fit.train_trajectories": 30, "fit.seed": 4}), []

    def fit(scenario, fit_config, **kwargs):
        seen.append(fit_config)
        raise _Stop

    monkeypatch.setattr(studies, "fit", fit)
    monkeypatch.setattr(studies, "collect_data", lambda *args, **kwargs: None, raising=False)
    with pytest.raises(_Stop):
        studies.run(config)
    assert seen[0] is config.fit
