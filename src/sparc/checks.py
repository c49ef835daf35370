"""Conformance checks for your own plug-ins: systems, agent models and predictors.

Run them on a plug-in before a long experiment, as Gymnasium's ``check_env``. Each evaluates
the plug-in on a seeded random batch, checks shapes, finiteness, bounds and consistency, and
raises an error that names what failed, what was expected and what was received:
:class:`~sparc.errors.ShapeError` for a wrong shape, ``TypeError`` for a missing method,
:class:`ConformanceError` (a ``ValueError``) for values that are non-finite or inconsistent.
They return None when all is well.

>>> from sparc.models.vehicles import DoubleIntegrator2D
>>> check_system(DoubleIntegrator2D())
"""

from __future__ import annotations

import json

import numpy as np

from sparc._validation import as_array, check_bounds
from sparc.errors import ConfigTypeError, ConformanceError, ShapeError

__all__ = ["check_system", "check_agent", "check_predictor"]

_FD_STEP = 1e-6       # relative step of the central differences of position_jacobian
_DT_STEP = 1e-4       # time step of the second-order forward differences along system.step
_RTOL, _ATOL = 1e-4, 1e-5


def _require(obj, label: str, attributes: tuple[str, ...], hint: str) -> None:
    for attr in attributes:
        if not hasattr(obj, attr):
            raise ConfigTypeError(f"{label} must have the attribute {attr!r} ({hint}); "
                                  f"got {type(obj).__name__} without it")


def _output(label: str, value, symbol: str, shape: tuple) -> np.ndarray:
    """``value`` as float array of ``shape`` (``symbol`` names its axes), finite."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ConfigTypeError(f"{label} must return a numeric array of shape {symbol} = {shape}; "
                              f"got {type(value).__name__}") from exc
    if arr.shape != shape:
        raise ShapeError(f"{label} must have shape {symbol} = {shape}; got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int(arr.size - np.count_nonzero(np.isfinite(arr)))
        raise ConformanceError(f"{label} must be finite; got {bad} NaN or infinite entries")
    return arr


def _call(label: str, fn, *args):
    """``fn(*args)``, checking that it leaves its array arguments unchanged."""
    before = [np.array(a, copy=True) if isinstance(a, np.ndarray) else None for a in args]
    out = fn(*args)
    for a, b in zip(args, before):
        if b is not None and not np.array_equal(a, b, equal_nan=True):
            raise ConformanceError(f"{label} must not modify its input arrays in place; it changed one")
    return out


def _evaluate(label: str, fn, args: tuple, symbol: str, shape: tuple) -> np.ndarray:
    """``fn(*args)`` checked by :func:`_call` and :func:`_output`."""
    return _output(label, _call(label, fn, *args), symbol, shape)


def _agree(label: str, received: np.ndarray, expected: np.ndarray, reference: str) -> None:
    """Raise unless ``received`` matches ``expected`` (rows = batch) to ``_RTOL``, ``_ATOL``."""
    scale = max(1.0, float(np.abs(expected).max(initial=0.0)))
    err = np.abs(received - expected)
    bad = err > _ATOL * scale + _RTOL * np.abs(expected)
    if np.any(bad):
        row = int(np.argwhere(bad)[0, 0])
        raise ConformanceError(
            f"{label} disagrees with {reference} at batch row {row}: expected {np.round(expected[row], 6).tolist()}, "
            f"received {np.round(received[row], 6).tolist()} (max abs difference {err.max():.3g})")


def _forward_difference(fn, dt: float):
    """``d/ds fn(s)`` at ``s = 0`` to second order: ``(-3 fn(0) + 4 fn(dt) - fn(2 dt)) / (2 dt)``."""
    return (-3.0 * fn(0.0) + 4.0 * fn(dt) - fn(2.0 * dt)) / (2.0 * dt)


def check_system(system, *, states=None, batch: int = 8, seed: int = 0) -> None:
    """Check a control-affine system ``x_dot = f(x) + g(x) u`` (see :class:`sparc.systems.ControlAffineSystem`).

    On ``states: (batch, n)`` (default: standard normal; give your own where the system is
    defined only on part of the state space) and inputs uniform in ``[u_min, u_max]``:

    * ``state_dim`` is an integer ``n >= 1``; ``u_min < u_max``, both finite, shape ``(m,)``;
    * ``f: (batch, n)``, ``g: (batch, n, m)``, ``position: (batch, 2)``, ``position_jacobian:
      (batch, 2, n)``, ``velocity: (batch, 2)``, ``step: (batch, n)``, ``fallback_control:
      (batch, m)``, all finite, none modifying its input;
    * ``position_jacobian`` matches central differences of ``position``; ``step(x, u, dt)``
      matches ``f(x) + g(x) u`` and ``velocity(x, u)`` matches ``d/dt position(step(x, u, dt))``
      (second-order forward differences in ``dt``);
    * ``fallback_control`` lies in ``[u_min, u_max]``;
    * where the position has relative degree two (``dp/dx @ g = 0``) and the system gives
      ``position_acceleration``, ``A0 + A1 u`` matches ``d/dt velocity(step(x, u, dt), u)``.
    """
    label = type(system).__name__
    _require(system, label, ("state_dim", "u_min", "u_max", "input_dim", "f", "g", "position", "position_jacobian",
                             "velocity", "step", "fallback_control"),
             "subclass sparc.systems.ControlAffineSystem, which gives velocity, step and fallback_control")
    n = system.state_dim
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ConfigTypeError(f"{label}.state_dim must be an integer >= 1; got {n!r}")
    u_min, u_max = check_bounds(system)
    m = u_min.shape[0]
    if system.input_dim != m:
        raise ConformanceError(f"{label}.input_dim must be len(u_min) = {m}; got {system.input_dim!r}")
    if not (np.all(np.isfinite(u_min)) and np.all(np.isfinite(u_max)) and np.all(u_min < u_max)):
        raise ConformanceError(f"{label}: u_min must be < u_max in every input, both finite; got "
                               f"u_min={u_min.tolist()}, u_max={u_max.tolist()}")
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((batch, n)) if states is None else as_array(states, "states", shape=(None, n))
    b = len(x)
    u = rng.uniform(u_min, u_max, (b, m))

    f = _evaluate(f"{label}.f(x)", system.f, (x,), "(batch, n)", (b, n))
    g = _evaluate(f"{label}.g(x)", system.g, (x,), "(batch, n, m)", (b, n, m))

    def position(z):
        return _evaluate(f"{label}.position(x)", system.position, (z,), "(batch, 2)", (len(z), 2))

    position(x)
    jac = _evaluate(f"{label}.position_jacobian(x)", system.position_jacobian, (x,), "(batch, 2, n)", (b, 2, n))
    fallback = _evaluate(f"{label}.fallback_control(x)", system.fallback_control, (x,), "(batch, m)", (b, m))
    outside = np.any((fallback < u_min) | (fallback > u_max), axis=1)
    if np.any(outside):
        row = int(np.argmax(outside))
        raise ConformanceError(f"{label}.fallback_control(x) must lie in [u_min, u_max] = [{u_min.tolist()}, "
                               f"{u_max.tolist()}]; got {fallback[row].tolist()} at batch row {row}")

    eps = _FD_STEP * np.maximum(1.0, np.abs(x))                                   # (b, n)
    shift = eps[:, :, None] * np.eye(n)                                            # (b, j, n)
    plus = position((x[:, None, :] + shift).reshape(-1, n)).reshape(b, n, 2)
    minus = position((x[:, None, :] - shift).reshape(-1, n)).reshape(b, n, 2)
    jac_fd = ((plus - minus) / (2.0 * eps[:, :, None])).transpose(0, 2, 1)        # (b, 2, n)
    _agree(f"{label}.position_jacobian(x)", jac, jac_fd, "central differences of position(x)")

    def stepped(dt):
        if dt == 0.0:
            return x
        return _evaluate(f"{label}.step(x, u, dt)", system.step, (x, u, dt), "(batch, n)", (b, n))

    _agree(f"{label}.f(x) + g(x) @ u", f + np.einsum("bnm,bm->bn", g, u), _forward_difference(stepped, _DT_STEP),
           "d/dt step(x, u, dt) (forward differences)")

    def velocity(z):
        return _evaluate(f"{label}.velocity(x, u)", system.velocity, (z, u), "(batch, 2)", (b, 2))

    _agree(f"{label}.velocity(x, u)", velocity(x), _forward_difference(lambda dt: position(stepped(dt)), _DT_STEP),
           "d/dt position(step(x, u, dt)) (forward differences)")

    jg = np.einsum("bpn,bnm->bpm", jac, g)
    if np.abs(jg).max() > _ATOL * max(1.0, float(np.abs(jac).max() * np.abs(g).max())):
        return  # relative degree one: position_acceleration does not apply
    try:
        a0, a1 = _call(f"{label}.position_acceleration(x)", system.position_acceleration, x)
    except NotImplementedError:
        return
    a0 = _output(f"{label}.position_acceleration(x)[0] (A0)", a0, "(batch, 2)", (b, 2))
    a1 = _output(f"{label}.position_acceleration(x)[1] (A1)", a1, "(batch, 2, m)", (b, 2, m))
    _agree(f"{label}.position_acceleration(x): A0 + A1 @ u", a0 + np.einsum("bpm,bm->bp", a1, u),
           _forward_difference(lambda dt: velocity(stepped(dt)), _DT_STEP),
           "d/dt velocity(step(x, u, dt), u) (forward differences)")


def _agent_inputs(rng, batch: int, agents: int):
    p = rng.normal(scale=5.0, size=(batch, 2))
    return p, rng.normal(scale=5.0, size=(batch, 2)), p[:, None, :] + rng.normal(scale=5.0, size=(batch, agents, 2))


def check_agent(agent, *, vehicle_position=None, vehicle_velocity=None, y=None, batch: int = 8, agents: int = 2,
                steps: int = 3, seed: int = 0) -> None:
    """Check an uncontrollable-agent model (see :class:`sparc.agents.AgentModel`).

    Rolls ``steps`` periods of ``velocity, state = agent.step(p, v, y, state, rng)`` from
    ``state = agent.initial_state(y, rng)``, moving everyone by ``0.1 s * velocity``, on the given
    inputs ``vehicle_position, vehicle_velocity: (batch, 2)``, ``y: (batch, N, 2)`` (default:
    random, agents within a few metres of the vehicle), and checks:

    * ``velocity: (batch, N, 2)``, finite, inputs not modified;
    * reproducible: two generators with the same seed give identical velocities;
    * the same amount of randomness for the same shapes: from other inputs of the same shapes,
      the generator's state advances identically (common random numbers across controllers);
    * ``mean_velocity`` (where given) ``: (batch, N, 2)``, finite; ``to_dict()`` a JSON dict.
    """
    label = type(agent).__name__
    _require(agent, label, ("initial_state", "step"),
             "subclass sparc.agents.AgentModel, which derives them from sample_velocity")
    rng = np.random.default_rng(seed)
    given = (vehicle_position, vehicle_velocity, y)
    if any(v is None for v in given) and any(v is not None for v in given):
        raise ConfigTypeError("give all of vehicle_position, vehicle_velocity and y, or none of them")
    if y is None:
        inputs = _agent_inputs(rng, batch, agents)
    else:
        inputs = (as_array(vehicle_position, "vehicle_position", shape=(None, 2)),
                  as_array(vehicle_velocity, "vehicle_velocity", shape=(None, 2)),
                  as_array(y, "y", shape=(len(vehicle_position), None, 2)))
    shape = inputs[2].shape
    others = _agent_inputs(rng, shape[0], shape[1])

    def rollout(p, v, y0, generator_seed):
        gen = np.random.default_rng(generator_seed)
        state = _call(f"{label}.initial_state(y, rng)", agent.initial_state, y0, gen)
        y_t, out = y0, []
        for _ in range(steps):
            velocity, state = _call(f"{label}.step(p, v, y, state, rng)", agent.step, p, v, y_t, state, gen)
            velocity = _output(f"{label}.step(p, v, y, state, rng) velocity", velocity, "(batch, N, 2)", shape)
            out.append((velocity, gen.bit_generator.state))
            y_t, p = y_t + 0.1 * velocity, p + 0.1 * v
        return out

    first, again, other = rollout(*inputs, seed + 1), rollout(*inputs, seed + 1), rollout(*others, seed + 1)
    for t, ((v1, s1), (v2, _), (_, s3)) in enumerate(zip(first, again, other)):
        if not np.array_equal(v1, v2):
            raise ConformanceError(
                f"{label}.step is not reproducible: two generators with the same seed gave velocities differing by "
                f"up to {np.abs(v1 - v2).max():.3g} at step {t}; draw all randomness from the rng argument")
        if s1 != s3:
            raise ConformanceError(
                f"{label}.step must draw the same amount of randomness for the same shapes (common random numbers); "
                f"with other inputs of shape {shape} the generator advanced differently at step {t}")
    try:
        mean = _call(f"{label}.mean_velocity(p, v, y)", agent.mean_velocity, *inputs)
    except (NotImplementedError, AttributeError):
        mean = None
    if mean is not None:
        _output(f"{label}.mean_velocity(p, v, y)", mean, "(batch, N, 2)", shape)
    if hasattr(agent, "to_dict"):
        d = agent.to_dict()
        if not isinstance(d, dict):
            raise ConfigTypeError(f"{label}.to_dict() must return a dict; got {type(d).__name__}")
        try:
            json.dumps(d)
        except (TypeError, ValueError) as exc:
            raise ConfigTypeError(f"{label}.to_dict() must return a JSON-serialisable dict; got {d!r}") from exc


def check_predictor(predictor, *, agents: int = 1, features: int | None = None, windows=None, batch: int = 8,
                    seed: int = 0) -> None:
    """Check a predictor (see :class:`sparc.prediction.Predictor`) of ``agents`` agents' velocities.

    On ``windows: (batch, H, F)`` float32 as :class:`~sparc.prediction.HistoryBuffer` gives them
    (default: standard normal; ``F = features``, by default ``4 + 2 * agents``, the joint state):

    * ``history`` is an integer ``H >= 1``; ``predict(windows): (batch, N, 2)``, finite, the
      windows not modified;
    * deterministic: the same windows give the same predictions;
    * row by row: predicting a part of the batch gives that part of the batch's predictions;
    * a multi-step predictor (with a ``horizon`` k, see :class:`sparc.prediction.HorizonPredictor`):
      ``predict_horizon(windows): (batch, N, k, 2)``, finite, its first step ``predict(windows)``;
    * a per-agent predictor (``per_agent``, :class:`sparc.prediction.PerAgentPredictor`), at ages
      ``0 .. H + 1`` drawn per slot: ``predict_agents(windows, age): (batch, N, k, 2)``, NaN exactly
      for the empty slots (age 0); permuting the agents permutes the forecasts.
    """
    label = type(predictor).__name__
    _require(predictor, label, ("history", "predict"), "see sparc.prediction.Predictor")
    h = predictor.history
    if isinstance(h, bool) or not isinstance(h, (int, np.integer)) or h < 1:
        raise ConfigTypeError(f"{label}.history must be an integer >= 1; got {h!r}")
    features = 4 + 2 * agents if features is None else features
    if windows is None:
        windows = np.random.default_rng(seed).standard_normal((batch, h, features)).astype(np.float32)
    else:
        windows = as_array(windows, "windows", shape=(None, h, features), dtype=np.float32)
    b = len(windows)
    name = f"{label}.predict(windows)"
    out = _output(name, _call(name, predictor.predict, windows), "(batch, N, 2)", (b, agents, 2))
    _agree(f"{name} called again", _output(name, predictor.predict(windows), "(batch, N, 2)", (b, agents, 2)), out,
           "its first call on the same windows")
    part = slice(1, min(b, 3))
    alone = _output(name, predictor.predict(windows[part]), "(batch, N, 2)", (len(windows[part]), agents, 2))
    _agree(f"{name} on rows {part.start}:{part.stop} alone", alone, out[part], "those rows predicted within the batch")
    if not hasattr(predictor, "horizon"):
        return
    k = predictor.horizon
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ConfigTypeError(f"{label}.horizon must be an integer >= 1; got {k!r}")
    _require(predictor, label, ("predict_horizon",), "a predictor with a horizon forecasts k steps")
    name = f"{label}.predict_horizon(windows)"
    ahead = _evaluate(name, predictor.predict_horizon, (windows,), "(batch, N, k, 2)", (b, agents, k, 2))
    _agree(f"{label}.predict(windows)", out, ahead[:, :, 0], "the first step of predict_horizon(windows)")
    if getattr(predictor, "per_agent", False):
        if windows.shape[2] != 4 + 2 * agents:
            raise ShapeError(f"{label} is a per-agent predictor: its windows are the joint ones, 4 + 2N = "
                             f"{4 + 2 * agents} features for N = {agents}; got {windows.shape[2]}")
        _check_per_agent(predictor, label, windows, agents, k, seed)


def _check_per_agent(predictor, label: str, windows: np.ndarray, agents: int, k: int, seed: int) -> None:
    """The per-agent items of :func:`check_predictor`."""
    rng = np.random.default_rng(seed + 1)
    b, h = windows.shape[:2]
    age = rng.integers(0, h + 2, (b, agents))
    name = f"{label}.predict_agents(windows, age)"
    out = np.asarray(_call(name, predictor.predict_agents, windows, age), dtype=float)
    if out.shape != (b, agents, k, 2):
        raise ShapeError(f"{name} must have shape (batch, N, k, 2) = {(b, agents, k, 2)}; got {out.shape}")
    empty = ~np.isfinite(out).all(axis=(2, 3))
    if not np.array_equal(empty, age == 0):
        row, slot = np.argwhere(empty != (age == 0))[0]
        raise ConformanceError(f"{name} must be NaN exactly for empty slots (age 0); at batch row {row}, slot {slot} "
                               f"(age {age[row, slot]}) it is {'not finite' if empty[row, slot] else 'finite'}")
    order = rng.permutation(agents)
    columns = np.concatenate([np.arange(4), 4 + (2 * order[:, None] + np.arange(2)).ravel()])
    permuted = np.asarray(predictor.predict_agents(windows[:, :, columns], age[:, order]), dtype=float)
    _agree(f"{name} with the agents permuted", np.nan_to_num(permuted), np.nan_to_num(out[:, order]),
           "the same agents in their first order")
