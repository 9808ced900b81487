"""The closed loop as one CasADi Function: MPC step, actuation delay and plant, fused and rolled out.

One control period (:data:`racellm_env.mpc.formulation.DT` = 50 ms): shift the previous plan, propagate
the measured state over the actuation delay, run one MPC iteration, queue its command, and integrate
the plant over four RK4 substeps of 12.5 ms with the commands that the delay makes active. A rollout of
``k`` periods is the step function's ``mapaccum``: a single call, no Python in the loop.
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
QUEUE = 3
"""Commands in flight: the 0.125 s delay spans 2.5 control periods."""
LOG = ("s", "n", "mu", "vx", "vy", "r", "delta", "ax", "ay", "speed_command", "steer_command", "fallback")
"""Rows of a rollout's log, one column per control period (state at the end of the period)."""
NCARRY = 7 + 2 * QUEUE + formulation.NPLAN
"""Carry = plant state, command queue (newest first), MPC plan."""


class ClosedLoop:
    """A track, a car and an MPC solver, fused into rollout functions.

    ``advance(carry, p, steps)`` runs ``steps`` control periods with the parameter vector ``p`` and
    returns the new carry and a ``(len(LOG), steps)`` log. The step is three CasADi Functions in a row:
    ``prepare`` (warm start and delay-compensated start state), ``iteration`` (the MPC) and ``finish``
    (command queue and plant). Build once and reuse: construction takes
    about a second; :func:`closed_loop` caches one per (track, solver).
    """

    def __init__(self, track: Track, solver: str = "rti", car: Car | None = None):
        if solver not in SOLVERS:
            raise ValueError(f"unknown MPC solver {solver!r}; choose one of {', '.join(SOLVERS)}")
        self.track, self.car, self.solver = track, car or Car(), solver
        self.tables = formulation.RacingLineTables.of(track)
        self.iteration = SOLVERS[solver](self.tables, self.car.wheelbase)
        self.step = self._step_function()
        self._rollouts: dict[int, ca.Function] = {}

    def _step_function(self) -> ca.Function:
        car, tables, wheelbase = self.car, self.tables, self.car.wheelbase
        carry = ca.SX.sym("carry", NCARRY)
        plant, queue, plan = carry[:7], carry[7 : 7 + 2 * QUEUE], carry[7 + 2 * QUEUE :]
        # Before the MPC: warm start, and the measured state propagated over the delay.
        guess = formulation.shift(plan, tables, wheelbase)
        measured = ca.vertcat(plant[0], plant[1], plant[2], plant[3], plant[6])
        in_flight = [queue[2 * i : 2 * i + 2] for i in range(QUEUE)]
        lags = (car.speed_time_constant, car.steer_time_constant)
        start = formulation.predict_start(measured, in_flight, tables, wheelbase, car.actuation_delay, lags)
        self.prepare = compiled(ca.Function("prepare", [carry], [start, guess]))
        # After the MPC: queue its command; substeps 0-1 see the command from three periods ago, 2-3 from two.
        new_plan, failed = ca.SX.sym("plan", formulation.NPLAN), ca.SX.sym("failed")
        first = formulation.split(new_plan)[0][1]
        command = ca.vertcat(first[3], first[4])
        x = plant
        for i in range(SUBSTEPS):
            active = queue[4:6] if i < SUBSTEPS // 2 else queue[2:4]
            x = self._plant_rk4(x, active, formulation.DT / SUBSTEPS)
        new_queue = ca.vertcat(command, queue[: 2 * (QUEUE - 1)])
        _, ax, ay = car.derivatives(x, new_queue[4:6], tables.curvature(tables.wrap(x[0])))
        outputs = [ca.vertcat(x, new_queue, new_plan), ca.vertcat(x, ax, ay, command, failed)]
        self.finish = compiled(ca.Function("finish", [carry, new_plan, failed], outputs))
        carry_mx, p = ca.MX.sym("carry", NCARRY), ca.MX.sym("p", len(param_table.NAMES))
        start_mx, guess_mx = self.prepare(carry_mx)
        plan_mx, failed_mx = self.iteration(start_mx, guess_mx, p)
        next_carry, log = self.finish(carry_mx, plan_mx, failed_mx)
        return ca.Function(
            "closed_loop_step", [carry_mx, p], [next_carry, log], ["carry", "p"], ["next", "log"]
        )

    def _plant_rk4(self, x, command, dt):
        def f(state):
            return self.car.derivatives(state, command, self.tables.curvature(self.tables.wrap(state[0])))[0]

        k1 = f(x)
        k2 = f(x + dt / 2 * k1)
        k3 = f(x + dt / 2 * k2)
        k4 = f(x + dt * k3)
        return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    def rollout(self, steps: int) -> ca.Function:
        """``(carry, p) -> (carry, log)`` over ``steps`` control periods (cached per length)."""
        if steps not in self._rollouts:
            self._rollouts[steps] = self.step.mapaccum("rollout", steps, 1)
        return self._rollouts[steps]

    def advance(self, carry: np.ndarray, p: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """Run ``steps`` control periods from ``carry`` with parameter vector ``p``."""
        carries, log = self.rollout(steps)(carry, p)
        return np.asarray(carries)[:, -1], np.asarray(log)

    def initial_carry(self, plant_state: np.ndarray, p: np.ndarray, iterations: int = 10) -> np.ndarray:
        """A carry at rest in time: the plant state, its setpoints queued, and a converged first plan."""
        measured = plant_state[[0, 1, 2, 3, 6]]
        plan = formulation.straight_plan(measured, self.track, self.car.wheelbase)
        for _ in range(iterations):
            plan = np.asarray(self.iteration(measured, plan, p)[0]).ravel()
        queue = np.tile([plant_state[3], plant_state[6]], QUEUE)
        return np.concatenate([plant_state, queue, plan])


def closed_loop(track: str | os.PathLike, solver: str = "rti") -> ClosedLoop:
    """The cached :class:`ClosedLoop` of a track (name or CSV path; a CSV per contents) and solver."""
    return _closed_loop(track_source(track), solver)


@functools.cache
def _closed_loop(source: tuple[str, str], solver: str) -> ClosedLoop:
    return ClosedLoop(load_track(source[0]), solver)
