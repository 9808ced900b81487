"""A calibration batch and a next-token loss closure for Taylor scoring (SFT stage, post-training)."""

from __future__ import annotations

from collections.abc import Sequence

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
