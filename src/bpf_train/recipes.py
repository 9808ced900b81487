"""The paper's arms as data: which stages a recipe runs and which pruning schedule it follows.

=============  ======================================================================  ==================
recipe         what happens                                                            stages
=============  ======================================================================  ==================
dense          SFT, then RL; no pruning                                                sft, rl
ptp            SFT, RL, then prune to the target once (post-training pruning)          sft, rl
ptp+r          as ptp, then ``recovery`` more RL steps on the pruned model             sft, rl, recovery
sft-stage      prune to the target halfway through SFT, then RL                        sft, rl
bpf-rl         SFT, then RL with the target reached over ``rl_prune_events`` events    sft, rl
bpf-sft-rl     ``sft_share`` of the target halfway through SFT, the rest as bpf-rl     sft, rl
=============  ======================================================================  ==================

Event steps follow :mod:`bpf_prune.schedules` (the paper's 100 of 200 SFT steps; RL warm-up 400 of 900
and events every 100 steps), scaled to the run's step budgets.
"""

from __future__ import annotations

from bpf_prune import Schedule, schedules
from bpf_train.config import RunConfig


def schedule(config: RunConfig) -> Schedule | None:
    """The pruning schedule of ``config.recipe`` (None for ``dense``)."""
    target, recipe = config.target, config.recipe
    if recipe == "dense":
        return None
    if recipe in ("ptp", "ptp+r"):
        return schedules.post_training(target)
    if recipe == "sft-stage":
        return schedules.sft_stage(target, sft_steps=config.sft_steps)
    if recipe == "bpf-rl":
        return schedules.bpf_rl(target, rl_steps=config.rl_steps, events=config.rl_prune_events)
    if recipe == "bpf-sft-rl":
        return schedules.bpf_sft_rl(
            target, sft_steps=config.sft_steps, rl_steps=config.rl_steps, sft_share=config.sft_share,
            events=config.rl_prune_events,
        )  # fmt: skip
    raise ValueError(f"unknown recipe {recipe!r}")


def stages(config: RunConfig) -> tuple[str, ...]:
    """The training stages of ``config.recipe``, in order."""
    return ("sft", "rl", "recovery") if config.recipe == "ptp+r" else ("sft", "rl")
