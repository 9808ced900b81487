"""Closed planar curves parametrised by arc length, with Frenet <-> Cartesian conversion."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline


@dataclass(frozen=True)
class ClosedPath:
    """A closed curve sampled uniformly in arc length.

    Attributes:
        s: arc length of each sample in m, ``s[0] == 0``, spacing ``length / len(s)``.
        x, y: sample positions in m.
        heading: tangent direction in rad (unwrapped, so it is smooth along the path).
        curvature: signed curvature in 1/m (positive turning left).
        length: total length in m; the sample after the last is the first again.

    Lateral offsets ``n`` are positive to the left of the direction of travel.
    """

    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    length: float

    @classmethod
    def through(cls, x: np.ndarray, y: np.ndarray, spacing: float = 0.1) -> ClosedPath:
        """Fit a periodic cubic spline through closed-loop points and resample it every ``spacing`` m.

        The points must not repeat the first point at the end.
        """
        points = np.column_stack([x, y]).astype(float)
        closed = np.vstack([points, points[:1]])
        chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
        spline = CubicSpline(chord, closed, bc_type="periodic")
        # Arc length of the spline by dense quadrature, then invert it to sample uniformly in arc length.
        fine = np.linspace(0.0, chord[-1], 20 * len(closed) + 1)
        speed = np.linalg.norm(spline(fine, 1), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(fine))])
        length = float(arc[-1])
        count = max(round(length / spacing), 8)
        s = np.arange(count) * (length / count)
        u = np.interp(s, arc, fine)
        position, first, second = spline(u), spline(u, 1), spline(u, 2)
        heading = np.unwrap(np.arctan2(first[:, 1], first[:, 0]))
        cross = first[:, 0] * second[:, 1] - first[:, 1] * second[:, 0]
        curvature = cross / np.linalg.norm(first, axis=1) ** 3
        return cls(s, position[:, 0], position[:, 1], heading, curvature, length)

    @property
    def normal(self) -> np.ndarray:
        """Unit left normals of the samples, shape (len(s), 2)."""
        return np.column_stack([-np.sin(self.heading), np.cos(self.heading)])

    def interp(self, values: np.ndarray, s: np.ndarray | float) -> np.ndarray:
        """Periodic linear interpolation of per-sample ``values`` at arc lengths ``s`` (any real number)."""
        return np.interp(np.mod(s, self.length), self.s, values, period=self.length)

    def heading_at(self, s: np.ndarray | float) -> np.ndarray:
        """Tangent direction at ``s`` in rad, interpolated without wrap-around jumps."""
        return np.arctan2(self.interp(np.sin(self.heading), s), self.interp(np.cos(self.heading), s))

    def to_cartesian(self, s: np.ndarray | float, n: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Positions of the points at arc length ``s`` and lateral offset ``n``."""
        psi = self.heading_at(s)
        x = self.interp(self.x, s) - np.sin(psi) * n
        y = self.interp(self.y, s) + np.cos(psi) * n
        return x, y

    def to_frenet(self, x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Arc length in [0, length) and lateral offset of the nearest path point to each (x, y).

        The nearest sample is refined by two Newton steps on the foot point (with the interpolation of
        :meth:`to_cartesian`), so the two conversions invert each other to well below a millimetre.
        """
        px, py = np.atleast_1d(np.asarray(x, float)), np.atleast_1d(np.asarray(y, float))
        nearest = np.empty(px.shape, dtype=int)
        for start in range(0, px.size, 256):  # bounded memory for long trajectories
            chunk = slice(start, start + 256)
            d2 = (px[chunk, None] - self.x) ** 2 + (py[chunk, None] - self.y) ** 2
            nearest[chunk] = np.argmin(d2, axis=1)
        s = self.s[nearest]
        for _ in range(2):
            psi, kappa = self.heading_at(s), self.interp(self.curvature, s)
            dx, dy = px - self.interp(self.x, s), py - self.interp(self.y, s)
            n = -dx * np.sin(psi) + dy * np.cos(psi)
            s = s + (dx * np.cos(psi) + dy * np.sin(psi)) / (1.0 - kappa * n)
        psi = self.heading_at(s)
        n = -(px - self.interp(self.x, s)) * np.sin(psi) + (py - self.interp(self.y, s)) * np.cos(psi)
        s = np.mod(s, self.length)
        if np.ndim(x) == 0 and np.ndim(y) == 0:
            return s[0], n[0]
        return s, n
