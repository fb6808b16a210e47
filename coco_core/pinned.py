"""The convex problem left when every binary is pinned, solved with Clarabel directly.

Built once per (config, number of boxes) from :class:`coco_core.problem.Structure` and updated
in place per call (``q`` and ``b`` only), so no modelling layer runs on the online hot path.
Relaxed faces keep their finite big-M row: Clarabel refuses in-place updates once presolve has
dropped a row with an infinite bound.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import clarabel
import numpy as np
import scipy.sparse as sp

from coco_core.config import FreeFlyerConfig
from coco_core.problem import Formulation, Scene, Structure
from coco_core.solution import ERROR, INFEASIBLE, OPTIMAL, Solution

_SOLVED = {clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved}
_INFEASIBLE = {clarabel.SolverStatus.PrimalInfeasible, clarabel.SolverStatus.AlmostPrimalInfeasible}


@dataclass(frozen=True)
class ClarabelSettings:
    """Tolerances that keep optima within ~5e-6 of Clarabel's defaults at half the time."""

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


class PinnedProblem:
    """Pinned solves for scenes with a fixed number of boxes.

    ``load(scene)`` once per scene, then ``solve(y)`` per candidate assignment y (any array with
    n_obstacles * n_steps * 4 entries, 1 = relaxed face).
    """

    def __init__(
        self, config: FreeFlyerConfig, n_obstacles: int, settings: ClarabelSettings = ClarabelSettings()
    ):
        self.config = config
        self.structure = s = Structure(config, n_obstacles)
        nz = s.layout.n_z
        lo, hi = np.isfinite(s.lb), np.isfinite(s.ub)
        eye = sp.identity(nz, format="csr")
        blocks = [s.A_eq, eye[hi], -eye[lo], s.G] + [-c.F for c in s.socs]
        self.A = sp.vstack(blocks).tocsc()
        self._hi, self._lo = hi, lo
        n_eq, n_bnd = s.A_eq.shape[0], int(hi.sum() + lo.sum())
        self._face = slice(n_eq + n_bnd, n_eq + n_bnd + s.n_binaries)
        self._eq = slice(0, n_eq)
        self._soc = slice(self._face.stop, self.A.shape[0])
        self.cones = [
            clarabel.ZeroConeT(n_eq),
            clarabel.NonnegativeConeT(n_bnd + s.n_binaries),
        ] + [clarabel.SecondOrderConeT(c.F.shape[0]) for c in s.socs]
        self.P = sp.triu(s.P).tocsc()
        self.b = np.zeros(self.A.shape[0])
        self.b[n_eq : self._face.start] = np.r_[s.ub[hi], -s.lb[lo]]
        self.b[self._soc] = np.concatenate([c.g for c in s.socs])
        self.q = s.q.copy()
        self.form: Formulation | None = None
        self._q_pending = False
        self._settings = settings.make()
        # Any finite data builds the solver; load() sets the real scene.
        self.b[self._face] = 1.0
        self._solver = clarabel.DefaultSolver(self.P, self.q, self.A, self.b, self.cones, self._settings)

    @property
    def n_obstacles(self) -> int:
        return self.structure.n_obstacles

    def load(self, scene: Scene) -> Formulation:
        """Set the scene: everything but the pinned faces is updated here, once."""
        self.form = f = Formulation(self.config, scene, self.structure)
        self.b[self._eq] = f.b_eq
        self.b[self._soc] = np.concatenate(f.soc_g)
        self.q = f.q
        self._q_pending = True
        return f

    def solve(self, y, scene: Scene | None = None) -> Solution:
        """Solve with the binaries pinned to y; statuses: optimal, infeasible or error."""
        if scene is not None:
            self.load(scene)
        if self.form is None:
            raise RuntimeError("load(scene) before solve(y)")
        f = self.form
        y = np.asarray(y, dtype=float).ravel()
        if y.size != f.h.size:
            raise ValueError(f"y must have {f.h.size} entries, got {y.size}")
        t0 = time.perf_counter()
        np.multiply(f.m, y, out=self.b[self._face])
        self.b[self._face] += f.h
        if self._q_pending:
            self._solver.update(q=self.q, b=self.b)
            self._q_pending = False
        else:
            self._solver.update(b=self.b)
        sol = self._solver.solve()
        elapsed = time.perf_counter() - t0
        info = {"iterations": int(sol.iterations), "clarabel_status": str(sol.status)}
        if sol.status in _SOLVED:
            z = np.asarray(sol.x)
            x, u = f.layout.split(z)
            y = y.reshape(self.n_obstacles, self.config.n_steps, 4)
            return Solution(OPTIMAL, f.cost(z), x, u, y, elapsed, info=info)
        status = INFEASIBLE if sol.status in _INFEASIBLE else ERROR
        return Solution(status, solve_time=elapsed, info=info)
