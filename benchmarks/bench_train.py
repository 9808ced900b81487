"""Where a cpu-quick run spends its time: the split of an RL step, and the end-to-end time per stage.

    python benchmarks/bench_train.py                      # a fresh cpu-quick bpf-sft-rl run (~20 min, 2 cores)
    python benchmarks/bench_train.py --run-dir runs/x     # the figures of a finished run

An RL step is split into generation (transformers ``generate`` inside TRL), rewards (closed-loop
simulations in the reward worker processes), pruning (events only) and the rest: the policy's forward and
backward passes and the optimizer step. Figures are medians over the run's GRPO steps.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from bpf_train.config import resolve
from bpf_train.run import run


def split(log: list[dict]) -> dict[str, float]:
    steps = [entry for entry in log if "step_time" in entry]
    prunes = [entry["prune/seconds"] for entry in log if "prune/seconds" in entry]
    total = np.array([entry["step_time"] for entry in steps])
    generation = np.array([entry.get("time/generation", np.nan) for entry in steps])
    rewards = np.array([entry.get("time/rewards", np.nan) for entry in steps])
    return {
        "steps": len(steps),
        "step": float(np.median(total)),
        "generation": float(np.median(generation)),
        "rewards": float(np.median(rewards)),
        "forward/backward/optimizer": float(np.median(total - generation - rewards)),
        "pruning event": float(np.median(prunes)) if prunes else float("nan"),
        "tokens per completion": float(np.median([e["completions/mean_length"] for e in steps])),
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--run-dir", type=Path, help="a finished run to read instead of training a new one")
    parser.add_argument("--recipe", default="bpf-sft-rl")
    args = parser.parse_args()
    folder = args.run_dir
    if folder is None:
        folder = Path(tempfile.mkdtemp(prefix="bench-train-")) / "run"
        run(resolve("cpu-quick", overrides={"recipe": args.recipe, "run_dir": str(folder)}))
    results = json.loads((folder / "results.json").read_text())
    log = json.loads((folder / "rl" / "log.json").read_text())
    figures = split(log)
    print(
        f"{results['recipe']} target {results['target']:g}, model {results['model']}, {figures['steps']} GRPO steps"
    )
    print("\nRL step (median seconds)")
    for key in ("step", "generation", "rewards", "forward/backward/optimizer", "pruning event"):
        share = (
            f"  {100 * figures[key] / figures['step']:5.1f}%"
            if key != "step" and key != "pruning event"
            else ""
        )
        print(f"  {key:28s} {figures[key]:7.1f}{share}")
    print(f"  tokens per completion        {figures['tokens per completion']:7.1f}")
    print("\nend to end (seconds)")
    for stage, seconds in results["seconds"].items():
        print(f"  {stage:10s} {seconds:7.0f}")
    print(f"  {'total':10s} {sum(results['seconds'].values()):7.0f}")
    evaluation = results["eval"]
    if "avg_improve" in evaluation:
        print(
            f"\nAvgImprove {evaluation['avg_improve']:.1f}%, parse rate {100 * evaluation['parse_rate']:.0f}%"
        )


if __name__ == "__main__":
    main()
