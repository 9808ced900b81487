"""Carry optimizer state through surgery, in place.

Surgery keeps every parameter object (only its data shrinks), so the optimizer's ``param_groups``, the LR
scheduler that wraps it and the trainer that holds both stay valid: only the per-parameter state must shrink
with the weights. Every state tensor shaped like the parameter before the cut (Adam/AdamW ``exp_avg``,
``exp_avg_sq``, ``max_exp_avg_sq``; SGD ``momentum_buffer``; RMSprop, Adagrad, ...) gets the same
``index_select``; scalars such as Adam's ``step`` are kept. This works unchanged for HF Trainer, TRL and plain
loops (callbacks receive the optimizer but not the trainer). State of any other shape (e.g. Adafactor's
factored moments) cannot be carried: :func:`check_carriable` refuses it, naming it, before anything is cut.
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


def check_carriable(optimizer: torch.optim.Optimizer, params: Iterable[torch.nn.Parameter]) -> None:
    """Raise a ``ValueError`` naming the first state tensor of ``params`` that is not shaped like its parameter."""
    inner = unwrap_optimizer(optimizer)
    for param in params:
        for key, value in (inner.state.get(param) or {}).items():
            if torch.is_tensor(value) and value.ndim and value.shape != param.shape:
                raise ValueError(
                    f"{type(inner).__name__} state '{key}' has shape {tuple(value.shape)}, not the parameter's "
                    f"{tuple(param.shape)}: this optimizer's state cannot be carried through pruning (use "
                    "Adam/AdamW, SGD or another optimizer with per-element state); nothing was pruned"
                )


def carry_state(optimizer: torch.optim.Optimizer, cuts: Iterable[Cut]) -> None:
    """Slice the optimizer state of every cut parameter to its kept entries (checked by :func:`check_carriable`
    before the cut)."""
    state = unwrap_optimizer(optimizer).state
    for cut in cuts:
        for key, value in (state.get(cut.param) or {}).items():
            if torch.is_tensor(value) and value.ndim:
                state[cut.param][key] = value.index_select(cut.axis, cut.index.to(value.device))
