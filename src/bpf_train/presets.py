"""Named bundles of :class:`~bpf_train.config.RunConfig` settings: ``bpf-train run --preset NAME``.

Each preset is a flat mapping of RunConfig's YAML keys (the pruning fields as ``prune_*``) over the field
defaults; a YAML file and flags given with it override it (:func:`bpf_train.config.resolve`). Printing one
gives a YAML file to start from: ``python -c "import yaml; from bpf_train.presets import PRESETS;
print(yaml.safe_dump(PRESETS['cpu-quick']))"``. Why each holds what it holds: docs/training.md, "Presets".
"""

from __future__ import annotations

from typing import Any

PAPER: dict[str, Any] = {"prune_attention": "kv_groups", "prune_allocation": "uniform"}
"""The seed paper's setup: the field defaults, pruning whole KV groups and MLP channels, the same fraction in
every layer, as LLM-Pruner does."""

CPU_QUICK: dict[str, Any] = {
    "sft_steps": 32,
    "sft_batch_size": 4,
    "sft_learning_rate": 1e-4,
    "sft_examples": 128,
    "rl_steps": 8,
    "rl_prompts_per_step": 1,
    "num_generations": 4,
    "max_completion_length": 128,
    "temperature": 0.7,
    "rl_learning_rate": 1e-5,
    "reward_duration": 6.0,
    "calibration_samples": 4,
    "sft_share": 0.9,
    "history_samples": 3,
    "prompt_style": "minimal",
    "graded_form": True,
    "train_track": "grand_tour",
    "micro_batch_size": 4,
    "save_steps": 8,
    "eval_episodes": 2,
    "eval_decision_cases": 16,
}
"""A whole run on a 2-core CPU with the embedded model: the paper's event structure scaled down, BPF-SFT/RL
pruning 90% of its target during SFT."""

CPU_STUDY: dict[str, Any] = {
    **CPU_QUICK,
    "sft_steps": 64,
    "calibration_samples": 16,
    "sft_share": 0.5,
    "rl_steps": 18,
    "recovery_steps": 6,
    "save_steps": 6,
}
"""The schedule study's runs (``benchmarks/study.py``): cpu-quick with two SFT epochs, RL events two steps
apart, and BPF-SFT/RL's target split half and half as in the paper."""

CPU_RL: dict[str, Any] = {
    **CPU_QUICK,
    "teacher": "plausible",
    "sft_steps": 64,
    "max_completion_length": 192,
    "rl_steps": 48,
    "rl_prompts_per_step": 2,
    "num_generations": 8,
    "temperature": 1.0,
    "rl_learning_rate": 2e-5,
    "micro_batch_size": 16,
    "save_steps": 8,
}
"""RL that has something to learn (issue 41): SFT (two epochs) on the ``plausible`` teacher's varied, mis-sized
answers, whose own AvgImprove is far below the search teacher's, then longer GRPO with groups that can
disagree: two prompts x 8 completions per step, sampled at temperature 1.0, a larger learning rate, room for
the longer answers; the step's 16 completions train in one pass, so that each prompt runs once
(:func:`bpf_train.speedups.generation.share_prompt_forward`)."""

PRESETS: dict[str, dict[str, Any]] = {
    "paper": PAPER,
    "cpu-quick": CPU_QUICK,
    "cpu-study": CPU_STUDY,
    "cpu-rl": CPU_RL,
}
"""Preset name -> settings; the names are ``--preset``'s choices."""
