"""Schedules as data: the paper's defaults, scaling to other budgets, and clear errors."""

from __future__ import annotations

import pytest

from bpf_prune import PruneEvent, Schedule, schedules


def plan(schedule):
    return [(e.stage, e.step, round(e.ratio, 6)) for e in schedule.events]


def test_paper_defaults():
    assert plan(schedules.post_training(0.3)) == [("post", 0, 0.3)]
    assert plan(schedules.sft_stage(0.3)) == [("sft", 100, 0.3)]
    assert plan(schedules.bpf_rl(0.3)) == [("rl", 400, 0.1), ("rl", 500, 0.2), ("rl", 600, 0.3)]
    sft_rl = schedules.bpf_sft_rl(0.3)
    assert plan(sft_rl) == [("sft", 100, 0.15), ("rl", 400, 0.2), ("rl", 500, 0.25), ("rl", 600, 0.3)]
    assert sft_rl.target == pytest.approx(0.3) and (sft_rl.sft_steps, sft_rl.rl_steps) == (200, 900)
    assert [e.step for e in sft_rl.for_stage("rl")] == [400, 500, 600]
    assert sft_rl.ratio_at("rl", 500) == pytest.approx(0.25) and sft_rl.ratio_at("rl", 501) is None


def test_scaled_to_small_budgets():
    assert plan(schedules.bpf_sft_rl(0.2, sft_steps=20, rl_steps=45)) == [
        ("sft", 10, 0.1),
        ("rl", 20, 0.133333),
        ("rl", 25, 0.166667),
        ("rl", 30, 0.2),
    ]
    assert [e.step for e in schedules.bpf_rl(0.3, rl_steps=9).events] == [4, 5, 6]
    assert [e.step for e in schedules.bpf_rl(0.3, rl_steps=3).events] == [1, 2, 3]
    custom_rl = schedules.bpf_rl(0.45, rl_steps=100, events=5, warmup=10, interval=20)
    assert [e.step for e in custom_rl.events] == [10, 30, 50, 70, 90]


def test_custom_events():
    schedule = schedules.custom([("sft", 5, 0.1), PruneEvent("rl", 3, 0.1), ("rl", 7, 0.25)], rl_steps=10)
    assert plan(schedule) == [("sft", 5, 0.1), ("rl", 3, 0.1), ("rl", 7, 0.25)]


@pytest.mark.parametrize(
    ("build", "message"),
    [
        (
            lambda: schedules.bpf_rl(0.3, rl_steps=2),
            r"event at rl step 3 is past the end of the rl stage \(2 steps\)",
        ),
        (lambda: schedules.custom([("rl", 5, 0.2), ("rl", 6, 0.1)]), "ratio decreases from 0.2"),
        (lambda: schedules.custom([("rl", 5, 0.2), ("sft", 6, 0.3)]), "must be in training order"),
        (lambda: schedules.custom([("rl", 5, 0.1), ("rl", 5, 0.2)]), "distinct steps"),
        (lambda: schedules.custom([("rl", 5, 1.0)]), r"ratio 1.0 must be a number in \[0, 1\)"),
        (lambda: schedules.custom([("rl", 5, -0.1)]), r"must be a number in \[0, 1\)"),
        (lambda: schedules.custom([("rl", 0, 0.1)]), "must be >= 1"),
        (lambda: schedules.custom([("post", 3, 0.1)]), "post-training events have step 0"),
        (lambda: schedules.custom([("dpo", 3, 0.1)]), "event stage 'dpo'"),
        (lambda: schedules.custom([]), "has no events"),
        (lambda: schedules.custom([("rl", 3)]), r"give a PruneEvent or a \(stage, step, ratio\) tuple"),
        (lambda: schedules.bpf_rl(0.0), r"target=0.0: must be a number in \(0, 1\)"),
        (lambda: schedules.bpf_rl(1.2), "target=1.2"),
        (lambda: schedules.bpf_rl(0.3, events=0), "events=0"),
        (lambda: schedules.bpf_sft_rl(0.3, sft_share=1.0), "sft_share=1.0"),
        (lambda: schedules.sft_stage(0.3, sft_steps=0), "sft_steps=0 must be a positive integer"),
        (lambda: Schedule("x", (PruneEvent("rl", 2, 0.1),), rl_steps=1), "past the end"),
    ],
)
def test_invalid_schedules_say_what_is_wrong(build, message):
    with pytest.raises(ValueError, match=message):
        build()
