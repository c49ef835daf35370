"""Control-affine systems ``x_dot = f(x) + g(x) u`` with input bounds, batched over episodes.

A system also says where it is in the plane (``position(x)``, shape ``(batch, 2)``), which is
what the barrier keeps away from the uncontrollable agents, and how that point moves.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from sparc._validation import as_array, check_positive_int
from sparc.errors import ConfigError, ConfigTypeError, ShapeError

__all__ = ["ControlAffineSystem", "AlongPath1D", "FunctionalSystem"]


class ControlAffineSystem(ABC):
    """A batched control-affine system ``x_dot = f(x) + g(x) @ u``, ``u_min <= u <= u_max``.

    Subclasses give ``state_dim`` (n), ``u_min`` and ``u_max`` (shape ``(m,)``), ``f``, ``g``,
    ``position`` and ``position_jacobian``. Arrays are batched over episodes:
    ``x: (batch, n)``, ``u: (batch, m)``.
    """

    state_dim: int
    u_min: np.ndarray
    u_max: np.ndarray

    @property
    def input_dim(self) -> int:
        """Number of inputs m."""
        return int(np.shape(self.u_min)[0])

    @abstractmethod
    def f(self, x: np.ndarray) -> np.ndarray:
        """Drift ``f(x)``: ``(batch, n) -> (batch, n)``."""

    @abstractmethod
    def g(self, x: np.ndarray) -> np.ndarray:
        """Input matrix ``g(x)``: ``(batch, n) -> (batch, n, m)``."""

    @abstractmethod
    def position(self, x: np.ndarray) -> np.ndarray:
        """Planar position ``p(x)`` used for safety: ``(batch, n) -> (batch, 2)``."""

    @abstractmethod
    def position_jacobian(self, x: np.ndarray) -> np.ndarray:
        """Jacobian ``dp/dx``: ``(batch, n) -> (batch, 2, n)``."""

    def fallback_control(self, x: np.ndarray) -> np.ndarray:
        """Control applied where the safety filter is infeasible, ``(batch, n) -> (batch, m)``.

        By default the admissible input closest to zero; systems override it with their own
        safe action (the vehicle brakes).
        """
        return np.broadcast_to(np.clip(0.0, self.u_min, self.u_max), (len(x), self.input_dim)).copy()

    def position_acceleration(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``p_ddot = A0(x) + A1(x) @ u`` for systems whose position has relative degree two
        (``dp/dx @ g(x) = 0``): ``A0: (batch, 2)``, ``A1: (batch, 2, m)``. Needed only by the
        second-order barrier; first-order systems need not give it."""
        raise NotImplementedError(f"{type(self).__name__} does not give position_acceleration; "
                                  "it is needed for relative_degree=2")

    def x_dot(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``f(x) + g(x) @ u``: ``(batch, n), (batch, m) -> (batch, n)``."""
        return self.f(x) + np.einsum("bnm,bm->bn", self.g(x), u)

    def velocity(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Planar velocity of ``p(x)``: ``dp/dx @ (f(x) + g(x) @ u)``, shape ``(batch, 2)``."""
        return np.einsum("bpn,bn->bp", self.position_jacobian(x), self.x_dot(x, u))

    def step(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        """State after ``dt`` with ``u`` held constant (classical Runge-Kutta 4)."""
        k1 = self.x_dot(x, u)
        k2 = self.x_dot(x + 0.5 * dt * k1, u)
        k3 = self.x_dot(x + 0.5 * dt * k2, u)
        k4 = self.x_dot(x + dt * k3, u)
        return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def check_state(self, x, name: str = "x", *, finite: bool = True) -> np.ndarray:
        """Validate a batch of states, shape ``(batch, n)``, finite unless ``finite=False``."""
        return as_array(x, name, shape=(None, self.state_dim), finite=finite)

    def check_input(self, u, name: str = "u", *, finite: bool = True) -> np.ndarray:
        """Validate a batch of inputs, shape ``(batch, m)``, finite unless ``finite=False``."""
        return as_array(u, name, shape=(None, self.input_dim), finite=finite)


_PROBE_BATCH = 3


@dataclass(frozen=True, kw_only=True)
class AlongPath1D(ControlAffineSystem):
    """A point moving along a path at its input speed: state ``x = (s,)``, the distance along it
    (m), ``x_dot = u`` (``f = 0``, ``g = 1``), ``u`` in ``[speed_min, speed_max]`` m/s; braking is
    the lowest speed. Subclasses give the path: ``position``, ``position_jacobian``, ``velocity``
    (:class:`sparc.models.RoadVehicle1D`, a straight lane; :class:`sparc.routes.RouteVehicle1D`, a polyline)."""

    speed_min: float = 0.0
    speed_max: float = 15.0
    state_dim: int = 1

    def __post_init__(self):
        if not self.speed_min < self.speed_max:
            raise ConfigError(
                f"speed_min must be < speed_max; got speed_min={self.speed_min}, speed_max={self.speed_max}")

    @property
    def u_min(self) -> np.ndarray:
        return np.array([self.speed_min])

    @property
    def u_max(self) -> np.ndarray:
        return np.array([self.speed_max])

    def f(self, x):
        return np.zeros_like(x)

    def g(self, x):
        return np.ones((x.shape[0], 1, 1))

    def fallback_control(self, x):
        """Brake: the lowest admissible speed."""
        return np.full((len(x), 1), self.speed_min)

    def step(self, x, u, dt):
        """Exact: ``s + dt * u``."""
        if u.shape != x.shape:
            raise ShapeError(f"u must have shape {x.shape}; got {u.shape}")
        return x + dt * u


class FunctionalSystem(ControlAffineSystem):
    """A control-affine system from your own batched callables, ``x_dot = f(x) + g(x) @ u``.

    ``f: (batch, n) -> (batch, n)``, ``g: (batch, n) -> (batch, n, m)``, ``position:
    (batch, n) -> (batch, 2)``, bounds ``u_min < u_max: (m,)``. Optional: ``position_jacobian:
    (batch, n) -> (batch, 2, n)`` and ``fallback_control: (batch, n) -> (batch, m)`` (default:
    the admissible input closest to zero).

    Without ``position_jacobian``, ``J = dp/dx`` and, for positions of relative degree two
    (``J g = 0``), ``p_ddot = A0 + A1 u`` with ``A0 = d(J f)/dx @ f`` and ``A1 = d(J f)/dx @ g``
    come from automatic differentiation (``torch.func.jacrev`` under ``vmap``, float64). The
    callables are then called with **torch tensors** and must return torch tensors, built
    out of place (``torch.stack``, ``torch.cat``, no writes into slices of a new tensor). With
    ``position_jacobian`` they are called with numpy arrays. Either way the methods take and
    return numpy arrays.

    The callables are probed at construction on a zero batch of shape ``(3, n)``, so a wrong
    shape fails here, not mid-rollout. To run on a process pool, define them at module level
    (lambdas do not pickle).

    >>> import torch
    >>> def g(x):  # unicycle: (x0, x1) moves at speed u0 along the heading x2, turning at rate u1
    ...     c, s, zero = x[:, 2].cos(), x[:, 2].sin(), torch.zeros_like(x[:, 2])
    ...     return torch.stack([c, zero, s, zero, zero, zero + 1], -1).reshape(-1, 3, 2)
    >>> robot = FunctionalSystem(f=torch.zeros_like, g=g, u_min=[0.0, -1.0], u_max=[1.0, 1.0], state_dim=3,
    ...                          position=lambda x: torch.stack([x[:, 0] + 0.1 * x[:, 2].sin(), x[:, 1]], -1))
    >>> robot.position_jacobian(np.zeros((1, 3))).round(3).tolist()
    [[[1.0, 0.0, 0.1], [0.0, 1.0, 0.0]]]
    """

    def __init__(self, *, f, g, position, u_min, u_max, state_dim: int, position_jacobian=None,
                 fallback_control=None):
        self.state_dim = check_positive_int(state_dim, "state_dim")
        self.u_min = as_array(u_min, "u_min", ndim=1)
        self.u_max = as_array(u_max, "u_max", shape=self.u_min.shape)
        if not np.all(self.u_min < self.u_max):
            raise ConfigError(f"u_min must be < u_max in every input; got u_min={self.u_min}, u_max={self.u_max}")
        callables = {"f": f, "g": g, "position": position, "position_jacobian": position_jacobian,
                     "fallback_control": fallback_control}
        for name, fn in callables.items():
            if fn is not None and not callable(fn):
                raise ConfigTypeError(f"{name} must be callable; got {type(fn).__name__}")
        self._f, self._g, self._position = f, g, position
        self._jacobian, self._fallback = position_jacobian, fallback_control
        self.autodiff = position_jacobian is None
        self._probe(callables)

    def _probe(self, callables: dict) -> None:
        n, m, b = self.state_dim, self.input_dim, _PROBE_BATCH
        shapes = {"f": ("(batch, n)", (b, n)), "g": ("(batch, n, m)", (b, n, m)), "position": ("(batch, 2)", (b, 2)),
                  "position_jacobian": ("(batch, 2, n)", (b, 2, n)), "fallback_control": ("(batch, m)", (b, m))}
        if self.autodiff:
            import torch

            x0 = torch.zeros((b, n), dtype=torch.float64)
        else:
            x0 = np.zeros((b, n))
        for name, fn in callables.items():
            if fn is None:
                continue
            out = fn(x0)
            if self.autodiff and not isinstance(out, torch.Tensor):
                raise ConfigTypeError(f"{name}(x) must return a torch.Tensor when position_jacobian is not given "
                                      f"(the callables are differentiated with torch); got {type(out).__name__}")
            symbol, shape = shapes[name]
            if tuple(np.shape(out)) != shape:
                raise ShapeError(f"{name}(x) must have shape {symbol} = {shape}; got {tuple(np.shape(out))}")
        if self.autodiff:
            try:
                self.position_jacobian(np.zeros((b, n)))
            except Exception as exc:
                raise ConfigTypeError("position must be differentiable by torch.func (torch operations, out of place) "
                                      f"when position_jacobian is not given; differentiating it failed: {exc}") from exc

    def _call(self, fn, x: np.ndarray) -> np.ndarray:
        if not self.autodiff:
            return np.asarray(fn(x), dtype=float)
        import torch

        with torch.no_grad():
            return fn(torch.as_tensor(x, dtype=torch.float64)).numpy()

    def f(self, x):
        return self._call(self._f, x)

    def g(self, x):
        return self._call(self._g, x)

    def position(self, x):
        return self._call(self._position, x)

    def position_jacobian(self, x):
        """``J = dp/dx: (batch, 2, n)``, the given callable or ``vmap(jacrev(p))``."""
        if not self.autodiff:
            return self._call(self._jacobian, x)
        import torch
        from torch.func import jacrev, vmap

        return vmap(jacrev(self._single(self._position)))(torch.as_tensor(x, dtype=torch.float64)).detach().numpy()

    def position_acceleration(self, x):
        """``p_ddot = A0 + A1 u`` where ``J g = 0``: ``A0 = D(J f) f: (batch, 2)``, ``A1 = D(J f) g:
        (batch, 2, m)``, by automatic differentiation. Raises ``ValueError`` where ``J g != 0``
        (relative degree one: ``p_dot`` depends on ``u``)."""
        if not self.autodiff:
            raise NotImplementedError("FunctionalSystem gives position_acceleration by automatic differentiation "
                                      "only; construct it without position_jacobian")
        import torch
        from torch.func import jacrev, vmap

        jac, g = self.position_jacobian(x), self.g(x)
        jg = np.einsum("bpn,bnm->bpm", jac, g)
        scale = max(1.0, float(np.abs(jac).max(initial=0.0) * np.abs(g).max(initial=0.0)))
        if np.abs(jg).max(initial=0.0) > 1e-9 * scale:
            raise ConfigError("position_acceleration needs a position of relative degree two (dp/dx @ g(x) = 0); "
                              f"got max |dp/dx @ g(x)| = {np.abs(jg).max():.3g}")
        p1, f1 = self._single(self._position), self._single(self._f)
        dw = vmap(jacrev(lambda xi: jacrev(p1)(xi) @ f1(xi)))(torch.as_tensor(x, dtype=torch.float64))
        dw = dw.detach().numpy()
        return np.einsum("bpn,bn->bp", dw, self.f(x)), np.einsum("bpn,bnm->bpm", dw, g)

    def fallback_control(self, x):
        if self._fallback is None:
            return super().fallback_control(x)
        return self._call(self._fallback, x)

    @staticmethod
    def _single(fn):
        """A batched callable as one of a single state, ``(n,) -> fn(x[None])[0]``, for ``vmap``."""
        return lambda xi: fn(xi[None])[0]
