"""The SFT teachers side by side: what their own answers score, how varied they are, and how far a search
on each evaluation episode gets from them.

    python benchmarks/teachers.py run                      # every teacher (resumable), cpu-rl's settings
    python benchmarks/teachers.py report                   # the table, also into docs/learning.md

For each teacher of :data:`bpf_train.data.TEACHERS`:

- its answers to the SFT examples of the preset (the training commands, ``sft_examples`` of them, seed 0):
  the share that parse, distinct parameter sets per behaviour, the share that move the behaviour's key
  parameters the right way (:func:`bpf_train.data.moves_key_parameters`) and the share with changes beyond
  the reference rule's;
- its own AvgImprove on the evaluation episodes of ``bpf-train``'s evaluation (``eval_track``, the 20
  held-out commands, ``eval_episodes`` each), the answer to episode ``i`` being the teacher's draw ``i``
  (the plausible teacher: also ``--draw-sets`` evaluations with other draws, their mean and sd);
- the per-episode ceiling: a (1+1)-ES (:func:`bpf_train.data.evolve`) of ``--trials`` trials started from
  the teacher's answer and scored on that evaluation episode itself, the best a controller answering each
  episode on its own could reach near the teacher's answers.

Results: one JSON per teacher in ``--results`` (default ``benchmarks/results/learning/``).
"""

from __future__ import annotations

import argparse
import functools
import itertools
import json
import sys
import time
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import gymnasium
import numpy as np

import racellm_env  # noqa: F401  (registers the envs)
from bpf_train import data
from bpf_train.config import RunConfig, resolve
from bpf_train.evaluate import evaluate_rule
from bpf_train.presets import PRESETS
from bpf_train.run import _versions
from racellm_env import behaviors, parsing, prompts

RESULTS_DIR = Path(__file__).parent / "results" / "learning"
PAGE = Path(__file__).parents[1] / "docs" / "learning.md"
BLOCK = "teachers"
DRAW_SET = 1000
"""Draw set ``k`` answers evaluation episode ``i`` with the teacher's draw ``DRAW_SET * k + i``."""


def training_answers(config: RunConfig, rule: data.Rule) -> dict:
    """What ``rule`` answers the preset's SFT examples (the same rows, seeds and draws as its SFT data)."""
    rows = data.rl_prompts("mpc", config.sft_examples, config.env_kwargs("train"), seed=config.seed)
    by_behavior = defaultdict(list)
    parsed = []
    for row in rows:
        command = data.env_options(row)["command"]
        params = rule(command, row["env_seed"])
        text = prompts.format_answer(params, data.reasoning(command, params))
        found = parsing.parse_params(text)
        parsed.append(bool(found.found) and parsing.check_params(found).score == 1.0)
        by_behavior[command.behavior].append((command, params))
    summary = {}
    for name, pairs in by_behavior.items():
        reference = [set(behaviors.reference_params(c.behavior, c.target_speed)) for c, _ in pairs]
        summary[name] = {
            "answers": len(pairs),
            "distinct_answers": len({tuple(sorted(p.items())) for _, p in pairs}),
            "right_direction": float(np.mean([data.moves_key_parameters(c, p) for c, p in pairs])),
            "extra_changes": float(
                np.mean([bool(set(p) - r) for (_, p), r in zip(pairs, reference, strict=True)])
            ),
        }
    return {"parse_rate": float(np.mean(parsed)), "per_behavior": summary}


def ceiling(config: RunConfig, rule: data.Rule, episodes: list[dict], trials: int) -> dict:
    """AvgImprove of a (1+1)-ES of ``trials`` trials per evaluation episode (``episodes``: the rows of
    :func:`bpf_train.evaluate.evaluate_rule`), started from the teacher's answer to it and scored on the
    episode itself."""
    env = gymnasium.make("RaceLLM-v0", **config.env_kwargs("eval", config.eval_track, "mpc"))

    def improvement(params: dict[str, float], seed: int, command: behaviors.Command) -> float:
        env.reset(seed=seed, options={"command": command})
        return env.step(prompts.format_answer(params, "a search"))[-1]["improvement"]

    per_behavior = defaultdict(list)
    found = []
    for draw, row in enumerate(episodes):
        command = behaviors.Command(row["command"], row["behavior"], row["target_speed"])
        start = rule(command, draw)
        score = functools.partial(improvement, seed=row["seed"], command=command)
        best, cost = data.evolve(start, lambda params, score=score: -score(params), trials, seed=draw)
        per_behavior[command.behavior].append(-cost)
        found.append(
            {"command": command.text, "seed": row["seed"], "start": start, "best": best, "improvement": -cost}
        )
    env.close()
    means = {name: float(np.mean(values)) for name, values in per_behavior.items()}
    return {
        "avg_improve": behaviors.avg_improve(means),
        "per_behavior": means,
        "trials": trials,
        "episodes": found,
    }


def answer(rule: data.Rule, draws: Iterator[int], command: behaviors.Command) -> dict[str, float]:
    """The teacher's answer to the next evaluation episode (:func:`evaluate_rule` asks in episode order)."""
    return rule(command, next(draws))


def run_teacher(args, teacher: str) -> None:
    out = args.results / f"teacher-{teacher}.json"
    if out.is_file():
        print(f"{out.name}: done")
        return
    config = resolve(args.preset, overrides={"teacher": teacher})
    rule = data.teacher_rule(teacher, config.train_track, config.teacher_budget)
    started = time.perf_counter()
    evaluations = [
        evaluate_rule(config, functools.partial(answer, rule, itertools.count(DRAW_SET * k)))
        for k in range(args.draw_sets if teacher == "plausible" else 1)
    ]
    evaluation = evaluations[0]
    result = {
        "teacher": teacher,
        "noise": vars(data.PLAUSIBLE) if teacher == "plausible" else None,
        "training": training_answers(config, rule),
        "eval": {key: evaluation[key] for key in ("avg_improve", "avg_improve_se", "per_behavior")},
        "eval_draw_sets": [e["avg_improve"] for e in evaluations],
        "answers": [
            {"command": e["command"], "params": e["params"], "improvement": e["improvement"]}
            for e in evaluation["episodes"]
        ],
    }
    print(
        f"{teacher}: AvgImprove {evaluation['avg_improve']:+.1f} ± {evaluation['avg_improve_se']:.1f}",
        flush=True,
    )
    if args.trials:
        result["ceiling"] = ceiling(config, rule, evaluation["episodes"], args.trials)
        print(f"{teacher}: ceiling {result['ceiling']['avg_improve']:+.1f}", flush=True)
    result.update(
        seconds=time.perf_counter() - started,
        config=config.to_dict(),
        command=" ".join(["python", *sys.argv]),
        versions=_versions(),
    )
    args.results.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1, default=str))


def table(results: list[dict]) -> str:
    """The teachers' Markdown table."""
    short = "/".join(b.error_name[-1] for b in behaviors.BEHAVIORS.values())  # c/v/r/s
    lines = [
        f"| teacher | own AvgImprove (± SE) | per behaviour {short} | distinct answers {short}: eval (training) "
        "| training answers: parse / key parameters right / extra changes | per-episode ceiling |",
        "|---|---:|---|---|---|---:|",
    ]
    for result in results:
        evaluation, training = result["eval"], result["training"]
        per = "/".join(
            f"{100 * evaluation['per_behavior'][b]['improvement']:+.0f}" for b in behaviors.BEHAVIORS
        )
        distinct = "/".join(
            f"{evaluation['per_behavior'][b]['distinct_answers']} ({training['per_behavior'][b]['distinct_answers']})"
            for b in behaviors.BEHAVIORS
        )
        share = [training["per_behavior"][b] for b in behaviors.BEHAVIORS]
        right = min(s["right_direction"] for s in share)
        extra = np.mean([s["extra_changes"] for s in share])
        top = f"{result['ceiling']['avg_improve']:+.1f}" if "ceiling" in result else "-"
        sets = result["eval_draw_sets"]
        spread = (
            f" (draw sets: {np.mean(sets):+.1f} ± {np.std(sets, ddof=1):.1f}, n={len(sets)})"
            if len(sets) > 1
            else ""
        )
        lines.append(
            f"| `{result['teacher']}` | {evaluation['avg_improve']:+.1f} ± {evaluation['avg_improve_se']:.1f}{spread} "
            f"| {per} | {distinct} | {100 * training['parse_rate']:.0f}% / >= {100 * right:.0f}% / "
            f"{100 * extra:.0f}% | {top} |"
        )
    return "\n".join(lines)


def report(args) -> None:
    results = [json.loads((args.results / f"teacher-{t}.json").read_text()) for t in data.TEACHERS
               if (args.results / f"teacher-{t}.json").is_file()]  # fmt: skip
    config = results[0]["config"]
    markdown = (
        f"{table(results)}\n\nSFT examples: the preset's {config['sft_examples']} on `{config['train_track']}` "
        f"(seed {config['seed']}); evaluation: `{config['eval_track']}`, 20 commands x {config['eval_episodes']} "
        f"episodes; ceiling: {results[0].get('ceiling', {}).get('trials', 0)} ES trials per episode. "
        "Key parameters right: the lowest share over the behaviours. Command: "
        f"`{results[0]['command']}`, then `python benchmarks/teachers.py report`."
    )
    print(markdown)
    if args.page:
        from bpf_train.pages import write_block

        write_block(Path(args.page), BLOCK, markdown)
        print(f"\nwritten into {args.page}")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    commands = parser.add_subparsers(dest="command", required=True)
    run_parser = commands.add_parser("run", help="score the teachers; resumable")
    run_parser.add_argument("--teachers", nargs="+", default=list(data.TEACHERS), choices=data.TEACHERS)
    run_parser.add_argument(
        "--draw-sets", type=int, default=3, help="plausible teacher: evaluations, each with other draws"
    )
    run_parser.add_argument("--preset", default="cpu-rl", choices=tuple(PRESETS))
    run_parser.add_argument(
        "--trials", type=int, default=24, help="ES trials per episode of the ceiling (0: none)"
    )
    report_parser = commands.add_parser("report", help="the table, written into --page")
    report_parser.add_argument(
        "--page", default=str(PAGE), help="docs page with the table's block (an empty string: print only)"
    )
    for sub in (run_parser, report_parser):
        sub.add_argument("--results", type=Path, default=RESULTS_DIR)
    args = parser.parse_args()
    if args.command == "report":
        report(args)
        return
    for teacher in args.teachers:
        run_teacher(args, teacher)


if __name__ == "__main__":
    main()
