"""The track generator: seeded, validated tracks with hairpins and sweepers; rejections logged."""

import logging

import numpy as np
import pytest

from racellm_env import sim
from racellm_env.envs import common
from racellm_env.params import DEFAULTS
from racellm_env.tracks import ClosedPath, generator, load_track, track_source
from racellm_env.tracks.generator import LIMITS


def test_a_seed_always_gives_the_same_track_and_seeds_differ():
    first, again, other = generator.generate(7), generator.generate(7), generator.generate(8)
    assert np.array_equal(first.centreline.x, again.centreline.x)
    assert first.name == "generated-7"
    assert first.length != other.length


@pytest.mark.parametrize("seed", [*generator.TRAIN_SEEDS, *generator.HELD_OUT_SEEDS])
def test_pool_tracks_meet_the_limits(seed):
    track = load_track(generator.name(seed))
    assert generator.check(track.centreline) is None
    low, high = LIMITS.half_width
    assert low - 1e-9 <= track.w_left.min() and track.w_left.max() <= high + 1e-9
    turns = generator.turns(track.centreline)
    assert any(t.min_radius <= LIMITS.hairpin_radius and t.angle >= LIMITS.hairpin_turn for t in turns)
    assert any(t.min_radius >= LIMITS.sweeper_radius and t.angle >= LIMITS.sweeper_turn for t in turns)
    assert 1.0 / np.abs(track.centreline.curvature).max() >= LIMITS.min_radius


def test_rejected_draws_are_logged_with_their_reason(caplog):
    with caplog.at_level(logging.INFO, logger="racellm_env.tracks.generator"):
        generator.generate(1)
    rejected = [r.getMessage() for r in caplog.records if "rejected" in r.getMessage()]
    assert rejected and all("drawing again" in message for message in rejected)


def _circle(radius: float) -> ClosedPath:
    angle = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    return ClosedPath.through(radius * np.cos(angle), radius * np.sin(angle))


def test_check_names_what_is_wrong():
    assert "length" in generator.check(_circle(3.0))  # 19 m
    assert "no hairpin" in generator.check(_circle(10.0))
    angle = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    squashed = ClosedPath.through(20 * np.cos(angle), 0.8 * np.sin(angle))
    assert "tighter" in generator.check(squashed)


def test_generated_names_are_tracks_and_bad_ones_are_refused():
    assert generator.seed_of("generated-12") == 12
    assert generator.seed_of("generated-x") is None and generator.seed_of("generated-") is None
    assert track_source("generated-3") == ("generated-3", "")
    assert common.check_track("generated-3") == "generated-3"
    with pytest.raises(ValueError, match="generated-<seed>"):
        common.check_track("generated-three")


@pytest.mark.slow
def test_the_default_mpc_laps_a_generated_track():
    run = sim.simulate(DEFAULTS, sim.Task("centerline", track="generated-1"), seed=0, with_default=False)
    assert not run.events.ended_early and run.events.lap_completed_at is not None
