"""The ``sparc`` command: parses arguments into a config and calls the study that runs it.

Every option is checked (:func:`check_args`) before any work (collection, training, simulation):
bad input prints one line ``sparc: error: ...`` naming the option, what was expected and what was
received, and exits with status 2.
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import sys
from pathlib import Path
from urllib.parse import urlsplit

from sparc.errors import ConfigError

__all__ = ["check_args", "main"]

#: Seconds ``--scheduler``'s address is given to accept a connection.
SCHEDULER_TIMEOUT = 2.0
#: Integer options (by their ``dest``) and their least value; a command without one skips it.
_INTEGERS = {"episodes": 1, "epochs": 1, "train_trajectories": 1, "workers": 1, "threads": 1,
             "closed_loop_trajectories": 1, "open_loop_episodes": 0, "horizon": 1, "reference": 1, "stream": 1,
             "shift": 1, "runs": 1, "seed": 0, "history": 2, "folds": 2}
#: Options that configure the closed-loop calibration, which ``--closed-loop`` turns on.
_CLOSED_LOOP_OPTIONS = ("closed_loop_trajectories", "closed_loop_weighting", "robust")


class _Parser(argparse.ArgumentParser):
    """argparse's parser, whose errors (an unknown option, a value of the wrong type) are one line too."""

    def error(self, message):
        raise _UsageError(f"{message} (`{self.prog} --help` lists the options)")


class _UsageError(ConfigError):
    pass


#: The options several commands take, each declared once: dest -> (flag, argparse keywords).
_SHARED = {
    "episodes": ("--episodes", dict(type=int, help="closed-loop episodes per controller (default: the preset's)")),
    "seed": ("--seed", dict(type=int, default=0, help="the run's one seed; every stage's seed derives from it "
                                                         "(default 0)")),
    "full": ("--full", dict(action="store_true", help="the paper's scale (1e6/1e5 samples, 50 epochs, 1e5 episodes)")),
    "workers": ("--workers", dict(type=int, help="local worker processes for the simulations (default: all CPUs)")),
    "threads": ("--threads", dict(type=int, help="PyTorch threads of the main process, for training "
                                                   "(default: PyTorch's)")),
    "no_figures": ("--no-figures", dict(action="store_true", help="skip the figures")),
    "quiet": ("--quiet", dict(action="store_true", help="no progress bars, log lines or result table")),
}
#: The crosswalk studies' options and the config key (:class:`sparc.studies.paper.PaperStudyConfig`)
#: each sets when given.
_CONFIG_KEYS = {"seed": "fit.seed", "episodes": "episodes", "train_trajectories": "fit.train_trajectories",
                "epochs": "fit.train.epochs", "horizon": "fit.horizon", "open_loop_episodes": "open_loop_episodes"}


def _shared(p: argparse.ArgumentParser, *names: str, out: str | None | bool) -> argparse.ArgumentParser:
    """Add the shared options ``names`` (:data:`_SHARED`) and ``--out`` (default ``out``; None: the
    sweep's; False: none, the command declares its own)."""
    for name in names:
        flag, keywords = _SHARED[name]
        p.add_argument(flag, **keywords)
    if out is False:
        return p
    if out is None:
        p.add_argument("--out", type=Path, help="output directory (default: sweep-results/<sweep file stem>)")
    else:
        p.add_argument("--out", type=Path, default=Path(out), help=f"output directory (default {out})")
    return p


def _crosswalk(p: argparse.ArgumentParser, out: str, *, fit: bool = True) -> argparse.ArgumentParser:
    """The options of the crosswalk studies (``reproduce``, ``evaluate``, ``study pedestrians`` and
    ``vehicle2d``, ``benchmark authors``); ``fit``: also those of the fit (not for ``evaluate``,
    which takes its fit's)."""
    _shared(p, "episodes", *(("seed",) if fit else ()), "full", "workers", "threads", "no_figures", "quiet", out=out)
    if fit:
        p.add_argument("--epochs", type=int, help="training epochs")
        p.add_argument("--train-trajectories", type=int, help="training trajectories (100 samples each)")
    p.add_argument("--closed-loop", action="store_true",
                   help="calibrate the calibrated controllers in closed loop (sparc.closed_loop: rollouts of the "
                        "deployed controller until the radius settles, then certified on fresh ones; the authors' "
                        "benchmark does so by default)")
    p.add_argument("--closed-loop-trajectories", type=int, help="closed loop: rollouts per iteration "
                   "(default: the calibration trajectories)")
    p.add_argument("--closed-loop-weighting", choices=("episode", "length"),
                   help="closed loop, horizon_agent score: one drawn pair per episode, or length-weighted for the "
                        "pooled event")
    p.add_argument("--robust", action="store_true", help="closed loop: deploy the robust radius at every iteration")
    p.add_argument("--open-loop-episodes", type=int,
                   help="episodes on which each calibrated row's open-loop coverage is measured (0: none; "
                        "default 5000)")
    return p


def _parser() -> argparse.ArgumentParser:
    """Every command and its options. Imports no PyTorch: the handlers (``module:function``) are
    imported when a command runs."""
    from sparc.recorded import ETHUCY_SCENES
    from sparc.studies import alarm, real

    parser = _Parser(prog="sparc", description="Prediction-based safe control with conformal regions.")
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command")
    rep = sub.add_parser("reproduce", help="collect, train, calibrate and evaluate the paper's crosswalk study")
    _crosswalk(rep, "sparc-results").set_defaults(handler="sparc.cli:_reproduce")
    ev = sub.add_parser("evaluate", help="evaluate every controller with a saved fit (no training; its seed and "
                                         "sizes are the fit's)")
    _crosswalk(ev, "sparc-results", fit=False).set_defaults(handler="sparc.cli:_reproduce")
    ev.add_argument("--fitted", type=Path, required=True, help="a fit saved by reproduce (OUT/fitted.sparc)")
    studies = sub.add_parser("study", help="studies beyond the paper's Table I").add_subparsers(dest="study",
                                                                                               required=True)
    peds = studies.add_parser("pedestrians", help="the crosswalk with N pedestrians, for each N in --counts")
    _crosswalk(peds, "sparc-pedestrians").set_defaults(handler="sparc.cli:_pedestrians")
    peds.add_argument("--counts", default="1,3,9", help="comma-separated pedestrian counts (default 1,3,9)")
    veh = studies.add_parser("vehicle2d",
                             help="a vehicle that cannot stop instantly: high-order CBF, multi-step regions")
    _crosswalk(veh, "sparc-vehicle2d").set_defaults(handler="sparc.cli:_reproduce", preset="vehicle2d")

    p = studies.add_parser("real", help="forecasting errors and conformal coverage on recorded pedestrians",
                           description="Fit constant velocity, a Kalman filter, the vehicle-free and the coupled "
                                       "predictor on recorded pedestrians; measure errors and split-conformal and "
                                       "adaptive coverage on held-out clips.")
    _shared(p, "seed", "threads", "no_figures", "quiet", out="sparc-real-results")
    p.add_argument("--data", nargs="+", default=[], help="data sets FORMAT:PATH (or PATH with --format)")
    p.add_argument("--format", choices=real.FORMATS, help="format of --data paths given without FORMAT:")
    p.add_argument("--train-data", nargs="+", default=[], help="transfer: train and calibrate on FORMAT:PATH ...")
    p.add_argument("--test-data", nargs="+", default=[], help="transfer: test on FORMAT:PATH ...")
    p.add_argument("--protocols", nargs="+", choices=real.PROTOCOLS, help="default: clips scenario (scene for ethucy)")
    p.add_argument("--predictors", nargs="+", choices=real.PREDICTORS, default=list(real.DEFAULT_PREDICTORS))
    p.add_argument("--dt", type=float, help="time step in s (default: 0.1 citr/dut, 0.4 ethucy)")
    p.add_argument("--horizons", type=float, nargs="+", help="horizons in s (default: one step, 0.4, 1.0, 2.0)")
    p.add_argument("--history", type=int, default=8, help="history length H in steps (default 8)")
    p.add_argument("--alphas", type=float, nargs="+", default=[0.05, 0.10, 0.20], help="miscoverage levels")
    p.add_argument("--folds", type=int, default=5, help="leave-clips-out folds (default 5)")
    p.add_argument("--epochs", type=int, default=60, help="most training epochs (default 60, early stopping)")
    p.add_argument("--scenes", nargs="+", choices=ETHUCY_SCENES, default=list(ETHUCY_SCENES), help="ethucy test scenes")
    p.set_defaults(handler="sparc.studies.real:main_from_args")

    p = studies.add_parser("guarantees", help="every baseline and calibration variant against its guarantee",
                           description="Train SPARC's joint predictor and a decoupled one, calibrate per-episode, "
                                       "per-step, recalibrated and adaptive variants, and measure collision rate, "
                                       "coverage, region size and vehicle progress on the same episodes.")
    _shared(p, "episodes", "seed", "full", "workers", "threads", "no_figures", "quiet", out="sparc-guarantees")
    p.set_defaults(handler="sparc.studies.guarantees:main_from_args")

    p = studies.add_parser("alarm", help="the conformal test martingale's false alarms and detection delay",
                           description="The online alarm measured: false alarms on exchangeable episodes, detection "
                                       "delay under closed-loop shift.")
    _shared(p, "seed", "workers", "quiet", out="sparc-alarm")
    p.add_argument("--fitted", type=Path, required=True,
                   help="a multi-step fit (horizon > 1), e.g. OUT/authors_N/fitted.sparc of `sparc benchmark authors`")
    p.add_argument("--scenario", choices=tuple(alarm.SCENARIOS),
                   help="the shipped scenario to deploy in, at its defaults (default: the one the fit was made for)")
    p.add_argument("--pedestrians", type=int, help="pedestrians of the deployment scenario (default: its own)")
    p.add_argument("--pedestrian-model", choices=("paper", "released"),
                   help="with --scenario authors: its social-force pedestrians (default paper)")
    p.add_argument("--allow-shift", action="store_true",
                   help="deploy a fit made for another scenario (the null pool is still drawn as its data were)")
    p.add_argument("--alpha", type=float, default=0.15, help="alpha of the deployed regions (default 0.15)")
    p.add_argument("--reference", type=int, default=1000, help="reference (calibration) episodes (default 1000)")
    p.add_argument("--stream", type=int, default=1000, help="null stream episodes per run (default 1000)")
    p.add_argument("--shift", type=int, default=2000, help="closed-loop episodes in the shifted pool (default 2000)")
    p.add_argument("--runs", type=int, default=100, help="orderings (default 100)")
    p.add_argument("--delta", type=float, default=0.01, help="false-alarm bound (alarm at 1/delta; default 0.01)")
    p.set_defaults(handler="sparc.studies.alarm:main_from_args")

    bench = sub.add_parser("benchmark", help="published benchmarks").add_subparsers(dest="benchmark", required=True)
    authors = bench.add_parser("authors", help="the SPARC authors' released benchmark (social-force pedestrians)")
    _crosswalk(authors, "sparc-authors").set_defaults(handler="sparc.cli:_authors")
    authors.add_argument("--pedestrians", default="1,3,5,7,9", help="comma-separated counts (default 1,3,5,7,9)")
    authors.add_argument("--horizon", type=int, default=15,
                         help="steps of the multi-step regions of the path filter (default 15)")
    authors.add_argument("--alphas", default="0.15,0.25,0.5", help="comma-separated alphas (default 0.15,0.25,0.5)")
    authors.add_argument("--open-loop-calibration", action="store_true",
                         help="keep the path-filter rows' open-loop calibration (default: closed loop)")
    authors.add_argument("--collection-profile", default="constant", choices=("constant", "stop_and_go"),
                         help="the data collection's reference speed: held (default) or braking, waiting and "
                              "restarting once per episode")
    authors.add_argument("--pedestrian-model", default="paper", choices=("paper", "released"),
                         help="social-force pedestrians of the paper (default) or of the authors' released code")
    authors.add_argument("--controllers", help="comma-separated controller families (default: "
                         "reference,vanilla,cbf:paper,path:horizon_agent,path:none; see sparc.studies.paper."
                         "CONTROLLER_FAMILIES)")

    p = bench.add_parser("sumo", help="SPARC at Eclipse SUMO's unsignalised crossing against the reference and "
                                      "SUMO's own driver (needs the sumo extra)")
    _shared(p, "episodes", "seed", "workers", "threads", "quiet", out="sparc-sumo")
    p.add_argument("--alpha", type=float, default=0.1, help="miscoverage of the per-pedestrian regions (default 0.1)")
    p.set_defaults(handler="sparc.cli:_sumo")

    p = sub.add_parser("fit", help="fit SPARC on recordings: the per-agent predictor, its gates and calibration",
                       description="Train the per-agent forecaster (the coupled model with its vehicle-free "
                                   "fallback, or constant velocity) on recorded clips, stop early and choose the "
                                   "gates on held-out clips, calibrate the per-agent multi-step regions on others, "
                                   "and write one checksummed fit.")
    p.add_argument("--data", nargs="+", required=True, help="recordings FORMAT:PATH (FORMAT: citr, dut, ethucy)")
    p.add_argument("--out", type=Path, required=True, help="the fit to write (FILE.sparc)")
    p.add_argument("--predictor", choices=("coupled", "vehicle_free", "constant_velocity"), default="coupled",
                   help="per-agent forecaster (default coupled; vehicle_free: its fallback alone)")
    p.add_argument("--history", type=int, default=8, help="history length H in steps (default 8)")
    p.add_argument("--horizon-s", type=float, default=2.0, help="look-ahead of the regions in s (default 2.0)")
    p.add_argument("--dt", type=float, help="time step in s (default: 0.1 citr/dut, 0.4 ethucy)")
    p.add_argument("--test-fraction", type=float, default=0.0,
                   help="clips held out for `sparc shadow`, never fitted on (default 0)")
    p.add_argument("--vehicle-clips", action="store_true", help="only clips with a vehicle file")
    p.add_argument("--epochs", type=int, help="most training epochs of the coupled model (early stopping)")
    _shared(p, "seed", "threads", "quiet", out=False)
    p.set_defaults(handler="sparc.cli:_fit_recorded")

    p = sub.add_parser("shadow", help="replay recordings with a fit deployed: regions, coverage, safe speeds",
                       description="Replay recorded clips with SPARC in shadow mode: each recorded vehicle in turn "
                                   "is the ego along its own path (a virtual ego on a line where there is none); "
                                   "write OUT/summary.json and a figure.")
    p.add_argument("--fitted", type=Path, required=True, help="a fit written by `sparc fit` (FILE.sparc)")
    p.add_argument("--data", nargs="+", required=True, help="recordings FORMAT:PATH; clips the fit saw are left out")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--alpha", type=float, default=0.1, help="miscoverage of the deployed regions (default 0.1)")
    p.add_argument("--score", default="agent", help="the fit's calibration to deploy (default agent)")
    p.add_argument("--d-safe", type=float, default=1.0, help="distance kept from every region, m (default 1.0)")
    p.add_argument("--speed", type=float, default=3.0, help="the virtual ego's speed, m/s (default 3.0)")
    p.add_argument("--speed-max", type=float, help="highest speed the filter may answer, m/s (default: 1.5 times "
                                                   "the ego's highest recorded speed)")
    p.add_argument("--line", type=float, nargs=4, metavar=("X0", "Y0", "X1", "Y1"),
                   help="the virtual ego's line, m (default: along x through the pedestrians' centre)")
    p.add_argument("--footprint", type=float, nargs=2, metavar=("HALF_LENGTH", "HALF_WIDTH"),
                   help="the ego's body around its recorded point, m (default: a point)")
    p.add_argument("--vehicle-clips", action="store_true", help="only clips with a vehicle file")
    p.add_argument("--include-seen", action="store_true", help="replay clips the fit was made on too")
    _shared(p, "threads", "quiet", out=False)
    p.set_defaults(handler="sparc.cli:_shadow")

    p = sub.add_parser("sweep", help="run a grid of studies from a TOML sweep file, locally or on Dask")
    p.add_argument("config", type=Path, help="sweep file (TOML; see docs/sweeps.md)")
    _shared(p, "workers", "quiet", out=None)
    where = p.add_mutually_exclusive_group()
    where.add_argument("--scheduler", metavar="ADDRESS", help="run on the Dask scheduler at ADDRESS (tcp://host:8786)")
    where.add_argument("--cluster", choices=["local"], help="run on a new Dask LocalCluster (of --workers processes)")
    p.set_defaults(handler="sparc.studies.sweep:main_from_args")
    return parser


def _handler(args):
    """The function ``args.handler`` names (``module:function``), imported now."""
    import importlib

    module, _, name = args.handler.partition(":")
    return getattr(importlib.import_module(module), name)


def _config(args):
    """The crosswalk study's config of ``args``: the preset (``--full``: at :data:`FULL_SCALE`) with
    each given option at its key (:data:`_CONFIG_KEYS`)."""
    from sparc.studies.paper import FULL_SCALE, PaperStudyConfig

    preset = PaperStudyConfig.vehicle2d if getattr(args, "preset", None) == "vehicle2d" else PaperStudyConfig.default
    changes = {**(FULL_SCALE if args.full else {}), "figures": not args.no_figures, "progress": not args.quiet}
    changes.update({key: getattr(args, dest) for dest, key in _CONFIG_KEYS.items()
                    if getattr(args, dest, None) is not None})
    config = preset(**changes)
    if args.closed_loop or any(_given(args, name) for name in _CLOSED_LOOP_OPTIONS):
        config = config.replace(closed_loop=_closed_loop(args, config))
    return config


def _closed_loop(args, config):
    from sparc.closed_loop import ClosedLoopConfig
    from sparc.studies.paper import authors_closed_loop

    base = authors_closed_loop(config)
    n = config.fit.cal_trajectories if args.closed_loop_trajectories is None else args.closed_loop_trajectories
    weighting = args.closed_loop_weighting or ("length" if getattr(args, "benchmark", None) == "authors" else "episode")
    return ClosedLoopConfig(trajectories=n, certify_trajectories=2 * n, weighting=weighting, robust=args.robust,
                            seed=base.seed)


def _with_executor(args, job):
    from sparc.execution import local_executor, set_threads

    set_threads(args.threads)
    executor = local_executor(args.workers)
    try:
        return job(executor)
    finally:
        if executor is not None:
            executor.shutdown()


def _reproduce(args) -> int:
    from sparc.studies import paper as experiments

    config = _config(args)
    if args.command == "evaluate":
        _with_executor(args, lambda ex: experiments.evaluate(config, args.fitted, out=args.out, executor=ex))
    else:
        _with_executor(args, lambda ex: experiments.run(config, out=args.out, executor=ex))
    if not args.quiet:
        print((args.out / "table.md").read_text())
        print(f"results written to {args.out}/")
    return 0


def _counts(text: str, option: str) -> tuple[int, ...]:
    try:
        counts = tuple(int(c) for c in text.split(","))
    except ValueError:
        raise ConfigError(f"{option} must be comma-separated integers such as 1,3,9; got {text!r}") from None
    if min(counts) < 1:
        raise ConfigError(f"{option} must be comma-separated integers >= 1 such as 1,3,9; got {text!r}")
    return counts


def _alphas(text: str) -> tuple[float, ...]:
    try:
        alphas = tuple(float(a) for a in text.split(","))
    except ValueError:
        raise ConfigError(f"--alphas must be comma-separated numbers such as 0.15,0.5; got {text!r}") from None
    if not all(0.0 < a < 1.0 for a in alphas):
        raise ConfigError(f"--alphas must be comma-separated numbers in the open interval (0, 1) such as 0.15,0.5; "
                          f"got {text!r}")
    return alphas


def _option(dest: str) -> str:
    return "--" + dest.replace("_", "-")


def _given(args, dest: str) -> bool:
    """The option ``dest`` was given (``store_true`` ones: set)."""
    value = getattr(args, dest, None)
    return value is not None and value is not False


def _check_out(path: Path, option: str = "--out") -> None:
    """``path`` is a directory or can be made one: neither it nor a parent is a file, the first
    existing one is writable."""
    for at in (path, *path.parents):
        if not os.path.lexists(at):
            continue
        if at.is_dir():
            if not os.access(at, os.W_OK | os.X_OK):
                raise ConfigError(f"{option} must be a directory this user can write into; got {str(path)!r}"
                                  + ("" if at == path else f", below {str(at)!r}") + ", which is not writable")
            return
        what = "a file" if at.exists() else "a broken symbolic link"
        raise ConfigError(f"{option} must be a directory (existing or to be made); got {str(path)!r}"
                          + (f", which is {what}" if at == path else f", below {str(at)!r}, which is {what}, not a "
                            "directory"))


def _check_file(path: Path, option: str, kind: str, what: str) -> None:
    """``path`` is an existing file (``kind``: ``"fitted"``, ``"sweep"``), or not a directory at least."""
    if path.is_dir():
        raise ConfigError(f"{option} must be {what}; got {str(path)!r}, which is a directory")
    if not path.exists():
        raise FileNotFoundError(f"{option} must be {what}; got {str(path)!r}: {kind} file not found")


def _check_scheduler(address: str) -> None:
    """A TCP connection to a Dask scheduler's ``address`` opens within :data:`SCHEDULER_TIMEOUT` s
    (``tcp://``, ``tls://``, ``ws://``, ``wss://`` or ``host:port``; other protocols are left to Dask)."""
    expected = "the address of a running Dask scheduler such as tcp://host:8786"
    parts = urlsplit(address if "://" in address else f"tcp://{address}")
    if parts.scheme not in ("tcp", "tls", "ws", "wss"):
        return
    try:
        host, port = parts.hostname, parts.port or 8786
    except ValueError:
        raise ConfigError(f"--scheduler must be {expected}; got {address!r}, whose port is not a number") from None
    if not host:
        raise ConfigError(f"--scheduler must be {expected}; got {address!r}, which names no host")
    try:
        socket.create_connection((host, port), timeout=SCHEDULER_TIMEOUT).close()
    except socket.timeout:
        reason = f"no answer within {SCHEDULER_TIMEOUT:g} s"
    except socket.gaierror as exc:
        reason = f"unknown host: {exc.strerror}"
    except OSError as exc:
        reason = (exc.strerror or type(exc).__name__).lower()
    else:
        return
    raise ConfigError(f"--scheduler must be {expected}; got {address!r}, where nothing accepts connections "
                      f"({host}:{port}: {reason})")


def _closed_loop_checks(args) -> None:
    authors = getattr(args, "benchmark", None) == "authors"
    open_loop = authors and args.open_loop_calibration
    if open_loop and args.closed_loop:
        raise ConfigError("--closed-loop and --open-loop-calibration contradict each other; got both")
    on = args.closed_loop or (authors and not open_loop)
    for dest in _CLOSED_LOOP_OPTIONS:
        if _given(args, dest) and not on:
            value = getattr(args, dest)
            given = _option(dest) + ("" if value is True else f" {value}")
            if open_loop:
                raise ConfigError(f"{_option(dest)} configures the closed-loop calibration, which "
                                  f"--open-loop-calibration turns off; got {given} with --open-loop-calibration")
            raise ConfigError(f"{_option(dest)} configures the closed-loop calibration, which --closed-loop turns on; "
                              f"got {given} without --closed-loop")


def check_args(args: argparse.Namespace) -> None:
    """Every check of the parsed ``args`` that needs no work: counts, levels, paths, option
    combinations, the scheduler's reachability. Raises ValueError (FileNotFoundError for a missing
    file) naming the option, what was expected and what was received."""
    from sparc._validation import check_alpha, check_positive, check_positive_int

    for dest, minimum in _INTEGERS.items():
        if getattr(args, dest, None) is not None:
            check_positive_int(getattr(args, dest), _option(dest), minimum=minimum)
    if isinstance(getattr(args, "pedestrians", None), int):  # the alarm's count (the authors' are a list)
        check_positive_int(args.pedestrians, "--pedestrians")
    elif isinstance(getattr(args, "pedestrians", None), str):
        _counts(args.pedestrians, "--pedestrians")
    if isinstance(getattr(args, "counts", None), str):
        _counts(args.counts, "--counts")
    for dest in ("delta", "alpha"):
        if getattr(args, dest, None) is not None:
            check_alpha(getattr(args, dest), _option(dest))
    alphas = getattr(args, "alphas", None)
    if isinstance(alphas, str):
        _alphas(alphas)
    elif alphas is not None:
        for a in alphas:
            check_alpha(a, "each of --alphas")
    if getattr(args, "dt", None) is not None:
        check_positive(args.dt, "--dt")
    for h in getattr(args, "horizons", None) or ():
        check_positive(h, "each of --horizons")
    if hasattr(args, "closed_loop"):
        _closed_loop_checks(args)
    if getattr(args, "fitted", None) is not None:
        _check_file(args.fitted, "--fitted", "fitted", "a saved fit (a file such as OUT/fitted.sparc)")
    if args.command == "sweep":
        _check_file(args.config, "sparc sweep CONFIG", "sweep", "a sweep file (TOML; docs/sweeps.md)")
        if args.scheduler is not None and args.workers is not None:
            raise ConfigError(f"--workers applies to local processes or a LocalCluster (--cluster local); got "
                              f"--workers {args.workers} with --scheduler {args.scheduler}, whose workers are the "
                              "`dask worker` processes started for it")
    if getattr(args, "study", None) == "alarm" and args.pedestrian_model is not None and args.scenario != "authors":
        given = "without --scenario" if args.scenario is None else f"with --scenario {args.scenario}"
        raise ConfigError(f"--pedestrian-model applies to --scenario authors; got --pedestrian-model "
                          f"{args.pedestrian_model} {given}")
    if args.command in ("fit", "shadow"):
        _recording_checks(args)
    if args.command == "sweep":
        from sparc.studies.sweep import out_dir

        _check_out(out_dir(args))
    elif getattr(args, "out", None) is not None and args.command != "fit":  # fit's --out is a file
        _check_out(args.out)
    if args.command == "sweep" and args.scheduler is not None:  # last: the only check that waits
        _check_scheduler(args.scheduler)


def _recording_checks(args) -> None:
    """``sparc fit`` / ``sparc shadow``: every ``--data`` names a known format and an existing
    folder; the fit's file can be written; lengths and speeds are positive."""
    from sparc._validation import check_positive
    from sparc.recorded import parse_source

    for item in args.data:
        fmt, path = parse_source(item)
        if not path.is_dir():
            raise FileNotFoundError(f"--data {item!r}: {fmt} folder not found: {str(path)!r}")
    if args.command == "fit":
        check_positive(args.horizon_s, "--horizon-s")
        if not 0 <= args.test_fraction < 1:
            raise ConfigError(f"--test-fraction must be in [0, 1); got {args.test_fraction:g}")
        if args.out.is_dir():
            raise ConfigError(f"--out must be the fit's file (FILE.sparc); got {str(args.out)!r}, a directory")
        _check_out(args.out.parent, "--out's folder")
    else:
        for dest in ("d_safe", "speed", "speed_max"):
            if getattr(args, dest) is not None:
                check_positive(getattr(args, dest), _option(dest), allow_zero=dest == "d_safe")


def _pedestrians(args) -> int:
    from sparc.studies import paper as experiments

    counts, config = _counts(args.counts, "--counts"), _config(args)
    _with_executor(args, lambda ex: experiments.run_pedestrians(config, counts, out=args.out, executor=ex))
    if not args.quiet:
        print((args.out / "pedestrians_table.md").read_text())
    return 0


def _authors(args) -> int:
    from sparc.models.scenarios import AuthorsScenario
    from sparc.studies import paper as experiments

    counts, alphas = _counts(args.pedestrians, "--pedestrians"), _alphas(args.alphas)
    controllers = experiments.AUTHORS_CONTROLLERS if args.controllers is None else tuple(args.controllers.split(","))
    config = _config(args).replace(alpha_sweep=(), alphas=alphas, controllers=controllers,
                                   scenario=AuthorsScenario(pedestrian_model=args.pedestrian_model))
    if config.closed_loop is not None:  # named options: the path-filter rows, as the default
        config = config.replace(closed_loop_families=("path:horizon_agent", "path:horizon"))
    _with_executor(args, lambda ex: experiments.run_authors(config, counts, out=args.out,
                                                            closed_loop=not args.open_loop_calibration,
                                                            collection_profile=args.collection_profile, executor=ex))
    if not args.quiet:
        print((args.out / f"{experiments.authors_prefix(args.pedestrian_model)}_table.md").read_text())
    return 0


def _sumo(args) -> int:
    from sparc.studies.sumo import SumoBenchmarkConfig, run

    config = SumoBenchmarkConfig(episodes=args.episodes or SumoBenchmarkConfig.episodes, alpha=args.alpha,
                                 seed=args.seed)
    _with_executor(args, lambda ex: run(config, args.out, executor=ex))
    if not args.quiet:
        print((args.out / "table.md").read_text())
        print(f"results written to {args.out}/")
    return 0


def _recordings(args, dt: float | None):
    """The pooled recordings of ``--data`` at ``dt`` (None: the first format's default,
    :data:`sparc.recorded.FORMAT_DEFAULTS`), never interpolated across a gap longer than a step."""
    from sparc.recorded import FORMAT_DEFAULTS, load_recorded, parse_source, pool

    sources = [parse_source(d) for d in args.data]
    dt = dt or FORMAT_DEFAULTS[sources[0][0]]["dt"]
    parts = []
    for fmt, path in sources:
        data = load_recorded(path, fmt, dt=dt, max_gap=dt)
        if args.vehicle_clips and fmt != "ethucy":
            data = data.select([c.name for c in data.clips if c.has_vehicle])
        parts.append(data)
    return pool(parts)


def _fit_recorded(args) -> int:
    from sparc.execution import set_threads
    from sparc.pipeline import FitConfig, fit
    from sparc.recorded import fit_splits

    set_threads(args.threads)
    data = _recordings(args, args.dt)
    horizon = round(args.horizon_s / data.dt)
    if horizon < 1 or abs(horizon * data.dt - args.horizon_s) > 1e-9:
        raise ConfigError(f"--horizon-s must be a whole number (>= 1) of steps of dt={data.dt:g} s; got "
                          f"{args.horizon_s:g}")
    coupled = {} if args.epochs is None else {"max_epochs": args.epochs}
    config = FitConfig(predictor=args.predictor, history=args.history, horizon=horizon, seed=args.seed,
                       coupled=coupled)
    splits = fit_splits(data, test=args.test_fraction, seed=args.seed)
    fitted = fit(None, config, data=splits, progress=not args.quiet)
    fitted.save(args.out)
    if not args.quiet:
        clips = splits["train"].scenario["recording"]["clips"]
        print(f"fit written to {args.out}: {args.predictor}, H = {args.history}, k = {horizon} steps of "
              f"{data.dt:g} s; clips " + ", ".join(f"{k} {len(v)}" for k, v in clips.items()))
    return 0


def _shadow(args) -> int:
    import json

    from sparc.execution import set_threads
    from sparc.pipeline import FittedSPARC
    from sparc.recorded import clip_digest
    from sparc.shadow import ShadowConfig, shadow, write

    set_threads(args.threads)
    fitted = FittedSPARC.load(args.fitted)
    data = _recordings(args, fitted.dt)
    recording = fitted.scenario.get("recording", {})
    seen = {(name, recording["content"][name]) for split, clips in recording.get("clips", {}).items()
            if split != "test" for name in clips}
    if seen and not args.include_seen:  # a clip is the fit's where its name and its files' bytes are
        unseen = [c.name for c in data.clips if (c.name, clip_digest(c)) not in seen]
        if not unseen:
            raise ConfigError(f"every clip of --data was fitted on ({len(data.clips)} clips); give clips the fit did "
                              "not see (`sparc fit --test-fraction`), or pass --include-seen")
        data = data.select(unseen)
    config = ShadowConfig(alpha=args.alpha, score=args.score, d_safe=args.d_safe, speed=args.speed,
                          speed_max=args.speed_max, line=None if args.line is None else tuple(args.line),
                          footprint=None if args.footprint is None else tuple(args.footprint))
    result = shadow(fitted, data, config, progress=not args.quiet)
    write(result, args.out)
    if result.agent_steps["judged"].any():
        from sparc.studies.plotting import plot_shadow_clip

        plot_shadow_clip(result, data, args.out / "shadow.png")
    if not args.quiet:
        summary = result.summary()
        keys = ("clips", "agent_steps", "agents", "max_agents", "coverage", "coverage_ci", "nominal", "aci",
                "region_area_m2", "interventions", "infeasible", "latency_ms")
        print(json.dumps({k: summary[k] for k in keys}, indent=1))
        print(f"results written to {args.out}/")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point. Bad input prints one line ``sparc: error: ...`` and exits with status 2: every
    option is checked (:func:`check_args`) before any work. ``sparc --version`` alone answers
    without building the parser (nothing of the studies imported)."""
    if (sys.argv[1:] if argv is None else list(argv)) == ["--version"]:
        from sparc import __version__

        print(__version__)
        return 0
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except _UsageError as exc:
        print(f"sparc: error: {exc}", file=sys.stderr)
        return 2
    if args.version:
        from sparc import __version__

        print(__version__)
        return 0
    if args.command is None:
        parser.print_help()
        return 2
    logging.basicConfig(level=logging.WARNING if getattr(args, "quiet", False) else logging.INFO, format="%(message)s")
    try:
        check_args(args)
        return _handler(args)(args)
    except (ValueError, TypeError, FileNotFoundError, ImportError) as exc:
        print(f"sparc: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
