"""prune_to: cumulative ratios, allocation, alignment, unstructured masks and clear errors."""

from __future__ import annotations

import copy
import warnings

import pytest
import torch
from prune_helpers import tiny_model

from bpf_prune import Pruner, count_parameters, default_prunable_layers


def test_default_prunable_layers_scale_with_depth():
    assert default_prunable_layers(32) == list(range(4, 30))  # LLM-Pruner's 4..30 of 32
    assert default_prunable_layers(30) == list(range(4, 28))  # SmolLM2-135M
    assert default_prunable_layers(2) == [0, 1]
    assert default_prunable_layers(8) == list(range(1, 7))


def test_cumulative_ratios_are_reached_and_reported(batch_loss):
    model = tiny_model("llama", layers=4, intermediate_size=128)
    dense = count_parameters(model)
    pruner = Pruner(model, batch_loss, layers="all")
    last = 0.0
    for target in (0.1, 0.2, 0.3, 0.45):
        report = pruner.prune_to(target)
        assert abs(report.ratio - target) < 0.03 and report.ratio > last
        assert report.params_after == count_parameters(model) < report.params_before
        assert report.ratio_of_all == pytest.approx(1 - report.params_after / dense)
        assert report.ratio_of_all < report.ratio  # embeddings and norms are never pruned
        last = report.ratio
    assert "pruned to" in report.summary() and report.as_log()["prune/ratio"] == report.ratio


def test_a_new_pruner_keeps_counting_from_the_dense_model(batch_loss):
    model = tiny_model("qwen2", layers=8)
    first = Pruner(model, batch_loss).prune_to(0.15)
    second = Pruner(model, batch_loss)  # e.g. the RL stage after SFT
    assert second.ratio == pytest.approx(first.ratio)
    report = second.prune_to(0.3)
    assert report.ratio == pytest.approx(0.3, abs=0.03)
    assert set(report.removed) <= set(range(1, 7))
    with pytest.raises(ValueError, match="was pruned with prunable layers"):
        Pruner(model, batch_loss, layers="all")


@pytest.mark.parametrize("attention", ["none", "query_heads", "kv_groups"])
def test_uniform_allocation_never_overshoots(attention, batch_loss):
    model = tiny_model("qwen2", layers=4, intermediate_size=128, num_attention_heads=8, hidden_size=64)
    pruner = Pruner(model, batch_loss, layers="all", attention=attention)
    one_channel = 3 * 64 / pruner.prunable_counts()[0] * 4  # one MLP channel in every layer
    for target in (0.1, 0.2, 0.3, 0.45):
        report = pruner.prune_to(target)
        assert target - 0.05 < report.ratio <= target + one_channel, (target, report.ratio)
        sizes = {(b.self_attn.q_proj.weight.shape, b.mlp.gate_proj.weight.shape) for b in model.model.layers}
        assert len(sizes) == 1  # every prunable layer keeps the same shape
    # in one cut (earlier cuts leave the MLP too small to make up for a whole KV group: it then stays)
    model = tiny_model("qwen2", layers=4, intermediate_size=128, num_attention_heads=8, hidden_size=64)
    Pruner(model, batch_loss, layers="all", attention=attention).prune_to(0.45)
    layer = model.model.layers[0].self_attn
    q_rows, kv_rows = layer.q_proj.weight.shape[0], layer.k_proj.weight.shape[0]
    assert (q_rows, kv_rows) == {"none": (64, 16), "query_heads": (32, 16), "kv_groups": (32, 8)}[attention]


def test_mlp_only_pruning_stops_short_of_an_unreachable_ratio(batch_loss):
    model = tiny_model("llama", layers=2)
    report = Pruner(model, batch_loss, layers="all", attention="none").prune_to(0.9)
    assert report.ratio < 0.9 and model.model.layers[0].mlp.gate_proj.weight.shape[0] == 1
    assert model.model.layers[0].self_attn.q_proj.weight.shape[0] == 32


@pytest.mark.parametrize("attention", ["none", "query_heads"])
def test_sensitivity_allocation_spreads_by_layer_cost_and_keeps_counting(attention, batch_loss):
    model = tiny_model("llama", layers=6, intermediate_size=128)
    pruner = Pruner(model, batch_loss, layers="all", allocation="sensitivity", attention=attention)
    report = pruner.prune_to(0.2)
    assert report.ratio == pytest.approx(0.2, abs=0.02)
    sizes = [layer.mlp.gate_proj.weight.shape[0] for layer in model.model.layers]
    assert len(set(sizes)) > 1  # the layers' Taylor costs differ
    report = pruner.prune_to(0.35)
    assert report.ratio == pytest.approx(0.35, abs=0.02)
    assert all(
        layer.mlp.gate_proj.weight.shape[0] <= size
        for layer, size in zip(model.model.layers, sizes, strict=True)
    )


def test_global_allocation_ranks_across_layers(batch_loss):
    model = tiny_model("llama", layers=4, intermediate_size=128)
    report = Pruner(model, batch_loss, layers="all", allocation="global").prune_to(0.3)
    assert report.ratio == pytest.approx(0.3, abs=0.02)
    sizes = [layer.mlp.gate_proj.weight.shape[0] for layer in model.model.layers]
    assert len(set(sizes)) > 1  # Taylor scores are not spread evenly over layers


def test_alignment_rounds_kept_sizes(batch_loss):
    model = tiny_model("llama", layers=2, intermediate_size=256)
    pruner = Pruner(model, batch_loss, layers="all", mlp_align=64)
    for target in (0.1, 0.2, 0.3, 0.45):
        pruner.prune_to(target)
        assert all(layer.mlp.gate_proj.weight.shape[0] % 64 == 0 for layer in model.model.layers)
    model = tiny_model("llama", layers=4, intermediate_size=256)
    Pruner(model, batch_loss, layers="all", allocation="global", mlp_align=32).prune_to(0.4)
    assert all(layer.mlp.gate_proj.weight.shape[0] % 32 == 0 for layer in model.model.layers)


def test_lower_ratio_removes_nothing_and_warns(batch_loss):
    model = tiny_model("llama")
    pruner = Pruner(model, batch_loss, layers="all")
    pruner.prune_to(0.3)
    with pytest.warns(UserWarning, match="already pruned"):
        report = pruner.prune_to(0.1)
    assert report.params_after == report.params_before


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"importance": "fisher"}, ValueError, "importance='fisher': choose one of"),
        ({"taylor": "first"}, ValueError, "taylor='first': choose one of"),
        ({"allocation": "greedy"}, ValueError, "allocation='greedy'"),
        ({"attention": "heads"}, ValueError, "attention='heads': choose one of"),
        ({"mode": "sparse"}, ValueError, "mode='sparse'"),
        ({"mlp_align": 0}, ValueError, "mlp_align=0: must be a positive integer"),
        ({"layers": [0, 9]}, ValueError, r"indices must be integers in \[0, 3\)"),
        ({"layers": "middle"}, ValueError, "layers='middle'"),
        ({"ratio": 0.5}, TypeError, r"unknown pruning option\(s\) \['ratio'\]"),
    ],
)
def test_bad_options_say_what_is_wrong(kwargs, error, message, batch_loss):
    with pytest.raises(error, match=message):
        Pruner(tiny_model("llama"), batch_loss, **kwargs)


@pytest.mark.parametrize("ratio", [1.0, -0.1, 1.5, "0.3", True])
def test_bad_ratios_are_refused(ratio, batch_loss):
    with pytest.raises(ValueError, match=r"must be a number in \[0, 1\)"):
        Pruner(tiny_model("llama"), batch_loss, layers="all").prune_to(ratio)


def test_taylor_without_loss_and_unsupported_models_are_refused():
    with pytest.raises(ValueError, match="importance='taylor' needs loss_fn"):
        Pruner(tiny_model("llama"))
    from transformers import GPT2Config, GPT2LMHeadModel

    gpt2 = GPT2LMHeadModel(GPT2Config(n_embd=32, n_layer=2, n_head=2, vocab_size=64))
    with pytest.raises(ValueError, match="no decoder layers with 'self_attn' and 'mlp'"):
        Pruner(gpt2, importance="magnitude")


@pytest.mark.parametrize("allocation", ["uniform", "global"])
def test_unstructured_masks_grow_and_survive_training(allocation, batch_loss):
    model = tiny_model("llama")
    dense = copy.deepcopy(model)
    pruner = Pruner(model, batch_loss, layers="all", mode="unstructured", allocation=allocation)
    pruner.prune_to(0.3)
    assert pruner.ratio == pytest.approx(0.3, abs=1e-3)
    masks = {m: mask.clone() for m, mask in pruner.masks.items()}
    report = pruner.prune_to(0.5)
    assert pruner.ratio == pytest.approx(0.5, abs=1e-3)
    assert not any((mask & ~masks[m]).any() for m, mask in pruner.masks.items())  # pruned stays pruned
    assert report.params_after == count_parameters(dense) - sum(
        int((~m).sum()) for m in pruner.masks.values()
    )
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2)
    batch_loss(model).mean().backward()
    optimizer.step()
    pruner.apply_masks()
    assert pruner.ratio == pytest.approx(0.5, abs=1e-3)
    q = model.model.layers[0].self_attn.q_proj.weight
    assert torch.equal(q == 0, ~pruner.masks[model.model.layers[0].self_attn.q_proj])
    # exact zeros count as pruned for a new pruner (SFT masks carried into RL)
    assert Pruner(model, batch_loss, layers="all", mode="unstructured").ratio == pytest.approx(0.5, abs=1e-3)


def test_a_ratio_that_cannot_be_reached_warns(batch_loss):
    pruner = Pruner(tiny_model("llama"), batch_loss, layers="all", attention="kv_groups")
    with pytest.warns(UserWarning, match=r"prune_to\(0.99\) reached 0\.82\d+ .* short of the target"):
        pruner.prune_to(0.99)  # every layer keeps one KV group and one MLP channel
    pruner = Pruner(tiny_model("llama"), batch_loss, layers="all", mlp_align=32)
    with pytest.warns(
        UserWarning, match=r"prune_to\(0.3\) reached 0\.333\d* .* past the target .* mlp_align=32"
    ):
        pruner.prune_to(0.3)  # 64 channels keep 32 or 64: the nearest multiple removes more than asked
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        report = Pruner(tiny_model("llama"), batch_loss, layers="all").prune_to(0.3)
    assert abs(report.ratio - 0.3) <= 0.01
