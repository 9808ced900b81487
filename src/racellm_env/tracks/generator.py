"""Procedurally generated closed tracks: seeded, validated, and named ``generated-<seed>``.

A track is drawn as a loop in polar form, ``r(theta) = R (1 + sum_k a_k cos(k theta + phi_k))`` for
k = 2, 3, 4, stretched along one axis (its ends become hairpins, the dents of its flanks sweepers) and
rotated, sampled at :data:`POINTS` points and joined by a periodic spline, with a half-width that
varies smoothly along it. A draw is kept only if it passes
:func:`check`: length and width in :class:`Limits`, no turn tighter than ``min_radius``, at least one
hairpin and one sweeper, a centreline that neither crosses itself nor folds its boundaries, and a
racing line that optimises. A rejected draw is logged with its reason and the next one is drawn from
the same seeded generator, so ``generated-<seed>`` is always the same track and always a valid one.

Like every track, a generated one compiles its MPC to C once per machine (cached, see
:mod:`racellm_env.compiled`); :func:`racellm_env.tracks.load_track` accepts its name.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass

import numpy as np

from racellm_env.tracks.path import ClosedPath
from racellm_env.tracks.track import Track, TrackError

PREFIX = "generated-"
TRAIN_SEEDS = (1, 2, 3, 4)
"""Seeds of the generated tracks of the train conditions split."""
HELD_OUT_SEEDS = (101, 102)
"""Seeds of the generated tracks of the held-out conditions split."""
MAX_ATTEMPTS = 200
"""Draws per seed before the generator gives up (about one in ten draws passes)."""
POINTS = 72
"""Centreline points of a draw."""

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Limits:
    """What a generated track must satisfy (lengths and radii in m, turns in rad)."""

    length: tuple[float, float] = (40.0, 110.0)
    """Centreline length range."""
    half_width: tuple[float, float] = (0.6, 0.9)
    """Range of the half-width drawn along the track (both sides equal)."""
    min_radius: float = 1.5
    """No centreline point may turn tighter than this."""
    straight_curvature: float = 1.0 / 15.0
    """Below this curvature a point belongs to no turn."""
    hairpin_radius: float = 3.0
    """A hairpin: a turn whose tightest radius is at most this..."""
    hairpin_turn: float = np.radians(120.0)
    """...and that turns at least this far."""
    sweeper_radius: float = 4.0
    """A sweeper: a turn whose tightest radius is at least this..."""
    sweeper_turn: float = np.radians(60.0)
    """...and that turns at least this far."""


LIMITS = Limits()


def name(seed: int) -> str:
    """The track name of a seed."""
    return f"{PREFIX}{int(seed)}"


def names(seeds) -> tuple[str, ...]:
    return tuple(name(seed) for seed in seeds)


def seed_of(track_name: object) -> int | None:
    """The seed of a ``generated-<seed>`` name, or None for any other name."""
    if isinstance(track_name, str):
        match = re.fullmatch(rf"{PREFIX}(\d{{1,9}})", track_name)
        if match:
            return int(match.group(1))
    return None


@dataclass(frozen=True)
class Turn:
    """A run of same-signed curvature above ``straight_curvature``."""

    start: float
    """Arc length where it begins, m."""
    angle: float
    """How far it turns, rad (unsigned)."""
    min_radius: float


def turns(centre: ClosedPath, limits: Limits = LIMITS) -> list[Turn]:
    """The turns of a closed centreline, a turn that wraps past ``s = 0`` counted once."""
    kappa = centre.curvature
    sign = np.where(np.abs(kappa) >= limits.straight_curvature, np.sign(kappa), 0.0)
    if np.all(sign == sign[0]):
        return [Turn(0.0, float(abs(np.sum(kappa)) * centre.length / len(kappa)), float(1 / np.abs(kappa).max()))] if sign[0] else []
    shift = int(np.flatnonzero(sign != sign[0])[0])  # start at a change, so no run wraps around
    sign, kappa_r = np.roll(sign, -shift), np.roll(kappa, -shift)
    ds = centre.length / len(kappa)
    found, i = [], 0
    while i < len(sign):
        j = i
        while j < len(sign) and sign[j] == sign[i]:
            j += 1
        if sign[i] != 0:
            part = kappa_r[i:j]
            found.append(
                Turn(float(centre.s[(i + shift) % len(kappa)]), float(abs(np.sum(part)) * ds), float(1 / np.abs(part).max()))
            )
        i = j
    return found


def check(centre: ClosedPath, limits: Limits = LIMITS) -> str | None:
    """Why a centreline is rejected (before the width checks of :class:`Track`), or None if it passes."""
    low, high = limits.length
    if not low <= centre.length <= high:
        return f"length {centre.length:.1f} m outside [{low:g}, {high:g}] m"
    tightest = 1.0 / float(np.abs(centre.curvature).max())
    if tightest < limits.min_radius:
        return f"a turn of radius {tightest:.2f} m is tighter than {limits.min_radius:g} m"
    found = turns(centre, limits)
    if not any(t.min_radius <= limits.hairpin_radius and t.angle >= limits.hairpin_turn for t in found):
        return f"no hairpin (a turn of >= {np.degrees(limits.hairpin_turn):.0f} deg at radius <= {limits.hairpin_radius:g} m)"
    if not any(t.min_radius >= limits.sweeper_radius and t.angle >= limits.sweeper_turn for t in found):
        return f"no sweeper (a turn of >= {np.degrees(limits.sweeper_turn):.0f} deg at radius >= {limits.sweeper_radius:g} m)"
    return None


def _draw(rng: np.random.Generator, limits: Limits):
    """Centreline points and half-widths of one candidate: a stretched, rotated loop with harmonic dents."""
    theta = np.linspace(0.0, 2 * np.pi, POINTS, endpoint=False)
    radius = np.ones(POINTS)
    for k in (2, 3, 4):
        radius += rng.uniform(0.0, 0.3 / (k - 1)) * np.cos(k * theta + rng.uniform(0.0, 2 * np.pi))
    radius *= rng.uniform(5.0, 9.0)
    x, y = rng.uniform(1.5, 3.0) * radius * np.cos(theta), radius * np.sin(theta)
    turn = rng.uniform(0.0, np.pi)
    x, y = np.cos(turn) * x - np.sin(turn) * y, np.sin(turn) * x + np.cos(turn) * y
    low, high = limits.half_width
    base = rng.uniform(low, high)
    swing = min(base - low, high - base) * rng.uniform(0.0, 1.0)
    width = base + swing * np.sin(int(rng.integers(1, 4)) * theta + rng.uniform(0.0, 2 * np.pi))
    return x, y, width


def generate(seed: int, limits: Limits = LIMITS) -> Track:
    """The track ``generated-<seed>``: the first draw of the seeded generator that passes every check."""
    rng = np.random.default_rng(int(seed))
    for attempt in range(MAX_ATTEMPTS):
        x, y, width = _draw(rng, limits)
        reason = check(ClosedPath.through(x, y), limits)
        if reason is None:
            try:
                return Track.from_points(name(seed), x, y, width, width)
            except (TrackError, ValueError) as error:  # folded or self-crossing, or no racing line
                reason = str(error)
        log.info("generated track %d: draw %d rejected (%s); drawing again", seed, attempt, reason)
    raise TrackError(f"the generator found no valid track for seed {seed} in {MAX_ATTEMPTS} draws")
