"""Slow, obviously-correct references the tests compare coco against."""

from __future__ import annotations

import itertools

import numpy as np

from coco_core.config import FreeFlyerConfig
from coco_core.pinned import PinnedProblem
from coco_core.problem import N_FACES, Scene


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
