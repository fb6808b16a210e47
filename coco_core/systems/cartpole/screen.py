"""The cart-pole's reach screen: a proof, in microseconds, that a candidate's pinned problem
has no point the verifier could accept.

With the contact modes y pinned, each step is affine: a wall that penetrates and pushes applies
f = κδ + νδ̇, an affine function of the state, and every other wall force is zero. So from the
given start every knot's state is affine in the cart forces, x_t = E_t + G_t w. The screen also
puts into w every slack the verifier grants a point (``verify.TOL`` on the start, on each
step's dynamics and on the states, ``verify.FORCE_TOL`` on the forces) and ``ACTIVE_FORCE_TOL``
on an active wall's force (the pinned solve's own residual on f = κδ + νδ̇). A single row --
a mode's sign condition (penetration δ >= 0 or <= 0, pushing κδ + νδ̇ >= 0 or <= 0) or a state
bound -- whose least value over the whole box of w still breaks it by more than the verifier's
tolerance proves that no such point exists: it is a necessary condition (each row alone, not
all of them at once), so it never rejects a candidate whose pinned solve the verifier accepts.

It runs compiled (``coco_core/native/cartpole.c``) with :meth:`ReachScreen.reference` as the
numpy reference and fallback.
"""

from __future__ import annotations

import numpy as np

from coco_core import native
from coco_core.systems.cartpole.config import CartPoleConfig
from coco_core.systems.cartpole.verify import FORCE_TOL, TOL

#: the radius of an active wall's force about κδ + νδ̇ (the pinned rows' residual; well above
#: Clarabel's at its tolerances)
ACTIVE_FORCE_TOL = 1e-3
_STATE = ("cart position", "pole angle", "cart velocity", "angular velocity")
_WALLS = ("left", "right")


class ReachScreen:
    """``screen(x0, y)``: -1 when no single row proves y's pinned problem infeasible, else the
    first row that does (:meth:`reason` names it)."""

    def __init__(self, config: CartPoleConfig, use_native: bool = True):
        c = self.config = config
        A, B = c.continuous()
        Ad, Bd = np.eye(4) + c.dt * A, c.dt * B
        k, nu, ell, d = c.stiffness, c.damping, c.pole_length, c.wall_distance
        s = np.array([-1.0, 1.0])[:, None]  # left, right
        self.a = s * np.array([k, -k * ell, nu, -nu * ell])  # κδ + νδ̇ = a_j x + a0
        self.a0 = -k * d
        self.g = s * np.array([1.0, -ell, 0.0, 0.0])  # δ = g_j x + g0
        self.g0 = -d
        self.bc = np.ascontiguousarray(Bd[:, 0])
        self.bw = np.ascontiguousarray(Bd[:, 1:].T)
        M, cm = np.empty((4, 4, 4)), np.zeros((4, 4))
        for mode in range(4):
            M[mode] = Ad
            for j, active in enumerate((mode >> 1 & 1, mode & 1)):
                if active:
                    M[mode] += np.outer(Bd[:, 1 + j], self.a[j])
                    cm[mode] += Bd[:, 1 + j] * self.a0
        self.M, self.c = M, cm
        self.box = np.asarray(c.box, float)
        self.n = c.n_steps
        self.rad_u = c.uc_max + TOL
        self._fn = native.entry("coco_cartpole_reach") if use_native else None
        if self._fn is not None:
            self._args = (
                self.M.ctypes.data,
                self.c.ctypes.data,
                self.bc.ctypes.data,
                self.bw.ctypes.data,
                self.a.ctypes.data,
                self.a0,
                self.g.ctypes.data,
                self.g0,
                self.box.ctypes.data,
                self.rad_u,
                TOL,
                FORCE_TOL,
                ACTIVE_FORCE_TOL,
            )

    def __call__(self, x0: np.ndarray, y: np.ndarray) -> int:
        if self._fn is None:
            return self.reference(x0, y)
        x0 = np.ascontiguousarray(x0, np.float64)
        y = np.ascontiguousarray(y, np.int8)
        if x0.shape != (4,) or y.size != 4 * self.n:
            raise ValueError(f"reach screen: x0 (4,) and y ({4 * self.n},) expected")
        return self._fn(self.n, x0.ctypes.data, y.ctypes.data, *self._args)

    def reference(self, x0: np.ndarray, y: np.ndarray) -> int:
        """The numpy path: the same rows in the same order."""
        n = self.n
        y = np.asarray(y).reshape(n, 4) != 0
        W = 7 * n + 4  # the start's 4 slacks, then per step [cart force, 4 dynamics, 2 forces]
        rad = np.full(W, TOL)
        rad[4::7] = self.rad_u
        E = np.asarray(x0, float).copy()
        G = np.zeros((4, W))
        G[:, :4] = np.eye(4)
        for t in range(n):
            used = 4 + 7 * t
            mode = 0
            for j in range(2):
                pen, push = y[t, 2 * j], y[t, 2 * j + 1]
                sp, sq = (-1.0 if pen else 1.0), (-1.0 if push else 1.0)
                h = sp * self.g[j]
                if h @ E - np.abs(h @ G[:, :used]) @ rad[:used] + sp * self.g0 > TOL:
                    return 16 * t + 2 * j
                h = sq * self.a[j]
                if h @ E - np.abs(h @ G[:, :used]) @ rad[:used] + sq * self.a0 > FORCE_TOL:
                    return 16 * t + 2 * j + 1
                rad[used + 5 + j] = ACTIVE_FORCE_TOL if pen and push else FORCE_TOL
                mode = 2 * mode + int(pen and push)
            E = self.M[mode] @ E + self.c[mode]
            G[:, :used] = self.M[mode] @ G[:, :used]
            G[:, used] = self.bc
            G[:, used + 1 : used + 5] = np.eye(4)
            G[:, used + 5 : used + 7] = self.bw.T
            used += 7
            over = np.abs(E) - np.abs(G[:, :used]) @ rad[:used] - self.box
            if np.any(over > TOL):
                return 16 * t + 4 + int(np.flatnonzero(over > TOL)[0])
        return -1

    @staticmethod
    def reason(code: int) -> str:
        t, r = divmod(int(code), 16)
        if r < 4:
            what = ("penetration", "pushing")[r % 2]
            return f"reach: step {t}'s {what} bit of the {_WALLS[r // 2]} wall cannot hold"
        return f"reach: the {_STATE[r - 4]} bound cannot hold at knot {t + 1}"
