"""The verifiers plugin id of RaceLLM-v0 (``--env.taskset.id racellm-verifiers``): verifiers imports a
taskset by a top-level module name, so this module re-exports :mod:`racellm_env.verifiers`."""

from racellm_env.verifiers import RaceLLMTask, RaceLLMTaskset, RaceLLMTasksetConfig, load_environment

__all__ = ["RaceLLMTask", "RaceLLMTaskset", "RaceLLMTasksetConfig", "load_environment"]
