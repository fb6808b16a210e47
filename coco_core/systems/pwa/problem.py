"""The PWA hybrid MPC in cvxpy.

x_{t+1} = A_1 x_t + B u_t when the first coordinate of x_t is >= 0, A_2 x_t + B u_t when it is
<= 0, with A_i = 0.8 R(±π/3) (a contracting rotation by +60° or -60° degrees) and B = [0, 1]'.
|u| <= 1 and |x_i| <= 10 at every knot; the cost is the sum of |x_{t+1}|² + ρ u_t² over the
horizon, plus ``tie_break`` per step in mode 1. The mode of each step is a binary δ_t, written in mixed logical dynamical form: the
jump w_t = δ_t (A_1 - A_2) x_t through four big-M rows, and the sign condition on x_t through
two more. θ is the start x0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PwaConfig:
    n_steps: int = 10
    rho: float = 0.1
    x_max: float = 10.0
    u_max: float = 1.0
    angle: float = np.pi / 3
    contraction: float = 0.8
    #: the sampler's box for x0 (a fraction of the state box; some starts are infeasible)
    start_box: float = 8.0
    tie_break: float = 1e-3

    def __post_init__(self) -> None:
        if int(self.n_steps) != self.n_steps or self.n_steps < 1:
            raise ValueError(f"n_steps must be an integer >= 1, got {self.n_steps!r}")
        if not (np.isfinite(self.tie_break) and self.tie_break >= 0):
            raise ValueError(f"tie_break must be a number >= 0, got {self.tie_break!r}")
        for name in ("rho", "x_max", "u_max", "contraction", "start_box"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be a positive number, got {getattr(self, name)!r}")

    def modes(self) -> tuple[np.ndarray, np.ndarray]:
        def rot(a):
            return self.contraction * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])

        return rot(self.angle), rot(-self.angle)


def pwa_problem(config: PwaConfig | None = None):
    """The cvxpy problem; Parameter ``x0`` (2,), boolean ``delta`` (n_steps,)."""
    import cvxpy as cp

    c = config or PwaConfig()
    n = c.n_steps
    A1, A2 = c.modes()
    D = A1 - A2
    B = np.array([[0.0], [1.0]])
    M = float(np.abs(D).sum(axis=1).max() * c.x_max)  # |(A1 - A2) x|_i over the state box
    m = c.x_max  # |x_1| over the state box

    x0 = cp.Parameter(2, name="x0")
    x = cp.Variable((2, n + 1), name="x")
    u = cp.Variable((1, n), name="u")
    w = cp.Variable((2, n), name="w")
    delta = cp.Variable(n, boolean=True, name="delta")
    dd = cp.vstack([delta, delta])  # (2, n): each step's mode for both coordinates
    jump = D @ x[:, :-1]
    cons = [
        x[:, 0] == x0,
        x[:, 1:] == A2 @ x[:, :-1] + B @ u + w,
        w <= M * dd,
        w >= -M * dd,
        w - jump <= M * (1 - dd),
        w - jump >= -M * (1 - dd),
        x[0, :-1] >= -m * (1 - delta),  # δ = 1 -> x_1 >= 0
        x[0, :-1] <= m * delta,  # δ = 0 -> x_1 <= 0
        x <= c.x_max,
        x >= -c.x_max,
        u <= c.u_max,
        u >= -c.u_max,
    ]
    # the tie-break: where x_1 = 0 both modes hold, and a small cost on δ makes the label
    # (the optimal strategy) unique
    cost = cp.sum_squares(x[:, 1:]) + c.rho * cp.sum_squares(u) + c.tie_break * cp.sum(delta)
    return cp.Problem(cp.Minimize(cost), cons)


def sample_starts(config: PwaConfig, seed: int, n: int) -> list[dict]:
    """``n`` starts uniform over ±start_box, from ``seed``."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed)]))
    return [{"x0": rng.uniform(-config.start_box, config.start_box, 2)} for _ in range(n)]
