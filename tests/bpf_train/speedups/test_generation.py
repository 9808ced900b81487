"""Generation that prefills each distinct prompt once gives exactly what plain generation gives."""

import contextlib

import pytest
import torch
from transformers import AutoModelForCausalLM, AutoTokenizer

from bpf_train.speedups.generation import share_prompt_forward, share_prompt_prefill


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


def _group_batch(tokenizer, completions: list[str], prompts: tuple[str, ...] = ("Drive at 3.5 m/s",)):
    """GRPO groups as TRL trains on them: each prompt, left-padded (two pads at least), then each completion,
    right-padded; the rows interleaved (prompt 0's first completion, prompt 1's first, ...), as TRL's
    shuffle leaves them."""
    encoded = [
        tokenizer(
            tokenizer.apply_chat_template(
                [{"role": "user", "content": text}], tokenize=False, add_generation_prompt=True
            ),
            add_special_tokens=False,
        )["input_ids"]
        for text in prompts
    ]
    rows = [tokenizer(text, add_special_tokens=False)["input_ids"] for text in completions]
    width, longest = max(map(len, rows)), max(map(len, encoded)) + 2
    pad = tokenizer.pad_token_id
    pairs = [(prompt, row) for row in rows for prompt in encoded]
    ids = torch.tensor(
        [[pad] * (longest - len(p)) + p + row + [pad] * (width - len(row)) for p, row in pairs]
    )
    mask = torch.tensor(
        [[0] * (longest - len(p)) + [1] * (len(p) + len(row)) + [0] * (width - len(row)) for p, row in pairs]
    )
    return ids, mask, width


def _completion_logps_and_grads(model, ids, mask, width):
    model.zero_grad()
    logits = model(input_ids=ids, attention_mask=mask).logits[:, -width - 1 : -1]
    logps = torch.log_softmax(logits, -1).gather(-1, ids[:, -width:, None]).squeeze(-1) * mask[:, -width:]
    (logps.sum(1) * torch.linspace(-1.0, 2.0, len(ids))).sum().backward()
    return logps.detach(), {
        name: p.grad.clone() for name, p in model.named_parameters() if p.grad is not None
    }


@contextlib.contextmanager
def _sharing(backbone):
    """``share_prompt_forward`` on ``backbone``, yielding the input shapes of its underlying calls."""
    calls = []
    inner = backbone.forward
    backbone.forward = lambda *a, **k: calls.append(k["input_ids"].shape) or inner(*a, **k)
    undo = share_prompt_forward(backbone)
    try:
        yield calls
    finally:
        undo()
        del backbone.forward


def _shared_pass_calls(model, ids, mask, width) -> list:
    """The shapes of the backbone calls of a shared training pass, checked to give the plain pass's
    log-probabilities and gradients."""
    model.train()
    plain_logps, plain_grads = _completion_logps_and_grads(model, ids, mask, width)
    try:
        with _sharing(model.model) as calls:
            shared_logps, shared_grads = _completion_logps_and_grads(model, ids, mask, width)
    finally:
        model.eval()
    torch.testing.assert_close(shared_logps, plain_logps, atol=1e-5, rtol=1e-5)
    assert shared_grads.keys() == plain_grads.keys()
    for name, grad in plain_grads.items():
        torch.testing.assert_close(shared_grads[name], grad, atol=1e-5, rtol=1e-4, msg=name)
    return calls


def test_shared_prompt_forward_gives_the_plain_log_probabilities_and_gradients(model_and_batch):
    model, tokenizer, _ = model_and_batch
    ids, mask, width = _group_batch(
        tokenizer, ["new_mpc_params = {'v_max': 3.5}", "I think", "new_mpc_params"]
    )
    prompt = ids.shape[1] - width  # padding and prompt; the completions differ from their first token
    # the prompt once, then every completion on its cache
    assert _shared_pass_calls(model, ids, mask, width) == [(1, prompt), (3, width)]


def test_shared_prompt_forward_runs_each_prompt_of_a_mixed_batch_once(model_and_batch):
    """Two groups' rows interleaved: each prompt runs once, its completions on its cache; exact as plain."""
    model, tokenizer, _ = model_and_batch
    prompts = ("Drive at 3.5 m/s", "Reverse the car, please, slowly")  # different lengths: different padding
    ids, mask, width = _group_batch(
        tokenizer, ["new_mpc_params = {'v_max': 3.5}", "I think", "Sure"], prompts
    )
    prompt = ids.shape[1] - width
    # prompt 0's rows (0, 2, 4), then prompt 1's (1, 3, 5)
    assert _shared_pass_calls(model, ids, mask, width) == [(1, prompt), (3, width)] * 2


def test_shared_prompt_forward_scores_without_gradients_as_the_plain_pass(model_and_batch):
    """The old policy's log-probabilities (``num_iterations`` > 1, no gradients) read the prompt once too."""
    model, tokenizer, _ = model_and_batch
    ids, mask, width = _group_batch(tokenizer, ["new_mpc_params = {'v_max': 3.5}", "I think", "Sure"])
    with torch.no_grad():
        plain = model(input_ids=ids, attention_mask=mask).logits
        with _sharing(model.model) as calls:
            shared = model(input_ids=ids, attention_mask=mask).logits
    assert calls == [(1, ids.shape[1] - width), (3, width)]
    torch.testing.assert_close(shared[mask.bool()], plain[mask.bool()], atol=1e-5, rtol=1e-5)


def test_shared_prompt_forward_leaves_other_calls_alone(model_and_batch):
    model, tokenizer, _ = model_and_batch
    ids, mask, _ = _group_batch(tokenizer, ["a b", "a c"])
    with _sharing(model.model) as calls:
        model(input_ids=ids, attention_mask=mask, use_cache=True)  # a cache asked for (generation)
        model(input_ids=ids[:1], attention_mask=mask[:1])  # one row
    assert calls == [ids.shape, (1, ids.shape[1])]
