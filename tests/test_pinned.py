"""The condensed pinned solve (the default for the quadratic cost) against the conic Clarabel
form it replaced, which stays the reference: same verdicts, costs within 1e-6 relative, and
every optimum passes the independent verifier."""

from pathlib import Path

import numpy as np
import pytest

from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.pinned import ClarabelSettings, PinnedProblem
from coco_core.systems.free_flyer.problem import Formulation, Scene
from coco_core.systems.free_flyer.verify import trajectory_cost, verify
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
    from coco_core.systems.free_flyer.data import load_dataset

    test = load_dataset(root, "test")
    n_obs = test.obstacles.shape[1]
    fast = PinnedProblem(test.config, n_obs)
    ref = PinnedProblem(test.config, n_obs, condensed=False, settings=REF)
    for i in range(0, 2000, 20):
        scene = test.scene(i)
        assert _agree(test.config, scene, test.y[i], fast, ref) == "optimal"
        sol = fast.solve(test.y[i], scene)
        assert abs(sol.cost - test.cost[i]) <= 1e-5 * max(1.0, test.cost[i])


def _random_scene(rng, cfg, n_boxes):
    """Boxes anywhere on (and partly off) the table, overlapping now and then; a start outside."""
    table = np.array(cfg.pos_max)
    while True:
        lo = rng.uniform(-0.2, table - 0.1, size=(n_boxes, 2))
        side = rng.uniform(0.05, 0.9, size=(n_boxes, 2))
        boxes = np.stack([lo[:, 0], lo[:, 0] + side[:, 0], lo[:, 1], lo[:, 1] + side[:, 1]], axis=1)
        x0 = np.r_[rng.uniform(0, table), rng.uniform(-cfg.vel_max, cfg.vel_max, 2)]
        xg = np.r_[rng.uniform(0, table), 0.0, 0.0]
        try:
            return Scene(x0, xg, boxes, cfg)
        except ValueError:
            continue


@pytest.mark.parametrize(
    "collision,terminal,big_m",
    [("knots", "free", 100.0), ("path", "rest", 100.0), ("path", "free", "tight"), ("knots", "free", 0.3)],
)
def test_load_fast_path_equals_formulation(collision, terminal, big_m):
    """PinnedProblem.load reads the boxes' face offsets without a Formulation: per binary they
    equal the Formulation's h, M (and so every candidate's h + M y and the compact verdict);
    the condensed problem's and the screen's per-scene data equal the formulas they replaced."""
    cfg = FreeFlyerConfig(n_steps=5, n_obstacles=4, collision=collision, terminal=terminal, big_m=big_m)
    p = PinnedProblem(cfg, 4)
    n = cfg.n_steps
    rng = np.random.default_rng(11)
    for _ in range(40):
        scene = _random_scene(rng, cfg, 4)
        p.load(scene)
        assert p._form is None  # not built on load
        form = Formulation(cfg, scene, p.structure)
        h = np.broadcast_to(p._h, (4, n, 4)).ravel()
        m = np.broadcast_to(p._m, (4, n, 4)).ravel()
        assert np.array_equal(h, form.h_bin) and np.array_equal(m, form.m_bin)
        relaxed = (form.h_bin + form.m_bin).reshape(-1, 4)
        assert p.compact == bool(np.all(relaxed >= p._reach - 1e-9))
        y = (rng.random((4, n, 4)) < 0.7).astype(float)
        assert np.array_equal((p._h + p._m * y).ravel(), form.h_bin + form.m_bin * y.ravel())
        assert np.array_equal(p.form.h, form.h) and p.form is p.form
        # the condensed problem's scene data, as first written (np.tile of the goal)
        c = p._cond
        f = c.F @ scene.x0
        dx = f - np.tile(scene.xg, n)
        d0 = scene.x0 - scene.xg
        assert np.array_equal(c.g, c.Sq2 @ dx) and np.array_equal(c.f_pos, f[c.pos].reshape(n, 2))
        assert c.const == float(dx @ (np.tile(c.q_diag, n) * dx) + d0 @ (c.q_diag * d0))
        assert np.array_equal(c.b[c.up_v], cfg.vel_max - f[c.vel])
        # the screen's reach, as first written
        t = np.arange(cfg.n_knots)[:, None]
        v0, dv = scene.x0[2:], cfg.dt * cfg.umax
        v_hi, v_lo = np.minimum(v0 + t * dv, cfg.vel_max), np.maximum(v0 - t * dv, -cfg.vel_max)
        hi = np.cumsum(0.5 * cfg.dt * (v_hi[:-1] + v_hi[1:]), axis=0)
        lo = np.cumsum(0.5 * cfg.dt * (v_lo[:-1] + v_lo[1:]), axis=0)
        assert np.array_equal(p.screen.hi, np.minimum(scene.x0[:2] + hi, cfg.x_max[:2]))
        assert np.array_equal(p.screen.lo, np.maximum(scene.x0[:2] + lo, cfg.x_min[:2]))
    with pytest.raises(ValueError, match="number of boxes"):
        p.load(_random_scene(rng, cfg, 3))


@pytest.mark.parametrize("collision", ["knots", "path"])
def test_rejects_classes_equals_rejects(collision):
    """The screen's per-dictionary form (masks built once, strategies as (box, class) indices)
    gives exactly the verdicts of ``rejects`` on the gathered strategies."""
    from coco_core.systems.free_flyer.pinned import PositionScreen

    cfg = FreeFlyerConfig(n_steps=5, n_obstacles=4, collision=collision)
    screen, rng = PositionScreen(cfg), np.random.default_rng(2)
    held = rng.random((60, cfg.n_steps, 4)) < rng.uniform(0.1, 0.6, size=(60, 1, 1))
    masks = screen.class_masks(held)
    verdicts = set()
    for _ in range(30):
        scene = _random_scene(rng, cfg, 4)
        screen.load(scene)
        rows, cls = rng.integers(4, size=50), rng.integers(60, size=50)
        want = screen.rejects(scene.boxes[rows], held[cls])
        assert np.array_equal(screen.rejects_classes(scene.boxes, masks, rows, cls), want)
        verdicts |= set(want.tolist())
    assert verdicts == {True, False}
