"""Tracks: closed centrelines with widths, the racing line and its speed profile."""

from racellm_env.tracks.path import ClosedPath
from racellm_env.tracks.raceline import SpeedLimits
from racellm_env.tracks.track import (
    BUILTIN_TRACKS,
    RacingLine,
    Track,
    TrackError,
    load_track,
    read_csv,
    track_source,
)

__all__ = [
    "BUILTIN_TRACKS",
    "ClosedPath",
    "RacingLine",
    "SpeedLimits",
    "Track",
    "TrackError",
    "load_track",
    "read_csv",
    "track_source",
]
