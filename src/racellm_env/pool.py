"""Scoring completions with the text envs in worker processes: the reward side of any LLM trainer.

A completion is scored by resetting the env with the seed and options of its prompt's row (the same
observation the model saw, see :mod:`racellm_env.episodes`) and stepping it with the completion's text. All
completions of one prompt go to one worker, so the default-parameter run they are compared with is simulated
once. Each reward term of the env is one reward function with TRL's signature, so a trainer logs every term;
the env is stepped once per completion and the terms are shared between the functions.
"""

from __future__ import annotations

import math
import multiprocessing
from collections import defaultdict
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor

import gymnasium

from racellm_env.episodes import ROW_KEYS, TERMS, env_id, env_options

_worker_env = None


def _start_worker(env_id_: str, env_config: dict) -> None:
    global _worker_env
    import racellm_env  # noqa: F401  (registers the envs in the worker)

    _worker_env = gymnasium.make(env_id_, **env_config)


def _score_group(jobs: list[tuple[int, dict, str]]) -> list[dict]:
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


def completion_text(completion) -> str:
    """The text of a TRL completion (a string, or a conversational list of messages)."""
    if isinstance(completion, str):
        return completion
    return "".join(message.get("content") or "" for message in completion)


class EnvPool:
    """Reward functions of one module (``"mpc"`` or ``"decision"``), backed by ``workers`` env processes.

    ``functions`` are the reward functions, one per term of :data:`racellm_env.episodes.TERMS` (each named
    after its term): ``f(prompts, completions, env_seed, command, behavior, target_speed, **kwargs) ->
    list[float]``, the columns of :func:`racellm_env.episodes.prompt_rows` arriving as keywords, as TRL
    passes dataset columns. ``env_config`` configures the env (``gymnasium.make`` keywords); it must be the
    configuration the prompts were made with. Call :meth:`close` when done.
    """

    def __init__(self, module: str, workers: int = 2, **env_config):
        env_id_ = env_id(module)
        self.module, self.terms = module, TERMS[module]
        # forkserver where there is one: workers fork from a server that imported only this module, not from
        # the trainer. A worker forked from the trainer keeps the trainer's memory at the fork (model, optimizer,
        # activations: ~4.5 GB each on the embedded model) as the trainer rewrites it; two runs side by side
        # with fork ran out of 24 GB.
        forkserver = "forkserver" in multiprocessing.get_all_start_methods()
        context = multiprocessing.get_context("forkserver" if forkserver else "spawn")
        if forkserver:
            context.set_forkserver_preload([__name__, "racellm_env"])  # before the server starts; then no-op
        self.pool = ProcessPoolExecutor(
            workers, mp_context=context, initializer=_start_worker, initargs=(env_id_, env_config)
        )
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
        columns = dict(zip(ROW_KEYS[1:], (command, behavior, target_speed), strict=True))
        futures = {
            seed: self.pool.submit(
                _score_group,
                [(seed, env_options({k: v[i] for k, v in columns.items()}), texts[i]) for i in members],
            )
            for seed, members in groups.items()
        }
        results: list[dict] = [{}] * len(texts)
        for seed, members in groups.items():
            for i, result in zip(members, futures[seed].result(), strict=True):
                results[i] = result
        self._key, self._results = key, results
        self.scored({"prompts": list(prompts), "completions": texts, "results": results}, list(groups.values()))
        return results

    def scored(self, batch: dict, groups: list[list[int]]) -> None:
        """Called once per newly scored batch (``prompts``, ``completions``, ``results``) with the indices of
        each prompt's group; does nothing here (a subclass keeps what it needs)."""

    def close(self) -> None:
        self.pool.shutdown(cancel_futures=True)

