"""Surgery: physically remove groups from the weights and write the new sizes into the config.

A family's kept groups are selected with ``index_select`` on every slot (rows of ``q/k/v/gate/up`` with their
biases, columns of ``o_proj/down_proj``) and on the LoRA factors attached to them (``lora_B`` rows, ``lora_A``
columns). Each parameter keeps its identity: only ``param.data`` (and ``param.grad``) is replaced, so an
optimizer, a PEFT wrapper or a trainer that holds the parameter object keeps working, and dtype and device are
preserved. The returned :class:`Cut` records tell :mod:`bpf_prune.optim` how to slice optimizer state.

Config contract (read by :func:`bpf_prune.load_pruned` and the GGUF export; shapes always agree with the
tensors):

- ``head_dim`` is always written (stock models otherwise derive it from ``hidden_size / num_attention_heads``).
- ``num_attention_heads``, ``num_key_value_heads``, ``intermediate_size``: the largest value over the decoder
  layers. When every layer has the same sizes this is a stock config and stock ``from_pretrained`` reloads it.
- Each attention module's ``num_key_value_groups`` (query heads per KV head) is set from its weights, since
  removing query heads changes it per layer.
- ``bpf_layer_sizes``: written only when layers differ (deleted when they agree again): a list with one dict
  per decoder layer, in layer order, ``{"num_attention_heads": int, "num_key_value_heads": int,
  "intermediate_size": int}``.
- ``bpf_dense`` (written by :class:`bpf_prune.Pruner` at the first event): the sizes before any pruning,
  ``{"num_attention_heads", "num_key_value_heads", "intermediate_size", "prunable_layers": [int, ...]}``;
  cumulative ratios are measured against it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .groups import Family, base_linear, base_model, decoder_layers, head_dim, lora_adapters

SIZE_KEYS = ("num_attention_heads", "num_key_value_heads", "intermediate_size")


@dataclass(frozen=True)
class Cut:
    """``param`` lost everything but ``index`` along ``axis``; it had ``old_shape`` before."""

    param: nn.Parameter
    axis: int
    index: torch.Tensor
    old_shape: torch.Size


def _replace_data(param: nn.Parameter, data: torch.Tensor) -> None:
    """Give ``param`` data of a new shape, keeping the parameter object.

    Autograd caches a leaf's gradient accumulator, whose input metadata keeps the old shape as long as any
    graph built before the cut is alive (e.g. a ``loss`` variable of the last step), and rebuilds it only when
    ``.data`` changes dtype or device: a detour through an empty tensor of another dtype makes it rebuild.
    """
    scratch = torch.float64 if data.dtype != torch.float64 else torch.float32
    param.data = torch.empty(0, dtype=scratch, device=data.device)
    param.data = data


def _cut(param: nn.Parameter, axis: int, index: torch.Tensor) -> Cut:
    old_shape = param.shape
    index = index.to(param.device)
    _replace_data(param, param.data.index_select(axis, index))
    if param.grad is not None:
        param.grad = param.grad.index_select(axis, index)
    return Cut(param, axis, index, old_shape)


def _cut_linear(linear: nn.Linear, axis: int, index: torch.Tensor) -> list[Cut]:
    cuts = [_cut(linear.weight, axis, index)]
    if axis == 0 and linear.bias is not None:
        cuts.append(_cut(linear.bias, 0, index))
    linear.out_features, linear.in_features = linear.weight.shape
    return cuts


def element_index(groups: torch.Tensor, width: int) -> torch.Tensor:
    """Element indices of whole groups: group ``g`` covers ``[g*width, (g+1)*width)``."""
    groups = groups.to(torch.long).reshape(-1, 1)
    return (groups * width + torch.arange(width)).reshape(-1)


def slice_family(family: Family, keep: torch.Tensor) -> list[Cut]:
    """Keep only the groups ``keep`` (sorted group indices) of ``family``; returns the cuts made."""
    keep = torch.as_tensor(keep, dtype=torch.long).sort().values
    if keep.numel() == 0:
        raise ValueError(f"layer {family.layer}: cannot remove every {family.kind} group")
    if keep.numel() != keep.unique().numel() or keep[0] < 0 or keep[-1] >= family.count:
        raise ValueError(
            f"layer {family.layer}: kept {family.kind} groups must be distinct in [0, {family.count})"
        )
    per_block = torch.bincount(keep // (family.count // family.blocks), minlength=family.blocks)
    if family.blocks > 1 and (per_block != per_block[0]).any():
        raise ValueError(
            f"layer {family.layer}: every KV group must keep the same number of query heads, got "
            f"{per_block.tolist()}"
        )
    cuts = []
    for slot in family.slots:
        index = element_index(keep, slot.width)
        cuts += _cut_linear(slot.linear, slot.axis, index)
        for name in lora_adapters(slot.module):
            factor = slot.module.lora_B[name] if slot.axis == 0 else slot.module.lora_A[name]
            cuts += _cut_linear(factor, slot.axis, index)
        if slot.module is not slot.linear:
            slot.module.out_features, slot.module.in_features = slot.linear.weight.shape
    return cuts


def layer_sizes(model: nn.Module) -> list[dict[str, int]]:
    """Sizes of every decoder layer, read from the weights."""
    dim = head_dim(base_model(model).config)
    sizes = []
    for block in decoder_layers(model):
        sizes.append(
            {
                "num_attention_heads": base_linear(block.self_attn.q_proj).weight.shape[0] // dim,
                "num_key_value_heads": base_linear(block.self_attn.k_proj).weight.shape[0] // dim,
                "intermediate_size": base_linear(block.mlp.gate_proj).weight.shape[0],
            }
        )
    return sizes


def sync_config(model: nn.Module) -> None:
    """Write the sizes the weights now have into the config (see the module docstring for the contract)."""
    config = base_model(model).config
    dim = head_dim(config)
    sizes = layer_sizes(model)
    config.head_dim = dim
    for key in SIZE_KEYS:
        setattr(config, key, max(layer[key] for layer in sizes))
    if all(layer == sizes[0] for layer in sizes):
        if hasattr(config, "bpf_layer_sizes"):
            del config.bpf_layer_sizes
    else:
        config.bpf_layer_sizes = sizes
    for block, layer in zip(decoder_layers(model), sizes, strict=True):
        if hasattr(block.mlp, "intermediate_size"):
            block.mlp.intermediate_size = layer["intermediate_size"]
        # attention repeats every KV head for this many query heads (eager and SDPA read it per module)
        block.self_attn.num_key_value_groups = layer["num_attention_heads"] // layer["num_key_value_heads"]
