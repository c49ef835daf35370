"""A Gymnasium wrapper that puts SPARC in front of any policy in any environment.

Needs the optional dependency gymnasium (``pip install "sparc[gym]"``); ``import sparc`` does not
import it.

>>> from sparc.control import ReferenceController
>>> from sparc.models import CrosswalkEnv
>>> env = SafetyFilterWrapper(CrosswalkEnv(), ReferenceController(), state=CrosswalkEnv.sparc_state)
>>> obs, info = env.reset(seed=0)
>>> obs.shape, env.action_space.shape
((6,), (1,))
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np

from sparc._validation import as_array
from sparc.control import Controller
from sparc.errors import ConfigTypeError
from sparc.runtime import Runtime
from sparc.systems import ControlAffineSystem

__all__ = ["SafetyFilterWrapper"]

#: ``state(env, observation) -> (x: (n,), y: (N, 2))``: the system's state and the agents' positions;
#: or ``(x, y, ids)`` for agents that come and go (one hashable id per row of ``y``, any ``N``)
StateMap = Callable[[gym.Env, object], tuple]


class SafetyFilterWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Filter the policy's actions of ``env`` through ``controller`` (e.g. a SPARC controller).

    The policy's action is the reference ``u_ref: (m,)``; ``state(env, observation)`` gives the
    system's state ``x: (n,)`` and the agents' positions ``y: (N, 2)`` (read from the observation
    or from ``env.unwrapped``), and for agents that come and go their ``ids`` as a third item
    (:meth:`sparc.runtime.Runtime.act`); ``system`` (default ``env.unwrapped.system``) the
    dynamics the filter assumes. A :class:`sparc.runtime.Runtime` keeps the joint history and
    calls the controller; its control, clipped to the action space, is what ``env`` applies.
    ``info["safety"]`` holds ``u_ref``, the applied ``u``, and for filtering controllers the
    barrier margin ``h: (N,)``, ``active``, ``feasible`` (False: the fallback control was applied
    and the guarantee is void at that step), ``fault`` and the region's ``lower``, ``upper`` (with
    ids, their ``ids``, in that order).
    Its constructor arguments are recorded as Gymnasium's own wrappers' are
    (``gymnasium.utils.RecordConstructorArgs``), so ``gymnasium.make(env.spec)`` makes the wrapped
    env again.
    """

    def __init__(self, env: gym.Env, controller: Controller, *, state: StateMap,
                 system: ControlAffineSystem | None = None):
        gym.utils.RecordConstructorArgs.__init__(self, controller=controller, state=state, system=system)
        gym.Wrapper.__init__(self, env)
        if not callable(state):
            raise ConfigTypeError(f"state must be a callable (env, observation) -> (x, y); got {type(state).__name__}")
        if system is None:
            system = getattr(env.unwrapped, "system", None)
            if system is None:
                raise ConfigTypeError(f"give system=: {type(env.unwrapped).__name__} has no attribute 'system'")
        self.runtime = Runtime(system, controller)
        self.state = state
        self._obs = None

    @property
    def controller(self) -> Controller:
        return self.runtime.controller

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.runtime.reset(1)
        self._obs = obs
        return obs, info

    def step(self, action):
        if self._obs is None:
            raise gym.error.ResetNeeded("call reset before step")
        x, y, ids = self._state(self._obs)
        u_ref = as_array(action, "action", shape=self.action_space.shape)
        u, step = self.runtime.act(x, y, u_ref, ids=ids)
        u = np.clip(u, self.action_space.low, self.action_space.high)
        obs, reward, terminated, truncated, info = self.env.step(u)
        _, y_next, ids_next = self._state(obs)
        self.runtime.observe(y_next, ids=ids_next)
        self._obs = obs
        safety = {"u_ref": u_ref.copy(), "u": u, **({} if ids is None else {"ids": step.ids})}
        if step.margin is not None:
            safety.update(h=step.margin.copy(), active=step.active, feasible=step.feasible, fault=step.fault)
        if step.lower is not None:
            safety.update(lower=step.lower.copy(), upper=step.upper.copy())
        return obs, reward, terminated, truncated, {**info, "safety": safety}

    def _state(self, observation) -> tuple:
        """``(x, y, ids or None)`` of the state map."""
        state = self.state(self.env, observation)
        if not isinstance(state, tuple) or len(state) not in (2, 3):
            raise ConfigTypeError(f"state(env, observation) must return (x, y) or (x, y, ids); got "
                                  f"{type(state).__name__} of length {len(state) if isinstance(state, tuple) else '-'}")
        return state if len(state) == 3 else (*state, None)
