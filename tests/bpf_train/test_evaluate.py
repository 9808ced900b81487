"""Evaluation summaries: AvgImprove with its standard error, the collapse detector, the group spread; the
evaluation episodes' prompts, with and without a decision module's answer (the cascade)."""

import math
import warnings

import gymnasium
import numpy as np
import pytest

from bpf_train.config import resolve
from bpf_train.evaluate import (
    _mpc_episodes,
    _summary,
    decision_cases,
    evaluate_rule,
    evaluation_prompts,
    verdict_alone,
)
from bpf_train.rewards import _spread
from racellm_env import behaviors, prompts


def rows(behavior, gains, answers):
    return [
        {"behavior": behavior, "parsed": params is not None, "improvement": gain, "error": 1 - gain,
         "default_error": 1.0, "params": params or {}}
        for gain, params in zip(gains, answers, strict=True)
    ]  # fmt: skip


def test_avg_improve_has_a_standard_error_and_counts_distinct_answers():
    same = {"track_safety_margin": 0.7}
    episodes = (
        rows("centerline", [0.5, 0.5], [same, same])
        + rows("refvel", [0.8, 0.6], [{"v_max": 3.5}, {"v_max": 2.2}])
        + rows("reverse", [0.8, 0.0], [{"v_max": -1.0}, None])  # unparsed: the floor
        + rows("smooth", [0.6, 0.7], [same, same])
    )
    summary = _summary(episodes, [10] * len(episodes))
    gains = {"centerline": [0.5, 0.5], "refvel": [0.8, 0.6], "reverse": [0.8, -4.0], "smooth": [0.6, 0.7]}
    assert summary["avg_improve"] == pytest.approx(100 * np.mean([np.mean(g) for g in gains.values()]))
    se = [np.std(g, ddof=1) / math.sqrt(2) for g in gains.values()]
    assert summary["avg_improve_se"] == pytest.approx(100 * math.sqrt(sum(s**2 for s in se)) / 4)
    distinct = {b: v["distinct_answers"] for b, v in summary["per_behavior"].items()}
    assert distinct == {"centerline": 1, "refvel": 2, "reverse": 1, "smooth": 1}
    assert summary["parse_rate"] == 7 / 8


def test_group_spread_is_the_within_group_deviation_of_each_term():
    group = [
        {"reward": 3.5, "terms": {"driving": 0.5, "format": 1.0}},
        {"reward": 2.5, "terms": {"driving": 0.5, "format": 0.0}},
    ]
    assert _spread(group, ("driving", "format")) == {"driving": 0.0, "format": 0.5, "reward": 0.5}


def test_evaluation_prompts_are_the_mpc_episodes_and_take_each_its_own_decision():
    config = resolve("cpu-quick", overrides={"eval_episodes": 1})
    cases, episodes = evaluation_prompts(config), _mpc_episodes(config)
    assert len(cases) == len(episodes) == 20
    env = gymnasium.make("RaceLLM-v0", **config.env_kwargs("eval", config.eval_track))
    for index in (0, 17):
        seed, command = episodes[index]
        observation, info = env.reset(seed=seed, options={"command": command})
        case = cases[index]
        assert (case.command, case.mpc) == (info["command"], observation["prompt"])
        seconds = env.unwrapped.config.history_seconds
        assert case.decision == prompts.decision_prompt(
            info["command"], observation["history"], seconds, "minimal"
        )
        cascade = case.with_decision("The speed\n  matches.")
        assert "Decision module: The speed matches." in cascade and f"Command: {info['command']}" in cascade
        assert cascade.replace("Decision module: The speed matches.\n", "") == case.mpc
    env.close()
    # A decision module trained on other prompts is asked in its own run's styles; the MPC module in its own.
    decision_config = resolve("cpu-quick", overrides={"prompt_style": "cacheable", "answer_style": "brief"})
    mixed = evaluation_prompts(config, decision_config)[17]
    assert mixed.mpc == cases[17].mpc and mixed.with_decision("x") == cases[17].with_decision("x")
    assert mixed.decision == prompts.decision_prompt(
        info["command"], observation["history"], seconds, "cacheable", answer_style="brief"
    )
    # An MPC module trained on the bare verdict gets the decision's answer block alone.
    bare = resolve("cpu-quick", overrides={"decision_context": True, "decision_style": "bare"})
    verdict = prompts.format_verdict(False, None)
    with_working = prompts.format_verdict(False, "centerline: rms(centre_offset) = 0.284 m > 0.15 m")
    case = evaluation_prompts(bare, decision_config)[17]
    assert case.with_decision(with_working) == case.with_decision(verdict) == case.mpc
    # So does a bare MPC module whose decision text took its own answer style, as it was trained.
    bare_module = resolve("cpu-quick", overrides={"decision_context": True, "answer_style": "bare"})
    case = evaluation_prompts(bare_module, decision_config)[17]
    assert case.with_decision(with_working) == case.with_decision(verdict) == case.mpc
    assert prompts.answer_block("no blocks") is None and verdict_alone("no blocks") == "no blocks"
    # A decision answer cut off before its answer block closes still hands on its verdict alone.
    assert case.with_decision(with_working.removesuffix("\n</answer>")) == case.mpc
    # A module trained on one form of decision text, paired with a decision module that writes another: a warning
    # when the cascade hands the text on (its own evaluation, without the decision module, is not warned of).
    trained = {"decision_context": True, "answer_style": "brief", "prompt_style": "cacheable"}
    brief = resolve("cpu-quick", overrides=trained)
    summary = resolve("cpu-quick", overrides={"answer_style": "brief", "prompt_style": "summary"})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        case = evaluation_prompts(brief, summary)[17]
        assert case.mpc and case.decision
    with pytest.warns(UserWarning, match="trained on 'brief' decision answers under 'cacheable' prompts"):
        case.with_decision(with_working)


def test_decision_cases_are_the_decision_env_reset_with_the_evaluation_seeds():
    config = resolve("cpu-quick", overrides={"eval_decision_cases": 6})
    cases = decision_cases(config)
    assert len(cases) == 6 and decision_cases(config, 3) == cases[:3]
    env = gymnasium.make("RaceLLMDecision-v0", **config.env_kwargs("eval", config.eval_track, "decision"))
    observation, info = env.reset(seed=10_004)
    env.close()
    assert cases[4][0] == observation["prompt"] and cases[4][1]["label"] == info["label"]


def test_relative_evaluation_asks_the_held_out_relative_commands_and_a_rule_answers_their_resolved_targets():
    overrides = {"eval_episodes": 1, "target_speeds": "relative", "eval_track": "training_ring"}
    config = resolve("cpu-quick", overrides=overrides)
    refvel = [command for _, command in _mpc_episodes(config) if command.behavior == "refvel"]
    assert [c.text for c in refvel] == [text for text, _ in behaviors.RELATIVE_PHRASINGS["eval"]]
    assert all(c.target_speed is None and c.change is not None for c in refvel)
    asked = []

    def rule(command):
        asked.append(command)
        return behaviors.reference_params(command.behavior, command.target_speed)

    rows = evaluate_rule(config, rule)["episodes"]
    assert [c.target_speed for c in asked] == [row["target_speed"] for row in rows]  # resolved, as driven
    assert all(
        row["target_speed"] is not None and row["improvement"] > 0
        for row in rows
        if row["behavior"] == "refvel"
    )


def test_an_evaluation_of_composed_behaviours_asks_each_ones_five_held_out_commands():
    overrides = {
        "eval_episodes": 2,
        "target_speeds": "relative",
        "behaviors": ["centerline+refvel", "reverse"],
    }
    episodes = _mpc_episodes(resolve("cpu-quick", overrides=overrides))
    expected = [
        *behaviors.commands("eval", "centerline+refvel", speeds="relative"),
        *behaviors.commands("eval", "reverse"),
    ]
    assert [command for _, command in episodes] == [command for command in expected for _ in range(2)]
    paper = _mpc_episodes(resolve("cpu-quick", overrides={"eval_episodes": 1}))
    assert [command for _, command in paper] == list(
        behaviors.commands("eval")
    )  # the paper's four, as before
