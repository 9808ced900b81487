"""The closed loop as one CasADi Function: MPC step, actuation delay and plant, fused and rolled out.

One control period (:data:`racellm_env.mpc.formulation.DT` = 50 ms): shift the previous plan, propagate
the measured state over the actuation delay, run one MPC iteration, queue its command, and integrate
the plant over four RK4 substeps of 12.5 ms with the commands that the delay makes active. A rollout of
``k`` periods is the step function's ``mapaccum``: a single call, no Python in the loop.

A *varied* loop takes the plant's tyre grip, mass and actuation delay as an input of its compiled
functions, the condition vector ``c = (grip, mass, delay)``
(:meth:`racellm_env.conditions.Conditions.plant`), so one compiled loop per track serves every
condition. The MPC does not see them: it keeps the nominal car, delay compensation included. The
nominal loop (``varied=False``) compiles the nominal car's constants in, as before conditions existed,
and so drives bit for bit as it did; a varied loop at nominal conditions agrees with it to about 1e-7
(CasADi writes the nominal loop's folded constants with 16 significant digits).
"""

from __future__ import annotations

import functools
import os

import casadi as ca
import numpy as np

from racellm_env import params as param_table
from racellm_env.car import Car
from racellm_env.compiled import compiled
from racellm_env.mpc import SOLVERS, formulation
from racellm_env.tracks import Track, load_track, track_source

SUBSTEPS = 4
"""Plant RK4 substeps per control period."""
QUEUE = 4
"""Commands in flight: enough for delays up to ``QUEUE * DT + DT / (2 * SUBSTEPS)`` (206 ms)."""
MAX_DELAY = QUEUE * formulation.DT + formulation.DT / (2 * SUBSTEPS)
"""Longest actuation delay the command queue holds, s."""

LOG = ("s", "n", "mu", "vx", "vy", "r", "delta", "ax", "ay", "speed_command", "steer_command", "fallback")
"""Rows of a rollout's log, one column per control period (state at the end of the period)."""
NCARRY = 7 + 2 * QUEUE + formulation.NPLAN
"""Carry = plant state, command queue (newest first), MPC plan."""


class ClosedLoop:
    """A track, a car and an MPC solver, fused into rollout functions.

    ``advance(carry, p, steps, c)`` runs ``steps`` control periods with the parameter vector ``p`` (and,
    for a ``varied`` loop, the condition vector ``c``) and returns the new carry and a
    ``(len(LOG), steps)`` log. The step is three CasADi Functions in a row:
    ``prepare`` (warm start and delay-compensated start state), ``iteration`` (the MPC) and ``finish``
    (command queue and plant). Build once and reuse: construction takes
    about a second; :func:`closed_loop` caches one per (track, solver, varied).
    """

    def __init__(self, track: Track, solver: str = "rti", car: Car | None = None, varied: bool = False):
        if solver not in SOLVERS:
            raise ValueError(f"unknown MPC solver {solver!r}; choose one of {', '.join(SOLVERS)}")
        self.track, self.car, self.solver, self.varied = track, car or Car(), solver, varied
        self.tables = formulation.RacingLineTables.of(track)
        self.iteration = SOLVERS[solver](self.tables, self.car.wheelbase)
        self.step = self._step_function()
        self._rollouts: dict[int, ca.Function] = {}

    def _step_function(self) -> ca.Function:
        car, tables, wheelbase, varied = self.car, self.tables, self.car.wheelbase, self.varied
        carry, conditions = ca.SX.sym("carry", NCARRY), ca.SX.sym("conditions", 3)
        plant, queue, plan = carry[:7], carry[7 : 7 + 2 * QUEUE], carry[7 + 2 * QUEUE :]
        # Before the MPC: warm start, and the measured state propagated over the delay.
        guess = formulation.shift(plan, tables, wheelbase)
        measured = ca.vertcat(plant[0], plant[1], plant[2], plant[3], plant[6])
        in_flight = [queue[2 * i : 2 * i + 2] for i in range(QUEUE)]
        lags = (car.speed_time_constant, car.steer_time_constant)
        start = formulation.predict_start(measured, in_flight, tables, wheelbase, car.actuation_delay, lags)
        self.prepare = compiled(ca.Function("prepare", [carry], [start, guess]))
        # After the MPC: queue its command; each substep sees the command the delay makes active at its
        # midpoint (nominal 0.125 s: substeps 0-1 the one from three periods ago, 2-3 from two).
        new_plan, failed = ca.SX.sym("plan", formulation.NPLAN), ca.SX.sym("failed")
        first = formulation.split(new_plan)[0][1]
        command = ca.vertcat(first[3], first[4])
        sent = [command, *(queue[2 * i : 2 * i + 2] for i in range(QUEUE))]  # periods ago: 0, 1, ...
        h = formulation.DT / SUBSTEPS
        plant_car, delay = (
            (car.under(conditions[0], conditions[1]), conditions[2]) if varied else (car, car.actuation_delay)
        )
        x = plant
        for i in range(SUBSTEPS):
            x = self._plant_rk4(plant_car, x, _active(sent, delay, (i + 0.5) * h), h)
        new_queue = ca.vertcat(*sent[:QUEUE])
        # The command active at the next period's start (one period older by then).
        _, ax, ay = plant_car.derivatives(
            x, _active(sent[:QUEUE], delay, formulation.DT + 0.5 * h), tables.curvature(tables.wrap(x[0]))
        )
        outputs = [ca.vertcat(x, new_queue, new_plan), ca.vertcat(x, ax, ay, command, failed)]
        self.finish = compiled(ca.Function("finish", [carry, new_plan, failed, conditions], outputs))
        carry_mx, p = ca.MX.sym("carry", NCARRY), ca.MX.sym("p", len(param_table.NAMES))
        conditions_mx = ca.MX.sym("conditions", 3)
        start_mx, guess_mx = self.prepare(carry_mx)
        plan_mx, failed_mx = self.iteration(start_mx, guess_mx, p)
        next_carry, log = self.finish(carry_mx, plan_mx, failed_mx, conditions_mx)
        return ca.Function(
            "closed_loop_step",
            [carry_mx, p, conditions_mx],
            [next_carry, log],
            ["carry", "p", "conditions"],
            ["next", "log"],
        )

    def _plant_rk4(self, car: Car, x, command, dt):
        def f(state):
            return car.derivatives(state, command, self.tables.curvature(self.tables.wrap(state[0])))[0]

        k1 = f(x)
        k2 = f(x + dt / 2 * k1)
        k3 = f(x + dt / 2 * k2)
        k4 = f(x + dt * k3)
        return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    def rollout(self, steps: int) -> ca.Function:
        """``(carry, p, c) -> (carry, log)`` over ``steps`` control periods (cached per length)."""
        if steps not in self._rollouts:
            self._rollouts[steps] = self.step.mapaccum("rollout", steps, 1)
        return self._rollouts[steps]

    def advance(
        self, carry: np.ndarray, p: np.ndarray, steps: int, conditions: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Run ``steps`` control periods from ``carry`` with parameter vector ``p`` (and ``conditions``, the
        condition vector a varied loop needs and a nominal one refuses)."""
        if conditions is None and self.varied:
            raise ValueError("a varied closed loop needs the condition vector (grip, mass, delay)")
        if conditions is not None and not self.varied:
            raise ValueError("this closed loop is the nominal car; build it with varied=True to set conditions")
        carries, log = self.rollout(steps)(carry, p, np.zeros(3) if conditions is None else conditions)
        return np.asarray(carries)[:, -1], np.asarray(log)

    def initial_carry(self, plant_state: np.ndarray, p: np.ndarray, iterations: int = 10) -> np.ndarray:
        """A carry at rest in time: the plant state, its setpoints queued, and a converged first plan."""
        measured = plant_state[[0, 1, 2, 3, 6]]
        plan = formulation.straight_plan(measured, self.track, self.car.wheelbase)
        for _ in range(iterations):
            plan = np.asarray(self.iteration(measured, plan, p)[0]).ravel()
        queue = np.tile([plant_state[3], plant_state[6]], QUEUE)
        return np.concatenate([plant_state, queue, plan])


def _active(sent: list, delay, at: float):
    """The command of ``sent`` (newest first, one per control period) in force ``at`` s after the newest
    was sent, with actuation ``delay`` (a CasADi expression): the one sent ``ceil((delay - at) / DT)``
    periods before the newest, clipped to the oldest."""
    ago = ca.ceil((delay - at) / formulation.DT)
    active = sent[-1]
    for i in range(len(sent) - 2, -1, -1):
        active = ca.if_else(ago <= i, sent[i], active)
    return active


def closed_loop(track: str | os.PathLike, solver: str = "rti", varied: bool = False) -> ClosedLoop:
    """The cached :class:`ClosedLoop` of a track (name or CSV path; a CSV per contents), solver and
    variant (``varied``: the conditions are an input)."""
    return _closed_loop(track_source(track), solver, varied)


@functools.cache
def _closed_loop(source: tuple[str, str], solver: str, varied: bool) -> ClosedLoop:
    return ClosedLoop(load_track(source[0]), solver, varied=varied)
