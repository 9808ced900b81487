"""Episode conditions: tyre grip, mass, actuation delay, start speed and track, drawn per episode.

With conditions off (the default everywhere) every episode uses the nominal car of
:mod:`racellm_env.car` on the configured track, as RobotxR1 does. With conditions on, each episode
draws one value of every :data:`CONDITIONS` entry from its ``train`` or ``held_out`` range and a track
from :data:`TRACKS` of the same split. The controller is never told: the MPC keeps its nominal model
(it compensates the nominal 0.125 s delay), so the conditions show only in how the car drives, i.e. in
the state history. An *informed* env also names them in the prompt (:func:`describe`).

Grip, mass and delay are inputs of the compiled closed loop (:class:`racellm_env.closed_loop.ClosedLoop`),
so one compiled loop per track serves every condition; the start speed scales the seeded start state.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields

import numpy as np

from racellm_env.tracks import generator

SPLITS = ("train", "held_out")
"""Condition splits; they never overlap."""


@dataclass(frozen=True)
class Condition:
    """One quantity that varies between episodes."""

    name: str
    unit: str
    meaning: str
    nominal: float
    """Its value with conditions off (the car of :mod:`racellm_env.car`)."""
    train: tuple[float, float]
    """Range drawn from in the train split."""
    held_out: tuple[tuple[float, float], ...]
    """Ranges drawn from in the held-out split (uniformly over their total width); disjoint from ``train``."""

    @property
    def bounds(self) -> tuple[float, float]:
        """The smallest and largest value of either split: what a given condition is checked against."""
        ends = [self.train, *self.held_out]
        return min(low for low, _ in ends), max(high for _, high in ends)

    def draw(self, rng: np.random.Generator, split: str) -> float:
        ranges = [self.train] if split == "train" else list(self.held_out)
        widths = np.array([high - low for low, high in ranges])
        low, high = ranges[int(rng.choice(len(ranges), p=widths / widths.sum()))]
        return float(rng.uniform(low, high))

    def check(self, value: object) -> float:
        """``value`` as a float if it is a number within :attr:`bounds`, else a ``ValueError`` saying so."""
        low, high = self.bounds
        number = isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool)
        if not number or not math.isfinite(value) or not low <= value <= high:
            raise ValueError(f"condition {self.name!r} must be a number in [{low:g}, {high:g}] {self.unit}, got {value!r}")
        return float(value)


CONDITIONS: tuple[Condition, ...] = (
    Condition(
        "grip",
        "x",
        "tyre friction scale: the peak of both tyres' curves and the longitudinal limit grip * 9.81 m/s^2",
        1.0,
        (0.75, 1.0),
        ((0.65, 0.75), (1.0, 1.1)),
    ),
    Condition(
        "mass",
        "x",
        "mass and yaw inertia scale (load); motor and brake forces stay, so accelerating and braking "
        "weaken as 1 / mass",
        1.0,
        (0.9, 1.25),
        ((0.8, 0.9), (1.25, 1.4)),
    ),
    Condition(
        "delay",
        "s",
        "actuation delay of the car (the MPC still compensates the nominal 0.125 s); resolved to the "
        "plant's 12.5 ms substeps",
        0.125,
        (0.075, 0.15),
        ((0.05, 0.075), (0.15, 0.175)),
    ),
    Condition(
        "start_speed",
        "x",
        "start speed as a fraction of the racing line's planned speed at the start point",
        1.0,
        (0.5, 1.0),
        ((0.3, 0.5),),
    ),
)
"""The varied quantities with their nominal values and splits."""

BY_NAME: Mapping[str, Condition] = {c.name: c for c in CONDITIONS}

TRACKS: Mapping[str, tuple[str, ...]] = {
    "train": ("training_ring", *generator.names(generator.TRAIN_SEEDS)),
    "held_out": ("grand_tour", *generator.names(generator.HELD_OUT_SEEDS)),
}
"""Tracks each split draws from (uniformly): a built-in track plus generated ones (never shared)."""


@dataclass(frozen=True)
class Conditions:
    """The conditions of one episode (each field as in :data:`CONDITIONS`; the defaults are nominal)."""

    grip: float = 1.0
    mass: float = 1.0
    delay: float = 0.125
    start_speed: float = 1.0

    def __post_init__(self):
        for f in fields(self):
            object.__setattr__(self, f.name, BY_NAME[f.name].check(getattr(self, f.name)))

    def plant(self) -> np.ndarray:
        """``(grip, mass, delay)``: the closed loop's condition input."""
        return np.array([self.grip, self.mass, self.delay])

    @classmethod
    def of(cls, values: Conditions | Mapping[str, object]) -> Conditions:
        """Conditions from an instance or a partial dict (missing names are nominal, unknown ones an error)."""
        if isinstance(values, Conditions):
            return values
        if not isinstance(values, Mapping):
            raise ValueError(f"conditions must be a Conditions or a dict, got {type(values).__name__}")
        unknown = sorted(set(values) - set(BY_NAME))
        if unknown:
            raise ValueError(f"unknown condition(s) {unknown}; conditions: {', '.join(BY_NAME)}")
        return cls(**values)


NOMINAL = Conditions()


def check_split(split: str) -> str:
    """``split`` if it is ``"train"`` or ``"held_out"``, else a ``ValueError``."""
    if split not in SPLITS:
        raise ValueError(f"unknown conditions split {split!r}; choose one of {', '.join(SPLITS)}")
    return split


def draw(rng: np.random.Generator, split: str) -> tuple[Conditions, str]:
    """One episode's conditions and track from ``split``."""
    check_split(split)
    values = {c.name: c.draw(rng, split) for c in CONDITIONS}
    tracks = TRACKS[split]
    return Conditions(**values), tracks[int(rng.integers(len(tracks)))]


def describe(conditions: Conditions, track: str) -> str:
    """The conditions in words, for an informed prompt."""
    return (
        f"Track {track}; tyre grip {conditions.grip:.2f} x nominal; mass {conditions.mass:.2f} x nominal; "
        f"actuation delay {conditions.delay:.3f} s (the MPC assumes {NOMINAL.delay:g} s); start speed "
        f"{conditions.start_speed:.2f} x the planned speed."
    )


def markdown_table() -> str:
    """The conditions as a Markdown table (docs and docstrings)."""
    rows = ["| name | nominal | train | held-out | unit | meaning |", "|---|---|---|---|---|---|"]
    for c in CONDITIONS:
        held = " and ".join(f"[{low:g}, {high:g}]" for low, high in c.held_out)
        rows.append(f"| {c.name} | {c.nominal:g} | [{c.train[0]:g}, {c.train[1]:g}] | {held} | {c.unit} | {c.meaning} |")
    rows.append(f"| track | - | {', '.join(TRACKS['train'])} | {', '.join(TRACKS['held_out'])} | - | drawn uniformly |")
    return "\n".join(rows)
