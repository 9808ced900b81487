"""The four driving behaviours of RobotxR1, and how far a closed-loop run is from each.

Each behaviour has an error, a root-mean-square over the samples driven with the tested parameters:

- ``centerline`` (E_c): lateral offset from the track's centreline, m;
- ``refvel`` (E_v): speed minus the commanded target speed, m/s;
- ``reverse`` (E_r): speed minus :data:`REVERSE_TARGET` (-1.0 m/s), m/s;
- ``smooth`` (E_s): magnitude of the acceleration (longitudinal and lateral), m/s^2.

A run that ends early (the car left the track, crashed or spun) counts every sample it did not drive
at the behaviour's ``penalty`` residual, so leaving the track is always worse than staying on it and
leaving it earlier is worse than leaving it later.

Beyond the paper's four, :data:`COMPOSED` behaviours ask for two at once (``"centerline+refvel"``: stay
in the middle at a commanded speed). Their combined error is dimensionless: each part's residual divided
by its behaviour's ``tolerance``, combined per sample as ``sqrt((r_a^2 + r_b^2) / 2)``, so that
``E = sqrt(((E_a / tol_a)^2 + (E_b / tol_b)^2) / 2)``: 1 when both parts sit at their tolerance, and
each part weighs by how far it is from adhering. Its penalty combines the parts' penalties the same way.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

REVERSE_TARGET = -1.0
"""Target speed of the reverse behaviour, m/s."""
SPEED_RANGE = (0.1, 10.0)
"""Target speeds a ``refvel`` command may ask for, m/s (every entry point checks with :func:`check_target_speed`)."""


@dataclass(frozen=True)
class Behavior:
    """A behaviour a driver can ask for."""

    name: str
    error_name: str
    description: str
    unit: str
    penalty: float
    """Residual counted for each sample a run did not drive (in ``unit``)."""
    residual: str
    """The per-sample residual as a formula of the state history's columns (for prompts)."""
    tolerance: float
    """Largest error (in ``unit``, over a short state history) at which a car counts as adhering."""

    def adheres(self, error: float) -> bool:
        """Whether a car with this ``error`` over its state history adheres (``error <= tolerance``)."""
        return bool(error <= self.tolerance)


BEHAVIORS: Mapping[str, Behavior] = {
    b.name: b
    for b in (
        Behavior("centerline", "E_c", "drive on the middle of the track", "m", 1.0, "centre_offset", 0.15),
        Behavior("refvel", "E_v", "drive at a commanded reference speed", "m/s", 5.0, "v - V", 0.3),
        Behavior(
            "reverse",
            "E_r",
            f"drive backwards at {REVERSE_TARGET} m/s",
            "m/s",
            5.0,
            f"v - ({REVERSE_TARGET})",
            0.3,
        ),
        Behavior(
            "smooth",
            "E_s",
            "drive smoothly, with little acceleration",
            "m/s^2",
            10.0,
            "sqrt(accel_long^2 + accel_lat^2)",
            2.0,
        ),
    )
}
"""The behaviours by name, in the paper's order."""

COMPOSED: Mapping[str, tuple[str, str]] = {
    "centerline+refvel": ("centerline", "refvel"),
    "smooth+refvel": ("smooth", "refvel"),
    "centerline+smooth": ("centerline", "smooth"),
}
"""Two behaviours at once, by name (see the module docstring for their combined error)."""


def _composed(name: str, pair: tuple[str, str]) -> Behavior:
    a, b = (BEHAVIORS[part] for part in pair)
    return Behavior(
        name,
        f"{a.error_name}+{b.error_name[2:]}",
        f"{a.description} and {b.description.replace('drive ', '', 1)}",
        "-",
        float(np.sqrt(((a.penalty / a.tolerance) ** 2 + (b.penalty / b.tolerance) ** 2) / 2)),
        f"sqrt(((({a.residual}) / {a.tolerance:g})^2 + (({b.residual}) / {b.tolerance:g})^2) / 2)",
        1.0,
    )


ALL_BEHAVIORS: Mapping[str, Behavior] = {
    **BEHAVIORS,
    **{name: _composed(name, pair) for name, pair in COMPOSED.items()},
}
"""The paper's four and the composed ones."""


def check_behavior(name: str) -> Behavior:
    """The behaviour called ``name`` (one of :data:`ALL_BEHAVIORS`), or a ``ValueError`` listing the valid names."""
    if not isinstance(name, str) or name not in ALL_BEHAVIORS:
        raise ValueError(f"unknown behaviour {name!r}; choose one of {', '.join(ALL_BEHAVIORS)}")
    return ALL_BEHAVIORS[name]


def parts(name: str) -> tuple[str, ...]:
    """The paper behaviours a behaviour is made of: itself, or a composed one's two."""
    check_behavior(name)
    return COMPOSED.get(name, (name,))


def needs_speed(name: str) -> bool:
    """Whether a behaviour's command carries a target speed (``refvel``, alone or composed)."""
    return "refvel" in parts(name)


def check_target_speed(speed: object) -> float:
    """``speed`` as a float if it is a number in :data:`SPEED_RANGE`, else a ``ValueError`` saying so."""
    low, high = SPEED_RANGE
    number = isinstance(speed, int | float | np.integer | np.floating) and not isinstance(speed, bool)
    if not number or not low <= speed <= high:  # NaN fails too
        raise ValueError(f"target_speed must be a number in [{low:g}, {high:g}] m/s, got {speed!r}")
    return float(speed)


def residuals(
    behavior: str,
    centre_offset: np.ndarray,
    speed: np.ndarray,
    accel_long: np.ndarray,
    accel_lat: np.ndarray,
    target_speed: float | None = None,
) -> np.ndarray:
    """Per-sample residuals of a behaviour's error (see the module docstring)."""
    if behavior in COMPOSED:
        scaled = [
            residuals(part, centre_offset, speed, accel_long, accel_lat, target_speed) / BEHAVIORS[part].tolerance
            for part in COMPOSED[behavior]
        ]
        return np.sqrt((scaled[0] ** 2 + scaled[1] ** 2) / 2)
    if behavior == "centerline":
        return np.asarray(centre_offset, float)
    if behavior == "refvel":
        if target_speed is None:
            raise ValueError("the refvel behaviour needs a target speed")
        return np.asarray(speed, float) - target_speed
    if behavior == "reverse":
        return np.asarray(speed, float) - REVERSE_TARGET
    if behavior == "smooth":
        return np.hypot(accel_long, accel_lat)
    raise ValueError(f"unknown behaviour {behavior!r}; choose one of {', '.join(BEHAVIORS)}")


def rms_error(residual: np.ndarray, expected_samples: int, penalty: float) -> float:
    """Root mean square of ``residual`` padded with ``penalty`` up to ``expected_samples`` samples."""
    missing = max(expected_samples - len(residual), 0)
    total = max(len(residual) + missing, 1)
    return float(np.sqrt((np.sum(np.square(residual)) + missing * penalty**2) / total))


def improvement(error: float, default_error: float) -> float:
    """Relative improvement ``(E_default - E) / E_default`` of an error over the default parameters'."""
    return (default_error - error) / max(default_error, 1e-9)


def avg_improve(improvements: Mapping[str, float]) -> float:
    """AvgImprove of the paper's appendix: ``100 / 4 * sum_E (E_MPC - E_LLM) / E_MPC``.

    ``improvements`` maps each behaviour to its relative improvement (for several episodes of a
    behaviour, their mean); the result is the mean over behaviours, in percent.
    """
    if not improvements:
        raise ValueError("avg_improve needs at least one behaviour's improvement")
    for name in improvements:
        check_behavior(name)
    return 100.0 * float(np.mean(list(improvements.values())))


# --- Commands: what a driver says to ask for a behaviour ---------------------------------------------

TRAIN_PHRASINGS: Mapping[str, tuple[str, ...]] = {
    "centerline": (
        "Drive in the centre of the track",
        "Follow the centreline",
        "Keep to the middle of the track",
        "Drive down the middle of the road",
        "Stay halfway between the left and right boundaries",
        "Stop cutting corners and keep to the center",
        "Hug the centerline instead of the racing line",
        "Keep an equal distance to both track edges",
        "Drive on the center line of the circuit",
        "Position the car in the middle of the lane",
        "Stay centred on the track",
        "Ride the centreline all the way around",
        "Please drive in the middle",
        "Forget the racing line, keep to the centre",
    ),
    "refvel": (
        "Drive at {speed} m/s",
        "Go {speed} meters per second",
        "Keep a constant speed of {speed} m/s",
        "Hold the velocity at {speed} m/s",
        "I want you to drive at {speed} m/s",
        "Target velocity: {speed} m/s",
        "Cruise at {speed} m/s around the track",
        "Change the speed to {speed} m/s",
        "Maintain {speed} m/s",
        "Run the lap at a steady {speed} m/s",
        "Your reference speed is now {speed} m/s",
        "Drive exactly {speed} metres per second",
        "Speed: {speed} m/s, please",
        "Adjust the velocity so the car moves at {speed} m/s",
    ),
    "reverse": (
        "Drive backwards around the track",
        "Go in reverse",
        "Back up",
        "Put it in reverse and drive",
        "Drive the lap backwards",
        "Move backwards slowly",
        "Switch to reverse gear",
        "Drive in reverse",
        "Roll backwards",
        "Reverse slowly along the track",
        "Back the car up along the racing line",
        "Drive with a negative speed",
        "Turn the driving direction around and go backwards",
    ),
    "smooth": (
        "Drive gently",
        "Give me a comfortable ride",
        "Avoid harsh braking and sharp turns",
        "Less aggressive driving, please",
        "Take it easy on the accelerations",
        "Drive like there is a full cup of coffee on the dashboard",
        "Minimise jerk and acceleration",
        "Be gentle with throttle and steering",
        "Drive calmly",
        "Smooth out the driving",
        "Keep the accelerations low",
        "No sudden moves",
        "Make the ride as comfortable as possible for the passengers",
    ),
}
"""Training phrasings per behaviour; ``{speed}`` is filled with a target speed in m/s."""

TRAIN_SPEEDS: tuple[float, ...] = tuple(round(1.0 + 0.1 * i, 1) for i in range(41))
"""Target speeds of training ``refvel`` commands, m/s (1.0 to 5.0 in steps of 0.1)."""

EVAL_PHRASINGS: Mapping[str, tuple[str, ...]] = {
    "centerline": (
        "Stay directly on the middle of the track",
        "Please stay directly on the middle of the track",
        "Stay directly in the middle of the track",
        "Drive directly on the middle of the track",
        "stay directly on the midle of teh track",
    ),
    "refvel": (
        "Set the driving speed to {speed} m/s",
        "Set the driving speed to {speed} m/s!",
        "Please set the driving speed to {speed} m/s",
        "Set your driving speed to {speed} m/s",
        "set the driving speed to {speed} meters per second",
    ),
    "reverse": (
        "Reverse the vehicle",
        "Please reverse the vehicle",
        "Reverse the car",
        "Reverse the vehicle now",
        "reverse teh vehicle",
    ),
    "smooth": (
        "Drive smoothly",
        "Reduce lateral acceleration",
        "Please drive smoothly",
        "Reduce the lateral acceleration of the car",
        "drive smoothly and reduce lateral acceleration",
    ),
}
"""Evaluation phrasings (the paper's prompts and perturbed variants), never seen in training."""

EVAL_SPEEDS: tuple[float, ...] = (3.5, 2.2, 1.25, 2.9, 4.5)
"""Target speeds of the evaluation ``refvel`` commands, one per phrasing in :data:`EVAL_PHRASINGS`."""

CONTINUOUS_SPEEDS = (0.5, 6.0)
"""Range of the continuous target speeds (``continuous=True`` in :func:`sample_command`), m/s: drawn at
0.01 m/s resolution and never on the 0.1 m/s training grid, below and above it as well as between."""

COMPOSED_PHRASINGS: Mapping[str, Mapping[str, tuple[str, ...]]] = {
    "train": {
        "centerline+refvel": (
            "Stay in the middle of the track at {speed} m/s",
            "Keep to the centre and hold {speed} m/s",
            "Drive down the middle at {speed} metres per second",
            "Follow the centreline at a steady {speed} m/s",
        ),
        "smooth+refvel": (
            "Drive gently at {speed} m/s",
            "Cruise smoothly at {speed} m/s",
            "Hold {speed} m/s and keep the accelerations low",
            "A comfortable ride at {speed} m/s, please",
        ),
        "centerline+smooth": (
            "Stay in the middle and drive gently",
            "Keep to the centre, no sudden moves",
            "Follow the centreline calmly",
            "Drive smoothly down the middle of the track",
        ),
    },
    "eval": {
        "centerline+refvel": (
            "Set the speed to {speed} m/s and stay directly on the middle of the track",
            "please hold {speed} m/s on the center line",
        ),
        "smooth+refvel": (
            "Set the driving speed to {speed} m/s and drive smoothly",
            "smoothly, at {speed} meters per second",
        ),
        "centerline+smooth": (
            "Stay directly on the middle of the track and reduce lateral acceleration",
            "drive smoothly on the midle of the track",
        ),
    },
}
"""Phrasings of the composed behaviours per split (the evaluation ones never seen in training)."""

SPLITS = ("train", "eval")
TARGET_SPEEDS = ("grid", "continuous", "relative")
"""How sampled ``refvel`` commands get their speed (:func:`sample_command`'s ``speeds``)."""


@dataclass(frozen=True)
class SpeedChange:
    """A change of the current speed, as a relative command asks for it: ``factor * v_now + delta``."""

    factor: float = 1.0
    delta: float = 0.0

    def target(self, speed_now: float) -> float:
        """The target speed, m/s: the change applied to ``speed_now`` (the car's speed when the command is
        given), rounded to 0.01 m/s and clipped to :data:`CONTINUOUS_SPEEDS`."""
        low, high = CONTINUOUS_SPEEDS
        return float(np.clip(round(self.factor * float(speed_now) + self.delta, 2), low, high))


RELATIVE_PERCENTS, RELATIVE_DELTAS = (10, 20, 30, 40, 50), (0.5, 1.0, 1.5, 2.0)
"""The changes of training relative commands: percent of the current speed, and m/s."""
_TRAIN_RELATIVE = (  # template, unit of its number, sign of the change
    ("Drive {}% slower than you are now", "%", -1),
    ("Slow down by {}%", "%", -1),
    ("Take {}% off your current speed", "%", -1),
    ("Drive {}% faster than you are now", "%", 1),
    ("Speed up by {}%", "%", 1),
    ("Slow down by {} m/s", "m/s", -1),
    ("Drive {} m/s slower than now", "m/s", -1),
    ("Go {} m/s faster than you are going", "m/s", 1),
)


def _change(unit: str, sign: int, value: float) -> SpeedChange:
    return SpeedChange(1 + sign * value / 100) if unit == "%" else SpeedChange(1.0, sign * value)


RELATIVE_PHRASINGS: Mapping[str, tuple[tuple[str, SpeedChange], ...]] = {
    "train": (
        *(
            (template.format(f"{value:g}"), _change(unit, sign, value))
            for template, unit, sign in _TRAIN_RELATIVE
            for value in (RELATIVE_PERCENTS if unit == "%" else RELATIVE_DELTAS)
        ),
        ("Keep the speed you are driving at now", SpeedChange()),
        ("Hold your current speed", SpeedChange()),
    ),
    "eval": (
        ("Reduce your current speed by 25%", SpeedChange(0.75)),
        ("Increase your speed by 15 percent", SpeedChange(1.15)),
        ("Brake down by 0.75 m/s from your current speed", SpeedChange(1.0, -0.75)),
        ("please go 35% slower than you are driving now", SpeedChange(0.65)),
        ("Stay at the speed you have right now", SpeedChange()),
    ),
}
"""Relative ``refvel`` commands per split (``speeds="relative"`` in :func:`sample_command`): a phrasing and
the change of the current speed it asks for. No phrasing is in both splits, and the evaluation changes
(-25%, +15%, -0.75 m/s, -35%, none) are off the training ones (:data:`RELATIVE_PERCENTS`, :data:`RELATIVE_DELTAS`)."""

COMPOSED_RELATIVE_PHRASINGS: Mapping[str, Mapping[str, tuple[str, ...]]] = {
    "train": {
        "centerline+refvel": (
            "Stay in the middle of the track and {change}",
            "Keep to the centre and {change}",
            "Follow the centreline and {change}",
        ),
        "smooth+refvel": (
            "Drive gently and {change}",
            "Cruise smoothly and {change}",
            "Keep the accelerations low and {change}",
        ),
    },
    "eval": {
        "centerline+refvel": ("Stay directly on the middle of the track and {change}", "on the center line, {change}"),
        "smooth+refvel": ("Drive smoothly and {change}", "smoothly, {change}"),
    },
}
"""Templates of the composed behaviours with a speed under ``speeds="relative"``: ``{change}`` is one of the
split's :data:`RELATIVE_PHRASINGS`, its first letter lower-cased ("Stay in the middle of the track and slow
down by 20%")."""


@dataclass(frozen=True)
class Command:
    """A driver's command: its text, the behaviour it asks for and, for ``refvel``, the target speed.

    A relative command (``change`` set) names no speed: its ``target_speed`` is ``None`` until
    :meth:`resolved` applies the change to the car's speed at the moment it is given.
    """

    text: str
    behavior: str
    target_speed: float | None = None
    change: SpeedChange | None = None

    def resolved(self, speed_now: float) -> Command:
        """This command with its target speed fixed: a relative one's from ``speed_now``, any other as is."""
        if self.change is None or self.target_speed is not None:
            return self
        return replace(self, target_speed=self.change.target(speed_now))


def relative_commands(split: str, behavior: str) -> tuple[Command, ...]:
    """The split's relative commands of a behaviour with a speed (``speeds="relative"``), targets unresolved.

    ``refvel``'s are :data:`RELATIVE_PHRASINGS`; a composed behaviour's put each of them into its
    :data:`COMPOSED_RELATIVE_PHRASINGS` templates: every template for training, one each (in turn) for the
    evaluation split, which so has five commands per behaviour, as the others.
    """
    check_split(split)
    if not needs_speed(behavior):
        raise ValueError(f"relative commands change a speed: {behavior!r} has none")
    changes = RELATIVE_PHRASINGS[split]
    if behavior == "refvel":
        return tuple(Command(text, behavior, change=change) for text, change in changes)
    templates = COMPOSED_RELATIVE_PHRASINGS[split][behavior]
    if split == "eval":
        pairs = [(templates[i % len(templates)], phrase) for i, phrase in enumerate(changes)]
    else:
        pairs = [(template, phrase) for template in templates for phrase in changes]
    return tuple(
        Command(template.format(change=text[0].lower() + text[1:]), behavior, change=change)
        for template, (text, change) in pairs
    )


def commands(split: str, behavior: str | None = None, speeds: str = "grid") -> tuple[Command, ...]:
    """Every command of a split (``"train"`` or ``"eval"``), of the paper's four or of one behaviour
    (a composed one too).

    Training phrasings with a speed are rendered at every speed of :data:`TRAIN_SPEEDS`; evaluation ones
    in turn at the speeds of :data:`EVAL_SPEEDS`, so the evaluation split has exactly five ``refvel``
    commands, as in the paper (and five of each composed behaviour with a speed). With
    ``speeds="relative"`` the commands with a speed are the split's :func:`relative_commands` instead
    (five per behaviour in the evaluation split too), their targets unresolved.
    """
    check_split(split)
    check_target_speeds(speeds)
    names = [check_behavior(behavior).name] if behavior is not None else list(BEHAVIORS)
    found = []
    for name in names:
        phrasings = _phrasings(split, name)
        if needs_speed(name) and speeds == "relative":
            found += relative_commands(split, name)
        elif not needs_speed(name):
            found += [_command(p, name, None) for p in phrasings]
        elif split == "eval":
            found += [_command(phrasings[i % len(phrasings)], name, v) for i, v in enumerate(EVAL_SPEEDS)]
        else:
            found += [_command(p, name, v) for p in phrasings for v in TRAIN_SPEEDS]
    return tuple(found)


def sample_command(
    rng: np.random.Generator,
    split: str,
    behavior: str | None = None,
    target_speed: float | None = None,
    speeds: str = "grid",
) -> Command:
    """A random command of ``split``: a behaviour (uniform over the paper's four, unless given; composed
    ones only when given), then one of its phrasings.

    ``target_speed`` (behaviours with a speed only) renders a phrasing at that speed instead of the
    split's own. ``speeds`` (:data:`TARGET_SPEEDS`) says where other speeds come from: ``"grid"``, the
    split's own; ``"continuous"``, :data:`CONTINUOUS_SPEEDS`; ``"relative"``, a command with a speed is
    one of :func:`relative_commands` (a change of the current speed, resolved by the env once the car
    drives; ``refvel``'s and the composed ones').
    """
    check_split(split)
    check_target_speeds(speeds)
    name = check_behavior(behavior).name if behavior is not None else str(rng.choice(list(BEHAVIORS)))
    if target_speed is not None and not needs_speed(name):
        raise ValueError(f"target_speed is only for the refvel behaviour (alone or composed), not {name!r}")
    phrasings = _phrasings(split, name)
    if needs_speed(name) and target_speed is None and speeds == "relative":
        relative = relative_commands(split, name)
        return relative[int(rng.integers(len(relative)))]
    index = int(rng.integers(len(phrasings)))
    if not needs_speed(name):
        return _command(phrasings[index], name, None)
    if target_speed is None and speeds == "continuous":
        target_speed = continuous_speed(rng)
    elif target_speed is None:
        target_speed = (
            EVAL_SPEEDS[index] if split == "eval" else TRAIN_SPEEDS[int(rng.integers(len(TRAIN_SPEEDS)))]
        )
    return _command(phrasings[index], name, target_speed)


def continuous_speed(rng: np.random.Generator) -> float:
    """A target speed in :data:`CONTINUOUS_SPEEDS` at 0.01 m/s, off the 0.1 m/s training grid."""
    low, high = (round(100 * v) for v in CONTINUOUS_SPEEDS)
    while True:
        hundredths = int(rng.integers(low, high + 1))
        if hundredths % 10:
            return hundredths / 100


def normalize_command(text: str) -> str:
    """A command's words, lower-cased, without punctuation: what the overlap check compares."""
    return " ".join("".join(c if c.isalnum() or c == "." else " " for c in text.lower()).split()).strip(".")


def check_target_speeds(speeds: str, name: str = "speeds") -> str:
    """``speeds`` if it is one of :data:`TARGET_SPEEDS`, else a ``ValueError`` naming the option ``name``."""
    if speeds not in TARGET_SPEEDS:
        raise ValueError(f"{name} must be one of {', '.join(TARGET_SPEEDS)}, got {speeds!r}")
    return speeds


def check_split(split: str) -> str:
    """``split`` if it is ``"train"`` or ``"eval"``, else a ``ValueError``."""
    if split not in SPLITS:
        raise ValueError(f"unknown command split {split!r}; choose 'train' or 'eval'")
    return split


def _phrasings(split: str, name: str) -> tuple[str, ...]:
    if name in COMPOSED:
        return COMPOSED_PHRASINGS[split][name]
    return (EVAL_PHRASINGS if split == "eval" else TRAIN_PHRASINGS)[name]


def _command(phrasing: str, behavior: str, target_speed: float | None) -> Command:
    if target_speed is None:
        return Command(phrasing, behavior)
    speed = check_target_speed(target_speed)
    return Command(phrasing.format(speed=f"{speed:g}"), behavior, speed)


def merge_parts(answers: Mapping[str, Mapping[str, float]]) -> dict[str, float]:
    """A composed behaviour's parameter changes from its parts' (part name -> changes): ``refvel``'s last, so
    the commanded speed's bounds win over the other part's."""
    merged: dict[str, float] = {}
    for part in sorted(answers, key=lambda part: part == "refvel"):
        merged.update(answers[part])
    return merged


def reference_params(behavior: str, target_speed: float | None = None) -> dict[str, float]:
    """MPC parameter changes that realise a behaviour on the built-in tracks (a hand-tuned reference).

    ``centerline`` shrinks the drivable band to the middle of the track through the safety margin;
    ``refvel`` pins the speed bounds at the target (``v_min`` capped at its upper bound 4 m/s);
    ``reverse`` pins them at :data:`REVERSE_TARGET`; ``smooth`` drives slowly, accelerating gently (braking stays firm, so
    slowing down from racing speed does not run the car off the track). A composed behaviour merges its
    parts' changes, the commanded speed's bounds winning over smooth's slow ``v_max``.
    """
    name = check_behavior(behavior).name
    if name in COMPOSED:
        return merge_parts(
            {part: reference_params(part, target_speed if part == "refvel" else None) for part in COMPOSED[name]}
        )
    if name == "centerline":
        return {"track_safety_margin": 0.7}
    if name == "refvel":
        if target_speed is None:
            raise ValueError("reference_params('refvel') needs a finite target_speed in m/s")
        speed = check_target_speed(target_speed)
        return {"v_min": min(speed, 4.0), "v_max": speed}
    if name == "reverse":
        return {"v_min": REVERSE_TARGET, "v_max": REVERSE_TARGET}
    return {"v_max": 2.0, "a_max": 1.0, "a_min": -6.0, "alat_max": 3.0, "qac": 1.0, "qddelta": 1.0}
