"""How much it matters: importance scores for coupled groups (structured) or single weights (unstructured).

Criteria (LLM-Pruner's names):

- ``taylor`` with ``param_first`` (default, the seed paper's Eq. 1-2): ``sum |w * dL/dw|`` over the group;
  ``vectorize``: ``|sum w * dL/dw|``; ``param_second``: ``sum |w * F * w|``; ``param_mix``:
  ``sum |w * dL/dw - 0.5 * w * F * w|``, where ``F`` is the diagonal empirical Fisher (mean of per-sample
  squared gradients; the squared batch gradient when ``loss_fn`` returns a scalar).
- ``magnitude``: ``sum |w|``; ``random``: uniform noise from a seeded generator.

The loss is a closure ``loss_fn(model) -> tensor``: a scalar, or a 1-D tensor of per-sample losses whose mean
is the loss (second-order variants then take one backward pass per sample). First-order structured scores
take one backward pass in which each weight's gradient is turned into its group scores as soon as it is
complete and then freed, so no copy of the weights' gradients is ever held whole; the ``.grad`` fields the
model had are set aside and put back, and no optimizer is touched. Scoring runs in eval mode (no dropout) and
restores every module's mode and ``requires_grad`` flag afterwards. For a LoRA layer the score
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


def _checked_loss(model: nn.Module, loss_fn: LossFn) -> torch.Tensor:
    loss = loss_fn(model)
    if not torch.is_tensor(loss) or loss.ndim > 1 or not loss.requires_grad:
        raise TypeError(
            "loss_fn(model) must return a scalar or 1-D tensor of per-sample losses computed from the "
            f"model's forward pass (got {type(loss).__name__} "
            f"{tuple(loss.shape) if torch.is_tensor(loss) else ''})"
        )
    if not torch.isfinite(loss).all():
        raise ValueError(f"loss_fn(model) returned a non-finite loss {loss.detach().tolist()}: cannot score")
    return loss


def _gradients(model: nn.Module, loss_fn: LossFn, tensors: list[torch.Tensor], fisher: bool):
    """``(gradients, fisher diagonals or None)`` of the closure's loss w.r.t. ``tensors``."""
    with _scoring_mode(model, tensors):
        loss = _checked_loss(model, loss_fn)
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


def _streamed_gradients(model: nn.Module, loss_fn: LossFn, tensors: list[torch.Tensor], consume) -> None:
    """One backward pass; ``consume(index, gradient)`` gets each tensor's gradient once it is complete.

    Each gradient is freed right after, so the gradients are never all held at once. The tensors' ``.grad``
    fields are set aside for the pass and put back afterwards.
    """
    indices: dict[int, list[int]] = {}
    for index, tensor in enumerate(tensors):
        indices.setdefault(id(tensor), []).append(index)
    unique = list({id(t): t for t in tensors}.values())

    def hook(tensor: torch.Tensor) -> None:
        for index in indices[id(tensor)]:
            consume(index, tensor.grad)
        tensor.grad = None

    saved = [tensor.grad for tensor in unique]
    with _scoring_mode(model, unique):
        handles = [tensor.register_post_accumulate_grad_hook(hook) for tensor in unique]
        try:
            for tensor in unique:
                tensor.grad = None
            torch.autograd.backward(_checked_loss(model, loss_fn).mean(), inputs=unique)
        finally:
            for handle in handles:
                handle.remove()
            for tensor, grad in zip(unique, saved, strict=True):
                tensor.grad = grad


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


def _each_tensor(model, loss_fn, params: list[torch.Tensor], importance: str, taylor: str, consume) -> None:
    """``consume(index, values, gradient, fisher)`` for every tensor (gradients only for Taylor)."""
    if importance != "taylor":
        for index, param in enumerate(params):
            consume(index, param.detach(), None, None)
    elif taylor in ("param_second", "param_mix"):
        grads, fisher = _gradients(model, loss_fn, params, fisher=True)
        for index, param in enumerate(params):
            consume(index, param, grads[index], fisher[index])
    else:
        _streamed_gradients(
            model, loss_fn, params, lambda index, grad: consume(index, params[index], grad, None)
        )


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
    entries = []  # per tensor: (family index, slot, is a bias)
    params = []
    for index, family in enumerate(families):
        for slot in family.slots:
            linear = slot.linear
            entries.append((index, slot, False))
            params.append(linear.weight)
            if slot.axis == 0 and linear.bias is not None:
                entries.append((index, slot, True))
                params.append(linear.bias)
    totals = [torch.zeros(family.count, dtype=torch.float32) for family in families]

    def consume(position, values, grad, fisher):
        index, slot, is_bias = entries[position]
        if not is_bias and slot.module is not slot.linear:  # LoRA: score the effective weight
            values = effective_weight(slot.module)
        salience = _salience(values.detach(), grad, fisher, importance, taylor)
        per_index = salience if is_bias else salience.sum(dim=1 - slot.axis)
        totals[index] += per_index.view(-1, slot.width).sum(dim=1).float().cpu()

    _each_tensor(model, loss_fn, params, importance, taylor, consume)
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
    scores: list[torch.Tensor | None] = [None] * len(weights)

    def consume(index, values, grad, fisher):
        scores[index] = _salience(values.detach(), grad, fisher, importance, taylor).abs()

    _each_tensor(model, loss_fn, weights, importance, taylor, consume)
    return scores
