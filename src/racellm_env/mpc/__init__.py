"""The kinematic Frenet MPC (race_stack's formulation) and its two solvers.

``rti`` (SQP-RTI + HPIPM, the fast one used everywhere) and ``ipopt`` (the exact reference) share one
interface: a CasADi Function ``(start, guess, p) -> (plan, failed)``.
"""

from racellm_env.mpc import formulation
from racellm_env.mpc.ipopt import ipopt_iteration
from racellm_env.mpc.rti import rti_iteration

SOLVERS = {"rti": rti_iteration, "ipopt": ipopt_iteration}
"""MPC solvers by name."""

__all__ = ["SOLVERS", "formulation", "ipopt_iteration", "rti_iteration"]
