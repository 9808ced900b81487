"""RaceLLM-v0's single-turn task for PrimeIntellect's ``verifiers`` (extra ``verifiers``; its ``v1`` API).

:func:`load_environment` returns the environment, a ``SingleAgentEnv`` over :class:`RaceLLMTaskset` (also
loadable as ``--env.taskset.id racellm-verifiers``, the id of the :mod:`racellm_verifiers` shim). Each task
is a :func:`racellm_env.trl.dataset` row: the observation's prompt, with the env seed and command in ``data.info``. Its rubric,
:meth:`RaceLLMTask.env_reward`, drives the model's reply in the episode the row rebuilds and records each
reward term of the env (driving, format, extraction, validity; weight 1 each, so the trace's reward is the
env's with its default weights). Any reply is legal: one without a parameter dict earns the env's floor.
"""

from __future__ import annotations

import asyncio
import threading
from typing import Any

import gymnasium
import verifiers.v1 as vf
from pydantic import Field

from racellm_env.episodes import ROW_KEYS, env_options, prompt_rows

_local = threading.local()


class RaceLLMTasksetConfig(vf.TasksetConfig):
    id: str = "racellm-verifiers"
    split: str = Field(default="eval", description="Commands of 'train' or the held-out 'eval' phrasings.")
    count: int = Field(default=20, description="Number of tasks (episodes).")
    seed: int = Field(default=2, description="Seed of the tasks' env seeds and commands.")
    env: dict[str, Any] = Field(default_factory=dict, description="RaceLLM-v0 gymnasium.make keywords.")


class RaceLLMData(vf.TaskData):
    info: dict[str, Any]
    """The row's env seed, command, behaviour and target speed, and the env's configuration."""


def _env(config: dict[str, Any]):
    """This thread's RaceLLM-v0 env for ``config`` (made once per thread and configuration)."""
    cache = _local.__dict__.setdefault("envs", {})
    key = repr(sorted(config.items()))
    if key not in cache:
        cache[key] = gymnasium.make("RaceLLM-v0", **config)
    return cache[key]


def score_reply(info: dict[str, Any], reply: str) -> dict[str, float]:
    """The env's reward terms for ``reply`` in the episode ``info`` (a task's ``data.info``) rebuilds."""
    env = _env(info["env"])
    env.reset(seed=int(info["env_seed"]), options=env_options(info))
    return dict(env.step(reply)[4]["reward_terms"])


class RaceLLMTask(vf.Task[RaceLLMData, vf.State, vf.TaskConfig]):
    @vf.reward
    async def env_reward(self, task: RaceLLMData, trace: vf.Trace) -> dict[str, float]:
        """Each reward term of RaceLLM-v0 for the trace's reply (driven in a worker thread)."""
        return await asyncio.to_thread(score_reply, task.info, trace.last_reply)


class RaceLLMTaskset(vf.Taskset[RaceLLMTask, RaceLLMTasksetConfig]):
    def load(self):
        env_config = {**self.config.env, "split": self.config.split}
        for row in prompt_rows("mpc", self.config.count, env_config, self.config.seed):
            info = {key: row[key] for key in ROW_KEYS} | {"env": env_config}
            data = RaceLLMData(name=f"{row['behavior']}#{row['env_seed']}", prompt=row["prompt"], info=info)
            yield RaceLLMTask(data, self.config.task)


def load_environment(split: str = "eval", count: int = 20, seed: int = 2, **env_config) -> vf.Env:
    """The verifiers environment of ``count`` RaceLLM-v0 episodes with ``split`` commands (``env_config``:
    ``gymnasium.make`` keywords), answered in one chat reply (the ``null`` harness, no tools) and scored by :class:`RaceLLMTask`'s rubric."""
    taskset = RaceLLMTasksetConfig(split=split, count=count, seed=seed, env=env_config)
    # one chat reply, no tools, run in a local subprocess (verifiers' default runtime is a Prime sandbox)
    agent = {"harness": {"id": "null"}, "max_turns": 1, "runtime": {"type": "subprocess"}}
    return vf.load_environment(vf.SingleAgentEnvConfig.model_validate({"taskset": taskset, "agent": agent}))


__all__ = ["RaceLLMTask", "RaceLLMTaskset", "RaceLLMTasksetConfig", "load_environment", "score_reply"]
