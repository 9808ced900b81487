"""Save/load round trips: stock from_pretrained for uniform models, load_pruned for per-layer sizes."""

from __future__ import annotations

import json

import pytest
import torch
from prune_helpers import tiny_model
from transformers import AutoModelForCausalLM

from bpf_prune import Pruner, load_pruned, save_uniform
from bpf_prune.groups import layer_families
from bpf_prune.surgery import slice_family, sync_config


def logits(model, tokens):
    with torch.no_grad():
        return model(tokens).logits


@pytest.mark.parametrize(
    ("attention", "heads"), [("kv_groups", (1, 2)), ("query_heads", (2, 2)), ("none", (2, 4))]
)
def test_uniform_model_reloads_with_stock_from_pretrained(tmp_path, tokens, batch_loss, attention, heads):
    model = tiny_model("qwen3")
    Pruner(model, batch_loss, layers="all", attention=attention).prune_to(0.35)
    model.save_pretrained(tmp_path)
    config = json.loads((tmp_path / "config.json").read_text())
    assert "bpf_layer_sizes" not in config and config["head_dim"] == 8
    assert (config["num_key_value_heads"], config["num_attention_heads"]) == heads
    reloaded = AutoModelForCausalLM.from_pretrained(tmp_path)
    assert torch.equal(logits(reloaded, tokens), logits(model, tokens))
    assert torch.equal(logits(load_pruned(tmp_path), tokens), logits(model, tokens))


@pytest.mark.parametrize("attention", ["query_heads", "kv_groups"])
@pytest.mark.parametrize("tied", [False, True], ids=["untied", "tied"])
def test_per_layer_model_reloads_with_load_pruned(tmp_path, tokens, batch_loss, tied, attention):
    model = tiny_model("llama", layers=8, tie_word_embeddings=tied)
    Pruner(model, batch_loss, allocation="global", attention=attention).prune_to(0.3)
    model.save_pretrained(tmp_path)
    config = json.loads((tmp_path / "config.json").read_text())
    assert len(config["bpf_layer_sizes"]) == 8
    reloaded = load_pruned(tmp_path)
    assert torch.equal(logits(reloaded, tokens), logits(model, tokens))
    assert reloaded.config.bpf_layer_sizes == model.config.bpf_layer_sizes
    assert not reloaded.training
    if tied:
        assert reloaded.lm_head.weight is reloaded.model.embed_tokens.weight
    # the reloaded model keeps counting from the dense sizes
    assert Pruner(reloaded, batch_loss).ratio == pytest.approx(0.3, abs=0.03)
    with pytest.raises(RuntimeError, match="ignore_mismatched_sizes"):  # stock loading refuses, loudly
        AutoModelForCausalLM.from_pretrained(tmp_path)


def test_layers_that_differ_in_kv_heads_and_in_query_heads_per_kv_head_reload(tmp_path, tokens):
    model = tiny_model("qwen2", layers=3, num_attention_heads=8, num_key_value_heads=4, hidden_size=64)
    layers = [layer_families(model, index) for index in range(3)]
    slice_family(layers[0].attention, torch.tensor([0, 2, 3]))  # 3 KV heads with 2 query heads each
    slice_family(layers[1].query, torch.tensor([1, 2, 4, 7]))  # 4 KV heads with 1 query head each
    sync_config(model)
    heads = [(s["num_key_value_heads"], s["num_attention_heads"]) for s in model.config.bpf_layer_sizes]
    assert heads == [(3, 6), (4, 4), (4, 8)]
    model.save_pretrained(tmp_path)
    reloaded = load_pruned(tmp_path)
    assert torch.equal(logits(reloaded, tokens), logits(model, tokens))
    assert [layer.self_attn.num_key_value_groups for layer in reloaded.model.layers] == [
        h // kv for kv, h in heads
    ]


def test_load_pruned_names_what_is_wrong(tmp_path, batch_loss):
    with pytest.raises(OSError):
        load_pruned(tmp_path / "missing")
    model = tiny_model("llama", layers=8)
    Pruner(model, batch_loss).prune_to(0.3)
    model.save_pretrained(tmp_path)
    config = json.loads((tmp_path / "config.json").read_text())
    config["bpf_layer_sizes"] = config["bpf_layer_sizes"][:3]
    (tmp_path / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="lists 3 layers but num_hidden_layers is 8"):
        load_pruned(tmp_path)


def test_load_pruned_keeps_or_converts_the_dtype(tmp_path, tokens, batch_loss):
    model = tiny_model("qwen2", layers=8)
    Pruner(model, batch_loss).prune_to(0.3)
    model.to(torch.bfloat16).save_pretrained(tmp_path)
    assert {p.dtype for p in load_pruned(tmp_path).parameters()} == {torch.bfloat16}
    converted = load_pruned(tmp_path, dtype=torch.float32)
    assert {p.dtype for p in converted.parameters()} == {torch.float32}
    assert torch.isfinite(logits(converted, tokens)).all()


@pytest.mark.parametrize(
    ("family", "attention"), [("llama", "kv_groups"), ("qwen2", "query_heads"), ("qwen3", "kv_groups")]
)
def test_save_uniform_writes_a_stock_model_with_the_same_logits(
    tmp_path, tokens, batch_loss, family, attention
):
    model = tiny_model(family, layers=8, num_attention_heads=8, head_dim=4)
    Pruner(model, batch_loss, allocation="global", attention=attention).prune_to(0.4)
    sizes = model.config.bpf_layer_sizes  # per-layer sizes: stock from_pretrained cannot read them
    assert len({(layer["num_attention_heads"], layer["num_key_value_heads"]) for layer in sizes}) > 1
    save_uniform(model, tmp_path)
    config = json.loads((tmp_path / "config.json").read_text())
    assert not {"bpf_layer_sizes", "bpf_dense"} & set(config)
    dense = (config["num_attention_heads"], config["num_key_value_heads"], config["intermediate_size"])
    assert dense == (8, 2, 64)  # the unpruned first and last layers' sizes
    reloaded = AutoModelForCausalLM.from_pretrained(tmp_path)
    torch.testing.assert_close(logits(reloaded, tokens), logits(model, tokens), atol=1e-5, rtol=1e-5)
