"""The robot state history both envs show: the last ``seconds`` of a run in ``samples`` rows.

Columns (:data:`COLUMNS`, the single source for the prompt's table and the numeric observation) are the
quantities every behaviour's error is computed from, so a history holds what is needed to judge it:
``centre_offset`` for ``centerline``, ``v`` for ``refvel`` and ``reverse``, ``accel_long`` and
``accel_lat`` for ``smooth`` (see :func:`history_error`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from racellm_env import behaviors
from racellm_env.mpc.formulation import DT
from racellm_env.sim import Trajectory
from racellm_env.tracks import load_track


@dataclass(frozen=True)
class Column:
    """One column of the state history."""

    name: str
    unit: str
    meaning: str
    digits: int
    """Decimals shown in the prompt."""


COLUMNS: tuple[Column, ...] = (
    Column("t", "s", "time relative to now", 2),
    Column("s", "m", "distance along the racing line from its start", 2),
    Column("n", "m", "lateral offset from the racing line (positive to the left)", 3),
    Column("centre_offset", "m", "lateral offset from the middle of the track (positive to the left)", 3),
    Column("heading_error", "rad", "heading relative to the racing line", 3),
    Column("steering", "rad", "steering angle", 3),
    Column("v", "m/s", "longitudinal speed (negative when reversing)", 2),
    Column("accel_long", "m/s^2", "longitudinal acceleration", 2),
    Column("accel_lat", "m/s^2", "lateral acceleration", 2),
)
NAMES = tuple(c.name for c in COLUMNS)
JUDGED = ("v", "centre_offset", "accel_long", "accel_lat")
"""The columns the behaviours' errors are computed from (see :func:`history_error`)."""


def state_history(trajectory: Trajectory, seconds: float, samples: int) -> np.ndarray:
    """The last ``seconds`` of ``trajectory`` as a ``(samples, len(COLUMNS))`` float array, oldest first.

    Rows are evenly spaced, the last one is the run's last sample; before the run's start the first
    sample repeats (its ``t`` too).
    """
    if samples < 1 or not seconds > 0:
        raise ValueError(f"a state history needs samples >= 1 and seconds > 0, got {samples} and {seconds}")
    last = len(trajectory.t) - 1
    back = np.round((samples - 1 - np.arange(samples)) * (seconds / samples) / DT).astype(int)
    index = np.maximum(last - back, 0)
    line = load_track(trajectory.task.track).racing_line.path
    s = trajectory.s[index]
    heading_error = np.angle(np.exp(1j * (trajectory.heading[index] - line.heading_at(s))))
    columns = {
        "t": trajectory.t[index] - trajectory.t[last],
        "s": np.mod(s, line.length),
        "n": trajectory.n[index],
        "centre_offset": trajectory.centre_offset[index],
        "heading_error": heading_error,
        "steering": trajectory.steering[index],
        "v": trajectory.v[index],
        "accel_long": trajectory.accel_long[index],
        "accel_lat": trajectory.accel_lat[index],
    }
    return np.column_stack([columns[name] for name in NAMES])


def history_error(history: np.ndarray, behavior: str, target_speed: float | None = None) -> float:
    """A behaviour's error over the rows of a state history: the simulator's residuals and RMS."""
    rows = {name: history[:, i] for i, name in enumerate(NAMES)}
    residual = behaviors.residuals(
        behavior, rows["centre_offset"], rows["v"], rows["accel_long"], rows["accel_lat"], target_speed
    )
    return behaviors.rms_error(residual, len(residual), 0.0)
