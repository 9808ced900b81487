"""What an arm's RL gain is measured against: the dense arm's SFT model pruned once to the arm's ratio, no RL.

An arm's **RL gain kept** (:func:`gain_kept`) is, per seed, ``(arm - reference(ratio)) / (dense arm -
reference(0))``: of what GRPO adds to the dense SFT model, the share a pruned arm keeps on top of pruning the
SFT model alone. The reference at ratio 0 is the dense SFT model itself. Its cut is the SFT-stage event's: the
run's pruning options and Taylor importance from the next-token loss on the first ``calibration_samples`` SFT
examples (:func:`bpf_train.stages.completion_loss`), removed at once with no step after it.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

from bpf_prune import Pruner, count_parameters
from bpf_train import data
from bpf_train.evaluate import evaluate_decision, evaluate_mpc
from bpf_train.models import load_tokenizer
from bpf_train.run import _versions
from bpf_train.stages import FINAL, completion_loss, load_model
from bpf_train.study.results import score, without_lists, write
from bpf_train.study.settings import Study


def reference_path(study: Study, module: str, ratio: float, seed: int) -> Path:
    """The results file of the reference at ``ratio`` (0: the dense SFT model)."""
    return study.results / f"{study.tag}{module}-sft-pruned-{ratio:g}-s{seed}.json"


def run_reference(study: Study, module: str, ratio: float, seed: int) -> Path | None:
    """Prune the dense arm's SFT model of ``seed`` once to ``ratio`` and evaluate it (or find it done);
    returns its results file, or None (saying what to run) while the dense arm's SFT model is missing."""
    out = reference_path(study, module, ratio, seed)
    if out.is_file():
        print(f"{out.name}: done")
        return out
    config = study.config(module, "dense", 0.0, seed)
    sft = config.folder / "sft" / FINAL
    if not sft.is_dir():
        print(f"{out.name}: needs the dense arm's SFT model ({sft}): run the dense arm of seed {seed} first")
        return None
    model, tokenizer = load_model(sft, config), load_tokenizer(str(sft))
    dense = count_parameters(model)
    report = None
    if ratio > 0:
        examples = data.sft_examples(
            module,
            config.sft_examples,
            config.env_kwargs("train"),
            config.seed,
            config.teacher_budget,
            teacher=config.teacher,
        )  # fmt: skip  (the SFT stage's examples; its events calibrate on the first few)
        loss = completion_loss(tokenizer, examples[: config.calibration_samples], config.max_length)
        options = dataclasses.replace(config.prune, seed=config.seed)  # as the SFT stage's events
        report = Pruner(model.train(), loss, config=options).prune_to(ratio).as_log()
    model.eval()
    evaluation = (
        evaluate_mpc(model, tokenizer, config)
        if module == "mpc"
        else evaluate_decision(model, tokenizer, config)
    )
    write(
        out,
        {
            "kind": "reference",
            "module": module,
            "ratio": ratio,
            "seed": seed,
            "params": count_parameters(model),
            "params_dense": dense,
            "pruning": report,
            "eval": without_lists(evaluation),
            "source": str(sft),
            "config": config.to_dict(),
            "command": " ".join(sys.argv),
            "versions": _versions(),
        },
    )
    print(f"{out.name}: {score(json.loads(out.read_text())):.1f}")
    return out


def gain_kept(arm: float, reference: float, dense_rl: float, dense_sft: float) -> float:
    """``(arm - reference) / (dense_rl - dense_sft)``; NaN when the dense model gained nothing from RL."""
    gain = dense_rl - dense_sft
    return (arm - reference) / gain if gain else float("nan")
