"""The 11 MPC parameters an LLM may change: the single source of truth.

The MPC, the prompt's parameter table, the answer parser, the env's action wrapper and the docs all read
:data:`PARAMETERS`. The defaults and bounds follow RobotxR1's race_stack configuration (where its prompt
file disagreed with its code, the code's values were taken).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Parameter:
    """One tunable MPC parameter."""

    name: str
    default: float
    low: float
    high: float
    unit: str
    meaning: str

    def check(self, value: object) -> float:
        """Return ``value`` as a float, or raise ``ValueError`` naming this parameter and its range."""
        if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
            raise ValueError(
                f"MPC parameter {self.name!r} must be a number in [{self.low}, {self.high}], "
                f"got {value!r} of type {type(value).__name__}"
            )
        number = float(value)
        if not math.isfinite(number) or not self.low <= number <= self.high:
            raise ValueError(
                f"MPC parameter {self.name!r} = {number!r} is outside its range [{self.low}, {self.high}]"
            )
        return number


PARAMETERS: tuple[Parameter, ...] = (
    Parameter("qv", 10.0, 0.0, 100.0, "-", "weight on tracking the reference speed"),
    Parameter("qn", 20.0, 0.0, 100.0, "-", "weight on the lateral deviation from the racing line"),
    Parameter("qalpha", 7.0, 0.0, 100.0, "-", "weight on the heading error to the racing line"),
    Parameter("qac", 0.01, 0.0, 1.0, "-", "weight on the acceleration input (smooths speed changes)"),
    Parameter("qddelta", 0.1, 0.0, 100.0, "-", "weight on the steering rate input (smooths steering)"),
    Parameter("alat_max", 10.0, 0.0, 20.0, "m/s^2", "maximum lateral acceleration"),
    Parameter("a_min", -10.0, -20.0, 0.0, "m/s^2", "minimum longitudinal acceleration (strongest braking)"),
    Parameter("a_max", 10.0, 0.0, 20.0, "m/s^2", "maximum longitudinal acceleration"),
    Parameter("v_min", 1.0, -2.0, 4.0, "m/s", "minimum speed (negative allows reversing)"),
    Parameter("v_max", 12.0, -1.0, 30.0, "m/s", "maximum speed (negative forces reversing)"),
    Parameter("track_safety_margin", 0.3, 0.0, 1.0, "m", "distance kept from the track boundaries"),
)

BY_NAME: Mapping[str, Parameter] = {p.name: p for p in PARAMETERS}
NAMES: tuple[str, ...] = tuple(p.name for p in PARAMETERS)
DEFAULTS: Mapping[str, float] = {p.name: p.default for p in PARAMETERS}
LOW = np.array([p.low for p in PARAMETERS])
HIGH = np.array([p.high for p in PARAMETERS])


def validate(params: Mapping[str, object]) -> dict[str, float]:
    """Complete a partial parameter dict with defaults, checking every given entry.

    Raises ``ValueError`` for an unknown name, a non-number, NaN/inf or a value outside its bounds; the
    message names the parameter, the value and the allowed range.
    """
    if not isinstance(params, Mapping):
        raise ValueError(f"MPC parameters must be a mapping of name to number, got {type(params).__name__}")
    unknown = [name for name in params if name not in BY_NAME]
    if unknown:
        raise ValueError(f"unknown MPC parameter(s) {unknown}; known parameters: {', '.join(NAMES)}")
    full = dict(DEFAULTS)
    for name, value in params.items():
        full[name] = BY_NAME[name].check(value)
    return full


def as_vector(params: Mapping[str, float]) -> np.ndarray:
    """The parameters of a validated dict as a vector in :data:`NAMES` order."""
    return np.array([params[name] for name in NAMES], dtype=float)


def markdown_table(meanings: bool = True) -> str:
    """The parameter table as Markdown, for prompts and docs (``meanings=False`` drops that column)."""
    columns = ["name", "default", "range", "unit", *(["meaning"] if meanings else [])]
    rows = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for p in PARAMETERS:
        cells = [
            p.name,
            f"{p.default:g}",
            f"[{p.low:g}, {p.high:g}]",
            p.unit,
            *([p.meaning] if meanings else []),
        ]
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows)
