"""Obviously-correct references for the systems on the problem interface: written from each
system's own model (never from its standard form), and solved by enumeration."""

from __future__ import annotations

import itertools

import numpy as np

from coco_core.systems.cartpole import CartPoleConfig


def example_pinned(p: np.ndarray, y: np.ndarray, radius: float, price: float) -> float:
    """The example's pinned optimum in closed form: p on the switched-on coordinates, scaled
    into the ball."""
    z = np.where(np.asarray(y) > 0.5, p, 0.0)
    norm = np.linalg.norm(z)
    if norm > radius:
        z = z * radius / norm
    return float(0.5 * np.sum((z - p) ** 2) + price * np.sum(y))


def example_brute_force(p: np.ndarray, n: int, k: int, radius: float, price: float) -> float:
    return min(
        example_pinned(p, np.array(y), radius, price)
        for y in itertools.product((0, 1), repeat=n)
        if sum(y) <= k
    )


class CartpoleModeQp:
    """The cart-pole with every (step, wall) in the contact mode y names, as a cvxpy QP
    written from the physics: penetration δ >= 0 iff the penetration bit, spring-damper force
    κδ + νδ̇ >= 0 iff the pushing bit, and the wall force equal to it when both hold, else 0.
    The mode enters as parameters (signs and a 0/1 factor), so the QP is compiled once."""

    def __init__(self, config: CartPoleConfig):
        import cvxpy as cp

        c = self.config = config
        A, B = c.continuous()
        n = c.n_steps
        self.x0, self.xg = cp.Parameter(4), cp.Parameter(4)
        self.s_pen = cp.Parameter((n, 2))
        self.s_push = cp.Parameter((n, 2))
        self.on = cp.Parameter((n, 2))
        x, u = cp.Variable((n + 1, 4)), cp.Variable((n, 3))
        cons = [x[0] == self.x0, cp.abs(x) <= c.box, cp.abs(u[:, 0]) <= c.uc_max]
        for t in range(n):
            cons.append(x[t + 1] == x[t] + c.dt * (A @ x[t] + B @ u[t]))
            tip, tip_v = x[t, 0] - c.pole_length * x[t, 1], x[t, 2] - c.pole_length * x[t, 3]
            for j, s in enumerate((-1.0, 1.0)):
                delta = s * tip - c.wall_distance
                phi = c.stiffness * delta + c.damping * s * tip_v
                cons += [self.s_pen[t, j] * delta >= 0, self.s_push[t, j] * phi >= 0]
                cons.append(u[t, 1 + j] == self.on[t, j] * phi)
        cost = c.q * cp.sum_squares(x - cp.vstack([self.xg] * (n + 1))) + c.r * cp.sum_squares(u[:, 0])
        self.problem = cp.Problem(cp.Minimize(cost), cons)

    def __call__(self, x0: np.ndarray, xg: np.ndarray, y: np.ndarray) -> float:
        """The optimal cost for modes y (n_steps, 4); inf when infeasible."""
        y = np.asarray(y).reshape(self.config.n_steps, 4)
        pen, push = y[:, 0::2], y[:, 1::2]
        self.x0.value, self.xg.value = np.asarray(x0, float), np.asarray(xg, float)
        self.s_pen.value = np.where(pen > 0, 1.0, -1.0)
        self.s_push.value = np.where(push > 0, 1.0, -1.0)
        self.on.value = (pen * push).astype(float)
        self.problem.solve(solver="CLARABEL")
        return self.problem.value if self.problem.status == "optimal" else np.inf


def cartpole_brute_force(
    config: CartPoleConfig, x0: np.ndarray, xg: np.ndarray
) -> tuple[float, np.ndarray | None]:
    """Global optimum over all 16^n_steps contact modes (those step 0 cannot be in skipped)."""
    qp = CartpoleModeQp(config)
    best, best_y = np.inf, None
    for bits in itertools.product((0, 1), repeat=4 * config.n_steps):
        y = np.array(bits).reshape(config.n_steps, 4)
        if not _start_mode_possible(config, x0, y[0]):
            continue  # step 0's mode is the start's: its QP is infeasible anyway
        v = qp(x0, xg, y)
        if v < best:
            best, best_y = v, y
    return best, best_y


def _start_mode_possible(config: CartPoleConfig, x0: np.ndarray, bits: np.ndarray) -> bool:
    c = config
    tip, tip_v = x0[0] - c.pole_length * x0[1], x0[2] - c.pole_length * x0[3]
    for j, s in enumerate((-1.0, 1.0)):
        delta = s * tip - c.wall_distance
        phi = c.stiffness * delta + c.damping * s * tip_v
        if (bits[2 * j] and delta < -1e-9) or (not bits[2 * j] and delta > 1e-9):
            return False
        if (bits[2 * j + 1] and phi < -1e-9) or (not bits[2 * j + 1] and phi > 1e-9):
            return False
    return True


def cartpole_pairs(system, n_theta: int, seed: int, flips: int, sparse: bool):
    """(θ, y) pairs for the cart-pole's pinned problem, from θ drawn by the system's sampler
    (those whose relaxation is feasible): the relaxation's rounding (mostly feasible), ``flips``
    copies with 1-3 bits flipped (often infeasible) and one uniform y (``sparse``: 70 % of its
    bits then set to 0)."""
    from coco_core.generic.pinned import Relaxation

    rng = np.random.default_rng(seed)
    relax = Relaxation(system)
    out = []
    for i in range(n_theta):
        theta = system.check_theta(system.sample(seed, i))
        if relax.solve(theta) != "optimal":
            continue
        y0 = system.rounding(theta, relax.z)
        out.append((theta, y0))
        for _ in range(flips):
            y = y0.copy()
            y[rng.choice(y.size, rng.integers(1, 4), replace=False)] ^= 1
            out.append((theta, y))
        y = rng.integers(0, 2, y0.size).astype(np.int8)
        if sparse:
            y[rng.random(y.size) < 0.7] = 0
        out.append((theta, y))
    return out
