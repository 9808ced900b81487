"""How much it matters: importance scores for coupled groups (structured) or single weights (unstructured).

Criteria (LLM-Pruner's names):

- ``taylor`` with ``param_first`` (default, the seed paper's Eq. 1-2): ``sum |w * dL/dw|`` over the group;
  ``vectorize``: ``|sum w * dL/dw|``; ``param_second``: ``sum |w * F * w|``; ``param_mix``:
  ``sum |w * dL/dw - 0.5 * w * F * w|``, where ``F`` is the diagonal empirical Fisher (mean of per-sample
  squared gradients; the squared batch gradient when ``loss_fn`` returns a scalar).
- ``magnitude``: ``sum |w|``; ``random``: uniform noise from a seeded generator.

The loss is a closure ``loss_fn(model) -> tensor``: a scalar, or a 1-D tensor of per-sample losses whose mean
is the loss (second-order variants then take one backward pass per sample). It can also be a sequence of such
closures, the calibration in parts (e.g. :func:`bpf_prune.next_token_losses`): the loss is then the mean over
every sample of every part (a scalar part counts as one sample), and only one part's forward pass is held at a
time, so the activations shrink by the number of parts while the scored weights' gradients are accumulated.
First-order structured scores of one closure take one backward pass in which each weight's gradient is turned
into its group scores as soon as it is complete and then freed, so no copy of the weights' gradients is ever
held whole; the ``.grad`` fields the model had are set aside and put back, and no optimizer is touched.
Scoring runs in eval mode (no dropout), with only the scored weights requiring gradients, and restores every
module's mode and ``requires_grad`` flag afterwards. For a LoRA layer the score uses the effective weight
``W + B @ A * scale``; ``dL/dW`` is the same for the base and the effective weight.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from contextlib import contextmanager

import torch
from torch import nn

from .groups import Family, base_linear, lora_adapters

IMPORTANCE = ("taylor", "magnitude", "random")
TAYLOR_VARIANTS = ("param_first", "vectorize", "param_second", "param_mix")

LossFn = Callable[[nn.Module], torch.Tensor] | Sequence[Callable[[nn.Module], torch.Tensor]]
"""A loss closure ``loss_fn(model) -> tensor``, or a sequence of them: the calibration in parts."""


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
    """Eval mode, and ``requires_grad`` on ``tensors`` only, for the duration; everything restored afterwards.

    The model's other parameters are frozen meanwhile, so the forward pass saves nothing for gradients that
    are not asked for (the inputs of unscored layers, every layer below the first scored one).
    """
    modes = [(module, module.training) for module in model.modules()]
    scored = {id(tensor) for tensor in tensors}
    others = [p for p in model.parameters() if id(p) not in scored]
    flags = [(tensor, tensor.requires_grad) for tensor in [*tensors, *others]]
    try:
        model.eval()
        for tensor in others:
            tensor.requires_grad_(False)
        for tensor in tensors:
            tensor.requires_grad_(True)
        with torch.enable_grad():
            yield
    finally:
        for tensor, flag in flags:
            tensor.requires_grad_(flag)
        for module, mode in modes:
            module.training = mode


def _parts(loss_fn: LossFn) -> list[Callable[[nn.Module], torch.Tensor]]:
    if callable(loss_fn):
        return [loss_fn]
    parts = list(loss_fn) if isinstance(loss_fn, Sequence) else []
    if not parts or not all(callable(part) for part in parts):
        raise TypeError(
            "loss_fn must be a closure loss_fn(model) -> tensor or a non-empty sequence of them (the calibration "
            f"in parts), got {type(loss_fn).__name__}"
        )
    return parts


def _checked_loss(model: nn.Module, part) -> torch.Tensor:
    loss = part(model)
    if not torch.is_tensor(loss) or loss.ndim > 1 or not loss.requires_grad:
        raise TypeError(
            "loss_fn(model) must return a scalar or 1-D tensor of per-sample losses computed from the "
            f"model's forward pass (got {type(loss).__name__} "
            f"{tuple(loss.shape) if torch.is_tensor(loss) else ''})"
        )
    if not torch.isfinite(loss).all():
        raise ValueError(f"loss_fn(model) returned a non-finite loss {loss.detach().tolist()}: cannot score")
    return loss.reshape(-1)


def _fisher_gradients(model: nn.Module, loss_fn: LossFn, tensors: list[torch.Tensor]):
    """``(gradients, fisher diagonals)`` of the loss w.r.t. ``tensors``: one backward pass per sample."""
    sums = [torch.zeros_like(t) for t in tensors]
    squares = [torch.zeros_like(t) for t in tensors]
    count = 0
    with _scoring_mode(model, tensors):
        for part in _parts(loss_fn):
            losses = _checked_loss(model, part)
            for index in range(losses.numel()):
                sample = torch.autograd.grad(losses[index], tensors, retain_graph=index < losses.numel() - 1)
                for total, square, grad in zip(sums, squares, sample, strict=True):
                    total.add_(grad)
                    square.addcmul_(grad, grad)
            count += losses.numel()
    return [s / count for s in sums], [q / count for q in squares]


def _streamed_gradients(model: nn.Module, loss_fn: LossFn, tensors: list[torch.Tensor], consume) -> None:
    """One backward pass per part; ``consume(index, gradient)`` gets each tensor's gradient once it is complete.

    With one part each gradient is freed right after, so the gradients are never all held at once; with
    several they accumulate in ``.grad`` until the last part's backward pass completes them. The tensors'
    ``.grad`` fields are set aside for the pass and put back afterwards.
    """
    indices: dict[int, list[int]] = {}
    for index, tensor in enumerate(tensors):
        indices.setdefault(id(tensor), []).append(index)
    unique = list({id(t): t for t in tensors}.values())
    parts = _parts(loss_fn)
    count = 0

    def hook(tensor: torch.Tensor) -> None:
        gradient = tensor.grad.div_(count)
        for index in indices[id(tensor)]:
            consume(index, gradient)
        tensor.grad = None

    saved = [tensor.grad for tensor in unique]
    handles = []
    with _scoring_mode(model, unique):
        try:
            for tensor in unique:
                tensor.grad = None
            for number, part in enumerate(parts):
                losses = _checked_loss(model, part)
                count += losses.numel()
                if number == len(parts) - 1:
                    handles = [tensor.register_post_accumulate_grad_hook(hook) for tensor in unique]
                torch.autograd.backward(losses.sum(), inputs=unique)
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
    if importance == "taylor":
        _parts(loss_fn)


def _each_tensor(model, loss_fn, params: list[torch.Tensor], importance: str, taylor: str, consume) -> None:
    """``consume(index, values, gradient, fisher)`` for every tensor (gradients only for Taylor)."""
    if importance != "taylor":
        for index, param in enumerate(params):
            consume(index, param.detach(), None, None)
    elif taylor in ("param_second", "param_mix"):
        grads, fisher = _fisher_gradients(model, loss_fn, params)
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
