"""Where a run spends its time: the split of an RL step, the RL stage's token rates, the time per stage.

    python benchmarks/bench_train.py                                  # a fresh cpu-quick bpf-sft-rl run (~20 min)
    python benchmarks/bench_train.py --preset cpu-quick cpu-rl --recipe dense   # both shapes, side by side
    python benchmarks/bench_train.py --run-dir runs/x runs/y          # the figures of finished runs
    python benchmarks/bench_train.py --compare mixed_precision=bf16   # cpu-quick as is, then with bf16

An RL step is split into generation (transformers ``generate`` inside TRL), rewards (closed-loop
simulations in the reward worker processes), pruning (events only) and the rest: the policy's forward and
backward passes and the optimizer step. Figures are medians over the run's GRPO steps. The rates are per
second of the RL stage (every step's whole time, pruning events included): generated tokens (the completions'
tokens) and trained tokens (prompt and completion tokens of the batches the policy trained on, TRL's
``num_tokens``, times GRPO's ``num_iterations``: the passes over each generated batch). Several presets or run folders are
reported side by side; run them in one invocation, alone on the machine, so that the rates compare. Saves
benchmarks/results/performance/bench_train.json (``--results``) and writes the table into docs/performance.md (the block
named as the results file, ``bench_train``; ``--from-results`` renders it again).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from bench_learning import _setting
from bench_results import DOCS, RESULTS, add_arguments, measured, publish
from bpf_train.config import RunConfig, resolve
from bpf_train.presets import PRESETS
from bpf_train.run import run


def split(log: list[dict]) -> dict[str, float]:
    """Median seconds of a step and of its parts; generation and rewards over the steps that generated
    (every ``num_iterations``-th)."""
    steps = [entry for entry in log if "step_time" in entry]
    generated = np.array(["completions/mean_length" in entry for entry in steps])
    prunes = [entry["prune/seconds"] for entry in log if "prune/seconds" in entry]
    total = np.array([entry["step_time"] for entry in steps])
    generation = np.array([entry.get("time/generation", np.nan) for entry in steps])
    rewards = np.array([entry.get("time/rewards", np.nan) for entry in steps])
    return {
        "steps": len(steps),
        "step": float(np.median(total)),
        "generation": float(np.median(generation[generated])),
        "rewards": float(np.median(rewards[generated])),
        "forward/backward/optimizer": float(np.median(total - generation - rewards)),
        "pruning event": float(np.median(prunes)) if prunes else float("nan"),
        "tokens per completion": float(np.median([e["completions/mean_length"] for e in steps if "completions/mean_length" in e])),
    }


def rates(log: list[dict], completions_per_step: int, num_iterations: int = 1) -> dict[str, float]:
    """Generated and trained tokens per second of the RL stage (see the module docstring); TRL's ``num_tokens``
    is the stage's running total of generated batches' tokens, restored on a resume as its log is, and each
    batch trains ``num_iterations`` times."""
    steps = [entry for entry in log if "step_time" in entry]
    seconds = sum(entry["step_time"] for entry in steps)
    generating = [e for e in steps if "completions/mean_length" in e]  # num_tokens is logged on these only
    generated = sum(e["completions/mean_length"] * completions_per_step for e in generating)
    trained = generating[-1]["num_tokens"] * num_iterations
    return {"generated tokens/s": generated / seconds, "trained tokens/s": trained / seconds}


def describe(folder: Path, name: str | None = None) -> dict[str, float]:
    """Print a finished run's figures; return its RL stage's shape and rates (the row named ``name``, or the
    run's preset)."""
    results = json.loads((folder / "results.json").read_text())
    config = RunConfig.from_dict(results["config"])
    log = json.loads((folder / "rl" / "log.json").read_text())
    figures = split(log)
    print(
        f"\n{folder}: {config.preset or 'no preset'}, {results['recipe']} target {results['target']:g}, "
        f"model {results['model']}, {figures['steps']} GRPO steps"
    )
    print("RL step (median seconds)")
    for key in ("step", "generation", "rewards", "forward/backward/optimizer", "pruning event"):
        share = (
            f"  {100 * figures[key] / figures['step']:5.1f}%"
            if key != "step" and key != "pruning event"
            else ""
        )
        print(f"  {key:28s} {figures[key]:7.1f}{share}")
    print(f"  tokens per completion        {figures['tokens per completion']:7.1f}")
    print("end to end (seconds)")
    for stage, seconds in results["seconds"].items():
        print(f"  {stage:10s} {seconds:7.0f}")
    print(f"  {'total':10s} {sum(results['seconds'].values()):7.0f}")
    evaluation = results["eval"]
    if "avg_improve" in evaluation:
        print(
            f"AvgImprove {evaluation['avg_improve']:.1f}%, parse rate {100 * evaluation['parse_rate']:.0f}%"
        )
    completions = config.rl_prompts_per_step * config.group_size
    shape = f"{config.rl_prompts_per_step} x {config.group_size}, <= {config.completion_tokens} tokens"
    if config.num_iterations > 1:
        shape += f", each generation trained {config.num_iterations} times"
    rows = rates(log, completions, config.num_iterations)
    return {"run": name or str(config.preset or folder), "shape": shape, **figures, **rows}


def measure(args: argparse.Namespace) -> dict:
    """Train the presets' runs (unless ``--run-dir``), each as is and with each ``--compare`` setting, and
    describe each."""
    if args.run_dir is not None:
        runs = [(folder, None) for folder in args.run_dir]
    else:
        scratch = Path(tempfile.mkdtemp(prefix="bench-train-"))
        runs = []
        for preset in args.preset:
            for setting in [None, *args.compare]:
                overrides = {"recipe": args.recipe}
                name = preset
                if setting is not None:
                    overrides[setting[0]] = setting[1]
                    name = f"{preset}, {setting[0]}={setting[1]}"
                folder = scratch / name.replace(", ", "-").replace("=", "-")
                run(resolve(preset, overrides={**overrides, "run_dir": str(folder)}))
                runs.append((folder, name))
    return {"rows": [{**describe(folder, name), "folder": str(folder)} for folder, name in runs]}


def page_table(record: dict) -> str:
    """The RL stage of each run side by side: its shape, the step's split and the token rates."""
    lines = [
        "| run | prompts x completions per step | tokens per completion | step s | generation s | rewards s "
        "| training pass s | generated tokens/s | trained tokens/s |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in record["rows"]:
        lines.append(
            f"| {row['run']} | {row['shape']} | {row['tokens per completion']:.0f} | {row['step']:.1f} "
            f"| {row['generation']:.1f} | {row['rewards']:.1f} | {row['forward/backward/optimizer']:.1f} "
            f"| {row['generated tokens/s']:.1f} | {row['trained tokens/s']:.0f} |"
        )
    return "\n".join(lines) + f"\n\nCommand: `{record['command']}` (medians over the GRPO steps)."


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--run-dir", type=Path, nargs="+", help="finished runs to read instead of training")
    parser.add_argument("--preset", nargs="+", default=["cpu-quick"], choices=tuple(PRESETS),
                        help="train a fresh run of each, one after the other")  # fmt: skip
    parser.add_argument("--recipe", default="bpf-sft-rl")
    parser.add_argument("--compare", type=_setting, action="append", default=[], metavar="KEY=VALUE",
                        help="train each preset once more with this RunConfig setting (repeatable)")  # fmt: skip
    add_arguments(parser, RESULTS / "performance" / "bench_train.json", DOCS / "performance.md")
    args = parser.parse_args(argv)
    record = measured(args, lambda: measure(args))
    publish(args, {args.results.stem: page_table(record)})  # each saved measurement has its own block


if __name__ == "__main__":
    main()
