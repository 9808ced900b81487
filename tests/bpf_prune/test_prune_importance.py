"""Scores follow their definitions and never touch training state."""

from __future__ import annotations

import copy

import pytest
import torch
from prune_helpers import tiny_model

from bpf_prune import next_token_loss, next_token_losses
from bpf_prune.groups import families
from bpf_prune.importance import family_scores


def manual_taylor(model, loss_fn, layer: int):
    """|w * dL/dw| summed per KV group and per MLP channel, from a plain backward pass on a copy."""
    model = copy.deepcopy(model)
    loss_fn(model).mean().backward()
    attn, mlp = model.model.layers[layer].self_attn, model.model.layers[layer].mlp
    s = {
        name: (p * p.grad).abs()
        for name, p in model.model.layers[layer].named_parameters()
        if p.grad is not None
    }
    q = s["self_attn.q_proj.weight"].sum(1) + s["self_attn.q_proj.bias"]
    k = s["self_attn.k_proj.weight"].sum(1) + s["self_attn.k_proj.bias"]
    v = s["self_attn.v_proj.weight"].sum(1) + s["self_attn.v_proj.bias"]
    o = s["self_attn.o_proj.weight"].sum(0)
    groups = attn.k_proj.weight.shape[0] // 8
    attention = sum(t.view(groups, -1).sum(1) for t in (q, k, v, o))
    channels = (
        s["mlp.gate_proj.weight"].sum(1) + s["mlp.up_proj.weight"].sum(1) + s["mlp.down_proj.weight"].sum(0)
    )
    assert channels.numel() == mlp.gate_proj.weight.shape[0]
    heads = attn.q_proj.weight.shape[0] // 8
    query = q.view(heads, -1).sum(1) + o.view(heads, -1).sum(1)
    return attention, channels, query


def test_taylor_param_first_matches_its_definition(batch_loss):
    model = tiny_model("qwen2")
    scores = family_scores(model, families(model, [1]), batch_loss)
    attention, channels, query = manual_taylor(model, batch_loss, 1)
    torch.testing.assert_close(scores[0], attention, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(scores[1], channels, rtol=1e-5, atol=1e-7)
    query_scores = family_scores(model, families(model, [1], "query_heads"), batch_loss)
    torch.testing.assert_close(query_scores[0], query, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(query_scores[1], channels, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("taylor", ["param_first", "param_mix"])
def test_scoring_leaves_grads_optimizer_modes_and_flags_alone(taylor, batch_loss):
    model = tiny_model("llama")
    model.train()
    model.model.layers[0].mlp.up_proj.weight.requires_grad_(False)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    batch_loss(model).mean().backward()
    optimizer.step()
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    state = copy.deepcopy(optimizer.state_dict())
    family_scores(model, families(model, [0, 1, 2]), batch_loss, taylor=taylor)
    assert model.training and all(m.training for m in model.modules())
    assert not model.model.layers[0].mlp.up_proj.weight.requires_grad
    assert {n: p.grad for n, p in model.named_parameters() if p.grad is not None}.keys() == grads.keys()
    assert all(torch.equal(p.grad, grads[n]) for n, p in model.named_parameters() if p.grad is not None)
    after = optimizer.state_dict()
    assert all(
        torch.equal(after["state"][i][k], state["state"][i][k])
        for i in state["state"]
        for k in state["state"][i]
    )


@pytest.mark.parametrize("taylor", ["param_first", "vectorize", "param_second", "param_mix"])
def test_every_variant_scores_every_group(taylor, batch_loss):
    model = tiny_model("mistral")
    scores = family_scores(model, families(model, [0]), batch_loss, taylor=taylor)
    assert [s.shape[0] for s in scores] == [2, 64]
    assert all(torch.isfinite(s).all() and (s >= 0).all() and s.sum() > 0 for s in scores)


def test_variants_differ_and_baselines_need_no_loss(batch_loss):
    model = tiny_model("llama")
    fams = families(model, [1])
    first = family_scores(model, fams, batch_loss)[1]
    vectorize = family_scores(model, fams, batch_loss, taylor="vectorize")[1]
    assert not torch.allclose(first, vectorize)
    assert (vectorize <= first + 1e-6).all()  # |sum| <= sum |.|
    magnitude = family_scores(model, fams, importance="magnitude")[1]
    expected = (
        model.model.layers[1].mlp.gate_proj.weight.abs().sum(1)
        + model.model.layers[1].mlp.up_proj.weight.abs().sum(1)
        + model.model.layers[1].mlp.down_proj.weight.abs().sum(0)
    )
    torch.testing.assert_close(magnitude, expected.detach())
    one = family_scores(model, fams, importance="random", generator=torch.Generator().manual_seed(3))
    two = family_scores(model, fams, importance="random", generator=torch.Generator().manual_seed(3))
    assert all(torch.equal(a, b) for a, b in zip(one, two, strict=True))


def test_bad_losses_are_refused(tokens):
    model = tiny_model("llama")
    fams = families(model, [0])
    with pytest.raises(ValueError, match="needs loss_fn"):
        family_scores(model, fams)
    with pytest.raises(TypeError, match="must return a scalar or 1-D tensor"):
        family_scores(model, fams, lambda m: 1.0)
    with pytest.raises(TypeError, match="must return a scalar or 1-D tensor"):
        family_scores(model, fams, lambda m: torch.tensor(2.0))
    with pytest.raises(ValueError, match="non-finite loss"):
        family_scores(model, fams, lambda m: m(tokens).logits.sum() * float("nan"))
    with pytest.raises(ValueError, match="importance='l2'"):
        family_scores(model, fams, importance="l2")


def test_next_token_loss_is_the_per_sample_causal_lm_loss(tokens):
    from bpf_prune import next_token_loss

    model = tiny_model("llama")
    mask = torch.ones_like(tokens)
    mask[1, -3:] = 0  # padding is ignored
    losses = next_token_loss({"input_ids": tokens, "attention_mask": mask})(model)
    for row in range(len(tokens)):
        kept = int(mask[row].sum())
        ids = tokens[row : row + 1, :kept]
        torch.testing.assert_close(losses[row], model(input_ids=ids, labels=ids).loss, rtol=1e-5, atol=1e-6)


def test_only_scored_weights_take_gradients_while_scoring(batch_loss):
    """The forward pass saves nothing for unscored parameters (the first prune's peak memory)."""
    model = tiny_model("llama")
    seen = []

    def recording_loss(m):
        seen.append({n for n, p in m.named_parameters() if p.requires_grad})
        return batch_loss(m)

    family_scores(model, families(model, [1]), recording_loss)
    assert seen and all(name.startswith("model.layers.1.") for name in seen[0])
    assert {"model.layers.1.mlp.up_proj.weight", "model.layers.1.self_attn.q_proj.weight"} <= seen[0]
    assert all(p.requires_grad for p in model.parameters())


@pytest.mark.parametrize("taylor", ["param_first", "param_mix"])
def test_calibration_in_parts_scores_as_the_whole_batch(taylor):
    tokens = torch.randint(0, 128, (5, 12), generator=torch.Generator().manual_seed(2))
    model = tiny_model("qwen2")
    whole = family_scores(
        model, families(model, [0, 1]), next_token_loss({"input_ids": tokens}), taylor=taylor
    )
    parts = next_token_losses({"input_ids": tokens}, micro_batch=2)
    assert len(parts) == 3
    for got, want in zip(
        family_scores(model, families(model, [0, 1]), parts, taylor=taylor), whole, strict=True
    ):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-7)
    assert all(p.grad is None for p in model.parameters())


def test_bad_calibration_parts_are_refused_before_scoring(batch_loss):
    model = tiny_model("llama")
    with pytest.raises(TypeError, match="non-empty sequence"):
        family_scores(model, families(model, [0]), [])
    with pytest.raises(TypeError, match="non-empty sequence"):
        family_scores(model, families(model, [0]), [batch_loss, "text"])
    with pytest.raises(TypeError, match="non-empty sequence"):
        family_scores(model, families(model, [0]), 5)
    with pytest.raises(ValueError, match="micro_batch=0"):
        next_token_losses({"input_ids": torch.zeros(2, 4, dtype=torch.long)}, micro_batch=0)
