"""SQP-RTI with HPIPM: one Gauss-Newton QP per control step, all in one CasADi Function.

Every cost term is a linear residual, so the Gauss-Newton Hessian is exact and constant (diagonal).
The QP is linearised around the warm start (the shifted previous plan), its variables ordered
``[x0 u0 x1 u1 ... xN]`` and its constraints ``[gap0 con0 gap1 con1 ...]`` as HPIPM's Riccati solver
wants them. The iteration is three nodes: an SX function that looks up the racing line and builds the
QP, HPIPM, and an SX function that checks and applies the step (both SX functions compiled to C, see
:mod:`racellm_env.compiled`). A QP that fails (a non-finite step, or
one that violates its own constraints) is not applied: the warm start is kept as the plan and the
failure is reported, so a run never crashes on a solver failure.
"""

from __future__ import annotations

import casadi as ca

from racellm_env import params as param_table
from racellm_env.compiled import compiled
from racellm_env.mpc import formulation

REGULARISATION = 1e-6
"""Added to the Hessian diagonal so that the QP stays strictly convex when cost weights are zero."""
FEASIBILITY_TOLERANCE = 1e-3
"""Largest constraint violation of an accepted QP step."""
HPIPM_OPTIONS = {"mode": "speed_abs", "iter_max": 30}
"""HPIPM's fastest mode (absolute IPM, no residual checks): 30% faster than "speed" here, with closed-loop
trajectories within a millimetre of it (``benchmarks/bench_sim.py`` compares against ipopt)."""
QP = ("h", "g", "a", "lba", "uba", "lbx", "ubx")


def qp_builder(tables: formulation.RacingLineTables, wheelbase: float) -> ca.Function:
    """``(start, guess, p) -> (h, g, a, lba, uba, lbx, ubx, z, arc, kappa)``.

    The delta-form QP ``min 0.5 dz'h dz + g'dz`` s.t. ``lba <= a dz <= uba``, ``lbx <= dz <= ubx`` is
    the Gauss-Newton linearisation of the MPC problem at ``z``: the warm start ``guess`` with its first
    state replaced by ``start``; ``arc`` and ``kappa`` are the stages' arc lengths and curvatures.
    """
    start, guess, p = ca.SX.sym("start", formulation.NX + 1), ca.SX.sym("guess", formulation.NPLAN), ca.SX.sym("p", len(param_table.NAMES))
    z = ca.vertcat(start[1:], guess[formulation.NX : formulation.NW])
    arc = guess[formulation.NW :] + (start[0] - guess[formulation.NW])
    kappa, v_ref, d_left, d_right = formulation.lookups(arc, tables)
    # Differentiate with respect to a fresh symbol, so the lookups stay constants of the QP.
    w = ca.SX.sym("w", formulation.NW)
    states, inputs = formulation.split(ca.vertcat(w, arc))
    cost = formulation.objective(states, inputs, p, v_ref)
    g, lower, upper = formulation.constraints(states, inputs, kappa, d_left, d_right, p, wheelbase)
    lbx, ubx = formulation.box_bounds(start[1:], p)
    hessian = ca.hessian(cost, w)[0] + REGULARISATION * ca.SX.eye(formulation.NW)
    h_val, g_val, a_val, constraint = ca.substitute(
        [hessian, ca.gradient(cost, w), ca.jacobian(g, w), g], [w], [z]
    )
    return ca.Function(
        "qp_builder",
        [start, guess, p],
        [
            h_val,
            g_val,
            a_val,
            lower - constraint,
            upper - constraint,
            lbx - z,
            ubx - z,
            z,
            arc,
            ca.vertcat(*kappa),
        ],
        ["start", "guess", "p"],
        [*QP, "z", "arc", "kappa"],
    )


def step_applier(builder: ca.Function, wheelbase: float) -> ca.Function:
    """``(z, arc, kappa, s0, step, a, lba, uba, lbx, ubx, check) -> (plan, failed)``.

    Applies a QP step if it is finite and feasible (``check`` sums the solver's other outputs, so a NaN
    anywhere rejects it), then integrates the stages' arc lengths along the new plan.
    """
    z, arc, kappa = ca.SX.sym("z", formulation.NW), ca.SX.sym("arc", formulation.HORIZON + 1), ca.SX.sym("kappa", formulation.HORIZON + 1)
    s0, step, check = ca.SX.sym("s0"), ca.SX.sym("step", formulation.NW), ca.SX.sym("check")
    a = ca.SX.sym("a", builder.sparsity_out("a"))
    lba, uba, lbx, ubx = (
        ca.SX.sym(name, builder.sparsity_out(name)) for name in ("lba", "uba", "lbx", "ubx")
    )
    product = ca.mtimes(a, step)
    violation = ca.mmax(
        ca.vertcat(
            ca.fmax(lba - product, 0),
            ca.fmax(product - uba, 0),
            ca.fmax(lbx - step, 0),
            ca.fmax(step - ubx, 0),
        )
    )
    total = ca.sum1(step) + check
    accepted = ca.logic_and(
        ca.logic_and(total == total, ca.fabs(total) < 1e12), violation < FEASIBILITY_TOLERANCE
    )
    new_z = ca.if_else(accepted, z + step, z)
    kappas = [kappa[k] for k in range(formulation.HORIZON)]
    plan = ca.vertcat(new_z, formulation.arc_lengths(ca.vertcat(new_z, arc), s0, kappas, wheelbase))
    return ca.Function(
        "step_applier",
        [z, arc, kappa, s0, step, a, lba, uba, lbx, ubx, check],
        [plan, 1 - accepted],
    )


def rti_iteration(tables: formulation.RacingLineTables, wheelbase: float) -> ca.Function:
    """``(start, guess, p) -> (plan, failed)``: one SQP-RTI iteration from the warm-start plan ``guess``.

    ``start`` is the full state ``(s, n, alpha, v, delta)`` at which the plan begins.
    """
    builder = qp_builder(tables, wheelbase)
    applier = compiled(step_applier(builder, wheelbase))
    builder = compiled(builder)
    solver = ca.conic(
        "hpipm",
        "hpipm",
        {"h": builder.sparsity_out("h"), "a": builder.sparsity_out("a")},
        {
            "N": formulation.HORIZON,
            "nx": [formulation.NX] * (formulation.HORIZON + 1),
            "nu": [formulation.NU] * formulation.HORIZON + [0],
            "ng": formulation.stage_constraint_counts(),
            "error_on_fail": False,
            "hpipm": HPIPM_OPTIONS,
        },
    )
    start, guess, p = ca.MX.sym("start", formulation.NX + 1), ca.MX.sym("guess", formulation.NPLAN), ca.MX.sym("p", len(param_table.NAMES))
    built = builder(start, guess, p)
    qp = dict(zip(QP, built[:7], strict=True))
    z, arc, kappa = built[7:]
    # HPIPM inside an MX Function needs all of its outputs requested (CasADi 3.8 segfaults otherwise).
    solution = solver(**qp)
    check = solution["cost"] + ca.sum1(solution["lam_a"]) + ca.sum1(solution["lam_x"])
    plan, failed = applier(
        z, arc, kappa, start[0], solution["x"], qp["a"], qp["lba"], qp["uba"], qp["lbx"], qp["ubx"], check
    )
    return formulation.guarded(
        ca.Function(
            "rti_iteration", [start, guess, p], [plan, failed], ["start", "guess", "p"], ["plan", "failed"]
        )
    )
