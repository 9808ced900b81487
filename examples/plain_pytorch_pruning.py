"""Prune a causal LM inside a plain PyTorch training loop (no Trainer), then save and reload it.

The loop fine-tunes SmolLM2-135M-Instruct (the embedded model, or any Llama/Qwen2/Mistral/Qwen3 folder given
as argument) on a few sentences with AdamW and a linear LR schedule. A BPF-style schedule prunes 10% of the
prunable parameters after step 4 and 20% after step 8; the optimizer state follows the kept weights, the LR
schedule keeps its position, and training goes on. One to two minutes on 2 CPU cores.

    python examples/plain_pytorch_pruning.py [MODEL_DIR]
"""

from __future__ import annotations

import sys
import tempfile

import torch
from transformers import AutoModelForCausalLM, AutoTokenizer, get_linear_schedule_with_warmup

from bpf_prune import Pruner, calibration_batch, count_parameters, load_pruned, next_token_loss, schedules

TEXTS = [
    "Brake before the corner, turn in at the apex and accelerate on the exit.",
    "Keep the car in the middle of the track when the grip is low.",
    "On a long straight, use the full width of the track and the top speed.",
    "Lift off the throttle early when the next corner is tight.",
] * 8
STEPS = 12


def main(model_dir: str) -> None:
    tokenizer = AutoTokenizer.from_pretrained(model_dir)
    model = AutoModelForCausalLM.from_pretrained(model_dir, dtype=torch.float32).train()
    batch = calibration_batch(tokenizer, TEXTS, num_samples=4, seq_len=48)
    loss_fn = next_token_loss(batch)  # scoring loss; any closure model -> loss tensor works

    optimizer = torch.optim.AdamW(model.parameters(), lr=2e-5)
    scheduler = get_linear_schedule_with_warmup(optimizer, num_warmup_steps=2, num_training_steps=STEPS)
    schedule = schedules.custom([("sft", 4, 0.1), ("sft", 8, 0.2)], sft_steps=STEPS)
    pruner = Pruner(model, loss_fn)  # Taylor param_first, MLP channels, uniform allocation, 'auto' layers

    print(f"dense: {count_parameters(model):,} parameters")
    for step in range(1, STEPS + 1):
        optimizer.zero_grad()
        loss = loss_fn(model).mean()
        loss.backward()
        optimizer.step()
        scheduler.step()
        print(f"step {step:2d}  loss {loss.item():.3f}  lr {scheduler.get_last_lr()[0]:.2e}")
        ratio = schedule.ratio_at("sft", step)
        if ratio is not None:
            report = pruner.prune_to(ratio, optimizer=optimizer)  # the optimizer state is carried
            print(f"  {report.summary()}")

    with tempfile.TemporaryDirectory() as folder:
        model.save_pretrained(folder)  # per-layer sizes are recorded in config.bpf_layer_sizes
        reloaded = load_pruned(folder)
        tokens = batch["input_ids"][:1]
        with torch.no_grad():
            same = torch.equal(model.eval()(tokens).logits, reloaded(tokens).logits)
        print(
            f"reloaded with load_pruned: {count_parameters(reloaded):,} parameters, identical logits: {same}"
        )


if __name__ == "__main__":
    if len(sys.argv) > 1:
        main(sys.argv[1])
    else:
        from bpf_train.models import embedded_model_dir

        main(str(embedded_model_dir()))
