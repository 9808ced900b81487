"""Decoding a few rows at a time on a CPU: the same tokens, sooner.

:func:`fast_decoding` wraps ``generate`` so that, for the call, every ``nn.Linear`` given at most
:data:`SKINNY_ROWS` rows computes ``(W @ x.T).T`` instead of ``x @ W.T``, and transformers' ``DynamicCache``
appends each token in place instead of copying the layer's whole cache. The generated tokens are those of
plain generation (the products agree to float rounding: ``tests/bpf_train/speedups/test_decoding.py``);
``benchmarks/bench_decode.py`` measures the saving. On other devices ``generate`` is returned unchanged.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import torch
from torch import nn
from torch.nn import functional as F
from transformers import DynamicCache
from transformers.cache_utils import DynamicLayer

SKINNY_ROWS = 16
"""Largest number of rows (tokens of a batch) an ``nn.Linear`` computes as ``(W @ x.T).T`` while decoding:
every decoding step of a few rows; a prompt's prefill (hundreds of rows) keeps the plain product."""


class GrowingLayer(DynamicLayer):
    """A ``DynamicLayer`` that appends in place: its keys and values are views of buffers with room to
    spare, twice the length they first need and doubled when full. Anything that replaces the tensors
    (``crop``, ``batch_select_indices``, ...) works as before; the next append moves them to new buffers."""

    def update(self, key_states: torch.Tensor, value_states: torch.Tensor, *args, **kwargs):
        if not self.is_initialized:  # the first states, kept as a DynamicLayer keeps them
            return super().update(key_states, value_states, *args, **kwargs)
        length = self.get_seq_length()
        needed = length + key_states.shape[-2]
        buffers = vars(self).get("buffers")
        if buffers is None or not _prefix_view(self.keys, buffers[0], needed):
            buffers = self.buffers = tuple(
                states.new_empty((*states.shape[:-2], 2 * needed, states.shape[-1]))
                for states in (key_states, value_states)
            )
            if length:
                buffers[0][..., :length, :] = self.keys
                buffers[1][..., :length, :] = self.values
        buffers[0][..., length:needed, :] = key_states
        buffers[1][..., length:needed, :] = value_states
        self.keys, self.values = buffers[0][..., :needed, :], buffers[1][..., :needed, :]
        return self.keys, self.values


def _prefix_view(states: torch.Tensor, buffer: torch.Tensor, needed: int) -> bool:
    """Whether ``states`` are still the first tokens of ``buffer`` and the buffer holds ``needed`` tokens."""
    return (
        states.data_ptr() == buffer.data_ptr()
        and states.shape[:-2] == buffer.shape[:-2]
        and states.stride() == buffer.stride()
        and needed <= buffer.shape[-2]
    )


def _skinny_forward(linear: nn.Linear) -> Callable[[torch.Tensor], torch.Tensor]:
    def forward(x: torch.Tensor) -> torch.Tensor:
        if x.numel() > SKINNY_ROWS * x.shape[-1]:
            return F.linear(x, linear.weight, linear.bias)
        # W @ x.T is fast only with x contiguous (rows stored transposed are as slow as x @ W.T), so the
        # result is handed on contiguous too
        rows = x.reshape(-1, x.shape[-1]).contiguous()
        if linear.bias is None:
            out = torch.mm(linear.weight, rows.t())
        else:
            out = torch.addmm(linear.bias[:, None], linear.weight, rows.t())
        return out.t().contiguous().reshape(*x.shape[:-1], linear.out_features)

    return forward


@contextmanager
def _skinny_linears(model: nn.Module) -> Iterator[None]:
    """Every ``nn.Linear`` of ``model`` computes few rows as ``(W @ x.T).T`` for the duration."""
    linears = [module for module in model.modules() if type(module) is nn.Linear]
    saved = [vars(linear).get("forward") for linear in linears]
    try:
        for linear in linears:
            linear.forward = _skinny_forward(linear)
        yield
    finally:
        for linear, previous in zip(linears, saved, strict=True):
            if previous is None:
                vars(linear).pop("forward", None)
            else:
                linear.forward = previous


def _growing(cache: DynamicCache) -> DynamicCache:
    """``cache`` with its plain ``DynamicLayer``s appending in place (sliding-window and other layers kept)."""
    for layer in cache.layers:
        if type(layer) is DynamicLayer:
            layer.__class__ = GrowingLayer
    return cache


def fast_decoding(model: nn.Module, generate: Callable) -> Callable:
    """On a CPU, ``generate`` (``model``'s, or a wrapper of it) with in-place cache appends and skinny linear
    products ``(W @ x.T).T``; on other devices, ``generate`` itself. A cache passed in is converted; without
    one, a ``DynamicCache`` for ``model`` is made and passed."""
    if next(model.parameters()).device.type != "cpu":
        return generate

    base = model.get_base_model() if hasattr(model, "get_base_model") else model  # under a PEFT wrapper
    name = "cache" if "cache" in inspect.signature(base.forward).parameters else "past_key_values"

    @functools.wraps(generate)
    def wrapper(*args, **kwargs):
        cache = kwargs.get("cache", kwargs.get("past_key_values"))
        if cache is None and kwargs.get("use_cache", True):
            cache = kwargs[name] = DynamicCache(config=base.config)
        if isinstance(cache, DynamicCache):
            _growing(cache)
        with _skinny_linears(model):
            return generate(*args, **kwargs)

    return wrapper
