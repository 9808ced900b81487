"""Generation that prefills each distinct prompt once gives exactly what plain generation gives."""

import pytest
import torch
from transformers import AutoModelForCausalLM, AutoTokenizer

from bpf_train.generation import share_prompt_prefill


@pytest.fixture(scope="module")
def model_and_batch(tiny_model_dir):
    model = AutoModelForCausalLM.from_pretrained(tiny_model_dir).eval()
    tokenizer = AutoTokenizer.from_pretrained(tiny_model_dir)
    tokenizer.padding_side = "left"
    prompts = ["Drive at 3.5 m/s", "Reverse the car, please, slowly"]  # different lengths: left padding
    texts = [
        tokenizer.apply_chat_template(
            [{"role": "user", "content": p}], tokenize=False, add_generation_prompt=True
        )
        for p in prompts
        for _ in range(3)  # GRPO's groups: each prompt repeated
    ]
    batch = tokenizer(texts, return_tensors="pt", padding=True, add_special_tokens=False)
    return model, tokenizer, batch


@pytest.mark.parametrize("sampled", [False, True])
def test_shared_prefill_generates_the_same_tokens(model_and_batch, sampled):
    model, tokenizer, batch = model_and_batch
    options = {"max_new_tokens": 12, "pad_token_id": tokenizer.pad_token_id, "do_sample": sampled}
    options.update({"temperature": 1.0, "top_k": 0, "top_p": 1.0} if sampled else {})
    torch.manual_seed(0)
    plain = model.generate(**batch, **options)
    calls = []
    forward = model.forward
    model.forward = lambda *a, **k: calls.append(k["input_ids"].shape) or forward(*a, **k)
    try:
        torch.manual_seed(0)
        shared = share_prompt_prefill(model, model.generate)(**batch, **options)
    finally:
        del model.forward
    assert torch.equal(plain, shared)
    prompt = batch["input_ids"].shape[1]
    assert calls[0] == (2, prompt - 1)  # the prefill: each distinct prompt once
    assert all(shape[0] == 6 and shape[1] <= 1 for shape in calls[1:])  # then one token per row and step


def test_batches_without_repeats_and_other_calls_go_straight_through(model_and_batch):
    model, _, batch = model_and_batch
    seen = []
    wrapped = share_prompt_prefill(model, lambda *a, **k: seen.append((a, sorted(k))) or "plain")
    distinct = {key: value[::3] for key, value in batch.items()}
    assert wrapped(**distinct) == "plain" and seen[-1] == ((), ["attention_mask", "input_ids"])
    assert wrapped(batch["input_ids"]) == "plain" and seen[-1][1] == []
