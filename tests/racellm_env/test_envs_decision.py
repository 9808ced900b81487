"""RaceLLMDecision-v0: labels follow the simulator's behaviour errors, rewards, checker, seeding, vectors."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from racellm_env import behaviors
from racellm_env.envs import RaceLLMDecisionEnv
from racellm_env.envs.decision import judge
from racellm_env.envs.history import history_error
from racellm_env.prompts import explain_decision, format_verdict

FAST = {"track": "training_ring", "warmup": 1.0, "settle": 2.0}


def make(**overrides):
    return gym.make("RaceLLMDecision-v0", **{**FAST, **overrides})


@pytest.mark.filterwarnings("ignore:.*Box observation space")
def test_gymnasium_env_checker_passes():
    check_env(make(render_mode="ansi").unwrapped)


@pytest.mark.parametrize(
    "behavior, params, label",
    [
        ("reverse", behaviors.reference_params("reverse"), True),
        ("reverse", {}, False),
        ("centerline", behaviors.reference_params("centerline"), True),
        ("smooth", {}, False),
    ],
)
def test_labels_are_the_behaviour_error_over_the_shown_history_against_its_tolerance(behavior, params, label):
    env = make()
    obs, info = env.reset(seed=2, options={"behavior": behavior, "params": params})
    error = history_error(
        obs["history"].astype(float), behavior, info["target_speed"] or behaviors.REVERSE_TARGET
    )
    assert error == pytest.approx(info["history_error"], abs=1e-5)
    assert info["label"] is label is (info["history_error"] <= behaviors.BEHAVIORS[behavior].tolerance)
    assert info["style"] == "given"


def test_a_correct_verdict_in_format_earns_two_a_wrong_one_one_garbage_nothing():
    env = make()
    for answer, expected in [
        (lambda label: format_verdict(label, "r"), 2.0),
        (lambda label: format_verdict(not label, "r"), 1.0),
        (lambda label: f"Adhering to Human: {label}", 1.0),
        (lambda label: "\u2603" * 50, 0.0),
    ]:
        _, info = env.reset(seed=5)
        _, reward, terminated, truncated, info = env.step(answer(info["label"]))
        assert reward == expected and terminated and not truncated
    assert "no 'Adhering to Human" in info["verdict_reason"] and info["verdict"] is None


def test_judge_scores_an_answer_as_step_does_without_an_episode():
    env = make()
    _, info = env.reset(seed=5)
    label = info["label"]
    for answer in (
        format_verdict(label, "r"),
        format_verdict(not label, "r"),
        f"Adhering to Human: {label}",
        "x",
    ):
        env.reset(seed=5)
        _, _, _, _, info = env.step(answer)
        judged = judge(answer, label)
        assert judged == {key: info[key] for key in ("verdict", "correct", "format_reason", "verdict_reason")}
    assert judge(format_verdict(True, "r"), False) == {
        "verdict": True,
        "correct": False,
        "format_reason": None,
        "verdict_reason": None,
    }


def test_sampled_runs_both_match_and_miss_their_commands_and_explanations_are_true():
    env = RaceLLMDecisionEnv(**FAST)
    labels, styles = [], set()
    for seed in range(16):
        _, info = env.reset(seed=seed)
        labels.append(info["label"])
        styles.add(info["style"].split(":")[0])
        text = explain_decision(info["behavior"], info["history_error"], info["target_speed"])
        assert text.endswith("adheres to the command.") == info["label"]
    assert 0.2 <= np.mean(labels) <= 0.8
    assert {"reference", "default", "other"} <= styles


def test_seeding_is_exact():
    env = make()
    a, b = env.reset(seed=9), env.reset(seed=9)
    assert a[0]["prompt"] == b[0]["prompt"] and a[1] == b[1]
    assert env.reset(seed=10)[0]["prompt"] != a[0]["prompt"]


def test_bad_configuration_is_named():
    with pytest.raises(ValueError, match="style_weights must be 4 non-negative numbers"):
        RaceLLMDecisionEnv(style_weights=(1.0, -1.0, 0.0, 0.0))
    with pytest.raises(ValueError, match=r"unknown DecisionConfig field\(s\) \['duration'\]"):
        RaceLLMDecisionEnv(duration=3.0)


@pytest.mark.parametrize("copy", [True, False])
def test_async_vector_env_with_default_arguments_matches_single_envs(copy):
    # Gymnasium 1.4's shared memory decodes a Text batch once (its issue #1164), PromptText every time.
    envs = gym.make_vec("RaceLLMDecision-v0", 2, "async", vector_kwargs={"copy": copy}, **FAST)
    try:
        prompts = []
        for seeds in ([1, 2], [3, 4]):
            obs, info = envs.reset(seed=seeds)
            prompts.append(tuple(obs["prompt"]))
        answers = tuple(format_verdict(bool(label), "r") for label in info["label"])
        _, rewards, _, _, _ = envs.step(answers)
    finally:
        envs.close()
    singles = [tuple(make().reset(seed=seed)[0]["prompt"] for seed in seeds) for seeds in ([1, 2], [3, 4])]
    assert prompts == singles
    assert list(rewards) == [2.0, 2.0]


def test_a_bare_decision_env_scores_the_verdict_alone_in_format():
    env = make(answer_style="bare")
    observation, info = env.reset(seed=5)
    assert "<reasoning>" not in observation["prompt"]
    _, reward, _, _, info = env.step(format_verdict(info["label"], None))
    assert reward == 2.0 and info["format_reason"] is None
    env.reset(seed=5)
    _, reward, _, _, info = env.step(format_verdict(info["label"], "r"))
    assert reward == 1.0 and "outside the blocks" in info["format_reason"]
