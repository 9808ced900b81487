"""GRPO that reads each prompt once: in generation, and in the policy's forward and backward pass.

TRL's ``GRPOTrainer`` repeats every prompt ``num_generations`` times, hands the batch to the model's
``generate``, which runs the prompt through the model for every copy, and then trains on the same batch,
prompt rows and all. :func:`share_prompt_prefill` wraps ``generate``: identical rows of the batch are run
through the model once, the key/value cache of their prompt (all but its last token) is copied to every row,
and generation continues from it. :func:`share_prompt_forward` does the same for the training pass (and for
the old policy's log-probabilities that ``num_iterations`` > 1 scores without gradients): a batch whose rows
begin alike (a group's prompt) runs that prefix once and the rest of every row on top of its cache, so the
prompt's part, and its gradient, is computed once instead of once per completion. Both are
exact: what is sampled is unchanged, and the log-probabilities and gradients agree with the plain pass to
float rounding (tests/bpf_train/speedups/test_generation.py).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import torch
from transformers.modeling_outputs import BaseModelOutputWithPast


def _cache_key(output) -> str:
    """The name of a model output's key/value cache: ``cache`` in transformers 5, ``past_key_values`` in 4."""
    return "cache" if "cache" in output else "past_key_values"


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
        name = _cache_key(out)
        out[name].batch_select_indices(index)
        return generate(**kwargs, **{name: out[name]})

    return wrapper


def _prefix_lengths(input_ids: torch.Tensor, attention_mask: torch.Tensor) -> torch.Tensor:
    """``rows x rows``: how many leading tokens (ids and mask) each pair of rows has in common."""
    same = (input_ids[:, None] == input_ids[None]) & (attention_mask[:, None] == attention_mask[None])
    return same.long().cumprod(-1).sum(-1)


def _cost(prefix: int, rows: int, width: int) -> int:
    """Token positions a pass computes when ``rows`` rows of ``width`` run a ``prefix`` once (0: plainly)."""
    return prefix + rows * (width - prefix) if prefix >= 2 else rows * width


def _groups(input_ids: torch.Tensor, attention_mask: torch.Tensor) -> list[tuple[torch.Tensor, int]]:
    """The rows to run together, each set with the prefix it shares (fewer than 2: run plainly).

    Either the whole batch on the prefix all its rows share, or, where that computes fewer positions, the
    rows split by the longer prefixes they share (a GRPO batch whose rows come from several prompts: each
    prompt runs once). Sharing more than the batch-wide prefix is an equivalence (a common prefix of ``a``
    and ``b`` and of ``b`` and ``c``, both longer than it, is one of ``a`` and ``c``), so the sets are
    well defined. At least one token of every row runs on its own.
    """
    rows, width = input_ids.shape
    common = _prefix_lengths(input_ids, attention_mask).clamp(max=width - 1)
    floor = int(common.min())
    whole = [(torch.arange(rows, device=input_ids.device), floor)]
    groups, left = [], torch.ones(rows, dtype=torch.bool, device=input_ids.device)
    while left.any():
        first = int(left.nonzero()[0])
        members = (common[first] > floor) & left
        members[first] = True
        left &= ~members
        index = members.nonzero().squeeze(1)
        groups.append((index, int(common[index][:, index].min()) if len(index) > 1 else 0))
    if sum(_cost(prefix, len(index), width) for index, prefix in groups) < _cost(floor, rows, width):
        return groups
    return whole


def share_prompt_forward(backbone: torch.nn.Module) -> Callable[[], None]:
    """Make ``backbone`` (the decoder under the LM head: ``model.base_model``) run the prefixes the rows of a
    training batch share once; returns the function that undoes it.

    Applies to calls of ``backbone(input_ids=..., attention_mask=...)`` without a cache, with gradients (TRL's
    GRPO loss) or without (the old policy's log-probabilities, which TRL scores when ``num_iterations`` > 1);
    anything else, and a batch whose rows share fewer than two tokens, goes straight through. Rows that share
    a prefix (every row: the chat template; a group's rows: their prompt, see :func:`_groups`) run it once,
    for one row with a cache; the cache is copied to each of them (a differentiable index), and the rest of
    the rows run on top of it with the positions the plain pass gives them.
    """
    forward, previous = backbone.forward, vars(backbone).get("forward")

    def run(input_ids, attention_mask, shared, **kwargs):
        if shared < 2:
            return forward(input_ids=input_ids, attention_mask=attention_mask, **kwargs).last_hidden_state
        head = forward(
            input_ids=input_ids[:1, :shared], attention_mask=attention_mask[:1, :shared], use_cache=True
        )
        name = _cache_key(head)
        cache = head[name]
        cache.batch_select_indices(torch.zeros(len(input_ids), dtype=torch.long, device=input_ids.device))
        tail = forward(
            input_ids=input_ids[:, shared:], attention_mask=attention_mask, use_cache=True, **{name: cache}
        )
        return torch.cat([head.last_hidden_state.expand(len(input_ids), -1, -1), tail.last_hidden_state], 1)

    @functools.wraps(forward)
    def wrapper(*args, input_ids=None, attention_mask=None, **kwargs):
        given = {key for key, value in kwargs.items() if value is not None}
        plain = (
            args
            or input_ids is None
            or attention_mask is None
            or len(input_ids) < 2
            or kwargs.get("use_cache")
            or not given <= {"use_cache"}
            or getattr(backbone, "gradient_checkpointing", False)
        )
        groups = [] if plain else _groups(input_ids, attention_mask)
        if all(shared < 2 for _, shared in groups):
            return forward(*args, input_ids=input_ids, attention_mask=attention_mask, **kwargs)
        parts = [run(input_ids[index], attention_mask[index], shared, **kwargs) for index, shared in groups]
        order = torch.cat([index for index, _ in groups])
        hidden = torch.cat(parts)[torch.argsort(order)] if len(groups) > 1 else parts[0]
        return BaseModelOutputWithPast(last_hidden_state=hidden)

    def undo() -> None:
        if previous is None:
            vars(backbone).pop("forward", None)
        else:
            backbone.forward = previous

    backbone.forward = wrapper
    return undo
