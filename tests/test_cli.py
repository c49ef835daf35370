"""The command line refuses bad input before any work: one line ``sparc: error: ...`` naming the
option, what was expected and what was received, and exit status 2 (issue 24, item 9).

Every command's handler is replaced by one that fails the test, so a check made only once the
work has begun (after collection, training or simulation) fails here instead of passing late."""

import socket
import subprocess
import time

import pytest

from sparc import cli

#: Seconds a refusal may take: the checks read no file and run nothing (the scheduler's may wait
#: SCHEDULER_TIMEOUT for an answer).
FAST = cli.SCHEDULER_TIMEOUT + 3.0


@pytest.fixture(scope="module", autouse=True)
def _handlers_imported():
    """The handlers' imports (PyTorch among them) out of the timed calls."""
    from sparc.studies import alarm, guarantees, real, sweep  # noqa: F401


@pytest.fixture
def no_work(monkeypatch):
    """Every command's handler raises: the input must be refused before one runs."""
    from sparc.studies import alarm, guarantees, real, sweep

    def work(args):
        raise AssertionError(f"`sparc {args.command}` started its work on input it should have refused")

    for module, name in ((cli, "_reproduce"), (cli, "_pedestrians"), (cli, "_authors"), (alarm, "main_from_args"),
                         (guarantees, "main_from_args"), (real, "main_from_args"), (sweep, "main_from_args")):
        monkeypatch.setattr(module, name, work)


@pytest.fixture
def files(tmp_path):
    """A regular file, a directory and a sweep file."""
    (tmp_path / "file").write_text("not a directory\n")
    (tmp_path / "dir").mkdir()
    (tmp_path / "sweep.toml").write_text("[grid]\ngamma = [1.0]\n")
    return tmp_path


def _refused(argv, capsys) -> str:
    start = time.perf_counter()
    code = cli.main([str(a) for a in argv])
    elapsed = time.perf_counter() - start
    captured = capsys.readouterr()
    assert code == 2, captured
    assert elapsed < FAST, f"refused after {elapsed:.1f} s: checked after some work"
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    return lines[0]


def _free_port() -> int:
    """A local port nothing listens on (bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


TINY = ["--episodes", "10", "--train-trajectories", "10", "--epochs", "1", "--no-figures", "--quiet", "--workers", "1"]


# ------------------------------------------------------------------------------ the cases of item 9

def test_closed_loop_trajectories_zero_is_refused(files, capsys, no_work):
    for command in (["reproduce", "--closed-loop"], ["benchmark", "authors", "--pedestrians", "1"]):
        line = _refused([*command, *TINY, "--closed-loop-trajectories", "0", "--out", files / "o"], capsys)
        assert line == "sparc: error: --closed-loop-trajectories must be an integer >= 1; got 0"


@pytest.mark.parametrize("option", [["--closed-loop-trajectories", "20"], ["--closed-loop-weighting", "length"],
                                    ["--robust"]], ids=lambda o: o[0])
def test_closed_loop_options_without_the_closed_loop_are_refused(option, files, capsys, no_work):
    given = " ".join(option)
    line = _refused(["reproduce", *TINY, *option, "--out", files / "o"], capsys)
    assert line == (f"sparc: error: {option[0]} configures the closed-loop calibration, which --closed-loop turns "
                    f"on; got {given} without --closed-loop")
    line = _refused(["benchmark", "authors", *TINY, "--open-loop-calibration", *option, "--out", files / "o"], capsys)
    assert line == (f"sparc: error: {option[0]} configures the closed-loop calibration, which --open-loop-calibration "
                    f"turns off; got {given} with --open-loop-calibration")


def test_closed_loop_and_open_loop_calibration_together_are_refused(files, capsys, no_work):
    line = _refused(["benchmark", "authors", *TINY, "--open-loop-calibration", "--closed-loop", "--out", files / "o"],
                    capsys)
    assert line == "sparc: error: --closed-loop and --open-loop-calibration contradict each other; got both"


@pytest.mark.parametrize("command", [["reproduce", *TINY], ["study", "pedestrians", *TINY],
                                     ["study", "vehicle2d", *TINY], ["benchmark", "authors", *TINY],
                                     ["study", "guarantees", "--episodes", "10", "--workers", "1", "--quiet"],
                                     ["study", "alarm", "--fitted", "FILE", "--runs", "1"], ["sweep", "SWEEP"]],
                         ids=lambda c: " ".join(c[:2]))
def test_out_that_is_a_file_or_below_one_is_refused(command, files, capsys, no_work):
    command = [{"FILE": files / "file", "SWEEP": files / "sweep.toml"}.get(a, a) for a in command]
    line = _refused([*command, "--out", files / "file"], capsys)
    assert line == (f"sparc: error: --out must be a directory (existing or to be made); got '{files / 'file'}', "
                    "which is a file")
    line = _refused([*command, "--out", files / "file" / "sub" / "out"], capsys)
    assert line == (f"sparc: error: --out must be a directory (existing or to be made); got "
                    f"'{files / 'file' / 'sub' / 'out'}', below '{files / 'file'}', which is a file, not a directory")


def test_evaluate_with_a_fitted_directory_or_missing_file_is_refused(files, capsys, no_work):
    for command in (["evaluate", *TINY[:2], *TINY[6:], "--out", files / "o"], ["study", "alarm", "--out", files / "o"]):
        line = _refused([*command, "--fitted", files / "dir"], capsys)
        assert line == (f"sparc: error: --fitted must be a saved fit (a file such as OUT/fitted.sparc); got "
                        f"'{files / 'dir'}', which is a directory")
        line = _refused([*command, "--fitted", files / "missing.sparc"], capsys)
        assert line == (f"sparc: error: --fitted must be a saved fit (a file such as OUT/fitted.sparc); got "
                        f"'{files / 'missing.sparc'}': fitted file not found")


def test_sweep_of_a_directory_or_missing_file_is_refused(files, capsys, no_work):
    line = _refused(["sweep", files / "dir", "--out", files / "o"], capsys)
    assert line == (f"sparc: error: sparc sweep CONFIG must be a sweep file (TOML; docs/sweeps.md); got "
                    f"'{files / 'dir'}', which is a directory")
    line = _refused(["sweep", files / "none.toml", "--out", files / "o"], capsys)
    assert line == (f"sparc: error: sparc sweep CONFIG must be a sweep file (TOML; docs/sweeps.md); got "
                    f"'{files / 'none.toml'}': sweep file not found")


def test_sweep_load_refuses_a_directory(files):
    from sparc.errors import FileFormatError
    from sparc.studies.sweep import load

    with pytest.raises(FileFormatError, match=f"{files / 'dir'} is a directory, not a sweep file"):
        load(files / "dir")


def test_unreachable_scheduler_is_refused_at_once(files, capsys, no_work):
    port = _free_port()
    line = _refused(["sweep", files / "sweep.toml", "--out", files / "o", "--scheduler", f"tcp://127.0.0.1:{port}"],
                    capsys)
    assert line == (f"sparc: error: --scheduler must be the address of a running Dask scheduler such as "
                    f"tcp://host:8786; got 'tcp://127.0.0.1:{port}', where nothing accepts connections "
                    f"(127.0.0.1:{port}: connection refused)")
    line = _refused(["sweep", files / "sweep.toml", "--scheduler", "tcp://127.0.0.1:port"], capsys)
    assert line == ("sparc: error: --scheduler must be the address of a running Dask scheduler such as "
                    "tcp://host:8786; got 'tcp://127.0.0.1:port', whose port is not a number")


def test_a_scheduler_that_does_not_answer_is_refused_after_the_timeout(files, capsys, no_work, monkeypatch):
    waited = []

    def silent(address, timeout):
        waited.append(timeout)
        raise socket.timeout("timed out")

    monkeypatch.setattr(socket, "create_connection", silent)
    line = _refused(["sweep", files / "sweep.toml", "--scheduler", "10.1.2.3:8786"], capsys)
    assert line == ("sparc: error: --scheduler must be the address of a running Dask scheduler such as "
                    "tcp://host:8786; got '10.1.2.3:8786', where nothing accepts connections (10.1.2.3:8786: no "
                    f"answer within {cli.SCHEDULER_TIMEOUT:g} s)")
    assert waited == [cli.SCHEDULER_TIMEOUT]


def test_scheduler_with_workers_is_refused_before_connecting(files, capsys, no_work):
    line = _refused(["sweep", files / "sweep.toml", "--scheduler", f"tcp://127.0.0.1:{_free_port()}", "--workers",
                     "2"], capsys)
    assert line.startswith("sparc: error: --workers applies to local processes or a LocalCluster (--cluster local); "
                           "got --workers 2 with --scheduler tcp://127.0.0.1:")


def test_alarm_runs_zero_is_refused_before_the_simulations(files, capsys, no_work):
    line = _refused(["study", "alarm", "--fitted", files / "file", "--runs", "0", "--out", files / "o"], capsys)
    assert line == "sparc: error: --runs must be an integer >= 1; got 0"


# ------------------------------------------------------------------------- every other count and level

@pytest.mark.parametrize("argv, message", [
    (["reproduce", "--episodes", "0"], "--episodes must be an integer >= 1; got 0"),
    (["reproduce", "--epochs", "0"], "--epochs must be an integer >= 1; got 0"),
    (["reproduce", "--train-trajectories", "0"], "--train-trajectories must be an integer >= 1; got 0"),
    (["reproduce", "--workers", "0"], "--workers must be an integer >= 1; got 0"),
    (["reproduce", "--threads", "0"], "--threads must be an integer >= 1; got 0"),
    (["reproduce", "--seed", "-1"], "--seed must be an integer >= 0; got -1"),
    (["reproduce", "--open-loop-episodes", "-1"], "--open-loop-episodes must be an integer >= 0; got -1"),
    (["study", "guarantees", "--episodes", "0"], "--episodes must be an integer >= 1; got 0"),
    (["study", "guarantees", "--threads", "0"], "--threads must be an integer >= 1; got 0"),
    (["study", "pedestrians", "--counts", "0,3"], "--counts must be comma-separated integers >= 1 such as 1,3,9; "
                                                  "got '0,3'"),
    (["study", "pedestrians", "--counts", "1,x"], "--counts must be comma-separated integers such as 1,3,9; "
                                                  "got '1,x'"),
    (["benchmark", "authors", "--pedestrians", "1,0"], "--pedestrians must be comma-separated integers >= 1 such as "
                                                       "1,3,9; got '1,0'"),
    (["benchmark", "authors", "--horizon", "0"], "--horizon must be an integer >= 1; got 0"),
    (["benchmark", "authors", "--alphas", "0.15,x"], "--alphas must be comma-separated numbers such as 0.15,0.5; "
                                                     "got '0.15,x'"),
    (["benchmark", "authors", "--alphas", "0.15,1"], "--alphas must be comma-separated numbers in the open interval "
                                                     "(0, 1) such as 0.15,0.5; got '0.15,1'"),
    (["study", "alarm", "--fitted", "FILE", "--reference", "0"], "--reference must be an integer >= 1; got 0"),
    (["study", "alarm", "--fitted", "FILE", "--stream", "0"], "--stream must be an integer >= 1; got 0"),
    (["study", "alarm", "--fitted", "FILE", "--shift", "0"], "--shift must be an integer >= 1; got 0"),
    (["study", "alarm", "--fitted", "FILE", "--workers", "0"], "--workers must be an integer >= 1; got 0"),
    (["study", "alarm", "--fitted", "FILE", "--pedestrians", "0"], "--pedestrians must be an integer >= 1; got 0"),
    (["study", "alarm", "--fitted", "FILE", "--delta", "1"], "--delta must be a number in the open interval (0, 1); "
                                                             "got 1.0"),
    (["study", "alarm", "--fitted", "FILE", "--delta", "0"], "--delta must be a number in the open interval (0, 1); "
                                                             "got 0.0"),
    (["study", "alarm", "--fitted", "FILE", "--alpha", "1.5"], "--alpha must be a number in the open interval "
                                                               "(0, 1); got 1.5"),
    (["study", "alarm", "--fitted", "FILE", "--pedestrian-model", "released"],
     "--pedestrian-model applies to --scenario authors; got --pedestrian-model released without --scenario"),
    (["study", "alarm", "--fitted", "FILE", "--scenario", "crosswalk", "--pedestrian-model", "released"],
     "--pedestrian-model applies to --scenario authors; got --pedestrian-model released with --scenario crosswalk"),
    (["study", "real", "--data", "citr:nowhere", "--history", "1"], "--history must be an integer >= 2; got 1"),
    (["study", "real", "--data", "citr:nowhere", "--folds", "1"], "--folds must be an integer >= 2; got 1"),
    (["study", "real", "--data", "citr:nowhere", "--alphas", "0.1", "1.0"],
     "each of --alphas must be a number in the open interval (0, 1); got 1.0"),
    (["study", "real", "--data", "citr:nowhere", "--dt", "0"], "--dt must be a finite number > 0; got 0.0"),
    (["study", "real", "--data", "citr:nowhere", "--horizons", "0.4", "-1"],
     "each of --horizons must be a finite number > 0; got -1.0"),
    (["sweep", "SWEEP", "--workers", "0"], "--workers must be an integer >= 1; got 0"),
], ids=lambda v: " ".join(v) if isinstance(v, list) else None)
def test_every_count_and_level_is_checked_by_name(argv, message, files, capsys, no_work):
    argv = [{"FILE": files / "file", "SWEEP": files / "sweep.toml"}.get(a, a) for a in argv]
    assert _refused([*argv, "--out", files / "o"], capsys) == f"sparc: error: {message}"


def test_argparse_errors_are_one_line_too(capsys, no_work):
    assert _refused(["reproduce", "--episodes", "many"], capsys) == (
        "sparc: error: argument --episodes: invalid int value: 'many' (`sparc reproduce --help` lists the options)")
    assert _refused(["study", "alarm"], capsys) == (
        "sparc: error: the following arguments are required: --fitted (`sparc study alarm --help` lists the options)")


def test_good_input_reaches_the_command_and_the_checks_make_nothing(files, monkeypatch):
    """Valid paths pass: a new --out below new directories (not made by the checks), an existing one."""
    reached = []
    monkeypatch.setattr(cli, "_reproduce", lambda args: reached.append(args) or 0)
    for out in (files / "new" / "deeper", files / "dir"):
        argv = ["reproduce", *TINY, "--closed-loop", "--closed-loop-trajectories", "5", "--out", str(out)]
        assert cli.main(argv) == 0
    assert [a.out for a in reached] == [files / "new" / "deeper", files / "dir"] and not (files / "new").exists()
    config = cli._config(reached[0])
    assert config.closed_loop.trajectories == 5 and config.closed_loop.certify_trajectories == 10


# ------------------------------------------------------------------- one parser, nested names, no PyTorch

def _imports_torch(code: str) -> bool:
    """Whether running ``code`` in a fresh interpreter leaves PyTorch in ``sys.modules``."""
    import sys

    probe = f"import sys\n{code}\nprint('torch' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return done.stdout.strip().splitlines()[-1] == "True"


@pytest.mark.parametrize("code", [
    "from sparc import cli\ncli._parser()",
    "from sparc import cli\nassert cli.main(['--version']) == 0",
    "from sparc import cli\ntry:\n    cli.main(['--help'])\nexcept SystemExit as e:\n    assert e.code == 0",
    "from sparc import cli\ntry:\n    cli.main(['study', 'guarantees', '--help'])\nexcept SystemExit as e:\n"
    "    assert e.code == 0",
], ids=["parser", "--version", "--help", "study guarantees --help"])
def test_the_parser_version_and_help_import_no_torch(code):
    assert not _imports_torch(code)
    assert _imports_torch("from sparc.studies import guarantees")  # the probe sees PyTorch where it is


def test_version_alone_builds_no_parser(capsys):
    """``sparc --version`` answers before the parser (and the studies it names) is built."""
    import sys

    probe = ("import sys\nfrom sparc import cli\nassert cli.main(['--version']) == 0\n"
             "print(sorted(m for m in ('sparc.studies', 'scipy', 'numba', 'torch') if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    version, loaded = done.stdout.strip().splitlines()
    from sparc import __version__

    assert version == __version__ and loaded == "[]"


def _subcommands(parser):
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield name, sub
                yield from _subcommands(sub)


def test_shared_options_have_one_declaration():
    """``--seed``, ``--workers``, ``--threads``, ``--full``, ``--episodes``, ``--quiet`` read the same in
    every command that takes them, and every command takes ``--out`` and ``--quiet``."""
    helps, commands = {}, dict(_subcommands(cli._parser()))
    for name, sub in commands.items():
        options = {a.dest: a for a in sub._actions}
        if "handler" not in {k for k, v in sub._defaults.items()}:
            continue  # a group (study, benchmark)
        assert {"out", "quiet"} <= set(options), name
        for dest in cli._SHARED:
            if dest in options:
                helps.setdefault(dest, set()).add(options[dest].help)
    assert {dest: len(h) for dest, h in helps.items()} == {dest: 1 for dest in cli._SHARED}


@pytest.mark.parametrize("argv, key, value", [
    (["--seed", "3"], "fit.seed", 3), (["--epochs", "2"], "fit.train.epochs", 2),
    (["--train-trajectories", "30"], "fit.train_trajectories", 30), (["--episodes", "40"], "episodes", 40),
])
def test_options_set_the_config_at_their_nested_names(argv, key, value):
    args = cli._parser().parse_args(["reproduce", *argv])
    config = cli._config(args)
    node = config
    for part in key.split("."):
        node = getattr(node, part)
    assert node == value and cli._CONFIG_KEYS[argv[0][2:].replace("-", "_")] == key
    full = cli._config(cli._parser().parse_args(["study", "vehicle2d", "--full", *argv]))
    assert full.fit.horizon == 10 and full.fit.cal_trajectories == 1_000
