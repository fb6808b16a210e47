"""The cart-pole MIQP on the problem interface.

z = [x_0..x_N (4 each), u_0..u_{N-1} (3 each)]; y[4k + 2j + b] for step k, wall j (0 left,
1 right) and bit b (0 penetration, 1 pushing), the authors' row order
[penetration left, pushing left, penetration right, pushing right]. θ = (x0, xg): x0 enters
the initial-state equality, xg the linear cost; no inequality depends on θ.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from coco_core.systems.base import Param, StandardForm, System, Theta, Vectors, Verdict, rng_for
from coco_core.systems.cartpole.config import CartPoleConfig
from coco_core.systems.cartpole.pinned import CondensedPinned
from coco_core.systems.cartpole.screen import ReachScreen
from coco_core.systems.cartpole.verify import trajectory_cost, verify_trajectory

WALLS = ("left", "right")
#: a start must lie this far inside the state box (the verifier's tolerance is 1e-5)
START_TOL = 1e-9


class CartPole(System):
    """``CartPole(**config)`` or ``CartPole(config=CartPoleConfig(...))``."""

    name = "cartpole"

    def online_defaults(self) -> dict:
        """The authors' rule for this benchmark: their top 10 candidates."""
        return {"max_solves": 10}

    def __init__(self, config: CartPoleConfig | None = None, **changes):
        if config is None:
            config = CartPoleConfig(**changes)
        elif changes:
            config = config.replace(**changes)
        self.config = c = config
        n, k = c.n_steps, c.n_knots
        self.n_x, self.n_u = 4 * k, 3 * n
        self.ix = np.arange(self.n_x).reshape(k, 4)
        self.iu = self.n_x + np.arange(self.n_u).reshape(n, 3)
        self._params = (Param("x0", (4,)), Param("xg", (4,)))
        self._form = self._build()
        self._reach = None  # the reach screen, built on first use (it may compile)
        A, B = config.continuous()
        self._step = (np.eye(4) + config.dt * A, config.dt * B)  # forward Euler, for rounding

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_reach": None}  # the screen's compiled entry point stays here

    # ---- interface
    @property
    def params(self) -> tuple[Param, ...]:
        return self._params

    @property
    def form(self) -> StandardForm:
        return self._form

    def config_dict(self) -> dict:
        return self.config.to_dict()

    def _build(self) -> StandardForm:
        c = self.config
        n, nz, ny = c.n_steps, self.n_x + self.n_u, 4 * c.n_steps
        Ad, Bd = c.continuous()
        Ad, Bd = np.eye(4) + c.dt * Ad, c.dt * Bd
        eq = sp.lil_matrix((4 * c.n_knots, nz))
        eq[0:4, self.ix[0]] = np.eye(4)
        for t in range(n):
            r = slice(4 * (t + 1), 4 * (t + 2))
            eq[r, self.ix[t + 1]] = np.eye(4)
            eq[r, self.ix[t]] = -Ad
            eq[r, self.iu[t]] = -Bd
        lb, ub = np.full(nz, -np.inf), np.full(nz, np.inf)
        lb[self.ix], ub[self.ix] = -c.box, c.box
        lb[self.iu[:, 0]], ub[self.iu[:, 0]] = -c.uc_max, c.uc_max
        lb[self.iu[:, 1:]] = 0.0  # walls only push
        m = c.big_m()
        d_lo, d_hi = m["delta"]
        dd_hi = m["ddelta"][1]
        f_lo, f_hi = m["force"]
        ub[self.iu[:, 1:]] = f_hi
        kap, nu, ell, dist = c.stiffness, c.damping, c.pole_length, c.wall_distance
        A_rows, B_rows, b, names = [], [], [], []

        def row(a: dict, by: dict, rhs: float, name: str) -> None:
            A_rows.append(a)
            B_rows.append(by)
            b.append(rhs)
            names.append(name)

        for t in range(n):
            xi = self.ix[t]
            for j, s in enumerate((-1.0, 1.0)):
                # δ = s (p - l θ) - d = a_d·z - d;  δ̇ = s (v - l ω) = a_v·z
                a_d = {xi[0]: s, xi[1]: -s * ell}
                a_v = {xi[2]: s, xi[3]: -s * ell}
                phi = {i: kap * a_d.get(i, 0.0) + nu * a_v.get(i, 0.0) for i in (*a_d, *a_v)}
                neg = lambda a: {i: -v for i, v in a.items()}  # noqa: E731
                ypen, ypush, fi = 4 * t + 2 * j, 4 * t + 2 * j + 1, self.iu[t, 1 + j]
                w = f"{WALLS[j]} wall, step {t}"
                row(neg(a_d), {ypen: -d_lo}, -dist - d_lo, f"{w}: δ >= δ_min (1 - y_pen)")
                row(a_d, {ypen: -d_hi}, dist, f"{w}: δ <= δ_max y_pen")
                row(neg(phi), {ypush: -f_lo}, -kap * dist - f_lo, f"{w}: κδ+νδ̇ >= f_min (1 - y_push)")
                row(phi, {ypush: -f_hi}, kap * dist, f"{w}: κδ+νδ̇ <= f_max y_push")
                row(
                    {**phi, fi: -1.0},
                    {ypen: nu * dd_hi},
                    nu * dd_hi + kap * dist,
                    f"{w}: f >= κδ+νδ̇ + νδ̇_max (y_pen - 1)",
                )
                row(
                    {**neg(phi), fi: 1.0},
                    {ypush: -f_lo},
                    -f_lo - kap * dist,
                    f"{w}: f <= κδ+νδ̇ + f_min (y_push - 1)",
                )
                row({fi: 1.0}, {ypen: -f_hi}, 0.0, f"{w}: f <= f_max y_pen")
                row({fi: 1.0}, {ypush: -f_hi}, 0.0, f"{w}: f <= f_max y_push")
        A_in = _from_dicts(A_rows, nz)
        B_in = _from_dicts(B_rows, ny)
        P = np.zeros(nz)
        P[self.ix] = 2.0 * c.q
        P[self.iu[:, 0]] = 2.0 * c.r
        self._b_in = np.array(b)
        self._b_eq0 = np.zeros(4 * c.n_knots)
        return StandardForm(
            n_z=nz,
            n_y=ny,
            P=sp.diags(P),
            A_eq=eq.tocsr(),
            A_in=A_in,
            B_in=B_in,
            lb=lb,
            ub=ub,
            in_names=tuple(names),
        )

    def vectors(self, theta: Theta) -> Vectors:
        c = self.config
        b_eq = self._b_eq0.copy()
        b_eq[:4] = theta["x0"]
        xg = np.asarray(theta["xg"], float)
        q = np.zeros(self._form.n_z)
        q[self.ix] = -2.0 * c.q * xg
        const = c.n_knots * c.q * float(xg @ xg)
        return Vectors(q=q, b_eq=b_eq, b_in=self._b_in, c=const)

    def sample(self, seed: int, index: int) -> Theta:
        """x0 uniform over the state box (the authors' sampler); xg the configured goal, or
        uniform over ``goal_scale`` times the box when ``sample_goal``."""
        rng = rng_for(seed, index)
        c = self.config
        x0 = rng.uniform(-c.box, c.box)
        xg = rng.uniform(-c.goal_scale * c.box, c.goal_scale * c.box) if c.sample_goal else np.array(c.goal)
        return {"x0": x0, "xg": xg}

    def check_theta(self, theta: dict) -> Theta:
        """x0 (and xg, the configured goal when absent) inside the state box."""
        theta = dict(theta)
        theta.setdefault("xg", np.array(self.config.goal))
        out = self.check_shapes(theta)
        for name in ("x0", "xg"):
            over = np.abs(out[name]) - self.config.box
            if np.any(over > START_TOL):
                i = int(np.argmax(over))
                what = ("cart position", "pole angle", "cart velocity", "angular velocity")[i]
                raise ValueError(
                    f"{name}[{i}] ({what}) = {out[name][i]} is outside the state box ±{self.config.box[i]:g}"
                )
        return out

    def verify(self, theta: Theta, z: np.ndarray, y: np.ndarray) -> Verdict:
        x, u = self.split(z)
        return verify_trajectory(
            self.config, theta["x0"], x, u, np.asarray(y).reshape(self.config.n_steps, 4)
        )

    def cost(self, theta: Theta, z: np.ndarray, y: np.ndarray) -> float:
        x, u = self.split(z)
        return trajectory_cost(self.config, x, u, theta["xg"])

    def screen(self, theta: Theta, y: np.ndarray) -> str | None:
        """Step 0's contact bits are fixed by x0: penetration iff δ_0 >= 0, pushing iff
        κδ_0 + νδ̇_0 >= 0 (each only where x0 decides it by more than 1e-9)."""
        c = self.config
        x0 = np.asarray(theta["x0"], float)
        tip, tip_v = x0[0] - c.pole_length * x0[1], x0[2] - c.pole_length * x0[3]
        y0 = np.asarray(y)[:4]
        for j, s in enumerate((-1.0, 1.0)):
            delta = s * tip - c.wall_distance
            phi = c.stiffness * delta + c.damping * s * tip_v
            for bit, val in ((y0[2 * j], delta), (y0[2 * j + 1], phi)):
                if (val > 1e-9 and bit < 0.5) or (val < -1e-9 and bit > 0.5):
                    return f"step 0 contact bits of the {WALLS[j]} wall disagree with x0"
        return None

    def certify_infeasible(self, theta: Theta, y: np.ndarray) -> str | None:
        """The reach screen (:class:`~coco_core.systems.cartpole.screen.ReachScreen`): a mode
        condition or a state bound that no cart force within its bound lets hold."""
        if self._reach is None:
            self._reach = ReachScreen(self.config)
        code = self._reach(theta["x0"], y)
        return None if code < 0 else self._reach.reason(code)

    def pinned_solver(self, size=None) -> CondensedPinned:
        """The pinned problem condensed to a QP in the cart forces
        (:class:`~coco_core.systems.cartpole.pinned.CondensedPinned`: the same problem, with
        the reach screen first; z in this standard form's layout)."""
        return CondensedPinned(self)

    def rounding(self, theta: Theta, z: np.ndarray) -> np.ndarray:
        """The contact modes of a simulation: z's cart forces applied from x0 under the true
        contact law (a wall pushes with max(0, κδ + νδ̇) while penetrated), each step's bits
        read off the simulated state. A relaxed solution cheats on contact; its cart forces
        mostly do not, and the simulated modes are then a strategy of the MIQP."""
        c = self.config
        Ad, Bd = self._step
        uc = np.asarray(z, float)[self.iu[:, 0]].tolist()
        x = np.asarray(theta["x0"], float)
        ell, d, kap, nu = c.pole_length, c.wall_distance, c.stiffness, c.damping
        y = np.zeros((c.n_steps, 4), np.int8)
        f = np.zeros(3)
        for k in range(c.n_steps):
            # verify.penetration's δ, δ̇ of the one knot, in the same float operations
            p, th, v, om = x.tolist()
            tip, tip_v = p - ell * th, v - ell * om
            pen_l, pen_r = -tip - d > 0, tip - d > 0
            phi_l, phi_r = kap * (-tip - d) + nu * -tip_v, kap * (tip - d) + nu * tip_v
            push_l, push_r = phi_l > 0, phi_r > 0
            y[k] = pen_l, push_l, pen_r, push_r
            f[0] = uc[k]
            f[1] = phi_l if pen_l and push_l else 0.0
            f[2] = phi_r if pen_r and push_r else 0.0
            x = Ad @ x + Bd @ f
        return y.ravel()

    def decode(self, z: np.ndarray, y: np.ndarray) -> dict[str, np.ndarray]:
        x, u = self.split(z)
        return {"x": x, "u": u, "y": np.rint(np.asarray(y)).astype(int).reshape(self.config.n_steps, 4)}

    def features(self, theta: Theta) -> np.ndarray:
        """x0 (and xg when sampled) scaled by the state box to [-1, 1]."""
        f = [np.asarray(theta["x0"], float) / self.config.box]
        if self.config.sample_goal:
            f.append(np.asarray(theta["xg"], float) / self.config.box)
        return np.concatenate(f)

    @property
    def n_features(self) -> int:
        return 8 if self.config.sample_goal else 4

    # ---- cart-pole specifics
    def split(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        z = np.asarray(z, float)
        return z[self.ix], z[self.iu]


def _from_dicts(rows: list[dict], n_cols: int) -> sp.csr_matrix:
    r, cidx, v = [], [], []
    for i, d in enumerate(rows):
        for col, val in d.items():
            if val != 0.0:
                r.append(i)
                cidx.append(int(col))
                v.append(float(val))
    return sp.csr_matrix((v, (r, cidx)), shape=(len(rows), n_cols))
