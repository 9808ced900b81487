"""Save and load pruned models.

Save with the stock ``model.save_pretrained(path)``: the config carries the sizes (see
:mod:`bpf_prune.surgery` for the contract). A model whose decoder layers all have the same sizes has a stock
config and reloads with stock ``AutoModelForCausalLM.from_pretrained``. A model with per-layer sizes
(``config.bpf_layer_sizes``) reloads with :func:`load_pruned`, which builds the model, shrinks each layer to
its recorded sizes and loads the weights; stock ``from_pretrained`` refuses it with a size-mismatch error.
A PEFT model: ``merge_and_unload()`` first, then save the merged model.

Tools that build a model with stock ``from_pretrained`` cannot read per-layer sizes (e.g. TRL's
``GRPOTrainer`` loads its KL reference model, ``beta > 0``, from ``model.config.name_or_path``). For them,
:func:`save_uniform` writes a copy in which every layer is padded with zero heads and channels to the
largest sizes: a stock model with the same logits.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch
from safetensors.torch import load_file
from transformers import AutoConfig, AutoModelForCausalLM, GenerationConfig, PreTrainedModel

try:
    from transformers.initialization import no_init_weights
except ImportError:  # transformers < 5
    from transformers.modeling_utils import no_init_weights

from .groups import base_linear, base_model, decoder_layers, head_dim, layer_families, lora_adapters
from .surgery import layer_sizes, slice_family, sync_config


def _state_dict(path: Path) -> dict[str, torch.Tensor]:
    index = path / "model.safetensors.index.json"
    if index.is_file():
        files = sorted(set(json.loads(index.read_text())["weight_map"].values()))
    elif (path / "model.safetensors").is_file():
        files = ["model.safetensors"]
    else:
        raise FileNotFoundError(f"{path} has no model.safetensors (save with model.save_pretrained)")
    state = {}
    for name in files:
        state.update(load_file(path / name))
    return state


def load_pruned(
    path: str | Path, dtype: torch.dtype | None = None, device: str | torch.device = "cpu"
) -> PreTrainedModel:
    """Load a model saved after pruning (uniform or per-layer sizes) in eval mode."""
    path = Path(path)
    config = AutoConfig.from_pretrained(path)
    sizes = getattr(config, "bpf_layer_sizes", None)
    if sizes is None:
        return AutoModelForCausalLM.from_pretrained(path, dtype=dtype).to(device)
    if len(sizes) != config.num_hidden_layers:
        raise ValueError(
            f"{path}: config.bpf_layer_sizes lists {len(sizes)} layers but num_hidden_layers is "
            f"{config.num_hidden_layers}"
        )
    # Build layers large enough for every layer's sizes (layers may differ in KV heads and in query heads per
    # KV head), then cut each down: only the shapes matter, every weight is loaded below. sync_config writes
    # the config's sizes back from the weights.
    config.num_key_value_heads = max(layer["num_key_value_heads"] for layer in sizes)
    config.num_attention_heads = config.num_key_value_heads * max(
        layer["num_attention_heads"] // layer["num_key_value_heads"] for layer in sizes
    )
    with no_init_weights():
        model = AutoModelForCausalLM.from_config(config, dtype=dtype or getattr(config, "dtype", None))
    for index, layer in enumerate(sizes):
        families = layer_families(model, index)
        if layer["num_key_value_heads"] < families.attention.count:
            slice_family(families.attention, torch.arange(layer["num_key_value_heads"]))
        query = layer_families(model, index).query
        if layer["num_attention_heads"] < query.count:
            per_kv = layer["num_attention_heads"] // layer["num_key_value_heads"]
            kept = torch.arange(query.count).view(query.blocks, -1)[:, :per_kv]
            slice_family(query, kept.reshape(-1))
        if layer["intermediate_size"] < families.mlp.count:
            slice_family(families.mlp, torch.arange(layer["intermediate_size"]))
    state = _state_dict(path)
    if dtype is not None:
        state = {key: value.to(dtype) if value.is_floating_point() else value for key, value in state.items()}
    missing, unexpected = model.load_state_dict(state, strict=False, assign=True)  # no copy
    model.tie_weights()  # no_init_weights also skipped the tying
    params = dict(model.named_parameters(remove_duplicate=False))
    untied = [
        name for name in missing if not any(params.get(name) is params[key] for key in state if key in params)
    ]
    if untied or unexpected:
        raise ValueError(
            f"{path}: weights do not match the config (missing {untied}, unexpected {unexpected})"
        )
    sync_config(model)
    if (path / "generation_config.json").is_file():
        model.generation_config = GenerationConfig.from_pretrained(path)
    return model.to(device).eval()


def save_uniform(model: PreTrainedModel, path: str | Path) -> Path:
    """Save ``model`` so that stock ``from_pretrained`` reloads it with the same logits; returns ``path``.

    Every decoder layer is zero-padded to the largest sizes of any layer: padded KV groups and query heads
    have zero q/k/v rows and zero o_proj columns, padded MLP channels zero gate/up rows and down_proj
    columns, so they add nothing to any output. The saved config is a stock one (no ``bpf_layer_sizes`` or
    ``bpf_dense``). A model whose layers already agree is saved as it is.
    """
    base = base_model(model)
    if any(lora_adapters(module) for module in base.modules()):
        raise ValueError("save_uniform needs a plain model: merge_and_unload() the LoRA adapters first")
    path = Path(path)
    sizes = layer_sizes(base)
    if all(layer == sizes[0] for layer in sizes):
        base.save_pretrained(path)
        return path
    dim = head_dim(base.config)
    kv = max(layer["num_key_value_heads"] for layer in sizes)
    per_kv = max(layer["num_attention_heads"] // layer["num_key_value_heads"] for layer in sizes)
    width = max(layer["intermediate_size"] for layer in sizes)
    names = {module: name for name, module in base.named_modules()}
    state = base.state_dict()

    def pad(module: torch.nn.Module, current: tuple[int, ...], target: tuple[int, ...], axis: int) -> None:
        """Zero-pad ``module``'s weight along ``axis`` (and its bias, for axis 0) from the grid ``current``
        (e.g. KV groups x heads per group x head_dim) to the grid ``target``."""
        linear = base_linear(module)
        for tensor_name in ("weight", "bias") if axis == 0 else ("weight",):
            tensor = getattr(linear, tensor_name)
            if tensor is None:
                continue
            moved = tensor.detach().movedim(axis, 0)
            padded = moved.new_zeros(*target, *moved.shape[1:])
            padded[tuple(slice(0, count) for count in current)] = moved.reshape(*current, *moved.shape[1:])
            padded = padded.reshape(math.prod(target), *moved.shape[1:]).movedim(0, axis)
            state[f"{names[linear]}.{tensor_name}"] = padded

    for block, layer in zip(decoder_layers(base), sizes, strict=True):
        heads, groups = layer["num_attention_heads"], layer["num_key_value_heads"]
        attention, mlp = block.self_attn, block.mlp
        for name, axis in (("q_proj", 0), ("o_proj", 1)):
            pad(getattr(attention, name), (groups, heads // groups, dim), (kv, per_kv, dim), axis)
        for name in ("k_proj", "v_proj"):
            pad(getattr(attention, name), (groups, dim), (kv, dim), 0)
        for name, axis in (("gate_proj", 0), ("up_proj", 0), ("down_proj", 1)):
            pad(getattr(mlp, name), (layer["intermediate_size"],), (width,), axis)
    base.save_pretrained(path, state_dict=state)
    config = json.loads((path / "config.json").read_text())
    config.update(num_attention_heads=kv * per_kv, num_key_value_heads=kv, intermediate_size=width)
    for key in ("bpf_layer_sizes", "bpf_dense"):
        config.pop(key, None)
    (path / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    return path
