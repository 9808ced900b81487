"""Pictures: the drive is coloured by speed on the track; PNG files; text summaries; env render modes."""

import gymnasium as gym
import numpy as np
import pytest

from racellm_env import behaviors
from racellm_env.envs import RaceLLMEnv
from racellm_env.prompts import format_answer
from racellm_env.render import ansi_summary, figure, render_rgb, save_trajectory_png
from racellm_env.sim import Task, simulate


@pytest.fixture(scope="module")
def run():
    task = Task("reverse", track="training_ring", duration=2.0, warmup=1.0)
    return simulate(behaviors.reference_params("reverse"), task, seed=1, with_default=False)


def test_the_trajectory_is_drawn_coloured_by_speed_over_the_track(run):
    fig = figure(run, title="Reverse the vehicle")
    ax = fig.axes[0]
    (drive,) = ax.collections
    assert np.array_equal(drive.get_array(), np.abs(run.v[1:]))
    assert len(drive.get_segments()) == len(run.x) - 1
    labels = [line.get_label() for line in ax.lines]
    assert {"centreline", "racing line", "start", "new parameters"} <= set(labels)
    assert ax.get_title() == "Reverse the vehicle"


def test_rgb_pictures_have_the_asked_size_and_show_something(run):
    image = render_rgb(run, size=(320, 240))
    assert image.shape == (240, 320, 3) and image.dtype == np.uint8
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 50


def test_png_files_are_written(run, tmp_path):
    path = save_trajectory_png(run, tmp_path / "figures" / "reverse.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_an_early_end_is_marked():
    task = Task("refvel", 10.0, track="training_ring", duration=3.0, warmup=0.0)  # the fastest target allowed
    reckless = {
        "v_min": 4.0,
        "v_max": 30.0,
        "a_max": 20.0,
        "alat_max": 20.0,
        "track_safety_margin": 0.0,
        "qn": 0.0,
    }
    crash = simulate(reckless, task, seed=0, with_default=False)
    assert crash.events.left_track_at is not None
    assert "left track / crashed" in [line.get_label() for line in figure(crash).axes[0].lines]
    assert f"ended early: left the track at {crash.events.left_track_at:.2f} s" in ansi_summary(crash, {})


def test_envs_render_both_modes():
    env = gym.make("RaceLLM-v0", track="training_ring", duration=1.0, warmup=1.0, render_mode="ansi")
    env.reset(seed=0, options={"behavior": "smooth"})
    env.step(format_answer({"v_max": 2.0}, "slow down"))
    text = env.render()
    assert text.startswith("command: ") and "error: " in text and "driving: " in text
    env = gym.make(
        "RaceLLMDecision-v0", track="training_ring", warmup=1.0, settle=1.0, render_mode="rgb_array"
    )
    env.reset(seed=0)
    assert env.render().shape == (480, 640, 3)
    assert RaceLLMEnv(render_mode="rgb_array").render() is None  # nothing to draw before a reset
