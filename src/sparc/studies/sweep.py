"""Sweeps: a grid of crosswalk studies from one TOML file, run on local processes or on Dask.

A sweep file has three tables, every key optional::

    [sweep]                       # how the runs are made
    master_seed = 0               # run i gets SeedSequence(master_seed).spawn(n_runs)[i] as its seed
    repeats = 1                   # runs per grid point, each with its own spawned seed
    # seeds = [0, 1, 2]           # instead of master_seed/repeats: every grid point runs with each seed
    preset = "default"            # the base config: PaperStudyConfig.default(), .full() or .vehicle2d()
    figures = false               # each run's figures and GIF
    plot_x = "gamma"              # the key on the x axis of sweep_collision.png (default: the first [grid] key)

    [base]                        # PaperStudyConfig fields fixed for every run
    episodes = 2000
    fit.train.epochs = 5          # nested configs by dotted keys (or a [base.fit.train] table)

    [grid]                        # lists of values; the runs are their Cartesian product
    gamma = [0.5, 1.0, 2.0]
    scenario.crosswalk_width = [3.0, 4.0]
    alpha_sweep = [[0.1, 0.2], [0.3]]   # a list-valued field takes a list of lists

Keys of ``[base]`` and ``[grid]``: every field of :class:`~sparc.studies.paper.PaperStudyConfig`,
of its ``scenario`` (``scenario.pedestrian.*`` for the pedestrian model), of its ``fit``
(:class:`sparc.pipeline.FitConfig`: ``fit.cal_trajectories``, ``fit.horizon``, ...) and of
``fit.train`` (:class:`sparc.mlp.TrainConfig`) that holds a boolean, number, string or list,
except ``fit.seed``, ``figures`` and ``progress``, which the sweep sets. Unknown keys are
rejected, naming the allowed ones. The flat names of earlier releases (``cal_trajectories``,
``train.epochs``, ...: :data:`ALIASES`) are read as their ``fit.`` names, with a warning, for one
release.

Runs: ``n_runs = (product of the grid's list lengths) * (len(seeds) or repeats)``, in the order
of the grid's keys in the file (the last key varying fastest), seeds innermost. With ``seeds``
every grid point sees the same seeds, hence the same episodes where the configs allow (common
random numbers); with ``master_seed`` every run is independent. Either way a run's results depend
only on its config: each run is one task calling :func:`sparc.studies.guarantees.run` with one PyTorch
thread, its shards seeded from its seed, so they are the same however the runs are split and
wherever they run.

Output in ``out_dir``: ``runs/<slug>-<hash>/`` per run (everything ``experiments.run`` writes,
``results.json`` among them; the hash is of the run's config, so the same run has the same
directory in every sweep), ``sweep_table.md`` and ``sweep_table.csv`` (a row per run and
controller) and ``sweep_collision.png``. A run whose ``results.json`` already holds its config,
made by this SPARC version and sources (:func:`sparc._io.sources_digest`), is skipped, so a
re-submitted sweep runs only what is missing.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import itertools
import json
import logging
import re
import sys
import tomllib
import warnings
from concurrent.futures import Executor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sparc import __version__
from sparc._io import atomic_write_text, jsonable, read_results, sources_digest, write_results
from sparc.errors import ConfigError, FileFormatError
from sparc.studies.configs import replace_nested
from sparc.studies.paper import PaperStudyConfig
from sparc.studies.tables import csv_text, markdown, percent

__all__ = ["ALIASES", "SweepConfig", "RunSpec", "SweepResult", "SweepError", "load", "expand", "run_sweep",
           "out_dir", "main_from_args"]

log = logging.getLogger("sparc")

_SWEEP_KEYS = ("master_seed", "repeats", "seeds", "preset", "figures", "plot_x")
_PRESETS = {"default": PaperStudyConfig.default, "full": PaperStudyConfig.full,
            "vehicle2d": PaperStudyConfig.vehicle2d}
#: Fields the sweep sets itself, and where they come from.
_RESERVED = {"fit.seed": "[sweep] master_seed or seeds", "figures": "[sweep] figures",
             "progress": "the sweep (always off)"}
#: The flat keys of the release before ``PaperStudyConfig.fit`` and their names now (and the
#: ``train`` table's: ``train.epochs`` is ``fit.train.epochs``); accepted with a warning until the next release.
ALIASES = {"train_trajectories": "fit.train_trajectories", "val_trajectories": "fit.val_trajectories",
           "cal_trajectories": "fit.cal_trajectories", "history": "fit.history", "horizon": "fit.horizon",
           "train": "fit.train", "seed": "fit.seed"}
_NOT_RESULTS = ("figures", "progress")  # config fields that do not change a run's results


class SweepError(RuntimeError):
    """Some runs of a sweep failed; the others' results are written."""


def _fields(obj, prefix: str = "") -> dict:
    """Dotted name -> current value of every field a sweep may set, nested dataclasses expanded.

    Settable: fields holding what TOML can write (booleans, numbers, strings, lists); not those
    holding objects or None (e.g. ``collection``), nor the ones the sweep sets itself.
    """
    out = {}
    for f in dataclasses.fields(obj):
        name, value = prefix + f.name, getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            out.update(_fields(value, name + "."))
        elif name not in _RESERVED and isinstance(value, (bool, int, float, str, tuple)):
            out[name] = value
    return out


def _allowed(schema: dict, prefix: str) -> str:
    names = {prefix + k[len(prefix):].split(".")[0] + (".*" if "." in k[len(prefix):] else "")
             for k in schema if k.startswith(prefix)}
    return ", ".join(sorted(names))


def _flatten(table: dict, schema: dict, where: str, prefix: str = "") -> dict:
    """``{"train": {"epochs": 2}}`` -> ``{"train.epochs": 2}``, rejecting keys not in ``schema``."""
    out = {}
    for key, value in table.items():
        given = prefix + key
        if ALIASES.get(given) in _RESERVED:  # an old name of a reserved key: refused under the name given
            raise ConfigError(f"{given!r} cannot be set in [{where}]: it is set by {_RESERVED[ALIASES[given]]}")
        name = _current(given, where)
        is_group = any(k.startswith(name + ".") for k in schema)
        if name in _RESERVED:
            raise ConfigError(f"{name!r} cannot be set in [{where}]: it is set by {_RESERVED[name]}")
        if is_group and isinstance(value, dict):
            out.update(_flatten(value, schema, where, name + "."))
        elif is_group:
            raise ConfigError(f"[{where}] {name} must be a table of {name}.* keys; got {value!r}")
        elif name in schema:
            out[name] = value
        else:
            raise ConfigError(f"unknown key {name!r} in [{where}]; allowed: {_allowed(schema, prefix)}")
    return out


def _current(name: str, where: str) -> str:
    """``name``, or the name now of an old key (:data:`ALIASES`), with a warning naming it."""
    head, dot, rest = name.partition(".")
    if head not in ALIASES:
        return name
    new = ALIASES[head] + dot + rest
    warnings.warn(f"[{where}] {name} is the old name of {new}; write {new} (the old name is read until the next "
                  "release)", FutureWarning, stacklevel=2)
    return new


def _coerce(value, default, where: str):
    """The TOML ``value`` as the type of the field's ``default`` (lists become tuples, ints floats)."""
    if isinstance(default, tuple):
        if not isinstance(value, list):
            raise ConfigError(f"{where} must be a list; got {value!r}")
        item = default[0] if default else 0.0
        return tuple(_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value))
    if isinstance(default, bool):
        ok, expected = isinstance(value, bool), "true or false"
    elif isinstance(default, int):
        ok, expected = isinstance(value, int) and not isinstance(value, bool), "an integer"
    elif isinstance(default, float):
        ok, expected = isinstance(value, (int, float)) and not isinstance(value, bool), "a number"
        value = float(value) if ok else value
    else:
        ok, expected = isinstance(value, str), "a string"
    if not ok:
        raise ConfigError(f"{where} must be {expected}; got {value!r}")
    return value


def _check_int(value, where: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ConfigError(f"{where} must be an integer >= {minimum}; got {value!r}")
    return value


@dataclass(frozen=True, kw_only=True)
class SweepConfig:
    """A parsed sweep file; build it with :func:`load` or :meth:`from_dict` (the schema is the module's).

    ``grid``: ``((key, values), ...)`` in file order; ``seeds`` is None when seeds are spawned
    from ``master_seed``.
    """

    base: PaperStudyConfig
    grid: tuple[tuple[str, tuple], ...]
    seeds: tuple[int, ...] | None
    master_seed: int
    repeats: int
    plot_x: str

    @classmethod
    def from_dict(cls, doc: dict) -> "SweepConfig":
        """Validate a sweep document (the TOML file as a dict)."""
        unknown = [k for k in doc if k not in ("sweep", "base", "grid")]
        if unknown:
            raise ConfigError(f"unknown table [{unknown[0]}] in the sweep file; allowed: [sweep], [base], [grid]")
        for table in ("sweep", "base", "grid"):
            if not isinstance(doc.get(table, {}), dict):
                raise ConfigError(f"[{table}] must be a table; got {doc[table]!r}")
        opts = doc.get("sweep", {})
        for key in opts:
            if key not in _SWEEP_KEYS:
                raise ConfigError(f"unknown key {key!r} in [sweep]; allowed: {', '.join(sorted(_SWEEP_KEYS))}")
        preset = opts.get("preset", "default")
        if preset not in _PRESETS:
            raise ConfigError(f"[sweep] preset must be one of {', '.join(map(repr, _PRESETS))}; got {preset!r}")
        figures = opts.get("figures", False)
        if not isinstance(figures, bool):
            raise ConfigError(f"[sweep] figures must be true or false; got {figures!r}")
        seeds = opts.get("seeds")
        if seeds is not None:
            if "master_seed" in opts or "repeats" in opts:
                raise ConfigError("[sweep] seeds replaces master_seed and repeats; give either seeds or those")
            if not isinstance(seeds, list) or not seeds:
                raise ConfigError(f"[sweep] seeds must be a non-empty list of integers >= 0; got {seeds!r}")
            seeds = tuple(_check_int(s, f"[sweep] seeds[{i}]", 0) for i, s in enumerate(seeds))
            if len(set(seeds)) < len(seeds):
                raise ConfigError(f"[sweep] seeds must be distinct; got {list(seeds)}")
        master_seed = _check_int(opts.get("master_seed", 0), "[sweep] master_seed", 0)
        repeats = _check_int(opts.get("repeats", 1), "[sweep] repeats", 1)

        preset_config = _PRESETS[preset](figures=figures, progress=False)
        schema = _fields(preset_config)
        base = {k: _coerce(v, schema[k], f"[base] {k}")
                for k, v in _flatten(doc.get("base", {}), schema, "base").items()}
        try:
            base_config = replace_nested(preset_config, base)
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"[base]: {exc}") from exc
        grid = []
        for key, values in _flatten(doc.get("grid", {}), schema, "grid").items():
            if key in base:
                raise ConfigError(f"{key!r} is in both [base] and [grid]; keep it in one")
            if not isinstance(values, list) or not values:
                raise ConfigError(f"[grid] {key} must be a non-empty list of values; got {values!r}")
            values = tuple(_coerce(v, schema[key], f"[grid] {key}[{i}]") for i, v in enumerate(values))
            for v in values:
                if values.count(v) > 1:
                    raise ConfigError(f"[grid] {key} lists {v!r} more than once")
                try:
                    replace_nested(base_config, {key: v})
                except (ValueError, TypeError) as exc:
                    raise ConfigError(f"[grid] {key} = {v!r}: {exc}") from exc
            grid.append((key, values))
        choices = [k for k, _ in grid] + ["seed"]
        plot_x = opts.get("plot_x", choices[0])
        if plot_x not in choices:  # an old name of a grid key ("seed" is the seeds' axis, not fit.seed)
            plot_x = _current(plot_x, "sweep")
        if plot_x not in choices:
            raise ConfigError(f"[sweep] plot_x must be a [grid] key or 'seed'; choose one of "
                              f"{', '.join(map(repr, choices))}; got {plot_x!r}")
        return cls(base=base_config, grid=tuple(grid), seeds=seeds, master_seed=master_seed, repeats=repeats,
                   plot_x=plot_x)


def load(path) -> SweepConfig:
    """Read and validate a sweep file (TOML)."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            doc = tomllib.load(fh)
    except FileNotFoundError:
        raise FileNotFoundError(f"sweep file not found: {path}") from None
    except IsADirectoryError:
        raise FileFormatError(f"{path} is a directory, not a sweep file (TOML)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path} is not valid TOML: {exc}") from None
    return SweepConfig.from_dict(doc)


def _identity(config: dict) -> dict:
    """A config (as ``PaperStudyConfig.to_dict()`` or read from results.json) without what leaves results unchanged."""
    return {k: v for k, v in jsonable(config).items() if k not in _NOT_RESULTS}


def _text(value) -> str:
    if isinstance(value, tuple):
        return "(" + ", ".join(map(_text, value)) + ")"
    return f"{value:g}" if isinstance(value, float) else str(value)


@dataclass(frozen=True)
class RunSpec:
    """One run: its position in the sweep, its swept values (dotted keys), its seed and full config."""

    index: int
    params: dict
    seed: int
    config: PaperStudyConfig

    @property
    def key(self) -> str:
        """First 12 hex digits of ``sha256`` of the config's canonical JSON (figures and progress left out)."""
        canonical = json.dumps(_identity(self.config.to_dict()), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(canonical.encode("utf-8")).hexdigest()[:12]

    @property
    def name(self) -> str:
        """Directory name ``<swept values>-<key>``, e.g. ``gamma=0.5_alpha_sweep=0.1+0.2-1a2b3c4d5e6f``."""
        slug = "_".join(f"{k}=" + ("+".join(map(_text, v)) if isinstance(v, tuple) else _text(v))
                        for k, v in self.params.items()) or "run"
        slug = re.sub(r"[^A-Za-z0-9._=+-]+", "+", slug).strip("+")[:80]
        return f"{slug}-{self.key}"


def expand(config: SweepConfig) -> list[RunSpec]:
    """Every run of the sweep, in order; seeds from ``config.seeds`` or ``SeedSequence(master_seed).spawn(n_runs)``.

    >>> config = SweepConfig.from_dict({"sweep": {"seeds": [0, 1]}, "grid": {"gamma": [0.5, 2]}})
    >>> [(spec.params["gamma"], spec.seed) for spec in expand(config)]
    [(0.5, 0), (0.5, 1), (2.0, 0), (2.0, 1)]
    """
    keys = [k for k, _ in config.grid]
    points = list(itertools.product(*(values for _, values in config.grid)))
    per_point = len(config.seeds) if config.seeds is not None else config.repeats
    n_runs = len(points) * per_point
    if config.seeds is None:
        spawned = [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(config.master_seed).spawn(n_runs)]
    specs = []
    for p, point in enumerate(points):
        params = dict(zip(keys, point))
        for r in range(per_point):
            index = p * per_point + r
            seed = config.seeds[r] if config.seeds is not None else spawned[index]
            try:
                run_config = replace_nested(config.base, {**params, "fit.seed": seed})
            except (ValueError, TypeError) as exc:
                raise ConfigError(f"[grid] run {index} ({', '.join(f'{k}={_text(v)}' for k, v in params.items())}): "
                                  f"{exc}") from exc
            specs.append(RunSpec(index, params, seed, run_config))
    return specs


def _run_task(config: PaperStudyConfig, run_dir: str) -> dict:
    """One run, in whatever process the executor chose: its results document."""
    import torch

    from sparc.studies.paper import run

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return run(config, out=run_dir).results
    finally:
        torch.set_num_threads(threads)


def _stored(path: Path, spec: RunSpec) -> dict | None:
    """The results already in ``path`` if they belong to ``spec`` (config, SPARC version and
    sources), else None."""
    try:
        doc = read_results(path)
    except FileNotFoundError:
        return None
    except FileFormatError as exc:
        log.warning("%s is unreadable (%s); running %s again", path, exc, spec.name)
        return None
    doc = doc if isinstance(doc, dict) else {}
    stored = doc.get("config") if isinstance(doc.get("config"), dict) else {}
    if (doc.get("sparc_version") == __version__ and doc.get("sparc_sources") == sources_digest()
            and _identity(stored) == _identity(spec.config.to_dict())
            and (stored.get("figures") or not spec.config.figures)):
        return doc
    log.warning("%s holds another config or SPARC version or sources; running %s again", path, spec.name)
    return None


_COLUMNS = ["run", "seed", "controller", "score", "alpha", "collisions", "collision_%", "ci95_low_%", "ci95_high_%",
            "relative_%", "coverage_episode_%", "mean_speed_m_s"]


def _controller_label(name: str, score: str | None, alpha: float | None) -> str:
    if name == "sparc":
        return f"SPARC ({score} score, alpha={alpha:g})"
    return {"reference": "reference only", "vanilla_cbf": "vanilla CBF"}.get(name, name)


@dataclass
class SweepResult:
    """What :func:`run_sweep` produced: the runs and their results documents (in run order)."""

    config: SweepConfig
    runs: list[RunSpec]
    results: list[dict]
    skipped: list[str]
    out: Path

    def columns(self) -> list[str]:
        return _COLUMNS[:1] + [k for k, _ in self.config.grid] + _COLUMNS[1:]

    def rows(self) -> list[dict]:
        """A row per run and controller: the swept values, collision rate with its 95 % interval, coverage."""
        rows = []
        for spec, doc in zip(self.runs, self.results):
            for c in doc["controllers"]:
                rows.append({"run": spec.name, **{k: _text(v) for k, v in spec.params.items()}, "seed": str(spec.seed),
                             "controller": c["name"], "score": c["score"] or "",
                             "alpha": "" if c["alpha"] is None else f"{c['alpha']:g}",
                             "collisions": f"{c['collisions']}/{c['episodes']}",
                             "collision_%": percent(c["collision_rate"]),
                             "ci95_low_%": percent(c["collision_ci95"][0]),
                             "ci95_high_%": percent(c["collision_ci95"][1]),
                             "relative_%": percent(c["relative_collision_rate"]),
                             "coverage_episode_%": percent(c["coverage_episode"]),
                             "mean_speed_m_s": f"{c['mean_speed']:.2f}"})
        return rows

    def to_dict(self) -> dict:
        return {"runs": [{"name": s.name, "params": jsonable(s.params), "seed": s.seed, "results": r}
                         for s, r in zip(self.runs, self.results)], "skipped": list(self.skipped)}

    def to_markdown(self) -> str:
        cols, rows = self.columns(), self.rows()
        swept = ", ".join(k for k, _ in self.config.grid) or "seed only"
        lines = [f"# Sweep: {len(self.runs)} runs (swept: {swept})", "", markdown(rows, cols)]
        lines += ["", "collision: episodes with a vehicle-pedestrian distance below d_safe; ci95: exact "
                  "Clopper-Pearson interval; relative: against the same run's reference-only controller; "
                  "coverage_episode: episodes whose every step's true pedestrian position lay in the region.", ""]
        return "\n".join(lines)

    def to_csv(self) -> str:
        return csv_text(self.rows(), self.columns())

    def plot(self, path, x: str | None = None) -> Path:
        """Collision rate (95 % Clopper-Pearson intervals) against ``x`` (default ``config.plot_x``).

        One colour per controller of Table I (reference, vanilla CBF, SPARC at the run's ``alphas``),
        one line style per combination of the other swept values; repeated runs at one ``x`` are
        drawn as separate points, unconnected.
        """
        from sparc.studies.plotting import pyplot, save_figure

        plt = pyplot()
        x = x or self.config.plot_x
        xs = [spec.seed if x == "seed" else spec.params[x] for spec in self.runs]
        numeric = x != "seed" and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in xs)
        labels = list(dict.fromkeys(_text(v) for v in xs))
        series: dict[tuple, list] = {}
        for spec, doc, xv in zip(self.runs, self.results, xs):
            others = tuple((k, _text(v)) for k, v in spec.params.items() if k != x)
            for c in doc["controllers"]:
                if c["name"] == "sparc" and c["alpha"] not in spec.config.alphas:
                    continue
                lo, hi = c["collision_ci95"]
                pos = float(xv) if numeric else float(labels.index(_text(xv)))
                series.setdefault(((c["name"], c["score"], c["alpha"]), others), []).append(
                    (pos, c["collision_rate"], lo, hi))
        controllers = list(dict.fromkeys(ctl for ctl, _ in series))
        combos = list(dict.fromkeys(others for _, others in series))
        colours = plt.get_cmap("tab10")
        fig, ax = plt.subplots(figsize=(8, 4.5))
        for (ctl, others), points in series.items():
            pos, rate, lo, hi = (np.array(v) for v in zip(*sorted(points)))
            label = _controller_label(*ctl)
            if others:
                label += " (" + ", ".join(f"{k}={v}" for k, v in others) + ")"
            repeated = len(set(pos)) < len(pos)
            ax.errorbar(pos, 100 * rate, yerr=[100 * (rate - lo), 100 * (hi - rate)], capsize=3, marker="o",
                        ls="none" if repeated else ("-", "--", ":", "-.")[combos.index(others) % 4],
                        color=colours(controllers.index(ctl) % 10), label=label)
        if not numeric:
            ax.set_xticks(range(len(labels)), labels)
        ax.set_xlabel(x)
        ax.set_ylabel("collision rate (%)")
        ax.set_title(f"Collision rate against {x} (95 % Clopper-Pearson intervals)")
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        return save_figure(fig, path)

    def write(self, out=None) -> None:
        """Write ``sweep_table.md``, ``sweep_table.csv`` and ``sweep_collision.png`` into ``out`` (or ``self.out``)."""
        out = Path(out) if out is not None else self.out
        atomic_write_text(out / "sweep_table.md", self.to_markdown())
        atomic_write_text(out / "sweep_table.csv", self.to_csv())
        self.plot(out / "sweep_collision.png")


def _outcomes(specs: list[RunSpec], runs_dir: Path, executor: Executor | None):
    """``(spec, results or None, exception or None)`` for every run, as each finishes."""
    if executor is None:
        for spec in specs:
            try:
                yield spec, _run_task(spec.config, str(runs_dir / spec.name)), None
            except Exception as exc:  # one failed run must not lose the others
                yield spec, None, exc
        return
    futures = {executor.submit(_run_task, spec.config, str(runs_dir / spec.name)): spec for spec in specs}
    for future in as_completed(futures):
        exc = future.exception()
        yield futures[future], None if exc else future.result(), exc


def run_sweep(sweep_config: SweepConfig | str | Path, out_dir, executor: Executor | None = None) -> SweepResult:
    """Run every run of ``sweep_config`` (a :class:`SweepConfig` or a sweep file) and write the sweep into ``out_dir``.

    Each run is one task ``experiments.run(config, out=out_dir/runs/<name>)`` on ``executor``
    (None: one after another in this process). On a cluster ``out_dir`` should be on a shared
    filesystem at the same path: the workers write each run's files there; this process also
    writes each run's ``results.json`` as it arrives, so the tables are complete either way.
    Runs already done are skipped. Raises :class:`SweepError` naming the runs that failed, after
    the others have finished and been written.
    """
    config = sweep_config if isinstance(sweep_config, SweepConfig) else load(sweep_config)
    out = Path(out_dir).resolve()
    runs_dir = out / "runs"
    specs = expand(config)
    done = {}
    for spec in specs:
        stored = _stored(runs_dir / spec.name / "results.json", spec)
        if stored is not None:
            done[spec.index] = stored
    skipped = [s.name for s in specs if s.index in done]
    todo = [s for s in specs if s.index not in done]
    log.info("sweep: %d runs, %d already done, %d to run", len(specs), len(skipped), len(todo))
    failed = []
    for spec, results, exc in _outcomes(todo, runs_dir, executor):
        if exc is not None:
            log.error("run %s failed: %s: %s", spec.name, type(exc).__name__, exc)
            failed.append(f"{spec.name}: {type(exc).__name__}: {exc}")
            continue
        write_results(runs_dir / spec.name / "results.json", results)
        done[spec.index] = read_results(runs_dir / spec.name / "results.json")
        log.info("run %s done (%d/%d)", spec.name, len(done), len(specs))
    if failed:
        raise SweepError(f"{len(failed)} of {len(specs)} runs failed; the others are written to {runs_dir}, and "
                         f"running the sweep again retries only the failed ones: " + "; ".join(failed))
    result = SweepResult(config, specs, [done[s.index] for s in specs], skipped, out)
    result.write()
    return result


def _quiet_dask() -> None:
    """Keep Dask's INFO lines (scheduler, nanny, worker start and stop) out of the CLI's log; warnings stay."""
    try:
        import distributed  # noqa: F401  (its import sets its loggers' levels from the Dask config)
    except ImportError:
        return  # dask_executor raises the error that says what to install
    logging.getLogger("distributed").setLevel(logging.WARNING)


def out_dir(args: argparse.Namespace) -> Path:
    """The sweep's output directory: ``--out``, by default ``sweep-results/<sweep file stem>``."""
    return args.out if args.out is not None else Path("sweep-results") / args.config.stem


def main_from_args(args: argparse.Namespace) -> int:
    """Run ``sparc sweep`` (declared in :mod:`sparc.cli`): 0 when every run is done, 1 when some failed, 2 on bad input
    (:func:`sparc.cli.main` checks the options first)."""
    from sparc.execution import dask_executor, local_executor

    out = out_dir(args)
    config = load(args.config)
    if args.scheduler is not None:
        _quiet_dask()
        try:
            executor = dask_executor(args.scheduler, workers=args.workers)
        except (ValueError, TypeError, ImportError):
            raise
        except Exception as exc:  # the address accepts connections but no Dask scheduler answers there
            raise ConfigError(f"--scheduler must be the address of a running Dask scheduler; got {args.scheduler!r}, "
                              f"where connecting failed ({type(exc).__name__}: {str(exc)[:200]})") from None
    elif args.cluster is not None:
        _quiet_dask()
        executor = dask_executor(cluster=args.cluster, workers=args.workers)
    else:
        executor = local_executor(args.workers)
    try:
        result = run_sweep(config, out, executor)
    except SweepError as exc:
        print(f"sparc: error: {exc}", file=sys.stderr)
        return 1
    finally:
        if executor is not None:
            executor.shutdown()
    if not args.quiet:
        print(result.to_markdown())
        ran, done = len(result.runs) - len(result.skipped), len(result.skipped)
        print(f"sweep written to {out}/ ({ran} runs ran, {done} were already done)")
    return 0
