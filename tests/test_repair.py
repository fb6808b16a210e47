"""The relax-and-branch repair solver (coco_core.systems.free_flyer.repair): verified answers,
the optimum over its tree, statuses that say what is known."""

import numpy as np
import pytest

from coco_core.learn.protocols import GroupRanker
from coco_core.online.search import OnlineSettings
from coco_core.status import near_optimal
from coco_core.systems.free_flyer.data import load_dataset
from coco_core.systems.free_flyer.evaluate import run_method
from coco_core.systems.free_flyer.pinned import PinnedProblem
from coco_core.systems.free_flyer.problem import Scene
from coco_core.systems.free_flyer.repair import RepairSettings, repair_solver
from coco_core.systems.free_flyer.strategies import StrategyDictionary, strategy_masks
from coco_core.systems.free_flyer.verify import verify


class Unsure(GroupRanker):
    """The truth first for every obstacle (probability ~0.9), except obstacle 0, whose true class
    is second behind a wrong one and far from confident."""

    def __init__(self, data, dictionary, unsure: bool = True):
        self.data, self.dictionary, self.unsure = data, dictionary, unsure
        self.labels = dictionary.labels(strategy_masks(data.x, data.obstacles))

    def group_log_probs(self, scene, timings=None):
        i = int(np.flatnonzero((self.data.x0 == scene.x0).all(axis=1))[0])
        n = scene.n_obstacles
        lp = np.full((n, len(self.dictionary)), -12.0)
        true = self.labels[i][:n]
        lp[np.arange(n), true] = -0.05
        if self.unsure:
            lp[0, (true[0] + 1) % len(self.dictionary)] = -1.0
            lp[0, true[0]] = -1.1
        return lp


@pytest.fixture(scope="module")
def data(online_root):
    train = load_dataset(online_root, "train")
    return train, StrategyDictionary.fit(strategy_masks(train.x, train.obstacles), train.y)


def test_confident_truth_is_one_solve(data):
    train, sd = data
    solver = repair_solver(Unsure(train, sd, unsure=False), train.config, OnlineSettings(time_budget=1.0))
    for i in range(20):
        r = solver.solve(train.scene(i))
        assert r.status == "feasible" and r.n_solves == 1 and not r.late
        assert verify(train.config, train.scene(i), r.x, r.u) == []
        assert abs(r.cost - train.cost[i]) <= 1e-5 * max(1, train.cost[i])


@pytest.mark.parametrize("round_hits, one_side", [(True, True), (True, False), (False, False)])
def test_an_unsure_obstacle_is_relaxed_and_branched_to_the_optimum(data, round_hits, one_side):
    """Obstacle 0's truth is second and unsure: the root relaxes it, and the tree (run to its
    proof) finds the optimum, with or without the rounded child; every answer passes the
    verifier and none beats J*."""
    train, sd = data
    proof = RepairSettings(
        extra_solves=None, max_solves=64, improve_budget=None, round_hits=round_hits, round_one_side=one_side
    )
    solver = repair_solver(Unsure(train, sd), train.config, OnlineSettings(time_budget=5.0), proof)
    costs = []
    for i in range(30):
        r = solver.solve(train.scene(i))
        assert r.status == "feasible", r.reason
        assert verify(train.config, train.scene(i), r.x, r.u) == []
        assert r.cost >= train.cost[i] * (1 - 1e-5) - 1e-7
        costs.append(near_optimal(r.cost, train.cost[i]))
        assert r.info["tree"] is True  # no fallback needed
    assert all(costs)
    # the plain stream, with the wrong class first, does not always find the optimum first
    from coco_core.systems.free_flyer.system import online_solver

    plain = online_solver(Unsure(train, sd), train.config, OnlineSettings(time_budget=5.0))
    first = [near_optimal(plain.solve(train.scene(i)).cost, train.cost[i]) for i in range(30)]
    assert sum(costs) >= sum(first)


def test_budget_and_solve_caps_hold(data):
    train, sd = data
    zero = repair_solver(Unsure(train, sd), train.config, OnlineSettings(time_budget=0.0))
    r = zero.solve(train.scene(0))
    assert r.status == "time_limit" and not r.feasible
    one = repair_solver(
        Unsure(train, sd),
        train.config,
        OnlineSettings(time_budget=1.0, max_solves=1),
        RepairSettings(max_solves=1, fallback=True),
    )
    for i in range(10):
        r = one.solve(train.scene(i))
        assert r.n_solves <= 2  # one in the tree, one in the fallback stream
        assert not r.feasible or verify(train.config, train.scene(i), r.x, r.u) == []


def test_statuses_say_what_they_know(data):
    """No strategy of the dictionary holds: no_candidate (nothing is proved), never infeasible;
    infeasible only with the screen's proof (path-safe: the start breaks every face of a box)."""
    train, _ = data
    n_steps = train.config.n_steps
    # one class that enforces opposite faces: screened out wherever it is pinned
    held = StrategyDictionary(n_steps, np.array([0]), np.zeros((1, n_steps, 4), np.int8), np.array([1]))

    class Held(GroupRanker):
        dictionary = held

        def group_log_probs(self, scene, timings=None):
            return np.zeros((scene.n_obstacles, 1))

    settings = OnlineSettings(time_budget=1.0)
    solver = repair_solver(Held(), train.config, settings, RepairSettings(round_hits=False))
    rounding = repair_solver(Held(), train.config, settings)  # it may repair without the dictionary
    statuses = set()
    for i in range(20):
        scene = train.scene(i)
        pinned = PinnedProblem(train.config, scene.n_obstacles)
        pinned.load(scene)
        free = pinned.solve(np.ones((scene.n_obstacles, n_steps, 4)))
        r = solver.solve(scene)
        if verify(train.config, scene, free.x, free.u):  # the relaxed trajectory hits a box
            assert r.status == "no_candidate", r.reason
        else:  # nothing to repair: the relaxed trajectory is the answer, and it is verified
            assert r.status == "feasible" and verify(train.config, scene, r.x, r.u) == []
        statuses.add(r.status)
        r = rounding.solve(scene)
        assert r.status in ("feasible", "no_candidate"), r.reason
        assert r.status == "no_candidate" or verify(train.config, scene, r.x, r.u) == []
    assert "no_candidate" in statuses
    path = train.config.replace(collision="path", terminal="rest")
    x0 = np.array([0.997, 0.5, 0.0, 0.0])  # outside the box, inside its path-safe push-out
    inside = Scene(x0=x0, xg=path.goal, boxes=[[1.0, 1.5, 0.2, 0.9]], config=path)
    assert repair_solver(Held(), path).solve(inside).status == "infeasible"


def test_the_harness_accepts_every_answer(data):
    """The harness re-checks every feasible claim with the verifier (and raises otherwise)."""
    train, sd = data
    solver = repair_solver(Unsure(train, sd), train.config, OnlineSettings(time_budget=1.0))
    df = run_method("repair", solver, train, n=25, progress=False)
    assert len(df) == 25 and df["feasible"].all()
    assert set(df["status"]) <= {"feasible", "time_limit", "no_candidate", "infeasible"}


def test_bad_settings_raise(data):
    for kw in (
        {"branch_k": 0},
        {"max_solves": 0},
        {"confident": -0.5},
        {"extra_solves": -1},
        {"gap": -1.0},
        {"improve_budget": -1.0},
    ):
        with pytest.raises(ValueError, match=next(iter(kw))):
            RepairSettings(**kw)
    train, sd = data
    with pytest.raises(TypeError, match="RepairSettings"):
        repair_solver(Unsure(train, sd), train.config, OnlineSettings(), repair={"branch_k": 2})


def test_figure3_gets_a_further_row_and_keeps_the_others(tmp_path):
    """``--repair`` adds one row per cell after the CNN's; the CNN's rows are what they are
    without it (a budget no problem reaches, so the answers do not depend on the clock)."""
    from pathlib import Path

    from coco_core.systems.free_flyer.evaluate import REPAIR_LABEL, generalization

    root = Path(__file__).resolve().parents[1]
    (tmp_path / "steps5_obs8").symlink_to(root / "data" / "gen" / "steps5_obs8")
    model = [root / "models" / "paper" / "coco.pt"]
    settings = OnlineSettings(time_budget=10.0)
    plain, _ = generalization(tmp_path, model, settings, progress=False, n=15)
    both, per = generalization(tmp_path, model, settings, progress=False, repair=RepairSettings(), n=15)
    assert list(both["method"]) == ["CoCo (CNN)", REPAIR_LABEL]
    same = ["n", "feasible_within_cap", "optimal_share_of_feasible", "solves_mean"]
    assert both.iloc[0][same].tolist() == plain.iloc[0][same].tolist()
    assert both.iloc[1]["feasible_within_cap"] == 1.0 and len(per) == 30
    assert both.iloc[1]["optimal_share_of_feasible"] >= both.iloc[0]["optimal_share_of_feasible"]
