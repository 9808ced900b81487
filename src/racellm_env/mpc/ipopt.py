"""The reference solver: the same MPC problem solved to convergence by ipopt at every step.

Same interface as :func:`racellm_env.mpc.rti.rti_iteration`, for checking how far the real-time
iteration is from the exact optimum (``benchmarks/bench_sim.py``). The racing-line lookups (curvature,
speed reference, boundary distances) are taken at the warm start's arc lengths, the problem is solved,
and solved once more with the lookups at the solution's own arc lengths, which makes them consistent to
well below a millimetre (differentiating through the piecewise-linear lookups instead makes ipopt's
Hessian 100x slower).
"""

from __future__ import annotations

import casadi as ca

from racellm_env import params as param_table
from racellm_env.mpc import formulation

PASSES = 2
"""Solves per step; each after the first re-evaluates the lookups at the previous solution."""


def ipopt_iteration(tables: formulation.RacingLineTables, wheelbase: float) -> ca.Function:
    """``(start, guess, p) -> (plan, failed)``: solve the MPC problem from ``start``, warm-started at ``guess``."""
    n = formulation.HORIZON + 1
    z, x0, p = ca.MX.sym("z", formulation.NW), ca.MX.sym("x0", formulation.NX), ca.MX.sym("p", len(param_table.NAMES))
    arc, kappa, v_ref, d_left, d_right = (
        ca.MX.sym(name, n) for name in ("arc", "kappa", "v_ref", "d_left", "d_right")
    )
    column = [[v[k] for k in range(n)] for v in (kappa, v_ref, d_left, d_right)]
    states, inputs = formulation.split(ca.vertcat(z, arc))
    g, lower, upper = formulation.constraints(states, inputs, column[0], column[2], column[3], p, wheelbase)
    lbx, ubx = formulation.box_bounds(x0, p)
    parameters = ca.vertcat(arc, kappa, v_ref, d_left, d_right, x0, p)
    nlp = {"x": z, "p": parameters, "f": formulation.objective(states, inputs, p, column[1]), "g": g}
    options = {
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "print_time": False,
        "error_on_fail": False,
        "ipopt.tol": 1e-9,
        "expand": True,
    }
    solver = ca.nlpsol("ipopt_mpc", "ipopt", nlp, options)
    bounds = ca.Function("bounds", [parameters], [lower, upper, lbx, ubx])

    start, guess, params = (
        ca.MX.sym("start", formulation.NX + 1),
        ca.MX.sym("guess", formulation.NPLAN),
        ca.MX.sym("p", len(param_table.NAMES)),
    )
    plan = ca.vertcat(start[1:], guess[formulation.NX : formulation.NW], guess[formulation.NW :] + (start[0] - guess[formulation.NW]))
    for _ in range(PASSES):
        stage_arcs = plan[formulation.NW :]
        values = ca.vertcat(
            stage_arcs, *(ca.vertcat(*c) for c in formulation.lookups(stage_arcs, tables)), start[1:], params
        )
        lbg, ubg, lbx_val, ubx_val = bounds(values)
        solution = solver(x0=plan[: formulation.NW], p=values, lbg=lbg, ubg=ubg, lbx=lbx_val, ubx=ubx_val)["x"]
        kappas = formulation.lookups(stage_arcs, tables)[0][: formulation.HORIZON]
        plan = ca.vertcat(
            solution, formulation.arc_lengths(ca.vertcat(solution, stage_arcs), start[0], kappas, wheelbase)
        )
    ok = ca.sum1(plan) == ca.sum1(plan)
    return formulation.guarded(
        ca.Function(
            "ipopt_iteration",
            [start, guess, params],
            [plan, 1 - ok],
            ["start", "guess", "p"],
            ["plan", "failed"],
        )
    )
