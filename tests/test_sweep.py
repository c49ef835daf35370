import dataclasses
import json
import os
import re
import signal
import time
from concurrent.futures import Executor
from pathlib import Path

import numpy as np
import pytest

from sparc import __version__
from sparc._io import sources_digest, write_results
from sparc.errors import ConfigError
from sparc.execution import dask_executor
from sparc.studies.paper import PaperStudyConfig
from sparc.studies.sweep import SweepConfig, expand, load, main_from_args, run_sweep

TINY_BASE = {"fit": {"train_trajectories": 40, "val_trajectories": 10, "cal_trajectories": 40, "train": {"epochs": 1}},
             "episodes": 300, "shard_size": 100, "alphas": [0.2], "alpha_sweep": [0.2]}
TINY = {"sweep": {"master_seed": 7, "repeats": 2}, "base": TINY_BASE, "grid": {"gamma": [0.5, 2.0]}}
EXAMPLES = Path(__file__).resolve().parents[1] / "examples" / "sweeps"


@pytest.mark.parametrize("doc, msg", [
    ({"sweeps": {}}, "unknown table [sweeps] in the sweep file; allowed: [sweep], [base], [grid]"),
    ({"sweep": {"master-seed": 1}},
     "unknown key 'master-seed' in [sweep]; allowed: figures, master_seed, plot_x, preset, repeats, seeds"),
    ({"base": {"fit": {"train": {"epoch": 2}}}}, "unknown key 'fit.train.epoch' in [base]; allowed: "
     "fit.train.batch_size, fit.train.epochs, fit.train.hidden, fit.train.lr, fit.train.lr_gamma, "
     "fit.train.lr_step_epochs"),
    ({"base": {"fit": {"seed": 3}}}, "'fit.seed' cannot be set in [base]: it is set by [sweep] master_seed or seeds"),
    ({"grid": {"fit": {"train": {"seed": [1, 2]}}}},
     "unknown key 'fit.train.seed' in [grid]; allowed: fit.train.batch_size"),
    ({"base": {"fit": {"train": 3}}}, "[base] fit.train must be a table of fit.train.* keys; got 3"),
    ({"grid": {"gamma": 0.5}}, "[grid] gamma must be a non-empty list of values; got 0.5"),
    ({"grid": {"gamma": [1.0, "high"]}}, "[grid] gamma[1] must be a number; got 'high'"),
    ({"grid": {"episodes": [100, 2.5]}}, "[grid] episodes[1] must be an integer; got 2.5"),
    ({"grid": {"alpha_sweep": [0.1, 0.2]}}, "[grid] alpha_sweep[0] must be a list; got 0.1"),
    ({"grid": {"gamma": [1.0, 1]}}, "[grid] gamma lists 1.0 more than once"),
    ({"grid": {"gamma": [-1.0]}}, "[grid] gamma = -1.0: PaperStudyConfig.gamma must be > 0; got -1.0"),
    ({"base": {"episodes": 0}}, "[base]: PaperStudyConfig.episodes must be an integer >= 1; got 0"),
    ({"base": {"gamma": 1.0}, "grid": {"gamma": [2.0]}}, "'gamma' is in both [base] and [grid]; keep it in one"),
    ({"sweep": {"seeds": [1], "repeats": 2}},
     "[sweep] seeds replaces master_seed and repeats; give either seeds or those"),
    ({"sweep": {"seeds": [1, 1]}}, "[sweep] seeds must be distinct; got [1, 1]"),
    ({"sweep": {"repeats": 0}}, "[sweep] repeats must be an integer >= 1; got 0"),
    ({"sweep": {"preset": "paper"}}, "[sweep] preset must be one of 'default', 'full', 'vehicle2d'; got 'paper'"),
    ({"sweep": {"plot_x": "episodes"}, "grid": {"gamma": [1.0]}},
     "[sweep] plot_x must be a [grid] key or 'seed'; choose one of 'gamma', 'seed'; got 'episodes'"),
])
def test_schema_errors_name_the_key(doc, msg):
    with pytest.raises(ConfigError, match=re.escape(msg)):
        SweepConfig.from_dict(doc)


def test_unknown_key_lists_the_allowed_ones():
    config = PaperStudyConfig.default()
    allowed = sorted(f.name + ".*" if dataclasses.is_dataclass(getattr(config, f.name)) else f.name
                     for f in dataclasses.fields(config)
                     if f.name not in ("figures", "progress") and getattr(config, f.name) is not None)
    msg = f"unknown key 'gama' in [grid]; allowed: {', '.join(allowed)}"
    with pytest.raises(ConfigError, match=re.escape(msg)):
        SweepConfig.from_dict({"grid": {"gama": [1.0]}})
    assert "gamma, " in msg and "scenario.*" in msg and "fit.*" in msg and "seed" not in msg.replace("fit.*", "")
    with pytest.raises(ConfigError, match=re.escape("unknown key 'fit.epochs' in [base]; allowed: "
                                                    "fit.cal_trajectories, fit.history, fit.horizon, fit.predictor, "
                                                    "fit.train.*")):
        SweepConfig.from_dict({"base": {"fit": {"epochs": 2}}})


@pytest.mark.parametrize("old, new, value", [("cal_trajectories", "fit.cal_trajectories", 30),
                                             ("train.epochs", "fit.train.epochs", 3), ("horizon", "fit.horizon", 2)])
def test_old_flat_keys_are_read_as_their_new_names_with_a_warning(old, new, value):
    with pytest.warns(FutureWarning, match=re.escape(f"[base] {old} is the old name of {new}; write {new}")):
        config = SweepConfig.from_dict({"base": {old: value}})
    assert config.base == SweepConfig.from_dict({"base": {"fit": _nested(new[4:], value)}}).base
    with pytest.warns(FutureWarning, match=re.escape(f"[sweep] {old} is the old name of {new}")):
        grid = SweepConfig.from_dict({"sweep": {"plot_x": old}, "grid": {old: [value, value + 1]}})
    assert grid.plot_x == new and grid.grid == ((new, (value, value + 1)),)
    with pytest.raises(ConfigError, match=re.escape("'seed' cannot be set in [base]: it is set by")):
        SweepConfig.from_dict({"base": {"seed": 3}})  # refused under its old name, with no advice to rename it


def _nested(dotted: str, value) -> dict:
    head, _, rest = dotted.partition(".")
    return {head: _nested(rest, value) if rest else value}


def test_unknown_scenario_key_lists_the_scenario_fields():
    msg = "unknown key 'scenario.crosswalk_widht' in [grid]; allowed: "
    with pytest.raises(ConfigError, match=re.escape(msg)) as e:
        SweepConfig.from_dict({"grid": {"scenario": {"crosswalk_widht": [3.0]}}})
    assert "scenario.crosswalk_width" in str(e.value) and "scenario.pedestrian.*" in str(e.value)


def test_invalid_combination_fails_at_expansion_naming_the_run():
    config = SweepConfig.from_dict({"grid": {"scenario": {"speed_min": [0.0, 10.0], "speed_max": [5.0, 15.0]}}})
    with pytest.raises(ConfigError, match=re.escape("[grid] run 2 (scenario.speed_min=10, scenario.speed_max=5): ")):
        expand(config)


def test_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError, match=re.escape(f"sweep file not found: {tmp_path / 'no.toml'}")):
        load(tmp_path / "no.toml")
    (tmp_path / "bad.toml").write_text("[grid\ngamma = [1]\n")
    with pytest.raises(ConfigError, match=re.escape(f"{tmp_path / 'bad.toml'} is not valid TOML")):
        load(tmp_path / "bad.toml")


def test_expansion_order_seeds_and_types(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('[sweep]\nmaster_seed = 3\n[base]\nfit.train.epochs = 2\n[grid]\ngamma = [1, 2]\n'
                    '"scenario.crosswalk_width" = [3, 4, 5]\nalpha_sweep = [[0.1, 0.2], [0.3]]\n')
    specs = expand(load(path))
    assert len(specs) == 12 and [s.index for s in specs] == list(range(12))
    assert [(s.params["gamma"], s.params["scenario.crosswalk_width"]) for s in specs[:4]] == [
        (1.0, 3.0), (1.0, 3.0), (1.0, 4.0), (1.0, 4.0)]
    assert specs[1].params["alpha_sweep"] == (0.3,) and specs[1].config.alpha_sweep == (0.3,)
    assert specs[-1].config.gamma == 2.0 and specs[-1].config.scenario.crosswalk_width == 5.0
    assert all(s.config.fit.train.epochs == 2 and not s.config.figures for s in specs)
    spawned = [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(3).spawn(12)]
    assert [s.seed for s in specs] == [s.config.fit.seed for s in specs] == spawned
    assert len({s.name for s in specs}) == 12
    assert specs[0].name.startswith("gamma=1_scenario.crosswalk_width=3_alpha_sweep=0.1+0.2-")
    # the same run has the same name whichever way the file spells it, with figures on or off
    same = SweepConfig.from_dict({"sweep": {"master_seed": 3, "figures": True}, "base": {"fit.train.epochs": 2},
                                  "grid": {"gamma": [1.0, 2.0], "scenario": {"crosswalk_width": [3.0, 4.0, 5.0]},
                                           "alpha_sweep": [[0.1, 0.2], [0.3]]}})
    assert [s.name for s in expand(same)] == [s.name for s in specs]


def test_explicit_seeds_are_shared_by_every_grid_point():
    specs = expand(SweepConfig.from_dict({"sweep": {"seeds": [3, 5]}, "grid": {"gamma": [0.5, 1.0]}}))
    assert [(s.params["gamma"], s.seed) for s in specs] == [(0.5, 3), (0.5, 5), (1.0, 3), (1.0, 5)]
    assert SweepConfig.from_dict({"sweep": {"seeds": [3]}}).plot_x == "seed"


@pytest.mark.parametrize("path", sorted(EXAMPLES.glob("*.toml")), ids=lambda p: p.name)
def test_examples_load(path):
    assert len(expand(load(path))) >= 2


def _without_timings(docs):
    return [{k: v for k, v in doc.items() if k not in ("timings_s", "sha256")} for doc in docs]


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    out = tmp_path_factory.mktemp("serial")
    return run_sweep(SweepConfig.from_dict(TINY), out), out


def test_serial_sweep_writes_runs_tables_and_plot(serial):
    result, out = serial
    assert len(result.runs) == 4 and result.skipped == []
    assert sorted(p.name for p in (out / "runs").iterdir()) == sorted(s.name for s in result.runs)
    for spec, doc in zip(result.runs, result.results):
        assert json.loads((out / "runs" / spec.name / "results.json").read_text()) == doc
        assert doc["config"]["gamma"] == spec.params["gamma"] and doc["seed"] == spec.seed
    rows = (out / "sweep_table.csv").read_text().splitlines()
    assert rows[0].startswith("run,gamma,seed,controller,score,alpha,collisions,collision_%")
    assert len(rows) == 1 + sum(len(doc["controllers"]) for doc in result.results)
    assert (out / "sweep_table.md").read_text().startswith("# Sweep: 4 runs (swept: gamma)")
    assert (out / "sweep_collision.png").stat().st_size > 0


def test_resubmitted_sweep_skips_finished_runs_and_redoes_stale_ones(serial, caplog):
    result, out = serial
    stale = [out / "runs" / result.runs[i].name / "results.json" for i in (1, 2)]
    for path, change in zip(stale, ({"sparc_version": "0.0.0"}, {"sparc_sources": "edited"})):
        write_results(path, {**json.loads(path.read_text()), **change})  # whole files, made by other code
    again = run_sweep(SweepConfig.from_dict(TINY), out)
    assert again.skipped == [s.name for i, s in enumerate(result.runs) if i not in (1, 2)]
    assert "holds another config or SPARC version or sources" in caplog.text
    for path in stale:
        doc = json.loads(path.read_text())
        assert doc["sparc_version"] == __version__ and doc["sparc_sources"] == sources_digest()
    assert _without_timings(again.results) == _without_timings(result.results)


def test_cli(serial, tmp_path, capsys):
    _, out = serial
    (tmp_path / "tiny.toml").write_text(
        "[sweep]\nmaster_seed = 7\nrepeats = 2\n[base]\ntrain_trajectories = 40\nval_trajectories = 10\n"
        "cal_trajectories = 40\ntrain.epochs = 1\nepisodes = 300\nshard_size = 100\nalphas = [0.2]\n"
        "alpha_sweep = [0.2]\n"
        "[grid]\ngamma = [0.5, 2.0]\n")
    from sparc.cli import _handler, _parser, main

    args = _parser().parse_args(["sweep", str(tmp_path / "tiny.toml"), "--out", str(out), "--workers", "1"])
    assert _handler(args) is main_from_args
    with pytest.warns(FutureWarning, match=re.escape("[base] cal_trajectories is the old name of fit.cal_")):
        assert main_from_args(args) == 0
    printed = capsys.readouterr().out
    assert "# Sweep: 4 runs" in printed and "(0 runs ran, 4 were already done)" in printed  # the old keys' runs

    assert main(["sweep", str(tmp_path / "tiny.toml"), "--scheduler", "tcp://127.0.0.1:1", "--workers", "2"]) == 2
    assert capsys.readouterr().err.startswith("sparc: error: --workers applies to local processes or a LocalCluster")


def test_dask_executor_errors(monkeypatch):
    with pytest.raises(ValueError, match=re.escape("unknown cluster 'slurm'; choose 'local'")):
        dask_executor(cluster="slurm")
    with pytest.raises(ValueError, match=re.escape("give a scheduler address or a cluster, not both")):
        dask_executor("tcp://127.0.0.1:8786", "local")
    monkeypatch.setitem(__import__("sys").modules, "distributed", None)
    with pytest.raises(ImportError, match=re.escape("pip install 'sparc[distributed]'")):
        dask_executor(cluster="local")


@pytest.fixture(scope="module")
def dask_cluster():
    pytest.importorskip("distributed")
    # LocalCluster(n_workers=2, threads_per_worker=1, processes=True)
    executor = dask_executor(cluster="local", workers=2)
    yield executor
    executor.shutdown()


def test_dask_sweep_is_identical_to_serial(serial, dask_cluster, tmp_path):
    result, out = serial
    on_dask = run_sweep(SweepConfig.from_dict(TINY), tmp_path, dask_cluster)
    assert _without_timings(on_dask.results) == _without_timings(result.results)
    assert (tmp_path / "sweep_table.csv").read_text() == (out / "sweep_table.csv").read_text()


class _KillBusyWorker(Executor):
    """Passes tasks to a Dask executor; after the last submit, SIGKILLs a worker that is running one."""

    def __init__(self, inner, tasks: int):
        self.inner, self.tasks, self.submitted, self.killed = inner, tasks, 0, None

    def submit(self, fn, /, *args, **kwargs):
        future = self.inner.submit(fn, *args, **kwargs)
        self.submitted += 1
        if self.submitted == self.tasks:
            client = self.inner.client
            pids = client.run(os.getpid)
            deadline = time.monotonic() + 60
            while self.killed is None and time.monotonic() < deadline:
                busy = [w for w, keys in client.processing().items() if keys]
                if busy:  # the scheduler has given it a task: losing the worker loses the task
                    self.killed = pids[busy[0]]
                    os.kill(self.killed, signal.SIGKILL)
                time.sleep(0.05)
            assert self.killed is not None, "no worker started a task within 60 s"
        return future


def test_killed_worker_loses_and_duplicates_nothing(serial, dask_cluster, tmp_path):
    result, _ = serial
    killer = _KillBusyWorker(dask_cluster, tasks=4)
    on_dask = run_sweep(SweepConfig.from_dict(TINY), tmp_path, killer)
    assert killer.killed not in dask_cluster.client.run(os.getpid).values()
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == sorted(s.name for s in result.runs)
    assert _without_timings(on_dask.results) == _without_timings(result.results)
    rows = (tmp_path / "sweep_table.csv").read_text().splitlines()
    assert len(rows) == 1 + sum(len(doc["controllers"]) for doc in result.results)


def test_plot_x_seed_is_the_seeds_axis_not_an_old_name():
    """``plot_x = "seed"`` plots against the sweep's seeds, read as it is (no warning, not fit.seed)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        config = SweepConfig.from_dict({"sweep": {"plot_x": "seed", "seeds": [0, 1]}, "grid": {"fit.horizon": [1, 2]}})
    assert config.plot_x == "seed"
