import dataclasses
import re

import numpy as np
import pytest

from sparc.conformal import conformal_rank
from sparc.data import TrajectoryDataset, collect
from sparc.errors import ConfigError, FileFormatError
from sparc.mlp import TrainConfig
from sparc.models import CrosswalkScenario
from sparc.pipeline import FitConfig, FittedSPARC, fit, stage_seeds
from sparc.safety import PathFilter

SMALL = FitConfig(train_trajectories=40, val_trajectories=10, cal_trajectories=60, history=3, horizon=4,
                  train=TrainConfig(epochs=2))


@pytest.fixture(scope="module")
def fitted():
    return fit(CrosswalkScenario(), SMALL)


def test_fit_calibrates_every_score(fitted):
    assert set(fitted.calibrators) == {"paper", "joint", "horizon", "horizon_agent", "horizon_pooled"}
    assert all(fitted.calibrators[s].n == 60 for s in ("paper", "joint", "horizon", "horizon_agent"))
    pooled = fitted.calibrators["horizon_pooled"]
    assert pooled.event == "horizon_pooled" and pooled.episodes == 60 and pooled.n == 60 * 97  # every window
    np.testing.assert_array_equal(pooled.scales, fitted.calibrators["horizon_agent"].scales)
    assert fitted.dt == CrosswalkScenario().dt
    assert fitted.calibrators["horizon_agent"].seed == stage_seeds(0)["calibrate"]
    assert fitted.training["samples"] == 40 * 97  # 100 - 4 + 1 windows of each training trajectory
    assert fitted.predictor.horizon == 4 and fitted.predictor.history == 3


def test_fit_trains_only_on_the_steps_before_an_episode_ended():
    scenario = CrosswalkScenario()
    data = collect(scenario, 110, seed=1)
    data.trajectories.length[:] = np.arange(110) % 50 + 10  # as if the episodes had ended after 10..59 steps
    fitted = fit(scenario, SMALL, data=data)
    train = data.split({"train": 40, "val": 10, "cal": 60}, seed=stage_seeds(0)["split"])["train"]
    assert fitted.training["samples"] == train.trajectories.length.sum()


def test_saved_fit_roundtrips_and_is_refused_elsewhere(fitted, tmp_path):
    path = fitted.save(tmp_path / "fitted.sparc")
    again = FittedSPARC.load(path, scenario=CrosswalkScenario())
    windows = np.random.default_rng(0).normal(size=(8, 3, 6)).astype(np.float32)
    np.testing.assert_array_equal(again.predictor.predict_horizon(windows), fitted.predictor.predict_horizon(windows))
    for score, cal in fitted.calibrators.items():
        np.testing.assert_array_equal(again.calibrators[score].radius(0.1), cal.radius(0.1))
    assert again.config.to_dict() == fitted.config.to_dict() and again.scenario == fitted.scenario
    msg = ("was fitted for another scenario (agent.crosswalk_centre: stored 42.0 vs given 30.0; "
           "crosswalk_centre: stored 42.0 vs given 30.0)")
    with pytest.raises(FileFormatError, match=re.escape(msg)):
        FittedSPARC.load(path, scenario=CrosswalkScenario(crosswalk_centre=30.0))
    data = path.read_bytes()
    (tmp_path / "cut.sparc").write_bytes(data[: len(data) // 2])
    with pytest.raises(FileFormatError, match="corrupt or truncated"):
        FittedSPARC.load(tmp_path / "cut.sparc")
    (tmp_path / "junk.sparc").write_bytes(b"not a fit")
    with pytest.raises(FileFormatError, match="is not a SPARC fitted file"):
        FittedSPARC.load(tmp_path / "junk.sparc")


def test_controller_from_a_fit(fitted):
    scenario = CrosswalkScenario()
    path = PathFilter(system=scenario.system, d_safe=1.0)
    controller = fitted.controller("horizon_agent", 0.15, path)
    assert controller.describe()["event"] == "horizon_agent" and controller.horizon == 4 and controller.dt == 0.1
    assert fitted.controller("horizon_pooled", 0.15, path).describe()["event"] == "horizon_pooled"
    assert fitted.controller("horizon_agent", 0.15, path, 0.1).dt == 0.1  # the fit's own dt may be given
    with pytest.raises(ConfigError, match=re.escape("unknown score 'nope'; this fit calibrated ['horizon', "
                                                    "'horizon_agent', 'horizon_pooled', 'joint', 'paper']")):
        fitted.controller("nope", 0.1, None)


@pytest.mark.parametrize("dt, message", [
    (0.2, "dt=0.2 differs from the fit's dt=0.1 s (its predictor and radii are per step of that period); refit "
          "SPARC for the new control period"),
    (0.0, "dt must be a finite number > 0; got 0.0"),
    (-0.1, "dt must be a finite number > 0; got -0.1"),
    (float("nan"), "dt must be a finite number > 0; got nan"),
])
def test_the_controller_of_a_fit_refuses_another_or_a_bad_dt(fitted, dt, message):
    path = PathFilter(system=CrosswalkScenario().system, d_safe=1.0)
    with pytest.raises(ValueError, match=re.escape(message)):
        fitted.controller("horizon_agent", 0.15, path, dt)


@pytest.mark.parametrize("dt", [0.0, -0.1, float("nan"), float("inf")])
def test_sparc_controller_refuses_a_dt_that_is_not_finite_and_positive(dt):
    from sparc.control import SPARCController
    from sparc.safety import SafetyFilter

    scenario = CrosswalkScenario()
    with pytest.raises(ValueError, match=re.escape(f"dt must be a finite number > 0; got {dt!r}")):
        SPARCController(None, np.zeros(2), SafetyFilter(system=scenario.system, d_safe=1.0), dt)


def test_same_seed_same_fit_other_seed_other_fit():
    small = FitConfig(train_trajectories=20, val_trajectories=5, cal_trajectories=20, train=TrainConfig(epochs=1))
    a, b = fit(CrosswalkScenario(), small), fit(CrosswalkScenario(), small)
    c = fit(CrosswalkScenario(), dataclasses.replace(small, seed=1))
    np.testing.assert_array_equal(a.calibrators["joint"].radius(0.1), b.calibrators["joint"].radius(0.1))
    assert not np.array_equal(a.calibrators["joint"].radius(0.1), c.calibrators["joint"].radius(0.1))


@pytest.mark.parametrize("kwargs, msg", [
    ({"history": 0}, "FitConfig.history must be an integer >= 1; got 0"),
    ({"seed": -1}, "FitConfig.seed must be an integer >= 0; got -1"),
    ({"train": {"epochs": 3}}, "FitConfig.train must be a sparc.mlp.TrainConfig; got dict"),
])
def test_fit_config_errors(kwargs, msg):
    with pytest.raises(ValueError, match=re.escape(msg)):
        FitConfig(**kwargs)


def test_fit_refuses_another_config_type():
    with pytest.raises(ConfigError, match=re.escape("config must be a sparc.pipeline.FitConfig; got dict")):
        fit(CrosswalkScenario(), {"history": 3})


def test_fit_from_data_alone_takes_its_description():
    """Rollouts SPARC did not simulate (a third-party simulator's): scenario=None, described by the data."""
    data = collect(CrosswalkScenario(), 110, seed=2)
    fitted = fit(None, SMALL, data=data)
    assert fitted.scenario == data.scenario and set(fitted.calibrators) >= {"joint", "horizon_agent"}
    with pytest.raises(ConfigError, match=re.escape("fit needs a scenario to collect data or to calibrate in closed "
                                                    "loop; scenario=None takes data= and no deploy= (got data=None")):
        fit(None, SMALL)


def test_a_fit_of_the_previous_format_is_refused_by_its_version(fitted, tmp_path):
    """Version 3 fits held only the MLP, without the predictor's kind; such a file is refused by its
    header, not read as a fit whose predictor cannot be rebuilt."""
    from sparc._io import write_checked
    from sparc.pipeline import FITTED_VERSION

    payload = fitted.save(tmp_path / "now.sparc").read_bytes().partition(b"\n")[2]
    path = write_checked(tmp_path / "old.sparc", "fitted", 3, payload)
    with pytest.raises(FileFormatError, match=re.escape(f"{path} has fitted format version 3; this SPARC reads "
                                                        f"version {FITTED_VERSION}")):
        FittedSPARC.load(path)
    assert FITTED_VERSION == 4 and FittedSPARC.load(tmp_path / "now.sparc").config == fitted.config


def test_the_fit_config_holds_one_seed(fitted):
    """``fit.seed`` is the run's only seed: the recipe holds none, and the stored config is the one given."""
    assert "seed" not in fitted.config.to_dict()["train"] and fitted.config == SMALL
    with pytest.raises(TypeError, match="seed"):
        TrainConfig(epochs=2, seed=1)


def test_load_refuses_a_checksummed_file_that_holds_no_fit(fitted, tmp_path):
    """A valid checksum over content that is not a fit, or a fit's metadata with keys missing: the
    file-format error names what is wrong (not pickle's or a bare KeyError)."""
    import io
    import json

    import torch

    from sparc._io import write_checked
    from sparc.pipeline import FITTED_VERSION

    path = write_checked(tmp_path / "text.sparc", "fitted", FITTED_VERSION, b"plain text, not a torch file")
    with pytest.raises(FileFormatError, match=re.escape(f"{path} has a valid checksum but its content is not a fit")):
        FittedSPARC.load(path)
    good = fitted.save(tmp_path / "good.sparc")
    blob = torch.load(io.BytesIO(good.read_bytes().partition(b"\n")[2]), weights_only=True)
    meta = json.loads(blob["meta"])
    for key in ("calibrators", "config", "predictor"):
        buf = io.BytesIO()
        torch.save({"meta": json.dumps({k: v for k, v in meta.items() if k != key}), "weights": blob["weights"]}, buf)
        path = write_checked(tmp_path / f"no_{key}.sparc", "fitted", FITTED_VERSION, buf.getvalue())
        with pytest.raises(FileFormatError, match=re.escape(f"{path} is not a complete fit: its metadata lacks {key}")):
            FittedSPARC.load(path)
    with pytest.raises(FileFormatError, match=re.escape(f"{tmp_path} is a directory, not a SPARC fitted file")):
        FittedSPARC.load(tmp_path)


def test_a_fit_loads_in_another_scenario_only_when_asked_and_records_the_shift(fitted, tmp_path):
    path = fitted.save(tmp_path / "fitted.sparc")
    moved = CrosswalkScenario(crosswalk_centre=30.0)
    with pytest.raises(FileFormatError, match=re.escape("pass allow_shift=True to deploy it there anyway")):
        FittedSPARC.load(path, scenario=moved)
    with pytest.warns(UserWarning, match=re.escape("was fitted for another scenario; deployed anyway (allow_shift)")):
        shifted = FittedSPARC.load(path, scenario=moved, allow_shift=True)
    assert shifted.shift == [("agent.crosswalk_centre", 42.0, 30.0), ("crosswalk_centre", 42.0, 30.0)]
    assert FittedSPARC.load(path, scenario=CrosswalkScenario(), allow_shift=True).shift == []


def test_a_class_of_a_script_run_as_main_is_recorded_under_the_name_other_scripts_import(tmp_path):
    """A fit saved by ``python own.py`` describes its classes as ``own.Robot``, not ``__main__.Robot``,
    so that another script importing ``own`` can load it."""
    import subprocess
    import sys

    (tmp_path / "own.py").write_text(
        "from sparc._io import describe, qualified_name\n"
        "class Robot:\n    speed = 1.0\n"
        "if __name__ == '__main__':\n    print(qualified_name(Robot), describe(Robot())['class'])\n")
    (tmp_path / "other.py").write_text("import own\nfrom sparc._io import describe\n"
                                       "print(describe(own.Robot())['class'])\n")
    run = lambda script: subprocess.run([sys.executable, script], cwd=tmp_path, capture_output=True, text=True,  # noqa: E731
                                        check=True).stdout.split()
    assert run("own.py") == ["own.Robot", "own.Robot"] and run("other.py") == ["own.Robot"]


def test_one_step_scores_of_a_multi_step_fit_cover_every_step_they_are_applied_at():
    """Split conformal holds given the pool's bag of trajectories, so over random recalibrations of
    one pool the mean coverage of a new trajectory is exactly k / (n + 1). The one-step regions of a
    k = 8 fit are applied at every step: counted over every step with a region, from the boxes
    themselves, the joint box and each coordinate of the paper's box cover as calibrated (calibrated
    on the first T - k + 1 windows only, they fell 4-6 points short here)."""
    from sparc.pipeline import calibrate

    scenario, alpha, n = CrosswalkScenario(steps=30), 0.2, 100
    fitted = fit(scenario, FitConfig(train_trajectories=40, val_trajectories=10, cal_trajectories=60, history=3,
                                     horizon=8, train=TrainConfig(epochs=1)))
    pool = collect(scenario, 600, seed=5)
    train = collect(scenario, 40, seed=6)
    traj = pool.trajectories
    windows, _ = pool.windows(3)
    velocity = fitted.predictor.predict(windows.reshape(-1, *windows.shape[2:])).reshape(len(pool), 30, -1, 2)
    y, live = traj.agent_position, traj.valid()
    rng = np.random.default_rng(7)
    joint, paper = [], []
    for _ in range(150):
        order = rng.permutation(len(pool))
        cal_part = TrajectoryDataset(traj.take(np.sort(order[:n])), pool.dt, pool.scenario, pool.agent)
        test = order[n:]
        cals = calibrate(fitted.predictor, train, cal_part, horizon=8, seed=0)
        for score, out in (("joint", joint), ("paper", paper)):
            region = cals[score].predict_region(y[test, :-1].reshape(-1, 1, 2), velocity[test].reshape(-1, 1, 2),
                                                scenario.dt, alpha)
            nxt = y[test, 1:].reshape(-1, 1, 2)
            inside = ((region.lower <= nxt) & (nxt <= region.upper)).reshape(len(test), 30, 2)
            inside |= ~live[test][..., None]  # steps after an episode ended count nothing
            per_episode = inside.all(axis=1)  # (test, 2): every step, per coordinate
            out.append(per_episode.all(axis=1).mean() if score == "joint" else per_episode.mean(axis=0))
    expected = conformal_rank(n, alpha) / (n + 1)
    assert abs(np.mean(joint) - expected) < 0.01, (np.mean(joint), expected)
    assert np.all(np.abs(np.mean(paper, axis=0) - expected) < 0.01), (np.mean(paper, axis=0), expected)


def test_the_training_split_is_read_in_pieces_with_the_numbers_of_one_pass(monkeypatch):
    """training_samples and residual_rms go through a split a few trajectories at a time (the whole
    windows and residuals of 10000 trajectories at 9 agents are GB): the samples and the scales are
    those of one pass over it, to the bit, and episodes that finished early keep their live steps only."""
    from sparc import data
    from sparc.conformal import ConformalCalibrator, HorizonCalibrator
    from sparc.models import AuthorsScenario
    from sparc.pipeline import training_samples

    scenario = AuthorsScenario(pedestrians=2, reference_speed=None)
    part = collect(scenario, 7, seed=3)
    assert len(set(part.trajectories.length)) > 1  # episodes of several lengths
    fitted = fit(scenario, FitConfig(horizon=4, train_trajectories=20, val_trajectories=5, cal_trajectories=10,
                                     train=TrainConfig(epochs=1)))
    whole = {"x": training_samples(part, 5, 4), "rms": data.residual_rms(fitted.predictor, part),
             "rms1": data.residual_rms(fitted.predictor, part, one_step=True)}
    monkeypatch.setattr(data, "CHUNK_TRAJECTORIES", 3)  # pieces of 3, 3 and 1 trajectories
    x, y = training_samples(part, 5, 4)
    windows, targets = part.horizon_windows(5, 4)
    live = part.trajectories.valid()[:, :windows.shape[1]].reshape(-1)
    np.testing.assert_array_equal(x, windows.reshape(-1, 5, windows.shape[3])[live])
    np.testing.assert_array_equal(y, targets.reshape(len(live), -1, 2)[live])
    np.testing.assert_array_equal(x, whole["x"][0])
    for one_step, calibrator in ((False, HorizonCalibrator("horizon")), (True, ConformalCalibrator("paper"))):
        made = calibrator.fit(data.residuals(fitted.predictor, part, one_step=one_step)).scales
        np.testing.assert_array_equal(data.residual_rms(fitted.predictor, part, one_step=one_step), made)
        np.testing.assert_array_equal(whole["rms1" if one_step else "rms"], made)


def test_fit_scales_refuses_scales_of_another_shape_or_a_vanishing_one():
    from sparc.conformal import ConformalCalibrator, HorizonCalibrator

    with pytest.raises(ValueError, match=re.escape("rms must have shape (2); got (3, 2)")):
        ConformalCalibrator("paper").fit_scales(np.ones((3, 2)))
    with pytest.raises(ValueError, match=re.escape("rms must have shape (any, 2); got (2,)")):
        HorizonCalibrator("horizon").fit_scales(np.ones(2))
    with pytest.raises(ConfigError, match="must not vanish"):
        HorizonCalibrator("horizon").fit_scales([[1.0, 0.0]])
