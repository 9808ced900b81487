"""Experiment tracking: a run's evaluation scores go to the trackers of ``RunConfig.report_to``.

The stages' trainers report their own logs (losses, every reward term, learning rate, step times) and the
pruning events to ``report_to`` (:mod:`bpf_train.stages`, :class:`bpf_prune.BPFCallback`). Evaluation comes
after training, so its scores are sent here, through the same transformers integration callbacks, as if an
``eval`` stage had logged them: TensorBoard writes them under ``<run>/eval/runs/``, W&B and trackio into the
process's current run, where the stages' logs went.
"""

from __future__ import annotations

import math
from pathlib import Path

from bpf_train.config import RunConfig


def evaluation_scores(evaluation: dict) -> dict[str, float]:
    """The numbers of an evaluation, nested keys joined by ``/`` and prefixed ``eval_`` (which the trackers
    show as ``eval/...``); lists (per-episode rows) and non-finite values are left out."""
    scores = {}

    def walk(prefix: str, value) -> None:
        if isinstance(value, dict):
            for key, item in value.items():
                walk(f"{prefix}/{key}", item)
        elif isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value):
            scores["eval_" + prefix.lstrip("/")] = float(value)

    walk("", evaluation)
    return scores


def report_evaluation(config: RunConfig, folder: Path, evaluation: dict, step: int) -> None:
    """Send :func:`evaluation_scores` to the trackers of ``config.report_to`` (nothing for ``"none"``)."""
    from transformers import TrainerControl, TrainerState, TrainingArguments
    from transformers.integrations import get_reporting_integration_callbacks

    trackers = [tracker() for tracker in get_reporting_integration_callbacks(config.report_to)]
    if not trackers:
        return
    args = TrainingArguments(output_dir=str(folder / "eval"), report_to=config.report_to)
    state, control = TrainerState(global_step=step), TrainerControl()
    for tracker in trackers:
        tracker.on_train_begin(args, state, control)
        tracker.on_log(args, state, control, logs=evaluation_scores(evaluation))
        tracker.on_train_end(args, state, control)
