"""The convex problem left when every binary is pinned, solved with Clarabel directly.

Built once per (config, number of boxes) from :class:`coco_core.problem.Structure` and updated
in place per call, so no modelling layer runs on the online hot path.

Compact rows. With y pinned, a relaxed big-M row ``SIGN p <= h + M`` is implied by the table
bounds whenever ``h + M`` reaches the largest ``SIGN p`` on the table (always for the
reference's M = 100 and for ``"tight"``), and enforcing both faces of one axis (left of and right
of the same box) is infeasible outright. So each (box, step, axis) needs one row, not two: the
enforced face of that axis, or a relaxed row when neither is enforced. That halves the face
rows, and with them Clarabel's time per solve; the row's sign changes with the face, so ``A``
is updated in place too (same sparsity). Scenes whose relaxed rows are not implied by the
bounds (a small M, boxes off the table) fall back to the full big-M rows, built on first use.
Presolve stays off: Clarabel refuses in-place updates once it has dropped a row.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import clarabel
import numpy as np
import scipy.sparse as sp

from coco_core.config import FreeFlyerConfig
from coco_core.problem import FACE_AXIS, FACE_SIGN, N_FACES, Formulation, Scene, Structure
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


class _Conic:
    """One Clarabel problem ``b - A z in K`` whose rows are [dynamics, bounds, faces, cones]."""

    def __init__(self, s: Structure, faces: sp.spmatrix, settings: clarabel.DefaultSettings):
        nz = s.layout.n_z
        lo, hi = np.isfinite(s.lb), np.isfinite(s.ub)
        eye = sp.identity(nz, format="csr")
        self.A = sp.vstack([s.A_eq, eye[hi], -eye[lo], faces] + [-c.F for c in s.socs]).tocsc()
        self.A.sort_indices()
        n_eq, n_bnd = s.A_eq.shape[0], int(hi.sum() + lo.sum())
        self.eq = slice(0, n_eq)
        self.face = slice(n_eq + n_bnd, n_eq + n_bnd + faces.shape[0])
        self.soc = slice(self.face.stop, self.A.shape[0])
        cones = [clarabel.ZeroConeT(n_eq), clarabel.NonnegativeConeT(n_bnd + faces.shape[0])]
        cones += [clarabel.SecondOrderConeT(c.F.shape[0]) for c in s.socs]
        self.b = np.zeros(self.A.shape[0])
        self.b[n_eq : self.face.start] = np.r_[s.ub[hi], -s.lb[lo]]
        self.b[self.soc] = np.concatenate([c.g for c in s.socs])
        self.b[self.face] = 1.0  # any finite data builds the solver; load() sets the scene
        self.solver = clarabel.DefaultSolver(sp.triu(s.P).tocsc(), s.q, self.A, self.b, cones, settings)
        self.face_index = np.arange(self.face.start, self.face.stop)
        self.pending: dict = {}

    def data_index(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Positions in ``A.data`` of the entries (rows[i], cols[i])."""
        ptr, idx = self.A.indptr, self.A.indices
        return np.array([ptr[c] + np.searchsorted(idx[ptr[c] : ptr[c + 1]], r) for r, c in zip(rows, cols)])

    def load(self, f: Formulation) -> None:
        self.b[self.eq] = f.b_eq
        self.b[self.soc] = np.concatenate(f.soc_g)
        self.pending = {"q": f.q, "b": self.b}

    def solve(self, face_b: np.ndarray, **updates):
        """Solve with new face right-hand sides; everything else as loaded."""
        self.b[self.face] = face_b
        if self.pending:
            updates.update(self.pending)
            self.pending = {}
        else:
            updates["b"] = (self.face_index, face_b)
        self.solver.update(**updates)
        return self.solver.solve()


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
        self._settings = settings.make()
        n_slots = n_obstacles * config.n_steps * 2  # (box, step, axis)
        cols = np.broadcast_to(s.layout.x[1:, :2], (n_obstacles, config.n_steps, 2)).ravel()
        rows = np.arange(n_slots)
        slots = sp.csr_matrix((np.ones(n_slots), (rows, cols)), shape=(n_slots, s.layout.n_z))
        self._compact = _Conic(s, slots, self._settings)
        self._sign_at = self._compact.data_index(rows + self._compact.face.start, cols)
        self._sign = np.ones(n_slots)
        self._full: _Conic | None = None
        # Largest SIGN * p on the table per face: a relaxed row reaching it is implied by bounds.
        p_lo, p_hi = config.x_min[:2], config.x_max[:2]
        self._reach = np.where(FACE_SIGN > 0, p_hi[FACE_AXIS], -p_lo[FACE_AXIS])
        self.form: Formulation | None = None
        self.compact = True

    @property
    def n_obstacles(self) -> int:
        return self.structure.n_obstacles

    def load(self, scene: Scene) -> Formulation:
        """Set the scene: everything but the pinned faces is updated here, once."""
        self.form = f = Formulation(self.config, scene, self.structure)
        relaxed = (f.h + f.m).reshape(-1, N_FACES)
        self.compact = bool(np.all(relaxed >= self._reach - 1e-9))  # rounding of h + (reach - h)
        if not self.compact and self._full is None:
            self._full = _Conic(self.structure, self.structure.G, self._settings)
        (self._compact if self.compact else self._full).load(f)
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
        sol = self._solve_compact(y, f) if self.compact else self._full.solve(f.h + f.m * y)
        elapsed = time.perf_counter() - t0
        if sol is None:
            return Solution(INFEASIBLE, solve_time=elapsed, info={"reason": "opposite faces enforced"})
        info = {"iterations": int(sol.iterations), "clarabel_status": str(sol.status)}
        if sol.status in _SOLVED:
            z = np.asarray(sol.x)
            x, u = f.layout.split(z)
            y = y.reshape(self.n_obstacles, self.config.n_steps, N_FACES)
            return Solution(OPTIMAL, f.cost(z), x, u, y, elapsed, info=info)
        status = INFEASIBLE if sol.status in _INFEASIBLE else ERROR
        return Solution(status, solve_time=elapsed, info=info)

    def _solve_compact(self, y: np.ndarray, f: Formulation):
        """One row per (box, step, axis); None when both faces of an axis are enforced."""
        held = (y < 0.5).reshape(-1, 2, 2)  # (box * step, axis, face of that axis)
        first, second = held[..., 0], held[..., 1]
        if np.any(first & second):
            return None
        h, m = f.h.reshape(-1, 2, 2), f.m.reshape(-1, 2, 2)
        face_b = np.where(first, h[..., 0], np.where(second, h[..., 1], h[..., 0] + m[..., 0])).ravel()
        sign = np.where(second, -1.0, 1.0).ravel()
        flip = np.flatnonzero(sign != self._sign)
        if not flip.size:
            return self._compact.solve(face_b)
        self._sign = sign
        return self._compact.solve(face_b, A=(self._sign_at[flip], sign[flip]))
