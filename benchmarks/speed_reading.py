"""Does a trained MPC module read the speed a relative command changes? The speed its reasoning names.

    python benchmarks/speed_reading.py runs/suite-sft-plain-s0 runs/suite-sft-worked-s0

For each run, its final model answers ``--episodes`` relative ``refvel`` commands (``target_speeds="relative"``)
on held-out conditions, once with the training phrasings ("Slow down by 40%") and once with the held-out ones
("Reduce your current speed by 25%"), greedy, in the run's prompt and answer styles. The reasoning's last
"speed of X m/s" is the speed it names; it is compared with the car's speed when the command is given (the state
history's last ``v``, as the prompt prints it) and with the command's target (that speed changed): how often it
names each to 0.01 m/s (the target only where the clip to 0.5-6 m/s did not set it), and the correlations.
"Worked" counts the answers whose reasoning works the target out (``The car drives at ... now:``, the teacher's
line for a relative command, :func:`bpf_train.data.reasoning`).

Writes ``benchmarks/results/adaptive/speed_reading.json`` (with the command) and its table into
``docs/adaptive.md`` (block ``speed-reading``).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

import racellm_env  # noqa: F401  (registers RaceLLM-v0)
from bpf_train.data import shown_speed
from bpf_train.evaluate import generate
from bpf_train.pages import write_block
from bpf_train.run import load_final
from racellm_env.behaviors import CONTINUOUS_SPEEDS
from racellm_env.envs.history import NAMES

ROOT = Path(__file__).resolve().parent.parent
SEED = 500_000
"""First env seed of the probe's episodes (apart from the evaluation's and the headroom table's)."""
NAMED_SPEED = re.compile(r"speed of (-?\d+(?:\.\d+)?) m/s")
WORKED = "The car drives at"


def probe(final: tuple, split: str, episodes: int) -> dict:
    """The speeds a run's final model (``final``: :func:`bpf_train.run.load_final`'s) names on ``episodes``
    relative commands of ``split``'s phrasings."""
    config, model, tokenizer = final
    env = gym.make(
        "RaceLLM-v0", conditions="held_out", split=split, target_speeds="relative", behaviors=("refvel",),
        prompt_style=config.prompt_style, answer_style=config.answer_style, history_samples=config.history_samples,
    )  # fmt: skip
    prompts, now, target = [], [], []
    for seed in range(SEED, SEED + episodes):
        observation, info = env.reset(seed=seed)
        prompts.append(observation["prompt"])
        now.append(float(shown_speed(observation["history"][-1, NAMES.index("v")])))
        target.append(info["target_speed"])
    env.close()
    answers = generate(model, tokenizer, prompts, config.completion_tokens)
    reasonings = [answer.split("</reasoning>")[0] for answer, _ in answers]
    named = [NAMED_SPEED.findall(text) for text in reasonings]
    return {
        "now": now, "target": target, "named": [float(n[-1]) if n else None for n in named],
        "worked": [WORKED in text for text in reasonings],
    }  # fmt: skip


def summary(speeds: dict) -> dict:
    """How often the named speed is the current speed or the target (to 0.01 m/s), and the correlations."""
    rows = [(n, now, t) for n, now, t in zip(speeds["named"], speeds["now"], speeds["target"], strict=True) if n is not None]
    if len(rows) < 2:
        raise SystemExit(f"{len(rows)} of {len(speeds['named'])} answers name a speed: nothing to compare")
    named, now, target = (np.array(column) for column in zip(*rows, strict=True))
    free = (target > CONTINUOUS_SPEEDS[0]) & (target < CONTINUOUS_SPEEDS[1])  # targets the clip did not set
    return {
        "answers": len(speeds["named"]), "name_a_speed": len(rows), "worked": int(sum(speeds["worked"])),
        "named_now": float(np.mean(np.abs(named - now) <= 0.011)),
        "named_target": float(np.mean(np.abs(named - target)[free] <= 0.011)), "unclipped": int(free.sum()),
        "r_now": float(np.corrcoef(named, now)[0, 1]), "r_target": float(np.corrcoef(named, target)[0, 1]),
    }  # fmt: skip


def markdown(results: list[dict], command: str) -> str:
    lines = [
        "| run | phrasings | names a speed | works it out | names the speed now | names the target | r (speed now) | r (target) |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        s = r["summary"]
        lines.append(
            f"| {r['run']} | {r['split']} | {s['name_a_speed']}/{s['answers']} | {s['worked']}/{s['answers']} "
            f"| {s['named_now']:.0%} | {s['named_target']:.0%} of {s['unclipped']} | {s['r_now']:.2f} | {s['r_target']:.2f} |"
        )
    return "\n".join(lines) + f"\n\nCommand: `{command}` (held-out conditions, relative refvel commands)."


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", type=Path, nargs="+", help="trained MPC run folders (relative commands)")
    parser.add_argument("--episodes", type=int, default=40, help="relative commands per run and phrasing set")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/adaptive/speed_reading.json")
    parser.add_argument("--page", type=Path, default=ROOT / "docs/adaptive.md")
    args = parser.parse_args()
    command = " ".join(["python benchmarks/speed_reading.py", *sys.argv[1:]])
    results = []
    for run in args.runs:
        final = load_final(run)
        for split in ("train", "eval"):
            speeds = probe(final, split, args.episodes)
            results.append({"run": str(run), "split": split, "summary": summary(speeds), "speeds": speeds})
            print(run, split, results[-1]["summary"], flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"command": command, "results": results}, indent=1) + "\n")
    table = markdown(results, command)
    write_block(args.page, "speed-reading", table)
    print(table)


if __name__ == "__main__":
    main()
