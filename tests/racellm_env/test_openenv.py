"""racellm_env.openenv: the real server in a subprocess gives the in-process env's rewards, keeps sessions
apart, and answers bad input with a low reward and the reason."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time

import gymnasium
import pytest

pytest.importorskip("openenv")
import httpx  # an openenv-core dependency, as websockets is
from websockets.sync.client import connect

from racellm_env import prompts
from racellm_env.openenv import RaceLLMAction, RaceLLMClient, run_episode

pytestmark = pytest.mark.slow  # the server takes ~1 min to start on 2 busy cores
ENV = {"track": "training_ring", "history_samples": 2, "duration": 1.0, "max_turns": 2}
GOOD = prompts.format_answer({"v_max": 3.0}, "Slower.")
EPISODES = [
    (3, {"command": "Drive at 3 m/s", "behavior": "refvel", "target_speed": 3.0}, [GOOD, "garbage"]),
    (4, {"command": "Keep to the middle", "behavior": "centerline"}, ["new_mpc_params = {'qn': 9.0}", GOOD]),
]


@pytest.fixture(scope="module")
def server():
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    command = [sys.executable, "-m", "racellm_env.openenv", "--port", str(port), "--env-config", json.dumps(ENV)]
    process = subprocess.Popen(command)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 180
        while True:
            try:
                if httpx.get(f"{url}/health", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert process.poll() is None, "the server exited"
            assert time.monotonic() < deadline, "the server did not answer /health within 180 s"
            time.sleep(0.5)
        yield url
    finally:
        process.terminate()
        process.wait(timeout=30)


def in_process(seed: int, options: dict, answers: list[str]) -> list[float]:
    env = gymnasium.make("RaceLLM-v0", **ENV)
    env.reset(seed=seed, options=options)
    rewards = []
    for answer in answers:
        _, reward, done, _, _ = env.step(answer)
        rewards.append(reward)
        if done:
            break
    return rewards


def test_rewards_over_http_equal_the_in_process_envs(server):
    for seed, options, answers in EPISODES:
        results = run_episode(server, answers, seed=seed, **options)
        assert results[0].reward is None and results[0].observation.prompt.count(options["command"]) == 1
        assert [r.reward for r in results[1:]] == in_process(seed, options, answers)
        assert results[-1].done
    garbage = run_episode(server, ["garbage"], seed=3, **EPISODES[0][1])[-1]
    assert garbage.reward == -4.0 and "new_mpc_params" in garbage.observation.info["parse_reason"]


def test_two_sessions_at_once_do_not_share_state(server):
    first, second = (RaceLLMClient(base_url=server).sync() for _ in range(2))
    with first, second:
        clients = (first, second)
        for client, (seed, options, _) in zip(clients, EPISODES, strict=True):
            client.reset(seed=seed, **options)
        rewards = [[], []]
        for turn in range(2):  # the steps of the two episodes interleaved
            for i, (client, (_, _, answers)) in enumerate(zip(clients, EPISODES, strict=True)):
                rewards[i].append(client.step(RaceLLMAction(text=answers[turn])).reward)
        assert first.state().command == EPISODES[0][1]["command"]
    assert rewards == [in_process(*episode) for episode in EPISODES]


def test_bad_input_gets_a_low_reward_and_the_reason_and_the_session_goes_on(server):
    with RaceLLMClient(base_url=server).sync() as client:
        refused = client.step(RaceLLMAction(text=GOOD))
        assert refused.done and refused.reward == -4.0 and "call reset()" in refused.observation.error
        for options in ({"behavior": "flying"}, {"seed": -1}, {"colour": "red"}, {"target_speed": "fast"}):
            refused = client.reset(**options)
            assert refused.done and refused.reward == -4.0 and refused.observation.error.startswith("reset refused")
        assert client.reset(seed=3, **EPISODES[0][1]).observation.prompt  # the session still serves
    with connect(server.replace("http", "ws") + "/ws") as socket_:
        socket_.send(json.dumps({"type": "reset", "data": {"seed": 3, **EPISODES[0][1]}}))
        assert json.loads(socket_.recv())["type"] == "observation"
        socket_.send(json.dumps({"type": "step", "data": {"text": 123}}))  # not text: refused by the schema
        assert json.loads(socket_.recv())["type"] == "error"
        socket_.send(json.dumps({"type": "step", "data": {"text": GOOD}}))
        assert json.loads(socket_.recv())["data"]["reward"] == in_process(3, EPISODES[0][1], [GOOD])[0]
