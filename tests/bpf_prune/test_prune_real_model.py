"""The real SmolLM2-135M-Instruct, pruned by 10% with Taylor scores, still answers a chat prompt."""

from __future__ import annotations

import pytest
import torch

from bpf_prune import Pruner, calibration_batch, next_token_loss

CALIBRATION = [
    "The capital of France is Paris. Paris is known for the Eiffel Tower and the Louvre museum.",
    "Berlin is the capital of Germany, Madrid is the capital of Spain and Rome is the capital of Italy.",
    "Water boils at one hundred degrees Celsius at sea level, and ice melts at zero degrees.",
    "A car has four wheels, an engine and brakes. Drivers slow down before sharp corners.",
    "The sun rises in the east and sets in the west. The moon orbits the Earth once a month.",
    "Computers store data in memory and process it with a central processing unit.",
] * 3


def answer(model, tokenizer, question: str) -> str:
    inputs = tokenizer.apply_chat_template(
        [{"role": "user", "content": question}],
        add_generation_prompt=True,
        return_tensors="pt",
        return_dict=True,
    )
    with torch.no_grad():
        output = model.generate(**inputs, max_new_tokens=16, do_sample=False)
    return tokenizer.decode(output[0, inputs["input_ids"].shape[1] :], skip_special_tokens=True)


@pytest.mark.slow
def test_smollm2_pruned_by_ten_percent_still_knows_paris(embedded_model_dir):
    from transformers import AutoModelForCausalLM, AutoTokenizer

    tokenizer = AutoTokenizer.from_pretrained(embedded_model_dir)
    model = AutoModelForCausalLM.from_pretrained(embedded_model_dir, dtype=torch.float32)
    loss_fn = next_token_loss(calibration_batch(tokenizer, CALIBRATION, num_samples=4, seq_len=64))
    report = Pruner(model, loss_fn).prune_to(0.1)
    assert report.ratio == pytest.approx(0.1, abs=0.01) and report.params_after < 0.95 * report.params_before
    sizes = model.config.bpf_layer_sizes  # 'auto' keeps layers 0-3 and 28-29 of 30 dense
    assert sizes[0]["intermediate_size"] == sizes[29]["intermediate_size"] == 1536
    assert sizes[4]["intermediate_size"] < 1536
    assert "Paris" in answer(model, tokenizer, "What is the capital of France?")
