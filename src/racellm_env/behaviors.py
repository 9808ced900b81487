"""The four driving behaviours of RobotxR1, and how far a closed-loop run is from each.

Each behaviour has an error, a root-mean-square over the samples driven with the tested parameters:

- ``centerline`` (E_c): lateral offset from the track's centreline, m;
- ``refvel`` (E_v): speed minus the commanded target speed, m/s;
- ``reverse`` (E_r): speed minus :data:`REVERSE_TARGET` (-1.0 m/s), m/s;
- ``smooth`` (E_s): magnitude of the acceleration (longitudinal and lateral), m/s^2.

A run that ends early (the car left the track, crashed or spun) counts every sample it did not drive
at the behaviour's ``penalty`` residual, so leaving the track is always worse than staying on it and
leaving it earlier is worse than leaving it later.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

REVERSE_TARGET = -1.0
"""Target speed of the reverse behaviour, m/s."""


@dataclass(frozen=True)
class Behavior:
    """A behaviour a driver can ask for."""

    name: str
    error_name: str
    description: str
    unit: str
    penalty: float
    """Residual counted for each sample a run did not drive (in ``unit``)."""


BEHAVIORS: Mapping[str, Behavior] = {
    b.name: b
    for b in (
        Behavior("centerline", "E_c", "drive on the middle of the track", "m", 1.0),
        Behavior("refvel", "E_v", "drive at a commanded reference speed", "m/s", 5.0),
        Behavior("reverse", "E_r", f"drive backwards at {REVERSE_TARGET} m/s", "m/s", 5.0),
        Behavior("smooth", "E_s", "drive smoothly, with little acceleration", "m/s^2", 10.0),
    )
}
"""The behaviours by name, in the paper's order."""


def check_behavior(name: str) -> Behavior:
    """The behaviour called ``name``, or a ``ValueError`` listing the valid names."""
    if name not in BEHAVIORS:
        raise ValueError(f"unknown behaviour {name!r}; choose one of {', '.join(BEHAVIORS)}")
    return BEHAVIORS[name]


def residuals(
    behavior: str,
    centre_offset: np.ndarray,
    speed: np.ndarray,
    accel_long: np.ndarray,
    accel_lat: np.ndarray,
    target_speed: float | None = None,
) -> np.ndarray:
    """Per-sample residuals of a behaviour's error (see the module docstring)."""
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
