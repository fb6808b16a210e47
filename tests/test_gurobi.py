"""The optional Gurobi baseline: without gurobipy every entry point says why and how to install
it (always tested, by hiding the package); with it (``make gurobi``), the compact model agrees
with SCIP on statuses and costs, every optimum passes the verifier, and a model reused across
scenes answers as a fresh one does."""

import sys

import numpy as np
import pandas as pd
import pytest

from bench.free_flyer import ONLINE_COLUMNS, online_table
from coco_core.systems.free_flyer import gurobi
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.micp import ScipSettings, solve_micp
from coco_core.systems.free_flyer.problem import Scene
from coco_core.systems.free_flyer.verify import verify
from tests.oracles import tiny_scene

HAVE, WHY = gurobi.available()
needs_gurobi = pytest.mark.skipif(not HAVE, reason=f"optional Gurobi baseline: {WHY}")


@pytest.fixture
def no_gurobipy(monkeypatch):
    """gurobipy made unimportable, whether or not it is installed."""
    monkeypatch.setitem(sys.modules, "gurobipy", None)


def test_without_gurobipy_every_entry_point_says_how_to_install(no_gurobipy, capsys):
    ok, why = gurobi.available()
    assert not ok and "make gurobi" in why and gurobi.GUROBI_VERSION in why
    with pytest.raises(gurobi.GurobiUnavailable, match="make gurobi"):
        gurobi.GurobiMicp(FreeFlyerConfig(n_obstacles=2), 2)
    assert gurobi.main(["check"]) == 3
    assert "Gurobi skipped" in capsys.readouterr().out
    from coco_core.online.search import OnlineSettings
    from coco_core.systems.free_flyer.evaluate import build_methods

    methods = build_methods("no-models", FreeFlyerConfig(), OnlineSettings(), kinds=["gurobi"])
    assert methods == {}
    assert "Gurobi rows skipped" in capsys.readouterr().err


def test_bench_online_table_without_and_with_gurobi_rows():
    """The table's ratios are the per-method medians and p99s over the hot loop's; a run
    without Gurobi has no Gurobi row."""
    rng = np.random.default_rng(0)
    n = 200
    rows = pd.DataFrame({c: np.nan for c in ONLINE_COLUMNS}, index=range(n))
    rows["i"] = np.arange(n)
    for col, scale in (("coco_s", 1.0), ("coco_total_s", 0.9), ("cold_s", 1.5), ("cold_total_s", 1.4)):
        rows[col] = rng.uniform(0.5, 1.5, n) * scale * 1e-3
    rows["cli_time_s"] = rng.uniform(1, 2, n) * 1e-3
    rows["cli_each_time_s"] = rng.uniform(1, 3, n) * 1e-3
    rows["cli_each_cost"], rows["cli_each_status"] = 5.0, "feasible"
    rows["coco_feasible"], rows["scip_optimal"] = True, True
    rows["coco_cost"] = rows["scip_cost"] = rows["label_cost"] = rows["cold_cost"] = rows["cli_cost"] = 5.0
    rows["cli_status"], rows["gurobi_status"], rows["gurobi_verified"] = "feasible", "", False
    rows["scip_s"] = rng.uniform(5, 20, n) * 1e-3
    table = online_table(rows, n).set_index("method")
    assert not any(m.startswith("Gurobi") for m in table.index)
    cold = table.loc[next(m for m in table.index if m.startswith("CoCo (cold cache: "))]
    assert np.isclose(cold["median_over_coco"], np.median(rows["cold_s"]) / np.median(rows["coco_s"]))
    cli = table.loc["CoCo via python -m coco_core solve, one line per request (time_s)"]
    ratio = np.percentile(rows["cli_each_time_s"], 99) / np.percentile(rows["coco_total_s"], 99)
    assert np.isclose(cli["p99_over_coco"], ratio) and cli["same_answer_as_hot"] == 1.0

    rows["gurobi_s"] = rng.uniform(3, 9, n) * 1e-3
    rows["coco_cpu_s"], rows["gurobi_cpu_s"] = rows["coco_s"] * 0.9, rows["gurobi_s"] * 0.8
    rows["gurobi_status"], rows["gurobi_verified"] = "optimal", True
    rows["gurobi_cost"] = 5.0 + np.where(np.arange(n) == 7, 1e-4, 0.0)
    rows.loc[3, "gurobi_verified"] = False  # one solution the verifier rejected: not counted
    g = online_table(rows, n).set_index("method").loc["Gurobi (tuned, uncapped)"]
    assert g["unverified"] == 1 and np.isclose(g["feasible_share"], (n - 1) / n)
    assert np.isclose(g["max_rel_cost_above_label"], 1e-4 / 5.0)
    assert np.isclose(g["median_over_coco"], np.median(rows["gurobi_s"]) / np.median(rows["coco_s"]))
    cpu = np.median(rows["gurobi_cpu_s"]) / np.median(rows["coco_cpu_s"])
    assert np.isclose(g["cpu_median_over_coco"], cpu) and not np.isclose(cpu, g["median_over_coco"])


def _wall_scene(config):
    """Moving right at full speed into a box spanning the table's height: infeasible."""
    return Scene([1.0, 1.0, config.vel_max, 0.0], config.goal, [[1.001, 3.0, -0.1, 3.0]], config)


@needs_gurobi
@pytest.mark.parametrize(
    "changes",
    [{}, {"collision": "path", "terminal": "rest"}, {"big_m": "tight"}],
    ids=["paper", "path", "tight"],
)
def test_gurobi_agrees_with_scip(changes):
    cfg = FreeFlyerConfig(n_steps=5, n_obstacles=3, **changes)
    rng = np.random.default_rng(11)
    model = gurobi.GurobiMicp(cfg, 3)
    scip = ScipSettings(gap=1e-6)
    statuses = set()
    for _ in range(25):
        scene = tiny_scene(rng, cfg, n_boxes=3)
        got, ref = model.solve(scene), solve_micp(cfg, scene, scip)
        assert got.status == ref.status
        statuses.add(got.status)
        if got.optimal:
            assert not verify(cfg, scene, got.x, got.u)
            assert abs(got.cost - ref.cost) <= 2e-4 * max(1.0, abs(ref.cost))
    assert "optimal" in statuses
    wall = _wall_scene(cfg.replace(n_obstacles=1))
    one = gurobi.GurobiMicp(cfg.replace(n_obstacles=1), 1)
    assert one.solve(wall).status == solve_micp(cfg.replace(n_obstacles=1), wall, scip).status == "infeasible"
    model.close()
    one.close()


@needs_gurobi
def test_reused_model_answers_as_a_fresh_one():
    """Only right-hand sides and the objective change per scene: a model that solved other
    scenes first gives the same answer as one built for this scene alone."""
    cfg = FreeFlyerConfig(n_obstacles=3)
    rng = np.random.default_rng(5)
    scenes = [tiny_scene(rng, cfg, n_boxes=3) for _ in range(8)]
    reused = gurobi.GurobiMicp(cfg, 3)
    for scene in scenes + scenes[::-1]:
        a = reused.solve(scene)
        fresh = gurobi.GurobiMicp(cfg, 3)
        b = fresh.solve(scene)
        fresh.close()
        assert a.status == b.status
        if a.optimal:
            assert np.isclose(a.cost, b.cost, rtol=1e-6, atol=1e-9)
    assert reused.n_vars == len(reused.structure.lb) + reused.structure.n_binaries
    reused.close()


@needs_gurobi
def test_capped_gurobi_on_the_harness():
    from coco_core.status import FEASIBLE, OPTIMAL, TIME_LIMIT

    cfg = FreeFlyerConfig(n_obstacles=3)
    scene = tiny_scene(np.random.default_rng(2), cfg, n_boxes=3)
    uncapped = gurobi.GurobiCapped(cfg, None).solve(scene)
    assert uncapped.status == OPTIMAL and not verify(cfg, scene, uncapped.x, uncapped.u)
    tiny = gurobi.GurobiCapped(cfg, 1e-7).solve(scene)  # no time left: no answer, or a late one
    assert tiny.status in (TIME_LIMIT, FEASIBLE, OPTIMAL)
    assert tiny.status == TIME_LIMIT or tiny.late
    wall = _wall_scene(cfg.replace(n_obstacles=1))
    assert gurobi.GurobiCapped(cfg.replace(n_obstacles=1), None).solve(wall).status == "infeasible"
