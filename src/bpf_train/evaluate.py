"""Control adaptability, decision accuracy and the cascade, as in the paper.

- MPC module: every evaluation command (five per behaviour, unseen in training) on the evaluation
  track, ``eval_episodes`` seeds each; the model's greedy answer is parsed and driven. Per behaviour the
  mean error and mean relative improvement over the default parameters (with its standard error over
  the episodes) and the number of distinct parameter sets answered (a model that collapsed onto one
  answer gives 1 for every behaviour); ``avg_improve`` is their mean in percent (the paper's AvgImprove)
  with its standard error ``avg_improve_se``. Also the parse success rate and generated tokens per answer.
- Decision module: accuracy of the verdicts on ``eval_decision_cases`` decision-env cases of the
  evaluation commands, format rate, tokens per answer, and the shares of "adhering" labels and answers
  (a model that says the same verdict to every case scores the share of that label).
- Cascade: the decision module's answer is put into the MPC module's prompt (the paper's
  ``y_M = f(c, h_t, y_D, z_M)``) before the MPC module answers; AvgImprove and tokens per stage.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from typing import NamedTuple

import gymnasium
import numpy as np
import torch

import racellm_env  # noqa: F401  (registers the envs)
from bpf_train.config import RunConfig
from bpf_train.progress import track
from bpf_train.speedups.decoding import fast_decoding
from racellm_env import behaviors, prompts
from racellm_env.envs.decision import judge
from racellm_env.parsing import parse_verdict

EVAL_SEED = 10_000
"""First env seed of the evaluation episodes (training prompts use other seeds)."""

Answerer = Callable[[list[str]], list[tuple[str, int]]]
"""Greedy answers to user prompts: (text, generated tokens, the end-of-sequence token included) per prompt.
The scoring functions take one, so that a model in transformers and its llama.cpp export are scored alike."""


@torch.no_grad()
def generate(
    model, tokenizer, prompts_: list[str], max_new_tokens: int, batch_size: int = 4
) -> list[tuple[str, int]]:
    """Greedy answers to user prompts (chat template applied), with their generated token counts."""
    model.eval()
    tokenizer.padding_side = "left"
    device = next(model.parameters()).device
    decode = fast_decoding(model, model.generate)
    out = []
    starts = range(0, len(prompts_), batch_size)
    for start in track(starts, len(starts), f"generating {len(prompts_)} answers"):
        chunk = prompts_[start : start + batch_size]
        texts = [
            tokenizer.apply_chat_template(
                [{"role": "user", "content": p}], tokenize=False, add_generation_prompt=True
            )
            for p in chunk
        ]
        batch = tokenizer(texts, return_tensors="pt", padding=True, add_special_tokens=False).to(device)
        generated = decode(
            **batch,
            max_new_tokens=max_new_tokens,
            do_sample=False,
            pad_token_id=tokenizer.pad_token_id,
            temperature=None,
            top_p=None,
            top_k=None,
        )[:, batch["input_ids"].shape[1] :]
        for row in generated:
            ids = _until_eos(row, tokenizer.eos_token_id)
            out.append((tokenizer.decode(ids, skip_special_tokens=True), len(ids)))
    return out


def _until_eos(row: torch.Tensor, eos: int) -> torch.Tensor:
    """The generated tokens up to and including the first end-of-sequence token (padding follows it)."""
    stops = (row == eos).nonzero()
    return row[: int(stops[0]) + 1] if len(stops) else row


def _mpc_episodes(config: RunConfig) -> list[tuple[int, behaviors.Command]]:
    return [
        (EVAL_SEED + e, command)
        for name in config.behaviors
        for command in behaviors.commands("eval", name, speeds=config.target_speeds)
        for e in range(config.eval_episodes)
    ]


def _drive(config: RunConfig, episodes, answers: list[str] | Callable[[behaviors.Command], str]) -> list[dict]:
    """Each episode reset and driven with its answer; ``answers`` may instead write each answer from the
    episode's command as reset, a relative command's target resolved from the car's speed."""
    if not callable(answers) and len(answers) != len(episodes):
        raise ValueError(f"{len(answers)} answers for {len(episodes)} evaluation episodes")
    env = gymnasium.make("RaceLLM-v0", **config.env_kwargs("eval", config.eval_track, "mpc"))
    rows = []
    for i, (seed, command) in enumerate(episodes):
        _, start = env.reset(seed=seed, options={"command": command})
        if callable(answers):
            answer = answers(dataclasses.replace(command, target_speed=start["target_speed"]))
        else:
            answer = answers[i]
        _, reward, _, _, info = env.step(answer)
        rows.append(
            {
                "seed": seed,
                "command": command.text,
                "behavior": command.behavior,
                "target_speed": start["target_speed"],  # a relative command's, resolved from the state
                "answer": answer,
                "parsed": info["driven"],
                "params": info["parsed_params"],
                "error": info["error"],
                "default_error": info["default_error"],
                "improvement": info["improvement"],
                "reward": reward,
                "parse_reason": info["parse_reason"],
            }
        )
    env.close()
    return rows


def episode_gain(row: dict) -> float:
    """An evaluation episode's improvement over the default MPC as AvgImprove counts it: an answer that could not
    be parsed drives nothing and scores the env's floor (-4)."""
    return row["improvement"] if row["parsed"] else -4.0


def standard_error(values: Sequence[float]) -> float:
    """The standard error of the mean of ``values`` (NaN for fewer than two)."""
    return float(np.std(values, ddof=1) / np.sqrt(len(values))) if len(values) > 1 else math.nan


def combined_se(groups: Mapping[str, Sequence[float]]) -> float:
    """The standard error, in percent, of AvgImprove (the mean over behaviours of each one's mean) from each
    behaviour's per-episode values (a gain, or a paired difference of gains)."""
    spread = [standard_error(v) for v in groups.values()]
    return 100 * float(np.sqrt(np.sum(np.square(spread)))) / len(spread)


def _summary(rows: list[dict], tokens: list[int]) -> dict:
    by_behavior: dict[str, list[dict]] = defaultdict(list)
    for row in rows:
        by_behavior[row["behavior"]].append(row)
    gains = {name: [episode_gain(r) for r in group] for name, group in by_behavior.items()}
    per_behavior = {}
    for name, group in by_behavior.items():
        errors = [r["error"] for r in group if r["parsed"]]
        per_behavior[name] = {
            "improvement": float(np.mean(gains[name])),
            "improvement_se": standard_error(gains[name]),
            "error": float(np.mean(errors)) if errors else math.nan,
            "default_error": float(np.mean([r["default_error"] for r in group if r["parsed"]] or [math.nan])),
            "error_name": behaviors.ALL_BEHAVIORS[name].error_name,
            "distinct_answers": len({tuple(sorted(r["params"].items())) for r in group if r["parsed"]}),
        }
    return {
        "avg_improve": behaviors.avg_improve({name: v["improvement"] for name, v in per_behavior.items()}),
        "avg_improve_se": combined_se(gains),
        "per_behavior": per_behavior,
        "parse_rate": float(np.mean([r["parsed"] for r in rows])),
        "tokens_per_answer": float(np.mean(tokens)),
    }


class EvalPrompts(NamedTuple):
    """One evaluation episode's prompts: the MPC module's, the decision module's, and
    ``with_decision(text)``, the MPC prompt with a decision module's answer in it (the cascade, the paper's
    ``y_M = f(c, h_t, y_D, z_M)``)."""

    command: str
    mpc: str
    decision: str
    with_decision: Callable[[str], str]


def _decision_form(answer_style: str, prompt_style: str) -> tuple[str, bool]:
    """What the text of a decision answer depends on: its style and (``brief``) whether its prompt was a
    ``summary`` one (:func:`racellm_env.prompts.brief_decision`)."""
    return answer_style, answer_style == "brief" and prompt_style == "summary"


def verdict_alone(text: str) -> str:
    """A decision answer as an MPC module trained on bare decision answers saw them: its answer block; cut off
    before the block closes, its last verdict in a block of its own; the text itself when it has neither."""
    block = prompts.answer_block(text)
    if block is not None:
        return block
    verdict, _ = parse_verdict(text)
    return text if verdict is None else prompts.format_verdict(verdict, None)


def evaluation_prompts(config: RunConfig, decision_config: RunConfig | None = None) -> list[EvalPrompts]:
    """The prompts of every evaluation episode of :func:`evaluate_mpc`, in its order; the decision prompts
    (for a cascade) in the prompt and answer style of ``decision_config``, the decision module's run (default:
    the MPC run's). ``with_decision`` puts a decision answer into the MPC prompt, its answer block alone when
    the MPC module was trained with a bare decision answer (``RaceLLMConfig.decision_answer_style``)."""
    decision_config = decision_config or config
    env = gymnasium.make("RaceLLM-v0", **config.env_kwargs("eval", config.eval_track, "mpc"))
    seconds = env.unwrapped.config.history_seconds
    trained_style = env.unwrapped.config.decision_answer_style
    bare_decision = trained_style == "bare"
    unlike = (
        f"the MPC module was trained on {trained_style!r} decision answers under {config.prompt_style!r} "
        f"prompts, but the decision module writes {decision_config.answer_style!r} ones under "
        f"{decision_config.prompt_style!r}: the cascade hands it text unlike its training's"
        if config.decision_context
        and not bare_decision
        and _decision_form(trained_style, config.prompt_style)
        != _decision_form(decision_config.answer_style, decision_config.prompt_style)
        else None
    )
    cases = []
    for seed, command in _mpc_episodes(config):
        observation, info = env.reset(seed=seed, options={"command": command})
        history = observation["history"]

        def with_decision(text: str, info=info, history=history) -> str:
            if unlike:  # only a cascade hands on a decision module's text
                warnings.warn(unlike, stacklevel=2)
            text = verdict_alone(text) if bare_decision else text
            return prompts.mpc_prompt(
                info["command"], history, seconds, info["params"], text, config.prompt_style,
                answer_style=config.answer_style, target_speed=info["target_speed"],
            )  # fmt: skip

        decision = prompts.decision_prompt(
            info["command"], history, seconds, decision_config.prompt_style,
            answer_style=decision_config.answer_style, target_speed=info["target_speed"],
        )  # fmt: skip
        cases.append(EvalPrompts(info["command"], observation["prompt"], decision, with_decision))
    env.close()
    return cases


def evaluate_mpc(
    model, tokenizer, config: RunConfig, decision_model=None, decision_config: RunConfig | None = None
) -> dict:
    """AvgImprove of the MPC module on the evaluation commands (through the decision module if given, prompted
    as ``decision_config``, its run's, says: default the MPC run's)."""
    decision_config = decision_config or config
    decide = (
        None if decision_model is None else transformers_answerer(decision_model, tokenizer, decision_config)
    )
    return score_mpc(config, transformers_answerer(model, tokenizer, config), decide, decision_config)


def transformers_answerer(model, tokenizer, config: RunConfig) -> Answerer:
    """:func:`generate`'s greedy answers, at most ``config.completion_tokens`` tokens each."""
    return lambda prompts_: generate(model, tokenizer, prompts_, config.completion_tokens)


def score_mpc(
    config: RunConfig,
    answer: Answerer,
    decide: Answerer | None = None,
    decision_config: RunConfig | None = None,
) -> dict:
    """:func:`evaluate_mpc`'s result for any answerer (and, for the cascade, a decision module's answerer)."""
    cases = evaluation_prompts(config, decision_config)
    started = time.perf_counter()
    stages = {}
    if decide is None:
        mpc_prompts = [case.mpc for case in cases]
    else:
        decisions = decide([c.decision for c in cases])
        stages["decision_tokens"] = float(np.mean([n for _, n in decisions]))
        mpc_prompts = [c.with_decision(text) for c, (text, _) in zip(cases, decisions, strict=True)]
    answers = answer(mpc_prompts)
    generation_seconds = time.perf_counter() - started
    rows = _drive(config, _mpc_episodes(config), [text for text, _ in answers])
    summary = _summary(rows, [n for _, n in answers])
    return {**summary, **stages, "generation_seconds": generation_seconds, "episodes": rows}


def evaluate_rule(config: RunConfig, rule: Callable[[behaviors.Command], dict[str, float]]) -> dict:
    """AvgImprove of a fixed rule (command -> parameter changes) on the same episodes as :func:`evaluate_mpc`,
    its answers written with the env's template: the line a trained model is compared with (e.g.
    :func:`racellm_env.behaviors.reference_params`, or the SFT teacher)."""
    episodes = _mpc_episodes(config)
    reasoning = None if config.answer_style == "bare" else "a fixed rule"
    rows = _drive(config, episodes, lambda command: prompts.format_answer(rule(command), reasoning))
    return {**_summary(rows, [0] * len(rows)), "episodes": rows}


def decision_cases(config: RunConfig, n: int | None = None) -> list[tuple[str, dict]]:
    """The first ``n`` (default ``config.eval_decision_cases``) held-out decision cases as (prompt, reset
    info): the decision env on the evaluation track, reset with seeds ``EVAL_SEED``, ``EVAL_SEED + 1``, ..."""
    env = gymnasium.make("RaceLLMDecision-v0", **config.env_kwargs("eval", config.eval_track, "decision"))
    cases = []
    for i in range(config.eval_decision_cases if n is None else n):
        observation, info = env.reset(seed=EVAL_SEED + i)
        cases.append((observation["prompt"], info))
    env.close()
    return cases


def evaluate_decision(model, tokenizer, config: RunConfig) -> dict:
    """Verdict accuracy of the decision module on decision-env cases of the evaluation commands."""
    return score_decision(config, transformers_answerer(model, tokenizer, config))


def score_decision(config: RunConfig, answer: Answerer) -> dict:
    """:func:`evaluate_decision`'s result for any answerer."""
    cases = decision_cases(config)
    answers = answer([p for p, _ in cases])
    rows = []
    for (_, info), (text, tokens) in zip(cases, answers, strict=True):
        result = judge(text, info["label"], config.answer_style)
        rows.append({"command": info["command"], "label": info["label"], "verdict": result["verdict"], "correct": result["correct"],
                     "format_ok": result["format_reason"] is None, "tokens": tokens, "answer": text})  # fmt: skip
    return {
        "accuracy": float(np.mean([r["correct"] for r in rows])),
        "format_rate": float(np.mean([r["format_ok"] for r in rows])),
        "tokens_per_answer": float(np.mean([r["tokens"] for r in rows])),
        "labels_adhering": float(np.mean([r["label"] for r in rows])),
        "answers_adhering": float(np.mean([r["verdict"] is True for r in rows])),
        "cases": rows,
    }
