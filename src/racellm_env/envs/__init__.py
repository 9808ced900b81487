"""The Gymnasium environments: RaceLLM-v0 (tune the MPC with text) and RaceLLMDecision-v0 (judge adherence).

``import racellm_env`` registers both ids (:func:`register_envs`), so ``gymnasium.make("RaceLLM-v0")``
works after it and ``gymnasium.make("racellm_env:RaceLLM-v0")`` works without it.
``gymnasium.make_vec(id, num_envs)`` without a vectorization mode builds :mod:`racellm_env.envs.vector`'s.
"""

import gymnasium

from racellm_env.envs.decision import DecisionConfig, RaceLLMDecisionEnv
from racellm_env.envs.racellm import RaceLLMConfig, RaceLLMEnv
from racellm_env.envs.wrappers import NumericParams

ENV_IDS = {
    "RaceLLM-v0": ("racellm_env.envs.racellm:RaceLLMEnv", "racellm_env.envs.vector:racellm"),
    "RaceLLMDecision-v0": (
        "racellm_env.envs.decision:RaceLLMDecisionEnv",
        "racellm_env.envs.vector:decision",
    ),
}
"""Each id's entry point and vector entry point."""


def register_envs() -> None:
    """Register :data:`ENV_IDS` with Gymnasium (idempotent)."""
    for env_id, (entry_point, vector_entry_point) in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=entry_point, vector_entry_point=vector_entry_point)


__all__ = [
    "ENV_IDS",
    "DecisionConfig",
    "NumericParams",
    "RaceLLMConfig",
    "RaceLLMDecisionEnv",
    "RaceLLMEnv",
    "register_envs",
]
