"""RaceLLM-v0 for classic agents: the 11 parameters as a Box action, the command and state as a Box."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from racellm_env import behaviors
from racellm_env import params as param_table
from racellm_env.conditions import CONDITIONS
from racellm_env.envs.racellm import RaceLLMEnv
from racellm_env.prompts import format_answer

DEFAULTS = np.array([param_table.DEFAULTS[name] for name in param_table.NAMES])


def to_params(action: np.ndarray) -> dict[str, float]:
    """A normalised action in [-1, 1]^11 as parameters: -1 is the lower bound, 0 the default, 1 the upper."""
    a = np.clip(np.asarray(action, dtype=float).reshape(len(param_table.NAMES)), -1.0, 1.0)
    values = np.where(a < 0, DEFAULTS + a * (DEFAULTS - param_table.LOW), DEFAULTS + a * (param_table.HIGH - DEFAULTS))
    return {
        name: float(np.clip(v, lo, hi))
        for name, v, lo, hi in zip(param_table.NAMES, values, param_table.LOW, param_table.HIGH, strict=True)
    }


def to_action(params: dict[str, float]) -> np.ndarray:
    """Inverse of :func:`to_params` (missing names are the defaults, i.e. 0)."""
    values = np.array([param_table.validate(params)[name] for name in param_table.NAMES])
    scale = np.where(
        values < DEFAULTS, DEFAULTS - param_table.LOW, param_table.HIGH - DEFAULTS
    )  # every default lies inside its bounds
    return ((values - DEFAULTS) / scale).astype(np.float32)


class NumericParams(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Wrap a :class:`RaceLLMEnv` so that classic agents (e.g. stable-baselines3 PPO/SAC) can tune the MPC.

    **Action**: ``Box(-1, 1, (11,))``, one entry per parameter in :data:`racellm_env.params.NAMES` order,
    mapped piecewise linearly so that 0 is the default, -1 the lower and 1 the upper bound
    (:func:`to_params`). It is written as a well-formed answer, so only the driving term varies.

    **Observation**: ``Box(float32)`` of the behaviour as one-hot (4; a composed behaviour sets both of
    its parts), the target speed the command names (0 if none), the
    current parameters as a normalised action (11), the flattened state history, with
    ``target_speeds="relative"`` the change a relative command asks for (factor and delta, 1 and 0 for
    other commands; its target is not given, as a driver's command does not say it), and, if the env is
    ``informed``, the episode's conditions (grip, mass, delay, start speed; the track is not given).

    **Reward**: the driving term ``clip((E_default - E) / E_default, -4, 4)`` alone. Start, end and info
    are the wrapped env's.
    """

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)  # so that gym.make(env.spec) rebuilds the stack
        gym.Wrapper.__init__(self, env)
        if not isinstance(env.unwrapped, RaceLLMEnv):
            raise ValueError(f"NumericParams wraps a RaceLLMEnv, got {type(env.unwrapped).__name__}")
        history = env.observation_space["history"].shape
        self._informed = env.unwrapped.config.informed
        self._relative = env.unwrapped.config.target_speeds == "relative"
        size = len(behaviors.BEHAVIORS) + 1 + len(param_table.NAMES) + history[0] * history[1]
        size += 2 * self._relative + (len(CONDITIONS) if self._informed else 0)
        self.action_space = spaces.Box(-1.0, 1.0, (len(param_table.NAMES),), np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, (size,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        observation, info = self.env.reset(seed=seed, options=options)
        change = info["speed_change"]
        self._behavior = info["behavior"]
        self._speed = info["target_speed"] if change is None else None  # a relative command names none
        self._change = [change["factor"], change["delta"]] if change else [1.0, 0.0]
        self._conditions = [info["conditions"][c.name] for c in CONDITIONS] if self._informed else []
        return self._numeric(observation, info["params"]), info

    def step(self, action: np.ndarray):
        params = to_params(action)
        observation, _, terminated, truncated, info = self.env.step(format_answer(params, "numeric action"))
        return (
            self._numeric(observation, info["applied_params"]),
            info["reward_terms"]["driving"],
            terminated,
            truncated,
            info,
        )

    def _numeric(self, observation: dict[str, Any], params: dict[str, float]) -> np.ndarray:
        one_hot = [float(name in behaviors.parts(self._behavior)) for name in behaviors.BEHAVIORS]
        speed = 0.0 if self._speed is None else self._speed
        change = self._change if self._relative else []
        parts = [one_hot, [speed], to_action(params), observation["history"].ravel(), change, self._conditions]
        return np.concatenate(parts).astype(np.float32)
