"""The MPC's optimal control problem: race_stack's kinematic Frenet formulation.

State ``(s, n, alpha, v, delta)``: arc length along the racing line, lateral offset from it, heading
relative to it, speed, steering angle. Input ``(der_v, der_delta)``: acceleration and steering rate.
Dynamics (RK4 over each stage, the racing line's curvature ``kappa`` held per stage)::

    s'     = v cos(alpha) / (1 - kappa n)
    n'     = v sin(alpha)
    alpha' = v / (lf + lr) tan(delta) - kappa s'
    v'     = der_v,   delta' = der_delta

Cost, summed over the horizon (``V_ref`` the racing line's speed profile at each stage)::

    qn n^2 + qalpha alpha^2 + qv (v - V_ref)^2 + qac der_v^2 + qddelta der_delta^2 + slack penalty

Constraints, with the 11 tunable parameters of :mod:`racellm_env.params`:

- track bounds ``-d_right + margin <= n <= d_left - margin``, soft (a slack input per stage, as
  race_stack; penalties :data:`SLACK_WEIGHTS`);
- lateral acceleration ``|v^2 tan(delta) / (lf + lr)| <= alat_max``, soft (a second slack input: a
  lower ``alat_max`` than the car's current cornering must not make the QP infeasible);
- speed ``v_min <= v <= v_max``, where a bound the car cannot reach yet is relaxed to what
  ``a_min``/``a_max`` allow from the start speed (so a new, lower ``v_max`` means "brake as hard as
  allowed" rather than an infeasible QP; if ``v_min > v_max`` the two are swapped);
- ``a_min <= der_v <= a_max``, ``|der_delta| <=`` :data:`MAX_STEER_RATE`, ``|delta| <=`` :data:`MAX_STEER`.

The race_stack progress term ``-qadv s'`` is left out: the speed reference already drives the car.

The arc length enters the QP only through the lookups of curvature, speed reference and boundary
distances, which RTI takes from the warm start. So the QP's state is ``(n, alpha, v, delta)`` and a plan
carries the arc lengths separately: ``plan = [x0 u0 x1 u1 ... xN | s0 ... sN]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from racellm_env import params as param_table
from racellm_env.tracks import Track

HORIZON = 40
"""Number of stages N."""
RATE = 20.0
"""Control rate, Hz; the horizon spans HORIZON / RATE = 2 s."""
DT = 1.0 / RATE
NX, NU = 4, 4
"""QP state ``(n, alpha, v, delta)`` and input ``(der_v, der_delta, track slack, alat slack)`` sizes."""
NW = HORIZON * (NX + NU) + NX
"""Length of the stacked QP trajectory ``[x0 u0 x1 u1 ... xN]``."""
NPLAN = NW + HORIZON + 1
"""Length of a plan: the QP trajectory followed by the arc length of every stage."""
MAX_STEER = 0.4
"""Steering-angle bound, rad."""
MAX_STEER_RATE = 3.2
"""Steering-rate bound, rad/s."""
SLACK_WEIGHTS = ((1000.0, 1000.0), (100.0, 100.0))
"""(linear, quadratic) penalties of the track-bound and lateral-acceleration slacks. The linear weights
exceed the multipliers the cost can produce, so bounds that can be met are met exactly (exact penalties)."""

_INDEX = {name: i for i, name in enumerate(param_table.NAMES)}


def param(p, name: str):
    """Entry ``name`` of a parameter vector in :data:`racellm_env.params.NAMES` order."""
    return p[_INDEX[name]]


@dataclass(frozen=True)
class RacingLineTables:
    """Periodic lookups of the racing line as CasADi functions of arc length (any real number)."""

    length: float
    curvature: ca.Function
    speed: ca.Function
    d_left: ca.Function
    d_right: ca.Function

    @classmethod
    def of(cls, track: Track) -> RacingLineTables:
        line = track.racing_line
        grid = np.append(line.path.s, line.path.length)

        def table(name, values):
            return ca.interpolant(name, "linear", [grid], np.append(values, values[0]))

        return cls(
            line.path.length,
            table("curvature", line.path.curvature),
            table("speed", line.speed),
            table("d_left", line.d_left),
            table("d_right", line.d_right),
        )

    def wrap(self, s):
        """``s`` mapped into [0, length)."""
        return s - self.length * ca.floor(s / self.length)


def ode(s_and_x, u, kappa, wheelbase: float):
    """Right-hand side of the kinematic Frenet model for the full state ``(s, n, alpha, v, delta)``."""
    n, alpha, v, delta = (s_and_x[i] for i in range(1, 5))
    s_dot = v * ca.cos(alpha) / (1 - kappa * n)
    return ca.vertcat(s_dot, v * ca.sin(alpha), v / wheelbase * ca.tan(delta) - kappa * s_dot, u[0], u[1])


def rk4(s_and_x, u, kappa, wheelbase: float, dt: float = DT):
    """One RK4 step of the kinematic model with the curvature held."""
    k1 = ode(s_and_x, u, kappa, wheelbase)
    k2 = ode(s_and_x + dt / 2 * k1, u, kappa, wheelbase)
    k3 = ode(s_and_x + dt / 2 * k2, u, kappa, wheelbase)
    k4 = ode(s_and_x + dt * k3, u, kappa, wheelbase)
    return s_and_x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def split(plan):
    """Full states ``(s, n, alpha, v, delta)`` (list of N+1) and inputs (list of N) of a plan."""
    stride = NX + NU
    arc = plan[NW:]
    states = [ca.vertcat(arc[k], plan[k * stride : k * stride + NX]) for k in range(HORIZON)]
    states.append(ca.vertcat(arc[HORIZON], plan[HORIZON * stride : NW]))
    inputs = [plan[k * stride + NX : (k + 1) * stride] for k in range(HORIZON)]
    return states, inputs


def join(states, inputs):
    """Inverse of :func:`split`."""
    parts = []
    for k in range(HORIZON):
        parts += [states[k][1:], inputs[k]]
    return ca.vertcat(*parts, states[HORIZON][1:], *(x[0] for x in states))


def shift(plan, tables: RacingLineTables, wheelbase: float):
    """The previous plan advanced by one stage: the warm start of the next solve.

    The last stage is extended by one more RK4 step with the last input held.
    """
    states, inputs = split(plan)
    last = rk4(states[-1], inputs[-1], tables.curvature(tables.wrap(states[-1][0])), wheelbase)
    return join([*states[1:], last], [*inputs[1:], inputs[-1]])


def predict_start(measured, commands, tables: RacingLineTables, wheelbase: float, delay: float, lags):
    """The state at which the next command takes effect: the measurement propagated over the delay.

    ``commands`` are the ``(speed, steering)`` setpoints still in flight, newest first, one per past
    control period. The command issued ``i`` periods ago acts on ``[delay - i DT, delay - (i-1) DT]``
    (clipped to now), during which speed and steering follow it as first-order lags with the time
    constants ``lags = (speed, steering)``. The prediction uses only commands already sent, never the plan being computed, so it cannot
    feed back into the solution.
    """
    x = measured
    for i in range(len(commands), 0, -1):
        begin, end = max(0.0, delay - i * DT), min(delay, delay - (i - 1) * DT)
        if end <= begin:
            continue
        speed, steer = commands[i - 1][0], commands[i - 1][1]

        def f(state, speed=speed, steer=steer):
            u = ca.vertcat((speed - state[3]) / lags[0], (steer - state[4]) / lags[1])
            return ode(state, u, tables.curvature(tables.wrap(state[0])), wheelbase)

        dt = end - begin
        k1 = f(x)
        k2 = f(x + dt / 2 * k1)
        k3 = f(x + dt / 2 * k2)
        k4 = f(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def arc_lengths(plan, s0, kappas, wheelbase: float):
    """Arc length of every stage, integrated along a plan's states and inputs from ``s0``."""
    states, inputs = split(plan)
    arc = [s0]
    for k in range(HORIZON):
        arc.append(rk4(ca.vertcat(arc[k], states[k][1:]), inputs[k], kappas[k], wheelbase)[0])
    return ca.vertcat(*arc)


def lookups(arc, tables: RacingLineTables):
    """Curvature, speed reference and boundary distances at each stage (lists of N+1)."""
    s = [tables.wrap(arc[k]) for k in range(HORIZON + 1)]
    return tuple(
        [table(v) for v in s] for table in (tables.curvature, tables.speed, tables.d_left, tables.d_right)
    )


def objective(states, inputs, p, speed_refs):
    """The MPC cost of a trajectory."""
    cost = 0
    for k in range(1, HORIZON + 1):
        x = states[k]
        cost += param(p, "qn") * x[1] ** 2 + param(p, "qalpha") * x[2] ** 2
        cost += param(p, "qv") * (x[3] - speed_refs[k]) ** 2
    for u in inputs:
        cost += param(p, "qac") * u[0] ** 2 + param(p, "qddelta") * u[1] ** 2
        for slack, (linear, quadratic) in zip((u[2], u[3]), SLACK_WEIGHTS, strict=True):
            cost += linear * slack + quadratic * slack**2
    return cost


def lateral_acceleration(x, wheelbase: float):
    """``v^2 tan(delta) / wheelbase`` of a full state."""
    return x[3] ** 2 * ca.tan(x[4]) / wheelbase


def constraints(states, inputs, kappas, d_lefts, d_rights, p, wheelbase: float):
    """All constraints in HPIPM's order ``[gap0 con0 gap1 con1 ... conN]`` as ``(expression, lower, upper)``.

    ``gap_k = F(x_k, u_k) - x_{k+1}`` must be zero; stage constraints exist for stages 1..N-1 (stage 0
    is fixed, stage N has no slack input); see :func:`stage_constraint_counts`.
    """
    rows, lower, upper = [], [], []
    margin, alat_max = param(p, "track_safety_margin"), param(p, "alat_max")
    for k in range(HORIZON):
        rows.append(rk4(states[k], inputs[k], kappas[k], wheelbase)[1:] - states[k + 1][1:])
        lower.append(ca.DM.zeros(NX))
        upper.append(ca.DM.zeros(NX))
        if k >= 1:
            n, alat = states[k][1], lateral_acceleration(states[k], wheelbase)
            track_slack, alat_slack = inputs[k][2], inputs[k][3]
            rows += [n + track_slack, n - track_slack, alat + alat_slack, alat - alat_slack]
            lower += [-d_rights[k] + margin, -ca.inf, -alat_max, -ca.inf]
            upper += [ca.inf, d_lefts[k] - margin, ca.inf, alat_max]
    return ca.vertcat(*rows), ca.vertcat(*lower), ca.vertcat(*upper)


def stage_constraint_counts() -> list[int]:
    """Stage-constraint rows of stages 0..N, as HPIPM's ``ng`` option wants them."""
    return [0] + [4] * (HORIZON - 1) + [0]


def box_bounds(x0, p):
    """Bounds of the stacked QP trajectory (start state fixed; speed bounds relaxed where unreachable)."""
    inf = ca.inf
    v_low = ca.fmin(param(p, "v_min"), param(p, "v_max"))
    v_high = ca.fmax(param(p, "v_min"), param(p, "v_max"))
    a_min, a_max = param(p, "a_min"), param(p, "a_max")
    u_lower = ca.vertcat(a_min, -MAX_STEER_RATE, 0, 0)
    u_upper = ca.vertcat(a_max, MAX_STEER_RATE, inf, inf)
    lower, upper = [x0, u_lower], [x0, u_upper]
    for k in range(1, HORIZON + 1):
        reach_low, reach_high = x0[2] + a_min * DT * k, x0[2] + a_max * DT * k
        lower.append(ca.vertcat(-inf, -inf, ca.fmin(v_low, reach_high), -MAX_STEER))
        upper.append(ca.vertcat(inf, inf, ca.fmax(v_high, reach_low), MAX_STEER))
        if k < HORIZON:
            lower.append(u_lower)
            upper.append(u_upper)
    return ca.vertcat(*lower), ca.vertcat(*upper)


def straight_plan(start: np.ndarray, track: Track, wheelbase: float) -> np.ndarray:
    """A cold-start plan: along the racing line at the start speed, steering with its curvature."""
    line = track.racing_line.path
    plan = np.zeros(NPLAN)
    stride = NX + NU
    for k in range(HORIZON + 1):
        s = start[0] + start[3] * DT * k
        plan[k * stride : k * stride + NX] = [
            0.0,
            0.0,
            start[3],
            np.arctan(wheelbase * line.interp(line.curvature, s)),
        ]
        plan[NW + k] = s
    plan[:NX] = start[1:]
    return plan


def guarded(iteration: ca.Function) -> ca.Function:
    """``iteration`` made safe for non-finite inputs: they report a failure and return the warm start.

    QP and NLP solvers refuse NaN data (CasADi raises), and a run's state can become non-finite before
    the simulator notices the crash; the solver then sees a harmless placeholder problem instead.
    """
    start, guess, p = ca.MX.sym("start", NX + 1), ca.MX.sym("guess", NPLAN), ca.MX.sym("p", len(param_table.NAMES))
    total = ca.sum1(start) + ca.sum1(guess) + ca.sum1(p)
    finite = ca.logic_and(total == total, ca.fabs(total) < ca.inf)
    placeholder_start = ca.DM([0.0, 0.0, 0.0, 1.0, 0.0])
    placeholder_guess = ca.DM.zeros(NPLAN)
    plan, failed = iteration(
        ca.if_else(finite, start, placeholder_start),
        ca.if_else(finite, guess, placeholder_guess),
        ca.if_else(finite, p, 0),
    )
    return ca.Function(
        iteration.name(),
        [start, guess, p],
        [ca.if_else(finite, plan, guess), ca.if_else(finite, failed, 1)],
        ["start", "guess", "p"],
        ["plan", "failed"],
    )
