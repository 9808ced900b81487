"""GRPO rewards from the Gymnasium envs, computed in worker processes.

:class:`EnvRewards` is :class:`racellm_env.pool.RewardFunctions` (one TRL reward function per env term, the
completions of one prompt scored by one env worker, a dead worker replaced and its groups scored again by
:class:`racellm_env.pool.EnvPool`) plus what training and pruning read back.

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
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from bpf_prune import rollout_nll
from racellm_env.pool import EnvPool, RewardFunctions, SimulationCrash

__all__ = ["ROLLOUTS", "ZERO_STD", "EnvPool", "EnvRewards", "SimulationCrash", "best_of_groups"]
"""(``EnvPool`` and ``SimulationCrash`` live in :mod:`racellm_env.pool`; named here for the code that
imported them from this module.)"""
ROLLOUTS = "rollouts.json"
"""File of a checkpoint holding the recent scored batches."""
ZERO_STD = "groups/frac_reward_zero_std"
"""Log key of the share of a GRPO step's groups whose rewards are all equal (:meth:`EnvRewards.pop_spread`)."""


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


class EnvRewards(RewardFunctions):
    """TRL reward functions of one module (:class:`racellm_env.pool.RewardFunctions`, on an env worker pool
    that replaces dead workers) that also keep what training and pruning read back: ``recent``, the last
    ``keep`` scored batches, oldest first (each: prompts, completions and per-completion env results), and
    the within-group spread of the rewards (:meth:`pop_spread`).
    """

    def __init__(self, module: str, workers: int = 2, keep: int = 1, **env_config):
        super().__init__(module, workers, **env_config)
        self.recent: deque[dict] = deque(maxlen=keep)
        self._spreads: list[dict[str, float]] = []

    def scored(self, batch: dict, groups: list[list[int]]) -> None:
        self.recent.append(batch)
        for members in groups:
            self._spreads.append(_spread([batch["results"][i] for i in members], self.terms))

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

