"""Batched closed-loop Monte Carlo: many episodes at once, never a Python loop over episodes.

Episodes run in seeded shards of ``shard_size``. Shard ``i`` draws its initial states and its
agents' noise from ``SeedSequence(seed).spawn(shards)[i]``, so for a given ``seed`` and
``shard_size`` every controller sees the same episodes and the same noise (common random
numbers) and results do not depend on how shards are scheduled. Only per-episode summaries are
kept, plus full trajectories of the first ``record`` episodes.

Under a ``rows_independent`` controller in a closed world, episodes whose results are final stop
being stepped: the controller skips them at once, and the batch itself shrinks to the episodes
still needed whenever they fall to half of it (the scenario's, system's and agent model's methods
act row by row, as their batched interfaces say). Every number stays bit-identical: the agent
model's draws are still made for the whole shard and the rows still stepped kept (:class:`_Draws`).
"""

from __future__ import annotations

from concurrent.futures import Executor, as_completed
from dataclasses import dataclass, field

import numpy as np

from sparc._validation import check_positive, check_positive_int
from sparc.control import Controller
from sparc.errors import ConfigError, ShapeError
from sparc.metrics import EpisodeSummary, EpisodeTally
from sparc.prediction import joint_state
from sparc.runtime import Runtime
from sparc.scenarios import Scenario

__all__ = ["Trajectories", "SimulationResult", "ShardStore", "simulate", "shard_seeds",
           "DEFAULT_SHARD_SIZE"]

DEFAULT_SHARD_SIZE = 5_000


@dataclass
class Trajectories:
    """Full trajectories of K episodes over T steps.

    ``vehicle_position, vehicle_velocity: (K, T+1, 2)``; ``agent_position: (K, T+1, N, 2)``;
    ``control: (K, T, m)``; ``region_lower, region_upper: (K, T, N, 2)`` (NaN without a region);
    an agent slot empty at a step (agents that come and go) holds NaN there;
    ``length: (K,)`` the steps before the episode finished (later steps are kept but count nothing).
    The velocity at step ``t`` is the one the vehicle had when the agents reacted at ``t``.
    """

    vehicle_position: np.ndarray
    vehicle_velocity: np.ndarray
    agent_position: np.ndarray
    control: np.ndarray
    region_lower: np.ndarray
    region_upper: np.ndarray
    length: np.ndarray

    def __post_init__(self):
        """Every array's shape must agree with the others' (compiled readers index without bounds checks)."""
        if np.ndim(self.control) != 3 or np.ndim(self.agent_position) != 4:
            raise ShapeError(f"trajectories need control (K, T, m) and agent_position (K, T+1, N, 2); got "
                             f"{np.shape(self.control)} and {np.shape(self.agent_position)}")
        (k, t, _), n = np.shape(self.control), np.shape(self.agent_position)[2]
        expected = {"vehicle_position": (k, t + 1, 2), "vehicle_velocity": (k, t + 1, 2),
                    "agent_position": (k, t + 1, n, 2), "region_lower": (k, t, n, 2), "region_upper": (k, t, n, 2),
                    "length": (k,)}
        wrong = {name: np.shape(getattr(self, name)) for name, shape in expected.items()
                 if np.shape(getattr(self, name)) != shape}
        if wrong:
            raise ShapeError(f"trajectories of K = {k} episodes, T = {t} steps and N = {n} agents need "
                             + ", ".join(f"{name} {expected[name]}" for name in wrong) + "; got "
                             + ", ".join(f"{name} {shape}" for name, shape in wrong.items()))

    def valid(self) -> np.ndarray:
        """Steps before each episode finished: ``(K, T)`` bool."""
        return np.arange(self.control.shape[1])[None, :] < self.length[:, None]

    def joint_states(self) -> np.ndarray:
        """``Z`` for every step: ``(K, T+1, 4 + 2N)``."""
        k, t1 = self.vehicle_position.shape[:2]
        z = joint_state(self.vehicle_position.reshape(-1, 2), self.vehicle_velocity.reshape(-1, 2),
                        self.agent_position.reshape(k * t1, -1, 2))
        return z.reshape(k, t1, -1)

    def agent_velocity(self, dt: float) -> np.ndarray:
        """Realised agent velocities ``(Y_{t+1} - Y_t) / dt``: ``(K, T, N, 2)``."""
        return np.diff(self.agent_position, axis=1) / check_positive(dt, "dt")

    def __len__(self) -> int:
        return self.vehicle_position.shape[0]

    def take(self, index) -> "Trajectories":
        """The episodes ``index`` (an index array or slice)."""
        return Trajectories(*(getattr(self, f)[index] for f in self.__dataclass_fields__))

    @staticmethod
    def concatenate(parts: list["Trajectories"]) -> "Trajectories":
        return Trajectories(*(np.concatenate([getattr(p, f) for p in parts])
                              for f in Trajectories.__dataclass_fields__))


@dataclass
class SimulationResult:
    """Closed-loop results of one controller: its description, summaries, recorded episodes and
    the number of agents of its scenario."""

    controller: dict
    episodes: int
    steps: int
    seed: int
    summary: EpisodeSummary
    trajectories: Trajectories | None = None
    seconds: float = field(default=0.0)
    agents: int = 1


def shard_seeds(seed: int, episodes: int, shard_size: int) -> list[tuple[np.random.SeedSequence, int]]:
    """``(seed sequence, size)`` for every shard of ``episodes``."""
    shards = -(-episodes // shard_size)
    seqs = np.random.SeedSequence(seed).spawn(shards)
    return [(s, min(shard_size, episodes - i * shard_size)) for i, s in enumerate(seqs)]


def _run_shard(scenario: Scenario, controller: Controller, seq: np.random.SeedSequence, batch: int,
               record: int, progress=None) -> tuple[EpisodeSummary, Trajectories | None]:
    """One shard: ``batch`` episodes of ``scenario`` under ``controller``, driven by the one
    act/observe loop (:class:`sparc.runtime.Runtime`), counted by :class:`sparc.metrics.EpisodeTally`."""
    init_rng, noise_rng = (np.random.default_rng(s) for s in seq.spawn(2))
    system, agent, dt = scenario.system, scenario.agent, scenario.dt
    x, y, reference = scenario.sample_initial(batch, init_rng)
    agent_state = agent.initial_state(y, init_rng)
    u_prev = scenario.reference_control(0, x, reference)
    runtime = Runtime(system, controller)
    runtime.reset(batch, u_prev=u_prev)
    tally = EpisodeTally(batch, y.shape[1], scenario.stopped_speed)
    present = np.isfinite(y).all(axis=2) if scenario.open_world else None
    rec = _Recorder(record, scenario.steps, y.shape[1], system.input_dim) if record else None
    p, v = system.position(x), system.velocity(x, u_prev)
    first_dead = np.where(scenario.finished(x, y), 0, scenario.steps)  # the first step each episode is not live
    rows, window = None, 1
    compact = controller.rows_independent and present is None
    episodes = np.arange(batch)  # the shard's episodes still stepped, in order
    draws = noise_rng  # the agent model's generator (after a compaction, _Draws over it)
    for t in range(scenario.steps):
        action = runtime.act_batch(x, y, scenario.reference_control(t, x, reference), rows=rows, present=present)
        v_now = system.velocity(x, action.u)
        agent_velocity, agent_state = agent.step(p, v_now if agent.sees_control else v, y, agent_state, draws)
        y_next = y + dt * agent_velocity
        present_next = None
        if present is not None:  # leaving (NaN) and arriving (in slots empty before the step)
            y_next, agent_state = scenario.turnover(t, y, y_next, agent_state, noise_rng)
            present_next = np.isfinite(y_next).all(axis=2)
        runtime.observe_batch(y_next)
        x_next = system.step(x, action.u, dt)
        p_next = system.position(x_next)
        with np.errstate(invalid="ignore"):  # empty slots (NaN) never collide
            collided = scenario.collided(p, p_next, y, y_next)
        tally.step(t, t < first_dead, v_now, collided, y_next, action, rows, present=present,
                   present_next=present_next)
        if rec is not None:
            rec.step(t, p, v, y, action)
        x, y, present = x_next, y_next, present_next
        p, v = p_next, system.velocity(x, action.u)
        first_dead[scenario.finished(x, y) & (first_dead > t + 1)] = t + 1
        if controller.rows_independent:
            if action.horizon_region is not None:
                window = action.horizon_region.centre.shape[2]
            rows = _rows_to_act(t + 1, first_dead, window, record)
            if compact and rows is not None and 2 * len(rows) <= len(episodes):
                try:
                    agent_state = agent.take(agent_state, rows)
                except NotImplementedError:  # its state holds the batch otherwise: step every episode
                    compact = False
                else:
                    x, y, reference, p, v, first_dead = (a[rows] for a in (x, y, reference, p, v, first_dead))
                    runtime.take(rows)
                    tally.take(rows)
                    episodes = episodes[rows]
                    draws = _Draws(noise_rng, batch, episodes)
                    rows = None
        if progress is not None:
            progress.update(batch)
        if np.all(first_dead <= t + 1) and not tally.open_windows():
            # nothing more can count (no live step's k-step window is open): later steps are the final state, held
            break
    if rec is not None:
        rec.hold(t + 1, p, v, y, action.u, tally.live_steps)
    return tally.summary(), None if rec is None else rec.trajectories


class _Draws:
    """The draws of ``rng`` for a shard of ``batch`` episodes of which only ``rows`` are still
    stepped: every draw with a leading batch axis is made for all ``batch`` and the rows kept,
    so each episode sees the noise it would see with every episode stepped."""

    def __init__(self, rng: np.random.Generator, batch: int, rows: np.ndarray):
        self.rng, self.batch, self.rows = rng, batch, rows

    def _full(self, size, *parameters) -> tuple:
        """The shard's shape of a draw of ``size`` (scalar ``parameters`` only)."""
        shape = () if size is None else tuple(np.atleast_1d(size))
        if not shape or shape[0] != len(self.rows) or any(np.ndim(p) for p in parameters):
            raise ShapeError(f"an agent model's draws must have scalar parameters and a size led by the batch axis "
                             f"({len(self.rows)} episodes still stepped); got size {size} and parameters of shapes "
                             f"{[np.shape(p) for p in parameters]} (a model drawing otherwise: make its take raise "
                             "NotImplementedError, and every episode is stepped)")
        return (self.batch,) + shape[1:]

    def standard_normal(self, size=None, dtype=np.float64, out=None):
        if out is None:
            return self.rng.standard_normal(self._full(size), dtype)[self.rows]
        out[...] = self.rng.standard_normal(self._full(out.shape), out.dtype)[self.rows]
        return out

    def normal(self, loc=0.0, scale=1.0, size=None):
        return self.rng.normal(loc, scale, self._full(size, loc, scale))[self.rows]

    def uniform(self, low=0.0, high=1.0, size=None):
        return self.rng.uniform(low, high, self._full(size, low, high))[self.rows]

    def random(self, size=None, dtype=np.float64):
        return self.rng.random(self._full(size), dtype)[self.rows]

    def integers(self, low, high=None, size=None, dtype=np.int64, endpoint=False):
        return self.rng.integers(low, high, self._full(size, low, high), dtype, endpoint)[self.rows]

    def __getattr__(self, name: str):
        raise AttributeError(f"once finished episodes are dropped, an agent model draws through standard_normal, "
                             f"normal, uniform, random and integers; got {name!r} (a model drawing otherwise: make "
                             "its take raise NotImplementedError, and every episode is stepped)")


#: The fewest episodes a controller is given once some are dropped: BLAS gives float32 products of
#: a handful of rows (1, 2, 7 here) that differ in the last bit from those rows in a larger batch,
#: none from 16 rows on (torch 2.13 CPU, this machine; the identity tests check it where they run).
MIN_ROWS = 64


def _rows_to_act(t: int, first_dead: np.ndarray, window: int, record: int) -> np.ndarray | None:
    """The episodes whose control at step ``t`` can still change a result (None: all of them): those
    live, those whose last live step's ``window``-step region still waits for positions that this
    control moves (``t <= first_dead + window - 2``), the ``record`` recorded ones, and as many
    others as make :data:`MIN_ROWS`. The others' results are final; they get the reference control."""
    needed = t < first_dead + window - 1
    needed[:record] = True
    count = int(needed.sum())
    if count < MIN_ROWS:
        needed[np.flatnonzero(~needed)[:MIN_ROWS - count]] = True
    return None if needed.all() else np.flatnonzero(needed)


class _Recorder:
    """Full trajectories of the first ``record`` episodes of a shard (:class:`Trajectories`)."""

    def __init__(self, record: int, steps: int, agents: int, inputs: int):
        self.n = record
        self.trajectories = Trajectories(
            np.empty((record, steps + 1, 2)), np.empty((record, steps + 1, 2)),
            np.empty((record, steps + 1, agents, 2)), np.empty((record, steps, inputs)),
            np.full((record, steps, agents, 2), np.nan), np.full((record, steps, agents, 2), np.nan),
            np.empty(record, np.int64))

    def step(self, t: int, p, v, y, action) -> None:
        rec, n = self.trajectories, self.n
        rec.vehicle_position[:, t], rec.vehicle_velocity[:, t] = p[:n], v[:n]
        rec.agent_position[:, t], rec.control[:, t] = y[:n], action.u[:n]
        if action.region is not None:  # the recorded episodes' bounds only, as BoxRegion.lower and upper
            centre = action.region.centre[:n]
            half = np.broadcast_to(action.region.half_width, action.region.centre.shape)[:n]
            rec.region_lower[:, t], rec.region_upper[:, t] = centre - half, centre + half

    def hold(self, last: int, p, v, y, u, length) -> None:
        """Steps from ``last`` on repeat the final state (the episodes had all finished)."""
        rec, n = self.trajectories, self.n
        rec.vehicle_position[:, last:], rec.vehicle_velocity[:, last:] = p[:n, None], v[:n, None]
        rec.agent_position[:, last:] = y[:n, None]
        rec.control[:, last:] = u[:n, None]
        rec.length[:] = length[:n]


def _shard_task(scenario, controller, seq, size, keep):
    return _run_shard(scenario, controller, seq, size, keep)


SHARD_VERSION = 6  # 5: EpisodeSummary.horizon_pairs; 6: class_pairs, class_covered


class ShardStore:
    """Finished shards of one simulation on disk, so that a killed run continues where it stopped.

    Shard ``i`` lives in ``directory / key / shard-{i:05d}.bin`` (checksummed, written atomically),
    where ``key`` is the digest of everything the shard's result depends on: the shard format
    version, SPARC's version and the digest of its sources (:func:`sparc._io.sources_digest`),
    the scenario's full description (:meth:`Scenario.to_dict`: its fields, its system's and its
    agent model's parameters), the controller (its pickled state, weights included, and its
    class-level parameters: :func:`sparc._io.fingerprint`), the seed, the number of episodes,
    the shard size and the recorded episodes. Change any of them and the store misses. Your own
    code is named, not read: after editing a method's body of your own model, use a fresh
    directory. A corrupt file is recomputed, never trusted.
    """

    def __init__(self, directory, scenario: Scenario, controller: Controller, seed: int, episodes: int,
                 shard_size: int, record: int):
        from pathlib import Path

        from sparc import __version__
        from sparc._io import digest, fingerprint, sources_digest

        key = {"format": SHARD_VERSION, "sparc": __version__, "sources": sources_digest(),
               "scenario": scenario.to_dict(), "controller": fingerprint(controller), "seed": int(seed),
               "episodes": int(episodes), "shard_size": int(shard_size), "record": int(record)}
        self.directory = Path(directory) / digest(key)[:24]

    def _path(self, index: int):
        return self.directory / f"shard-{index:05d}.bin"

    def load(self, index: int):
        """The stored ``(summary, trajectories or None)`` of shard ``index``, or None."""
        import io
        import warnings

        from sparc._io import read_checked
        from sparc.errors import FileFormatError

        path = self._path(index)
        if not path.exists():
            return None
        try:
            with np.load(io.BytesIO(read_checked(path, "shard", SHARD_VERSION)), allow_pickle=False) as npz:
                summary = EpisodeSummary(*(npz[f"s_{f}"] for f in EpisodeSummary.__dataclass_fields__))
                rec = (Trajectories(*(npz[f"t_{f}"] for f in Trajectories.__dataclass_fields__))
                       if "t_length" in npz else None)
        except (FileFormatError, KeyError, ValueError) as exc:
            warnings.warn(f"recomputing shard {index}: {exc}", stacklevel=2)
            return None
        return summary, rec

    def save(self, index: int, part) -> None:
        import io

        from sparc._io import write_checked

        summary, rec = part
        arrays = {f"s_{f}": getattr(summary, f) for f in EpisodeSummary.__dataclass_fields__}
        if rec is not None:
            arrays.update({f"t_{f}": getattr(rec, f) for f in Trajectories.__dataclass_fields__})
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        write_checked(self._path(index), "shard", SHARD_VERSION, buf.getvalue())


def simulate(scenario: Scenario, controller: Controller, *, episodes: int, seed: int = 0,
             shard_size: int = DEFAULT_SHARD_SIZE, record: int = 0, progress: bool = False,
             executor: Executor | None = None, store=None) -> SimulationResult:
    """Run ``episodes`` closed-loop episodes of ``scenario`` under ``controller``.

    Keeps full trajectories of the first ``record`` episodes (``0 <= record <= episodes``).
    Shards run in this process, or on ``executor`` (see :mod:`sparc.execution`); the results
    are the same either way. With ``store`` (a directory), every finished shard is written
    there at once and shards already there are loaded instead of run (:class:`ShardStore`).
    """
    import time

    from tqdm.auto import tqdm

    episodes = check_positive_int(episodes, "episodes")
    check_positive(scenario.dt, f"{type(scenario).__name__}.dt")
    shard_size = check_positive_int(shard_size, "shard_size")
    if scenario.max_batch is not None:  # e.g. the crossings one SUMO instance steps together
        shard_size = min(shard_size, scenario.max_batch)
    record = check_positive_int(record, "record", minimum=0)
    if record > episodes:
        raise ConfigError(f"record must be <= episodes={episodes}; got {record}")
    start = time.perf_counter()
    tasks, left = [], record
    for seq, size in shard_seeds(seed, episodes, shard_size):
        tasks.append((seq, size, min(left, size)))
        left -= tasks[-1][2]
    shards = None if store is None else ShardStore(store, scenario, controller, seed, episodes, shard_size, record)
    parts = [None if shards is None else shards.load(i) for i in range(len(tasks))]
    todo = [i for i, part in enumerate(parts) if part is None]
    with tqdm(total=episodes * scenario.steps, desc=controller.name, unit="step", unit_scale=True,
              disable=not progress, leave=False) as bar:
        bar.update(sum(tasks[i][1] for i in range(len(tasks)) if parts[i] is not None) * scenario.steps)
        if executor is None:
            for i in todo:
                parts[i] = _run_shard(scenario, controller, *tasks[i], bar)
                if shards is not None:
                    shards.save(i, parts[i])
        else:
            futures = {executor.submit(_shard_task, scenario, controller, *tasks[i]): i for i in todo}
            for future in as_completed(futures):
                i = futures[future]
                parts[i] = future.result()
                if shards is not None:
                    shards.save(i, parts[i])
                bar.update(tasks[i][1] * scenario.steps)
    recs = [rec for _, rec in parts if rec is not None]
    return SimulationResult(controller.describe(), episodes, scenario.steps, seed,
                            EpisodeSummary.concatenate([summary for summary, _ in parts]),
                            Trajectories.concatenate(recs) if recs else None,
                            time.perf_counter() - start, scenario.num_agents)
