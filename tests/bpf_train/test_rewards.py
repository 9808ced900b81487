"""EnvRewards: the recent scored batches that RL-stage pruning events score importance on (the best
completion of each prompt group); EnvPool: a worker that dies is replaced and its groups scored again."""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import pytest
import torch
from transformers import AutoModelForCausalLM, AutoTokenizer

from bpf_prune import rollout_nll
from bpf_train import data
from bpf_train.data import env_options
from bpf_train.rewards import EnvPool, EnvRewards, SimulationCrash

ENV = {"split": "train", "track": "training_ring", "history_samples": 2, "duration": 1.0}


def score(rewards: EnvRewards, row: dict, completions: list[str]) -> None:
    keys = ("env_seed", "command", "behavior", "target_speed")
    rewards.score(
        [row["prompt"]] * len(completions), completions, **{k: [row[k]] * len(completions) for k in keys}
    )


ANSWERS = ("{'v_max': 2.0}", "{'a_max': 5.0, 'qv': 3.0}", "no answer")


def groups_of(rows: list[dict], answers=ANSWERS) -> list[list[tuple]]:
    """One group per prompt row: its answers with the row's reset seed and options."""
    keys = ("command", "behavior", "target_speed")
    return [[(row["env_seed"], env_options({k: row[k] for k in keys}), text) for text in answers] for row in rows]


def kill_workers(pool: EnvPool, count: int, after: float = 0.0) -> tuple[threading.Thread, list[float]]:
    """A thread that SIGKILLs the first ``count`` worker processes it sees ``after`` seconds, as the OOM
    killer would; returns it and the times of the kills."""
    killed, times = set(), []

    def watch():
        time.sleep(after)
        while len(killed) < count:
            for pid in set(pool.pids()) - killed:
                os.kill(pid, signal.SIGKILL)
                killed.add(pid)
                times.append(time.perf_counter())
                break
            time.sleep(0.001)

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread, times


@pytest.mark.slow  # each fresh worker builds its closed loop again (seconds)
def test_a_killed_worker_is_replaced_and_the_scores_are_those_of_an_undisturbed_call():
    groups = groups_of(data.rl_prompts("mpc", 4, ENV, seed=0))
    pool = EnvPool("RaceLLM-v0", 2, ENV)
    try:
        undisturbed = json.dumps(pool.score(groups))
        # One worker killed while the call is scoring (the workers are warm now, so the call lasts about as
        # long as its simulations): the executor breaks, a fresh one scores the lost groups again.
        started = time.perf_counter()
        thread, kills = kill_workers(pool, 1, after=0.2)
        assert json.dumps(pool.score(groups)) == undisturbed
        finished = time.perf_counter()
        thread.join()
        assert started < kills[0] < finished and pool.restarts == 1
        # One killed between calls (while the trainer generates): the next call starts a fresh executor.
        victim = pool.pids()[0]
        os.kill(victim, signal.SIGKILL)
        assert json.dumps(pool.score(groups)) == undisturbed
        assert pool.restarts == 2 and victim not in pool.pids()
    finally:
        pool.close()


def test_an_answer_that_kills_its_worker_three_times_stops_naming_its_prompt_seed_and_text():
    row = data.rl_prompts("mpc", 1, ENV, seed=3)[0]
    group = groups_of([row], ANSWERS[:1])
    pool = EnvPool("RaceLLM-v0", 1, ENV)
    try:
        thread, _ = kill_workers(pool, 3)  # twice side by side, then alone
        with pytest.raises(SimulationCrash, match="3 times in a row") as crash:
            pool.score(group, ["Drive calmly on the ring"])
        thread.join()
        message = str(crash.value)
        assert "prompt: 'Drive calmly on the ring'" in message and f"seed: {row['env_seed']}," in message
        assert f"answer: {ANSWERS[0]!r}" in message
        # The pool still works: the same answer, no longer killed, scores as on a fresh pool.
        scored = pool.score(group)
    finally:
        pool.close()
    fresh = EnvPool("RaceLLM-v0", 1, ENV)
    try:
        assert json.dumps(scored) == json.dumps(fresh.score(group))
    finally:
        fresh.close()


def test_workers_that_cannot_start_are_named_as_such_not_blamed_on_an_answer():
    pool = EnvPool("RaceLLM-v0", 1, {**ENV, "track": "no-such-track"})
    try:
        with pytest.raises(SimulationCrash, match=r"die before they score anything.*no-such-track"):
            pool.score(groups_of(data.rl_prompts("mpc", 1, ENV, seed=0), ANSWERS[:1]))
    finally:
        pool.close()


def test_rl_events_score_the_recent_batches_and_a_resume_keeps_them(tmp_path, tiny_model_dir):
    rows = data.rl_prompts("mpc", 3, ENV, seed=0)
    batches = [["{'v_max': 2.0}", "no answer"], ["{'a_max': 5.0}"], ["{'v_min': 1.0}", "{'qv': 3.0}"]]
    rewards = EnvRewards("mpc", 1, 2, **ENV)
    try:
        for row, completions in zip(rows, batches, strict=True):
            score(rewards, row, completions)
        assert [batch["completions"] for batch in rewards.recent] == batches[1:]  # the oldest dropped
        rewards.save_recent(tmp_path)
    finally:
        rewards.close()
    resumed = EnvRewards("mpc", 1, 2, **ENV)
    resumed.load_recent(tmp_path)
    resumed.close()
    assert list(resumed.recent) == list(rewards.recent)

    tokenizer = AutoTokenizer.from_pretrained(tiny_model_dir)
    model = AutoModelForCausalLM.from_pretrained(tiny_model_dir).eval()
    recent = []  # the best completion of each of the two recent groups (the first of equals)
    for row, batch in zip(rows[1:], rewards.recent, strict=True):
        rewards_ = [result["reward"] for result in batch["results"]]
        best = rewards_.index(max(rewards_))
        recent.append((row, batch["completions"][best], batch["results"][best]))
    chat = [tokenizer.apply_chat_template(row["prompt"], tokenize=False, add_generation_prompt=True)
            for row, _, _ in recent]  # fmt: skip
    expected = rollout_nll(
        {
            "prompt_ids": [tokenizer(text, add_special_tokens=False)["input_ids"] for text in chat],
            "completion_ids": [
                tokenizer(text, add_special_tokens=False)["input_ids"] for _, text, _ in recent
            ],
            "weights": [result["reward"] for _, _, result in recent],
        }
    )
    with torch.no_grad():
        torch.testing.assert_close(resumed.rollout_loss(tokenizer)(model), expected(model), rtol=0, atol=0)
