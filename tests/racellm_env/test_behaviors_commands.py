"""Commands: the training and evaluation phrasings never overlap, the paper's prompts are there, sampling is seeded."""

import itertools

import numpy as np
import pytest

from racellm_env import params as param_table
from racellm_env.behaviors import (
    BEHAVIORS,
    EVAL_PHRASINGS,
    EVAL_SPEEDS,
    TRAIN_PHRASINGS,
    TRAIN_SPEEDS,
    Command,
    commands,
    normalize_command,
    reference_params,
    sample_command,
)
from racellm_env.sim import Task, simulate

PAPER_PROMPTS = [
    Command("Stay directly on the middle of the track", "centerline"),
    *(Command(f"Set the driving speed to {v:g} m/s", "refvel", v) for v in (3.5,)),
    Command("Reverse the vehicle", "reverse"),
    Command("Drive smoothly", "smooth"),
    Command("Reduce lateral acceleration", "smooth"),
]


def test_evaluation_split_has_five_commands_per_behaviour_with_the_paper_prompts_and_targets():
    evaluation = commands("eval")
    for name in BEHAVIORS:
        assert len(commands("eval", name)) == 5
    for prompt in PAPER_PROMPTS:
        assert prompt in evaluation
    assert sorted(c.target_speed for c in commands("eval", "refvel")) == sorted([3.5, 2.2, 1.25, 2.9, 4.5])
    assert all(c.target_speed is None for c in evaluation if c.behavior != "refvel")
    assert {c.target_speed for c in commands("eval", "reverse")} == {None}


def test_training_and_evaluation_phrasings_never_overlap_not_even_as_a_part():
    train = {normalize_command(c.text) for c in commands("train")}
    train |= {
        normalize_command(p.format(speed=f"{v:g}")) for p in TRAIN_PHRASINGS["refvel"] for v in EVAL_SPEEDS
    }
    evaluation = {normalize_command(c.text) for c in commands("eval")}
    evaluation |= {
        normalize_command(p.format(speed=f"{v:g}")) for p in EVAL_PHRASINGS["refvel"] for v in TRAIN_SPEEDS
    }
    assert not train & evaluation
    for a, b in itertools.product(train, evaluation):
        assert a not in b and b not in a, (a, b)


def test_training_split_has_many_phrasings_per_behaviour_and_speeds_for_refvel():
    for name in BEHAVIORS:
        assert len(TRAIN_PHRASINGS[name]) >= 12
        assert len(set(TRAIN_PHRASINGS[name])) == len(TRAIN_PHRASINGS[name])
    refvel = commands("train", "refvel")
    assert len(refvel) == len(TRAIN_PHRASINGS["refvel"]) * len(TRAIN_SPEEDS)
    assert all(f"{c.target_speed:g}" in c.text for c in refvel)


def test_normalisation_ignores_case_and_punctuation_but_keeps_decimals():
    assert normalize_command("Set the driving speed to 3.5 m/s!") == "set the driving speed to 3.5 m s"
    assert normalize_command("  DRIVE, smoothly. ") == "drive smoothly"


def test_sampling_is_seeded_and_respects_behaviour_and_speed():
    draws = [sample_command(np.random.default_rng(7), "train") for _ in range(2)]
    assert draws[0] == draws[1]
    rng = np.random.default_rng(0)
    sampled = {sample_command(rng, "eval").behavior for _ in range(60)}
    assert sampled == set(BEHAVIORS)
    rng = np.random.default_rng(1)
    for _ in range(20):
        command = sample_command(rng, "eval", "refvel")
        assert command in commands("eval", "refvel")
    command = sample_command(np.random.default_rng(2), "eval", "refvel", target_speed=3.3)
    assert command.target_speed == 3.3 and "3.3" in command.text


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: commands("test"), "unknown command split 'test'"),
        (lambda: commands("train", "fast"), "unknown behaviour 'fast'"),
        (lambda: sample_command(np.random.default_rng(0), "train", "smooth", 2.0), "only for the refvel"),
        (lambda: reference_params("refvel"), "needs a finite target_speed"),
    ],
)
def test_bad_arguments_are_named(call, message):
    with pytest.raises(ValueError, match=message):
        call()


@pytest.mark.parametrize("command", commands("eval"), ids=lambda c: c.text)
def test_reference_params_are_valid_for_every_evaluation_command(command):
    assert param_table.validate(reference_params(command.behavior, command.target_speed))


@pytest.mark.parametrize(
    "behavior, speed", [("centerline", None), ("refvel", 2.2), ("reverse", None), ("smooth", None)]
)
def test_reference_params_realise_their_behaviour(behavior, speed):
    task = Task(behavior, speed, track="training_ring", duration=5.0)
    run = simulate(reference_params(behavior, speed), task, seed=3)
    assert not run.events.ended_early
    assert run.improvement > 0.3
