"""An independent checker for cart-pole trajectories: dynamics, bounds and contact logic
re-derived from :class:`CartPoleConfig`'s physical constants (not from the standard form).

Contact: the wall force of wall j at step k must equal max(0, κδ + νδ̇) when the pole's tip
penetrates (δ > 0) and 0 when it does not (δ < 0); at δ = 0 (within ``tol``) either is
accepted, as the model's logic allows both. The binaries, when given, must agree with the
physics wherever it decides them: penetration bit = [δ >= 0], pushing bit = [κδ + νδ̇ >= 0].
"""

from __future__ import annotations

import numpy as np

from coco_core.systems.base import Verdict
from coco_core.systems.cartpole.config import CartPoleConfig

#: absolute tolerance on states (m, rad, m/s, rad/s) and penetrations; forces get FORCE_TOL
TOL = 1e-5
#: absolute tolerance on wall forces (N): the big-M rows carry coefficients up to ~230, so an
#: interior-point solution at 1e-7 relative accuracy has force residuals of a few 1e-5
FORCE_TOL = 1e-4


def penetration(config: CartPoleConfig, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """δ and δ̇ per knot and wall: (K, 2) each, wall 0 left, 1 right. The tip sits at
    ``p - l θ`` (small-angle), the left wall at ``-d``, the right at ``+d``."""
    tip = x[:, 0] - config.pole_length * x[:, 1]
    tip_v = x[:, 2] - config.pole_length * x[:, 3]
    d = config.wall_distance
    delta = np.stack([-tip - d, tip - d], axis=1)
    ddelta = np.stack([-tip_v, tip_v], axis=1)
    return delta, ddelta


def verify_trajectory(
    config: CartPoleConfig, x0, x, u, y=None, tol: float = TOL, force_tol: float = FORCE_TOL
) -> Verdict:
    """Check (x (N+1, 4), u (N, 3), optional y (N, 4)) against start x0 and the model."""
    n = config.n_steps
    x, u = np.asarray(x, float), np.asarray(u, float)
    if x.shape != (n + 1, 4) or u.shape != (n, 3):
        return Verdict(False, np.inf, f"shape: x {x.shape}, u {u.shape}; want ({n + 1}, 4), ({n}, 3)")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
        return Verdict(False, np.inf, "non-finite values")
    A, B = config.continuous()
    found: list[tuple[float, str]] = []

    def check(kind: str, excess: np.ndarray, limit: float) -> None:
        excess = np.atleast_1d(excess)
        if excess.size and excess.max() > limit:
            i = np.unravel_index(int(np.argmax(excess)), excess.shape)
            found.append((float(excess.max()), f"{kind} at {tuple(int(v) for v in i)}: {excess.max():.3g}"))

    check("initial", np.abs(x[0] - np.asarray(x0, float)), tol)
    step = x[:-1] + config.dt * (x[:-1] @ A.T + u @ B.T)
    check("dynamics", np.abs(step - x[1:]), tol)
    check("state bounds", np.abs(x) - config.box, tol)
    check("cart force", np.abs(u[:, 0]) - config.uc_max, tol)
    f = u[:, 1:]
    check("negative wall force", -f, force_tol)
    delta, ddelta = penetration(config, x[:-1])  # step k's force acts from knot k
    spring = config.stiffness * delta + config.damping * ddelta
    contact = np.maximum(spring, 0.0)
    err_in = np.abs(f - contact)
    err_out = np.abs(f)
    err = np.where(delta > tol, err_in, np.where(delta < -tol, err_out, np.minimum(err_in, err_out)))
    check("contact force", err, force_tol)
    if y is not None:
        y = np.asarray(y, float)
        if y.shape != (n, 4):
            return Verdict(False, np.inf, f"shape: y {y.shape}, want ({n}, 4)")
        if np.any((y != 0) & (y != 1)):
            return Verdict(False, np.inf, "binaries must be 0 or 1")
        pen, push = y[:, 0::2], y[:, 1::2]
        check("penetration bit", np.where(delta > tol, 1 - pen, np.where(delta < -tol, pen, 0)), 0.5)
        ftol = force_tol
        check("pushing bit", np.where(spring > ftol, 1 - push, np.where(spring < -ftol, push, 0)), 0.5)
        # a wall pushes only in contact and while the spring pushes: f <= M y_pen, f <= M y_push
        check("force without contact", f * (1 - np.minimum(pen, push)), force_tol)
    if found:
        worst = max(found)
        return Verdict(False, worst[0], "; ".join(r for _, r in found))
    return Verdict(True, 0.0)


def trajectory_cost(config: CartPoleConfig, x, u, xg) -> float:
    """sum_k q |x_k - xg|^2 over all knots + sum_k r u_c,k^2."""
    x, u = np.asarray(x, float), np.asarray(u, float)
    return float(config.q * np.sum((x - np.asarray(xg, float)) ** 2) + config.r * np.sum(u[:, 0] ** 2))
