"""Closed-loop runs: laps, behaviours, determinism, bad input, solver failures."""

import math
from pathlib import Path

import numpy as np
import pytest

from racellm_env import params as param_table
from racellm_env.behaviors import BEHAVIORS, avg_improve, improvement, rms_error
from racellm_env.closed_loop import closed_loop
from racellm_env.sim import Drive, Task, simulate, start_state
from racellm_env.tracks import BUILTIN_TRACKS


@pytest.mark.parametrize("track", BUILTIN_TRACKS)
def test_default_parameters_drive_a_full_lap_on_the_track(track):
    lap = Task("centerline", track=track).tested_seconds
    task = Task("centerline", track=track, duration=1.1 * lap, warmup=0.0)
    run = simulate(param_table.DEFAULTS, task, seed=2, with_default=False)
    assert run.events.left_track_at is None and run.events.crashed_at is None
    assert run.events.lap_completed_at is not None
    assert run.events.solver_fallbacks == 0
    assert np.all(np.abs(run.n) < 0.4)


TUNED = [
    (Task("centerline"), {"track_safety_margin": 0.65}),
    (Task("refvel", target_speed=1.25), {"v_max": 1.25}),
    (Task("refvel", target_speed=3.5), {"v_min": 3.5, "v_max": 3.5}),
    (Task("reverse"), {"v_min": -2.0, "v_max": -1.0}),
    (Task("smooth"), {"v_max": 3.0, "qac": 1.0, "alat_max": 3.0}),
]


@pytest.mark.parametrize("task, tuned", TUNED, ids=lambda v: getattr(v, "behavior", None) or str(v))
def test_tuned_parameters_beat_the_default_on_their_behaviour(task, tuned):
    run = simulate(tuned, Task(task.behavior, task.target_speed, duration=8.0), seed=5)
    assert not run.events.ended_early
    assert run.error < 0.6 * run.default_error
    assert run.improvement > 0.4


def test_reversing_drives_backwards():
    run = simulate({"v_min": -2.0, "v_max": -1.0}, Task("reverse", duration=6.0), seed=1, with_default=False)
    tested = run.v[run.switch :]
    assert np.all(tested[-40:] < -0.8) and run.s[-1] < run.s[run.switch]


def test_same_seed_same_result_bit_for_bit():
    task = Task("refvel", target_speed=2.9, duration=3.0)
    a = simulate({"v_max": 2.9}, task, seed=11, with_default=False)
    b = simulate({"v_max": 2.9}, task, seed=11, with_default=False)
    c = simulate({"v_max": 2.9}, task, seed=12, with_default=False)
    for name in ("s", "n", "v", "accel_long", "accel_lat", "x", "y"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.s, c.s)
    assert a.error == b.error


@pytest.mark.parametrize(
    "params, pieces",
    [
        ({"qv": float("nan")}, ["qv", "nan", "[0.0, 100.0]"]),
        ({"v_max": float("inf")}, ["v_max", "inf", "[-1.0, 30.0]"]),
        ({"qn": "20"}, ["qn", "'20'", "str"]),
        ({"qn": True}, ["qn", "True"]),
        ({"speed": 3.0}, ["speed", "known parameters"]),
        ({"a_min": 1.0}, ["a_min", "1.0", "[-20.0, 0.0]"]),
        ({"track_safety_margin": -0.1}, ["track_safety_margin", "-0.1", "[0.0, 1.0]"]),
    ],
)
def test_invalid_parameters_raise_a_value_error_naming_them(params, pieces):
    with pytest.raises(ValueError) as info:
        simulate(params, Task("centerline", duration=1.0))
    for piece in pieces:
        assert piece in str(info.value)


def test_invalid_tasks_and_seeds():
    with pytest.raises(ValueError, match="unknown behaviour"):
        Task("drift")
    with pytest.raises(ValueError, match="target_speed"):
        Task("refvel")
    with pytest.raises(ValueError, match="takes no target_speed"):
        Task("smooth", target_speed=2.0)
    for speed in (-3, 0.0, 1e9, float("nan"), float("inf")):
        with pytest.raises(ValueError, match=r"target_speed must be a number in \[0.1, 10\] m/s"):
            Task("refvel", target_speed=speed)
    with pytest.raises(ValueError, match=r"target_speed must be a number in \[0.1, 10\] m/s, got '3'"):
        Task("refvel", target_speed="3")
    with pytest.raises(ValueError, match=r"Task\.track must be a track name or a CSV path, got 7"):
        Task(track=7)
    assert Task(track=Path("my.csv")) == Task(track="my.csv")
    with pytest.raises(ValueError, match="duration"):
        Task("smooth", duration=-1.0)
    assert Task("reverse").target_speed == -1.0
    with pytest.raises(ValueError, match="seed must be an integer"):
        simulate({}, Task(duration=1.0), seed=1.5)
    with pytest.raises(ValueError, match="task must be"):
        simulate({}, "centerline")


def test_leaving_the_track_ends_the_run_with_the_penalty():
    run = simulate(
        {"alat_max": 20.0, "v_min": 4.0, "v_max": 30.0, "qn": 0.0, "qalpha": 0.0, "qv": 100.0},
        Task("centerline", duration=8.0),
        seed=3,
    )
    assert run.events.left_track_at is not None and run.events.ended_early
    driven = run.residuals()
    assert len(driven) < run.expected_samples
    expected = rms_error(driven, run.expected_samples, BEHAVIORS["centerline"].penalty)
    assert run.error == pytest.approx(expected) and run.error > run.default_error


def test_a_failed_qp_keeps_the_warm_start_and_is_reported():
    loop = closed_loop("grand_tour")
    p = param_table.as_vector(param_table.DEFAULTS)
    carry = loop.initial_carry(start_state("grand_tour", 0), p)
    start, guess = loop.prepare(carry)
    broken = np.array(guess).ravel()
    broken[10] = np.nan
    plan, failed = loop.iteration(start, broken, p)
    assert float(failed) == 1.0
    plan, failed = loop.iteration(start, guess, p)
    assert float(failed) == 0.0 and np.all(np.isfinite(np.array(plan)))


@pytest.mark.parametrize(
    "extreme",
    [
        {
            "alat_max": 0.0,
            "track_safety_margin": 1.0,
            "v_min": 4.0,
            "v_max": 30.0,
            "a_max": 20.0,
            "a_min": -20.0,
        },
        {"qv": 0.0, "qn": 0.0, "qalpha": 0.0, "qac": 0.0, "qddelta": 0.0},
        {"v_min": 4.0, "v_max": -1.0, "a_min": 0.0, "a_max": 0.0},
    ],
)
def test_extreme_parameters_never_crash_a_run(extreme):
    run = simulate(extreme, Task("smooth", duration=5.0), seed=3, with_default=False)
    assert math.isfinite(run.error) and run.events.steps > run.switch


def test_drive_continues_and_copies_independently():
    drive = Drive("training_ring", seed=4)
    drive.drive({}, 1.0)
    twin = drive.copy()
    drive.drive({"v_max": 2.0}, 2.0)
    twin.drive({}, 2.0)
    assert drive.samples == twin.samples == 61
    assert drive.log[3, -1] < twin.log[3, -1] - 1.0


def test_ipopt_reference_agrees_with_rti_over_a_short_run():
    task = Task("centerline", duration=2.0, warmup=0.0)
    rti = simulate({}, task, seed=0, with_default=False)
    ref = simulate({}, task, seed=0, solver="ipopt", with_default=False)
    assert np.abs(rti.n - ref.n).max() < 0.02 and np.abs(rti.v - ref.v).max() < 0.05
    with pytest.raises(ValueError, match="unknown MPC solver"):
        simulate({}, task, solver="osqp")


def test_avg_improve_is_the_papers_equation():
    assert improvement(0.5, 1.0) == 0.5
    assert avg_improve({"centerline": 0.5, "refvel": 0.25, "reverse": 1.0, "smooth": -0.15}) == pytest.approx(
        40.0
    )
    with pytest.raises(ValueError, match="unknown behaviour"):
        avg_improve({"flying": 1.0})
