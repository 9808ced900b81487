"""What ``--mixed-precision bf16`` saves and what it changes: a training pass in float32 and under bfloat16
autocast, side by side.

    python benchmarks/bench_mixed_precision.py                 # the embedded SmolLM2-135M, cpu-rl's shape
    python benchmarks/bench_mixed_precision.py --rows 4 --tokens 82 --results \
        benchmarks/results/performance/bench_mixed_precision-4.json    # cpu-quick's shape
    python benchmarks/bench_mixed_precision.py --from-results  # the page's table again from the saved run

The two batches of ``bench_lm_head.py`` (a GRPO group, its prompt read once, and an SFT micro-batch of
``--rows`` rows with ``--tokens`` labelled answer tokens), each run forward and backward through TRL's fused
LM head projecting the labelled positions, as the trainers run them: in float32, then under
``torch.autocast('cpu', torch.bfloat16)`` (what the run option does to the training passes), alternately,
``--repeats`` times. Figures are the lower quartile of each one's times, the largest difference of the
answers' log-probabilities, and the cosine between the two passes' gradients (all weights as one vector).
Saves benchmarks/results/performance/bench_mixed_precision.json (``--results``) and writes its table into
docs/performance.md, in the block named as the results file.
"""

from __future__ import annotations

import argparse
import time

import torch

from bench_lm_head import _pass, add_batch_arguments, batch_label, describe, training_batches
from bench_results import DOCS, RESULTS, add_arguments, measured, publish
from bpf_train.speedups.lm_head import labelled_positions_only


def _gradient(model) -> list[torch.Tensor]:
    return [p.grad.clone() for p in model.parameters() if p.grad is not None]


def _cosine(a: list[torch.Tensor], b: list[torch.Tensor]) -> float:
    """Cosine between two gradients, each a list of tensors taken as one vector (sums in float64)."""
    dot = sum((x.double() * y.double()).sum() for x, y in zip(a, b, strict=True))
    norms = [sum((x.double() ** 2).sum() for x in g).sqrt() for g in (a, b)]
    return (dot / (norms[0] * norms[1])).item()


def measure(model_spec: str, rows: int, tokens: int, repeats: int, threads: int) -> dict:
    """Both batches' training-pass times, log-probabilities and gradients in float32 and in bfloat16."""
    model, results, batches = training_batches(model_spec, rows, tokens, repeats, threads, 1.0)
    with labelled_positions_only():
        for name, batch, shared in batches:
            times, log_probs, gradients = {False: [], True: []}, {}, {}
            for _ in range(repeats):
                for bf16 in (False, True):
                    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                        start = time.perf_counter()
                        log_probs[bf16] = _pass(model, batch).float()
                        times[bf16].append(time.perf_counter() - start)
                    gradients[bf16] = _gradient(model)
            fp32, bf16 = (sorted(times[b])[len(times[b]) // 4] for b in (False, True))
            difference = (log_probs[True] - log_probs[False]).abs()
            results["batches"].append({
                "batch": name, "width": batch["input_ids"].shape[1], "prompt_read_once": shared,
                "float32_s": fp32, "bfloat16_s": bf16,
                "max_abs_log_prob_difference": difference.max().item(),
                "mean_abs_log_prob_difference": difference.mean().item(),
                "gradient_cosine": _cosine(gradients[True], gradients[False]),
            })  # fmt: skip
    return results


def page_table(results: dict) -> str:
    """Each batch's training pass in float32 and under bfloat16 autocast."""
    lines = [
        describe(results),
        "",
        "| batch | float32 | bfloat16 autocast | ratio | log-probability difference, mean / largest "
        "| gradient cosine |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for batch in results["batches"]:
        fp32, bf16 = batch["float32_s"], batch["bfloat16_s"]
        lines.append(
            f"| {batch_label(results, batch)} | {fp32:.2f} s | {bf16:.2f} s | {fp32 / bf16:.2f} "
            f"| {batch['mean_abs_log_prob_difference']:.3f} / {batch['max_abs_log_prob_difference']:.2f} "
            f"| {batch['gradient_cosine']:.4f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_batch_arguments(parser)
    parser.set_defaults(rows=16, tokens=131)
    add_arguments(parser, RESULTS / "performance" / "bench_mixed_precision.json", DOCS / "performance.md")
    args = parser.parse_args(argv)
    results = measured(args, lambda: measure(args.model, args.rows, args.tokens, args.repeats, args.threads))
    publish(args, {args.results.stem: page_table(results)})


if __name__ == "__main__":
    main()
