"""The crosswalk as a Gymnasium environment (optional dependency gymnasium: ``pip install "sparc[gym]"``)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sparc._validation import as_array, check_positive
from sparc.models.scenarios import CrosswalkScenario
from sparc.prediction import joint_state
from sparc.scenarios import Scenario, segment_distance

__all__ = ["CrosswalkEnv"]


class CrosswalkEnv(gym.Env):
    """One episode of a :class:`~sparc.scenarios.Scenario` (default: the paper's crosswalk) at a time.

    * Observation: the joint state ``Z_t = (p_t, v_t, Y_t)`` of :func:`sparc.prediction.joint_state`
      (vehicle position and velocity, every agent's position), ``Box(-inf, inf, (4 + 2N,), float64)``;
      the agents' noise is Gaussian, so no finite box holds them.
    * Action: the vehicle's control ``u: (m,)``, ``Box(u_min, u_max, float64)`` of the system;
      actions outside it are clipped to it.
    * Reward: ``r_t = (p_x(t+1) - p_x(t)) / 1 m - collision_penalty * c_t``, the progress along the
      road minus a penalty for a collision during the step (``c_t = 1`` where
      ``scenario.collided``: for the crosswalk, vehicle and an agent closer than ``d_safe`` at
      some instant of the step, :func:`sparc.scenarios.segment_distance`).
    * Terminated at a collision or where ``scenario.finished`` (e.g. the vehicle left the road);
      truncated after ``scenario.steps`` steps.
    * Info: ``reference_control: (m,)`` (the scenario's reference for the next step, the paper's
      "Random" policy), ``distance: (N,)`` (smallest distance to each agent during the step),
      ``collision`` and ``finished``.

    The dynamics are the library's: ``scenario.sample_initial``, ``scenario.agent.step``
    (memoryless agents: ``sample_velocity``) and ``system.step``, every draw from the
    environment's ``np_random``, which ``reset(seed=...)`` seeds.
    """

    metadata = {"render_modes": []}

    def __init__(self, scenario: Scenario | None = None, *, collision_penalty: float = 100.0):
        self.scenario = CrosswalkScenario() if scenario is None else scenario
        check_positive(self.scenario.dt, f"{type(self.scenario).__name__}.dt")
        self.collision_penalty = check_positive(collision_penalty, "collision_penalty", allow_zero=True)
        self.system, self.agent = self.scenario.system, self.scenario.agent
        features = 4 + 2 * self.scenario.num_agents
        self.observation_space = spaces.Box(-np.inf, np.inf, (features,), np.float64)
        self.action_space = spaces.Box(np.asarray(self.system.u_min, float), np.asarray(self.system.u_max, float),
                                       dtype=np.float64)
        self._t, self._x, self._y, self._z, self._u_prev, self._agent_state, self._reference = (0,) + (None,) * 6

    @staticmethod
    def sparc_state(env: gym.Env, observation) -> tuple[np.ndarray, np.ndarray]:
        """The vehicle's state ``x: (n,)`` and the agents' positions ``y: (N, 2)``: the ``state``
        mapping of :class:`sparc.wrappers.SafetyFilterWrapper` for this environment."""
        return env.unwrapped.x, env.unwrapped.y

    @property
    def t(self) -> int:
        """Steps taken in this episode."""
        return self._t

    @property
    def x(self) -> np.ndarray:
        """The vehicle's state, ``(n,)`` (a copy)."""
        return self._x[0].copy()

    @property
    def y(self) -> np.ndarray:
        """The agents' positions, ``(N, 2)`` (a copy)."""
        return self._y[0].copy()

    @property
    def z(self) -> np.ndarray:
        """The joint state ``Z_t``, ``(4 + 2N,)``: the observation (a copy)."""
        return self._z.copy()

    def _set_state(self, x, y, u_prev) -> None:
        self._x, self._y, self._u_prev = x, y, u_prev
        self._z = joint_state(self.system.position(x), self.system.velocity(x, u_prev), y)[0]

    def _info(self) -> dict:
        return {"reference_control": self.scenario.reference_control(self._t, self._x, self._reference)[0].copy()}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode: ``(observation, info)``."""
        super().reset(seed=seed)
        x, y, self._reference = self.scenario.sample_initial(1, self.np_random)
        self._agent_state = self.agent.initial_state(y, self.np_random)
        self._set_state(x, y, self.scenario.reference_control(0, x, self._reference))
        self._t = 0
        return self.z, self._info()

    def step(self, action):
        """Apply ``action: (m,)`` for ``dt``: ``(observation, reward, terminated, truncated, info)``."""
        if self._x is None:
            raise gym.error.ResetNeeded("call reset before step")
        u = np.clip(as_array(action, "action", shape=self.action_space.shape), self.action_space.low,
                    self.action_space.high)[None]
        system, dt = self.system, self.scenario.dt
        p, v = system.position(self._x), system.velocity(self._x, u if self.agent.sees_control else self._u_prev)
        velocity, self._agent_state = self.agent.step(p, v, self._y, self._agent_state, self.np_random)
        y_next = self._y + dt * velocity
        x_next = system.step(self._x, u, dt)
        p_next = system.position(x_next)
        collision = bool(np.any(self.scenario.collided(p, p_next, self._y, y_next)))
        info = {"distance": segment_distance(p, p_next, self._y, y_next)[0], "collision": collision,
                "finished": bool(self.scenario.finished(x_next, y_next)[0])}
        reward = float(p_next[0, 0] - p[0, 0]) - self.collision_penalty * collision
        self._set_state(x_next, y_next, u)
        self._t += 1
        return self.z, reward, collision or info["finished"], self._t >= self.scenario.steps, {**self._info(), **info}
