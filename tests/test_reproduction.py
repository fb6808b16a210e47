"""make check-reproduction: the comparison rules, and one committed dataset re-solved, as it is
and with a solver that returns other costs (the check must catch that)."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from coco_core import reproduction as rep
from coco_core.systems.free_flyer import reproduce

ROOT = Path(__file__).resolve().parents[1]
CELL = ROOT / "data" / "gen" / "steps5_obs6"


def test_compare_row_rules():
    same = rep.compare_row("optimal", 10.0, "optimal", 10.0 * (1 + 5e-7), gap=1e-6)
    assert same["status_same"] and same["within_gap"] and same["within_tolerance"]
    moved = rep.compare_row("optimal", 10.0, "optimal", 10.0 * (1 + 5e-6), gap=1e-6)
    assert not moved["within_gap"] and moved["within_tolerance"]
    far = rep.compare_row("optimal", 10.0, "optimal", 10.01, gap=1e-6)
    assert not far["within_tolerance"]
    flipped = rep.compare_row("optimal", 10.0, "infeasible", None, gap=1e-6)
    assert not flipped["status_same"] and "cost_rel_diff" not in flipped
    stale = rep.compare_row("error", None, "optimal", 3.0, gap=1e-6)
    assert stale["stale_error"]
    report = rep.summarize("x", [same, far, flipped, stale], gap=1e-6)
    assert not report["ok"] and report["status_differences"] == [flipped]
    assert report["costs_beyond_tolerance"] == [far] and report["stale_errors"] == [stale]
    assert rep.summarize("x", [same, moved, stale], gap=1e-6)["ok"]


def test_machine_slug_and_description():
    assert rep.machine_slug("Intel(R) Xeon(R) Processor @ 2.20GHz") == "intel-xeon"
    assert rep.machine_slug("AMD EPYC 7763 64-Core Processor") == "amd-epyc-7763-64-core"
    m = rep.machine()
    assert m["cpu"] and m["python"] and "pyscipopt" in m["libraries"]


def test_sample_positions_are_seeded():
    a, b = rep.sample_positions(1000, 20, 3), rep.sample_positions(1000, 20, 3)
    assert np.array_equal(a, b) and len(set(a)) == 20
    assert not np.array_equal(a, rep.sample_positions(1000, 20, 4))


@pytest.mark.skipif(not CELL.is_dir(), reason="the committed Figure-3 cells are not here")
def test_a_committed_cell_reproduces_and_a_changed_solver_is_caught(monkeypatch):
    part = reproduce.check_dataset(CELL, sample=4, seed=0)
    assert part["ok"] and part["problems_identical"] == part["problems_redrawn"] == 4
    assert part["optimal_compared"] >= 1 and part["cost_rel_diff_max"] <= part["tolerance"]
    real = reproduce.solve_micp

    def off(config, scene, settings):
        sol = real(config, scene, settings)
        return dataclasses.replace(sol, cost=sol.cost * 1.001)  # 0.1 % away: far beyond the gap

    monkeypatch.setattr(reproduce, "solve_micp", off)
    bad = reproduce.check_dataset(CELL, sample=4, seed=0)
    assert not bad["ok"] and len(bad["costs_beyond_tolerance"]) == part["optimal_compared"]
    assert reproduce.failures({"datasets": [bad]})


def test_from_scratch_resumes_by_stage_and_runs_only_the_stages_asked(monkeypatch, tmp_path):
    """A finished stage is recorded with its command and seconds and not run again; --stages
    runs a subset; an unknown stage name is refused."""
    import sys

    import pandas as pd

    from coco_core.systems.free_flyer import reproduce

    log = tmp_path / "ran.txt"

    def steps(scale, tree, workers, kinds=None):
        touch = "import sys; open(sys.argv[1], 'a').write(sys.argv[2] + '\\n')"
        names = ("data", "training", "figure 2")
        return [(name, [sys.executable, "-c", touch, str(log), name]) for name in names]

    monkeypatch.setattr(reproduce, "from_scratch_steps", steps)
    monkeypatch.setattr(reproduce, "headline", lambda results, models, data: {"figure 2 / x": 1.0})
    out, tree = tmp_path / "fs.csv", tmp_path / "tree"
    reproduce.from_scratch("ci", tree, out, stages=["data"])
    assert log.read_text().splitlines() == ["data"]
    table = reproduce.from_scratch("ci", tree, out)
    assert log.read_text().splitlines() == ["data", "training", "figure 2"]  # data was not run again
    seconds = table.set_index("quantity")["seconds"]
    assert {"seconds / data", "seconds / training", "seconds / figure 2"} <= set(seconds.index)
    reproduce.from_scratch("ci", tree, out)
    assert len(log.read_text().splitlines()) == 3  # everything recorded: nothing runs
    assert list(pd.read_csv(out)["scale"].unique()) == ["ci"]
    with pytest.raises(ValueError, match="unknown stages"):
        reproduce.from_scratch("ci", tree, out, stages=["figure 9"])


def test_from_scratch_can_train_only_some_predictors():
    from coco_core.systems.free_flyer import reproduce

    names = [n for n, _ in reproduce.from_scratch_steps("ci", Path("t"), 1, ("coco",))]
    assert names[:3] == ["data", "training (coco)", "figure 2"] and "training (knn)" not in names
    cmd = dict(reproduce.from_scratch_steps("ci", Path("t"), 1, ("coco",)))["training (coco)"]
    assert cmd[cmd.index("--model") + 1] == "coco"
    for bad in (("cnn",), ()):  # refused before any stage runs, not by the training stage
        with pytest.raises(ValueError, match="--kinds: unknown predictors"):
            reproduce.from_scratch_steps("ci", Path("t"), 1, bad)


def test_the_headline_holds_what_a_partial_run_made(tmp_path):
    """A run of some stages (--stages data) or some predictors (--kinds regression) ends in the
    headline of what it made, not a missing-file error: no Figure 2, no CNN, no data."""
    import json

    from coco_core.systems.free_flyer import reproduce

    results, models, data = tmp_path / "results", tmp_path / "models", tmp_path / "data"
    assert reproduce.headline(results, models, data) == {}
    results.mkdir()
    (results / "fig2_summary.csv").write_text(
        "method,feasible_within_cap,optimal_share_of_feasible,cost_ratio_mean,time_median_ms\n"
        "Regression,0.5,0.25,1.5,2.0\n"
    )
    assert reproduce.headline(results, models, data) == {
        f"figure 2 / Regression / {col}": v for col, v in zip(reproduce.FIG2_COLUMNS, (0.5, 0.25, 1.5, 2.0))
    }
    models.mkdir()
    (models / "coco.metrics.json").write_text(json.dumps({"val_top1": 0.75}))
    assert reproduce.headline(results, models, data)["training / coco / val_top1"] == 0.75


def test_compare_data_counts_moved_costs_and_pins_both_labels(monkeypatch):
    """A dataset against itself: nothing differs. With one optimal cost moved beyond the gap,
    that row is listed with both labels' pinned optima (the same binaries: one strategy)."""
    from coco_core.systems.free_flyer import reproduce

    same = reproduce.compare_datasets(CELL, CELL)
    assert same["status_differ"] == same["problems_differ"] == same["binaries_differ"] == 0
    assert same["cost_rel_diff_max"] == 0.0 and not same["beyond_gap_and_tolerance"]
    load = reproduce.load_rows
    calls = []

    def moved(root, *a, **k):
        rows = load(root, *a, **k)
        calls.append(root)
        if len(calls) == 2:
            i = int(np.flatnonzero((rows["status"] == "optimal").to_numpy())[0])
            rows.loc[i, "cost"] = rows.loc[i, "cost"] * (1 + 1e-3)
        return rows

    monkeypatch.setattr(reproduce, "load_rows", moved)
    out = reproduce.compare_datasets(CELL, CELL)
    (row,) = out["beyond_gap_and_tolerance"]
    assert row["same_binaries"] and row["pinned_rel_diff"] == 0.0
    assert out["cost_beyond"]["1e-06"] == 1 and out["status_differ"] == 0
