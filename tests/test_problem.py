import numpy as np
import pytest

from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.micp import ScipSettings, solve_micp
from coco_core.systems.free_flyer.pinned import PinnedProblem
from coco_core.systems.free_flyer.problem import Formulation, Scene
from coco_core.systems.free_flyer.sampler import SamplerConfig, sample_scene
from coco_core.systems.free_flyer.verify import trajectory_cost, verify
from tests.oracles import brute_force, independent_pinned_cost, tiny_scene

CFG = FreeFlyerConfig()


def tiny_instances(n_steps: int, count: int, seed: int):
    cfg = FreeFlyerConfig(n_steps=n_steps, n_obstacles=2)
    rng = np.random.default_rng(seed)
    return cfg, [tiny_scene(rng, cfg) for _ in range(count)]


@pytest.mark.parametrize("n_steps,count,seed", [(2, 16, 0), (3, 6, 1)])
def test_scip_equals_brute_force(n_steps, count, seed):
    cfg, scenes = tiny_instances(n_steps, count, seed)
    changed = 0
    for scene in scenes:
        sol = solve_micp(cfg, scene)
        ref, _ = brute_force(cfg, scene)
        free = solve_micp(cfg, scene.with_boxes(np.zeros((0, 4))))
        if np.isinf(ref):
            assert sol.status == "infeasible"
            continue
        assert sol.status == "optimal"
        assert abs(sol.cost - ref) <= 1e-5 * max(1.0, abs(ref)), (sol.cost, ref)
        assert verify(cfg, scene, sol.x, sol.u) == []
        assert abs(trajectory_cost(cfg, scene, sol.x, sol.u) - sol.cost) <= 1e-6 * max(1.0, sol.cost)
        changed += free.cost < sol.cost * (1 - 1e-4)
    assert changed >= count // 3, f"boxes changed the optimum in only {changed} of {count} instances"


@pytest.mark.parametrize(
    "cost,big_m", [("quadratic", 100.0), ("norm", 100.0), ("quadratic", "tight"), ("quadratic", 0.3)]
)
def test_pinned_problem_equals_independent_model(cost, big_m):
    """The formulation's pinned problem against one typed from the constants alone, on random
    pins: a constraint the formulation adds or drops changes a cost or a verdict here. An M of
    0.3 is not implied by the table, so the full big-M rows must be used (and are compared)."""
    cfg = FreeFlyerConfig(n_steps=3, n_obstacles=2, cost=cost, big_m=big_m)
    rng = np.random.default_rng(7)
    pinned = PinnedProblem(cfg, 2)
    verdicts, compact = set(), set()
    for _ in range(40):
        scene = tiny_scene(rng, cfg)
        # enforce, per (box, step), a face the start satisfies, or now and then a random one;
        # sometimes a second face too (of the other axis, or the opposite one: infeasible)
        b, p = scene.boxes, scene.x0[:2]
        ok = np.stack([p[0] <= b[:, 0], p[0] >= b[:, 1], p[1] <= b[:, 2], p[1] >= b[:, 3]], axis=1)
        y = np.ones((2, 3, 4))
        for j in range(2):
            for t in range(3):
                faces = np.flatnonzero(ok[j]) if rng.random() < 0.8 and ok[j].any() else np.arange(4)
                y[j, t, rng.choice(faces)] = 0
                if rng.random() < 0.08:
                    y[j, t, rng.integers(4)] = 0
        ours = pinned.solve(y, scene)
        compact.add(pinned.compact)
        ref = independent_pinned_cost(cfg, scene, y, big_m if big_m == 0.3 else None)
        verdicts.add(np.isfinite(ref))
        if np.isinf(ref):
            assert ours.status == "infeasible"
        else:
            assert ours.optimal and abs(ours.cost - ref) <= 1e-5 * max(1.0, ref), (ours.cost, ref)
    assert verdicts == {True, False}
    assert compact == ({False} if big_m == 0.3 else {True})


@pytest.mark.parametrize("cost", ["quadratic", "norm"])
def test_views_agree(cost):
    """SCIP, the pinned Clarabel problem and the cvxpy view give one optimum."""
    cfg = CFG.replace(cost=cost)
    for i in range(6):
        scene = sample_scene(i, 11, cfg)
        sol = solve_micp(cfg, scene)
        if not sol.optimal:
            continue
        assert verify(cfg, scene, sol.x, sol.u) == []
        pinned = PinnedProblem(cfg, scene.n_obstacles).solve(sol.y, scene)
        assert pinned.optimal and abs(pinned.cost - sol.cost) <= 1e-5 * max(1, sol.cost)
        prob, _, _ = Formulation(cfg, scene).to_cvxpy(sol.y)
        prob.solve(solver="CLARABEL")
        assert abs(prob.value - sol.cost) <= 1e-5 * max(1, sol.cost)


def test_tight_big_m_keeps_optima():
    tight = CFG.replace(big_m="tight")
    for i in range(8):
        scene = sample_scene(i, 3, CFG)
        a, b = solve_micp(CFG, scene), solve_micp(tight, scene)
        assert a.status == b.status
        if a.optimal:
            assert abs(a.cost - b.cost) <= 1e-5 * max(1, a.cost)


def test_tuned_settings_keep_default_optima():
    for i in range(10):
        scene = sample_scene(i, 5, CFG)
        a = solve_micp(CFG, scene, ScipSettings(preset="tuned"))
        b = solve_micp(CFG, scene, ScipSettings(preset="default", gap=1e-6))
        assert a.status == b.status
        if a.optimal:
            assert abs(a.cost - b.cost) <= 1e-4 * max(1, b.cost)


def test_time_limit_is_a_status_not_a_crash():
    scene = sample_scene(0, 0, CFG)
    sol = solve_micp(CFG, scene, ScipSettings(time_limit=1e-4))
    assert sol.status in ("time_limit", "optimal", "infeasible")


def _feasible_solution():
    for i in range(20):
        scene = sample_scene(i, 0, CFG)
        sol = solve_micp(CFG, scene)
        if sol.optimal and len(scene.boxes):
            return scene, sol
    raise AssertionError("no feasible scene")


def test_verifier_flags_each_planted_violation():
    scene, sol = _feasible_solution()
    x, u = sol.x.copy(), sol.u.copy()
    assert not verify(CFG, scene, x, u)

    def kinds(x2, u2, s=scene):
        return {v.kind for v in verify(CFG, s, x2, u2)}

    bad = x.copy()
    bad[0, 0] += 1e-3
    assert "initial" in kinds(bad, u)
    bad = u.copy()
    bad[2] += 1e-3
    assert "dynamics" in kinds(x, bad)
    bad = x.copy()
    bad[3, 2] = CFG.vel_max + 1e-3
    assert "bounds" in kinds(bad, u)
    bad_u = u.copy()
    bad_u[1] = [CFG.umax, CFG.umax]
    assert "input" in kinds(x, bad_u)
    # Plant a box around knot 3: the trajectory passes through it.
    p = x[3, :2]
    boxed = scene.with_boxes(np.vstack([scene.boxes, [p[0] - 0.01, p[0] + 0.01, p[1] - 0.01, p[1] + 0.01]]))
    assert kinds(x, u, boxed) == {"collision"}
    assert "shape" in kinds(x[:-1], u)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"x0": [np.nan, 1, 0, 0]}, "x0 contains NaN"),
        ({"xg": [np.inf, 1, 0, 0]}, "xg contains NaN or inf"),
        ({"x0": [1, 1, 0]}, r"x0 must have shape \(4\)"),
        ({"boxes": [[1, 2, 3]]}, r"boxes must have shape \(nx4\)"),
        ({"boxes": [[2, 1, 0, 1]]}, r"boxes\[0\]: x_min"),
        ({"boxes": [[0, 1, 1, 1]]}, r"boxes\[0\]: y_min"),
        ({"boxes": [[0.5, 1.5, 0.5, 1.5]]}, "x0 position .* inside boxes"),
        ({"x0": [-0.1, 1, 0, 0]}, r"x0\[0\] \(p_x"),
        ({"x0": [1, 1, 0.5, 0]}, r"x0\[2\] \(v_x"),
        ({"boxes": [[2, 2.5, 2, 2.5], [10, 11, 0.5, 1]]}, r"boxes\[1\] .* wholly outside the table"),
        ({"boxes": [[-3, -1, 0.5, 1]]}, "wholly outside the table"),
        ({"boxes": [[200, 250, 120, 150]]}, "wholly outside the table"),  # centimetres
        ({"boxes": [[2, 150, 0.5, 1]]}, r"x_max = 150.0 is more than big_m = 100"),
        ({"boxes": [[-99, 0.5, 2, 2.5]]}, r"x_min = -99.0 is more than big_m"),
    ],
)
def test_bad_scenes_raise(kwargs, match):
    base = {"x0": [1.0, 1.0, 0.0, 0.0], "xg": list(CFG.goal), "boxes": [[2.0, 2.5, 2.0, 2.5]]}
    base.update(kwargs)
    with pytest.raises(ValueError, match=match):
        Scene(config=CFG, **base)


@pytest.mark.parametrize(
    "field,value",
    [
        ("dt", 0.0),
        ("dt", -1.0),
        ("umax", 0.0),
        ("dt", float("nan")),
        ("n_steps", 0),
        ("cost", "l1"),
        ("big_m", -5.0),
        ("pos_max", (1.0, -1.0)),
    ],
)
def test_bad_configs_raise(field, value):
    with pytest.raises(ValueError, match=field):
        CFG.replace(**{field: value})


def test_bad_sampler_configs_raise():
    from coco_core.systems.free_flyer.sampler import SamplerConfig

    with pytest.raises(ValueError, match="group_size"):
        SamplerConfig(group_size=0)


@pytest.mark.parametrize("big_m", [100.0, 5.0, "tight"])
def test_big_m_holds_for_every_accepted_box(big_m):
    """Every box Scene.check accepts gets faces whose relaxed row holds on the whole table (so a
    relaxed face never cuts off a point of it), whatever its size or position."""
    from coco_core.systems.free_flyer.problem import FACE_AXIS, FACE_SIGN, face_offsets

    cfg = CFG.replace(big_m=big_m)
    rng = np.random.default_rng(4)
    lo = rng.uniform(-150, 150, size=(4000, 2)) * rng.choice([1e-2, 1.0], size=(4000, 1))
    side = rng.exponential(2.0, size=(4000, 2)) * rng.choice([1e-2, 1.0, 30.0], size=(4000, 1))
    boxes = np.stack([lo[:, 0], lo[:, 0] + side[:, 0], lo[:, 1], lo[:, 1] + side[:, 1]], axis=1)
    x0 = [0.0, 0.0, 0.0, 0.0]
    accepted = []
    for b in boxes:
        try:
            Scene(x0, cfg.goal, [b], cfg)
        except ValueError as exc:
            assert "big_m" in str(exc) or "outside the table" in str(exc) or "inside boxes" in str(exc)
            continue
        accepted.append(b)
    accepted = np.array(accepted)
    assert 50 < len(accepted) < len(boxes)
    h, m = face_offsets(cfg, accepted)
    h, m = h.reshape(len(accepted), -1, 4)[:, 0], m.reshape(len(accepted), -1, 4)[:, 0]
    px, py = cfg.pos_max
    for corner in ([0, 0], [px, 0], [0, py], [px, py]):  # rows are linear: corners suffice
        lhs = FACE_SIGN * np.asarray(corner, float)[FACE_AXIS]
        assert np.all(lhs - h <= m + 1e-9), big_m
    # and the scene with a box just inside the limit is still feasible in the MICP
    edge = Scene([0.2, 0.2, 0, 0], cfg.goal, [[1.0, 1.5, 1.0, 1.5], [3.0, 99.0, 0.1, 0.2]], CFG)
    assert solve_micp(CFG, edge).optimal


def test_any_number_of_boxes():
    for n in (0, 1, 3, 12):
        scene = sample_scene(0, 2, CFG, n_obstacles=n)
        assert scene.n_obstacles == n
        sol = solve_micp(CFG, scene)
        if sol.optimal:
            assert sol.y.shape == (n, CFG.n_steps, 4)
            assert not verify(CFG, scene, sol.x, sol.u)


def test_sampler_is_faithful_and_deterministic():
    sc = SamplerConfig()
    scenes = [sample_scene(i, 7, CFG) for i in range(200)]
    again = sample_scene(123, 7, CFG)
    assert np.array_equal(again.boxes, scenes[123].boxes) and np.array_equal(again.x0, scenes[123].x0)
    assert not np.array_equal(sample_scene(123, 8, CFG).boxes, scenes[123].boxes)
    sides = np.concatenate([s.boxes[:, [1, 3]] - s.boxes[:, [0, 2]] for s in scenes])
    lo, hi = sc.side_min + 2 * sc.inflate, sc.side_max + 2 * sc.inflate
    assert sides.min() >= lo - 1e-12 and sides.max() <= hi + 1e-12
    for s in scenes:
        assert s.boxes.shape == (CFG.n_obstacles, 4)
        assert s.boxes_containing(s.x0[:2]).size == 0
        assert np.all(np.abs(s.x0[2:]) <= CFG.vel_max)
        assert np.array_equal(s.xg, CFG.goal)
    # box sets are shared within a group, not across groups
    assert np.array_equal(scenes[0].boxes, scenes[1].boxes)
    assert not np.array_equal(scenes[1].boxes, scenes[2].boxes)
    rand = sample_scene(0, 7, CFG, SamplerConfig(random_goal=True))
    assert not np.array_equal(rand.xg, CFG.goal)
