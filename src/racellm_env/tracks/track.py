"""Race tracks: a centreline with widths, and the racing line the MPC follows."""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from racellm_env.tracks.path import ClosedPath
from racellm_env.tracks.raceline import SpeedLimits, minimum_curvature_line, speed_profile

BUILTIN_TRACKS = ("grand_tour", "training_ring")
"""Tracks shipped with the package: the evaluation track and the small training track."""

RACING_LINE_MARGIN = 0.4
"""Distance in m that the racing line keeps from either boundary: the car's half-width plus 0.25 m, more than the MPC's default safety margin."""

MIN_POINTS = 10


class TrackError(ValueError):
    """A track file or track data that cannot describe a closed, drivable track."""


@dataclass(frozen=True)
class RacingLine:
    """The reference line of the MPC, with its speed profile and its distances to the boundaries.

    Attributes:
        path: the line itself.
        speed: planned speed at each sample of ``path``, m/s.
        d_left, d_right: distance from each sample to the left / right boundary, m (both positive on track).
    """

    path: ClosedPath
    speed: np.ndarray
    d_left: np.ndarray
    d_right: np.ndarray


@dataclass(frozen=True)
class Track:
    """A closed race track.

    Attributes:
        name: the track's name.
        centreline: the middle of the track.
        w_left, w_right: half-widths at each centreline sample (left and right of the direction of travel), m.
        racing_line: the minimum-curvature line with its speed profile.
    """

    name: str
    centreline: ClosedPath
    w_left: np.ndarray
    w_right: np.ndarray
    racing_line: RacingLine

    @property
    def length(self) -> float:
        """Centreline length in m."""
        return self.centreline.length

    def centre_offset(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centreline arc length and signed lateral offset from the centreline of points (x, y)."""
        return self.centreline.to_frenet(x, y)

    def on_track(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Whether each point (x, y) lies between the boundaries."""
        s, n = self.centre_offset(x, y)
        return (n <= self.centreline.interp(self.w_left, s)) & (n >= -self.centreline.interp(self.w_right, s))

    def boundaries(self) -> tuple[np.ndarray, np.ndarray]:
        """Left and right boundary polylines, each of shape (samples, 2)."""
        c = np.column_stack([self.centreline.x, self.centreline.y])
        return c + self.centreline.normal * self.w_left[:, None], c - self.centreline.normal * self.w_right[
            :, None
        ]

    @classmethod
    def from_points(
        cls, name: str, x, y, w_right, w_left, limits: SpeedLimits | None = None, spacing: float = 0.1
    ) -> Track:
        """Build a track from closed-loop centreline points and widths, checking that it is drivable."""
        x, y, w_right, w_left = (np.asarray(a, dtype=float) for a in (x, y, w_right, w_left))
        _check_points(name, x, y, w_right, w_left)
        centre = ClosedPath.through(x, y, spacing)
        chord = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
        s_points = chord / (chord[-1] + np.hypot(x[0] - x[-1], y[0] - y[-1])) * centre.length
        w_left_s = np.interp(centre.s, s_points, w_left, period=centre.length)
        w_right_s = np.interp(centre.s, s_points, w_right, period=centre.length)
        _check_geometry(name, centre, w_left_s, w_right_s)
        return cls(
            name,
            centre,
            w_left_s,
            w_right_s,
            _racing_line(centre, w_left_s, w_right_s, limits or SpeedLimits()),
        )


def _racing_line(
    centre: ClosedPath, w_left: np.ndarray, w_right: np.ndarray, limits: SpeedLimits
) -> RacingLine:
    path = minimum_curvature_line(centre, -(w_right - RACING_LINE_MARGIN), w_left - RACING_LINE_MARGIN)
    s_c, n_c = centre.to_frenet(path.x, path.y)
    d_left = centre.interp(w_left, s_c) - n_c
    d_right = centre.interp(w_right, s_c) + n_c
    return RacingLine(path, speed_profile(path, limits), d_left, d_right)


def _check_points(name: str, x, y, w_right, w_left) -> None:
    if not (x.shape == y.shape == w_right.shape == w_left.shape) or x.ndim != 1:
        raise TrackError(
            f"track {name!r}: x, y, w_tr_right_m and w_tr_left_m must be 1-D and of equal length"
        )
    if len(x) < MIN_POINTS:
        raise TrackError(f"track {name!r}: needs at least {MIN_POINTS} centreline points, got {len(x)}")
    for label, values in (("x_m", x), ("y_m", y), ("w_tr_right_m", w_right), ("w_tr_left_m", w_left)):
        if not np.all(np.isfinite(values)):
            raise TrackError(f"track {name!r}: column {label} has non-finite values")
    for label, values in (("w_tr_right_m", w_right), ("w_tr_left_m", w_left)):
        bad = np.flatnonzero(values <= 0.0)
        if bad.size:
            raise TrackError(
                f"track {name!r}: {label} must be positive, got {values[bad[0]]} at point {bad[0]}"
            )
    steps = np.hypot(np.diff(x), np.diff(y))
    if np.any(steps == 0.0):
        raise TrackError(f"track {name!r}: consecutive centreline points {int(np.argmin(steps))} coincide")
    gap = float(np.hypot(x[0] - x[-1], y[0] - y[-1]))
    if gap > max(5.0 * float(np.median(steps)), 1.0):
        raise TrackError(
            f"track {name!r} is open: its last point is {gap:.2f} m from its first (median spacing "
            f"{np.median(steps):.2f} m); a track file must describe a closed loop"
        )


def _check_geometry(name: str, centre: ClosedPath, w_left: np.ndarray, w_right: np.ndarray) -> None:
    inner = np.where(centre.curvature > 0, w_left, w_right)
    folded = np.flatnonzero(inner * np.abs(centre.curvature) >= 1.0)
    if folded.size:
        i = folded[0]
        raise TrackError(
            f"track {name!r}: at s = {centre.s[i]:.1f} m the track half-width {inner[i]:.2f} m exceeds the "
            f"radius of curvature {1.0 / abs(centre.curvature[i]):.2f} m, so its boundary folds over itself"
        )
    hit = _self_intersection(np.column_stack([centre.x, centre.y])[::3])
    if hit is not None:
        raise TrackError(f"track {name!r}: the centreline crosses itself near ({hit[0]:.2f}, {hit[1]:.2f}) m")


def _self_intersection(points: np.ndarray) -> np.ndarray | None:
    """A point where the closed polyline crosses itself, or None (non-adjacent segments only)."""
    a, b = points, np.roll(points, -1, axis=0)
    m = len(points)
    d = b - a
    for i in range(m):
        j = np.arange(i + 2, m if i > 0 else m - 1)
        if j.size == 0:
            continue
        r, q = d[i], d[j]
        denom = r[0] * q[:, 1] - r[1] * q[:, 0]
        w = a[j] - a[i]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (w[:, 0] * q[:, 1] - w[:, 1] * q[:, 0]) / denom
            u = (w[:, 0] * r[1] - w[:, 1] * r[0]) / denom
        crossing = (denom != 0) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
        if np.any(crossing):
            return a[i] + t[np.argmax(crossing)] * r
    return None


def read_csv(path: str | os.PathLike, limits: SpeedLimits | None = None) -> Track:
    """Load a track in the TUMFTM racetrack-database CSV format.

    Columns ``x_m, y_m, w_tr_right_m, w_tr_left_m``, one closed-loop centreline point per row, the first
    point not repeated at the end (a repeated one is dropped); lines starting with ``#`` are comments.
    Raises :class:`TrackError` (a ``ValueError``) with the reason for a malformed file.
    """
    path = Path(path)
    if not path.is_file():
        raise TrackError(f"track file {path} does not exist")
    return _parse_csv(path, path.read_bytes(), limits)


def _parse_csv(path: Path, content: bytes, limits: SpeedLimits | None = None) -> Track:
    try:
        decoded = content.decode("utf-8")
    except UnicodeDecodeError as error:
        line = content[: error.start].count(b"\n") + 1
        raise TrackError(
            f"{path}:{line}: not UTF-8 text (byte 0x{content[error.start]:02x} at offset {error.start}); "
            "a track file is a CSV of numbers"
        ) from None
    rows = []
    for number, line in enumerate(decoded.splitlines(), start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        fields = [f.strip() for f in text.split(",")]
        if len(fields) != 4:
            raise TrackError(
                f"{path}:{number}: expected 4 columns x_m, y_m, w_tr_right_m, w_tr_left_m, got {len(fields)}"
            )
        try:
            rows.append([float(f) for f in fields])
        except ValueError:
            if not rows:  # an uncommented header line
                continue
            raise TrackError(f"{path}:{number}: non-numeric value in {text!r}") from None
    if not rows:
        raise TrackError(f"track file {path} has no data rows")
    data = np.array(rows)
    if len(data) > 1 and np.allclose(data[0, :2], data[-1, :2]):
        data = data[:-1]
    return Track.from_points(path.stem, data[:, 0], data[:, 1], data[:, 2], data[:, 3], limits)


_TRACKS: dict[tuple[str, str], Track] = {}


def track_source(name: str | os.PathLike) -> tuple[str, str]:
    """What a track name stands for: ``(name, "")`` for a built-in track, ``(resolved path, SHA-256 of the
    file)`` for a CSV, so that caches keyed on it reload an edited file. A generated track
    (``generated-<seed>``, :mod:`racellm_env.tracks.generator`) is ``(name, "")`` like a built-in one."""
    from racellm_env.tracks import generator  # it builds on this module

    if isinstance(name, str) and (name in BUILTIN_TRACKS or generator.seed_of(name) is not None):
        return name, ""
    if not isinstance(name, str | os.PathLike):
        raise TrackError(f"a track is a built-in name or a .csv path, got {name!r}")
    path = Path(name)
    if path.suffix != ".csv":
        raise TrackError(
            f"unknown track {os.fspath(name)!r}: built-in tracks are {', '.join(BUILTIN_TRACKS)}, or give "
            "generated-<seed> or a .csv path"
        )
    if not path.is_file():
        raise TrackError(f"track file {path} does not exist")
    return str(path.resolve()), hashlib.sha256(path.read_bytes()).hexdigest()


def load_track(name: str | os.PathLike) -> Track:
    """A built-in track by name (see :data:`BUILTIN_TRACKS`), a generated one (``generated-<seed>``), or a
    TUMFTM CSV file by path (``str`` or ``pathlib.Path``); cached, a CSV per contents (an edited file is
    read again)."""
    from racellm_env.tracks import generator

    source = track_source(name)
    if source not in _TRACKS:
        if generator.seed_of(source[0]) is not None and not source[1]:
            track = generator.generate(generator.seed_of(source[0]))
        elif source[1]:
            track = read_csv(source[0])
        else:
            with resources.as_file(resources.files("racellm_env.tracks") / "data" / f"{name}.csv") as csv:
                parsed = read_csv(csv)
            track = Track(name, parsed.centreline, parsed.w_left, parsed.w_right, parsed.racing_line)
        _TRACKS[source] = track
    return _TRACKS[source]
