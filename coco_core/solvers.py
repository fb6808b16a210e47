"""Solver settings every system shares (SCIP for ground truth, Clarabel for the convex solves)
and the one record a solve answers, :class:`Solution`.

One thread each: parallelise across processes, never inside a solver: SCIP's own concurrent
solve (``solveConcurrent``) crashes, and a worker process that dies does not take the job with it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import clarabel
import numpy as np

from coco_core.checks import Plain
from coco_core.status import ERROR, INFEASIBLE, OPTIMAL, TIME_LIMIT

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
class ScipSettings(Plain):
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


@dataclass(frozen=True, eq=False)
class Solution:
    """One solver call's answer, for every system: SCIP on the MICP, or a convex solve.

    ``status``: one of :data:`coco_core.status.SOLUTION_STATUSES` (a time-limited solve keeps
    its incumbent, if any). The point, None when none was found: ``z`` (continuous) and ``y``
    (binaries), and ``x``/``u`` (states, inputs) for systems that name them. Times are wall
    seconds (``build_time``: the model, before the solver call); ``info["error"]`` says why a
    solve failed."""

    status: str
    cost: float = float("nan")
    x: np.ndarray | None = None
    u: np.ndarray | None = None
    y: np.ndarray | None = None
    solve_time: float = float("nan")
    build_time: float = 0.0
    nodes: int = 0
    gap: float = float("nan")
    info: dict = field(default_factory=dict)
    z: np.ndarray | None = None

    @property
    def has_point(self) -> bool:
        return self.x is not None or self.z is not None

    @property
    def optimal(self) -> bool:
        return self.status == OPTIMAL

    @property
    def error(self) -> str | None:
        return self.info.get("error")


def solve_scip(model, z_vars: list, y_vars: list, t0: float, point) -> Solution:
    """Run a built SCIP model (``t0``: when building began) and read its answer; ``point(z, y)``
    gives the record's point fields (cost, z, y, ...) from the incumbent's values."""
    t1 = time.perf_counter()
    try:
        model.optimize()
    except Exception as exc:  # noqa: BLE001 - a status, never raised mid-dataset
        return Solution(ERROR, build_time=t1 - t0, info={"error": repr(exc)})
    t2 = time.perf_counter()
    raw = model.getStatus()
    common = dict(
        solve_time=t2 - t1, build_time=t1 - t0, nodes=int(model.getNNodes()), info={"scip_status": raw}
    )
    if raw == "infeasible":
        return Solution(INFEASIBLE, **common)
    status = {"optimal": OPTIMAL, "gaplimit": OPTIMAL, "timelimit": TIME_LIMIT}.get(raw, ERROR)
    if model.getNSols() == 0:
        return Solution(TIME_LIMIT if status == TIME_LIMIT else ERROR, **common)
    sol = model.getBestSol()
    zv = np.array([sol[v] for v in z_vars])
    yv = np.rint([sol[v] for v in y_vars]).astype(np.int8)
    return Solution(status, gap=float(model.getGap()), **point(zv, yv), **common)
