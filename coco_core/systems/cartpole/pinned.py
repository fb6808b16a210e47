"""The cart-pole's pinned problem, condensed to a QP in the cart forces alone.

With the contact modes y pinned, every wall force is determined by the state: a wall that
penetrates and pushes (both bits 1) applies f = κδ + νδ̇, every other wall force is 0 (the
big-M rows force it: f >= 0, f <= f_max y_pen and f <= f_max y_push, and κδ + νδ̇ <= f <=
κδ + νδ̇ when both bits are 1). Of each step's and wall's eight rows only two then bind anything the
state box does not already bound (the big-M values are the exact bounds over the box):
penetration δ >= 0 (bit 1) or δ <= 0 (bit 0), and pushing κδ + νδ̇ >= 0 or <= 0. So each step is
affine, x_{t+1} = M_t x_t + Bd[:, 0] uc_t + c_t, every knot is affine in the cart forces,
x_t = L_t uc + h_t, and the pinned problem is exactly the QP

    min  q sum_t |x_t - xg|^2 + r |uc|^2
    s.t. |x_t| <= box (knots 1..N), |uc_t| <= uc_max, the two sign rows of each wall at
         knots 1..N-1,

with step 0's sign rows (and knot 0's box) checked on x0 directly. Most of those rows hold for
every cart force within its bounds (sum_k |a_k| uc_max <= b): such a row is implied by the
bounds and left out, which changes neither the feasible set nor the optimum, and the interior
point's work grows with the rows it carries. The rows kept fill the first of K dense slots,
K the smallest of a few sizes that holds them (:func:`pool_sizes`), the rest 0 <= 1; one
Clarabel problem of fixed sparsity per size, built once, serves every candidate, its data
overwritten in place (``solver.update``). The point returned is the full standard form's z
(states, cart and wall forces), rebuilt by simulating the cart forces, so the verifier and the
cost read it as they read any other.

The condensing runs compiled (``coco_core/native/cartpole.c``) with
:meth:`CondensedPinned.condense_reference` and :meth:`CondensedPinned.expand_reference` as the
numpy reference and fallback: the same float operations in the same order, so the two build
bit-identical arrays.
"""

from __future__ import annotations

import time

import clarabel
import numpy as np
import scipy.sparse as sp

from coco_core import native
from coco_core.generic.pinned import PinnedResult
from coco_core.solvers import CLARABEL_INFEASIBLE, CLARABEL_SOLVED, ClarabelSettings

#: step 0's sign rows and knot 0's box may be broken by this much (the start is data)
START_TOL = 1e-9
#: a row is left out when every cart force within its bounds satisfies it by this much
MARGIN = 1e-9
_STATE = ("cart position", "pole angle", "cart velocity", "angular velocity")
_WALLS = ("left", "right")


class CondensedPinned:
    """``load(theta)`` once per problem, then ``solve(y)`` per candidate, as
    :class:`coco_core.generic.pinned.PinnedProblem` does on the full standard form (the same
    problem; the returned z is in the standard form's layout). ``certify`` runs the system's
    reach screen first, as PinnedProblem does; ``use_native=False`` takes the numpy path."""

    def __init__(
        self,
        system,
        settings: ClarabelSettings = ClarabelSettings(),
        certify: bool = True,
        use_native: bool = True,
    ):
        self.system, self.certify = system, certify
        c = self.config = system.config
        n = self.n = c.n_steps
        self.n_z = system.form.n_z
        A, B = c.continuous()
        kap, nu, ell, d = c.stiffness, c.damping, c.pole_length, c.wall_distance
        w, w0 = [], []
        for s in (-1.0, 1.0):  # left, right: δ = w x - d, κδ + νδ̇ = w x - κd (the form's rows)
            w += [[s, -s * ell, 0.0, 0.0], [kap * s, kap * (-s * ell), nu * s, nu * (-s * ell)]]
            w0 += [d, kap * d]
        # one buffer of the model's constants, in the compiled code's layout; views on it
        head = [np.eye(4) + c.dt * A, c.dt * B, np.array(w), np.array(w0), c.box]
        self._model = np.concatenate([np.ravel(a) for a in head]).astype(np.float64)
        self.uc_max, self.q_w, self.r_w = float(c.uc_max), float(c.q), float(c.r)
        self.n_rows = 12 * n - 4  # the rows beyond the cart-force bounds: box up, box down, signs
        self.sizes = pool_sizes(self.n_rows)
        self._model = np.r_[self._model, self.uc_max, self.q_w, self.r_w, START_TOL, MARGIN, len(self.sizes)]
        self._model = np.r_[self._model, self.sizes].astype(np.float64)
        self.Ad, self.Bd = self._model[:16].reshape(4, 4), self._model[16:28].reshape(4, 3)
        self.w, self.w0, self.box = self._model[28:44].reshape(4, 4), self._model[44:48], self._model[48:52]
        # one Clarabel problem per pool size K: rows [uc <= uc_max, -uc <= uc_max, K dense slots]
        iu = [(a, col) for col in range(n) for a in range(col + 1)]
        self._p_at = tuple(np.array(iu).T)  # P's upper triangle in CSC order
        P0 = sp.csc_matrix((np.ones(len(iu)), self._p_at), shape=(n, n))
        self.solvers = []
        for K in self.sizes:
            rows = [r for k in range(n) for r in (k, n + k, *range(2 * n, 2 * n + K))]
            cols = [k for k in range(n) for _ in range(K + 2)]
            A0 = sp.csc_matrix((np.ones(len(rows)), (rows, cols)), shape=(2 * n + K, n))
            for M in (A0, P0):
                M.sort_indices()
                if M.nnz != len(M.data):
                    raise AssertionError("condensed pattern: duplicate entries")
            cones = [clarabel.NonnegativeConeT(2 * n + K)]
            self.solvers.append(
                clarabel.DefaultSolver(P0, np.zeros(n), A0, np.ones(2 * n + K), cones, settings.make())
            )
        # work arrays and outputs, views on one buffer in the compiled code's layout
        k_max, R = self.sizes[-1], self.n_rows
        sizes = ((n + 1) * 4 * n, (n + 1) * 4, P0.nnz, n, R * n, R, n * (k_max + 2), 2 * n + k_max)
        self._work = np.zeros(sum(sizes))
        parts = np.split(self._work, np.cumsum(sizes)[:-1])
        self.L, self.h = parts[0].reshape(n + 1, 4, n), parts[1].reshape(n + 1, 4)
        self.Pd, self.qv = parts[2], parts[3]
        self.rows, self.rhs = parts[4].reshape(R, n), parts[5]
        self.Aq, self.b = parts[6], parts[7]
        self.info = np.zeros(2, np.int32)  # [rows kept, the pool index]
        self._theta = np.zeros(8)  # [x0, xg]
        self.x0, self.xg = self._theta[:4], self._theta[4:]
        self._condense = native.entry("coco_cartpole_condense") if use_native else None
        self._expand = native.entry("coco_cartpole_expand") if use_native else None
        ptr = (self._theta, self._model, self._work, self.info)
        self._ptr = tuple(a.ctypes.data for a in ptr)
        self.theta = None

    def load(self, theta) -> None:
        """Set θ (the start and the goal)."""
        self.theta = theta
        x0, xg = np.asarray(theta["x0"], np.float64), np.asarray(theta["xg"], np.float64)
        if x0.shape != (4,) or xg.shape != (4,):
            raise ValueError("theta's x0 and xg must have 4 entries each")
        self.x0[:], self.xg[:] = x0, xg

    def solve(self, y: np.ndarray) -> PinnedResult:
        """The pinned problem's optimum for binaries y (0/1, 4 N entries)."""
        if self.theta is None:
            raise RuntimeError("load(theta) before solve(y)")
        t0 = time.perf_counter()
        y = np.asarray(y).ravel()
        if y.size != 4 * self.n:
            raise ValueError(f"y must have {4 * self.n} entries, got {y.size}")
        if self.certify:
            why = self.system.certify_infeasible(self.theta, y)
            if why is not None:
                return PinnedResult("infeasible", solve_time=time.perf_counter() - t0, info={"screened": why})
        yb = np.ascontiguousarray(y > 0.5, np.int8)
        code = self.condense(yb)
        if code >= 0:
            return PinnedResult(
                "infeasible", solve_time=time.perf_counter() - t0, info={"screened": self.reason(code)}
            )
        kept, j = self.info.tolist()
        K = self.sizes[j]
        solver = self.solvers[j]
        # lists: Clarabel reads a list of floats faster than a numpy array
        A, b = self.Aq[: self.n * (K + 2)].tolist(), self.b[: 2 * self.n + K].tolist()
        solver.update(P=self.Pd.tolist(), q=self.qv.tolist(), A=A, b=b)
        sol = solver.solve()
        info = {"clarabel_status": str(sol.status), "rows": kept}
        if sol.status in CLARABEL_SOLVED:
            z, cost = self.expand(yb, np.asarray(sol.x, np.float64))
            return PinnedResult("optimal", cost, z, time.perf_counter() - t0, int(sol.iterations), info)
        status = "infeasible" if sol.status in CLARABEL_INFEASIBLE else "error"
        return PinnedResult(
            status, solve_time=time.perf_counter() - t0, iterations=int(sol.iterations), info=info
        )

    # ---- the condensing: compiled, or the numpy reference
    def condense(self, y: np.ndarray) -> int:
        """Fill L, h, the rows and the QP's arrays (Pd, qv, Aq, b; info: the rows kept and
        the pool index) for int8 binaries y; -1, or the code of the start's row that y's modes
        break (:meth:`reason`)."""
        if self._condense is None:
            return self.condense_reference(y)
        theta, model, work, info = self._ptr
        code = self._condense(self.n, theta, y.ctypes.data, model, work, info)
        if code < -1:  # nothing was written: the arrays hold an earlier candidate's QP
            raise RuntimeError(f"coco_cartpole_condense refused N = {self.n} steps (code {code})")
        return code

    def expand(self, y: np.ndarray, uc: np.ndarray) -> tuple[np.ndarray, float]:
        """The full z (a new array) and its cost for int8 binaries y and cart forces uc."""
        if self._expand is None:
            return self.expand_reference(y, uc)
        z = np.empty(self.n_z)
        uc = np.ascontiguousarray(uc, np.float64)
        theta, model, _, _ = self._ptr
        cost = self._expand(self.n, theta, y.ctypes.data, uc.ctypes.data, model, z.ctypes.data)
        return z, float(cost)

    def condense_reference(self, y: np.ndarray) -> int:
        """The numpy path of :meth:`condense`: the compiled code's operations, in its order."""
        n, x0, xg, w, w0, Ad, Bd = self.n, self.x0, self.xg, self.w, self.w0, self.Ad, self.Bd
        y = np.asarray(y).reshape(n, 4) != 0
        for k in range(4):
            v = w[k, 0] * x0[0] + w[k, 1] * x0[1] + w[k, 2] * x0[2] + w[k, 3] * x0[3] - w0[k]
            if (-v if y[0, k] else v) > START_TOL:
                return k
        for i in range(4):
            if abs(x0[i]) - self.box[i] > START_TOL:
                return 4 + i
        L, h = self.L, self.h
        L[:] = 0.0
        h[0] = x0
        for t in range(n):
            M, c = Ad.copy(), np.zeros(4)
            for j in range(2):
                if y[t, 2 * j] and y[t, 2 * j + 1]:
                    M = M + Bd[:, 1 + j, None] * w[2 * j + 1][None, :]
                    c = c - Bd[:, 1 + j] * w0[2 * j + 1]
            Lt = L[t]
            L[t + 1, :, :t] = (
                M[:, 0, None] * Lt[0, None, :t]
                + M[:, 1, None] * Lt[1, None, :t]
                + M[:, 2, None] * Lt[2, None, :t]
                + M[:, 3, None] * Lt[3, None, :t]
            )
            L[t + 1, :, t] = Bd[:, 0]
            h[t + 1] = M[:, 0] * h[t, 0] + M[:, 1] * h[t, 1] + M[:, 2] * h[t, 2] + M[:, 3] * h[t, 3] + c
        H, g = np.zeros((n, n)), np.zeros(n)
        e = h - xg
        for t in range(1, n + 1):
            for i in range(4):
                H[:t, :t] = H[:t, :t] + L[t, i, :t, None] * L[t, i, None, :t]
                g[:t] = g[:t] + L[t, i, :t] * e[t, i]
        V = self.q_w * H
        V[np.diag_indices(n)] = V[np.diag_indices(n)] + self.r_w
        self.Pd[:] = (2.0 * V)[self._p_at]
        self.qv[:] = 2.0 * (self.q_w * g)
        R, rows, rhs = self.n_rows, self.rows, self.rhs
        rows[:] = 0.0
        for side in range(2):
            for t in range(1, n + 1):
                at = side * 4 * n + 4 * (t - 1)
                rows[at : at + 4, :t] = -L[t, :, :t] if side else L[t, :, :t]
                rhs[at : at + 4] = self.box + h[t] if side else self.box - h[t]
        for t in range(1, n):
            for k in range(4):
                at = 8 * n + 4 * (t - 1) + k
                v = (
                    w[k, 0] * L[t, 0, :t]
                    + w[k, 1] * L[t, 1, :t]
                    + w[k, 2] * L[t, 2, :t]
                    + w[k, 3] * L[t, 3, :t]
                )
                vb = w0[k] - (w[k, 0] * h[t, 0] + w[k, 1] * h[t, 1] + w[k, 2] * h[t, 2] + w[k, 3] * h[t, 3])
                rows[at, :t] = -v if y[t, k] else v
                rhs[at] = -vb if y[t, k] else vb
        total = np.zeros(R)
        for k in range(n):
            total = total + np.abs(rows[:, k])
        keep = np.flatnonzero(total * self.uc_max > rhs - MARGIN)
        kept = len(keep)
        rows[:kept], rhs[:kept] = rows[keep], rhs[keep]
        j = min(int(np.searchsorted(self.sizes, kept)), len(self.sizes) - 1)
        K = self.sizes[j]
        data = np.zeros((n, K + 2))
        data[:, 0], data[:, 1] = 1.0, -1.0
        data[:, 2 : 2 + kept] = rows[:kept].T
        self.Aq[: n * (K + 2)] = data.ravel()
        self.b[: 2 * n] = self.uc_max
        self.b[2 * n : 2 * n + K] = 1.0
        self.b[2 * n : 2 * n + kept] = rhs[:kept]
        self.info[:] = kept, j
        return -1

    def expand_reference(self, y: np.ndarray, uc: np.ndarray) -> tuple[np.ndarray, float]:
        """The numpy path of :meth:`expand`: the compiled code's operations, in its order."""
        n, w, w0, Ad, Bd = self.n, self.w, self.w0, self.Ad, self.Bd
        y = np.asarray(y).reshape(n, 4) != 0
        uc = np.asarray(uc, np.float64)
        z = np.empty(self.n_z)
        X, U = z[: 4 * (n + 1)].reshape(n + 1, 4), z[4 * (n + 1) :].reshape(n, 3)
        X[0] = self.x0
        for t in range(n):
            x = X[t]
            U[t, 0] = uc[t]
            for j in range(2):
                g = w[2 * j + 1]
                active = y[t, 2 * j] and y[t, 2 * j + 1]
                U[t, 1 + j] = (
                    g[0] * x[0] + g[1] * x[1] + g[2] * x[2] + g[3] * x[3] - w0[2 * j + 1] if active else 0.0
                )
            u = U[t]
            X[t + 1] = (
                Ad[:, 0] * x[0] + Ad[:, 1] * x[1] + Ad[:, 2] * x[2] + Ad[:, 3] * x[3]
                + Bd[:, 0] * u[0] + Bd[:, 1] * u[1] + Bd[:, 2] * u[2]
            )  # fmt: skip
        s = su = 0.0
        for t in range(n + 1):
            for i in range(4):
                d = X[t, i] - self.xg[i]
                s = s + d * d
        for t in range(n):
            su = su + uc[t] * uc[t]
        return z, float(self.q_w * s + self.r_w * su)

    @staticmethod
    def reason(code: int) -> str:
        """What the start's row ``code`` (:meth:`condense`) says."""
        if code < 4:
            what = ("penetration", "pushing")[code % 2]
            return f"step 0's {what} bit of the {_WALLS[code // 2]} wall disagrees with x0"
        return f"x0's {_STATE[code - 4]} lies outside the state box"


def pool_sizes(n_rows: int) -> list[int]:
    """The row counts the Clarabel problems are built for: 4, 8, 12, 16, then about 1.5
    times the last, up to ``n_rows`` (always the last)."""
    out = [4]
    while out[-1] < n_rows:
        out.append(min(n_rows, out[-1] + 4 if out[-1] < 16 else (3 * out[-1]) // 2))
    return out
