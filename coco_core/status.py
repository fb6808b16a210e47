"""One status vocabulary and one optimality tolerance for every solver and system in coco.

A status says no more than is known:

- ``optimal``: verified and certified globally optimal (only a global solver, SCIP, certifies);
- ``feasible``: a point the independent verifier accepted, not certified optimal (every answer
  of the online solver, whose candidates are optimal only for their pinned convex problem);
- ``infeasible``: proved infeasible, by SCIP or by a screen whose reason holds for every
  strategy (a start state no strategy can leave from);
- ``no_candidate``: every candidate was tried and failed; nothing is proved about the MICP;
- ``time_limit``: the budget ran out before any verified point;
- ``error``: the solve could not be carried out (the reason goes with it).

A late answer (found after the budget) is a flag, ``late``, beside its status, never a status.
"""

from __future__ import annotations

OPTIMAL = "optimal"
FEASIBLE = "feasible"
INFEASIBLE = "infeasible"
NO_CANDIDATE = "no_candidate"
TIME_LIMIT = "time_limit"
ERROR = "error"

#: the statuses of one solver call (a convex solve's ``optimal`` is its own problem's optimum)
SOLUTION_STATUSES = (OPTIMAL, INFEASIBLE, TIME_LIMIT, ERROR)

#: a verified answer of cost J counts as globally optimal when J <= J* + OPTIMAL_RTOL |J*|
#: (+ OPTIMAL_ATOL, so that a J* of 0 is met by rounding-level costs): :func:`near_optimal`
OPTIMAL_RTOL = 1e-3
OPTIMAL_ATOL = 1e-9


def near_optimal(cost, reference):
    """Whether a cost (scalar or array; NaN: no answer) is within the optimality tolerance of
    the reference optimum J*, the one test every summary and benchmark applies."""
    return cost <= reference + OPTIMAL_RTOL * abs(reference) + OPTIMAL_ATOL
