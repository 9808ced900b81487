"""The reference solver: the same MPC problem solved to convergence by ipopt at every step.

Same interface as :func:`racellm_env.mpc.rti.rti_iteration`, for checking how far the real-time
iteration is from the exact optimum (``benchmarks/bench_sim.py``); about 20x slower. The stage lookups
are evaluated at the plan's own arc lengths (not the warm start's), so this solves the exact problem.
"""

from __future__ import annotations

import casadi as ca

from racellm_env import params as P
from racellm_env.mpc import formulation as F


def ipopt_iteration(tables: F.RacingLineTables, wheelbase: float) -> ca.Function:
    """``(start, guess, p) -> (plan, failed)``: solve the MPC problem from ``start``, warm-started at ``guess``."""
    z = ca.MX.sym("z", F.NW)
    arc = ca.MX.sym("arc", F.HORIZON + 1)
    start = ca.MX.sym("start", F.NX + 1)
    p = ca.MX.sym("p", len(P.NAMES))
    states, inputs = F.split(ca.vertcat(z, arc))
    kappa, v_ref, d_left, d_right = F.lookups(arc, tables)
    g, lower, upper = F.constraints(states, inputs, kappa, d_left, d_right, p, wheelbase)
    # The arc lengths are variables too, tied to the dynamics' first component.
    arc_gaps = [arc[0] - start[0]] + [
        F.rk4(states[k], inputs[k], kappa[k], wheelbase)[0] - arc[k + 1] for k in range(F.HORIZON)
    ]
    lbx, ubx = F.box_bounds(start[1:], p)
    nlp = {
        "x": ca.vertcat(z, arc),
        "p": ca.vertcat(start, p),
        "f": F.objective(states, inputs, p, v_ref),
        "g": ca.vertcat(g, *arc_gaps),
    }
    options = {
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "print_time": False,
        "error_on_fail": False,
        "ipopt.tol": 1e-8,
    }
    solver = ca.nlpsol("ipopt_mpc", "ipopt", nlp, options)
    guess = ca.MX.sym("guess", F.NPLAN)
    initial = ca.vertcat(start[1:], guess[F.NX : F.NW], guess[F.NW :] + (start[0] - guess[F.NW]))
    zeros = ca.DM.zeros(F.HORIZON + 1)
    solution = solver(
        x0=initial,
        p=ca.vertcat(start, p),
        lbg=ca.vertcat(lower, zeros),
        ubg=ca.vertcat(upper, zeros),
        lbx=ca.vertcat(lbx, -ca.inf * ca.DM.ones(F.HORIZON + 1)),
        ubx=ca.vertcat(ubx, ca.inf * ca.DM.ones(F.HORIZON + 1)),
    )
    plan = solution["x"]
    ok = ca.sum1(plan) == ca.sum1(plan)
    return ca.Function(
        "ipopt_iteration",
        [start, guess, p],
        [ca.if_else(ok, plan, initial), 1 - ok],
        ["start", "guess", "p"],
        ["plan", "failed"],
    )
