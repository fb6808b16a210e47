"""The cart-pole with soft walls restated in cvxpy: the same MIQP as
:class:`~coco_core.systems.cartpole.system.CartPole`, written as a user of the front door would
(``CoCo(cartpole_problem())``). θ is the start ``x0``; the goal is the configuration's.

State x_k = [cart position, pole angle, cart velocity, angular velocity] at knots 0..N, input
u_k = [cart force, left-wall force, right-wall force]; forward-Euler dynamics of the
linearised pole; for each step and wall, binaries "the pole's tip penetrates the wall" and
"the spring-damper pushes", with the big-M rows that make the wall force equal
max(0, κδ + νδ̇) exactly when both hold.
"""

from __future__ import annotations

import numpy as np

from coco_core.systems.cartpole.config import CartPoleConfig


def cartpole_problem(config: CartPoleConfig | None = None):
    """The cvxpy problem; Parameter ``x0`` (4,)."""
    import cvxpy as cp

    c = config or CartPoleConfig()
    n = c.n_steps
    Ac, Bc = c.continuous()
    Ad, Bd = np.eye(4) + c.dt * Ac, c.dt * Bc
    box = np.array(c.x_max)
    m = c.big_m()
    d_lo, d_hi = m["delta"]
    dd_hi = m["ddelta"][1]
    f_lo, f_hi = m["force"]
    kap, nu, ell, dist = c.stiffness, c.damping, c.pole_length, c.wall_distance

    x0 = cp.Parameter(4, name="x0")
    x = cp.Variable((4, n + 1), name="x")
    u = cp.Variable((3, n), name="u")
    y = cp.Variable((4, n), boolean=True, name="y")  # per step: pen_l, push_l, pen_r, push_r
    cons = [x[:, 0] == x0, x[:, 1:] == Ad @ x[:, :-1] + Bd @ u]
    cons += [cp.abs(x) <= box[:, None] @ np.ones((1, n + 1)), cp.abs(u[0]) <= c.uc_max]
    cons += [u[1:] >= 0, u[1:] <= f_hi]
    tip, tip_v = x[0, :-1] - ell * x[1, :-1], x[2, :-1] - ell * x[3, :-1]
    for j, s in enumerate((-1.0, 1.0)):  # left wall, right wall
        delta = s * tip - dist
        phi = kap * delta + nu * s * tip_v
        pen, push, f = y[2 * j], y[2 * j + 1], u[1 + j]
        cons += [
            delta >= d_lo * (1 - pen),
            delta <= d_hi * pen,
            phi >= f_lo * (1 - push),
            phi <= f_hi * push,
            f >= phi + nu * dd_hi * (pen - 1),
            f <= phi + f_lo * (push - 1),
            f <= f_hi * pen,
            f <= f_hi * push,
        ]
    goal = np.array(c.goal)[:, None] @ np.ones((1, n + 1))
    cost = c.q * cp.sum_squares(x - goal) + c.r * cp.sum_squares(u[0])
    return cp.Problem(cp.Minimize(cost), cons)
