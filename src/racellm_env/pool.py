"""Scoring answers with the text envs in worker processes: the reward side of any LLM trainer.

A completion is scored by resetting the env with the seed and options of its prompt's row (the same
observation the model saw, see :mod:`racellm_env.episodes`) and stepping it with the completion's text. All
completions of one prompt go to one worker, so the default-parameter run they are compared with is simulated
once. A worker that dies is replaced and its groups scored again (:class:`EnvPool`).

:class:`RewardFunctions` turns a pool into TRL reward functions: each reward term of the env (RaceLLM-v0:
driving, format, extraction, validity; RaceLLMDecision-v0: correctness, format) is one function, so a trainer
logs every term; the env is stepped once per completion and the terms are shared between the functions.
``bpf_train.rewards.EnvRewards`` builds on it (recent batches, group spread, the rollout loss of pruning).
"""

from __future__ import annotations

import math
import multiprocessing
import os
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

import gymnasium

from racellm_env.episodes import TERMS, env_id, env_options

_worker_env = None

Job = tuple[int, dict, str]
"""One answer to score: the env's reset seed and options (those of the answer's prompt) and the answer."""


OWNER_POLL_SECONDS = 2.0
"""How often a worker checks that the process which started its pool is alive."""


def _exit_with(owner: int) -> None:
    """End this worker once ``owner`` has died. The workers fork from a forkserver, not from the owner, so
    nothing else ends them when the owner is killed (SIGKILL, the OOM killer): they would stay, each holding
    its env and compiled closed loop, for ever."""
    while True:
        time.sleep(OWNER_POLL_SECONDS)
        try:
            os.kill(owner, 0)
        except ProcessLookupError:
            os._exit(0)


def _start_worker(env_id: str, env_config: dict, owner: int) -> None:
    global _worker_env
    import racellm_env  # noqa: F401  (registers the envs in the worker)

    threading.Thread(target=_exit_with, args=(owner,), daemon=True, name="owner-watch").start()
    _worker_env = gymnasium.make(env_id, **env_config)


def _score_group(jobs: list[Job]) -> list[dict]:
    """Reset and step the worker's env once per (seed, options, completion)."""
    results = []
    for seed, options, text in jobs:
        _worker_env.reset(seed=seed, options=options)
        _, reward, _, _, info = _worker_env.step(text)
        results.append(
            {
                "reward": float(reward),
                "terms": dict(info["reward_terms"]),
                "error": info.get("error", math.nan),
                "default_error": info.get("default_error", math.nan),
                "correct": info.get("correct"),
            }
        )
    return results


def _started() -> bool:
    """Whether the worker's env was built (a task that needs no simulation)."""
    return _worker_env is not None


class SimulationCrash(RuntimeError):
    """An answer whose simulation killed its env worker every time it was scored."""


class EnvPool:
    """Env worker processes, one env each, that score groups of jobs (a group: one prompt's answers, scored
    by one worker, so the default-parameter run they are compared with is simulated once).

    A worker that dies (the OOM killer, a crash in compiled MPC code), during a call or between calls, breaks
    the whole executor: :meth:`score` starts a fresh one (``restarts`` counts them) and scores the lost groups
    again. The simulations are deterministic, so the results are those of an undisturbed call. Lost groups are
    scored again side by side ``attempts - 1`` times, then one answer at a time; an answer lost ``attempts``
    times in a row, the last one alone, raises :class:`SimulationCrash` naming its prompt, seed and text.
    Workers end on their own within :data:`OWNER_POLL_SECONDS` of the process that made the pool dying, however
    it died. Depends on gymnasium and the env package only.
    """

    def __init__(self, env_id: str, workers: int = 2, env_config: dict | None = None, attempts: int = 3):
        if attempts < 2:
            raise ValueError(f"attempts={attempts}: at least 2 (one side by side, one alone)")
        self.env_id, self.workers, self.attempts = env_id, workers, attempts
        self.env_config = env_config or {}
        self.restarts = 0
        self._executor = self._start()

    def _start(self) -> ProcessPoolExecutor:
        # forkserver where there is one: workers fork from a server that imported only this module, not from
        # the trainer. A worker forked from the trainer keeps the trainer's memory at the fork (model, optimizer,
        # activations: ~4.5 GB each on the embedded model) as the trainer rewrites it; two runs side by side
        # with fork ran out of 24 GB.
        forkserver = "forkserver" in multiprocessing.get_all_start_methods()
        context = multiprocessing.get_context("forkserver" if forkserver else "spawn")
        if forkserver:
            context.set_forkserver_preload([__name__, "racellm_env"])  # before the server starts; then no-op
        start = (self.env_id, self.env_config, os.getpid())
        return ProcessPoolExecutor(self.workers, mp_context=context, initializer=_start_worker, initargs=start)

    def _stop(self) -> None:
        """Shut the executor down, its workers ended first: a worker killed while it held the call queue's
        lock leaves the others blocked on that lock for ever, and ``shutdown`` would wait on them for ever
        (seen with a worker killed between calls). Env workers keep no state, so ending them loses nothing."""
        for process in list((self._executor._processes or {}).values()):
            process.terminate()
        self._executor.shutdown(wait=True, cancel_futures=True)

    def _restart(self) -> None:
        self._stop()
        self._executor = self._start()
        self.restarts += 1

    def pids(self) -> list[int]:
        """The process ids of the workers started so far (workers start with the first calls)."""
        return list(self._executor._processes or {})

    def _side_by_side(self, groups: list[list[Job]], indices: list[int], results: list) -> list[int]:
        """Score the groups ``indices`` in parallel into ``results``; returns those lost to a dead worker."""
        try:
            futures = {index: self._executor.submit(_score_group, groups[index]) for index in indices}
        except BrokenProcessPool:  # a worker died since the last call
            return indices
        lost = []
        for index, future in futures.items():
            try:
                results[index] = future.result()
            except BrokenProcessPool:
                lost.append(index)
        return lost

    def _alone(self, job: Job, prompt: str) -> dict:
        try:
            return self._executor.submit(_score_group, [job]).result()[0]
        except BrokenProcessPool:
            self._restart()
        try:
            self._executor.submit(_started).result()
        except BrokenProcessPool:
            raise SimulationCrash(
                f"the workers of {self.env_id} die before they score anything (their traceback is above); "
                f"env settings: {self.env_config}"
            ) from None
        seed, options, text = job
        raise SimulationCrash(
            f"an answer killed its env worker {self.attempts} times in a row, the last time scored alone "
            f"(a crash in the simulation, or the OOM killer); the run stops here and resumes from its last "
            f"checkpoint once the cause is gone.\n  prompt: {prompt!r}\n  seed: {seed}, options: {options}\n"
            f"  answer: {text!r}"
        )

    def score(self, groups: list[list[Job]], prompts: list[str] | None = None) -> list[list[dict]]:
        """The env results of every job, group by group; ``prompts`` (one per group) only name a crash."""
        results: list = [None] * len(groups)
        lost = list(range(len(groups)))
        for _ in range(self.attempts - 1):
            lost = self._side_by_side(groups, lost, results)
            if not lost:
                return results
            self._restart()
        for index in lost:  # lost every time side by side: one answer at a time, to find the one that crashes
            prompt = prompts[index] if prompts else ""
            results[index] = [self._alone(job, prompt) for job in groups[index]]
        return results

    def close(self) -> None:
        self._stop()


def completion_text(completion) -> str:
    """The text of a TRL completion (a string, or a conversational list of messages)."""
    if isinstance(completion, str):
        return completion
    return "".join(message.get("content") or "" for message in completion)  # a tool call's is None


class RewardFunctions:
    """TRL reward functions of one module (``"mpc"`` or ``"decision"``), backed by an :class:`EnvPool` of
    ``workers`` env processes.

    ``functions`` are the reward functions, one per term of :data:`racellm_env.episodes.TERMS` (each named
    after its term): ``f(prompts, completions, env_seed, command, behavior, target_speed, **kwargs) ->
    list[float]``, the columns of :func:`racellm_env.episodes.prompt_rows` arriving as keywords, as TRL
    passes dataset columns. ``env_config`` configures the env (``gymnasium.make`` keywords); it must be the
    configuration the prompts were made with. Call :meth:`close` when done.
    """

    def __init__(self, module: str, workers: int = 2, **env_config):
        self.pool = EnvPool(env_id(module), workers, env_config)
        self.module, self.terms = module, TERMS[module]
        self._key = None
        self._results: list[dict] = []
        self.functions = [self._term_function(term) for term in self.terms]

    def _term_function(self, term: str) -> Callable:
        def reward(prompts, completions, **kwargs):
            return [entry["terms"][term] for entry in self.score(prompts, completions, **kwargs)]

        reward.__name__ = term
        return reward

    def score(self, prompts, completions, env_seed, command, behavior, target_speed, **_) -> list[dict]:
        """Env results of every completion (computed once per batch, whatever term is asked first): each
        ``{"reward", "terms", "error", "default_error", "correct"}``."""
        texts = [completion_text(c) for c in completions]
        key = (tuple(texts), tuple(env_seed))
        if key == self._key:
            return self._results
        groups: dict[int, list[int]] = defaultdict(list)
        for i, seed in enumerate(env_seed):
            groups[int(seed)].append(i)
        jobs = [
            [
                (
                    seed,
                    env_options(
                        {"command": command[i], "behavior": behavior[i], "target_speed": target_speed[i]}
                    ),
                    texts[i],
                )
                for i in members
            ]
            for seed, members in groups.items()
        ]
        group_prompts = [completion_text(prompts[members[0]]) for members in groups.values()]
        results: list[dict] = [{}] * len(texts)
        for members, scored in zip(groups.values(), self.pool.score(jobs, group_prompts), strict=True):
            for i, result in zip(members, scored, strict=True):
                results[i] = result
        self._key, self._results = key, results
        self.scored({"prompts": list(prompts), "completions": texts, "results": results}, list(groups.values()))
        return results

    def scored(self, batch: dict, groups: list[list[int]]) -> None:
        """Called once per newly scored batch (``prompts``, ``completions``, ``results``) with the indices of
        each prompt's group; does nothing here (a subclass keeps what it needs)."""

    def close(self) -> None:
        self.pool.close()
