"""``gymnasium.make_vec`` of the text envs when no vectorization mode is given: processes, same-step autoreset.

Episodes are one step by default. Under Gymnasium's default next-step autoreset, the vector step after an
episode ends only resets it (its action is ignored, its reward 0), so every second step of a one-step env
would be wasted. ``gymnasium.make_vec("RaceLLM-v0", num_envs=n, **env_kwargs)`` therefore builds an
``AsyncVectorEnv`` (one simulator per process, so they use every core) with
``autoreset_mode=AutoresetMode.SAME_STEP``: every step scores ``n`` answers and returns the next episodes'
first observations, with the last ones in ``info["final_obs"]``. With an explicit
``vectorization_mode="sync"`` or ``"async"`` Gymnasium builds its own vector env, which needs
``vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP}`` for the same.
"""

from __future__ import annotations

import functools

import gymnasium
from gymnasium.vector import AsyncVectorEnv, AutoresetMode


def make_vector(env_id: str, num_envs: int = 1, **kwargs) -> AsyncVectorEnv:
    """``num_envs`` copies of ``gymnasium.make(env_id, **kwargs)``, each in its own process."""
    make = functools.partial(gymnasium.make, gymnasium.spec(env_id), **kwargs)
    return AsyncVectorEnv([make] * num_envs, autoreset_mode=AutoresetMode.SAME_STEP)


racellm = functools.partial(make_vector, "RaceLLM-v0")
"""The vector entry point of RaceLLM-v0."""
decision = functools.partial(make_vector, "RaceLLMDecision-v0")
"""The vector entry point of RaceLLMDecision-v0."""
