"""Test helpers: tiny locally built models of every supported family, and an independent way to zero groups."""

from __future__ import annotations

import torch

FAMILIES = ("llama", "qwen2", "mistral", "qwen3")


def tiny_config(family: str, gqa: bool = True, layers: int = 3, vocab: int = 128, **overrides):
    """A small config: hidden 32, 4 heads of 8 (2 KV heads with GQA), intermediate 64."""
    import transformers

    classes = {
        "llama": transformers.LlamaConfig,
        "qwen2": transformers.Qwen2Config,
        "mistral": transformers.MistralConfig,
        "qwen3": transformers.Qwen3Config,
    }
    kwargs = dict(
        hidden_size=32,
        num_attention_heads=4,
        num_key_value_heads=2 if gqa else 4,
        head_dim=8,
        intermediate_size=64,
        num_hidden_layers=layers,
        vocab_size=vocab,
        max_position_embeddings=256,
        initializer_range=0.2,
        tie_word_embeddings=False,
    )
    kwargs.update(overrides)
    return classes[family](**kwargs)


def tiny_model(family: str = "llama", gqa: bool = True, seed: int = 0, **overrides):
    """A randomly initialised tiny causal LM in eval mode; norms and biases randomised too."""
    from transformers import AutoModelForCausalLM

    torch.manual_seed(seed)
    model = AutoModelForCausalLM.from_config(tiny_config(family, gqa, **overrides), dtype=torch.float32)
    with torch.no_grad():
        for name, param in model.named_parameters():
            if name.endswith("bias") or "norm" in name:
                param.add_(torch.randn_like(param) * 0.3)
    return model.eval()


def zero_removed(model, removed: dict) -> None:
    """Zero, in an unpruned copy, the groups a report says were removed (written from head arithmetic)."""
    config = model.config
    dim = config.head_dim
    with torch.no_grad():
        for index, kinds in removed.items():
            block = model.model.layers[index]
            attn, mlp = block.self_attn, block.mlp
            per_kv = attn.q_proj.weight.shape[0] // attn.k_proj.weight.shape[0]
            for kv in kinds.get("attention", []):
                kv_rows = slice(kv * dim, (kv + 1) * dim)
                q_rows = slice(kv * per_kv * dim, (kv + 1) * per_kv * dim)
                for proj, rows in ((attn.q_proj, q_rows), (attn.k_proj, kv_rows), (attn.v_proj, kv_rows)):
                    proj.weight[rows] = 0
                    if proj.bias is not None:
                        proj.bias[rows] = 0
                attn.o_proj.weight[:, q_rows] = 0
            for head in kinds.get("query", []):
                rows = slice(head * dim, (head + 1) * dim)
                attn.q_proj.weight[rows] = 0
                if attn.q_proj.bias is not None:
                    attn.q_proj.bias[rows] = 0
                attn.o_proj.weight[:, rows] = 0
            for channel in kinds.get("mlp", []):
                mlp.gate_proj.weight[channel] = 0
                mlp.up_proj.weight[channel] = 0
                mlp.down_proj.weight[:, channel] = 0
