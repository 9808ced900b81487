"""Carry optimizer state through surgery, in place.

Surgery keeps every parameter object (only its data shrinks), so the optimizer's ``param_groups``, the LR
scheduler that wraps it and the trainer that holds both stay valid: only the per-parameter state must shrink
with the weights. Every state tensor shaped like the parameter before the cut (Adam/AdamW ``exp_avg``,
``exp_avg_sq``, ``max_exp_avg_sq``; SGD ``momentum_buffer``; RMSprop, Adagrad, ...) gets the same
``index_select``; scalars such as Adam's ``step`` are kept. This works unchanged for HF Trainer, TRL and plain
loops (callbacks receive the optimizer but not the trainer). State of any other shape (e.g. Adafactor's
factored moments) cannot be carried and raises an error naming it.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch

from .surgery import Cut


def unwrap_optimizer(optimizer: torch.optim.Optimizer) -> torch.optim.Optimizer:
    """The innermost torch optimizer (accelerate's ``AcceleratedOptimizer`` wraps one as ``.optimizer``)."""
    while isinstance(getattr(optimizer, "optimizer", None), torch.optim.Optimizer):
        optimizer = optimizer.optimizer
    return optimizer


def carry_state(optimizer: torch.optim.Optimizer, cuts: Iterable[Cut]) -> None:
    """Slice the optimizer state of every cut parameter to its kept entries."""
    state = unwrap_optimizer(optimizer).state
    for cut in cuts:
        entry = state.get(cut.param)
        if not entry:
            continue
        for key, value in entry.items():
            if not torch.is_tensor(value) or value.ndim == 0:
                continue
            if value.shape != cut.old_shape:
                raise ValueError(
                    f"{type(unwrap_optimizer(optimizer)).__name__} state '{key}' has shape {tuple(value.shape)}, "
                    f"not the parameter's {tuple(cut.old_shape)}: this optimizer's state cannot be carried "
                    "through pruning (use Adam/AdamW, SGD or another optimizer with per-element state)"
                )
            entry[key] = value.index_select(cut.axis, cut.index.to(value.device))
