"""The condensed pinned solve (the default for the quadratic cost) against the conic Clarabel
form it replaced, which stays the reference: same verdicts, costs within 1e-6 relative, and
every optimum passes the independent verifier."""

from pathlib import Path

import numpy as np
import pytest

from coco_core.config import FreeFlyerConfig
from coco_core.pinned import ClarabelSettings, PinnedProblem
from coco_core.verify import trajectory_cost, verify
from tests.oracles import tiny_scene

#: the reference solved tightly, so that the comparison measures the condensed solve's error
REF = ClarabelSettings(tol=1e-10, tol_ktratio=1e-9, max_iter=100)


def _agree(config, scene, y, fast: PinnedProblem, ref: PinnedProblem) -> str:
    a, b = fast.solve(y, scene), ref.solve(y, scene)
    assert a.status == b.status, (a.status, b.status, a.info, b.info)
    if a.optimal:
        assert abs(a.cost - b.cost) <= 1e-6 * max(1.0, abs(b.cost)), (a.cost, b.cost)
        assert verify(config, scene, a.x, a.u) == []
        assert abs(trajectory_cost(config, scene, a.x, a.u) - a.cost) <= 1e-9 * max(1.0, a.cost)
    return a.status


@pytest.mark.parametrize(
    "collision,terminal,big_m",
    [("knots", "free", 100.0), ("path", "rest", 100.0), ("path", "free", "tight"), ("knots", "rest", 0.3)],
)
def test_condensed_matches_conic_on_random_pins(collision, terminal, big_m):
    """Random pins on small scenes: faces the start satisfies, random ones, now and then two per
    (box, step); feasible and infeasible verdicts must both occur."""
    cfg = FreeFlyerConfig(n_steps=4, n_obstacles=3, collision=collision, terminal=terminal, big_m=big_m)
    fast = PinnedProblem(cfg, 3, screen=False)
    ref = PinnedProblem(cfg, 3, screen=False, condensed=False, settings=REF)
    assert fast._cond is not None and ref._cond is None
    rng = np.random.default_rng(5)
    seen = set()
    for _ in range(60):
        scene = tiny_scene(rng, cfg, n_boxes=3)
        b, p = scene.boxes, scene.x0[:2]
        ok = np.stack([p[0] <= b[:, 0], p[0] >= b[:, 1], p[1] <= b[:, 2], p[1] >= b[:, 3]], axis=1)
        y = np.ones((3, cfg.n_steps, 4))
        for j in range(3):
            for t in range(cfg.n_steps):
                faces = np.flatnonzero(ok[j]) if rng.random() < 0.85 and ok[j].any() else np.arange(4)
                y[j, t, rng.choice(faces)] = 0
                if rng.random() < 0.05:
                    y[j, t, rng.integers(4)] = 0
        seen.add(_agree(cfg, scene, y, fast, ref))
    assert {"optimal", "infeasible"} <= seen


def test_condensed_known_answers():
    """The committed Figure-2 test problems' own strategies: the pinned optimum is the MICP
    optimum SCIP stored, and the condensed and conic solves agree on it."""
    root = Path("data/paper")
    if not (root / "manifest.json").exists():
        pytest.skip("the paper's data set is not here")
    from coco_core.data import load_dataset

    test = load_dataset(root, "test")
    n_obs = test.obstacles.shape[1]
    fast = PinnedProblem(test.config, n_obs)
    ref = PinnedProblem(test.config, n_obs, condensed=False, settings=REF)
    for i in range(0, 2000, 20):
        scene = test.scene(i)
        assert _agree(test.config, scene, test.y[i], fast, ref) == "optimal"
        sol = fast.solve(test.y[i], scene)
        assert abs(sol.cost - test.cost[i]) <= 1e-5 * max(1.0, test.cost[i])
