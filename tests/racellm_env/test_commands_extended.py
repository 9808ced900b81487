"""Commands beyond the paper's four: composed behaviours, continuous and relative target speeds, held-out
phrasings."""

import gymnasium as gym
import numpy as np
import pytest

import racellm_env  # noqa: F401
from racellm_env import behaviors, episodes
from racellm_env.behaviors import (
    BEHAVIORS,
    COMPOSED,
    COMPOSED_PHRASINGS,
    CONTINUOUS_SPEEDS,
    RELATIVE_PHRASINGS,
    TRAIN_SPEEDS,
    SpeedChange,
    check_behavior,
    normalize_command,
    reference_params,
    sample_command,
)
from racellm_env.envs import NumericParams
from racellm_env.envs.history import NAMES
from racellm_env.prompts import format_answer
from racellm_env.sim import Task, simulate

SHORT = {"track": "training_ring", "duration": 3.0, "warmup": 1.0}


def test_the_combined_error_is_the_rms_of_the_parts_over_their_tolerances():
    task = Task("centerline+refvel", 2.5, "training_ring", duration=3.0, warmup=1.0)
    run = simulate(reference_params("centerline+refvel", 2.5), task, seed=1)
    part = slice(run.switch, None)
    errors = {
        name: behaviors.rms_error(
            behaviors.residuals(name, run.centre_offset[part], run.v[part], run.accel_long[part], run.accel_lat[part], 2.5),
            run.expected_samples,
            0.0,
        )
        for name in COMPOSED["centerline+refvel"]
    }
    expected = np.sqrt(((errors["centerline"] / 0.15) ** 2 + (errors["refvel"] / 0.3) ** 2) / 2)
    assert run.error == pytest.approx(expected, rel=1e-9)
    assert run.improvement > 0  # the merged reference beats the defaults at both parts
    combined = check_behavior("centerline+refvel")
    assert combined.unit == "-" and combined.tolerance == 1.0
    assert combined.penalty == pytest.approx(np.sqrt(((1.0 / 0.15) ** 2 + (5.0 / 0.3) ** 2) / 2))
    # its residual as the decision module's reasoning states it: the same formula, written out
    assert combined.residual == "sqrt((((centre_offset) / 0.15)^2 + ((v - V) / 0.3)^2) / 2)"


def test_composed_references_merge_their_parts_and_the_speed_wins():
    merged = reference_params("smooth+refvel", 3.0)
    assert merged["v_max"] == 3.0 and merged["v_min"] == 3.0 and merged["a_max"] == 1.0
    assert reference_params("centerline+smooth") == {**reference_params("smooth"), "track_safety_margin": 0.7}


def test_composed_phrasings_have_a_held_out_set_and_a_speed_exactly_when_needed():
    for name in COMPOSED:
        train = {normalize_command(p) for p in COMPOSED_PHRASINGS["train"][name]}
        held_out = {normalize_command(p) for p in COMPOSED_PHRASINGS["eval"][name]}
        assert train and held_out and not train & held_out
        for phrasing in (*COMPOSED_PHRASINGS["train"][name], *COMPOSED_PHRASINGS["eval"][name]):
            assert ("{speed}" in phrasing) == behaviors.needs_speed(name)
    rng = np.random.default_rng(0)
    command = sample_command(rng, "eval", "centerline+refvel")
    assert command.behavior == "centerline+refvel" and f"{command.target_speed:g} m/s" in command.text
    assert {sample_command(rng, "train").behavior for _ in range(100)} == set(BEHAVIORS)  # never composed unasked


def test_continuous_speeds_stay_off_the_training_grid():
    rng = np.random.default_rng(0)
    speeds = [sample_command(rng, "train", "refvel", speeds="continuous").target_speed for _ in range(300)]
    assert all(CONTINUOUS_SPEEDS[0] <= v <= CONTINUOUS_SPEEDS[1] for v in speeds)
    assert not set(speeds) & set(TRAIN_SPEEDS)
    assert min(speeds) < 1.0 and max(speeds) > 5.0 and len(set(speeds)) > 100


def test_the_env_samples_composed_commands_at_continuous_speeds_and_scores_them():
    env = gym.make("RaceLLM-v0", behaviors=("centerline+refvel",), target_speeds="continuous", **SHORT)
    _, info = env.reset(seed=3)
    speed = info["target_speed"]
    assert info["behavior"] == "centerline+refvel" and round(speed * 10) != speed * 10
    _, _, _, _, step = env.step(format_answer(reference_params("centerline+refvel", speed), "both"))
    assert step["improvement"] > 0
    numeric = NumericParams(gym.make("RaceLLM-v0", behaviors=("smooth+refvel",), **SHORT))
    observation, _ = numeric.reset(seed=0)
    assert list(observation[:4]) == [0.0, 1.0, 0.0, 1.0]  # refvel and smooth both set


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"behaviors": ("fly",)}, "choose one of centerline, refvel, reverse, smooth, centerline\\+refvel"),
        ({"target_speeds": "fast"}, "config.target_speeds must be one of grid, continuous, relative"),
    ],
)
def test_bad_command_options_are_refused(fields, message):
    with pytest.raises(ValueError, match=message):
        gym.make("RaceLLM-v0", **fields)


def test_a_composed_command_with_a_speed_needs_one():
    env = gym.make("RaceLLM-v0", **SHORT)
    with pytest.raises(ValueError, match="required for refvel commands \\(alone or composed\\)"):
        env.reset(seed=0, options={"command": "Stay in the middle", "behavior": "centerline+refvel"})
    with pytest.raises(ValueError, match="a centerline\\+refvel task needs a target_speed"):
        Task("centerline+refvel")


def test_relative_phrasings_are_held_out_and_their_changes_apply_to_the_current_speed():
    train = {normalize_command(text) for text, _ in RELATIVE_PHRASINGS["train"]}
    held_out = {normalize_command(text) for text, _ in RELATIVE_PHRASINGS["eval"]}
    assert len(held_out) == 5 and not train & held_out
    assert set(RELATIVE_PHRASINGS["eval"]).isdisjoint(RELATIVE_PHRASINGS["train"])
    assert dict(RELATIVE_PHRASINGS["train"])["Slow down by 20%"] == SpeedChange(0.8)
    assert dict(RELATIVE_PHRASINGS["train"])["Go 1.5 m/s faster than you are going"] == SpeedChange(1.0, 1.5)
    assert SpeedChange(0.8).target(4.0) == 3.2 and SpeedChange(1.0, -0.75).target(3.333) == 2.58
    assert SpeedChange(1.5).target(5.0) == CONTINUOUS_SPEEDS[1] and SpeedChange(1.0, -2).target(1.0) == 0.5
    command = sample_command(np.random.default_rng(0), "eval", "refvel", speeds="relative")
    assert command.target_speed is None and command.change is not None
    assert command.resolved(4.0).target_speed == command.change.target(4.0)
    assert sample_command(np.random.default_rng(0), "eval", "smooth", speeds="relative").change is None
    with pytest.raises(ValueError, match="speeds must be one of grid, continuous, relative"):
        sample_command(np.random.default_rng(0), "eval", "refvel", speeds="fast")


def test_a_relative_command_takes_its_target_from_the_state_history_and_rows_rebuild_it():
    config = {"target_speeds": "relative", "behaviors": ("refvel",), **SHORT}
    env_seed, observation, info = episodes.resets("RaceLLM-v0", 3, 0, config)[2]
    change = SpeedChange(**info["speed_change"])
    speed_now = float(observation["history"][-1, NAMES.index("v")])
    assert info["target_speed"] == change.target(speed_now)
    assert (info["command"], change) in RELATIVE_PHRASINGS["train"]
    # the episode as sampled, and as its row rebuilds it (the command's text with the resolved target)
    sampled = behaviors.Command(info["command"], "refvel", change=change)
    row = {"command": info["command"], "behavior": "refvel", "target_speed": info["target_speed"]}
    answer = format_answer(reference_params("refvel", info["target_speed"]), "hold it")
    steps = []
    for options in ({"command": sampled}, episodes.env_options(row)):
        env = gym.make("RaceLLM-v0", **config)
        _, start = env.reset(seed=env_seed, options=options)
        assert start["target_speed"] == info["target_speed"]
        steps.append(env.step(answer))
    assert steps[0][1] == steps[1][1] and steps[0][4]["improvement"] > 0
    numeric = NumericParams(gym.make("RaceLLM-v0", split="eval", **config))
    vector, start = numeric.reset(seed=4)
    factor, delta = start["speed_change"].values()
    assert vector.shape == numeric.observation_space.shape
    assert vector[4] == 0.0 and list(vector[-2:]) == pytest.approx([factor, delta])  # the change, no target


def test_the_decision_env_refuses_relative_commands():
    with pytest.raises(ValueError, match="target_speeds='relative' is a RaceLLM-v0 option"):
        gym.make("RaceLLMDecision-v0", target_speeds="relative")


def test_relative_command_lists_replace_the_refvel_commands_by_the_splits_relative_ones():
    for split in ("train", "eval"):
        relative = behaviors.commands(split, speeds="relative")
        grid = behaviors.commands(split)
        assert [c for c in relative if c.behavior != "refvel"] == [c for c in grid if c.behavior != "refvel"]
        texts = [c.text for c in relative if c.behavior == "refvel"]
        assert texts == [text for text, _ in behaviors.RELATIVE_PHRASINGS[split]]
    assert len(behaviors.commands("eval", speeds="relative")) == 20
    with pytest.raises(ValueError, match="speeds must be one of grid, continuous, relative, got 'fast'"):
        behaviors.commands("eval", speeds="fast")


def test_composed_commands_with_a_speed_are_relative_too_and_held_out():
    for name in ("centerline+refvel", "smooth+refvel"):
        train = behaviors.commands("train", name, speeds="relative")
        held_out = behaviors.commands("eval", name, speeds="relative")
        assert len(held_out) == 5 and len(train) == 3 * len(RELATIVE_PHRASINGS["train"])
        assert not {normalize_command(c.text) for c in train} & {normalize_command(c.text) for c in held_out}
        assert [c.change for c in held_out] == [change for _, change in RELATIVE_PHRASINGS["eval"]]
        assert all(c.target_speed is None and c.behavior == name for c in (*train, *held_out))
    sampled = sample_command(np.random.default_rng(0), "train", "smooth+refvel", speeds="relative")
    assert sampled in behaviors.commands("train", "smooth+refvel", speeds="relative")
    assert behaviors.commands("eval", "centerline+refvel", speeds="relative")[0].text == (
        "Stay directly on the middle of the track and reduce your current speed by 25%"
    )
    assert behaviors.commands("eval", "centerline+smooth", speeds="relative") == behaviors.commands(
        "eval", "centerline+smooth"
    )
    with pytest.raises(ValueError, match="relative commands change a speed: 'smooth' has none"):
        behaviors.relative_commands("eval", "smooth")


def test_a_composed_relative_command_resolves_its_target_from_the_state():
    env = gym.make("RaceLLM-v0", behaviors=("centerline+refvel",), target_speeds="relative", **SHORT)
    observation, info = env.reset(seed=5)
    speed_now = float(observation["history"][-1, NAMES.index("v")])
    assert info["target_speed"] == SpeedChange(**info["speed_change"]).target(speed_now)
    answer = format_answer(reference_params("centerline+refvel", info["target_speed"]), "both")
    assert env.step(answer)[4]["improvement"] > 0


def test_composed_command_lists_give_every_phrasing_and_five_evaluation_speeds():
    held_out = behaviors.commands("eval", "smooth+refvel")
    assert [c.target_speed for c in held_out] == list(behaviors.EVAL_SPEEDS)
    assert {c.text.replace(f"{c.target_speed:g}", "{speed}") for c in held_out} == set(
        COMPOSED_PHRASINGS["eval"]["smooth+refvel"]
    )
    assert len(behaviors.commands("train", "centerline+refvel")) == 4 * len(TRAIN_SPEEDS)
    assert [c.text for c in behaviors.commands("train", "centerline+smooth")] == list(
        COMPOSED_PHRASINGS["train"]["centerline+smooth"]
    )
