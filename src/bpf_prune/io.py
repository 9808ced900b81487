"""Save and load pruned models.

Save with the stock ``model.save_pretrained(path)``: the config carries the sizes (see
:mod:`bpf_prune.surgery` for the contract). A model whose decoder layers all have the same sizes has a stock
config and reloads with stock ``AutoModelForCausalLM.from_pretrained``. A model with per-layer sizes
(``config.bpf_layer_sizes``) reloads with :func:`load_pruned`, which builds the model, shrinks each layer to
its recorded sizes and loads the weights; stock ``from_pretrained`` refuses it with a size-mismatch error.
A PEFT model: ``merge_and_unload()`` first, then save the merged model.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import load_file
from transformers import AutoConfig, AutoModelForCausalLM, GenerationConfig, PreTrainedModel

try:
    from transformers.initialization import no_init_weights
except ImportError:  # transformers < 5
    from transformers.modeling_utils import no_init_weights

from .groups import layer_families
from .surgery import slice_family, sync_config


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
