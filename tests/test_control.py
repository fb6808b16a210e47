"""The path-safe formulation and the receding-horizon controller."""

import itertools
import threading

import numpy as np
import pytest

from coco_core.control import (
    RECOVERY_DEPTH,
    STATE_TOL,
    CocoPlanner,
    Controller,
    Plan,
    ScipPlanner,
    brake_inputs,
    check_continuation,
    rollout,
)
from coco_core.learn.protocols import GroupRanker
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.micp import solve_micp
from coco_core.systems.free_flyer.pinned import PinnedProblem
from coco_core.systems.free_flyer.problem import Scene
from coco_core.systems.free_flyer.strategies import StrategyDictionary, masks_from_faces, strategy_masks
from coco_core.systems.free_flyer.verify import face_distances, path_depth, verify
from tests.oracles import brute_force, independent_pinned_cost, tiny_scene

KNOTS = FreeFlyerConfig(n_steps=3, n_obstacles=1)
PATH = KNOTS.replace(collision="path")
REST = PATH.replace(terminal="rest")
# A crafted corner: the knot-only optimum goes through the box's lower-left corner.
CORNER = dict(x0=[1.15, 0.25, 0.2, 0.1], xg=[2.0, 1.4, 0.0, 0.0], boxes=[[1.2, 1.6, 0.5, 1.1]])


def sampled_depth(x, u, dt, boxes, n=4001):
    """Deepest point inside any box along the path, from n samples per step."""
    s = np.linspace(0, dt, n)[:, None]
    worst = -np.inf
    for t in range(len(u)):
        p = x[t, :2] + x[t, 2:] * s + 0.5 * u[t] * s * s
        for b in np.asarray(boxes):
            d = np.minimum.reduce([p[:, 0] - b[0], b[1] - p[:, 0], p[:, 1] - b[2], b[3] - p[:, 1]])
            worst = max(worst, float(d.max()))
    return worst


def test_margin_is_the_chord_to_parabola_bound():
    c = FreeFlyerConfig(collision="path")
    assert c.path_margin == pytest.approx(c.umax * c.dt**2 / 8) and 0.0084 < c.path_margin < 0.0085
    assert FreeFlyerConfig().path_margin == 0.0
    assert "collision" not in FreeFlyerConfig().to_dict()  # old manifests and checkpoints unchanged
    assert FreeFlyerConfig.from_dict(c.to_dict()) == c
    with pytest.raises(ValueError, match="collision"):
        FreeFlyerConfig(collision="segments")
    with pytest.raises(ValueError, match="terminal"):
        FreeFlyerConfig(terminal="stop")


def test_knot_formulation_cuts_the_corner_the_path_one_refuses():
    knot = solve_micp(KNOTS, Scene(**CORNER, config=KNOTS))
    path = solve_micp(PATH, Scene(**CORNER, config=PATH))
    assert knot.optimal and path.optimal
    assert verify(KNOTS, Scene(**CORNER, config=KNOTS), knot.x, knot.u) == []
    cut = sampled_depth(knot.x, knot.u, KNOTS.dt, CORNER["boxes"])
    assert cut > 0.05  # through the box by centimetres, between two knots outside it
    kinds = {v.kind for v in verify(PATH, Scene(**CORNER, config=PATH), knot.x, knot.u)}
    assert kinds == {"path"}
    assert sampled_depth(path.x, path.u, PATH.dt, CORNER["boxes"]) <= 1e-6
    assert verify(PATH, Scene(**CORNER, config=PATH), path.x, path.u) == []
    assert path.cost >= knot.cost - 1e-6  # safety costs something, never less


def test_path_depth_is_exact_against_dense_sampling():
    rng = np.random.default_rng(0)
    eps = 0.3 * 0.75 / 20000  # the sampled maximum is below the true one by <= speed * spacing
    for k in range(300):
        x = np.r_[rng.uniform(0, 2, 2), rng.uniform(-0.2, 0.2, 2)]
        u = rng.uniform(-0.12, 0.12, (1, 2))
        xs = rollout(FreeFlyerConfig(), x, u)
        if k % 2:  # a box anywhere: exact or a negative upper bound
            lo = rng.uniform(0, 2, 2)
        else:  # a box around a point of the path: within reach, so exact
            s = rng.uniform(0, 0.75)
            back = rng.uniform(0.01, 0.3, 2)
            lo = x[:2] + x[2:] * s + 0.5 * u[0] * s * s - back
        size = rng.uniform(0.05, 0.5, 2) + (0 if k % 2 else back)
        box = np.array([[lo[0], lo[0] + size[0], lo[1], lo[1] + size[1]]])
        got = path_depth(xs, u, 0.75, box).max()
        dense = sampled_depth(xs, u, 0.75, box, n=20001)
        assert dense - 1e-12 <= got <= max(dense, 0.0) + eps
        if k % 2 == 0:
            assert got <= dense + eps


def test_path_safe_solutions_stay_out_under_dense_sampling():
    rng = np.random.default_rng(3)
    n_checked = 0
    for _ in range(12):
        scene = tiny_scene(rng, REST.replace(n_obstacles=2), n_boxes=2)
        sol = solve_micp(REST.replace(n_obstacles=2), scene)
        if not sol.optimal:
            continue
        n_checked += 1
        assert sampled_depth(sol.x, sol.u, REST.dt, scene.boxes) <= 1e-6
        assert np.abs(sol.x[-1, 2:]).max() <= 1e-6  # terminal rest
    assert n_checked >= 6


def test_path_micp_matches_brute_force():
    rng = np.random.default_rng(4)
    cfg = PATH.replace(n_steps=2)
    for _ in range(5):
        scene = tiny_scene(rng, cfg, n_boxes=1)
        best, _ = brute_force(cfg, scene)
        sol = solve_micp(cfg, scene)
        if np.isfinite(best):
            assert sol.optimal and sol.cost == pytest.approx(best, rel=1e-4, abs=1e-6)
        else:
            assert sol.status == "infeasible"


def test_path_pinned_matches_independent_model_and_screen_is_a_relaxation():
    rng = np.random.default_rng(5)
    cfg = REST.replace(n_obstacles=2)
    screened = PinnedProblem(cfg, 2)
    plain = PinnedProblem(cfg, 2, screen=False)
    n_feasible = n_rejected = 0
    for _ in range(16):
        scene = tiny_scene(rng, cfg, n_boxes=2)
        sol = solve_micp(cfg, scene)
        if not sol.has_point:
            continue
        y = sol.y.astype(float)  # the optimum's pins, a few of them flipped
        flip = rng.random(y.shape) < 0.06
        y[flip] = 1 - y[flip]
        want = independent_pinned_cost(cfg, scene, y)
        got = plain.solve(y, scene)
        scr = screened.solve(y, scene)
        if np.isfinite(want):
            n_feasible += 1
            assert got.optimal and got.cost == pytest.approx(want, rel=1e-4, abs=1e-6)
            assert scr.optimal  # the screen never rejects a feasible candidate
            assert verify(cfg, scene, got.x, got.u) == []
        else:
            assert not got.optimal and not scr.optimal
            n_rejected += "screened" in scr.info
    assert n_feasible >= 4 and n_rejected >= 1


def test_path_strategy_pins_reproduce_the_optimum():
    rng = np.random.default_rng(6)
    cfg = REST.replace(n_obstacles=2)
    pinned = PinnedProblem(cfg, 2)
    for _ in range(8):
        scene = tiny_scene(rng, cfg, n_boxes=2)
        sol = solve_micp(cfg, scene)
        if not sol.optimal:
            continue
        masks = strategy_masks(sol.x, scene.boxes, config=cfg)
        relax = np.stack([(int(m) >> np.arange(cfg.n_steps * 4)) & 1 for m in masks]).astype(float)
        again = pinned.solve(relax, scene)
        assert again.optimal and again.cost == pytest.approx(sol.cost, rel=1e-5, abs=1e-6)


# -- the controller ---------------------------------------------------------------------------


def small_scene():
    return Scene(**CORNER, config=REST)


def run(ctl, config, x0, steps, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    x, out = np.asarray(x0, float), []
    boxes = ctl._boxes
    for _ in range(steps):
        u, info = ctl.step(x + rng.normal(0, noise, 4) if noise else x)
        assert np.hypot(*u) <= config.umax * (1 + 1e-9)
        x_next = rollout(config, x, np.asarray(u)[None])[-1]
        depth = path_depth(np.stack([x, x_next]), np.asarray(u)[None], config.dt, boxes).max()
        out.append((info, depth))
        x = x_next
    return x, out


def test_scip_controller_reaches_the_goal_without_collisions():
    ctl = Controller(ScipPlanner(REST, capped=False), budget=60.0)
    scene = small_scene()
    ctl.reset(obstacles=scene.boxes, goal=scene.xg)
    x, out = run(ctl, REST, scene.x0, 14)
    assert all(info["status"] == "planned" for info, _ in out)
    assert max(d for _, d in out) <= 1e-6
    assert np.hypot(*(x[:2] - scene.xg[:2])) < 0.05 and np.hypot(*x[2:]) < 0.02
    u, info = ctl.step(x)
    assert info["plan"][0].shape == (REST.n_steps + 1, 4) and info["time_s"] > 0


class Flaky:
    """A real plan once, then garbage: 'verified' plans through the box, or nothing."""

    def __init__(self, config, seed=0):
        self.config, self.inner = config, ScipPlanner(config, capped=False)
        self.rng, self.calls = np.random.default_rng(seed), 0

    def warm_up(self, scene):
        pass

    def plan(self, scene, extra, budget, extra_at=1):
        self.calls += 1
        if self.calls == 1:
            return self.inner.plan(scene, extra, budget)
        if self.rng.random() < 0.5:
            return Plan(False)
        u = self.rng.uniform(-1, 1, (self.config.n_steps, 2)) * self.config.umax
        return Plan(True, rollout(self.config, scene.x0, u), u, None)


def test_garbage_plans_never_collide_the_fallback_carries_the_loop():
    scene = small_scene()
    for seed in range(3):
        ctl = Controller(Flaky(REST, seed), budget=60.0)
        ctl.reset(obstacles=scene.boxes, goal=scene.xg)
        _, out = run(ctl, REST, scene.x0, 12)
        assert max(d for _, d in out) <= 1e-6
        assert all(info["safe"] for info, _ in out)
        statuses = {info["status"] for info, _ in out}
        assert "fallback" in statuses and "stop" not in statuses


class GarbageNet(GroupRanker):
    """A predictor whose network outputs noise."""

    def __init__(self, config, seed=0):
        rng = np.random.default_rng(seed)
        y = rng.integers(0, 2, size=(64, 1, config.n_steps, 4)).astype(np.int8)
        self.dictionary = StrategyDictionary.fit(masks_from_faces(y.astype(bool)), y)
        self.rng, self.config = rng, config

    def group_log_probs(self, scene, timings=None):
        return np.log(self.rng.dirichlet(np.ones(len(self.dictionary)), size=scene.n_obstacles))


@pytest.mark.parametrize("shift", [True, False])
def test_garbage_network_never_collides(shift):
    scene = small_scene()
    ctl = Controller(CocoPlanner(GarbageNet(REST), REST, time_budget=1.0), budget=1.0, shift_strategy=shift)
    ctl.reset(obstacles=scene.boxes, goal=scene.xg)
    _, out = run(ctl, REST, scene.x0, 12)
    assert max(d for _, d in out) <= 1e-6
    for info, _ in out:
        assert info["status"] in ("planned", "fallback", "stop")
        assert info["status"] != "stop" or info["safe"]


def test_shifted_strategy_plans_when_the_network_fails():
    """The garbage network rarely finds a plan on its own; the shifted previous strategy of
    the first (SCIP-like good) plan keeps planning every step."""
    scene = small_scene()
    planner = CocoPlanner(GarbageNet(REST, seed=1), REST, time_budget=1.0)
    ctl = Controller(planner, budget=1.0)
    ctl.reset(obstacles=scene.boxes, goal=scene.xg)
    first = solve_micp(REST, scene)
    ctl._plan_x, ctl._plan_u, ctl._plan_y, ctl._k = first.x, first.u, first.y, -1  # as if just planned
    x, out = run(ctl, REST, scene.x0, 10)
    assert all(info["status"] == "planned" for info, _ in out)
    assert sum(info["shifted"] for info, _ in out) >= 5


def test_noise_and_tolerances():
    scene = small_scene()
    ctl = Controller(ScipPlanner(REST, capped=False), budget=60.0)
    ctl.reset(obstacles=scene.boxes, goal=scene.xg)
    _, out = run(ctl, REST, scene.x0, 10, noise=1e-7)
    assert all(info["status"] in ("planned", "fallback") for info, _ in out)
    assert max(d for _, d in out) <= 1e-6
    # a millimetre of measurement noise: planned from the margin's face, still out of the box
    # by more than the noise
    ctl.reset(obstacles=scene.boxes, goal=scene.xg[:2])
    _, out = run(ctl, REST, scene.x0, 10, noise=1e-3, seed=2)
    assert max(d for _, d in out) <= 1e-3
    assert sum(info["status"] == "planned" for info, _ in out) >= 7
    box = scene.boxes[0]
    # 1e-9 inside a face, 1e-8 over a velocity bound: accepted, not refused
    for x in ([box[0] + 1e-9, 0.8, -0.05, 0.0], [0.5, 0.3, REST.vel_max + 1e-8, 0.0]):
        ctl.reset(obstacles=scene.boxes, goal=scene.xg)
        u, info = ctl.step(x)
        assert info["status"] in ("planned", "recover", "stop") and np.all(np.isfinite(u))
        assert "inside" not in info.get("reason", "") and "beyond its bound" not in info.get("reason", "")


def test_states_that_cannot_be_planned_from():
    scene = small_scene()
    ctl = Controller(ScipPlanner(REST, capped=False), budget=60.0)
    with pytest.raises(RuntimeError, match="reset"):
        ctl.step(scene.x0)
    ctl.reset(obstacles=scene.boxes, goal=scene.xg)
    inside = [1.4, 0.8, 0.1, -0.05]
    u, info = ctl.step(inside)
    assert info["status"] == "stop" and "inside box 0" in info["reason"]
    assert np.hypot(*u) <= REST.umax + 1e-12 and u @ np.array([0.1, -0.05]) < 0  # brakes
    u, info = ctl.step([1.2 - 2 * STATE_TOL, 0.8, 0.0, 0.0])
    assert info["status"] != "stop" or "inside" not in info["reason"]
    for bad, field in (([np.nan, 0, 0, 0], "p_x"), ([0, 0, np.inf, 0], "v_x"), ([0, 0, 0, -np.inf], "v_y")):
        with pytest.raises(ValueError, match=field):
            ctl.step(bad)
    with pytest.raises(ValueError, match="shape"):
        ctl.step([0.0, 1.0])
    u, info = ctl.step([0.5, 0.3, 0.5, 0.0])  # far beyond the velocity bound
    assert info["status"] == "stop" and "v_x" in info["reason"]


def test_braking_and_continuations():
    v = np.array([0.2, -0.15])
    u = brake_inputs(REST, v)
    assert np.all(np.hypot(u[:, 0], u[:, 1]) <= REST.umax + 1e-12)
    assert np.abs(rollout(REST, np.r_[1.0, 1.0, v], u)[-1, 2:]).max() < 1e-12
    boxes = np.array(CORNER["boxes"])
    ok, why, _, _ = check_continuation(REST, boxes, np.r_[1.1, 0.8, 0.2, 0.0], np.zeros((0, 2)))
    assert not ok and "box 0" in why  # braking from 0.2 m/s runs into the box
    ok, _, x_all, _ = check_continuation(REST, boxes, np.r_[0.5, 0.8, 0.0, 0.0], np.zeros((0, 2)))
    assert ok and len(x_all) == 1


def test_controller_load_checks_the_path_and_is_thread_safe():
    with pytest.raises(FileNotFoundError, match="not found"):
        Controller.load("models/none/coco.pt")
    scene = small_scene()
    ctl = Controller(ScipPlanner(REST, capped=False), budget=60.0)
    ctl.reset(obstacles=scene.boxes, goal=scene.xg)
    results, errors = [], []

    def work():
        try:
            for _ in range(3):
                results.append(ctl.step(scene.x0)[1]["status"])
        except Exception as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=work) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and results.count("planned") == 9


def test_committed_path_model_drives_the_loop():
    from coco_core.control import DEFAULT_MODEL

    if not DEFAULT_MODEL.exists():
        pytest.skip(f"{DEFAULT_MODEL} not trained yet (make coverage)")
    # a 50 ms budget: `make test` runs this beside the notebooks' work, and the point here is the
    # committed model in the loop, not its speed (the benchmarks time it)
    ctl = Controller.load(budget=0.05)
    assert ctl.config.collision == "path" and ctl.config.terminal == "rest"
    from coco_core.systems.free_flyer.sampler import sample_scene

    scene = sample_scene(3, (11, 1), ctl.config)
    ctl.reset(obstacles=scene.boxes, goal=scene.xg)
    _, out = run(ctl, ctl.config, scene.x0, 8)
    assert max(d for _, d in out) <= 1e-6
    assert sum(info["status"] == "planned" for info, _ in out) >= 6
    # the opt-in fused forward pass drives the same loop; an unknown engine is refused
    fused = Controller.load(budget=0.05, engine="fused")
    assert fused.planner.predictor.engine == "fused" and ctl.planner.predictor.engine == "numpy"
    fused.reset(obstacles=scene.boxes, goal=scene.xg)
    _, out = run(fused, fused.config, scene.x0, 8)
    assert max(d for _, d in out) <= 1e-6
    with pytest.raises(ValueError, match="engine must be one of"):
        Controller.load(engine="gpu")


def _unused():
    return itertools


def test_a_start_inside_the_path_margin_is_planned_from_its_face(monkeypatch):
    """1 mm inside the pushed-out margin (7.4 mm from the box): no face of the box can hold on
    the first segment as stated, so the plan starts from the margin's face; the inputs are then
    checked from the measured state, exactly."""
    import coco_core.control as control

    scene = small_scene()
    x0 = np.array([scene.boxes[0, 0] - REST.path_margin + 1e-3, 0.8, 0.0, 0.05])
    cases = ((0.0, None, "stop"), (0.0, control.RECOVERY_DEPTH, "recover"), (control.SNAP, 0.0, "planned"))
    for snap, depth, want in cases:
        monkeypatch.setattr(control, "SNAP", snap)
        ctl = Controller(ScipPlanner(REST, capped=False), budget=60.0, recovery_depth=depth)
        ctl.reset(obstacles=scene.boxes, goal=scene.xg)
        u, info = ctl.step(x0)
        assert info["status"] == want
        x1 = rollout(REST, x0, u[None])
        assert path_depth(x1, u[None], REST.dt, scene.boxes).max() <= 0


def test_inference_runs_on_one_thread_whatever_the_environment():
    import os
    import subprocess
    import sys

    code = (
        "import numpy, torch, threadpoolctl\n"
        "from coco_core.systems.free_flyer.config import FreeFlyerConfig\n"
        "from coco_core.systems.free_flyer.system import online_solver\n"
        "from tests.test_control import GarbageNet\n"
        "before = max(i['num_threads'] for i in threadpoolctl.threadpool_info() if i['user_api'] == 'blas')\n"
        "online_solver(GarbageNet(FreeFlyerConfig()), FreeFlyerConfig())\n"
        "after = [i['num_threads'] for i in threadpoolctl.threadpool_info() if i['user_api'] == 'blas']\n"
        "print(before, max(after), torch.get_num_threads())\n"
    )
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    env["OPENBLAS_NUM_THREADS"] = env["OMP_NUM_THREADS"] = "2"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    before, after, torch_threads = map(int, out.stdout.split())
    assert before == 2 and after == 1 and torch_threads == 1


class NoPlans:
    """A planner that never finds a plan."""

    config = REST

    def plan(self, scene, extra, budget, extra_at=1):
        return Plan(False)

    def warm_up(self, scene):
        pass


def test_without_a_plan_an_evasive_manoeuvre_replaces_an_unsafe_braking():
    boxes = np.array(CORNER["boxes"])
    x = np.array([1.031, 1.081, 0.192, -0.171])  # heading into the box's upper-left corner
    ok, *_ = check_continuation(REST, boxes, x, brake_inputs(REST, x[2:]))
    assert not ok  # braking straight runs into the box
    ctl = Controller(NoPlans(), budget=1.0)
    ctl.reset(obstacles=boxes, goal=CORNER["xg"])
    u, info = ctl.step(x)
    assert info["status"] == "stop" and info["manoeuvre"] == "evade" and info["safe"]
    assert np.hypot(*u) <= REST.umax * (1 + 1e-9)
    x_plan, u_plan = info["plan"]  # the continuation it verified, followed while no plan comes
    assert np.allclose(u_plan[0], u) and np.allclose(x_plan[0], x)
    xs = rollout(REST, x, u_plan)
    assert path_depth(xs, u_plan, REST.dt, boxes).max() <= 1e-6 and np.abs(xs[-1, 2:]).max() < 1e-9
    x1 = xs[1]
    u1, info1 = ctl.step(x1)
    assert info1["status"] == "fallback" and np.allclose(u1, u_plan[1])


# -- goals, updates, recovery, disturbance ------------------------------------------------------


def scip_controller(**kw):
    return Controller(ScipPlanner(REST, capped=False), budget=60.0, **kw)


def test_goals_inside_a_box_or_off_the_table_are_refused():
    scene = small_scene()
    ctl = scip_controller()
    with pytest.raises(ValueError, match="inside box 0"):
        ctl.reset(obstacles=scene.boxes, goal=[1.4, 0.8])
    with pytest.raises(ValueError, match="outside the table"):
        ctl.reset(obstacles=scene.boxes, goal=[REST.pos_max[0] + 0.1, 1.0])
    ctl.reset(obstacles=scene.boxes, goal=[1.4, 0.8], allow_goal_in_box=True)  # asked for
    ctl.reset(obstacles=scene.boxes, goal=scene.xg)
    with pytest.raises(ValueError, match="inside box 0"):  # a new box over the goal
        ctl.update(obstacles=[[1.9, 2.1, 1.3, 1.5]])
    with pytest.raises(RuntimeError, match="reset"):
        scip_controller().update(goal=scene.xg)


class GoalBlind:
    """A planner whose trained predictor has no goal input (as every committed model)."""

    def __init__(self, config, goal_input=False):
        self.config, self.inner = config, ScipPlanner(config, capped=False)
        self.predictor = type("P", (), {"hparams": {"goal_input": goal_input}, "config": config})()

    def plan(self, scene, extra, budget, extra_at=1):
        return self.inner.plan(scene, extra, budget)

    def warm_up(self, scene):
        pass


def test_a_goal_blind_model_refuses_a_goal_it_was_not_trained_for():
    boxes = [[1.2, 1.6, 0.5, 1.1]]
    ctl = Controller(GoalBlind(REST), budget=60.0)
    ctl.reset(obstacles=boxes)  # the trained goal: the config's
    ctl.reset(obstacles=boxes, goal=REST.goal[:2])
    ctl.reset(obstacles=boxes, goal=REST.goal[:2] + 0.005)  # the trained goal, written rounded
    with pytest.raises(ValueError, match="allow_untrained_goal"):
        ctl.reset(obstacles=boxes, goal=REST.goal[:2] + 0.02)
    with pytest.raises(ValueError, match="allow_untrained_goal"):
        ctl.reset(obstacles=boxes, goal=[2.0, 1.4])
    with pytest.raises(ValueError, match="allow_untrained_goal"):
        ctl.update(goal=[2.0, 1.4])
    ctl.reset(obstacles=boxes, goal=[2.0, 1.4], allow_untrained_goal=True)
    ctl.update(obstacles=[[1.2, 1.6, 0.5, 1.0]])  # the running goal was accepted: kept
    ctl.reset(obstacles=boxes, goal=[1.4, 0.8], allow_goal_in_box=True, allow_untrained_goal=True)
    ctl.update(obstacles=[[1.2, 1.6, 0.5, 1.0]])  # still in a box, as accepted
    assert Controller(GoalBlind(REST), allow_untrained_goal=True).update is not None
    Controller(GoalBlind(REST), allow_untrained_goal=True).reset(obstacles=boxes, goal=[2.0, 1.4])
    Controller(GoalBlind(REST, goal_input=True)).reset(obstacles=boxes, goal=[2.0, 1.4])  # goal-aware
    scip_controller().reset(obstacles=boxes, goal=[2.0, 1.4])  # a solver takes any goal
    with pytest.raises(ValueError, match="allow_untrained_goal must be"):
        Controller(GoalBlind(REST), allow_untrained_goal="yes")


def test_the_committed_models_say_which_goals_they_were_trained_for():
    from coco_core.control import DEFAULT_MODEL
    from coco_core.systems.free_flyer.closed_loop import ROOT

    blind = ROOT / "models" / "path-cover" / "r2" / "coco.pt"
    if not (DEFAULT_MODEL.exists() and blind.exists()):
        pytest.skip(f"{DEFAULT_MODEL} or {blind} not trained yet (make goal-model, make coverage)")
    boxes, goal = [[1.0, 1.5, 0.2, 0.9]], [2.0, 1.4, 0.0, 0.0]
    ctl = Controller.load(blind)  # the goal-blind coverage model: its data had the fixed goal
    assert np.allclose(ctl.trained_goal, ctl.config.goal)
    with pytest.raises(ValueError, match="random_goal = False"):  # read from its training data
        ctl.reset(obstacles=boxes, goal=goal)
    ok = Controller.load(blind, allow_untrained_goal=True)
    ok.reset(obstacles=boxes, goal=goal)
    aware = Controller.load()  # the default takes the goal: any free goal is trained for
    assert aware.trained_goal is None and aware.planner.predictor.hparams.get("goal_input")
    aware.reset(obstacles=boxes, goal=goal)
    with pytest.raises(ValueError, match="inside box"):
        aware.reset(obstacles=boxes, goal=[1.2, 0.5, 0.0, 0.0])


class OnePlan:
    """SCIP's plan on the first call, then nothing: only a kept plan carries the loop."""

    def __init__(self, config):
        self.config, self.inner, self.calls = config, ScipPlanner(config, capped=False), 0

    def plan(self, scene, extra, budget, extra_at=1):
        self.calls += 1
        return self.inner.plan(scene, extra, budget) if self.calls == 1 else Plan(False)

    def warm_up(self, scene):
        pass


def test_update_keeps_the_plan_while_it_is_safe_against_the_new_boxes():
    scene = small_scene()
    ctl = Controller(OnePlan(REST), budget=60.0)
    ctl.reset(obstacles=scene.boxes, goal=scene.xg)
    x = np.asarray(scene.x0)
    u, info = ctl.step(x)
    assert info["status"] == "planned"
    x_plan = info["plan"][0]
    x = rollout(REST, x, u[None])[-1]
    far = np.vstack([scene.boxes, [[0.1, 0.3, 2.3, 2.6]]])  # a box nowhere near the plan
    assert ctl.update(obstacles=far) == {"plan_kept": True, "reason": ""}
    u, info = ctl.step(x)
    assert info["status"] == "fallback"  # the kept plan, re-checked against the new boxes
    assert ctl.update(goal=[2.2, 1.5]) == {"plan_kept": True, "reason": ""}  # a goal changes no face
    # a box over the plan's next knot: the plan is dropped (no fallback), the robot stops
    mid = x_plan[3, :2]
    ahead = np.vstack([far, [[mid[0] - 0.02, mid[0] + 0.02, mid[1] - 0.02, mid[1] + 0.02]]])
    kept = ctl.update(obstacles=ahead)
    assert not kept["plan_kept"] and "box 2" in kept["reason"]
    x = rollout(REST, x, u[None])[-1]
    u, info = ctl.step(x)
    assert info["status"] == "stop"


def test_update_keeps_planning_with_the_rederived_strategy():
    scene = small_scene()
    ctl = scip_controller()
    ctl.reset(obstacles=scene.boxes, goal=scene.xg)
    x, _ = run(ctl, REST, scene.x0, 2)
    kept = ctl.update(obstacles=np.vstack([scene.boxes, [[0.1, 0.3, 2.3, 2.6]]]))
    assert kept["plan_kept"] and ctl._plan_y is not None and ctl._plan_y.shape == (2, REST.n_steps, 4)
    x, out = run(ctl, REST, x, 12)
    assert all(info["status"] == "planned" for info, _ in out) and max(d for _, d in out) <= 1e-6
    assert np.hypot(*(x[:2] - scene.xg[:2])) < 0.05


def drive(ctl, x, steps, boxes, config=REST):
    x, out = np.asarray(x, float), []
    for _ in range(steps):
        u, info = ctl.step(x)
        x_next = rollout(config, x, u[None])[-1]
        out.append((info, path_depth(np.stack([x, x_next]), u[None], config.dt, boxes).max(), x))
        x = x_next
    return x, out


@pytest.mark.parametrize(
    "x0, steps_out",
    [
        ([1.22, 0.8, -0.05, 0.0], 1),  # 2 cm inside, moving out: one step
        ([1.21, 0.8, 0.05, 0.0], 2),  # 1 cm inside, moving in: it goes deeper first
        ([1.4, 1.08, 0.0, 0.02], 1),  # 2 cm below the top face
    ],
)
def test_recovery_leaves_a_box_it_is_a_little_inside(x0, steps_out):
    scene = small_scene()
    ctl = scip_controller()
    ctl.reset(obstacles=scene.boxes, goal=scene.xg)
    x, out = drive(ctl, x0, 10, scene.boxes)
    statuses = [info["status"] for info, _, _ in out]
    assert statuses[:steps_out] == ["recover"] * steps_out and statuses[steps_out:] == ["planned"] * (
        10 - steps_out
    )
    assert out[0][0]["relaxed"] == [0] and out[steps_out - 1][0]["safe"]
    assert max(d for _, d, _ in out) <= RECOVERY_DEPTH + 1e-9  # never deeper than allowed
    assert max(d for _, d, _ in out[steps_out:]) <= 1e-6  # out, and it stays out
    assert np.hypot(*(x[:2] - scene.xg[:2])) < np.hypot(*(np.asarray(x0[:2]) - scene.xg[:2])) - 0.3


def test_too_deep_or_recovery_off_stops_as_before():
    scene = small_scene()
    for depth, x0 in ((RECOVERY_DEPTH, [1.4, 0.8, 0.0, 0.0]), (None, [1.22, 0.8, -0.05, 0.0])):
        ctl = scip_controller(recovery_depth=depth)
        ctl.reset(obstacles=scene.boxes, goal=scene.xg)
        _, out = drive(ctl, x0, 3, scene.boxes)
        assert all(info["status"] == "stop" and "inside box 0" in info["reason"] for info, _, _ in out)
    with pytest.raises(ValueError, match="recovery_depth"):
        scip_controller(recovery_depth=-0.01)


def test_recovery_from_a_velocity_a_little_beyond_its_bound():
    ctl = scip_controller()
    ctl.reset(obstacles=small_scene().boxes, goal=small_scene().xg)
    u, info = ctl.step([0.5, 0.3, REST.vel_max + 0.005, 0.0])
    assert info["status"] == "recover" and info["safe"] and "v_x" in info["reason"]
    x1 = rollout(REST, [0.5, 0.3, REST.vel_max + 0.005, 0.0], u[None])[-1]
    assert abs(x1[2]) <= REST.vel_max and ctl.step(x1)[1]["status"] == "planned"


def adversarial(x, boxes, sigma_p, sigma_v):
    """The measured state: the true one moved away from the nearest box by the full bound."""
    centre = 0.5 * np.array([boxes[:, 0] + boxes[:, 1], boxes[:, 2] + boxes[:, 3]]).T
    away = np.sign(x[:2] - centre[np.argmin(np.hypot(*(x[:2] - centre).T))])
    return x + np.r_[sigma_p * away, sigma_v * away]


@pytest.mark.parametrize("declared", [True, False])
def test_a_declared_measurement_error_bound_keeps_the_true_path_out(declared):
    """The guarantee of the tightening, against the worst measurement error within the bound;
    without it declared, the same errors put the true path inside the box."""
    scene = small_scene()
    sigma = (0.006, 0.006)  # beyond what the path margin's slack absorbs by chance
    ctl = scip_controller(disturbance=sigma if declared else None)
    ctl.reset(obstacles=scene.boxes, goal=scene.xg)
    x, worst, n_verified = np.asarray(scene.x0, float), -np.inf, 0
    for _ in range(14):
        u, info = ctl.step(adversarial(x, scene.boxes, *sigma))
        x_next = rollout(REST, x, u[None])[-1]
        if info["status"] in ("planned", "fallback"):
            n_verified += 1
            worst = max(worst, path_depth(np.stack([x, x_next]), u[None], REST.dt, scene.boxes).max())
        x = x_next
    assert n_verified >= 10
    if declared:
        assert worst <= 1e-6
    else:
        assert worst > 1e-3


def test_disturbance_is_validated():
    from coco_core.control import Disturbance

    assert Disturbance.of((0.002, 0.003)).margin(0.75) == pytest.approx(0.002 + 0.003 * 0.75)
    assert Disturbance.of(None).margin(0.75) == 0.0
    for bad in ((-0.001, 0.0), (0.001,), (0.001, float("nan")), "big"):
        with pytest.raises(ValueError, match="disturbance"):
            scip_controller(disturbance=bad)


def test_the_popup_box_appears_ahead_beyond_the_braking_distance():
    from coco_core.systems.free_flyer.closed_loop_scenarios import popup_box

    cfg = FreeFlyerConfig(collision="path", terminal="rest")
    rng = np.random.default_rng(8)
    placed = 0
    for _ in range(200):
        x = np.r_[rng.uniform(0.3, 3.3), rng.uniform(0.3, 2.4), rng.uniform(-0.2, 0.2, 2)]
        draws = np.r_[rng.uniform(0.3, 0.8, 2), rng.uniform(0.0, 0.3), rng.uniform(-0.5, 0.5)]
        box = popup_box(cfg, x, cfg.goal, draws)
        if box is None:
            continue
        placed += 1
        gap = np.maximum(np.maximum(box[[0, 2]] - x[:2], x[:2] - box[[1, 3]]), 0.0)
        speed = np.hypot(*x[2:])
        assert np.hypot(*gap) >= speed**2 / (2 * cfg.umax) + cfg.path_margin - 1e-12
        centre = 0.5 * (box[[0, 2]] + box[[1, 3]])
        if speed > 0.02:
            assert (centre - x[:2]) @ x[2:] > 0  # ahead of the robot
        assert face_distances(cfg.goal[:2], box[None]).min() < 0  # never on the goal
    assert placed >= 100


def test_scenarios_resume_and_give_both_controllers_the_same_draws(tmp_path):
    import json

    from coco_core.control import DEFAULT_MODEL
    from coco_core.systems.free_flyer import closed_loop_scenarios as scen

    if not DEFAULT_MODEL.exists():
        pytest.skip(f"{DEFAULT_MODEL} not trained yet (make coverage)")
    args = ["--steps", "16", "--scenarios", "measurement_noise", "--out", str(tmp_path)]
    assert scen.main(["--scenes", "1", *args]) == 0
    lines = (tmp_path / "closed_loop_scenarios" / "measurement_noise" / "coco.jsonl").read_text().splitlines()
    assert len(lines) == 1
    assert scen.main(["--scenes", "2", *args]) == 0  # the first episode is kept, the second added
    again = (tmp_path / "closed_loop_scenarios" / "measurement_noise" / "coco.jsonl").read_text().splitlines()
    assert len(again) == 2 and again[0] == lines[0]
    import pandas as pd

    table = pd.read_csv(tmp_path / "closed_loop_scenarios.csv")
    assert set(table["controller"]) == {"coco", "coco_nominal", "scip"} and (table["seed"] == 27).all()
    assert (table["episodes"] == 2).all() and (table["steps"] == 32).all()
    meta = json.loads((tmp_path / "closed_loop_scenarios" / "meta.json").read_text())
    assert meta["seed"] == 27 and meta["scenes"] == 2
    # the same noise for every controller: re-drawn from the recorded seed
    rng = np.random.default_rng([27, scen.SCENARIOS.index("measurement_noise"), 0])
    noise = scen._noise(rng, scen.MEASURE_SIGMA, 16)
    assert np.abs(noise[:, :2]).max() <= scen.TRUNCATE * scen.MEASURE_SIGMA[0] + 1e-15
    for name in ("coco", "scip", "coco_nominal"):
        path = tmp_path / "closed_loop_scenarios" / "measurement_noise" / f"{name}.jsonl"
        episode = json.loads(path.read_text().splitlines()[0])
        assert np.allclose([s["noise"] for s in episode["steps"]], noise, rtol=0, atol=1e-15)
    # --controllers runs only those; the others' finished episodes still enter the table
    assert scen.main(["--scenes", "3", *args, "--controllers", "scip"]) == 0
    table = pd.read_csv(tmp_path / "closed_loop_scenarios.csv").set_index("controller")
    assert table.loc["scip", "episodes"] == 3 and table.loc["coco", "episodes"] == 2
    # CoCo episodes of one model are never resumed with another
    other = scen.ROOT / "models" / "path" / "coco.pt"
    assert scen.main(["--scenes", "3", *args, "--model", str(other)]) == 2
    coco_lines = (tmp_path / "closed_loop_scenarios" / "measurement_noise" / "coco.jsonl").read_text()
    assert len(coco_lines.splitlines()) == 2


def test_a_measured_velocity_a_little_beyond_its_bound_is_the_continuations_start():
    x = np.r_[0.5, 0.3, REST.vel_max + 0.003, 0.0]
    ok, *_ = check_continuation(REST, np.zeros((0, 4)), x, np.zeros((0, 2)))
    assert ok  # braking: every later knot within the bound
    ok, why, *_ = check_continuation(REST, np.zeros((0, 4)), x, [[REST.umax, 0.0]])
    assert not ok and "velocity" in why  # pushing on: the next knot beyond it
    ok, why, *_ = check_continuation(REST, np.zeros((0, 4)), np.r_[-0.01, 0.3, 0.0, 0.0], np.zeros((0, 2)))
    assert not ok and "table" in why  # a position off the table is never the start's excuse


def test_a_scenario_episode_plots(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from coco_core.control import DEFAULT_MODEL
    from coco_core.systems.free_flyer import closed_loop_scenarios as scen
    from coco_core.systems.free_flyer.figures import plot_scenario_episode, scenario_episode

    if not DEFAULT_MODEL.exists():
        pytest.skip(f"{DEFAULT_MODEL} not trained yet (make coverage)")
    assert scen.main(["--scenes", "1", "--steps", "16", "--scenarios", "popup", "--out", str(tmp_path)]) == 0
    ep = scenario_episode(tmp_path, "popup", "coco", 0)
    assert len(ep["steps"]) == 16 and len(ep["boxes"]) == 8 and len(ep["goal0"]) == 4
    fig, ax = plt.subplots()
    plot_scenario_episode(ax, ep, upto=10)
    plot_scenario_episode(ax, ep)
    assert len(ax.lines) >= 16
    plt.close(fig)
    with pytest.raises(KeyError, match="no episode 3"):
        scenario_episode(tmp_path, "popup", "coco", 3)


def test_a_robot_at_rest_inside_a_box_is_not_safe():
    boxes = np.array([[1.0, 1.5, 0.5, 1.0]])
    ok, why, _, _ = check_continuation(REST, boxes, np.r_[1.2, 0.7, 0.0, 0.0], np.zeros((0, 2)))
    assert not ok and "at rest inside box 0" in why
    ok, *_ = check_continuation(REST, boxes, np.r_[0.5, 0.7, 0.0, 0.0], np.zeros((0, 2)))
    assert ok


def test_a_stalled_plan_is_escaped_with_more_candidates():
    """A first plan whose first step leaves the robot where it is, at rest, with the goal away,
    is a stall: the planner solves again with escape_solves more candidates and keeps the
    cheaper verified plan; a moving first plan, or escape_solves=0, is kept as it is."""
    import coco_core.control as control
    from coco_core.online.solver import OnlineResult

    still = np.zeros((6, 4))
    moving = np.zeros((6, 4))
    moving[1:, 0] = 0.03 * np.arange(1, 6)
    assert control.stalled(still, np.array([1.0, 0.0, 0, 0]))
    assert not control.stalled(still, np.array([0.01, 0.0, 0, 0]))  # at the goal: not a stall
    assert not control.stalled(moving, np.array([1.0, 0.0, 0, 0]))

    class Solver:
        def __init__(self, first):
            self.first, self.calls = first, []

        def solve(self, scene, extra=(), extra_at=1):
            self.calls.append(self.settings.extra_solves)
            x, cost = (self.first, 5.0) if self.settings.extra_solves == 0 else (moving, 3.0)
            return OnlineResult("feasible", x=x, u=np.zeros((5, 2)), y=np.zeros(3), cost=cost, n_solves=2)

    from coco_core.online.search import OnlineSettings

    scene = Scene(np.zeros(4), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros((0, 4)))
    for escape, first, calls, cost_x in (
        (4, still, [0, 4], moving),
        (4, moving, [0], moving),
        (0, still, [0], still),
    ):
        planner = control.CocoPlanner.__new__(control.CocoPlanner)
        planner.escape_solves, planner.solver = escape, Solver(first)
        planner.solver.settings = OnlineSettings()
        plan = planner.plan(scene, (), 0.010)
        assert planner.solver.calls == calls and plan.ok and plan.x is cost_x
        assert plan.n_solves == 2 * len(calls) and planner.solver.settings.extra_solves == 0
    with pytest.raises(ValueError, match="escape_solves"):
        control.CocoPlanner(object(), escape_solves=-1)
