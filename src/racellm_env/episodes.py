"""Prompt rows that rebuild their episodes: the data every trainer of the text envs starts from.

A row holds an observation's prompt (conversational: one user message) and the env seed and command that
rebuild that very observation: ``env.reset(seed=row["env_seed"], options=env_options(row))``. So a reward
function, a TRL ``environment_factory``, an OpenEnv server or a ``verifiers`` rubric can drive the situation
the model saw. Used by :mod:`racellm_env.trl` and by ``bpf_train.data``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

import gymnasium
import numpy as np

from racellm_env import behaviors

ENV_IDS = {"mpc": "RaceLLM-v0", "decision": "RaceLLMDecision-v0"}
"""The env id of each module (the MPC-tuning task and the decision task)."""
TERMS = {"mpc": ("driving", "format", "extraction", "validity"), "decision": ("correctness", "format")}
"""Each module's reward terms (``info["reward_terms"]``), in the order trainers log them."""
ROW_KEYS = ("env_seed", "command", "behavior", "target_speed")
"""The columns of a row besides ``prompt``: what :func:`env_options` rebuilds the episode from."""

Progress = Callable[[Iterable, int, str], Iterable] | None
"""An optional wrapper that shows progress over an iterable: ``progress(items, total, description)``."""


def env_id(module: str) -> str:
    """The env id of ``module`` ('mpc' or 'decision'), else a ``ValueError`` naming both."""
    if module not in ENV_IDS:
        raise ValueError(f"unknown module {module!r}; choose one of {', '.join(ENV_IDS)}")
    return ENV_IDS[module]


def resets(
    env_id_: str, count: int, seed: int, env_kwargs: dict, progress: Progress = None
) -> list[tuple[int, dict, dict]]:
    """``(env_seed, observation, info)`` of ``count`` resets with commands of ``env_kwargs["split"]``.

    The command is drawn here and passed as a reset option, so resetting with the same seed and options
    rebuilds the very same observation (a reset that samples its own command draws differently).
    """
    env = gymnasium.make(env_id_, **env_kwargs)
    split = env.unwrapped.config.split
    rng = np.random.default_rng(seed)
    behaviors_, speeds = env.unwrapped.config.behaviors, env.unwrapped.config.target_speeds
    rows = []
    indices = range(count) if progress is None else progress(range(count), count, f"{env_id_} episodes")
    for i in indices:
        behavior = behaviors_[int(rng.integers(len(behaviors_)))]
        options = {"command": behaviors.sample_command(rng, split, behavior, speeds=speeds)}
        env_seed = seed * 1_000_003 + i
        rows.append((env_seed, *env.reset(seed=env_seed, options=options)))
    env.close()
    return rows


def prompt_rows(module: str, count: int, env_kwargs: dict, seed: int = 1, progress: Progress = None) -> list[dict]:
    """``count`` rows of ``module``'s env: the conversational prompt plus :data:`ROW_KEYS` (``target_speed``
    is NaN for behaviours without one, so that the column has one type)."""
    rows = []
    for env_seed, observation, info in resets(env_id(module), count, seed, env_kwargs, progress):
        speed = info["target_speed"]
        rows.append(
            {
                "prompt": [{"role": "user", "content": observation["prompt"]}],
                "env_seed": env_seed,
                "command": info["command"],
                "behavior": info["behavior"],
                "target_speed": math.nan if speed is None else float(speed),
            }
        )
    return rows


def env_options(row: dict) -> dict:
    """The reset options of a row made by :func:`prompt_rows` (or of its reward keyword arguments)."""
    speed = row["target_speed"]
    speed = None if speed is None or math.isnan(speed) else float(speed)
    return {"command": behaviors.Command(row["command"], row["behavior"], speed)}
