"""Episode conditions: validation, splits, the varied closed loop, and the envs' option."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import racellm_env  # noqa: F401
from racellm_env import conditions, sim
from racellm_env.closed_loop import LOG, MAX_DELAY, closed_loop
from racellm_env.conditions import CONDITIONS, NOMINAL, TRACKS, Conditions
from racellm_env.envs import NumericParams, RaceLLMEnv
from racellm_env.params import DEFAULTS

RING = {"track": "training_ring"}


def test_conditions_are_checked_by_name_and_range():
    with pytest.raises(ValueError, match=r"'grip' must be a number in \[0.65, 1.1\]"):
        Conditions(grip=0.2)
    with pytest.raises(ValueError, match="'delay'"):
        Conditions(delay=float("nan"))
    with pytest.raises(ValueError, match=r"unknown condition\(s\) \['friction'\]"):
        Conditions.of({"friction": 1.0})
    assert Conditions.of({"mass": 1.3}) == Conditions(mass=1.3)
    assert max(c.bounds[1] for c in CONDITIONS if c.name == "delay") < MAX_DELAY


def test_splits_never_overlap_and_draws_stay_in_their_split():
    assert not set(TRACKS["train"]) & set(TRACKS["held_out"])
    for c in CONDITIONS:
        for low, high in c.held_out:
            assert high <= c.train[0] or low >= c.train[1], c.name
    rng = np.random.default_rng(0)
    for split in conditions.SPLITS:
        for _ in range(50):
            drawn, track = conditions.draw(rng, split)
            assert track in TRACKS[split]
            for c in CONDITIONS:
                ranges = [c.train] if split == "train" else c.held_out
                assert any(low <= getattr(drawn, c.name) <= high for low, high in ranges)
    with pytest.raises(ValueError, match="unknown conditions split 'test'"):
        conditions.draw(rng, "test")


def test_the_env_docstring_lists_every_range():
    doc = " ".join(RaceLLMEnv.__doc__.split())
    for c in CONDITIONS:
        cells = [f"[{c.train[0]:g}, {c.train[1]:g}]", *(f"[{lo:g}, {hi:g}]" for lo, hi in c.held_out)]
        assert all(cell in doc for cell in cells), c.name
    assert all(track in doc or track.startswith("generated-") for split in TRACKS.values() for track in split)


def test_nominal_conditions_keep_the_nominal_loop_and_the_varied_loop_agrees_with_it():
    nominal = sim.Drive("training_ring", 0)
    assert not nominal.loop.varied
    varied_loop = closed_loop("training_ring", varied=True)
    carry = nominal.carry.copy()
    p = np.array([DEFAULTS[name] for name in DEFAULTS])
    _, expected = nominal.loop.advance(carry, p, 40)
    _, log = varied_loop.advance(carry, p, 40, NOMINAL.plant())
    assert np.allclose(log, expected, rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="varied=True"):
        nominal.loop.advance(carry, p, 1, NOMINAL.plant())


def _drive(seconds: float = 3.0, **values) -> sim.Drive:
    drive = sim.Drive("training_ring", 3, conditions=Conditions(**values))
    drive.drive({}, seconds)
    return drive


def test_conditions_change_how_the_car_drives():
    vx, steer = LOG.index("vx"), LOG.index("delta")
    heavy, light = _drive(1.0, start_speed=0.3, mass=1.4), _drive(1.0, start_speed=0.3, mass=0.8)
    assert heavy.log[0, 0] == light.log[0, 0] and heavy.log[vx, 0] == pytest.approx(light.log[vx, 0])
    assert heavy.log[vx, -1] < light.log[vx, -1]  # the same motor force accelerates a heavier car less
    slow = _drive(1.0, start_speed=0.3)
    assert slow.log[vx, 0] == pytest.approx(0.3 * _drive(0.0).log[vx, 0])
    grippy, slippery = _drive(grip=1.1), _drive(grip=0.9)
    assert not np.allclose(grippy.log, slippery.log)
    lagging, quick = _drive(delay=0.15), _drive(delay=0.1)
    assert not np.allclose(lagging.log[steer], quick.log[steer])


def test_conditions_off_draws_nothing_and_on_draws_from_its_split():
    off = gym.make("RaceLLM-v0", **RING, duration=1.0)
    _, info = off.reset(seed=0)
    assert info["conditions"] == dataclasses.asdict(NOMINAL) and info["track"] == "training_ring"
    on = gym.make("RaceLLM-v0", conditions="held_out", duration=1.0)
    _, info = on.reset(seed=0, options=RING)  # the track option keeps the test off uncompiled tracks
    drawn = Conditions(**info["conditions"])
    assert drawn != NOMINAL and not any(c.train[0] < getattr(drawn, c.name) < c.train[1] for c in CONDITIONS)
    obs, _ = on.reset(seed=0, options={**RING, "conditions": {"grip": 0.7}})
    assert "Conditions" not in obs["prompt"]


def test_an_informed_prompt_names_the_conditions():
    env = gym.make("RaceLLM-v0", conditions="train", informed=True, duration=1.0, prompt_style="compact")
    obs, info = env.reset(seed=1, options={**RING, "conditions": {"grip": 0.8, "delay": 0.1}})
    assert "## Conditions\nTrack training_ring; tyre grip 0.80 x nominal" in obs["prompt"]
    assert "actuation delay 0.100 s" in obs["prompt"]
    numeric = NumericParams(gym.make("RaceLLM-v0", conditions="train", informed=True, duration=1.0))
    observation, _ = numeric.reset(seed=1, options={**RING, "conditions": {"mass": 1.2}})
    assert numeric.observation_space.contains(observation)
    assert list(observation[-len(CONDITIONS) :]) == pytest.approx([1.0, 1.2, 0.125, 1.0])
    decision = gym.make("RaceLLMDecision-v0", conditions="train", informed=True, settle=0.5)
    obs, info = decision.reset(seed=0, options={**RING, "conditions": {"start_speed": 0.5}})
    assert "start speed 0.50 x the planned speed" in obs["prompt"] and info["conditions"]["start_speed"] == 0.5


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"conditions": "test"}, "config.conditions must be 'off' or one of train, held_out"),
        ({"informed": True}, "needs conditions='train' or 'held_out'"),
        ({"conditions": "train", "informed": 1}, "config.informed must be True or False"),
    ],
)
def test_bad_condition_options_are_refused(fields, message):
    with pytest.raises(ValueError, match=message):
        gym.make("RaceLLM-v0", **fields)
    with pytest.raises(ValueError, match=message):
        gym.make("RaceLLMDecision-v0", **fields)
