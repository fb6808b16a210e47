"""An independent feasibility checker for free-flyer trajectories.

It re-derives everything from the scene and the config's constants, with its own arithmetic,
and shares no matrices with :mod:`coco_core.problem`: a bug in the formulation cannot hide
itself here. Every solution coco counts as feasible passes :func:`verify`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coco_core.config import FreeFlyerConfig
from coco_core.problem import Scene

#: Absolute tolerance in SI units (m, m/s, m/s^2). Interior-point solvers stop at ~1e-7-1e-6
#: relative accuracy; 1e-5 m is a hundredth of a millimetre, far below any physical margin.
TOL = 1e-5


@dataclass(frozen=True)
class Violation:
    kind: str  # "shape", "initial", "dynamics", "bounds", "input", "collision"
    index: tuple  # knot / step (and box) where it happens
    amount: float  # how far beyond the tolerance-free limit

    def __str__(self) -> str:
        return f"{self.kind} at {self.index}: {self.amount:.3g}"


def verify(config: FreeFlyerConfig, scene: Scene, x, u, tol: float = TOL) -> list[Violation]:
    """All violations of (x, u) against θ; an empty list means feasible within ``tol``."""
    n = config.n_steps
    x, u = np.asarray(x, float), np.asarray(u, float)
    if x.shape != (n + 1, 4) or u.shape != (n, 2):
        return [Violation("shape", (x.shape, u.shape), float("inf"))]
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
        return [Violation("shape", ("non-finite",), float("inf"))]
    out: list[Violation] = []

    err = np.max(np.abs(x[0] - scene.x0))
    if err > tol:
        out.append(Violation("initial", (0,), float(err)))

    h = config.dt
    for t in range(n):
        p, v, a = x[t, :2], x[t, 2:], u[t]
        p_next = p + h * v + 0.5 * h * h * a
        v_next = v + h * a
        err = np.max(np.abs(np.r_[p_next, v_next] - x[t + 1]))
        if err > tol:
            out.append(Violation("dynamics", (t,), float(err)))

    lo = (0.0, 0.0, -config.vel_max, -config.vel_max)
    hi = (config.pos_max[0], config.pos_max[1], config.vel_max, config.vel_max)
    for k in range(n + 1):
        for i in range(4):
            over = max(lo[i] - x[k, i], x[k, i] - hi[i])
            if over > tol:
                out.append(Violation("bounds", (k, i), float(over)))

    for t in range(n):
        over = float(np.hypot(u[t, 0], u[t, 1])) - config.umax
        if over > tol:
            out.append(Violation("input", (t,), over))

    # A knot is clear of a box when it lies beyond at least one of its four faces.
    for k in range(1, n + 1):
        px, py = x[k, 0], x[k, 1]
        for j, (x_lo, x_hi, y_lo, y_hi) in enumerate(scene.boxes):
            depth = min(px - x_lo, x_hi - px, py - y_lo, y_hi - py)
            if depth > tol:
                out.append(Violation("collision", (k, j), float(depth)))
    return out


def is_feasible(config: FreeFlyerConfig, scene: Scene, x, u, tol: float = TOL) -> bool:
    return not verify(config, scene, x, u, tol)


def trajectory_cost(config: FreeFlyerConfig, scene: Scene, x, u) -> float:
    """The objective recomputed from (x, u), independent of any solver's epigraphs."""
    q, r = np.array(config.q_diag), np.array(config.r_diag)
    dx = np.asarray(x) - scene.xg
    u = np.asarray(u)
    if config.cost == "quadratic":
        return float(np.sum(dx * dx * q) + np.sum(u * u * r))
    return float(np.sum(np.sqrt(np.sum(dx * dx * q, axis=1))) + np.sum(np.sqrt(np.sum(u * u * r, axis=1))))
