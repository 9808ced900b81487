"""What is coupled: the groups of parameters that must be removed together, read from weights and config.

For every prunable decoder layer of a Llama / Qwen2 / Mistral / Qwen3 causal LM there are three *families*:

- ``attention``: one group per KV head, with all of its GQA query heads (LLM-Pruner's choice; removing whole
  KV groups keeps the query/KV ratio). A group spans the rows of ``q_proj`` (``heads_per_kv * head_dim``, bias
  included), ``k_proj`` and ``v_proj`` (``head_dim`` each, biases included: Qwen2) and the matching input
  columns of ``o_proj``. Qwen3's ``q_norm``/``k_norm`` act on one ``head_dim`` vector shared by all heads, so
  they are never sliced.
- ``query``: one group per query head (``head_dim`` rows of ``q_proj``, bias included, and the matching columns
  of ``o_proj``); the KV heads stay (Torch-Pruning's choice). Query heads are numbered KV group by KV group and
  attention repeats each KV head for the same number of query heads, so the family has one *block* per KV head
  and every block keeps the same number of groups (which is also what llama.cpp needs).
- ``mlp``: one group per intermediate channel: a row of ``gate_proj`` and ``up_proj`` and a column of
  ``down_proj``.

:data:`ATTENTION_UNITS` names what a pruner may remove from attention; :func:`families` lists the families
that are pruned under each.

Shapes come from the tensors (``k_proj`` rows / ``head_dim``), never from module attributes such as
``num_heads`` that newer transformers removed. PEFT LoRA wrappers are recognised by their ``base_layer``,
``lora_A`` and ``lora_B`` attributes, so peft is never imported.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, NamedTuple

from torch import nn

ATTENTION_SLOTS = (("q_proj", 0), ("k_proj", 0), ("v_proj", 0), ("o_proj", 1))
QUERY_SLOTS = (("q_proj", 0), ("o_proj", 1))
MLP_SLOTS = (("gate_proj", 0), ("up_proj", 0), ("down_proj", 1))

# LLM-Pruner keeps layers [0, 4) and [30, 32) of a 32-layer Llama dense; the same fractions of any depth.
DENSE_FIRST_FRACTION = 4 / 32
DENSE_LAST_FRACTION = 2 / 32


def base_model(model: nn.Module) -> nn.Module:
    """The transformers model under a PEFT wrapper (the model itself when there is none)."""
    return model.get_base_model() if hasattr(model, "get_base_model") else model


def base_linear(module: nn.Module) -> nn.Linear:
    """The ``nn.Linear`` that holds the weights of ``module`` (unwrapping a PEFT LoRA layer)."""
    linear = getattr(module, "base_layer", module)
    if not isinstance(linear, nn.Linear):
        raise TypeError(f"expected an nn.Linear (or a LoRA layer around one), got {type(linear).__name__}")
    return linear


def lora_adapters(module: nn.Module) -> list[str]:
    """Names of the LoRA adapters attached to ``module`` (empty for a plain Linear)."""
    if not hasattr(module, "lora_A"):
        return []
    use_dora = getattr(module, "use_dora", {})
    names = list(module.lora_A.keys())
    if any(use_dora.get(name, False) for name in names):
        raise NotImplementedError("DoRA adapters cannot be pruned: their magnitude vector is not sliceable")
    return names


def decoder_layers(model: nn.Module) -> nn.ModuleList:
    """The list of decoder layers (the first ``ModuleList`` whose blocks have ``self_attn`` and ``mlp``)."""
    for module in model.modules():
        if (
            isinstance(module, nn.ModuleList)
            and len(module)
            and all(hasattr(block, "self_attn") and hasattr(block, "mlp") for block in module)
        ):
            return module
    raise ValueError(
        f"{type(model).__name__} has no decoder layers with 'self_attn' and 'mlp': "
        "supported are Llama, Qwen2, Mistral and Qwen3 style causal LMs"
    )


def head_dim(config) -> int:
    """``config.head_dim`` when written, else ``hidden_size // num_attention_heads``."""
    return getattr(config, "head_dim", None) or config.hidden_size // config.num_attention_heads


@dataclass(frozen=True)
class Slot:
    """One axis of one Linear that a family slices: ``axis`` 0 = output rows (bias too), 1 = input columns."""

    name: str
    module: nn.Module
    axis: int
    width: int

    @property
    def linear(self) -> nn.Linear:
        return base_linear(self.module)

    def size(self) -> int:
        """Current number of elements along the sliced axis."""
        return self.linear.weight.shape[self.axis]

    def params_per_element(self) -> int:
        """Base-model parameters one row (axis 0, bias included) or column (axis 1) holds (no LoRA factors)."""
        linear = self.linear
        bias = 1 if self.axis == 0 and linear.bias is not None else 0
        return linear.weight.shape[1 - self.axis] + bias

    def params_per_group(self) -> int:
        """Base-model parameters one group owns in this slot (LoRA factors are not counted)."""
        return self.width * self.params_per_element()


@dataclass(frozen=True)
class Family:
    """The coupled groups of one kind in one layer: group ``g`` spans ``[g*width, (g+1)*width)`` of each slot.

    The groups form ``blocks`` equal runs of consecutive groups, and every block keeps the same number of
    groups (query heads: one block per KV head; otherwise a single block).
    """

    layer: int
    kind: Literal["attention", "query", "mlp"]
    slots: tuple[Slot, ...]
    blocks: int = 1

    @property
    def count(self) -> int:
        """Current number of groups."""
        slot = self.slots[0]
        return slot.size() // slot.width

    def params_per_group(self) -> int:
        return sum(slot.params_per_group() for slot in self.slots)


class LayerFamilies(NamedTuple):
    """The three families of one decoder layer."""

    attention: Family
    query: Family
    mlp: Family


ATTENTION_UNITS = ("none", "query_heads", "kv_groups")
"""What attention loses: nothing (MLP channels only), query heads inside every KV group, or whole KV groups."""


def _family(layer_index: int, kind, parent: nn.Module, layout, widths, blocks: int = 1) -> Family:
    slots = []
    for (name, axis), width in zip(layout, widths, strict=True):
        module = getattr(parent, name, None)
        if module is None:
            raise ValueError(f"layer {layer_index}: {kind} module has no '{name}'")
        lora_adapters(module)  # rejects DoRA early
        slots.append(Slot(name, module, axis, width))
    groups = {slot.name: slot.size() / slot.width for slot in slots}
    if len(set(groups.values())) != 1:
        raise ValueError(f"layer {layer_index}: inconsistent {kind} shapes, groups per module {groups}")
    return Family(layer_index, kind, tuple(slots), blocks)


def layer_families(model: nn.Module, layer_index: int) -> LayerFamilies:
    """The attention, query and MLP families of one decoder layer, sized from its current weights."""
    config = base_model(model).config
    block = decoder_layers(model)[layer_index]
    dim = head_dim(config)
    attention = block.self_attn
    q_rows = base_linear(attention.q_proj).weight.shape[0]
    kv_rows = base_linear(attention.k_proj).weight.shape[0]
    if kv_rows % dim or q_rows % kv_rows:
        raise ValueError(
            f"layer {layer_index}: q_proj has {q_rows} rows and k_proj {kv_rows}, not whole GQA groups "
            f"of head_dim {dim}"
        )
    group = q_rows // kv_rows * dim
    return LayerFamilies(
        _family(layer_index, "attention", attention, ATTENTION_SLOTS, (group, dim, dim, group)),
        _family(layer_index, "query", attention, QUERY_SLOTS, (dim, dim), blocks=kv_rows // dim),
        _family(layer_index, "mlp", block.mlp, MLP_SLOTS, (1, 1, 1)),
    )


def default_prunable_layers(num_layers: int) -> list[int]:
    """Layers pruned by default: all but the first 1/8 and the last 1/16 of the depth (rounded half up)."""
    first = math.floor(num_layers * DENSE_FIRST_FRACTION + 0.5)
    last = math.floor(num_layers * DENSE_LAST_FRACTION + 0.5)
    return list(range(first, num_layers - last))


def resolve_layers(spec: str | Sequence[int], num_layers: int) -> list[int]:
    """Turn a layer spec (``"auto"``, ``"all"`` or a list of indices) into sorted layer indices."""
    if spec == "auto":
        return default_prunable_layers(num_layers)
    if spec == "all":
        return list(range(num_layers))
    if isinstance(spec, str):
        raise ValueError(f"layers={spec!r}: use 'auto', 'all' or a list of layer indices")
    indices = sorted(set(spec))
    if not indices or any(not isinstance(i, int) or not 0 <= i < num_layers for i in indices):
        raise ValueError(f"layers={list(spec)!r}: indices must be integers in [0, {num_layers})")
    return indices


def families(model: nn.Module, layers: Sequence[int], attention: str = "kv_groups") -> list[Family]:
    """The families pruned under ``attention`` (one of :data:`ATTENTION_UNITS`) in the given layers, in order.

    Per layer: the ``attention`` family (whole KV groups), or the ``query`` family (query heads; a layer whose
    KV heads each serve a single query head, as in multi-head attention, loses whole heads, i.e. KV groups), or
    none; then the MLP.
    """
    return [family for index in layers for family in pruned_families(layer_families(model, index), attention)]


def pruned_families(layer: LayerFamilies, attention: str) -> tuple[Family, ...]:
    """The families of one layer pruned under ``attention``: ``(attention family, mlp)`` or ``(mlp,)``."""
    if attention not in ATTENTION_UNITS:
        raise ValueError(f"attention={attention!r}: choose one of {ATTENTION_UNITS}")
    if attention == "none":
        return (layer.mlp,)
    if attention == "query_heads" and layer.query.count > layer.query.blocks:
        return (layer.query, layer.mlp)
    return (layer.attention, layer.mlp)
