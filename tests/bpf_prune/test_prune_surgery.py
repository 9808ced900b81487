"""The pruned model computes exactly what the original computes with the removed groups zeroed."""

from __future__ import annotations

import copy

import pytest
import torch
from prune_helpers import FAMILIES, tiny_model, zero_removed

from bpf_prune import Pruner


def logits(model, tokens):
    with torch.no_grad():
        return model(tokens).logits


@pytest.mark.parametrize("family", FAMILIES)
def test_ratio_zero_is_bit_identical(family, tokens, batch_loss):
    model = tiny_model(family)
    before = logits(model, tokens)
    state = {k: v.clone() for k, v in model.state_dict().items()}
    report = Pruner(model, batch_loss, layers="all").prune_to(0.0)
    assert report.removed == {} and report.params_after == report.params_before
    assert torch.equal(logits(model, tokens), before)
    assert all(torch.equal(v, state[k]) for k, v in model.state_dict().items())


REMOVED_KINDS = {  # (attention, gqa) -> what a uniform cut of 40% removes
    ("none", True): {"mlp"},
    ("none", False): {"mlp"},
    ("query_heads", True): {"query", "mlp"},
    ("query_heads", False): {"attention", "mlp"},  # one query head per KV head: whole heads go
    ("kv_groups", True): {"attention", "mlp"},
    ("kv_groups", False): {"attention", "mlp"},
}


@pytest.mark.parametrize("attention", ["none", "query_heads", "kv_groups"])
@pytest.mark.parametrize("gqa", [True, False], ids=["gqa", "mha"])
@pytest.mark.parametrize("family", FAMILIES)
def test_pruned_equals_original_with_removed_groups_zeroed(family, gqa, attention, tokens, batch_loss):
    model = tiny_model(family, gqa, layers=4)
    reference = copy.deepcopy(model)
    report = Pruner(model, batch_loss, layers="all", attention=attention).prune_to(0.4)
    assert {kind for layer in report.removed.values() for kind in layer} == REMOVED_KINDS[attention, gqa]
    zero_removed(reference, report.removed)
    torch.testing.assert_close(logits(model, tokens), logits(reference, tokens), atol=1e-5, rtol=0)
    # the cut is real: fewer parameters, and the config describes the tensors
    config = model.config
    layer = model.model.layers[0]
    assert layer.self_attn.k_proj.weight.shape[0] == config.num_key_value_heads * config.head_dim
    assert layer.self_attn.q_proj.weight.shape[0] == config.num_attention_heads * config.head_dim
    assert layer.self_attn.num_key_value_groups == config.num_attention_heads // config.num_key_value_heads
    assert layer.mlp.down_proj.weight.shape[1] == config.intermediate_size == layer.mlp.down_proj.in_features
    assert not hasattr(config, "bpf_layer_sizes")
    if attention == "query_heads" and gqa:  # the KV heads stay, each keeps one of its two query heads
        assert (config.num_key_value_heads, config.num_attention_heads) == (2, 2)


def test_query_heads_are_removed_evenly_from_every_kv_group(tokens, batch_loss):
    model = tiny_model("qwen2", num_attention_heads=8, num_key_value_heads=2, hidden_size=64, layers=2)
    reference = copy.deepcopy(model)
    report = Pruner(model, batch_loss, layers="all", attention="query_heads").prune_to(0.35)
    for removed in report.removed.values():
        heads = removed["query"]
        assert len(heads) % 2 == 0 and sum(h < 4 for h in heads) == sum(h >= 4 for h in heads)
    assert model.config.num_key_value_heads == 2 and model.config.num_attention_heads in (2, 4, 6)
    zero_removed(reference, report.removed)
    torch.testing.assert_close(logits(model, tokens), logits(reference, tokens), atol=1e-5, rtol=0)
    # a cut that would leave the KV groups with different numbers of query heads is refused
    from bpf_prune.groups import layer_families
    from bpf_prune.surgery import slice_family

    query = layer_families(model, 0).query
    with pytest.raises(ValueError, match="every KV group must keep the same number of query heads"):
        slice_family(query, torch.arange(query.count - 1))


def test_qwen2_biases_and_qwen3_norms(tokens, batch_loss):
    qwen2 = tiny_model("qwen2")
    Pruner(qwen2, batch_loss, layers="all").prune_to(0.5)
    attn = qwen2.model.layers[0].self_attn
    assert attn.q_proj.bias.shape[0] == attn.q_proj.weight.shape[0]
    assert attn.k_proj.bias.shape[0] == attn.k_proj.weight.shape[0] == qwen2.config.num_key_value_heads * 8
    qwen3 = tiny_model("qwen3")
    norm = qwen3.model.layers[0].self_attn.q_norm.weight.clone()
    Pruner(qwen3, batch_loss, layers="all").prune_to(0.5)
    assert torch.equal(qwen3.model.layers[0].self_attn.q_norm.weight, norm)  # per head_dim, shared by heads


@pytest.mark.parametrize("attention", ["query_heads", "kv_groups"])
@pytest.mark.parametrize("allocation", ["uniform", "sensitivity", "global"])
def test_per_layer_sizes_are_recorded_and_exact(allocation, attention, tokens, batch_loss):
    model = tiny_model("qwen2", layers=8)  # "auto" keeps layers 0 and 7 dense
    reference = copy.deepcopy(model)
    report = Pruner(model, batch_loss, allocation=allocation, attention=attention).prune_to(0.3)
    assert 0 not in report.removed and 7 not in report.removed
    zero_removed(reference, report.removed)
    torch.testing.assert_close(logits(model, tokens), logits(reference, tokens), atol=1e-5, rtol=0)
    sizes = model.config.bpf_layer_sizes
    assert len(sizes) == 8 and sizes[0] == {
        "num_attention_heads": 4,
        "num_key_value_heads": 2,
        "intermediate_size": 64,
    }
    for block, size in zip(model.model.layers, sizes, strict=True):
        assert block.mlp.gate_proj.weight.shape[0] == size["intermediate_size"]
        assert block.self_attn.k_proj.weight.shape[0] == size["num_key_value_heads"] * 8
        assert block.self_attn.q_proj.weight.shape[0] == size["num_attention_heads"] * 8
    assert model.config.intermediate_size == 64 and model.config.head_dim == 8
    assert model.config.bpf_dense["prunable_layers"] == list(range(1, 7))
    out = model.generate(tokens[:1, :4], max_new_tokens=6, do_sample=False)
    ref = reference.generate(tokens[:1, :4], max_new_tokens=6, do_sample=False)
    assert torch.equal(out, ref)


def test_dtype_and_alignment_are_kept(tokens, batch_loss):
    model = tiny_model("llama", intermediate_size=96).to(torch.bfloat16)
    Pruner(model, batch_loss, layers="all", mlp_align=32).prune_to(0.3)
    assert all(p.dtype == torch.bfloat16 for p in model.parameters())
    assert model.config.intermediate_size % 32 == 0 and model.config.intermediate_size < 96
    assert torch.isfinite(logits(model, tokens)).all()


@pytest.mark.parametrize("attention", ["query_heads", "kv_groups"])
def test_lora_factors_are_sliced_and_merge_exactly(attention, tokens, batch_loss):
    peft = pytest.importorskip("peft")
    base = tiny_model("qwen2").double()  # float64: a merge's own rounding stays far below the tolerance
    lora = peft.get_peft_model(
        base,
        peft.LoraConfig(
            r=4, target_modules=["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "down_proj"]
        ),
    )
    with torch.no_grad():  # non-zero B so the adapters matter
        for name, param in lora.named_parameters():
            if "lora_B" in name:
                param.normal_(0, 0.3)
    reference = copy.deepcopy(lora)
    report = Pruner(lora, batch_loss, layers="all", attention=attention).prune_to(0.4)
    kind = "query" if attention == "query_heads" else "attention"
    assert any(kind in kinds for kinds in report.removed.values())
    zero_removed(reference.get_base_model(), report.removed)
    for index, kinds in report.removed.items():  # zero the adapters' share of removed groups too
        block = reference.get_base_model().model.layers[index]
        with torch.no_grad():
            for kv in kinds.get("attention", []):
                block.self_attn.o_proj.lora_A["default"].weight[:, kv * 16 : (kv + 1) * 16] = 0
            for head in kinds.get("query", []):
                block.self_attn.o_proj.lora_A["default"].weight[:, head * 8 : (head + 1) * 8] = 0
            for channel in kinds.get("mlp", []):
                block.mlp.down_proj.lora_A["default"].weight[:, channel] = 0
                block.mlp.gate_proj.lora_B["default"].weight[channel] = 0
    torch.testing.assert_close(logits(lora, tokens), logits(reference, tokens), atol=1e-10, rtol=0)
    q = lora.get_base_model().model.layers[0].self_attn.q_proj
    assert q.lora_B["default"].weight.shape[0] == q.base_layer.weight.shape[0] == q.out_features
    merged = lora.merge_and_unload()
    torch.testing.assert_close(logits(merged, tokens), logits(reference, tokens), atol=1e-10, rtol=0)
