"""Loss closures for Taylor scoring: a calibration batch with its next-token loss (SFT stage, post-training),
and the reward-weighted likelihood of rollouts (RL stage)."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import torch
from torch import nn
from torch.nn import functional as F

from .importance import LossFn


def calibration_batch(tokenizer, texts: Sequence[str], num_samples: int = 8, seq_len: int = 128) -> dict:
    """``num_samples`` windows of ``seq_len`` tokens cut from the texts joined by EOS (LLM-Pruner style).

    Returns ``{"input_ids", "attention_mask"}`` of shape ``(num_samples, seq_len)``, no padding.
    """
    if num_samples < 1 or seq_len < 2:
        raise ValueError(
            f"num_samples={num_samples}, seq_len={seq_len}: need num_samples >= 1 and seq_len >= 2"
        )
    separator = [tokenizer.eos_token_id] if tokenizer.eos_token_id is not None else []
    ids: list[int] = []
    for text in texts:
        ids += tokenizer(text, add_special_tokens=False)["input_ids"] + separator
    needed = num_samples * seq_len
    if len(ids) < needed:
        raise ValueError(
            f"the calibration texts give {len(ids)} tokens, fewer than num_samples x seq_len = {needed}: "
            "pass more text or ask for fewer/shorter samples"
        )
    input_ids = torch.tensor(ids[:needed]).view(num_samples, seq_len)
    return {"input_ids": input_ids, "attention_mask": torch.ones_like(input_ids)}


def next_token_loss(batch: dict) -> LossFn:
    """A closure ``loss_fn(model)``: per-sample mean next-token cross-entropy on ``batch``.

    ``batch`` holds ``input_ids`` and optionally ``attention_mask`` (padding is ignored) and ``labels``
    (-100 = ignored; defaults to the input ids). It is moved to the model's device at each call.
    """

    def loss_fn(model: nn.Module) -> torch.Tensor:
        device = next(model.parameters()).device
        input_ids = batch["input_ids"].to(device)
        mask = batch.get("attention_mask")
        mask = torch.ones_like(input_ids) if mask is None else mask.to(device)
        labels = batch.get("labels")
        labels = input_ids.masked_fill(mask == 0, -100) if labels is None else labels.to(device)
        logits = model(input_ids=input_ids, attention_mask=mask).logits.float()
        # position t predicts token t + 1; the last position predicts nothing (no copy of the logits is made)
        targets = torch.cat([labels[:, 1:], torch.full_like(labels[:, :1], -100)], dim=1)
        losses = F.cross_entropy(
            logits.view(-1, logits.shape[-1]), targets.reshape(-1), ignore_index=-100, reduction="none"
        ).view(targets.shape)
        counted = (targets != -100).sum(dim=1).clamp(min=1)
        return losses.sum(dim=1) / counted

    return loss_fn


def next_token_losses(batch: dict, micro_batch: int) -> list[LossFn]:
    """:func:`next_token_loss` of ``batch`` in parts of ``micro_batch`` rows, scored one part at a time.

    The scores are those of the whole batch (the loss is the mean over all rows either way); the forward
    pass's activations and logits shrink to one part's, and the scored weights' gradients are accumulated
    instead (on SmolLM2-135M at 8 x 128 tokens, ``micro_batch=1`` brings the first prune's peak extra memory
    from 1764 to 538 MiB; ``python benchmarks/bench_prune.py memory``).
    """
    rows = batch["input_ids"].shape[0]
    if micro_batch < 1:
        raise ValueError(f"micro_batch={micro_batch}: need at least one row per part")
    return [
        next_token_loss({key: value[start : start + micro_batch] for key, value in batch.items()})
        for start in range(0, rows, micro_batch)
    ]


ROLLOUT_KEYS = ("prompt_ids", "completion_ids", "weights")


def rollout_nll(rollouts: Mapping | Callable[[], Mapping]) -> LossFn:
    """A closure ``loss_fn(model)``: the reward-weighted NLL of the completion tokens of RL rollouts.

    ``rollouts`` is a mapping read at every call (so it can be updated in place as training goes on), or a
    function returning one, with ``prompt_ids`` and ``completion_ids`` (one sequence of token ids per rollout,
    lists or 1-D tensors) and ``weights`` (one reward or advantage per rollout). Weights are shifted to be
    positive and normalised, ``(w - min(w) + 1e-3) / sum``, so the best rollouts count most and a batch of
    equal weights scores by the plain likelihood. A rollout's NLL is the mean over its completion tokens (an
    empty completion counts nothing). Returns one loss per rollout; their mean is the weighted NLL.
    """

    def loss_fn(model: nn.Module) -> torch.Tensor:
        batch = rollouts() if callable(rollouts) else rollouts
        missing = [key for key in ROLLOUT_KEYS if key not in batch]
        if missing:
            raise ValueError(
                f"rollouts lack {missing}: an RL pruning event needs {list(ROLLOUT_KEYS)} of at least one scored "
                "generation (record them when rewards are computed)"
            )
        prompts = [torch.as_tensor(ids, dtype=torch.long).reshape(-1) for ids in batch["prompt_ids"]]
        completions = [torch.as_tensor(ids, dtype=torch.long).reshape(-1) for ids in batch["completion_ids"]]
        weights = torch.as_tensor(batch["weights"], dtype=torch.float32).reshape(-1)
        count = len(prompts)
        if not count or len(completions) != count or len(weights) != count:
            raise ValueError(
                f"rollouts: {count} prompt_ids, {len(completions)} completion_ids and {len(weights)} weights; "
                "need one of each per rollout, at least one rollout"
            )
        if not torch.isfinite(weights).all():
            raise ValueError(f"rollouts: weights must be finite, got {weights.tolist()}")
        weights = weights - weights.min() + 1e-3
        weights = weights / weights.sum()
        # Left padding puts every completion at the end, so only the completion positions need logits.
        width = max(len(p) + len(c) for p, c in zip(prompts, completions, strict=True))
        keep = max(len(c) for c in completions) + 1
        input_ids = torch.zeros(count, width, dtype=torch.long)
        mask = torch.zeros(count, width, dtype=torch.long)
        labels = torch.full((count, width), -100)
        for row, (prompt, completion) in enumerate(zip(prompts, completions, strict=True)):
            length = len(prompt) + len(completion)
            input_ids[row, width - length :] = torch.cat([prompt, completion])
            mask[row, width - length :] = 1
            labels[row, width - len(completion) :] = completion
        device = next(model.parameters()).device
        mask = mask.to(device)
        positions = (mask.cumsum(dim=1) - 1).clamp(min=0)
        output = model(
            input_ids=input_ids.to(device), attention_mask=mask, position_ids=positions, logits_to_keep=keep
        )
        targets = labels[:, width - keep + 1 :].to(device)
        losses = F.cross_entropy(
            output.logits[:, :-1].float().transpose(1, 2), targets, ignore_index=-100, reduction="none"
        )
        nll = losses.sum(dim=1) / (targets != -100).sum(dim=1).clamp(min=1)
        return nll * weights.to(device) * count

    return loss_fn
