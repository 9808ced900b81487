"""GRPO rewards from the Gymnasium envs, computed in worker processes.

Each reward term of the env (RaceLLM-v0: driving, format, extraction, validity; RaceLLMDecision-v0:
correctness, format) is one TRL reward function, so TRL logs every term; the env is stepped once per
completion and the terms are shared between the functions. A completion is scored by resetting the env
with the seed and options of its prompt's row (the same observation the model saw) and stepping it with
the completion's text. All completions of one prompt go to one worker, so the default-parameter run
they are compared with is simulated once. A worker that dies is replaced and its groups scored again
(:class:`EnvPool`).

:meth:`EnvRewards.rollout_loss` turns the most recent scored batches into the loss that RL-stage pruning
events score importance with: :func:`bpf_prune.rollout_nll`, the reward-weighted negative log-likelihood of
the best completion of every prompt group in them. Several batches, because one batch can be one prompt's
group: scored on one command alone, an event keeps the channels that command needs and cuts those of the
others; one completion per group, so that an event's backward pass holds as many sequences as an SFT-stage
one (``calibration_samples``) rather than ``num_generations`` times more. The batches are kept
with every checkpoint (:meth:`EnvRewards.save_recent`), so a run resumed right before an event, or right
before the post-training prune, scores with the rollouts it would have had.
"""

from __future__ import annotations

import json
import math
import multiprocessing
from collections import defaultdict, deque
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import gymnasium
import numpy as np
import torch

from bpf_prune import rollout_nll
from bpf_train.data import env_options

ENV_IDS = {"mpc": "RaceLLM-v0", "decision": "RaceLLMDecision-v0"}
ROLLOUTS = "rollouts.json"
"""File of a checkpoint holding the recent scored batches."""
ZERO_STD = "groups/frac_reward_zero_std"
"""Log key of the share of a GRPO step's groups whose rewards are all equal (:meth:`EnvRewards.pop_spread`)."""
TERMS = {"mpc": ("driving", "format", "extraction", "validity"), "decision": ("correctness", "format")}

_worker_env = None

Job = tuple[int, dict, str]
"""One answer to score: the env's reset seed and options (those of the answer's prompt) and the answer."""


def _start_worker(env_id: str, env_config: dict) -> None:
    global _worker_env
    import racellm_env  # noqa: F401  (registers the envs in the worker)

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
    Depends on gymnasium and the env package only.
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
        start = (self.env_id, self.env_config)
        return ProcessPoolExecutor(self.workers, mp_context=context, initializer=_start_worker, initargs=start)

    def _restart(self) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)  # a broken executor has ended its workers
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
        self._executor.shutdown(cancel_futures=True)


def _spread(results: list[dict], terms: tuple[str, ...]) -> dict[str, float]:
    """Standard deviation of each term and of the reward within one prompt's group of completions."""
    columns = {term: [r["terms"][term] for r in results] for term in terms}
    columns["reward"] = [r["reward"] for r in results]
    return {name: float(np.std(values)) for name, values in columns.items()}


def best_of_groups(batch: dict) -> list[int]:
    """Index of the highest-reward completion of each prompt in a scored batch (the first of equals), in
    the order the prompts first appear."""
    best: dict[str, int] = {}
    for index, (prompt, result) in enumerate(zip(batch["prompts"], batch["results"], strict=True)):
        key = json.dumps(prompt)
        if key not in best or result["reward"] > batch["results"][best[key]]["reward"]:
            best[key] = index
    return list(best.values())


def completion_text(completion) -> str:
    """The text of a TRL completion (a string, or a conversational list of messages)."""
    if isinstance(completion, str):
        return completion
    return "".join(message.get("content", "") for message in completion)


class EnvRewards:
    """TRL reward functions of one module, backed by an :class:`EnvPool` of env worker processes.

    ``functions`` are the reward functions (one per term, named ``<term>``); ``recent`` holds the last
    ``keep`` scored batches, oldest first (each: prompts, completions and per-completion env results).
    """

    def __init__(self, module: str, workers: int = 2, keep: int = 1, **env_config):
        if module not in ENV_IDS:
            raise ValueError(f"unknown module {module!r}; choose one of {', '.join(ENV_IDS)}")
        self.module, self.terms = module, TERMS[module]
        self.pool = EnvPool(ENV_IDS[module], workers, env_config)
        self.recent: deque[dict] = deque(maxlen=keep)
        self._key = None
        self._spreads: list[dict[str, float]] = []
        self.functions = [self._term_function(term) for term in self.terms]

    def _term_function(self, term: str) -> Callable:
        def reward(prompts, completions, **kwargs):
            return [entry["terms"][term] for entry in self.score(prompts, completions, **kwargs)]

        reward.__name__ = term
        return reward

    def score(self, prompts, completions, env_seed, command, behavior, target_speed, **_) -> list[dict]:
        """Env results of every completion (computed once per batch, whatever term is asked first)."""
        texts = [completion_text(c) for c in completions]
        key = (tuple(texts), tuple(env_seed))
        if key != self._key:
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
            self._key = key
            self.recent.append({"prompts": list(prompts), "completions": texts, "results": results})
            for members in groups.values():
                self._spreads.append(_spread([results[i] for i in members], self.terms))
        return self.recent[-1]["results"]

    def pop_spread(self) -> dict[str, float]:
        """Mean within-group standard deviation of each reward term and of the reward over the groups
        scored since the last call (``spread/<term>``, ``spread/reward``); what GRPO's group-relative
        advantage has to learn from (all zero: the groups teach nothing). Also the share of those groups whose
        rewards are all equal (:data:`ZERO_STD`), counted on the groups as generated: TRL's
        ``frac_reward_zero_std`` is the batch's under ``scale_rewards='batch'`` and would count what a
        resampling of groups keeps."""
        spreads, self._spreads = self._spreads, []
        if not spreads:
            return {}
        zero = float(np.mean([np.isclose(s["reward"], 0.0, atol=1e-8) for s in spreads]))
        return {
            **{f"spread/{name}": float(np.mean([s[name] for s in spreads])) for name in spreads[0]},
            ZERO_STD: zero,
        }

    def save_recent(self, folder: Path) -> None:
        """Write the recent scored batches to ``folder/rollouts.json`` (nothing when none was scored)."""
        if self.recent:
            (folder / ROLLOUTS).write_text(json.dumps(list(self.recent)))

    def load_recent(self, folder: Path) -> None:
        """Restore the batches :meth:`save_recent` wrote to ``folder``, if it did (a file holding one
        batch, as written before batches were kept, counts as one)."""
        if (folder / ROLLOUTS).is_file():
            saved = json.loads((folder / ROLLOUTS).read_text())
            self.recent.extend(saved if isinstance(saved, list) else [saved])

    def rollout_loss(self, tokenizer) -> Callable[[torch.nn.Module], torch.Tensor]:
        """Importance loss of RL-stage pruning events: :func:`bpf_prune.rollout_nll` of the best completion
        of each prompt group in the recent batches (the first of equals), weighted by its reward."""

        def rollouts() -> dict:
            if not self.recent:
                raise RuntimeError(
                    "no batch has been scored yet: RL pruning events need one generation first (a run "
                    f"resumed from a checkpoint without {ROLLOUTS} has none until it generates)"
                )
            best = [best_of_groups(batch) for batch in self.recent]
            chosen = [(batch, i) for batch, indices in zip(self.recent, best, strict=True) for i in indices]
            prompts = [
                tokenizer.apply_chat_template(batch["prompts"][i], tokenize=False, add_generation_prompt=True)
                for batch, i in chosen
            ]
            return {
                "prompt_ids": [tokenizer(text, add_special_tokens=False)["input_ids"] for text in prompts],
                "completion_ids": [
                    tokenizer(batch["completions"][i], add_special_tokens=False)["input_ids"]
                    or [tokenizer.eos_token_id]
                    for batch, i in chosen
                ],
                "weights": [batch["results"][i]["reward"] for batch, i in chosen],
            }

        return rollout_nll(rollouts)

    def close(self) -> None:
        self.pool.close()
