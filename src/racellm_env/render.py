"""Pictures and text summaries of closed-loop runs.

>>> from racellm_env.render import save_trajectory_png
>>> save_trajectory_png(run, "run.png", title="Stay directly on the middle of the track")

The picture shows the track boundaries, the centreline (dotted), the racing line (dashed) and the
driven trajectory coloured by speed, with the start (circle), the switch to the tested parameters
(diamond) and an early end (cross) marked: the paper's qualitative trajectory figures.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from racellm_env.sim import Trajectory
from racellm_env.tracks import load_track

SIZE = (640, 480)
"""Default picture size in pixels (width, height)."""


def figure(trajectory: Trajectory, title: str | None = None, size: tuple[int, int] = SIZE, dpi: int = 100):
    """A matplotlib ``Figure`` of ``trajectory`` on its track (no pyplot, so it is safe in any process;
    matplotlib is imported on the first call, keeping ``import racellm_env`` light)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure

    track = load_track(trajectory.task.track)
    fig = Figure(figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for boundary in track.boundaries():
        closed = np.vstack([boundary, boundary[:1]])
        ax.plot(closed[:, 0], closed[:, 1], color="black", linewidth=1.2)
    for path, style, colour, label in (
        (track.centreline, ":", "0.6", "centreline"),
        (track.racing_line.path, "--", "tab:blue", "racing line"),
    ):  # closed loops: back to the first point
        ax.plot(
            np.append(path.x, path.x[0]),
            np.append(path.y, path.y[0]),
            style,
            color=colour,
            linewidth=0.8,
            label=label,
        )
    points = np.column_stack([trajectory.x, trajectory.y])
    if len(points) > 1:
        segments = np.stack([points[:-1], points[1:]], axis=1)
        speed = np.abs(trajectory.v[1:])
        collection = LineCollection(segments, cmap="plasma", linewidths=2.5)
        collection.set_array(speed)
        collection.set_clim(0.0, max(float(speed.max()), 1.0))
        ax.add_collection(collection)
        fig.colorbar(collection, ax=ax, label="|speed| [m/s]", shrink=0.8)
    ax.plot(*points[0], "o", color="green", markersize=7, label="start")
    if 0 < trajectory.switch < len(points):
        ax.plot(*points[trajectory.switch], "D", color="black", markersize=6, label="new parameters")
    if trajectory.events.ended_early:
        ax.plot(
            *points[-1], "x", color="red", markersize=10, markeredgewidth=2.5, label="left track / crashed"
        )
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=5, fontsize=7, frameon=False)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig


def render_rgb(trajectory: Trajectory, title: str | None = None, size: tuple[int, int] = SIZE) -> np.ndarray:
    """The picture as a ``(height, width, 3)`` ``uint8`` array."""
    fig = figure(trajectory, title, size)
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[:, :, :3].copy()


def save_trajectory_png(
    trajectory: Trajectory, path: str | Path, title: str | None = None, size: tuple[int, int] = SIZE
) -> Path:
    """Write the picture to ``path`` (PNG) and return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure(trajectory, title, size).savefig(path, format="png")
    return path


def ansi_summary(trajectory: Trajectory, header: Mapping[str, object]) -> str:
    """A few lines of text: the ``header`` entries, then what the run did."""
    lines = [f"{key}: {_show(value)}" for key, value in header.items()]
    tested = slice(trajectory.switch, None)
    v = trajectory.v[tested] if trajectory.switch < len(trajectory.v) else trajectory.v
    e = trajectory.events
    lines += [
        f"driven: {trajectory.t[-1]:.2f} s on {trajectory.task.track}, speed {v.min():.2f} to {v.max():.2f} m/s",
        "ended early: "
        + (f"left the track at {e.left_track_at:.2f} s" if e.left_track_at is not None else "")
        + (f"crashed at {e.crashed_at:.2f} s" if e.crashed_at is not None else "")
        + ("no" if not e.ended_early else ""),
    ]
    return "\n".join(lines) + "\n"


def _show(value: object) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{k}: {_show(v)}" for k, v in value.items()) + "}"
    return str(value)
