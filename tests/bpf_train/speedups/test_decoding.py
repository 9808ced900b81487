"""Fast CPU decoding: the same tokens as plain generation, a cache that appends in place, layers restored."""

import pytest
import torch
from torch import nn
from transformers import AutoModelForCausalLM, AutoTokenizer
from transformers.cache_utils import DynamicLayer

from bpf_train.speedups.decoding import SKINNY_ROWS, GrowingLayer, fast_decoding
from bpf_train.speedups.generation import share_prompt_prefill


@pytest.fixture(scope="module")
def model_and_batch(tiny_model_dir):
    model = AutoModelForCausalLM.from_pretrained(tiny_model_dir).eval()
    tokenizer = AutoTokenizer.from_pretrained(tiny_model_dir)
    tokenizer.padding_side = "left"
    texts = [
        tokenizer.apply_chat_template(
            [{"role": "user", "content": p}], tokenize=False, add_generation_prompt=True
        )
        for p in ["Drive at 3.5 m/s", "Reverse the car, please, slowly"]
        for _ in range(2)
    ]
    return model, tokenizer, tokenizer(texts, return_tensors="pt", padding=True, add_special_tokens=False)


def _states(tokens: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    return torch.randn(2, 3, tokens, 4, generator=generator), torch.randn(
        2, 3, tokens, 4, generator=generator
    )


def test_growing_layer_holds_what_a_dynamic_layer_holds_and_appends_in_place():
    plain, growing = DynamicLayer(), GrowingLayer()
    for step, tokens in enumerate([5, 1, 1, 3, 1, 1, 1]):
        keys, values = _states(tokens, step)
        expected = plain.update(keys, values)
        before = growing.keys.data_ptr() if step else None
        got = growing.update(keys, values)
        assert all(torch.equal(a, b) for a, b in zip(expected, got, strict=True))
        if step in (2, 3, 4, 5):  # the first append made room for 12 tokens: none moves until the 13th
            assert got[0].data_ptr() == before
        elif step:
            assert got[0].data_ptr() != before
    assert growing.keys.shape[-2] == 13 and growing.buffers[0].shape[-2] >= 13
    for layer in (plain, growing):  # what replaces the tensors still works, then appends again
        layer.crop(-2)
        layer.batch_select_indices(torch.tensor([1, 1]))
        layer.update(*_states(2, 99))
    assert torch.equal(plain.keys, growing.keys) and torch.equal(plain.values, growing.values)


@pytest.mark.parametrize("sampled", [False, True])
@pytest.mark.parametrize("shared_prefill", [False, True])
def test_fast_decoding_generates_the_same_tokens(model_and_batch, sampled, shared_prefill):
    model, tokenizer, batch = model_and_batch
    options = {"max_new_tokens": 12, "pad_token_id": tokenizer.pad_token_id, "do_sample": sampled}
    options.update({"temperature": 1.0, "top_k": 0, "top_p": 1.0} if sampled else {})
    torch.manual_seed(0)
    plain = model.generate(**batch, **options)
    fast = fast_decoding(model, model.generate)
    if shared_prefill:
        fast = share_prompt_prefill(model, fast)
    torch.manual_seed(0)
    assert torch.equal(fast(**batch, **options), plain)


def test_linears_are_skinny_only_for_few_rows_and_only_during_the_call(model_and_batch):
    model, _, batch = model_and_batch
    linear = model.lm_head
    seen = []

    def generate(**kwargs):
        assert kwargs["cache"] if "cache" in kwargs else kwargs["past_key_values"]  # a cache is passed
        for rows in (1, SKINNY_ROWS, SKINNY_ROWS + 1):
            x = torch.randn(rows, linear.in_features)
            seen.append(
                (linear.forward(x), nn.functional.linear(x, linear.weight), (linear.weight @ x.t()).t())
            )
        raise RuntimeError("stop")

    with pytest.raises(RuntimeError, match="stop"):
        fast_decoding(model, generate)(**batch)
    assert all(torch.allclose(got, plain, atol=1e-5) for got, plain, _ in seen)
    assert all(torch.equal(got, skinny) for got, _, skinny in seen[:2])  # few rows: W @ x.T
    assert torch.equal(seen[-1][0], seen[-1][1])  # more: the plain product itself
    assert "forward" not in vars(linear)  # restored, even though generate raised
