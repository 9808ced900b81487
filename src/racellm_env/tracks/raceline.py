"""Minimum-curvature racing line and friction-limited speed profile."""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from racellm_env.tracks.path import ClosedPath


@dataclass(frozen=True)
class SpeedLimits:
    """Planning limits of the speed profile, kept below the car's grip (see :mod:`racellm_env.car`)."""

    lateral: float = 5.5
    """Largest lateral acceleration planned, m/s^2."""
    accelerate: float = 4.0
    """Largest forward acceleration planned, m/s^2."""
    brake: float = 5.0
    """Largest braking deceleration planned, m/s^2."""
    top_speed: float = 7.0
    """Speed cap on straights, m/s."""


def minimum_curvature_line(
    centre: ClosedPath, lower: np.ndarray, upper: np.ndarray, spacing: float = 0.25
) -> ClosedPath:
    """The minimum-curvature closed line whose offsets from ``centre`` stay in ``[lower, upper]``.

    The line is ``p(u) = c(u) + a(u) n(u)`` over the centreline arc length ``u``, on a grid every
    ``spacing`` m with ``lower <= a <= upper`` (per centreline sample). Its exact curvature is

        kappa_p = ((1 - k a)(k (1 - k a) + a'') + a' (k' a + 2 k a')) / ((1 - k a)^2 + a'^2)^(3/2)

    (``k`` the centreline curvature, derivatives by central differences), and the objective is the
    integral of ``kappa_p^2`` along the line. Linearised in ``a`` this is the classic minimum-curvature QP
    (TUMFTM); that QP is biased towards the inside of corners, so the exact problem is solved instead, with
    ipopt from the centreline (about 40 ms). The result is a spline through the grid points, sampled like
    ``centre``.
    """
    step = max(round(spacing / (centre.length / len(centre.s))), 1)
    idx = np.arange(0, len(centre.s), step)
    m, h = len(idx), centre.length / len(idx)
    k = centre.curvature[idx]
    dk = (np.roll(k, -1) - np.roll(k, 1)) / (2 * h)
    a = ca.SX.sym("a", m)
    a_next, a_prev = ca.vertcat(a[1:], a[0]), ca.vertcat(a[-1], a[:-1])
    da, dda = (a_next - a_prev) / (2 * h), (a_next - 2 * a + a_prev) / h**2
    shrink = 1 - k * a
    speed2 = shrink**2 + da**2
    kappa = (shrink * (k * shrink + dda) + da * (dk * a + 2 * k * da)) / speed2**1.5
    objective = h * ca.sum1(kappa**2 * ca.sqrt(speed2))
    options = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False, "ipopt.tol": 1e-10}
    solver = ca.nlpsol("racing_line", "ipopt", {"x": a, "f": objective}, options)
    result = solver(x0=np.zeros(m), lbx=lower[idx], ubx=upper[idx])
    if not solver.stats()["success"]:
        raise ValueError(f"the racing-line optimisation failed: {solver.stats()['return_status']}")
    offsets = np.clip(np.asarray(result["x"]).ravel(), lower[idx], upper[idx])
    normal = centre.normal[idx]
    x, y = centre.x[idx] + normal[:, 0] * offsets, centre.y[idx] + normal[:, 1] * offsets
    return ClosedPath.through(x, y, spacing=centre.length / len(centre.s))


def speed_profile(path: ClosedPath, limits: SpeedLimits) -> np.ndarray:
    """Friction-limited speed along a closed path: a forward-backward pass on the friction ellipse.

    The cornering limit is ``sqrt(lateral / |curvature|)``; acceleration and braking use what the
    friction ellipse leaves after cornering. Two laps of each pass make the periodic profile converge.
    """
    ds = path.length / len(path.s)
    kappa = np.abs(path.curvature)
    v = np.minimum(limits.top_speed, np.sqrt(limits.lateral / np.maximum(kappa, 1e-9)))

    def remaining(speed: np.ndarray, i: int) -> float:
        return max(0.0, 1.0 - (speed**2 * kappa[i] / limits.lateral) ** 2) ** 0.5

    n = len(v)
    for _ in range(2):
        for j in range(n):  # forward: acceleration limit
            i, k = j - 1, j
            v[k] = min(v[k], np.sqrt(v[i] ** 2 + 2.0 * limits.accelerate * remaining(v[i], i) * ds))
    for _ in range(2):
        for j in range(n - 1, -1, -1):  # backward: braking limit
            k, i = j, (j + 1) % n
            v[k] = min(v[k], np.sqrt(v[i] ** 2 + 2.0 * limits.brake * remaining(v[i], i) * ds))
    return v
