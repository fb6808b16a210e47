"""The verifier against its first implementation (tests/verify_reference.py): the same
violations (kinds, indices and amounts, bit for bit) on random feasible and infeasible
trajectories, for the knot-only and the path-safe problem."""

import numpy as np
import pytest

from coco_core.systems.free_flyer import verify as fast
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.pinned import PinnedProblem
from coco_core.systems.free_flyer.problem import dynamics
from tests import verify_reference as ref
from tests.oracles import tiny_scene


def _rollout(cfg, x0, u):
    A, B = dynamics(cfg)
    x = [x0]
    for ut in u:
        x.append(A @ x[-1] + B @ ut)
    return np.array(x)


@pytest.mark.parametrize(
    "collision,terminal", [("knots", "free"), ("path", "free"), ("path", "rest"), ("knots", "rest")]
)
def test_verify_equals_reference(collision, terminal):
    cfg = FreeFlyerConfig(n_steps=5, n_obstacles=3, collision=collision, terminal=terminal)
    pinned = PinnedProblem(cfg, 3)
    rng = np.random.default_rng(3)
    kinds, feasible = set(), 0
    for trial in range(150):
        scene = tiny_scene(rng, cfg, n_boxes=3)
        if trial % 3 == 0:  # a pinned optimum (feasible when the solve succeeds)
            b, p = scene.boxes, scene.x0[:2]  # per box, a face the start lies beyond
            ok = np.stack([p[0] <= b[:, 0], p[0] >= b[:, 1], p[1] <= b[:, 2], p[1] >= b[:, 3]], axis=1)
            y = np.ones((3, cfg.n_steps, 4))
            y[np.arange(3), :, ok.argmax(axis=1)] = 0.0
            sol = pinned.solve(y, scene)
            if not sol.optimal:
                continue
            x, u = sol.x.copy(), sol.u.copy()
        else:  # random inputs rolled out from the start, often through the boxes
            u = rng.uniform(-1, 1, size=(cfg.n_steps, 2)) * cfg.umax * rng.choice([0.3, 1.0, 1.5])
            x = _rollout(cfg, scene.x0, u)
        mode = rng.integers(5)
        if mode == 1:
            x = x + rng.normal(0, rng.choice([1e-7, 1e-5, 1e-3]), size=x.shape)
        elif mode == 2:
            u = u + rng.normal(0, 1e-3, size=u.shape)
        elif mode == 3:
            x[rng.integers(1, len(x)), :2] = scene.boxes[0, [0, 2]] + 1e-3  # a knot inside box 0
        a, b = fast.verify(cfg, scene, x, u), ref.verify(cfg, scene, x, u)
        assert a == b
        feasible += not a
        kinds |= {v.kind for v in a}
        assert np.array_equal(
            fast.face_distances(x[1:, :2], scene.boxes), ref.face_distances(x[1:, :2], scene.boxes)
        )
        assert np.array_equal(
            fast.path_depth(x, u, cfg.dt, scene.boxes), ref.path_depth(x, u, cfg.dt, scene.boxes)
        )
        assert fast.verify(cfg, scene, x, u, tol=1.0) == ref.verify(cfg, scene, x, u, tol=1.0)
    assert feasible >= 10
    assert {"dynamics", "collision", "input"} <= kinds
    if collision == "path":
        assert "path" in kinds
    # shapes, non-finite values and a scene without boxes
    empty = scene.with_boxes(np.zeros((0, 4)))
    for xs, us, sc in [(x[:-1], u, scene), (np.where(x > 0, np.nan, x), u, scene), (x, u, empty)]:
        assert fast.verify(cfg, sc, xs, us) == ref.verify(cfg, sc, xs, us)
