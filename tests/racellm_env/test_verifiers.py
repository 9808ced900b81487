"""racellm_env.verifiers: load_environment gives the single-turn task, whose rubric scores a known answer
as the env does."""

from __future__ import annotations

import asyncio

import gymnasium
import pytest

vf = pytest.importorskip("verifiers.v1")

from racellm_env import prompts  # noqa: E402
from racellm_env.episodes import env_options  # noqa: E402
from racellm_env.verifiers import load_environment  # noqa: E402

ENV = {"track": "training_ring", "history_samples": 2, "duration": 1.0}


def score(task, reply: str):
    trace = vf.Trace(
        task=vf.TraceTask(type=type(task).__name__, data=task.data, key=task.key, hash=task.hash),
        agent=vf.AgentInfo(config=vf.AgentConfig(), name="test", trainable=False),
        root_reply=reply,
    )
    asyncio.run(task.score(trace))
    return trace


def test_the_rubric_scores_a_known_answer_as_the_env_does():
    env = load_environment(count=2, **ENV)
    assert isinstance(env, vf.SingleAgentEnv) and env.config.taskset.id == "racellm-verifiers"
    tasks = list(env.taskset)
    assert len(tasks) == 2
    in_process = gymnasium.make("RaceLLM-v0", split="eval", **ENV)
    answer = prompts.format_answer({"v_max": 3.0, "track_safety_margin": 0.5}, "Slower and safer.")
    for task in tasks:
        observation, _ = in_process.reset(seed=task.data.info["env_seed"], options=env_options(task.data.info))
        assert task.data.prompt[0].content == observation["prompt"]
        _, reward, _, _, info = in_process.step(answer)
        trace = score(task, answer)
        assert {name: r.score for name, r in trace.rewards.items()} == info["reward_terms"]
        assert trace.reward == pytest.approx(reward)
    garbage = score(tasks[0], "I would rather not.")
    assert garbage.rewards["driving"].score == -4.0 and garbage.reward == -4.0
