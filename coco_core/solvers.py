"""Solver settings every system shares: SCIP for ground truth, Clarabel for the convex solves.

One thread each: parallelise across processes, never inside a solver: SCIP's own concurrent
solve (``solveConcurrent``) crashes, and a worker process that dies does not take the job with it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import clarabel

#: Clarabel's statuses that return a usable optimum, and those that prove the problem infeasible
CLARABEL_SOLVED = frozenset({clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved})
CLARABEL_INFEASIBLE = frozenset(
    {clarabel.SolverStatus.PrimalInfeasible, clarabel.SolverStatus.AlmostPrimalInfeasible}
)


def set_limits(model, time_limit: float, gap: float, threads: int, seed: int) -> None:
    """Silence a SCIP model and set its time limit, relative gap, threads and random seed."""
    model.hideOutput()
    model.setParam("limits/time", float(time_limit))
    model.setParam("limits/gap", float(gap))
    model.setParam("parallel/maxnthreads", int(threads))
    model.setParam("lp/threads", int(threads))
    model.setParam("randomization/randomseedshift", int(seed))


@dataclass(frozen=True)
class ScipSettings:
    """SCIP parameters. ``preset="tuned"`` (presolve and heuristics fast, separating off) solves
    faster than the defaults with optima that agree with theirs (``make bench-micp`` measures
    both and their agreement: ``results/bench_micp.csv``); ``"default"`` leaves SCIP's emphasis
    alone."""

    preset: str = "tuned"
    gap: float = 1e-6
    time_limit: float = 60.0
    threads: int = 1
    seed: int = 0

    def apply(self, model) -> None:
        from pyscipopt import SCIP_PARAMSETTING

        set_limits(model, self.time_limit, self.gap, self.threads, self.seed)
        if self.preset == "tuned":
            model.setPresolve(SCIP_PARAMSETTING.FAST)
            model.setSeparating(SCIP_PARAMSETTING.OFF)
            model.setHeuristics(SCIP_PARAMSETTING.FAST)
        elif self.preset != "default":
            raise ValueError(f"preset must be 'tuned' or 'default', got {self.preset!r}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class ClarabelSettings:
    """Tolerances looser than Clarabel's defaults: faster, with optima that agree with the
    defaults'."""

    tol: float = 1e-7
    tol_ktratio: float = 1e-6
    max_iter: int = 50
    iterative_refinement: bool = False

    def make(self) -> clarabel.DefaultSettings:
        s = clarabel.DefaultSettings()
        s.verbose = False
        s.presolve_enable = False
        s.tol_gap_abs = s.tol_gap_rel = s.tol_feas = self.tol
        s.tol_ktratio = self.tol_ktratio
        s.max_iter = self.max_iter
        s.iterative_refinement_enable = self.iterative_refinement
        s.max_threads = 1
        return s
