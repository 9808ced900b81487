"""What projecting only the labelled positions saves (``bpf_train.speedups.lm_head``): a training pass,
both ways.

    python benchmarks/bench_lm_head.py                           # the embedded SmolLM2-135M, 2 threads
    python benchmarks/bench_lm_head.py --model runs/x/sft/final --no-page --results /tmp/x.json  # a run's model
    python benchmarks/bench_lm_head.py --from-results            # the page's table again from the saved run

Two batches, as the CPU presets train on them, each run forward and backward through TRL's fused LM head
(``add_fused_lm_head``, what TRL's SFT and GRPO trainers call): one GRPO group (``--rows`` copies of a
training prompt, each with a ``--tokens``-token answer, the prompt read once as in training:
``bpf_train.speedups.generation.share_prompt_forward``) and one SFT micro-batch (``--rows`` different
prompts with their answers, right-padded). Only the answers are labelled. Each batch runs with the head
projecting every position (TRL's default on a CPU) and only the labelled ones, alternately, ``--repeats``
times; figures are the lower quartile of each one's times (the best of 3) and the largest difference of the
log-probabilities. Saves benchmarks/results/performance/bench_lm_head.json and writes its table into
docs/performance.md.
"""

from __future__ import annotations

import argparse
import contextlib
import time

import torch
from trl.trainer.utils import add_fused_lm_head

from bench_decode import load_model, training_prompt_ids
from bench_results import DOCS, RESULTS, add_arguments, add_model_arguments, measured, publish
from bpf_train.speedups.generation import share_prompt_forward
from bpf_train.speedups.lm_head import labelled_positions_only


def _batch(prompts: list[list[int]], tokens: int, pad: int) -> dict[str, torch.Tensor]:
    """Each prompt followed by ``tokens`` answer tokens (fixed, arbitrary ids), right-padded; answers labelled."""
    width = max(map(len, prompts)) + tokens
    ids = torch.full((len(prompts), width), pad)
    mask = torch.zeros_like(ids)
    labels = torch.full_like(ids, -100)
    answer = torch.arange(1000, 1000 + tokens)
    for row, prompt in enumerate(prompts):
        length = len(prompt) + tokens
        ids[row, :length] = torch.cat([torch.tensor(prompt), answer])
        mask[row, :length] = 1
        labels[row, len(prompt) : length] = answer
    return {"input_ids": ids, "attention_mask": mask, "labels": labels}


def _pass(model, batch) -> torch.Tensor:
    model.zero_grad(set_to_none=True)
    out = model(**batch, fused_lm_head=True)
    (-out.log_probs.sum() - 0.01 * out.entropy.sum()).backward()
    return out.log_probs.detach()


def training_batches(model_spec: str, rows: int, tokens: int, repeats: int, threads: int, temperature: float):
    """The model in training mode with TRL's fused LM head, the record's header, and the two batches as
    ``(name, batch, prompt read once)``: the GRPO group while its prompt is read once, then the SFT
    micro-batch after prompt sharing is undone."""
    torch.set_num_threads(threads)
    model, tokenizer = load_model(model_spec)
    model.train()
    add_fused_lm_head(model, temperature=temperature, outputs=("log_probs", "entropy"))
    pad = tokenizer.pad_token_id
    header = {
        "model": model_spec, "params": sum(p.numel() for p in model.parameters()), "threads": threads,
        "rows": rows, "tokens": tokens, "repeats": repeats, "batches": [],
    }  # fmt: skip

    def batches():
        unshare = share_prompt_forward(model.base_model)
        yield "GRPO group", _batch([training_prompt_ids(tokenizer, 0)] * rows, tokens, pad), True
        unshare()
        micro_batch = _batch([training_prompt_ids(tokenizer, seed) for seed in range(rows)], tokens, pad)
        yield "SFT micro-batch", micro_batch, False

    return model, header, batches()


def measure(model_spec: str, rows: int, tokens: int, repeats: int, threads: int) -> dict:
    """Both batches' training-pass times with the head over every position and over the labelled ones."""
    model, results, batches = training_batches(model_spec, rows, tokens, repeats, threads, 0.7)
    for name, batch, shared in batches:
        times = {False: [], True: []}
        log_probs = {}
        for _ in range(repeats):
            for compact in (False, True):
                with labelled_positions_only() if compact else contextlib.nullcontext():
                    start = time.perf_counter()
                    log_probs[compact] = _pass(model, batch)
                    times[compact].append(time.perf_counter() - start)
        every, labelled = (sorted(times[c])[len(times[c]) // 4] for c in (False, True))
        results["batches"].append({
            "batch": name, "width": batch["input_ids"].shape[1], "prompt_read_once": shared,
            "every_position_s": every, "labelled_only_s": labelled,
            "max_abs_log_prob_difference": (log_probs[True] - log_probs[False]).abs().max().item(),
        })  # fmt: skip
    return results


def describe(results: dict) -> str:
    """The page's line on the model, threads and batches."""
    return (
        f"`{results['model']}`, {results['params'] / 1e6:.1f} M parameters, {results['threads']} threads; "
        f"forward and backward through TRL's fused LM head, {results['rows']} rows with {results['tokens']} "
        f"labelled answer tokens each; lower quartile of {results['repeats']} runs."
    )


def batch_label(results: dict, batch: dict) -> str:
    """A batch's name and shape, e.g. ``GRPO group (4 x 349 tokens, the prompt read once)``."""
    shape = f"{results['rows']} x {batch['width']} tokens" + (
        ", the prompt read once" if batch["prompt_read_once"] else ""
    )
    return f"{batch['batch']} ({shape})"


def page_table(results: dict) -> str:
    """Each batch's training pass with the head over every position and over the labelled ones."""
    lines = [
        describe(results),
        "",
        "| batch | every position | labelled only | ratio | largest log-probability difference |",
        "|---|---:|---:|---:|---:|",
    ]
    for batch in results["batches"]:
        every, labelled = batch["every_position_s"], batch["labelled_only_s"]
        lines.append(
            f"| {batch_label(results, batch)} | {every:.2f} s | {labelled:.2f} s | {every / labelled:.2f} "
            f"| {batch['max_abs_log_prob_difference']:.1e} |"
        )
    return "\n".join(lines)


def add_batch_arguments(parser: argparse.ArgumentParser) -> None:
    """The model and the two batches' shape: ``--model``, ``--rows``, ``--tokens``, ``--repeats``, ``--threads``."""
    add_model_arguments(
        parser,
        rows_help="rows per batch (GRPO's group, SFT's micro-batch)",
        tokens_help="answer tokens per row",
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_batch_arguments(parser)
    add_arguments(parser, RESULTS / "performance" / "bench_lm_head.json", DOCS / "performance.md")
    args = parser.parse_args(argv)
    results = measured(args, lambda: measure(args.model, args.rows, args.tokens, args.repeats, args.threads))
    publish(args, {"bench_lm_head": page_table(results)})


if __name__ == "__main__":
    main()
