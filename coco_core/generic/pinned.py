"""The convex problem left when every binary is pinned, for any system, solved with Clarabel.

Built once from the standard form: rows [equalities (zero cone), inequalities and finite
bounds (nonnegative cone), cones (second-order)], in Clarabel's ``b - A z in K``. Pinning y
and loading θ change only b and q, which are updated in place (``solver.update``), so no
modelling layer runs per solve. Rows with no continuous variable (constraints on the
binaries alone) are not given to Clarabel: they are checked against y directly, and a y
that breaks one is infeasible without a solve; so is a y the system proves infeasible
(:meth:`~coco_core.systems.base.System.certify_infeasible`; ``certify=False`` leaves it out).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import clarabel
import numpy as np
import scipy.sparse as sp

from coco_core.solvers import CLARABEL_INFEASIBLE, CLARABEL_SOLVED, ClarabelSettings
from coco_core.systems.base import System, Theta, Vectors

#: a binaries-only row may be broken by this much (it is integral data in practice)
Y_TOL = 1e-9


def _cones(n_zero: int, n_nonneg: int, socs) -> list:
    """Clarabel's cones of the rows [zero | nonnegative | each second-order cone], none empty."""
    cones = [clarabel.ZeroConeT(n_zero)] if n_zero else []
    if n_nonneg:
        cones.append(clarabel.NonnegativeConeT(n_nonneg))
    return cones + [clarabel.SecondOrderConeT(c.dim) for c in socs]


@dataclass(frozen=True, eq=False)
class PinnedResult:
    """``status``: optimal (of the pinned problem, not of the MICP), infeasible or error."""

    status: str
    cost: float = float("nan")
    z: np.ndarray | None = None
    solve_time: float = 0.0
    iterations: int = 0
    info: dict = field(default_factory=dict)


class PinnedProblem:
    """``load(theta)`` once per problem, then ``solve(y)`` per candidate assignment."""

    def __init__(self, system: System, settings: ClarabelSettings = ClarabelSettings(), certify: bool = True):
        self.system, self.certify = system, certify
        f = self.form = system.form
        nz = f.n_z
        eq_has_z = np.diff(f.A_eq.indptr) > 0
        in_has_z = np.diff(f.A_in.indptr) > 0
        self._eq_z, self._in_z = np.flatnonzero(eq_has_z), np.flatnonzero(in_has_z)
        self._eq_y, self._in_y = np.flatnonzero(~eq_has_z), np.flatnonzero(~in_has_z)
        lo, hi = np.isfinite(f.lb), np.isfinite(f.ub)
        eye = sp.identity(nz, format="csr")
        blocks = [f.A_eq[self._eq_z], f.A_in[self._in_z], eye[hi], -eye[lo]] + [-c.F for c in f.socs]
        A = sp.vstack(blocks).tocsc()
        A.sort_indices()
        n_eq, n_in = len(self._eq_z), len(self._in_z)
        n_bnd = int(hi.sum() + lo.sum())
        self._sl_eq = slice(0, n_eq)
        self._sl_in = slice(n_eq, n_eq + n_in)
        self._sl_soc = slice(n_eq + n_in + n_bnd, A.shape[0])
        cones = _cones(n_eq, n_in + n_bnd, f.socs)
        self.b = np.zeros(A.shape[0])
        self.b[n_eq + n_in : self._sl_soc.start] = np.r_[f.ub[hi], -f.lb[lo]]
        self._Beq, self._Bin = f.B_eq.tocsr(), f.B_in.tocsr()
        self._Beq_z, self._Bin_z = self._Beq[self._eq_z], self._Bin[self._in_z]
        self._H = [None if c.H is None else c.H.tocsr() for c in f.socs]
        self._soc_at = np.cumsum([0] + [c.dim for c in f.socs])
        self.q = np.zeros(nz)
        self.solver = clarabel.DefaultSolver(sp.triu(f.P).tocsc(), self.q, A, self.b, cones, settings.make())
        self.v: Vectors | None = None
        self.theta: Theta | None = None
        self._q_pending = False

    def load(self, theta: Theta) -> Vectors:
        """Set θ: q and the θ parts of b, kept until the next load."""
        self.theta = theta
        self.v = v = self.system.vectors(theta)
        self.q[:] = v.q
        self._q_pending = True
        return v

    def solve(self, y: np.ndarray) -> PinnedResult:
        """The pinned problem's optimum for binaries y (0/1, n_y entries)."""
        if self.v is None:
            raise RuntimeError("load(theta) before solve(y)")
        t0 = time.perf_counter()
        f, v = self.form, self.v
        y = np.asarray(y, float).ravel()
        if y.size != f.n_y:
            raise ValueError(f"y must have {f.n_y} entries, got {y.size}")
        if self._in_y.size:
            slack = v.b_in[self._in_y] - self._Bin[self._in_y] @ y
            if np.any(slack < -Y_TOL):
                return PinnedResult(
                    "infeasible", solve_time=time.perf_counter() - t0, info={"screened": "binary rows"}
                )
        if self._eq_y.size:
            res = v.b_eq[self._eq_y] - self._Beq[self._eq_y] @ y
            if np.any(np.abs(res) > Y_TOL):
                return PinnedResult(
                    "infeasible", solve_time=time.perf_counter() - t0, info={"screened": "binary rows"}
                )
        if self.certify:
            why = self.system.certify_infeasible(self.theta, y)
            if why is not None:
                return PinnedResult("infeasible", solve_time=time.perf_counter() - t0, info={"screened": why})
        b = self.b
        b[self._sl_eq] = v.b_eq[self._eq_z] - self._Beq_z @ y
        b[self._sl_in] = v.b_in[self._in_z] - self._Bin_z @ y
        if self._H:
            soc = [g if H is None else g + H @ y for g, H in zip(v.soc_g, self._H)]
            b[self._sl_soc] = np.concatenate(soc)
        updates = {"b": b}
        if self._q_pending:
            updates["q"] = self.q
            self._q_pending = False
        self.solver.update(**updates)
        sol = self.solver.solve()
        elapsed = time.perf_counter() - t0
        info = {"clarabel_status": str(sol.status)}
        if sol.status in CLARABEL_SOLVED:
            z = np.asarray(sol.x)
            cost = float(0.5 * z @ (f.P @ z) + v.q @ z + f.r @ y + v.c)
            return PinnedResult("optimal", cost, z, elapsed, int(sol.iterations), info)
        status = "infeasible" if sol.status in CLARABEL_INFEASIBLE else "error"
        return PinnedResult(status, solve_time=elapsed, iterations=int(sol.iterations), info=info)


class Relaxation:
    """The continuous relaxation (0 <= y <= 1) as one Clarabel problem over (z, y), built once
    and updated per θ. Its infeasibility proves the MICP infeasible, in a millisecond, so a
    dataset spends SCIP's time on problems that may have a solution."""

    def __init__(self, system: System, settings: ClarabelSettings = ClarabelSettings()):
        self.system = system
        f = self.form = system.form
        nz, ny = f.n_z, f.n_y
        lb = np.r_[f.lb, np.zeros(ny)]
        ub = np.r_[f.ub, np.ones(ny)]
        lo, hi = np.isfinite(lb), np.isfinite(ub)
        eye = sp.identity(nz + ny, format="csr")
        soc = [-sp.hstack([c.F, c.H if c.H is not None else sp.csr_matrix((c.dim, ny))]) for c in f.socs]
        A = sp.vstack(
            [sp.hstack([f.A_eq, f.B_eq]), sp.hstack([f.A_in, f.B_in]), eye[hi], -eye[lo]] + soc
        ).tocsc()
        A.sort_indices()
        self.n_eq, self.n_in = f.n_eq, f.n_in
        n_bnd = int(hi.sum() + lo.sum())
        cones = _cones(self.n_eq, self.n_in + n_bnd, f.socs)
        self.b = np.zeros(A.shape[0])
        start = self.n_eq + self.n_in
        self.b[start : start + n_bnd] = np.r_[ub[hi], -lb[lo]]
        self._soc = slice(start + n_bnd, A.shape[0])
        P = sp.block_diag([f.P, sp.csr_matrix((ny, ny))])
        self.q = np.zeros(nz + ny)
        s = settings.make()
        s.max_iter = 100
        self.solver = clarabel.DefaultSolver(sp.triu(P).tocsc(), self.q, A, self.b, cones, s)
        self.z: np.ndarray | None = None

    def solve(self, theta: Theta) -> str:
        """'optimal' (the relaxation is feasible), 'infeasible' or 'error'."""
        self.v = v = self.system.vectors(theta)
        self.b[: self.n_eq] = v.b_eq
        self.b[self.n_eq : self.n_eq + self.n_in] = v.b_in
        if self.form.socs:
            self.b[self._soc] = np.concatenate(v.soc_g)
        self.q[: self.form.n_z] = v.q
        self.q[self.form.n_z :] = self.form.r
        self.solver.update(q=self.q, b=self.b)
        sol = self.solver.solve()
        if sol.status in CLARABEL_SOLVED:
            self.z = np.asarray(sol.x)[: self.form.n_z]  # the continuous part, for rounding
            return "optimal"
        self.z = None
        return "infeasible" if sol.status in CLARABEL_INFEASIBLE else "error"
