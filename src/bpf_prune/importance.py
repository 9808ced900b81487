"""How much it matters: importance scores for coupled groups (structured) or single weights (unstructured).

Criteria (LLM-Pruner's names):

- ``taylor`` with ``param_first`` (default, the seed paper's Eq. 1-2): ``sum |w * dL/dw|`` over the group;
  ``vectorize``: ``|sum w * dL/dw|``; ``param_second``: ``sum |w * F * w|``; ``param_mix``:
  ``sum |w * dL/dw - 0.5 * w * F * w|``, where ``F`` is the diagonal empirical Fisher (mean of per-sample
  squared gradients; the squared batch gradient when ``loss_fn`` returns a scalar).
- ``magnitude``: ``sum |w|``; ``random``: uniform noise from a seeded generator.

The loss is a closure ``loss_fn(model) -> tensor``: a scalar, or a 1-D tensor of per-sample losses whose mean
is the loss (second-order variants then take one backward pass per sample). Gradients come from
``torch.autograd.grad``: ``.grad`` fields and any optimizer are never touched. Scoring runs in eval mode
(no dropout) and restores every module's mode and ``requires_grad`` flag afterwards. For a LoRA layer the score
uses the effective weight ``W + B @ A * scale``; ``dL/dW`` is the same for the base and the effective weight.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from contextlib import contextmanager

import torch
from torch import nn

from .groups import Family, base_linear, lora_adapters

IMPORTANCE = ("taylor", "magnitude", "random")
TAYLOR_VARIANTS = ("param_first", "vectorize", "param_second", "param_mix")

LossFn = Callable[[nn.Module], torch.Tensor]


def effective_weight(module: nn.Module) -> torch.Tensor:
    """The weight a layer applies: the base weight plus every active LoRA delta (detached)."""
    weight = base_linear(module).weight.detach()
    adapters = lora_adapters(module)
    if not adapters or getattr(module, "disable_adapters", False):
        return weight
    active = set(getattr(module, "active_adapters", adapters))
    delta = sum(module.get_delta_weight(name) for name in adapters if name in active)
    return weight + delta.detach() if torch.is_tensor(delta) else weight


@contextmanager
def _scoring_mode(model: nn.Module, tensors: Sequence[torch.Tensor]):
    """Eval mode and ``requires_grad`` on ``tensors`` for the duration; everything restored afterwards."""
    modes = [(module, module.training) for module in model.modules()]
    flags = [(tensor, tensor.requires_grad) for tensor in tensors]
    try:
        model.eval()
        for tensor in tensors:
            tensor.requires_grad_(True)
        with torch.enable_grad():
            yield
    finally:
        for tensor, flag in flags:
            tensor.requires_grad_(flag)
        for module, mode in modes:
            module.training = mode


def _gradients(model: nn.Module, loss_fn: LossFn, tensors: list[torch.Tensor], fisher: bool):
    """``(gradients, fisher diagonals or None)`` of the closure's loss w.r.t. ``tensors``."""
    with _scoring_mode(model, tensors):
        loss = loss_fn(model)
        if not torch.is_tensor(loss) or loss.ndim > 1 or not loss.requires_grad:
            raise TypeError(
                "loss_fn(model) must return a scalar or 1-D tensor of per-sample losses computed from the "
                f"model's forward pass (got {type(loss).__name__} "
                f"{tuple(loss.shape) if torch.is_tensor(loss) else ''})"
            )
        if not torch.isfinite(loss).all():
            raise ValueError(
                f"loss_fn(model) returned a non-finite loss {loss.detach().tolist()}: cannot score"
            )
        if not fisher or loss.ndim == 0 or loss.numel() == 1:
            grads = torch.autograd.grad(loss.mean(), tensors)
            return grads, [g.square() for g in grads] if fisher else None
        count = loss.numel()
        sums = [torch.zeros_like(t) for t in tensors]
        squares = [torch.zeros_like(t) for t in tensors]
        for index in range(count):
            sample = torch.autograd.grad(loss[index], tensors, retain_graph=index < count - 1)
            for total, square, grad in zip(sums, squares, sample, strict=True):
                total.add_(grad)
                square.addcmul_(grad, grad)
        return [s / count for s in sums], [q / count for q in squares]


def _salience(weight, grad, fisher, importance: str, taylor: str) -> torch.Tensor:
    """Per-element salience; ``vectorize`` stays signed (the group sum is taken before the absolute value)."""
    if importance == "magnitude":
        return weight.abs()
    if taylor == "param_first":
        return (weight * grad).abs()
    if taylor == "vectorize":
        return weight * grad
    second = weight * fisher * weight
    if taylor == "param_second":
        return second.abs()
    return (weight * grad - 0.5 * second).abs()


def _check(importance: str, taylor: str, loss_fn: LossFn | None) -> None:
    if importance not in IMPORTANCE:
        raise ValueError(f"importance={importance!r}: choose one of {IMPORTANCE}")
    if taylor not in TAYLOR_VARIANTS:
        raise ValueError(f"taylor={taylor!r}: choose one of {TAYLOR_VARIANTS}")
    if importance == "taylor" and loss_fn is None:
        raise ValueError("importance='taylor' needs loss_fn(model) -> loss tensor")


def _tensors(model: nn.Module, loss_fn: LossFn | None, params: list[torch.Tensor], importance, taylor):
    """Per-tensor ``(values, gradient, fisher)`` for the criterion (gradients only for Taylor)."""
    if importance != "taylor":
        return [(p.detach(), None, None) for p in params]
    grads, fisher = _gradients(model, loss_fn, params, taylor in ("param_second", "param_mix"))
    fisher = fisher or [None] * len(params)
    return list(zip(params, grads, fisher, strict=True))


def family_scores(
    model: nn.Module,
    families: Sequence[Family],
    loss_fn: LossFn | None = None,
    importance: str = "taylor",
    taylor: str = "param_first",
    generator: torch.Generator | None = None,
) -> list[torch.Tensor]:
    """One score per group for each family (float32, on CPU); low scores are removed first."""
    _check(importance, taylor, loss_fn)
    if importance == "random":
        return [torch.rand(family.count, generator=generator) for family in families]
    entries = []  # (family index, slot, weight tensor, bias tensor or None)
    params = []
    for index, family in enumerate(families):
        for slot in family.slots:
            linear = slot.linear
            bias = linear.bias if slot.axis == 0 and linear.bias is not None else None
            entries.append((index, slot, bias is not None))
            params += [linear.weight] + ([bias] if bias is not None else [])
    values = iter(_tensors(model, loss_fn, params, importance, taylor))
    totals = [torch.zeros(family.count, dtype=torch.float32) for family in families]
    for index, slot, has_bias in entries:
        weight, grad, fisher = next(values)
        if slot.module is not slot.linear:  # LoRA: score the effective weight
            weight = effective_weight(slot.module)
        per_index = _salience(weight.detach(), grad, fisher, importance, taylor).sum(dim=1 - slot.axis)
        if has_bias:
            bias, grad, fisher = next(values)
            per_index = per_index + _salience(bias.detach(), grad, fisher, importance, taylor)
        totals[index] += per_index.view(-1, slot.width).sum(dim=1).float().cpu()
    return [total.abs() for total in totals]


def weight_scores(
    model: nn.Module,
    modules: Sequence[nn.Module],
    loss_fn: LossFn | None = None,
    importance: str = "taylor",
    taylor: str = "param_first",
    generator: torch.Generator | None = None,
) -> list[torch.Tensor]:
    """One score per weight element of each module (unstructured mode), shaped like the weight."""
    _check(importance, taylor, loss_fn)
    weights = [base_linear(module).weight for module in modules]
    if importance == "random":
        return [torch.rand(w.shape, generator=generator).to(w.device) for w in weights]
    values = _tensors(model, loss_fn, weights, importance, taylor)
    return [_salience(w.detach(), g, f, importance, taylor).abs() for w, g, f in values]
