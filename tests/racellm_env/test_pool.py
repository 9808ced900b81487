"""EnvPool: a worker that dies is replaced and its groups scored again; an answer that keeps killing its
worker is named. (Moved with the pool from bpf_train.rewards.)"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from racellm_env.episodes import env_options, prompt_rows
from racellm_env.pool import EnvPool, SimulationCrash

ENV = {"split": "train", "track": "training_ring", "history_samples": 2, "duration": 1.0}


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
    # 24 prompts x 3 answers: on a quiet machine a call of 4 prompts ended before the kill 0.2 s into it
    groups = groups_of(prompt_rows("mpc", 24, ENV, seed=0))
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
    row = prompt_rows("mpc", 1, ENV, seed=3)[0]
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
            pool.score(groups_of(prompt_rows("mpc", 1, ENV, seed=0), ANSWERS[:1]))
    finally:
        pool.close()


OWNER = """
import time
from racellm_env.pool import EnvPool
pool = EnvPool("RaceLLM-v0", 2, {"split": "train", "track": "training_ring", "duration": 1.0})
pool.score([[(0, {"behavior": "centerline"}, "no answer")], [(1, {"behavior": "smooth"}, "no answer")]])
print(*pool.pids(), flush=True)
time.sleep(600)
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.slow  # the workers build their closed loop (seconds)
def test_workers_end_when_the_process_that_made_the_pool_is_killed():
    owner = subprocess.Popen([sys.executable, "-c", OWNER], stdout=subprocess.PIPE, text=True)
    try:
        workers = [int(pid) for pid in owner.stdout.readline().split()]
        assert len(workers) == 2 and all(map(_alive, workers))
        owner.kill()  # SIGKILL, as the OOM killer: no cleanup runs in the owner
        owner.wait()
        deadline = time.monotonic() + 10
        while any(map(_alive, workers)) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not any(map(_alive, workers))
    finally:
        owner.kill()
