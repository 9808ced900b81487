"""A step of the carried optimizer on the pruned model equals the original's step restricted to kept entries."""

from __future__ import annotations

import copy

import pytest
import torch
from prune_helpers import tiny_model, zero_removed

from bpf_prune import Pruner, load_pruned
from bpf_prune.groups import layer_families
from bpf_prune.surgery import element_index


def sgd_momentum(params):
    return torch.optim.SGD(params, lr=1e-1, momentum=0.9)


def train_step(model, optimizer, loss_fn):
    optimizer.zero_grad()
    loss_fn(model).mean().backward()
    optimizer.step()


def kept_view(reference, report, tensors=None):
    """The reference's parameters (or ``tensors`` shaped like them, by parameter name) restricted to the
    entries the pruned model kept, by name."""
    tensors = dict(reference.named_parameters()) if tensors is None else tensors
    views = dict(tensors)
    for index, kinds in report.removed.items():
        for family in layer_families(reference, index):
            drop = set(kinds.get(family.kind, []))
            if not drop:
                continue
            keep = torch.tensor([g for g in range(family.count) if g not in drop])
            for slot in family.slots:
                prefix = f"model.layers.{index}.{'mlp' if family.kind == 'mlp' else 'self_attn'}.{slot.name}"
                rows = element_index(keep, slot.width)
                views[f"{prefix}.weight"] = tensors[f"{prefix}.weight"].index_select(slot.axis, rows)
                if slot.axis == 0 and slot.linear.bias is not None:
                    views[f"{prefix}.bias"] = tensors[f"{prefix}.bias"].index_select(0, rows)
    return views


@pytest.mark.parametrize("attention", ["query_heads", "kv_groups"])
@pytest.mark.parametrize(
    "make",
    [
        lambda p: torch.optim.AdamW(p, lr=1e-2, weight_decay=0.1),
        lambda p: torch.optim.Adam(p, lr=1e-2, amsgrad=True),
        sgd_momentum,
    ],
    ids=["adamw", "adam-amsgrad", "sgd-momentum"],
)
def test_carried_step_equals_original_step_on_kept_entries(make, attention, batch_loss):
    model = tiny_model("qwen2", layers=3)
    optimizer = make(model.parameters())
    for _ in range(2):  # build up real optimizer state
        train_step(model, optimizer, batch_loss)
    reference = copy.deepcopy(model)
    ref_optimizer = make(reference.parameters())
    ref_optimizer.load_state_dict(copy.deepcopy(optimizer.state_dict()))  # step tensors are shared otherwise

    report = Pruner(model, batch_loss, layers="all", attention=attention).prune_to(0.4, optimizer=optimizer)
    assert {kind for kinds in report.removed.values() for kind in kinds} == {
        "query" if attention == "query_heads" else "attention",
        "mlp",
    }
    zero_removed(reference, report.removed)  # same function as the pruned model: same grads on kept entries
    ref_params = dict(reference.named_parameters())
    for key in ("exp_avg", "exp_avg_sq", "max_exp_avg_sq", "momentum_buffer"):  # the carried state, exactly
        moments = {
            n: ref_optimizer.state[p][key] for n, p in ref_params.items() if key in ref_optimizer.state[p]
        }
        if moments:
            views = kept_view(reference, report, moments)
            for name, param in model.named_parameters():
                assert torch.equal(optimizer.state[param][key], views[name]), (key, name)
    train_step(model, optimizer, batch_loss)
    train_step(reference, ref_optimizer, batch_loss)

    views = kept_view(reference, report)
    ref_state = {id(p): s for p, s in ref_optimizer.state.items()}
    checked = 0
    for name, param in model.named_parameters():
        # A key bias adds one constant to all of a query's scores, which softmax ignores: its gradient is zero
        # in exact arithmetic, so an adaptive step on it is amplified rounding noise, not comparable.
        if not (name.endswith("k_proj.bias") and make is not sgd_momentum):
            torch.testing.assert_close(param, views[name], atol=1e-6, rtol=1e-5, msg=name)
        state = optimizer.state[param]
        for key, value in state.items():
            if torch.is_tensor(value) and value.ndim:
                assert value.shape == param.shape
            elif key == "step":
                assert float(value) == float(ref_state[id(ref_params[name])][key]) == 3
        checked += 1
    assert checked == len(list(model.parameters()))


def test_pruned_layers_keep_training(batch_loss):
    model = tiny_model("llama")
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2)
    train_step(model, optimizer, batch_loss)
    Pruner(model, batch_loss, layers="all").prune_to(0.3, optimizer=optimizer)
    q = model.model.layers[1].self_attn.q_proj.weight
    down = model.model.layers[1].mlp.down_proj.weight
    before = q.detach().clone(), down.detach().clone()
    assert any(p is q for group in optimizer.param_groups for p in group["params"])
    train_step(model, optimizer, batch_loss)
    assert not torch.equal(q, before[0]) and not torch.equal(down, before[1])


def test_optimizer_with_factored_state_is_refused_before_anything_is_cut(tmp_path, tokens, batch_loss):
    model = tiny_model("llama", layers=8)
    optimizer = torch.optim.Adafactor(model.parameters(), lr=1e-2)
    train_step(model, optimizer, batch_loss)
    shapes, config = {n: p.shape for n, p in model.named_parameters()}, model.config.to_dict()
    with torch.no_grad():
        expected = model(tokens).logits
    with pytest.raises(ValueError, match=r"Adafactor state .* cannot be carried"):
        Pruner(model, batch_loss).prune_to(0.3, optimizer=optimizer)
    assert {n: p.shape for n, p in model.named_parameters()} == shapes and model.config.to_dict() == config
    model.save_pretrained(tmp_path)
    with torch.no_grad():
        assert torch.equal(load_pruned(tmp_path)(tokens).logits, expected)


def test_lora_factors_keep_training_after_pruning(batch_loss):
    peft = pytest.importorskip("peft")
    model = peft.get_peft_model(
        tiny_model("qwen2"), peft.LoraConfig(r=4, target_modules=["q_proj", "down_proj"])
    )
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    train_step(model, optimizer, batch_loss)
    Pruner(model, batch_loss, layers="all").prune_to(0.4, optimizer=optimizer)
    block = model.get_base_model().model.layers[1]
    factors = block.self_attn.q_proj.lora_B["default"].weight, block.mlp.down_proj.lora_A["default"].weight
    before = [f.detach().clone() for f in factors]
    assert factors[1].shape[1] == block.mlp.down_proj.base_layer.in_features < 64
    train_step(model, optimizer, batch_loss)
    assert all(not torch.equal(f, b) for f, b in zip(factors, before, strict=True))


def test_training_goes_on_while_a_graph_from_before_the_cut_is_alive(batch_loss):
    model = tiny_model("llama")
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2)
    loss = batch_loss(model).mean()  # a plain loop keeps the last step's graph alive in `loss`
    loss.backward()
    optimizer.step()
    Pruner(model, batch_loss, layers="all").prune_to(0.3, optimizer=optimizer)
    optimizer.zero_grad()
    batch_loss(model).mean().backward()
    optimizer.step()
    assert loss.grad_fn is not None and torch.isfinite(model.model.layers[0].mlp.down_proj.weight).all()
