"""Slow, obviously-correct references the tests compare coco against."""

from __future__ import annotations

import itertools

import numpy as np

from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.pinned import PinnedProblem
from coco_core.systems.free_flyer.problem import N_FACES, Scene


def brute_force(config: FreeFlyerConfig, scene: Scene) -> tuple[float, np.ndarray | None]:
    """Global optimum by enumerating one enforced face per (box, step): 4^(boxes*steps) solves."""
    pinned = PinnedProblem(config, scene.n_obstacles)
    pinned.load(scene)
    n_pairs = scene.n_obstacles * config.n_steps
    best, best_y = np.inf, None
    for choice in itertools.product(range(N_FACES), repeat=n_pairs):
        y = np.ones((n_pairs, N_FACES))
        y[np.arange(n_pairs), choice] = 0.0
        sol = pinned.solve(y)
        if sol.optimal and sol.cost < best:
            best, best_y = sol.cost, y
    return best, best_y


def tiny_scene(rng: np.random.Generator, config: FreeFlyerConfig, n_boxes: int = 2) -> Scene:
    """A start, a nearby goal and small boxes on the straight path between them."""
    table = np.array(config.pos_max)
    while True:
        p0 = rng.uniform(0.3, table - 0.3)
        pg = np.clip(p0 + rng.uniform(-0.6, 0.6, size=2), 0.05, table - 0.05)
        boxes = []
        for _ in range(n_boxes):
            c = p0 + rng.uniform(0.3, 0.8) * (pg - p0) + rng.normal(0, 0.05, size=2)
            half = rng.uniform(0.03, 0.12, size=2)
            boxes.append([c[0] - half[0], c[0] + half[0], c[1] - half[1], c[1] + half[1]])
        boxes = np.array(boxes)
        inside = (boxes[:, 0] < p0[0]) & (p0[0] < boxes[:, 1]) & (boxes[:, 2] < p0[1]) & (p0[1] < boxes[:, 3])
        if not inside.any():
            v0 = rng.uniform(-0.05, 0.05, size=2)
            return Scene(np.r_[p0, v0], np.r_[pg, 0.0, 0.0], boxes, config)


def independent_pinned_cost(
    config: FreeFlyerConfig, scene: Scene, y: np.ndarray, big_m: float | None = None
) -> float:
    """The pinned problem typed from the config's constants alone, in cvxpy: no coco matrices.

    y has shape (n_obs, n_steps, 4); y = 0 enforces a face, y = 1 drops it, or with ``big_m``
    shifts it by M (for an M too small to be implied by the table). Returns inf when infeasible.
    """
    import cvxpy as cp

    n, dt = config.n_steps, config.dt
    x, u = cp.Variable((n + 1, 4)), cp.Variable((n, 2))
    cons = [x[0] == scene.x0]
    for t in range(n):
        cons += [
            x[t + 1, :2] == x[t, :2] + dt * x[t, 2:] + 0.5 * dt**2 * u[t],
            x[t + 1, 2:] == x[t, 2:] + dt * u[t],
            cp.norm(u[t]) <= config.umax,
        ]
    cons += [x[:, :2] >= 0, x[:, 0] <= config.pos_max[0], x[:, 1] <= config.pos_max[1]]
    cons += [cp.abs(x[:, 2:]) <= config.vel_max]
    y = np.asarray(y).reshape(scene.n_obstacles, n, N_FACES)
    path = config.collision == "path"
    push = config.umax * dt * dt / 8 if path else 0.0  # chord-to-parabola distance
    if config.terminal == "rest":
        cons.append(x[n, 2:] == 0)
    for j, (x_lo, x_hi, y_lo, y_hi) in enumerate(scene.boxes):
        x_lo, x_hi, y_lo, y_hi = x_lo - push, x_hi + push, y_lo - push, y_hi + push
        for t in range(n):
            for k in (t, t + 1) if path else (t + 1,):
                p = x[k]
                tol = 1e-6 if k == 0 else 0.0  # the given start may sit on a pushed face
                for f, (lhs, rhs) in enumerate(((p[0], x_lo), (-p[0], -x_hi), (p[1], y_lo), (-p[1], -y_hi))):
                    if y[j, t, f] == 0:
                        cons.append(lhs <= rhs + tol)
                    elif big_m is not None:
                        cons.append(lhs <= rhs + big_m)
    q, r = np.array(config.q_diag), np.array(config.r_diag)
    if config.cost == "quadratic":
        cost = sum(cp.sum(cp.multiply(q, cp.square(x[k] - scene.xg))) for k in range(n + 1))
        cost += sum(cp.sum(cp.multiply(r, cp.square(u[t]))) for t in range(n))
    else:
        cost = sum(cp.norm(cp.multiply(np.sqrt(q), x[k] - scene.xg)) for k in range(n + 1))
        cost += sum(cp.norm(cp.multiply(np.sqrt(r), u[t])) for t in range(n))
    prob = cp.Problem(cp.Minimize(cost), cons)
    prob.solve(solver="CLARABEL")
    return float(prob.value) if prob.status == "optimal" else float("inf")
