"""Closed-loop runs: drive the car with some MPC parameters and measure the behaviours' errors.

>>> from racellm_env.sim import Task, simulate
>>> run = simulate({"v_max": 3.5, "v_min": 3.0}, Task("refvel", target_speed=3.5), seed=0)
>>> run.error, run.default_error, run.events.left_track_at

A run starts on the racing line at a seed-chosen place and speed, drives ``task.warmup`` seconds with
the warm-up parameters (the defaults unless given), switches to the tested parameters and drives
``task.duration`` more seconds; errors are computed over the tested part only. It ends early if the
car leaves the track (its centre crosses a boundary), spins (heading more than 90 degrees off the
racing line) or its state stops being finite; the behaviour's penalty then fills the missing samples
(see :mod:`racellm_env.behaviors`). Same arguments, same result, bit for bit.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from racellm_env import behaviors
from racellm_env import params as param_table
from racellm_env.car import Car
from racellm_env.closed_loop import LOG, closed_loop
from racellm_env.conditions import NOMINAL, Conditions
from racellm_env.mpc.formulation import DT
from racellm_env.tracks import load_track, track_source

CHUNK = 20
"""Control periods per rollout call (1 s); termination is checked after each."""
START_OFFSET = 0.1
"""Largest lateral offset from the racing line at the start, m."""


@dataclass(frozen=True)
class Task:
    """What a run is judged on.

    Args:
        behavior: one of :data:`racellm_env.behaviors.ALL_BEHAVIORS` (the paper's four or a composed one).
        target_speed: the commanded speed in m/s; required for ``refvel`` (alone or composed), fixed to
            -1.0 for ``reverse``.
        track: a built-in track name or a TUMFTM CSV path (a ``str`` or ``pathlib.Path``).
        duration: seconds driven with the tested parameters; ``None`` means one lap time of the racing
            line at its speed profile (about 17 s on ``grand_tour``).
        warmup: seconds driven with the warm-up parameters before the switch.
    """

    behavior: str = "centerline"
    target_speed: float | None = None
    track: str = "grand_tour"
    duration: float | None = None
    warmup: float = 2.0

    def __post_init__(self):
        behaviors.check_behavior(self.behavior)
        if not isinstance(self.track, str | os.PathLike):
            raise ValueError(f"Task.track must be a track name or a CSV path, got {self.track!r}")
        object.__setattr__(self, "track", os.fspath(self.track))
        if behaviors.needs_speed(self.behavior):
            if self.target_speed is None:
                raise ValueError(f"a {self.behavior} task needs a target_speed in m/s")
            object.__setattr__(self, "target_speed", behaviors.check_target_speed(self.target_speed))
        elif self.behavior == "reverse":
            object.__setattr__(self, "target_speed", behaviors.REVERSE_TARGET)
        elif self.target_speed is not None:
            raise ValueError(f"the {self.behavior} behaviour takes no target_speed")
        for name in ("duration", "warmup"):
            value = getattr(self, name)
            if value is not None and (not np.isfinite(value) or value < 0 or value > 600):
                raise ValueError(f"Task.{name} must be in [0, 600] s, got {value}")
        if self.duration == 0:
            raise ValueError("Task.duration must be positive")

    @property
    def tested_seconds(self) -> float:
        """Seconds driven with the tested parameters."""
        if self.duration is not None:
            return self.duration
        line = load_track(self.track).racing_line
        return float(np.sum(line.path.length / len(line.speed) / line.speed))


@dataclass(frozen=True)
class Events:
    """What happened during a run (times in s from the start, ``None`` if it did not happen)."""

    lap_completed_at: float | None
    left_track_at: float | None
    crashed_at: float | None
    """The state stopped being finite, or the car spun."""
    solver_fallbacks: int
    """Control periods whose QP failed, so the previous plan was kept."""
    steps: int
    """Control periods driven."""

    @property
    def ended_early(self) -> bool:
        return self.left_track_at is not None or self.crashed_at is not None


@dataclass(frozen=True)
class Trajectory:
    """A closed-loop run sampled at 20 Hz (the first sample is the start).

    Arrays: ``t`` (s), ``s`` (arc length along the racing line, unwrapped, m), ``n`` (offset from the
    racing line, m), ``x``, ``y`` (m), ``heading`` (rad), ``v`` (longitudinal speed, m/s),
    ``steering`` (rad), ``accel_long``, ``accel_lat`` (body-frame accelerations, m/s^2),
    ``centre_offset`` (offset from the centreline, m). ``switch`` is the index of the first sample
    driven with the tested parameters.
    """

    task: Task
    params: Mapping[str, float]
    t: np.ndarray
    s: np.ndarray
    n: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    v: np.ndarray
    steering: np.ndarray
    accel_long: np.ndarray
    accel_lat: np.ndarray
    centre_offset: np.ndarray
    switch: int
    expected_samples: int
    """Samples the tested part would have had if the run had not ended early."""
    events: Events
    default_error: float = field(default=float("nan"))
    """The same task and seed driven with the default parameters (filled in by :func:`simulate`)."""

    def residuals(self) -> np.ndarray:
        """The behaviour's residual at each tested sample."""
        part = slice(self.switch, None)
        return behaviors.residuals(
            self.task.behavior,
            self.centre_offset[part],
            self.v[part],
            self.accel_long[part],
            self.accel_lat[part],
            self.task.target_speed,
        )

    @property
    def error(self) -> float:
        """The task behaviour's error over the tested part, penalties included."""
        return behaviors.rms_error(
            self.residuals(), self.expected_samples, behaviors.check_behavior(self.task.behavior).penalty
        )

    @property
    def improvement(self) -> float:
        """``(E_default - E) / E_default``."""
        return behaviors.improvement(self.error, self.default_error)


def start_state(track_name: str, seed: int, speed_scale: float = 1.0) -> np.ndarray:
    """The plant state a seed starts from: a random place on the racing line, at ``speed_scale`` times
    its planned speed there."""
    line = load_track(track_name).racing_line
    rng = np.random.default_rng(seed)
    s0 = float(rng.uniform(0.0, line.path.length))
    n0 = float(rng.uniform(-START_OFFSET, START_OFFSET))
    v0 = float(line.path.interp(line.speed, s0)) * speed_scale
    kappa = float(line.path.interp(line.path.curvature, s0))
    return np.array([s0, n0, 0.0, v0, 0.0, v0 * kappa, np.arctan(Car().wheelbase * kappa)])


class Drive:
    """One car on one track, driven segment after segment with whatever parameters each segment gets.

    The building block of :func:`simulate` and of multi-turn episodes. ``conditions``
    (:class:`racellm_env.conditions.Conditions`, nominal by default) set the car's grip, mass, delay and
    start speed. ``log`` holds one column per
    sample (rows :data:`racellm_env.closed_loop.LOG`), the start included. Once the car has left the
    track or crashed (``ended``), further segments drive nothing.

    A drive pickles (to ship an env to another process mid-episode): its compiled closed loop is left out
    and rebuilt on load from the track and solver it was made with (:func:`closed_loop`, cached per
    process), so the copy drives on exactly as the original would.
    """

    def __init__(
        self,
        track: str,
        seed: int,
        solver: str = "rti",
        params: Mapping[str, float] | None = None,
        conditions: Conditions = NOMINAL,
    ):
        if not isinstance(seed, int | np.integer) or isinstance(seed, bool):
            raise ValueError(f"seed must be an integer, got {seed!r}")
        if not isinstance(conditions, Conditions):
            raise ValueError(f"conditions must be a racellm_env.conditions.Conditions, got {conditions!r}")
        varied = conditions != NOMINAL  # nominal runs keep the nominal loop, bit for bit as before
        self.loop_args = (track, solver, varied)
        self.loop = closed_loop(*self.loop_args)
        self.conditions, self._plant_conditions = conditions, conditions.plant() if varied else None
        plant = start_state(track, int(seed), conditions.start_speed)
        self.carry = self.loop.initial_carry(plant, param_table.as_vector(param_table.validate(params or {})))
        self.log = np.concatenate([plant, [0.0, 0.0, plant[3], plant[6], 0.0]])[:, None]
        self.ended: str | None = None

    @property
    def samples(self) -> int:
        return self.log.shape[1]

    @property
    def speed(self) -> float:
        """The car's speed at the last sample, m/s."""
        return float(self.log[LOG.index("vx"), -1])

    def copy(self) -> Drive:
        """An independent copy (the closed-loop functions are shared)."""
        twin = object.__new__(Drive)
        vars(twin).update(vars(self), carry=self.carry.copy(), log=self.log.copy())
        return twin

    def __getstate__(self) -> dict:
        return {name: value for name, value in vars(self).items() if name != "loop"}

    def __setstate__(self, state: dict) -> None:
        vars(self).update(state)
        self.loop = closed_loop(*self.loop_args)

    def drive(self, params: Mapping[str, float], seconds: float) -> int:
        """Drive ``seconds`` with ``params`` (validated; missing names keep defaults); returns the steps driven."""
        p = param_table.as_vector(param_table.validate(params))
        remaining, driven = round(seconds / DT), 0
        while remaining > 0 and self.ended is None:
            steps = min(CHUNK, remaining)
            carry, log = self.loop.advance(self.carry, p, steps, self._plant_conditions)
            remaining -= steps
            stop, self.ended = _first_stop(log, self.loop.track)
            if stop is not None:
                log = log[:, :stop]
            self.carry = carry
            self.log = np.hstack([self.log, log])
            driven += log.shape[1]
        return driven

    def trajectory(
        self, task: Task, params: Mapping[str, float], switch: int, expected_samples: int
    ) -> Trajectory:
        """The whole drive as a :class:`Trajectory` whose tested part starts at sample ``switch``."""
        track = self.loop.track
        line = track.racing_line.path
        row = {name: self.log[i] for i, name in enumerate(LOG)}
        t = np.arange(self.samples) * DT
        x, y = line.to_cartesian(row["s"], row["n"])
        _, centre_offset = track.centre_offset(x, y)
        lap = np.flatnonzero(np.abs(row["s"] - row["s"][0]) >= line.length)
        end_time = float(t[-1] + DT) if self.ended else None
        events = Events(
            lap_completed_at=float(t[lap[0]]) if lap.size else None,
            left_track_at=end_time if self.ended == "left_track" else None,
            crashed_at=end_time if self.ended == "crashed" else None,
            solver_fallbacks=int(np.sum(row["fallback"])),
            steps=self.samples - 1,
        )
        return Trajectory(
            task,
            dict(params),
            t,
            row["s"],
            row["n"],
            np.asarray(x),
            np.asarray(y),
            line.heading_at(row["s"]) + row["mu"],
            row["vx"],
            row["delta"],
            row["ax"],
            row["ay"],
            np.asarray(centre_offset),
            switch,
            expected_samples,
            events,
        )


def simulate(
    params: Mapping[str, float],
    task: Task,
    seed: int = 0,
    *,
    warmup_params: Mapping[str, float] | None = None,
    solver: str = "rti",
    with_default: bool = True,
    conditions: Conditions = NOMINAL,
) -> Trajectory:
    """Drive ``task`` with ``params`` (a partial dict; missing names keep their defaults) under ``conditions``.

    Raises ``ValueError`` for invalid parameters (unknown name, non-number, NaN/inf, out of bounds),
    naming the parameter, the value and the allowed range. ``with_default`` also fills
    :attr:`Trajectory.default_error` from the (cached) run of the default parameters.
    """
    if not isinstance(task, Task):
        raise ValueError(f"task must be a racellm_env.sim.Task, got {type(task).__name__}")
    tested = param_table.validate(params)
    drive = Drive(task.track, seed, solver, warmup_params, conditions)
    drive.drive(warmup_params or {}, task.warmup)
    switch = drive.samples
    expected = max(round(task.tested_seconds / DT), 1)
    drive.drive(tested, task.tested_seconds)
    trajectory = drive.trajectory(task, tested, switch, expected)
    if with_default:
        object.__setattr__(trajectory, "default_error", default_error(task, int(seed), solver, conditions))
    return trajectory


def default_error(task: Task, seed: int, solver: str = "rti", conditions: Conditions = NOMINAL) -> float:
    """The error of the default parameters on ``task`` from ``seed`` under ``conditions`` (cached per
    track contents)."""
    return _default_error(task, track_source(task.track), seed, solver, conditions)


@functools.lru_cache(maxsize=8192)
def _default_error(task: Task, source: tuple[str, str], seed: int, solver: str, conditions: Conditions) -> float:
    return simulate(param_table.DEFAULTS, task, seed, solver=solver, with_default=False, conditions=conditions).error


def _first_stop(log: np.ndarray, track) -> tuple[int | None, str | None]:
    """Index of the first sample at which a run must end, and why ("crashed" or "left_track")."""
    finite = np.all(np.isfinite(log), axis=0)
    crashed = ~finite | (np.abs(log[LOG.index("mu")]) > np.pi / 2)
    x, y = track.racing_line.path.to_cartesian(np.where(finite, log[0], 0.0), np.where(finite, log[1], 0.0))
    off = ~track.on_track(x, y) & finite
    stops = [
        (int(np.argmax(mask)), why) for mask, why in ((crashed, "crashed"), (off, "left_track")) if mask.any()
    ]
    return min(stops) if stops else (None, None)
