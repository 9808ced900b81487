"""Does a second answer improve on the first? Two-turn episodes on the held-out commands, text protocol.

    python benchmarks/multi_turn.py                               # the SFT teacher, cpu-quick's evaluation
    python benchmarks/multi_turn.py --run runs/<name>             # also a trained run's model (rl stage)

The episodes are ``bpf-train eval``'s (``eval_track``, the 20 held-out commands, ``eval_episodes`` each,
the preset's env settings), played with ``max_turns=2`` in the env's plain text protocol: turn 1 answers the
prompt; turn 2 answers after :func:`racellm_env.trl.driving_report` of turn 1 as the next user turn (how the
parameters drove against the defaults, then the car's new state). Each turn's improvement is the env's own:
against the default parameters driven over the same stretch from the same state, so turn 2's baseline is
the defaults driven from where turn 1 left the car. A turn that drives nothing (no parameter dict, or not
played because turn 1 ended the episode) scores the env's floor, -4, as in ``bpf-train eval``; AvgImprove is
the mean over behaviours of the mean improvement, in percent.

Answerers: the SFT teacher of the preset (:func:`bpf_train.data.teacher_rule`; a fixed rule of the command,
so its turn 2 repeats turn 1's answer: the reference for "the same parameters, one turn later") and, with
``--run``, the run's model (greedy, the whole conversation in its chat template). Results:
``benchmarks/results/ecosystem/multi_turn.json``; its table goes into docs/ecosystem.md (block ``multi_turn``;
``--from-results`` renders it again from the saved JSON).
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

import gymnasium
import numpy as np

import racellm_env  # noqa: F401  (registers the envs)
from bench_results import DOCS, add_arguments, measured, publish
from bench_results import RESULTS as ROOT_RESULTS
from bpf_train import data
from bpf_train.config import RunConfig, resolve
from bpf_train.evaluate import _mpc_episodes
from racellm_env import behaviors, prompts
from racellm_env.trl import driving_report

TURNS = 2
FLOOR = -4.0
"""The improvement of a turn that drives nothing (the env's driving floor)."""
RESULTS = ROOT_RESULTS / "ecosystem" / "multi_turn.json"

Answer = Callable[[list[dict], behaviors.Command, int], str]
"""``answer(messages, command, draw)``: the assistant's next text for the conversation so far."""


def teacher_answer(config: RunConfig) -> Answer:
    """The preset's SFT teacher, written as its SFT answers are (the teacher's reasoning, then the dict)."""
    rule = data.teacher_rule(config.teacher, config.train_track, config.teacher_budget)

    def answer(messages, command, draw):
        params = rule(command, draw)
        return prompts.format_answer(params, data.reasoning(command, params))

    return answer


def model_answer(run: Path, stage: str) -> Answer:
    """Greedy answers of a run's model (``<run>/<stage>/final``) to the whole conversation."""
    import torch

    from bpf_train.models import load_tokenizer
    from bpf_train.stages import FINAL, load_model

    config = RunConfig.load(run / "config.yaml")
    model = load_model(run / stage / FINAL, config).eval()
    tokenizer = load_tokenizer(config.model)

    @torch.no_grad()
    def answer(messages, command, draw):
        text = tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
        ids = tokenizer(text, return_tensors="pt", add_special_tokens=False)
        out = model.generate(
            **ids, max_new_tokens=config.completion_tokens, do_sample=False, pad_token_id=tokenizer.pad_token_id,
            temperature=None, top_p=None, top_k=None,
        )  # fmt: skip
        return tokenizer.decode(out[0, ids["input_ids"].shape[1] :], skip_special_tokens=True)

    return answer


def play(config: RunConfig, answer: Answer) -> list[dict]:
    """Every evaluation episode, :data:`TURNS` answers each (fewer when the episode ends early)."""
    env = gymnasium.make("RaceLLM-v0", **config.env_kwargs("eval", config.eval_track, "mpc"), max_turns=TURNS)
    episodes = []
    for seed, command in _mpc_episodes(config):
        observation, _ = env.reset(seed=seed, options={"command": command})
        messages = [{"role": "user", "content": observation["prompt"]}]
        turns = []
        for _ in range(TURNS):
            text = answer(messages, command, seed)
            observation, reward, done, _, info = env.step(text)
            turns.append(
                {
                    "answer": text,
                    "driven": info["driven"],
                    "improvement": info["improvement"],
                    "error": info["error"],
                    "default_error": info["default_error"],
                    "reward": reward,
                    "params": info["applied_params"],
                }
            )
            if done:
                break
            report = driving_report(info, observation, done)
            messages += [{"role": "assistant", "content": text}, {"role": "user", "content": report}]
        episodes.append({"seed": seed, "command": command.text, "behavior": command.behavior, "turns": turns})
    env.close()
    return episodes


def summary(episodes: list[dict]) -> dict:
    """Per turn: AvgImprove, per-behaviour mean improvement and the share of episodes it drove."""
    out = {}
    for turn in range(TURNS):
        gains: dict[str, list[float]] = defaultdict(list)
        driven = []
        for episode in episodes:
            played = episode["turns"][turn] if turn < len(episode["turns"]) else None
            ok = played is not None and played["driven"]
            gains[episode["behavior"]].append(played["improvement"] if ok else FLOOR)
            driven.append(ok)
        per_behavior = {name: float(np.mean(values)) for name, values in gains.items()}
        out[f"turn_{turn + 1}"] = {
            "avg_improve": behaviors.avg_improve(per_behavior),
            "per_behavior": {name: 100 * value for name, value in per_behavior.items()},
            "driven": float(np.mean(driven)),
        }
    return out


def measure(args: argparse.Namespace) -> dict:
    """Every answerer's two-turn episodes and their summary."""
    config = resolve(args.preset)
    answerers = {"teacher": teacher_answer(config)}
    if args.run is not None:
        answerers[f"model:{args.run}/{args.stage}"] = model_answer(args.run, args.stage)
    results = {
        "settings": {
            "preset": args.preset,
            "eval_track": config.eval_track,
            "eval_episodes": config.eval_episodes,
            "teacher": config.teacher,
            "teacher_budget": config.teacher_budget,
            "env": config.env_kwargs("eval", config.eval_track, "mpc"),
            "turns": TURNS,
        },
        "answerers": {},
    }
    for name, answer in answerers.items():
        started = time.perf_counter()
        episodes = play(config, answer)
        results["answerers"][name] = {
            **summary(episodes),
            "seconds": time.perf_counter() - started,
            "episodes": episodes,
        }
    return results


def changed_answers(episodes: list[dict]) -> float:
    """The share of two-turn episodes whose second answer drove other parameters than the first."""
    played = [e["turns"] for e in episodes if len(e["turns"]) == TURNS]
    return float(np.mean([turns[0]["params"] != turns[1]["params"] for turns in played])) if played else 0.0


def page_table(results: dict) -> str:
    """Each answerer's two turns: AvgImprove, per behaviour, the share driven and of changed answers."""
    names = behaviors.BEHAVIORS
    rows = [
        f"| answerer | turn | AvgImprove | {' | '.join(names)} | driven | answers changed in turn 2 |",
        f"|---|---|---:|{'---:|' * len(names)}---:|---:|",
    ]
    for name, result in results["answerers"].items():
        label = "SFT teacher" if name == "teacher" else f"`{name.removeprefix('model:')}`"
        for turn in range(1, TURNS + 1):
            played = result[f"turn_{turn}"]
            cells = " | ".join(f"{played['per_behavior'][b]:+.1f}" for b in names)
            changed = f"{100 * changed_answers(result['episodes']):.0f}%" if turn == TURNS else ""
            rows.append(
                f"| {label} | {turn} | {played['avg_improve']:+.1f} | {cells} | {100 * played['driven']:.0f}% "
                f"| {changed} |"
            )
    return "\n".join(rows) + f"\n\nCommand: `{results['command']}`."


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--preset", default="cpu-quick", help="bpf-train preset of the evaluation and teacher"
    )
    parser.add_argument("--run", type=Path, help="a trained run folder whose model answers too")
    parser.add_argument("--stage", default="rl", help="the run's stage whose model answers")
    add_arguments(parser, RESULTS, DOCS / "ecosystem.md")
    args = parser.parse_args(argv)
    results = measured(args, lambda: measure(args))
    for name, result in results["answerers"].items():
        print(
            f"{name}: AvgImprove turn 1 {result['turn_1']['avg_improve']:+.1f}, "
            f"turn 2 {result['turn_2']['avg_improve']:+.1f}"
        )
    publish(args, {"multi_turn": page_table(results)})


if __name__ == "__main__":
    main()
