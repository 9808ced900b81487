"""The paper's deployment table (Tables 1-2) and cascade latency (Fig. 6) on this machine, with llama.cpp.

1. Models: the real SmolLM2-135M-Instruct, dense and BPF-pruned (Taylor scores on racing prompts, uniform
   allocation over the 'auto' layers) to 10/20/30/45% of the prunable parameters, pruned cumulatively as BPF
   does. Two pruned variants per ratio:
   - ``pad``: kept MLP widths are free (``mlp_align=1``); the export's alignment pass zero-pads them to
     multiples of 256 (the paper's compilation pass);
   - ``aligned``: alignment-aware pruning (``mlp_align=256``): already aligned, nothing to pad.
   and, to show what the pass avoids, ``no-pad``: the free widths exported as they are.
   Every model is exported to GGUF and quantized to Q5_K_M with llama.cpp's quantizer.
2. Throughput, llama-bench style: prefill of ``--n-prompt`` random tokens in one batch, then ``--n-gen`` tokens
   decoded one at a time; ``--repetitions`` rounds over all models in turn, median reported.
   Target: decode speedup >= 0.9 x the ratio of weight bytes (decode reads every weight once per token).
   Rates are by wall clock (llama-bench's) and per CPU-second of the process; with one llama.cpp thread
   the second is what an idle machine's wall clock would show, and other work on the shared cores barely
   moves it, so the target is checked on it.
3. Cascade latency: decision then MPC on llama.cpp, both modules at the same ratio, on racing prompts built
   with ``racellm_env.prompts`` from simulated state histories; tokens generated and seconds per stage; the
   models side by side, case by case (``bpf_train.deploy.run_cascades``).
   These models are not fine-tuned, so their text is not meaningful: the table shows the measurement
   (how output length moves end-to-end latency), not task quality.

Run: ``python benchmarks/bench_deploy.py`` (about 20 minutes on 2 shared cores; 1 llama.cpp thread by default).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path

import torch

from bpf_prune import Pruner, calibration_batch, next_token_loss
from bpf_train.deploy import (
    CascadeCase,
    CascadePair,
    ExportConfig,
    LlamaCppRunner,
    bench_models,
    export_model,
    format_bench_table,
    format_cascade_table,
    run_cascades,
)
from bpf_train.models import EMBEDDED, load_model_and_tokenizer

TARGET = 0.9
CASE_COMMANDS = (("refvel", 0), ("centerline", 0))
"""(behaviour, index in the eval split) of the cascade cases."""


def racing_cases() -> list[CascadeCase]:
    """Decision -> MPC cases from racellm_env: an eval command, 2 s of simulated driving, its prompts."""
    from racellm_env import DEFAULTS, Task, simulate
    from racellm_env.behaviors import commands
    from racellm_env.envs.history import state_history
    from racellm_env.prompts import decision_prompt, mpc_prompt

    cases = []
    for behavior, index in CASE_COMMANDS:
        command = commands("eval", behavior)[index]
        task = Task(behavior=command.behavior, target_speed=command.target_speed, duration=2.0)
        history = state_history(simulate(DEFAULTS, task, seed=index, with_default=False), 2.0, 10)

        def build_mpc_prompt(decision, text=command.text, history=history):
            return mpc_prompt(text, history, 2.0, decision=decision)

        cases.append(CascadeCase(behavior, decision_prompt(command.text, history, 2.0), build_mpc_prompt))
    return cases


def build_models(ratios: list[float], cases: list[CascadeCase], out: Path, threads: int) -> dict[str, Path]:
    """Dense and pruned Q5_K_M files, by row name."""
    files = {}

    def export(name, model, tokenizer, align):
        start = time.perf_counter()
        result = export_model(
            ExportConfig(output=str(out / f"{name}.gguf"), quant="Q5_K_M", align_mlp=align, threads=threads),
            model,
            tokenizer,
        )
        widths = sorted({layer.n_ff for layer in result.export.layers})
        print(
            f"  {name}: {result.export.arch}, MLP widths {widths}, stored {result.quantized.type_counts()} "
            f"({time.perf_counter() - start:.0f} s)",
            flush=True,
        )
        files[name] = result.path

    model, tokenizer = load_model_and_tokenizer(EMBEDDED)
    export("dense", model, tokenizer, 256)
    texts = [c.decision_prompt for c in cases] + [
        c.build_mpc_prompt("Adhering to Human: False") for c in cases
    ]
    loss = next_token_loss(calibration_batch(tokenizer, texts, num_samples=4, seq_len=128))
    for align in (1, 256):
        model, tokenizer = load_model_and_tokenizer(EMBEDDED)
        pruner = Pruner(model, loss, mlp_align=align)
        for ratio in ratios:
            report = pruner.prune_to(ratio)
            model.zero_grad(set_to_none=True)
            print(f"mlp_align={align}: {report.summary()}", flush=True)
            tag = f"bpf-{round(ratio * 100)}%"
            if align == 1:
                export(f"{tag}-pad", model, tokenizer, 256)
                export(f"{tag}-no-pad", model, tokenizer, 0)
            else:
                export(f"{tag}-aligned", model, tokenizer, 256)
    return files


def target_lines(results) -> list[str]:
    """Per pruned model: decode speedup (CPU time) vs the ideal (bytes ratio), and whether it meets the target."""
    base = results[0]
    lines = []
    for r in results[1:]:
        ratio = base.weights_mib / r.weights_mib
        speedup = r.decode_tok_cpu_s / base.decode_tok_cpu_s
        verdict = "meets" if speedup >= TARGET * ratio else "FALLS SHORT of"
        lines.append(
            f"- {r.name}: speedup {speedup:.3f} vs bytes ratio {ratio:.3f} -> {speedup / ratio:.2f} of "
            f"ideal: {verdict} the {TARGET} target"
        )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ratios", type=float, nargs="+", default=[0.1, 0.2, 0.3, 0.45])
    parser.add_argument(
        "--threads", type=int, default=1, help="llama.cpp threads (1: stable on shared cores)"
    )
    parser.add_argument("--n-prompt", type=int, default=128)
    parser.add_argument("--n-gen", type=int, default=64)
    parser.add_argument("--repetitions", type=int, default=7)
    parser.add_argument("--cascade-tokens", type=int, default=128, help="max tokens per cascade stage")
    parser.add_argument(
        "--cascade-models",
        nargs="+",
        default=["dense", "bpf-20%-aligned", "bpf-45%-aligned"],
        help="rows of the throughput table to run the cascade with (both stages)",
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="folder for the GGUF files (default: temporary)"
    )
    args = parser.parse_args()
    # transformers only scores and exports here; one thread avoids fighting llama.cpp for the cores
    torch.set_num_threads(1)

    print(f"load average at start: {os.getloadavg()[0]:.2f} (2 cores; other work shares them)", flush=True)
    cases = racing_cases()
    with tempfile.TemporaryDirectory(prefix="bench-deploy-") as scratch:
        out = args.out or Path(scratch)
        out.mkdir(parents=True, exist_ok=True)
        print("## Building models", flush=True)
        files = build_models(args.ratios, cases, out, args.threads)

        print(
            f"\n## Throughput (llama.cpp, Q5_K_M, {args.threads} thread(s), pp{args.n_prompt} + tg{args.n_gen}, "
            f"median of {args.repetitions})",
            flush=True,
        )
        results = bench_models(
            list(files.values()),
            n_prompt=args.n_prompt,
            n_gen=args.n_gen,
            repetitions=args.repetitions,
            threads=args.threads,
        )
        print(format_bench_table(results))
        print("\n" + "\n".join(target_lines(results)))

        print(
            f"\n## Cascade latency (decision -> MPC, same ratio, greedy, <= {args.cascade_tokens} tokens a stage)"
        )
        with ExitStack() as stack:  # side by side, so that the models' rows compare on a noisy machine
            runners = {name: stack.enter_context(LlamaCppRunner(files[name], n_ctx=4096, threads=args.threads))
                       for name in args.cascade_models}  # fmt: skip
            done = run_cascades(
                {name: CascadePair(runner, runner, cases) for name, runner in runners.items()},
                decision_max_tokens=args.cascade_tokens, mpc_max_tokens=args.cascade_tokens,
            )  # fmt: skip
        rows = [dataclasses.replace(r, case=f"{name} / {r.case}") for name, rs in done.items() for r in rs]
        print(format_cascade_table(rows))
    print(f"\nload average at end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
