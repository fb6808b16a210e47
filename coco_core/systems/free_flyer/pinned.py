"""The convex problem left when every binary is pinned, solved with Clarabel directly.

Built once per (config, number of boxes) from :class:`.problem.Structure` and updated
in place per call, so no modelling layer runs on the online hot path.

Compact rows. With y pinned, a relaxed big-M row ``SIGN p <= h + M`` is implied by the table
bounds whenever ``h + M`` reaches the largest ``SIGN p`` on the table (always for the
reference's M = 100 and for ``"tight"``), and enforcing both faces of one axis (left of and right
of the same box) is infeasible outright. So each (box, step, axis) needs one row, not two: the
enforced face of that axis, or a relaxed row when neither is enforced. That halves the face
rows, and with them Clarabel's time per solve; the row's sign changes with the face, so ``A``
is updated in place too (same sparsity). Scenes whose relaxed rows are not implied by the
bounds (a small M, boxes off the table) fall back to the full big-M rows, built on first use.
Presolve stays off: Clarabel refuses in-place updates once it has dropped a row. The
path-safe problem has the same slots per (box, segment, axis), each written at both end knots
of the segment (the start's row allowed ``START_TOL`` of slack).

Screening. Before a solve, :class:`PositionScreen` propagates per-axis position intervals
(reach from the start, the table, the enforced faces, and at most ``dt * vel_max`` of travel
per step) forward and backward in time; an empty interval proves the candidate infeasible
without Clarabel. For the path-safe problem a face held on segment t holds at knots t and
t + 1 with the boxes pushed out, and a face the given start already breaks rejects at once.
It is a necessary condition only (a relaxation: per-axis input bounds instead of the norm
ball, and no terminal rest), so it never rejects a feasible candidate; what it rejects costs
microseconds instead of a Clarabel solve.

Compiled pieces (:mod:`coco_core.native`, with this module's numpy code as reference and
fallback): the screen of a dictionary's strategies and its clash table (``screen.c``), and
everything a condensed solve does before Clarabel (``pinned.c``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import NamedTuple

import clarabel
import numpy as np
import scipy.sparse as sp

from coco_core import native
from coco_core.solvers import CLARABEL_INFEASIBLE, CLARABEL_SOLVED, ClarabelSettings, Solution
from coco_core.status import ERROR, INFEASIBLE, OPTIMAL
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.problem import (
    FACE_AXIS,
    FACE_SIGN,
    N_FACES,
    START_TOL,
    Formulation,
    Scene,
    Structure,
    dynamics,
    face_table,
)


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


@dataclass(frozen=True)
class CondensedSettings(ClarabelSettings):
    """The condensed problem is better conditioned: tighter tolerances cost few extra
    iterations and keep optima close to those of a 1e-10 solve; equilibration does not pay."""

    tol: float = 1e-8
    tol_ktratio: float = 1e-7
    equilibrate: bool = False

    def make(self) -> clarabel.DefaultSettings:
        s = super().make()
        s.equilibrate_enable = self.equilibrate
        return s


class _Condensed:
    """The pinned problem of the quadratic cost over the inputs alone.

    The states are eliminated through the dynamics, ``x_k = F_k x0 + S_k u`` for knots
    k = 1..N, and with the binaries pinned every linear row bounds one state of one knot: the
    table and the velocity box, and each face row ``SIGN * p <= h + M y`` (enforced or relaxed)
    caps a knot's position on one axis. So the problem is 2 N inputs, a fixed Hessian, two
    bounds per knot state and N input cones, whatever the number of boxes: one Clarabel
    problem of fixed sparsity, of which only the bounds change per candidate (and the linear
    cost per scene). Rows: ``[zero: v_N (terminal rest)] [upper: p, v] [lower: p, v] [cones]``.
    """

    def __init__(self, config: FreeFlyerConfig, settings: clarabel.DefaultSettings):
        self.config = c = config
        self.path = config.collision == "path"
        n = c.n_steps
        A, B = dynamics(c)
        S, F = np.zeros((n, 4, 2 * n)), np.zeros((n, 4, 4))
        powers = [np.eye(4)]
        for _ in range(n):
            powers.append(A @ powers[-1])
        for k in range(1, n + 1):
            F[k - 1] = powers[k]
            for t in range(k):
                S[k - 1, :, 2 * t : 2 * t + 2] = powers[k - 1 - t] @ B
        self.S, self.F = S.reshape(4 * n, 2 * n), F.reshape(4 * n, 4)
        q = np.tile(np.asarray(c.q_diag, float), n)
        self.q_diag = np.asarray(c.q_diag, float)
        self.q_tile = q
        self.H = 2.0 * (self.S.T @ (q[:, None] * self.S) + np.diag(np.tile(np.asarray(c.r_diag, float), n)))
        self.Sq2 = 2.0 * self.S.T * q  # the linear cost: Sq2 @ (F x0 - xg per knot)
        pos = (4 * np.arange(n)[:, None] + np.arange(2)).ravel()  # (knot, axis) rows of S
        vel = pos + 2
        self.rest = c.terminal == "rest"
        zero = [self.S[4 * (n - 1) + 2 : 4 * n]] if self.rest else []
        self.n_zero = 2 if self.rest else 0
        Su = [self.S[pos], self.S[vel]]
        cones = []
        for t in range(n):
            blk = np.zeros((3, 2 * n))
            blk[1, 2 * t] = blk[2, 2 * t + 1] = -1.0
            cones.append(blk)
        A_all = np.vstack(zero + Su + [-m for m in Su] + cones)
        self.pos, self.vel = pos, vel
        z, m2 = self.n_zero, 2 * n
        self.up_p, self.up_v = slice(z, z + m2), slice(z + m2, z + 2 * m2)
        self.lo_p, self.lo_v = slice(z + 2 * m2, z + 3 * m2), slice(z + 3 * m2, z + 4 * m2)
        self.b = np.zeros(A_all.shape[0])
        self.b[z + 4 * m2 :] = np.tile([c.umax, 0.0, 0.0], n)
        self.b[self.up_p] = self.b[self.lo_p] = 1.0  # any data builds the solver; load() sets it
        self.b[self.up_v] = self.b[self.lo_v] = c.vel_max
        cone_t = ([clarabel.ZeroConeT(z)] if z else []) + [clarabel.NonnegativeConeT(4 * m2)]
        cone_t += [clarabel.SecondOrderConeT(3) for _ in range(n)]
        #: the problem's rows and cones, for other solvers measured against this one (bench)
        self.A_all, self.cones, self.cone_dims = A_all, cone_t, (z, 4 * m2, [3] * n)
        self.solver = clarabel.DefaultSolver(
            sp.triu(sp.csc_matrix(self.H)).tocsc(),
            np.zeros(2 * n),
            sp.csc_matrix(A_all),
            self.b,
            cone_t,
            settings,
        )
        self.p_max = np.asarray(c.pos_max, float)
        self.x0 = self.f_pos = None

    def load(self, scene: Scene) -> None:
        n = self.config.n_steps
        self.x0 = x0 = scene.x0
        self.f = f = self.F @ x0
        f4 = f.reshape(n, 4)
        dx = (f4 - scene.xg).ravel()  # F x0 - xg per knot
        self.f_pos = f4[:, :2]
        self.g = self.Sq2 @ dx
        d0 = x0 - scene.xg
        self.const = float(dx @ (self.q_tile * dx) + d0 @ (self.q_diag * d0))
        vmax, f_vel = self.config.vel_max, f4[:, 2:].ravel()
        self.b[self.up_v] = vmax - f_vel
        self.b[self.lo_v] = f_vel + vmax
        if self.rest:
            self.b[: self.n_zero] = -f[4 * n - 2 :]
        self.pending = True

    def solve(self, rhs: np.ndarray):
        """``rhs``: every face row's right-hand side ``h + M y``, (box, step, face). Returns
        Clarabel's solution, x, u; None when the start breaks a face enforced on segment 0."""
        cap = rhs.min(axis=0, initial=np.inf)  # (step, face): the tightest row per face
        if self.path:
            x0 = self.x0[FACE_AXIS]
            if np.any(FACE_SIGN * x0 > cap[0] + START_TOL):
                return None
            cap = np.minimum(cap, np.vstack([cap[1:], cap[-1:]]))  # knot k: segments k - 1, k
        b = self.b
        b[self.up_p] = (np.minimum(cap[:, 0::2], self.p_max) - self.f_pos).ravel()
        b[self.lo_p] = (self.f_pos + np.minimum(cap[:, 1::2], 0.0)).ravel()
        return self.run()

    def run(self):
        """Clarabel on the bounds now in ``b`` (see :meth:`solve`): solution, x, u, cost."""
        b = self.b
        if self.pending:
            self.solver.update(q=self.g, b=b)
            self.pending = False
        else:
            self.solver.update(b=b)
        sol = self.solver.solve()
        u = np.asarray(sol.x)
        x, cost = self.finish(u)
        return sol, x, u.reshape(-1, 2), cost

    def finish(self, u: np.ndarray) -> tuple[np.ndarray, float]:
        """The trajectory (n_knots, 4) and the cost of the loaded scene for inputs u (2 N,)."""
        x = np.empty((self.config.n_knots, 4))
        x[0] = self.x0
        x[1:].flat = self.S @ u + self.f
        return x, self.const + float(self.g @ u) + 0.5 * float(u @ (self.H @ u))


class ClassMasks(NamedTuple):
    """A dictionary's single-box strategies in the screen's terms (:meth:`PositionScreen.
    class_masks`): enforced upper (faces 0, 2) and lower (faces 1, 3) bounds per (axis, knot
    1..N, class), contiguous; the faces held on segment 0 (C, 4); the strategies' held faces
    (C, step, 4); and the compiled screen for them (None: numpy)."""

    up: np.ndarray
    low: np.ndarray
    seg0: np.ndarray
    held: np.ndarray
    native: native.ScreenKernel | None


class PositionScreen:
    """Interval propagation on positions: True when the enforced faces cannot all hold.

    Per axis and step t = 1..N the position lies in [lo_t, hi_t]: the reach from the start,
    cut by the table and the enforced faces. A path exists (in the relaxation) only if
    ``lo_u - hi_v <= |u - v| * dt * vel_max`` for all steps u, v: the whole check is one
    broadcast comparison. The start itself adds nothing: the reach already lies within
    ``p0 +- t * dt * vel_max``.
    """

    def __init__(self, config: FreeFlyerConfig, eps: float = 1e-6):
        self.config = config
        self.path = config.collision == "path"
        self.push = config.path_margin * np.array([-1.0, 1.0, -1.0, 1.0])
        t = np.arange(1, config.n_knots)
        # (N, N, 1): travel allowed between steps u and v, plus the tolerance
        self.travel = (np.abs(t[:, None] - t[None, :]) * config.dt * config.vel_max)[..., None]
        self.eps, self.slack = eps, self.travel + eps
        self.lo = self.hi = self.boxes = self.raw_boxes = self._breaks = None
        tdv = np.arange(config.n_knots)[:, None] * (config.dt * config.umax)
        self._dv = np.hstack([tdv, tdv, -tdv, -tdv])  # +- t dt umax per knot t and axis
        vmax, inf = config.vel_max, np.inf
        # columns [hi x, hi y, lo x, lo y]: the velocity and the table clip one side each
        self._v_lo, self._v_hi = np.array([-inf, -inf, -vmax, -vmax]), np.array([vmax, vmax, inf, inf])
        self._p_lo = np.r_[-inf, -inf, config.x_min[:2]]
        self._p_hi = np.r_[config.x_max[:2], inf, inf]
        self._half_dt = 0.5 * config.dt

    def load(self, scene: Scene) -> None:
        """Reach from x0 per axis (|u_axis| <= umax, |v| <= vel_max), clipped to the table: the
        extreme velocity after t steps is min(v0 + t dt umax, vel_max), and p moves by the mean
        of consecutive velocities times dt."""
        x0 = scene.x0
        v = x0[[2, 3, 2, 3]] + self._dv  # (knot, [v_hi x, y, v_lo x, y])
        np.minimum(np.maximum(v, self._v_lo, out=v), self._v_hi, out=v)
        reach = np.cumsum(self._half_dt * (v[:-1] + v[1:]), axis=0)  # (N, 4), steps 1..N
        reach += x0[[0, 1, 0, 1]]
        np.minimum(np.maximum(reach, self._p_lo, out=reach), self._p_hi, out=reach)
        self.hi, self.lo = reach[:, :2], reach[:, 2:]
        self.x0, self.raw_boxes, self._breaks = scene.x0[:2], scene.boxes, None
        self.boxes = (scene.boxes + self.push)[:, None, :]  # (box, 1, 4), pushed out (path-safe)

    def _per_knot(self, boxes: np.ndarray, held: np.ndarray):
        """The path-safe problem in the knot screen's terms: a face held on segment t holds at
        knots t and t + 1, the boxes pushed out. Returns boxes, held per knot 1..N, and per
        strategy whether the given start already breaks a face held on segment 0."""
        held_k = held.copy()
        held_k[..., :-1, :] |= held[..., 1:, :]
        b = boxes + self.push
        x0 = self.x0[FACE_AXIS]
        broken = held[..., 0, :] & (FACE_SIGN * x0 > FACE_SIGN * b + START_TOL)
        return b, held_k, broken.any(axis=-1)

    def infeasible(self, held: np.ndarray) -> bool:
        """One full candidate; ``held``: (box, step, 4) booleans, True = face enforced."""
        b = self.boxes
        if self.path:
            _, held, broken = self._per_knot(self.raw_boxes, held)
            if broken.any():
                return True
        hi = np.where(held[..., 0::2], b[..., 0::2], np.inf).min(axis=0, initial=np.inf)  # (N, 2)
        lo = np.where(held[..., 1::2], b[..., 1::2], -np.inf).max(axis=0, initial=-np.inf)
        np.minimum(hi, self.hi, out=hi)
        np.maximum(lo, self.lo, out=lo)
        return bool(np.any(lo[:, None, :] - hi[None, :, :] > self.slack))

    def _intervals(self, boxes: np.ndarray, held: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per single-box strategy (boxes (M, 4), held (M, step, 4)): lo, hi (M, N, 2), the
        reach cut by that box's enforced faces (empty where the start breaks one)."""
        broken = None
        if self.path:
            boxes, held, broken = self._per_knot(boxes, held)
        b = boxes[:, None, :]
        hi = np.minimum(np.where(held[..., 0::2], b[..., 0::2], np.inf), self.hi)
        lo = np.maximum(np.where(held[..., 1::2], b[..., 1::2], -np.inf), self.lo)
        if broken is not None and broken.any():
            lo[broken] = np.inf
        return lo, hi

    def rejects(self, boxes: np.ndarray, held: np.ndarray) -> np.ndarray:
        """Single-box strategies, M at once: boxes (M, 4), held (M, step, 4) -> (M,) booleans."""
        lo, hi = self._intervals(boxes, held)
        # (axis, N, M) contiguous, so the pairwise comparison runs along M
        hi, lo = np.ascontiguousarray(hi.transpose(2, 1, 0)), np.ascontiguousarray(lo.transpose(2, 1, 0))
        gap = lo[:, :, None, :] - hi[:, None, :, :]  # (2, N, N, M)
        return (gap > self.slack[None]).reshape(-1, len(boxes)).any(axis=0)

    def group_masks(self, pins: np.ndarray) -> ClassMasks:
        """:meth:`class_masks` of a dictionary's pins (0: face enforced): the screen hook of
        :class:`coco_core.online.candidates.GroupScreen`."""
        return self.class_masks(pins == 0)

    def class_masks(self, held: np.ndarray, use_native: bool = True) -> ClassMasks:
        """A dictionary's single-box strategies (held (C, step, 4)) in the screen's terms, once,
        for :meth:`rejects_classes` and :meth:`clash_classes`; ``use_native``: with the
        compiled screen (:mod:`coco_core.native`) when it is available."""
        held = np.asarray(held, bool)
        seg0 = held[:, 0, :].copy()
        knot = held
        if self.path:  # a face held on segment t holds at knots t and t + 1
            knot = held.copy()
            knot[:, :-1, :] |= held[:, 1:, :]
        up = np.ascontiguousarray(knot[..., 0::2].transpose(2, 1, 0))
        low = np.ascontiguousarray(knot[..., 1::2].transpose(2, 1, 0))
        kernel = None
        if use_native and held.shape[1] <= 32:
            kernel = native.screen_kernel(up, low, seg0, self.slack[..., 0], self.travel[..., 0], self.eps)
        return ClassMasks(up, low, seg0, held, kernel)

    def _native_scene(self, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The boxes as the screen sees them and, path-safe, the faces the start breaks; for
        the loaded scene's boxes, computed once per scene."""
        if not self.path:
            return boxes, None
        if boxes is self.raw_boxes and self._breaks is not None:
            return self._breaks
        b = boxes + self.push
        out = b, FACE_SIGN * self.x0[FACE_AXIS] > FACE_SIGN * b + START_TOL
        if boxes is self.raw_boxes:
            self._breaks = out
        return out

    def proves_infeasible(self) -> bool:
        """True when no strategy at all can hold for the loaded scene: path-safe, the start
        breaks every face of some box, and every strategy holds at least one face of each box
        on segment 0 (the formulation's "one face per box and step" rows). A proof about the
        MICP, not about the candidates tried."""
        if not self.path:
            return False
        return bool(self._native_scene(self.raw_boxes)[1].all(axis=1).any())

    def rejects_classes(
        self, boxes: np.ndarray, masks: ClassMasks, rows: np.ndarray, cls: np.ndarray
    ) -> np.ndarray:
        """:meth:`rejects` for the strategies (box rows[i], class cls[i]) of a dictionary whose
        :meth:`class_masks` are ``masks``; boxes (n_obs, 4). The same arithmetic, laid out as
        (axis, knot, strategy) from the start (compiled when ``masks.native`` is set)."""
        if masks.native is not None:
            b, breaks = self._native_scene(boxes)
            return masks.native.rejects(self.lo, self.hi, b, breaks, rows, cls)
        up, low, seg0 = masks.up, masks.low, masks.seg0
        b = boxes + self.push if self.path else boxes
        bt = b.T.take(rows, axis=1)[:, None, :]  # (face, 1, strategy)
        # np.take keeps (axis, knot, strategy) in C order (fancy indexing on the last axis would
        # lay the result out strategy-first, and the (2, N, N, M) gap below would run strided)
        hi = np.where(up.take(cls, axis=2), bt[0::2], np.inf)
        lo = np.where(low.take(cls, axis=2), bt[1::2], -np.inf)
        np.minimum(hi, self.hi.T[:, :, None], out=hi)
        np.maximum(lo, self.lo.T[:, :, None], out=lo)
        if self.path:  # the given start already breaks a face held on segment 0
            breaks = FACE_SIGN * self.x0[FACE_AXIS] > FACE_SIGN * b + START_TOL  # (box, face)
            broken = (seg0[cls] & breaks[rows]).any(axis=-1)
            if broken.any():
                lo[:, :, broken] = np.inf
        gap = lo[:, :, None, :] - hi[:, None, :, :]  # (2, N, N, M)
        return (gap > self.slack[None]).reshape(-1, len(rows)).any(axis=0)

    def clash_classes(
        self, boxes: np.ndarray, masks: ClassMasks, order: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The pairwise screen of each obstacle's classes ``order`` (n_obs, k): clash
        (n_obs, k, n_obs, k), True where two obstacles' choices cannot hold together (False
        within one obstacle), and alone (n_obs, k), True where a choice fails by itself.
        :meth:`closure` and :meth:`conflicts` on the gathered strategies (compiled when
        ``masks.native`` is set)."""
        n_obs, k = order.shape
        if masks.native is not None:
            b, breaks = self._native_scene(boxes)
            rows = np.repeat(np.arange(n_obs), k)
            clash, alone = masks.native.clash(self.lo, self.hi, b, breaks, rows, order.ravel(), k)
            return clash.reshape(n_obs, k, n_obs, k), alone.reshape(n_obs, k)
        lo, hi = self.closure(np.repeat(boxes, k, axis=0), masks.held[order.ravel()])
        clash = self.conflicts(lo, hi).reshape(n_obs, k, n_obs, k)
        same = np.arange(n_obs)
        alone = clash[same, :, same, :].diagonal(axis1=1, axis2=2).copy()
        clash[same, :, same, :] = False
        return clash, alone

    def closure(self, boxes: np.ndarray, held: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Single-box strategies' intervals closed under travel: boxes (M, 4), held (M, step, 4)
        -> lo, hi (M, N, 2) with ``hi_t = min_v hi_v + |t - v| dt vel_max`` (lo alike).

        Closed intervals make the screen pairwise: a combination fails it exactly when some
        strategy's own lo exceeds its own hi, or one strategy's lo exceeds another's hi at some
        step (the pair (u, v) behind a gap lo_u - hi_v is then met at t = u). So which
        combinations pass is decided by an (M, M) table, see :meth:`conflicts`.
        """
        lo, hi = self._intervals(boxes, held)
        travel = self.travel[None]  # (1, N, N, 1)
        return (lo[:, None] - travel).max(axis=2), (hi[:, None] + travel).min(axis=2)

    def conflicts(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """(M, M) booleans from :meth:`closure`'s output: True where strategies i and j (of two
        different boxes) cannot hold together; the diagonal says whether i fails alone."""
        m = len(lo)
        gap = lo.reshape(m, 1, -1) > hi.reshape(1, m, -1) + self.eps
        clash = gap.any(axis=2)
        return clash | clash.T


class PinnedProblem:
    """Pinned solves for scenes with a fixed number of boxes.

    ``load(scene)`` once per scene, then ``solve(y)`` per candidate assignment y (any array with
    n_obstacles * n_steps * 4 entries, 1 = relaxed face).
    """

    def __init__(
        self,
        config: FreeFlyerConfig,
        n_obstacles: int,
        settings: ClarabelSettings = ClarabelSettings(),
        screen: bool = True,
        condensed: bool = True,
        condensed_settings: ClarabelSettings = CondensedSettings(),
        native_prepare: bool = True,
    ):
        self.config = config
        self.structure = s = Structure(config, n_obstacles)
        self._settings = settings.make()
        self.path = config.collision == "path"
        n, ends = config.n_steps, (2 if self.path else 1)
        n_slots = n_obstacles * n * ends * 2  # (box, step, [end,] axis)
        if self.path:  # segment t: knots t and t + 1
            knots = np.stack([s.layout.x[:-1, :2], s.layout.x[1:, :2]], axis=1)  # (N, end, axis)
            cols = np.broadcast_to(knots, (n_obstacles, n, 2, 2)).ravel()
        else:
            cols = np.broadcast_to(s.layout.x[1:, :2], (n_obstacles, n, 2)).ravel()
        # the start's rows (path-safe: end 0 of segment 0) may lie START_TOL inside
        self._start_slack = np.zeros(n_slots)
        if self.path:
            self._start_slack.reshape(n_obstacles, n, 2, 2)[:, 0, 0, :] = START_TOL
        rows = np.arange(n_slots)
        slots = sp.csr_matrix((np.ones(n_slots), (rows, cols)), shape=(n_slots, s.layout.n_z))
        self._compact = _Conic(s, slots, self._settings)
        self._sign_at = self._compact.data_index(rows + self._compact.face.start, cols)
        self._sign = np.ones(n_slots)
        self._full: _Conic | None = None
        # Largest SIGN * p on the table per face: a relaxed row reaching it is implied by bounds.
        p_lo, p_hi = config.x_min[:2], config.x_max[:2]
        self._reach = np.where(FACE_SIGN > 0, p_hi[FACE_AXIS], -p_lo[FACE_AXIS])
        self._scene: Scene | None = None
        self._form: Formulation | None = None
        self.compact = True
        self.screen = PositionScreen(config) if screen else None
        #: the quadratic cost's problem over the inputs alone (see _Condensed); None: the
        #: conic forms above solve (the norm cost, or condensed=False: the reference)
        self._cond = (
            _Condensed(config, condensed_settings.make())
            if condensed and config.cost == "quadratic"
            else None
        )
        #: the compiled steps before the condensed solve (coco_core.native); None: numpy
        self._prepare = None
        if self._cond is not None and native_prepare and config.n_steps <= 64:
            self._prepare = native.entry("coco_pinned_prepare")
        self._prepare_args: dict | None = None  # built on the first load
        #: the compiled scene load (coco_core.native: the face table, the condensed problem's
        #: free response and bounds, the screen's reach); None: numpy
        self._load_native = None
        if self._prepare is not None and self.screen is not None:
            self._load_native = native.entry("coco_pinned_load")

    @property
    def n_obstacles(self) -> int:
        return self.structure.n_obstacles

    def load(self, scene: Scene) -> None:
        """Set the scene: everything but the pinned faces is updated here, once.

        The condensed problem needs only the boxes' face offsets (:func:`face_table`, the
        arrays :class:`Formulation` spreads over the steps) and the start and goal, so no
        Formulation is built for it; :attr:`form` builds one on first use. The conic forms
        read the Formulation's vectors."""
        if scene.n_obstacles != self.n_obstacles:
            raise ValueError("structure was built for another config or number of boxes")
        if scene.config is not self.config and scene.config != self.config:
            scene.check(self.config)  # as Formulation does
        self._scene, self._form = scene, None
        if self._load_native is not None:
            return self._native_scene_load(scene)
        h, m = face_table(self.config, scene.boxes)  # (box, face)
        self._h, self._m = h[:, None, :], m[:, None, :]  # (box, 1, face): any step
        self.compact = bool(np.all(h + m >= self._reach - 1e-9))  # rounding of h + (reach - h)
        if self._cond is not None:
            self._cond.load(scene)
        else:
            if not self.compact and self._full is None:
                self._full = _Conic(self.structure, self.structure.G, self._settings)
            (self._compact if self.compact else self._full).load(self.form)
        if self.screen is not None:
            self.screen.load(scene)
        if self._prepare is not None:
            if self._prepare_args is None:
                self._native_setup()
            self._native_load(h, m)

    def _native_setup(self) -> None:
        """The compiled preparation's arguments (see coco_core/native/pinned.c): the per-scene
        arrays live in one buffer written at :meth:`load`, so every pointer is taken once."""
        c, cond, scr, n = self.config, self._cond, self.screen, self.n_obstacles
        sizes = {"h": (n, 4), "m": (n, 4), "x0": (2,), "box": (n, 4), "lo": (c.n_steps, 2)}
        sizes |= {"hi": (c.n_steps, 2), "f_pos": (c.n_steps, 2)}
        self._buf = np.zeros(sum(int(np.prod(v)) for v in sizes.values()))
        self._views, at = {}, 0
        for name, shape in sizes.items():
            size = int(np.prod(shape))
            self._views[name] = self._buf[at : at + size].reshape(shape)
            at += size
        ptr = {k: v.ctypes.data for k, v in self._views.items()}
        b, z, n2 = cond.b, cond.up_p.start, 2 * c.n_steps
        if not b.flags.c_contiguous or cond.lo_p.start != z + 2 * n2:
            raise RuntimeError("the condensed problem's rows are not laid out as pinned.c reads them")
        # kept alive with the pointers: the buffer, and the persistent arrays pointed into
        self._keep = (self._buf, b, cond.p_max, None if scr is None else scr.slack)
        bounds = (
            cond.p_max.ctypes.data,
            ptr["f_pos"],
            b.ctypes.data + 8 * z,
            b.ctypes.data + 8 * (z + 2 * n2),
        )
        none = (None, None, None, None)
        shown = none if scr is None else (ptr["box"], ptr["lo"], ptr["hi"], scr.slack.ctypes.data)
        self._prepare_args = {}
        for compact in (False, True):
            tail = (ptr["h"], ptr["m"], int(compact), int(self.path), START_TOL, _FACE_SIGN.ctypes.data)
            tail += (_FACE_AXIS.ctypes.data, ptr["x0"])
            # (without the screen: the candidate was screened; with it)
            self._prepare_args[compact] = (tail + none + bounds, tail + shown + bounds)
        if self._load_native is not None:
            self._native_load_setup()

    def _native_scene_load(self, scene: Scene) -> None:
        """:meth:`load` compiled (coco_core/native/pinned.c): everything in one call but the
        linear cost and the constant, whose OpenBLAS products stay numpy's (the same numbers)."""
        if self._prepare_args is None:
            self._native_setup()
        cond, scr, boxes, x0 = self._cond, self.screen, scene.boxes, scene.x0
        boxes = (
            boxes
            if boxes.flags.c_contiguous and boxes.dtype == np.float64
            else np.ascontiguousarray(boxes, float)
        )
        x0, xg = (np.ascontiguousarray(a, np.float64) for a in (x0, scene.xg))
        n, steps = self.n_obstacles, self.config.n_steps
        args = (boxes.ctypes.data, x0.ctypes.data, xg.ctypes.data)
        self.compact = bool(self._load_native(n, steps, *args, *self._load_args))
        cond.x0 = x0
        cond.g = cond.Sq2 @ cond.dx
        d0, qd0 = cond.d0q[:4], cond.d0q[4:]
        cond.const = float(cond.dx @ cond.qdx + d0 @ qd0)
        cond.pending = True
        scr.x0, scr.raw_boxes, scr._breaks = x0[:2], boxes, None

    def _native_load_setup(self) -> None:
        """The compiled scene load's arguments: its constants in one array, the persistent
        arrays it writes (the condensed problem's f, dx, q dx, d0 and its bounds; the screen's
        reach and boxes, as views of the preparation's buffer), every pointer taken once."""
        c, cond, scr, v = self.config, self._cond, self.screen, self._views
        n2 = 2 * c.n_steps
        tight = c.big_m == "tight"
        p_far = [c.pos_max[0], 0.0, c.pos_max[1], 0.0]
        consts = [*_FACE_SIGN, *p_far, c.path_margin, float(tight), 0.0 if tight else float(c.big_m)]
        consts += [*self._reach, *scr.push, *scr._v_lo, *scr._v_hi, *scr._p_lo, *scr._p_hi]
        consts += [scr._half_dt, float(c.vel_max), float(cond.rest), *cond.q_diag, *cond.q_tile]
        self._load_consts = np.array(consts, np.float64)
        self._load_F = np.ascontiguousarray(cond.F, np.float64)
        self._load_dv = np.ascontiguousarray(scr._dv, np.float64)
        if self._load_F.shape != (2 * n2, 4) or self._load_dv.shape != (c.n_steps + 1, 4):
            raise RuntimeError("the condensed problem's dynamics are not laid out as pinned.c reads them")
        cond.f, cond.dx, cond.qdx, cond.d0q = (np.zeros(k) for k in (2 * n2, 2 * n2, 2 * n2, 8))
        cond.f_pos = v["f_pos"]
        self._h, self._m = v["h"][:, None, :], v["m"][:, None, :]
        scr.hi, scr.lo, scr.boxes = v["hi"], v["lo"], v["box"][:, None, :]
        z = cond.n_zero
        arrays = (self._load_consts, self._load_F, self._load_dv, v["h"], v["m"], cond.f, cond.dx, cond.qdx)
        self._load_args = (*(a.ctypes.data for a in arrays), cond.d0q.ctypes.data, cond.b.ctypes.data)
        self._load_args += (cond.up_v.start, cond.lo_v.start)
        self._load_args += tuple(v[k].ctypes.data for k in ("f_pos", "x0", "box", "lo", "hi"))
        self._keep += (self._load_consts, self._load_F, self._load_dv, cond.f, cond.dx, cond.qdx, cond.d0q)
        if cond.up_v.start != z + n2 or cond.lo_v.start != z + 3 * n2 or not cond.b.flags.c_contiguous:
            raise RuntimeError("the condensed problem's rows are not laid out as pinned.c reads them")

    def _native_load(self, h: np.ndarray, m: np.ndarray) -> None:
        v, cond, scr = self._views, self._cond, self.screen
        v["h"][:], v["m"][:], v["x0"][:], v["f_pos"][:] = h, m, cond.x0[:2], cond.f_pos
        if scr is not None:
            v["box"][:], v["lo"][:], v["hi"][:] = scr.boxes[:, 0, :], scr.lo, scr.hi

    @property
    def form(self) -> Formulation | None:
        """The loaded scene's :class:`Formulation` (None before :meth:`load`), built once."""
        if self._form is None and self._scene is not None:
            self._form = Formulation(self.config, self._scene, self.structure)
        return self._form

    def solve(self, y, scene: Scene | None = None, screened: bool = False) -> Solution:
        """Solve with the binaries pinned to y; statuses: optimal, infeasible or error.

        ``screened``: y already passed the position screen (the online solver's pairwise
        stream), so it is not screened again."""
        if scene is not None:
            self.load(scene)
        if self._scene is None:
            raise RuntimeError("load(scene) before solve(y)")
        y = np.asarray(y, dtype=float).ravel()
        if y.size != self.structure.n_binaries:
            raise ValueError(f"y must have {self.structure.n_binaries} entries, got {y.size}")
        t0 = time.perf_counter()
        if self._prepare is not None:
            y = np.ascontiguousarray(y)
            args = self._prepare_args[self.compact][self.screen is not None and not screened]
            code = self._prepare(self.n_obstacles, self.config.n_steps, y.ctypes.data, *args)
            if code < 4:
                return self._condensed_after(code, y.reshape(-1, self.config.n_steps, N_FACES), t0)
        y = y.reshape(-1, self.config.n_steps, N_FACES)
        held = y < 0.5  # enforced faces
        if self.screen is not None and not screened and self.screen.infeasible(held):
            return _screened(_SCREENED[1], t0)
        if self._cond is not None:
            return self._solve_condensed(held, y, t0)
        f = self.form
        sol = (
            self._solve_compact(held, f)
            if self.compact
            else self._full.solve(self.structure.face_rhs(f.h, f.m, y.ravel()))
        )
        if sol is None:
            return _screened(_SCREENED[2], t0)
        elapsed = time.perf_counter() - t0
        info = {"iterations": int(sol.iterations), "clarabel_status": str(sol.status)}
        if sol.status in CLARABEL_SOLVED:
            z = np.asarray(sol.x)
            x, u = f.layout.split(z)
            return Solution(OPTIMAL, f.cost(z), x, u, y, elapsed, info=info)
        status = INFEASIBLE if sol.status in CLARABEL_INFEASIBLE else ERROR
        return Solution(status, solve_time=elapsed, info=info)

    def _solve_condensed(self, held: np.ndarray, y: np.ndarray, t0: float) -> Solution:
        """``held``, ``y``: (box, step, face)."""
        if self.compact and np.any(held[..., 0::2] & held[..., 1::2]):
            return _screened(_SCREENED[2], t0)
        out = self._cond.solve(self._h + self._m * y)  # h + M y per (box, step, face)
        if out is None:
            return _screened(_SCREENED[3], t0)
        return self._condensed_solution(out, y, t0)

    def _condensed_after(self, code: int, y: np.ndarray, t0: float) -> Solution:
        """After the compiled preparation: its verdict, or the solve on the bounds it wrote."""
        if code:
            return _screened(_SCREENED[code], t0)
        return self._condensed_solution(self._cond.run(), y, t0)

    def _condensed_solution(self, out: tuple, y: np.ndarray, t0: float) -> Solution:
        sol, x, u, cost = out
        elapsed = time.perf_counter() - t0
        info = {"iterations": int(sol.iterations), "clarabel_status": str(sol.status)}
        if sol.status in CLARABEL_SOLVED:
            return Solution(OPTIMAL, cost, x, u, y, elapsed, info=info)
        status = INFEASIBLE if sol.status in CLARABEL_INFEASIBLE else ERROR
        return Solution(status, solve_time=elapsed, info=info)

    def _solve_compact(self, held: np.ndarray, f: Formulation):
        """One row per (box, step, axis); None when both faces of an axis are enforced."""
        held = held.reshape(-1, 2, 2)  # (box * step, axis, face of that axis)
        first, second = held[..., 0], held[..., 1]
        if np.any(first & second):
            return None
        h, m = f.h_bin.reshape(-1, 2, 2), f.m_bin.reshape(-1, 2, 2)
        face_b = np.where(first, h[..., 0], np.where(second, h[..., 1], h[..., 0] + m[..., 0]))
        sign = np.where(second, -1.0, 1.0)
        if self.path:  # (box * segment, axis) -> (box * segment, end, axis)
            face_b = np.repeat(face_b[:, None, :], 2, axis=1)
            sign = np.repeat(sign[:, None, :], 2, axis=1)
        face_b, sign = face_b.ravel() + self._start_slack, sign.ravel()
        flip = np.flatnonzero(sign != self._sign)
        if not flip.size:
            return self._compact.solve(face_b)
        self._sign = sign
        return self._compact.solve(face_b, A=(self._sign_at[flip], sign[flip]))


_FACE_SIGN = np.ascontiguousarray(FACE_SIGN, np.float64)
_FACE_AXIS = np.ascontiguousarray(FACE_AXIS, np.int64)
#: why a candidate is rejected without a solve; the keys are coco_core/native/pinned.c's codes
_SCREENED = {
    1: "position intervals",
    2: "opposite faces enforced",
    3: "the start breaks a face enforced on segment 0",
}


def _screened(reason: str, t0: float) -> Solution:
    """Infeasible without a solve; ``info["screened"]`` says why."""
    return Solution(INFEASIBLE, solve_time=time.perf_counter() - t0, info={"screened": reason})
