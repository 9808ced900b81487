"""GRPO generation that reads each prompt once: the shared prompt of a group is prefilled once, not once
per completion.

TRL's ``GRPOTrainer`` repeats every prompt ``num_generations`` times and hands the batch to the model's
``generate``, which runs the prompt through the model for every copy. :func:`share_prompt_prefill` wraps
``generate``: identical rows of the batch are run through the model once, the key/value cache of their
prompt (all but its last token) is copied to every row, and generation continues from it. What is
sampled is unchanged; the prefill costs one forward pass per distinct prompt instead of one per completion.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import torch


def share_prompt_prefill(model: torch.nn.Module, generate: Callable) -> Callable:
    """``generate`` (``model``'s generate, or a wrapper of it) made to prefill each distinct prompt once.

    Falls back to the plain call when the batch has no repeated row, when a cache is passed in already,
    or when the call is not ``generate(input_ids=..., attention_mask=..., ...)``.
    """

    @functools.wraps(generate)
    def wrapper(*args, **kwargs):
        input_ids, mask = kwargs.get("input_ids"), kwargs.get("attention_mask")
        if args or input_ids is None or mask is None or input_ids.shape[1] < 2:
            return generate(*args, **kwargs)
        if "cache" in kwargs or "past_key_values" in kwargs:
            return generate(*args, **kwargs)
        rows, index = torch.unique(torch.cat([input_ids, mask], dim=1), dim=0, return_inverse=True)
        if len(rows) == len(input_ids):
            return generate(**kwargs)
        first = torch.zeros(len(rows), dtype=torch.long, device=input_ids.device)
        first.scatter_reduce_(
            0, index, torch.arange(len(index), device=index.device), "amin", include_self=False
        )
        prefix, prefix_mask = input_ids[first, :-1], mask[first, :-1]
        positions = (prefix_mask.long().cumsum(-1) - 1).clamp(min=0)
        with torch.no_grad():
            out = model(input_ids=prefix, attention_mask=prefix_mask, position_ids=positions, use_cache=True)
        name = "cache" if "cache" in out else "past_key_values"  # transformers 5 / 4
        out[name].batch_select_indices(index)
        return generate(**kwargs, **{name: out[name]})

    return wrapper
