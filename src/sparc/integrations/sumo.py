"""Eclipse SUMO's pedestrians at an unsignalised crossing, as a SPARC :class:`~sparc.scenarios.Scenario`.

The network (:func:`build_network`, ``netconvert``): a straight two-way road ``W -> C -> E`` with
sidewalks, one crossing over the ``C -> E`` arm declared unprioritised (``priority="false"``: the
vehicles have the right of way), walking areas on; ``copies`` parallel copies ``spacing`` m apart
in ``y``, stepped together in one SUMO instance, one episode each. Persons walk with SUMO's own
pedestrian model (``striping``) from the near kerb across to the far one, in both directions
(person flows of Poisson rate ``PersonModel.rate`` per side); each person's type is drawn by
SUMO's random number generator (seeded per batch of episodes) from a ``vTypeDistribution`` of
walking speed factors and junction-model parameters (:class:`PersonModel`): ``jmTimegapMinor``,
the time gap a person accepts before an approaching vehicle with the right of way, and
``jmIgnoreFoeProb`` / ``jmIgnoreFoeSpeed``, the probability with which it ignores vehicles no
faster than that speed (SUMO applies both to persons entering a crossing). So whether a person
steps out depends on where the vehicle is and how fast it comes: the paper's coupling, in a
simulator that knows nothing of SPARC.

The ego vehicle is driven through libsumo: its speed is set every step with every SUMO safety
check off (speed mode 0), so only the controller keeps it safe; SPARC sees it as a
:class:`sparc.routes.RouteVehicle1D` along its lane (state: the x of its centre). The persons
present come and go with SUMO's ids, in slots (:attr:`Scenario.open_world`); more present than
slots, a SUMO error or a vehicle lost is raised naming the batch's SUMO seed, never skipped.

One SUMO instance per process (libsumo); a batch of episodes loads a fresh simulation, so
episodes reset cleanly. Coordinates are each copy's own: ``x`` along the road from ``W``, ``y``
from the road's centre line.
"""

from __future__ import annotations

import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sparc._io import atomic_write_text
from sparc._validation import check_positive, check_positive_int
from sparc.agents import AgentModel
from sparc.errors import ConfigError, SPARCError
from sparc.routes import Route, RouteVehicle1D
from sparc.safety import PathFilter
from sparc.scenarios import InitialState, Scenario

__all__ = ["SumoError", "CrossingNetwork", "PersonModel", "SumoPedestrians", "SumoScenario", "build_network",
           "sumo_driver"]


class SumoError(SPARCError, RuntimeError):
    """SUMO failed or an episode cannot continue; the message names the batch's SUMO seed."""


@dataclass(frozen=True, kw_only=True)
class CrossingNetwork:
    """The road: ``length`` m (``W`` to ``E``), the crossing's node ``C`` at ``crossing_x`` m, one lane
    of ``lane_width`` m each way at ``speed`` m/s, sidewalks of ``sidewalk_width`` m, the crossing
    ``crossing_width`` m wide; copies ``spacing`` m apart."""

    length: float = 200.0
    crossing_x: float = 60.0
    lane_width: float = 3.2
    sidewalk_width: float = 2.0
    crossing_width: float = 4.0
    speed: float = 13.9
    spacing: float = 40.0

    def __post_init__(self):
        for name in ("length", "crossing_x", "lane_width", "sidewalk_width", "crossing_width", "speed", "spacing"):
            check_positive(getattr(self, name), f"CrossingNetwork.{name}")
        if not 10 < self.crossing_x < self.length - 10:
            raise ConfigError(f"CrossingNetwork.crossing_x must lie more than 10 m inside the road [0, {self.length}]; "
                              f"got {self.crossing_x}")
        if self.spacing < 2 * (self.lane_width + self.sidewalk_width) + 10:
            raise ConfigError(f"CrossingNetwork.spacing must keep copies apart (>= 2 (lane + sidewalk) + 10 m = "
                              f"{2 * (self.lane_width + self.sidewalk_width) + 10:g}); got {self.spacing}")

    @property
    def lane_y(self) -> float:
        """The ego lane's centre (eastbound, right-hand traffic), m."""
        return -0.5 * self.lane_width


@dataclass(frozen=True, kw_only=True)
class PersonModel:
    """Persons of SUMO's pedestrian model, drawn per person by SUMO from ``types`` vTypes.

    ``rate``: persons per second arriving at each kerb (Poisson). Type ``i`` of ``types`` takes
    the ``i``-th of evenly spaced values in each range: ``speed_factor`` (times SUMO's 1.39 m/s;
    default 0.75-1.25), ``timegap`` (``jmTimegapMinor``, s: the gap accepted before a vehicle
    with priority; default 0-2 s), ``ignore_prob`` (``jmIgnoreFoeProb``; default 0-0.3), with
    ``ignore_speed`` (``jmIgnoreFoeSpeed``, m/s: only vehicles this slow or slower are ignored;
    default 13.9, any vehicle on the road). ``width``: the person's disc diameter, m (SUMO's
    default 0.48), which the collision test uses.
    """

    rate: float = 0.15
    types: int = 5
    speed_factor: tuple[float, float] = (0.75, 1.25)
    timegap: tuple[float, float] = (0.0, 2.0)
    ignore_prob: tuple[float, float] = (0.0, 0.3)
    ignore_speed: float = 13.9
    width: float = 0.48

    def __post_init__(self):
        check_positive(self.rate, "PersonModel.rate")
        check_positive_int(self.types, "PersonModel.types")
        check_positive(self.width, "PersonModel.width")
        check_positive(self.ignore_speed, "PersonModel.ignore_speed", allow_zero=True)
        for name, (lo, hi) in (("speed_factor", self.speed_factor), ("timegap", self.timegap),
                               ("ignore_prob", self.ignore_prob)):
            if not 0 <= lo <= hi:
                raise ConfigError(f"PersonModel.{name} must be a range 0 <= lo <= hi; got {(lo, hi)}")
        if self.ignore_prob[1] > 1 or self.speed_factor[0] <= 0:
            raise ConfigError(f"PersonModel.ignore_prob must lie in [0, 1] and speed_factor above 0; got "
                              f"{self.ignore_prob} and {self.speed_factor}")

    def values(self, name: str) -> np.ndarray:
        lo, hi = getattr(self, name)
        return np.linspace(lo, hi, self.types)


# ------------------------------------------------------------------------------------------ network

def _network_files(network: CrossingNetwork, copies: int) -> dict[str, str]:
    nodes, edges, crossings = [], [], []
    for i in range(copies):
        y = i * network.spacing
        for name, x in (("W", 0.0), ("C", network.crossing_x), ("E", network.length)):
            nodes.append(f'  <node id="{name}{i}" x="{x}" y="{y}" type="priority"/>')
        for a, b in (("W", "C"), ("C", "W"), ("C", "E"), ("E", "C")):
            edges.append(f'  <edge id="{a}{b}{i}" from="{a}{i}" to="{b}{i}" numLanes="1" speed="{network.speed}" '
                         f'width="{network.lane_width}" sidewalkWidth="{network.sidewalk_width}"/>')
        crossings.append(f'  <crossing node="C{i}" edges="CE{i} EC{i}" priority="false" '
                         f'width="{network.crossing_width}"/>')
    return {"nod": "<nodes>\n" + "\n".join(nodes) + "\n</nodes>\n",
            "edg": "<edges>\n" + "\n".join(edges) + "\n</edges>\n",
            "con": "<connections>\n" + "\n".join(crossings) + "\n</connections>\n"}


_NETWORKS: dict = {}


def build_network(network: CrossingNetwork, copies: int) -> Path:
    """``netconvert`` the ``copies`` crossings into a ``.net.xml`` (cached per process for equal
    arguments); a failure raises :class:`SumoError` with netconvert's message."""
    copies = check_positive_int(copies, "copies")
    key = (network, copies)
    if key in _NETWORKS and _NETWORKS[key].exists():
        return _NETWORKS[key]
    import sumo

    folder = Path(tempfile.mkdtemp(prefix="sparc-sumo-"))
    for ext, text in _network_files(network, copies).items():
        atomic_write_text(folder / f"net.{ext}.xml", text)
    out = folder / "net.net.xml"
    command = [str(Path(sumo.SUMO_HOME) / "bin" / "netconvert"), "--node-files", str(folder / "net.nod.xml"),
               "--edge-files", str(folder / "net.edg.xml"), "--connection-files", str(folder / "net.con.xml"),
               "--walkingareas", "--no-turnarounds", "--no-warnings", "-o", str(out)]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0 or not out.exists():
        raise SumoError(f"netconvert failed ({done.returncode}): {done.stderr.strip()[-500:]}")
    _NETWORKS[key] = out
    return out


def _routes(scenario: "SumoScenario", reference: np.ndarray, start: np.ndarray) -> str:
    """The route file: person types and flows of every copy, and each copy's ego (departing at the
    end of the warm-up at its start and reference speed)."""
    p, net = scenario.persons, scenario.network
    types = []
    for i, (f, g, q) in enumerate(zip(p.values("speed_factor"), p.values("timegap"), p.values("ignore_prob"))):
        types.append(f'    <vType id="ped{i}" vClass="pedestrian" width="{p.width}" speedFactor="{f:.4f}" '
                     f'speedDev="0" jmTimegapMinor="{g:.4f}" jmIgnoreFoeProb="{q:.4f}" '
                     f'jmIgnoreFoeSpeed="{p.ignore_speed}" probability="1"/>')
    lines = ['<routes>', '  <vType id="ego" vClass="passenger" length="%g" width="%g" speedDev="0"/>'
             % (scenario.ego_length, scenario.ego_width), '  <vTypeDistribution id="peds">', *types,
             '  </vTypeDistribution>']
    end = scenario.warmup + scenario.steps * scenario.dt + 5.0
    arm = net.length - net.crossing_x
    for i in range(len(reference)):  # sorted by departure: the flows begin at 0, the egos after the warm-up
        lines.append(f'  <personFlow id="s{i}" type="peds" begin="0" end="{end:.1f}" period="exp({p.rate})" '
                     f'departPos="3"><walk from="CE{i}" to="EC{i}" arrivalPos="{arm - 3:.2f}"/></personFlow>')
        lines.append(f'  <personFlow id="n{i}" type="peds" begin="0" end="{end:.1f}" period="exp({p.rate})" '
                     f'departPos="{arm - 3:.2f}"><walk from="EC{i}" to="CE{i}" arrivalPos="3"/></personFlow>')
    for i in range(len(reference)):
        front, speed = float(start[i] + 0.5 * scenario.ego_length), float(reference[i])  # exact, as repr
        lines.append(f'  <vehicle id="ego{i}" type="ego" depart="{scenario.warmup:.2f}" departLane="1" '
                     f'departPos="{front!r}" departSpeed="{speed!r}"><route edges="WC{i} CE{i}"/></vehicle>')
    return "\n".join(lines + ["</routes>\n"])


# ---------------------------------------------------------------------------------------- the world

class _World:
    """One loaded SUMO simulation of ``batch`` copies: persons in slots, the egos' ids."""

    def __init__(self, scenario: "SumoScenario", batch: int, seed: int, reference: np.ndarray, start: np.ndarray):
        import libsumo

        self.sumo, self.scenario, self.batch, self.seed = libsumo, scenario, batch, seed
        net = build_network(scenario.network, batch)
        folder = net.parent
        routes = folder / f"routes-{seed}.rou.xml"
        atomic_write_text(routes, _routes(scenario, reference, start))
        options = ["-n", str(net), "-r", str(routes), "--step-length", f"{scenario.dt}", "--seed", str(seed),
                   "--no-step-log", "--no-warnings", "--collision.action", "none", "--collision.check-junctions",
                   "--pedestrian.model", "striping", "--begin", "0"]
        try:
            if libsumo.simulation.isLoaded():
                libsumo.load(options)
            else:
                libsumo.start(["sumo", *options])
        except Exception as exc:  # libsumo raises its own TraCIException or FatalTraCIError
            raise SumoError(f"SUMO failed to load the batch of {batch} crossings seeded {seed}: {exc}") from None
        routes.unlink()
        self.slot_of: list[dict[str, int]] = [{} for _ in range(batch)]
        self.offset = np.arange(batch) * scenario.network.spacing
        self.collisions = np.zeros(batch, bool)  # SUMO's own reports, per episode
        self.egos_left = np.zeros(batch, bool)
        while libsumo.simulation.getTime() < scenario.warmup + 0.5 * scenario.dt:  # the egos depart at its end
            self._step()
        present = set(libsumo.vehicle.getIDList())
        missing = [i for i in range(batch) if f"ego{i}" not in present]
        if missing:
            raise SumoError(f"SUMO did not insert the egos of crossings {missing[:5]} (batch seeded {seed})")
        for i in range(batch):
            libsumo.vehicle.setSpeedMode(f"ego{i}", 0)
        front = np.array([libsumo.vehicle.getPosition(f"ego{i}")[0] for i in range(batch)])
        if np.abs(front - (start + 0.5 * scenario.ego_length)).max() > 1e-6:
            raise SumoError(f"SUMO moved the egos in their departure step (batch seeded {seed}): fronts "
                            f"{front[:3]} against {start[:3] + 0.5 * scenario.ego_length}")

    def _step(self) -> None:
        try:
            self.sumo.simulationStep()
        except Exception as exc:
            raise SumoError(f"SUMO failed at t = {self.sumo.simulation.getTime():.1f} s (batch seeded "
                            f"{self.seed}): {exc}") from None
        for c in self.sumo.simulation.getCollisions():
            for name in (c.collider, c.victim):
                if name.startswith("ego"):
                    self.collisions[int(name[3:])] = True
        for name in self.sumo.simulation.getArrivedIDList():
            if name.startswith("ego"):
                self.egos_left[int(name[3:])] = True

    def positions(self) -> np.ndarray:
        """Every person present in its slot, ``(batch, slots, 2)`` in its copy's frame (NaN: empty);
        a new person takes the lowest slot empty at the last step."""
        slots = self.scenario.slots
        y = np.full((self.batch, slots, 2), np.nan)
        seen: list[dict[str, int]] = [{} for _ in range(self.batch)]
        person = self.sumo.person
        fresh = []
        for name in person.getIDList():
            i = int(name[1:name.index(".")])
            x, yy = person.getPosition(name)
            if name in self.slot_of[i]:
                seen[i][name] = self.slot_of[i][name]
                y[i, seen[i][name]] = (x, yy - self.offset[i])
            else:
                fresh.append((i, name, x, yy - self.offset[i]))
        for i, name, x, yy in fresh:
            busy = set(self.slot_of[i].values()) | set(seen[i].values())
            free = [s for s in range(slots) if s not in busy]
            if not free:
                raise SumoError(f"crossing {i} has more than slots = {slots} persons present at t = "
                                f"{self.sumo.simulation.getTime():.1f} s (batch seeded {self.seed}); raise "
                                "SumoScenario.slots")
            seen[i][name] = free[0]
            y[i, free[0]] = (x, yy)
        self.slot_of = seen
        return y

    def ego_front(self) -> np.ndarray:
        """Every ego's front bumper x, m (NaN once it left the road)."""
        vehicle = self.sumo.vehicle
        return np.array([np.nan if gone else vehicle.getPosition(f"ego{i}")[0]
                         for i, gone in enumerate(self.egos_left)])

    def yield_by_sumo(self, reference: np.ndarray) -> None:
        """Hand every ego to SUMO's own driver: all its checks on (speed mode 31, right of way
        included), wishing to drive at ``reference`` m/s."""
        for i in range(self.batch):
            self.sumo.vehicle.setSpeedMode(f"ego{i}", 31)
            self.sumo.vehicle.setMaxSpeed(f"ego{i}", float(reference[i]))
            self.sumo.vehicle.setSpeed(f"ego{i}", -1)  # back to SUMO's own speed

    def drive(self, speed: np.ndarray) -> None:
        """Set every ego still on the road to ``speed: (batch,)`` m/s and step SUMO once."""
        vehicle = self.sumo.vehicle
        for i in np.flatnonzero(~self.egos_left):
            vehicle.setSpeed(f"ego{i}", float(speed[i]))
        self._step()


@dataclass(frozen=True, kw_only=True)
class SumoPedestrians(AgentModel):
    """SUMO's persons as an agent model: each step sets the egos' speeds in SUMO and steps it; the
    state is the loaded world (:class:`SumoScenario` makes it). Velocities are the persons'
    displacement over the step; who left and arrived is the scenario's ``turnover``."""

    sees_control = True  # the ego's speed of this very step is set before SUMO steps

    def initial_state(self, y0, rng):
        return _CURRENT["world"]

    def step(self, vehicle_position, vehicle_velocity, y, state, rng):
        state.drive(np.linalg.norm(vehicle_velocity, axis=1))
        state.next_y = state.positions()
        with np.errstate(invalid="ignore"):
            return (state.next_y - y) / state.scenario.dt, state

    def take(self, state, rows):
        """Never: the world steps every crossing it holds (the simulator keeps them all)."""
        raise NotImplementedError("SUMO's world steps every crossing of its batch")


_CURRENT: dict = {}


@dataclass(frozen=True, kw_only=True)
class SumoScenario(Scenario):
    """The crossing in SUMO (module docstring), ``steps`` of ``dt`` s after a ``warmup`` (s) in which
    persons arrive and queue. The ego's centre starts at ``x`` uniform in ``start`` (m) at a
    reference speed uniform in ``speed`` (m/s: the paper's constant-speed collection), ``ego_length``
    by ``ego_width`` m. An episode is over once the ego's rear is ``clear`` m past the crossing. A
    collision is the ego's footprint overlapping a person's disc (``PersonModel.width``) at a
    step's start, middle or end; ``d_safe`` is the filter's margin from the ego's body
    (:attr:`footprint`, for :class:`sparc.safety.PathFilter`): the person's radius and 0.26 m.
    ``max_batch`` crossings run in one SUMO instance at once.
    """

    dt: float = 0.1
    steps: int = 120
    warmup: float = 20.0
    start: tuple[float, float] = (10.0, 25.0)
    speed: tuple[float, float] = (3.0, 12.0)
    ego_length: float = 4.5
    ego_width: float = 1.8
    clear: float = 5.0
    slots: int = 20
    d_safe: float = 0.5
    max_batch: int = 50
    network: CrossingNetwork = field(default_factory=CrossingNetwork)
    persons: PersonModel = field(default_factory=PersonModel)
    open_world = True

    def __post_init__(self):
        check_positive(self.dt, "SumoScenario.dt")
        check_positive_int(self.steps, "SumoScenario.steps")
        check_positive(self.warmup, "SumoScenario.warmup")
        check_positive_int(self.slots, "SumoScenario.slots")
        check_positive_int(self.max_batch, "SumoScenario.max_batch")
        if not 0 <= self.start[0] <= self.start[1] < self.network.crossing_x - self.ego_length:
            raise ConfigError(f"SumoScenario.start must lie before the crossing at {self.network.crossing_x} m; got "
                              f"{self.start}")
        if not 0 < self.speed[0] <= self.speed[1] <= self.network.speed:
            raise ConfigError(f"SumoScenario.speed must be a range in (0, road speed {self.network.speed}]; got "
                              f"{self.speed}")

    @property
    def footprint(self) -> tuple[float, float]:
        """The ego's half length and half width around its centre, m."""
        return 0.5 * self.ego_length, 0.5 * self.ego_width

    def path_filter(self, **options) -> PathFilter:
        """The path filter of this ego: its body (:attr:`footprint`) kept ``d_safe`` from every box."""
        return PathFilter(system=self.system, d_safe=self.d_safe, footprint=self.footprint, **options)

    @property
    def system(self) -> RouteVehicle1D:
        lane = self.network.lane_y
        return RouteVehicle1D(route=Route([[0.0, lane], [self.network.length, lane]]), speed_min=0.0,
                              speed_max=self.network.speed)

    @property
    def agent(self) -> SumoPedestrians:
        return SumoPedestrians()

    @property
    def num_agents(self) -> int:
        return self.slots

    def sample_initial(self, batch, rng):
        if batch > self.max_batch:
            raise ConfigError(f"SumoScenario runs at most max_batch = {self.max_batch} crossings at once; got a batch "
                              f"of {batch} (sparc.simulation.simulate shards no larger)")
        start = rng.uniform(*self.start, batch)
        reference = rng.uniform(*self.speed, batch)
        seed = int(rng.integers(0, 2 ** 31 - 1))
        world = _World(self, batch, seed, reference, start)
        _CURRENT["world"] = world
        return InitialState(start[:, None], world.positions(), reference[:, None])

    def turnover(self, t, y_prev, y, state, rng):
        return state.next_y, state

    def finished(self, x, y):
        return x[:, 0] - 0.5 * self.ego_length > self.network.crossing_x + 0.5 * self.network.crossing_width \
            + self.clear

    def collided(self, p0, p1, y0, y1):
        """The footprint (centre ``p``, ``ego_length`` x ``ego_width``, along x) within a person's
        radius of its centre at the step's start, middle or end: ``(batch, N)``."""
        radius = 0.5 * self.persons.width
        half = np.array([0.5 * self.ego_length, 0.5 * self.ego_width])
        hit = np.zeros(y0.shape[:2], bool)
        for s in (0.0, 0.5, 1.0):
            p, y = p0 + s * (p1 - p0), y0 + s * (y1 - y0)
            gap = np.maximum(np.abs(y - p[:, None, :]) - half, 0.0)
            with np.errstate(invalid="ignore"):
                hit |= np.hypot(gap[..., 0], gap[..., 1]) < radius
        return hit


def sumo_driver(scenario: SumoScenario, episodes: int, *, seed: int = 0, shard_size: int | None = None) -> dict:
    """SUMO's own driver on the episodes ``simulate(scenario, ..., seed=seed)`` runs (the same
    shards, starts, reference speeds and SUMO seeds): the ego in SUMO's default speed mode,
    yielding by SUMO's right-of-way model (which knows where each person is going: a privileged
    baseline). Per episode: ``collided`` (footprint test, :meth:`SumoScenario.collided`),
    ``stopped_collision`` (its first collision with the ego stopped), ``sumo_collision`` (SUMO's
    own report), ``mean_speed`` (m/s over its live steps), ``pass_time`` (s until it is past the
    crossing, NaN if it never was), ``steps``."""
    from sparc.simulation import shard_seeds

    size = min(shard_size or scenario.max_batch, scenario.max_batch)
    names = ("collided", "stopped_collision", "sumo_collision", "mean_speed", "pass_time", "steps")
    out = {k: [] for k in names}
    half = 0.5 * scenario.ego_length
    for seq, batch in shard_seeds(seed, check_positive_int(episodes, "episodes"), size):
        init_rng, _ = (np.random.default_rng(s) for s in seq.spawn(2))
        x, y, reference = scenario.sample_initial(batch, init_rng)
        world = _CURRENT["world"]
        world.yield_by_sumo(reference[:, 0])
        centre = x[:, 0].copy()
        live = ~scenario.finished(x, y)
        collided, stopped = np.zeros(batch, bool), np.zeros(batch, bool)
        speed_sum, steps = np.zeros(batch), np.zeros(batch, np.int64)
        passed = np.full(batch, np.nan)
        lane = scenario.network.lane_y
        for t in range(scenario.steps):
            world._step()
            y_next = world.positions()
            front = world.ego_front()
            nxt = np.where(np.isnan(front), centre + scenario.dt * reference[:, 0], front - half)
            p0, p1 = np.stack([centre, np.full(batch, lane)], 1), np.stack([nxt, np.full(batch, lane)], 1)
            with np.errstate(invalid="ignore"):
                hit = scenario.collided(p0, p1, y, y_next).any(axis=1)
            speed = (nxt - centre) / scenario.dt
            stopped |= hit & live & ~collided & (speed < scenario.stopped_speed)
            collided |= hit & live
            speed_sum += np.where(live, speed, 0.0)
            steps += live
            centre, y = nxt, y_next
            done = scenario.finished(centre[:, None], y) & live
            passed[done] = (t + 1) * scenario.dt
            live &= ~done
            if not live.any():
                break
        out["collided"].append(collided)
        out["stopped_collision"].append(stopped)
        out["sumo_collision"].append(world.collisions.copy())
        out["mean_speed"].append(speed_sum / np.maximum(steps, 1))
        out["pass_time"].append(passed)
        out["steps"].append(steps)
    return {k: np.concatenate(v) for k, v in out.items()}
