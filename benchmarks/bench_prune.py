"""Benchmark bpf_prune on the real SmolLM2-135M-Instruct (the embedded model), on CPU.

1. Score + surgery: for each ratio, a fresh model is Taylor-scored on 8 x 128 calibration tokens and pruned
   (default: uniform allocation, 'auto' layers). Reported: wall time, peak extra memory (RSS sampled every
   5 ms), parameters before/after, transformers forward throughput pruned vs dense (batch 2 x 128, no grad,
   best of 8, interleaved), and the greedy answer to "What is the capital of France?".
2. An event inside training: HF Trainer with AdamW, batch 8 x 128, a BPFCallback event at step 2 of 4.
   Reported: median training step, the event's time, and their ratio (target <= 2).

Targets: score + surgery <= 30 s; one event <= 2 training steps.
Run: ``python benchmarks/bench_prune.py`` (6-12 minutes on 2 shared cores).
"""

from __future__ import annotations

import argparse
import copy
import math
import os
import statistics
import threading
import time

import psutil
import torch
from transformers import AutoModelForCausalLM, AutoTokenizer, Trainer, TrainerCallback, TrainingArguments

from bpf_prune import BPFCallback, Pruner, calibration_batch, count_parameters, next_token_loss, schedules
from bpf_train.models import embedded_model_dir

CALIBRATION = [
    "The capital of France is Paris, a city on the Seine known for its museums, cafes and the Eiffel Tower.",
    "To make bread, mix flour, water, salt and yeast, knead the dough, let it rise, then bake it until golden.",
    "A race car brakes late before a corner, turns in at the apex and accelerates early on the exit.",
    "Photosynthesis lets plants turn sunlight, water and carbon dioxide into sugar and oxygen.",
    "In Python, a list comprehension builds a new list from an iterable in a single readable expression.",
    "The Pacific is the largest ocean on Earth; it covers more area than all of the land combined.",
    "Good sleep, regular exercise and a varied diet are the foundations of long-term health.",
    "The stock market rose on Tuesday after the central bank kept interest rates unchanged.",
    "Shakespeare wrote Hamlet, Macbeth and Romeo and Juliet, plays still performed around the world.",
    "An electric motor turns electrical energy into motion using magnetic fields and a rotating coil.",
    "User: How do I reverse a string in Python? Assistant: Use slicing with a negative step: text[::-1].",
    "User: What is the boiling point of water? Assistant: At sea level water boils at 100 degrees Celsius.",
]
QUESTION = "What is the capital of France?"


class PeakMemory:
    """Peak resident memory above the level at entry, sampled in a background thread."""

    def __enter__(self):
        self.process = psutil.Process()
        self.start = self.peak = self.process.memory_info().rss
        self.running = True
        self.thread = threading.Thread(target=self._sample, daemon=True)
        self.thread.start()
        return self

    def _sample(self):
        while self.running:
            self.peak = max(self.peak, self.process.memory_info().rss)
            time.sleep(0.005)

    def __exit__(self, *exc):
        self.running = False
        self.thread.join()
        self.extra_mib = (self.peak - self.start) / 2**20


def load(path):
    return AutoModelForCausalLM.from_pretrained(path, dtype=torch.float32).eval()


def forward_throughput(models, tokens: torch.Tensor, repeats: int) -> list[float]:
    """Tokens/s of a no-grad forward pass for each model: best of ``repeats``, the models interleaved."""
    best = [math.inf] * len(models)
    with torch.no_grad():
        for model in models:  # warm-up
            model(tokens)
        for _ in range(repeats):
            for index, model in enumerate(models):
                start = time.perf_counter()
                model(tokens)
                best[index] = min(best[index], time.perf_counter() - start)
    return [tokens.numel() / seconds for seconds in best]


def answer(model, tokenizer) -> str:
    inputs = tokenizer.apply_chat_template(
        [{"role": "user", "content": QUESTION}],
        add_generation_prompt=True,
        return_tensors="pt",
        return_dict=True,
    )
    with torch.no_grad():
        output = model.generate(**inputs, max_new_tokens=16, do_sample=False)
    return tokenizer.decode(output[0, inputs["input_ids"].shape[1] :], skip_special_tokens=True).strip()


def bench_pruning(path, tokenizer, batch, ratios, repeats, throughput_batch):
    dense = load(path)
    loss_fn = next_token_loss(batch)
    loss_fn(dense).mean().backward()  # warm-up: the first backward pass of a process allocates its pools
    dense.zero_grad(set_to_none=True)
    print(f"dense: {count_parameters(dense):,} params, answer {answer(dense, tokenizer)!r}")
    print(
        "\n| ratio (prunable) | of all params | params after | score+surgery s | peak extra MiB "
        "| forward tok/s pruned / dense | speed-up | greedy answer |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for ratio in ratios:
        model = copy.deepcopy(dense)
        with PeakMemory() as memory:
            report = Pruner(model, loss_fn).prune_to(ratio)
        tps, dense_tps = forward_throughput([model, dense], batch["input_ids"][:throughput_batch], repeats)
        print(
            f"| {report.ratio:.3f} | {report.ratio_of_all:.3f} | {report.params_after:,} | {report.seconds:.1f} "
            f"| {memory.extra_mib:.0f} | {tps:,.0f} / {dense_tps:,.0f} | {tps / dense_tps:.2f}x "
            f"| {answer(model, tokenizer)!r} |"
        )
        del model


class StepTimer(TrainerCallback):
    """Wall time of each optimizer step, from on_step_begin to on_step_end (before pruning callbacks run)."""

    def __init__(self):
        self.times = {}

    def on_step_begin(self, args, state, control, **kwargs):
        self.start = time.perf_counter()

    def on_step_end(self, args, state, control, **kwargs):
        self.times[state.global_step] = time.perf_counter() - self.start


def bench_training_event(path, tokenizer, batch, steps: int, output_dir: str):
    model = load(path).train()
    rows = [{"input_ids": ids, "labels": ids} for ids in batch["input_ids"]]
    timer = StepTimer()
    event_step = steps // 2
    bpf = BPFCallback(
        schedules.custom([("sft", event_step, 0.1)], sft_steps=steps),
        stage="sft",
        loss_fn=next_token_loss(batch),
    )
    args = TrainingArguments(
        output_dir,
        max_steps=steps,
        per_device_train_batch_size=len(rows),
        learning_rate=1e-5,
        use_cpu=True,
        bf16=False,
        report_to="none",
        save_strategy="no",
        logging_steps=1,
        disable_tqdm=True,
    )
    Trainer(model, args, train_dataset=rows, callbacks=[timer, bpf]).train()
    step = statistics.median(timer.times.values())
    event = bpf.reports[0].seconds
    print(
        f"\ntraining step (AdamW, batch {tuple(batch['input_ids'].shape)}): median {step:.1f} s over {steps} steps "
        f"({', '.join(f'{t:.1f}' for t in timer.times.values())})"
    )
    print(f"pruning event at step {event_step} ({bpf.reports[0].summary()})")
    print(f"event / training step = {event / step:.2f} (target <= 2)")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ratios", type=float, nargs="+", default=[0.1, 0.2, 0.3, 0.45])
    parser.add_argument("--samples", type=int, default=8)
    parser.add_argument("--seq-len", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=8, help="timed forward passes per model (best counts)")
    parser.add_argument(
        "--throughput-batch", type=int, default=2, help="sequences of seq-len per forward pass"
    )
    parser.add_argument("--train-steps", type=int, default=4)
    parser.add_argument("--output-dir", default="/tmp/bench_prune")
    args = parser.parse_args()
    torch.manual_seed(0)
    path = embedded_model_dir()
    tokenizer = AutoTokenizer.from_pretrained(path)
    batch = calibration_batch(tokenizer, CALIBRATION * 8, num_samples=args.samples, seq_len=args.seq_len)
    print(
        f"SmolLM2-135M-Instruct, calibration {args.samples} x {args.seq_len} tokens, "
        f"{torch.get_num_threads()} threads, torch {torch.__version__}, load average {os.getloadavg()[0]:.1f}"
    )
    bench_pruning(path, tokenizer, batch, args.ratios, args.repeats, args.throughput_batch)
    bench_training_event(path, tokenizer, batch, args.train_steps, args.output_dir)


if __name__ == "__main__":
    main()
