"""SQP-RTI with HPIPM: one Gauss-Newton QP per control step, all in one CasADi Function.

Every cost term is a linear residual, so the Gauss-Newton Hessian is exact and constant (diagonal).
The QP is linearised around the warm start (the shifted previous plan), its variables ordered
``[x0 u0 x1 u1 ... xN]`` and its constraints ``[gap0 con0 gap1 con1 ...]`` as HPIPM's Riccati solver
wants them; lookups, QP build, HPIPM and update are fused into one Function. A QP that fails (a
non-finite step, or one that violates its own constraints) is not applied: the warm start is kept as
the plan and the failure is reported, so a run never crashes on a solver failure.
"""

from __future__ import annotations

import casadi as ca

from racellm_env import params as P
from racellm_env.mpc import formulation as F

REGULARISATION = 1e-6
"""Added to the Hessian diagonal so that the QP stays strictly convex when cost weights are zero."""
FEASIBILITY_TOLERANCE = 1e-3
"""Largest constraint violation of an accepted QP step."""
HPIPM_OPTIONS = {"mode": "speed_abs", "iter_max": 30}
"""HPIPM's fastest mode (absolute IPM, no residual checks): 30% faster than "speed" here, with closed-loop
trajectories within a millimetre of it (``benchmarks/bench_sim.py`` compares against ipopt)."""


def qp_data_function(wheelbase: float) -> ca.Function:
    """``(z, arc, kappa, v_ref, d_left, d_right, x0, p) -> (h, g, a, lba, uba, lbx, ubx)``.

    The delta-form QP ``min 0.5 dz'h dz + g'dz`` s.t. ``lba <= a dz <= uba``, ``lbx <= dz <= ubx`` is
    the Gauss-Newton linearisation of the MPC problem at the QP trajectory ``z`` with stage arc
    lengths ``arc`` and the stage lookups given.
    """
    n = F.HORIZON + 1
    z, x0, p = ca.SX.sym("z", F.NW), ca.SX.sym("x0", F.NX), ca.SX.sym("p", len(P.NAMES))
    arc, kappa, v_ref, d_left, d_right = (
        ca.SX.sym(name, n) for name in ("arc", "kappa", "v_ref", "d_left", "d_right")
    )
    column = [[v[k] for k in range(n)] for v in (kappa, v_ref, d_left, d_right)]
    states, inputs = F.split(ca.vertcat(z, arc))
    cost = F.objective(states, inputs, p, column[1])
    g, lower, upper = F.constraints(states, inputs, column[0], column[2], column[3], p, wheelbase)
    lbx, ubx = F.box_bounds(x0, p)
    hessian = ca.hessian(cost, z)[0] + REGULARISATION * ca.SX.eye(F.NW)
    return ca.Function(
        "qp_data",
        [z, arc, kappa, v_ref, d_left, d_right, x0, p],
        [hessian, ca.gradient(cost, z), ca.jacobian(g, z), lower - g, upper - g, lbx - z, ubx - z],
        ["z", "arc", "kappa", "v_ref", "d_left", "d_right", "x0", "p"],
        ["h", "g", "a", "lba", "uba", "lbx", "ubx"],
    )


def rti_iteration(tables: F.RacingLineTables, wheelbase: float) -> ca.Function:
    """``(start, guess, p) -> (plan, failed)``: one SQP-RTI iteration from the warm-start plan ``guess``.

    ``start`` is the full state ``(s, n, alpha, v, delta)`` at which the plan begins.
    """
    data = qp_data_function(wheelbase)
    start = ca.MX.sym("start", F.NX + 1)
    guess = ca.MX.sym("guess", F.NPLAN)
    p = ca.MX.sym("p", len(P.NAMES))
    z = ca.vertcat(start[1:], guess[F.NX : F.NW])
    arc = guess[F.NW :] + (start[0] - guess[F.NW])
    kappa, v_ref, d_left, d_right = (ca.vertcat(*column) for column in F.lookups(arc, tables))
    qp = data(z, arc, kappa, v_ref, d_left, d_right, start[1:], p)
    solver = ca.conic(
        "hpipm",
        "hpipm",
        {"h": data.sparsity_out("h"), "a": data.sparsity_out("a")},
        {
            "N": F.HORIZON,
            "nx": [F.NX] * (F.HORIZON + 1),
            "nu": [F.NU] * F.HORIZON + [0],
            "ng": F.stage_constraint_counts(),
            "error_on_fail": False,
            "hpipm": HPIPM_OPTIONS,
        },
    )
    # HPIPM inside an MX Function needs all of its outputs requested (CasADi 3.8 segfaults otherwise).
    solution = solver(h=qp[0], g=qp[1], a=qp[2], lba=qp[3], uba=qp[4], lbx=qp[5], ubx=qp[6])
    step = solution["x"]
    product = ca.mtimes(qp[2], step)
    violation = ca.mmax(
        ca.vertcat(
            ca.fmax(qp[3] - product, 0),
            ca.fmax(product - qp[4], 0),
            ca.fmax(qp[5] - step, 0),
            ca.fmax(step - qp[6], 0),
        )
    )
    total = ca.sum1(step) + solution["cost"] + ca.sum1(solution["lam_a"]) + ca.sum1(solution["lam_x"])
    accepted = ca.logic_and(
        ca.logic_and(total == total, ca.fabs(total) < 1e12), violation < FEASIBILITY_TOLERANCE
    )
    z_new = ca.if_else(accepted, z + step, z)
    plan = ca.vertcat(
        z_new,
        F.arc_lengths(ca.vertcat(z_new, arc), start[0], [kappa[k] for k in range(F.HORIZON)], wheelbase),
    )
    return ca.Function(
        "rti_iteration", [start, guess, p], [plan, 1 - accepted], ["start", "guess", "p"], ["plan", "failed"]
    )
