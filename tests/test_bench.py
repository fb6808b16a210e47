"""The benchmarks' measurement itself: what the cold-cache case flushes and when."""

from pathlib import Path

import numpy as np
import pytest

from bench import free_flyer as bench
from coco_core.online.solver import OnlineResult


def test_cache_flush_maps_its_pages_when_built(monkeypatch):
    """The flush buffer is written once at construction (its page faults never fall in a
    call made just before a timed solve) and every call writes all of it again."""
    flush = bench.CacheFlush(1 << 16)
    assert np.all(flush.buf == 1.0)
    flush()
    assert np.all(flush.buf == 2.0)


def test_profile_never_runs_a_cold_solve_right_after_the_same_scene(monkeypatch):
    """bench profile: the hot loop over a block first, then each problem of the block after a
    flush; a flush smaller than the last-level cache would otherwise leave the scene's data
    of the solve just before in the cache."""
    events = []

    class Data:
        config = None

        def __len__(self):
            return 7

        def scene(self, i):
            return i

    class Solver:
        def warm_up(self, scene):
            events.append(("warm", scene))

        def solve(self, scene):
            events.append(("solve", scene))
            return OnlineResult("feasible", time_total=1e-3, time_render=1e-4)

    class Flush:
        def __call__(self):
            events.append(("flush", None))

    monkeypatch.setattr("coco_core.systems.free_flyer.data.load_dataset", lambda root, split: Data())
    monkeypatch.setattr("coco_core.learn.checkpoint.load_predictor", lambda path: None)
    monkeypatch.setattr("coco_core.systems.free_flyer.system.online_solver", lambda p, c: Solver())
    monkeypatch.setattr(bench, "CacheFlush", Flush)
    monkeypatch.setattr(bench, "BLOCK", 3)
    table = bench.bench_profile("data", "model", 7, progress=False)
    solves = [e for e in events if e[0] == "solve"]
    assert sorted(s for _, s in solves) == sorted(list(range(7)) * 2)
    for k, (what, _) in enumerate(events):
        if what == "flush":
            before = [s for w, s in events[:k] if w == "solve"][-1]
            assert events[k + 1][0] == "solve" and events[k + 1][1] != before
    assert set(table["cache"]) == {"hot", "cold"} and (table["n"] == 7).all()


def test_engines_alternate_and_no_cold_solve_follows_the_same_scene(monkeypatch):
    """bench engines: per block, each engine's hot loop, then each engine's cold pass (a
    flush before each solve), the engines' order swapped every block; every scene solved by
    both engines in both cases, and no solve right after a solve of the same scene."""
    events = []

    class Data:
        config = None

        def __len__(self):
            return 7

        def scene(self, i):
            return i

    class Solver:
        def __init__(self, engine):
            self.engine = engine

        def warm_up(self, scene):
            pass

        def solve(self, scene):
            events.append((self.engine, scene))
            cost = 1.0 + (self.engine == "fused" and scene == 4) * 1e-3
            return OnlineResult("feasible", cost=cost, time_total=1e-3, time_render=1e-4)

    monkeypatch.setattr("coco_core.systems.free_flyer.data.load_dataset", lambda root, split: Data())
    monkeypatch.setattr("coco_core.learn.checkpoint.load_predictor", lambda path: path)
    monkeypatch.setattr("coco_core.systems.free_flyer.predictors.set_engine", lambda p, e: e)
    monkeypatch.setattr("coco_core.systems.free_flyer.system.online_solver", lambda p, c: Solver(p))
    monkeypatch.setattr(bench, "CacheFlush", lambda: lambda: events.append(("flush", None)))
    monkeypatch.setattr(bench, "BLOCK", 3)
    table = bench.bench_engines("data", "model", 7, progress=False)
    solves = [e for e in events if e[0] != "flush"]
    for engine in ("numpy", "fused"):
        assert sorted(s for e, s in solves if e == engine) == sorted(list(range(7)) * 2)
    assert [e for e, s in solves if s == 0][0] == "numpy" and [e for e, s in solves if s == 3][0] == "fused"
    assert all(a[1] != b[1] for a, b in zip(solves, solves[1:]))
    assert len([e for e in events if e[0] == "flush"]) == 2 * 7
    assert set(table["cache"]) == {"hot", "cold"} and (table["n"] == 7).all()
    assert (table["cost_differs"] == 1).all() and (table["status_differs"] == 0).all()
    assert (table["feasible"] == 7).all()
    assert np.allclose(table.loc[table["engine"] == "numpy", "wall_median_over_numpy"], 1.0)


def test_bench_repair_runs_both_rows_and_gives_the_clock_back():
    import time

    import coco_core.native as native_lib

    bench_repair = bench.bench_repair
    wall, search = time.perf_counter, native_lib.best_first_search
    df = bench_repair(Path("data/gen"), ["5x8"], 4, clock="cpu", progress=False)
    assert list(df["method"]) == ["CoCo (CNN)", "CoCo (CNN + repair)"] and (df["n"] == 4).all()
    assert (df["clock"] == "cpu").all() and df["feasible_within_cap"].between(0, 1).all()
    assert time.perf_counter is wall and native_lib.best_first_search is search
    with pytest.raises(ValueError, match="clock"):
        bench_repair(Path("data/gen"), ["5x8"], 1, clock="gpu", progress=False)
