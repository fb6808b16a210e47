"""The one evaluation harness (coco_core/evaluate.py) and the one optimality test."""

import numpy as np
import pandas as pd
import pytest

from coco_core.evaluate import Answer, Run, cost_stats, time_stats, within
from coco_core.status import OPTIMAL_ATOL, OPTIMAL_RTOL, near_optimal


def _run(calls, verify=None, repeats=1):
    """A toy system: problem i is the number i; the answer's cost is i, its time what the method
    says; the point is i."""

    def row(i, p, raw, a):
        return {"problem": p, "cost": a.cost, "time_s": a.time_s}

    return Run(lambda i: i, row, lambda a: a, verify, repeats, progress=False)


def _method(times, calls, feasible=True):
    it = iter(times)

    def solve(p):
        calls.append(p)
        return Answer("feasible" if feasible else "no_candidate", feasible, False, float(p), next(it), 1, p)

    return solve


def test_warm_up_is_one_untimed_solve_of_the_first_problem():
    calls = []
    df = _run(calls).method("m", _method([9.0, 1.0, 2.0], calls), 2)
    assert calls == [0, 0, 1]
    assert df["time_s"].tolist() == [1.0, 2.0]  # the warm-up's time is nowhere
    assert df.columns.tolist() == ["method", "problem", "cost", "time_s"]
    calls.clear()
    _run(calls).method("m", _method([1.0, 2.0], calls), 2, warm_up=False)
    assert calls == [0, 1]


def test_repeats_keep_the_fastest_answer():
    calls = []
    df = _run(calls, repeats=3).method("m", _method([0.0, 3.0, 1.0, 2.0, 5.0, 4.0, 6.0], calls), 2)
    assert df["time_s"].tolist() == [1.0, 4.0]
    with pytest.raises(ValueError, match="repeats"):
        _run(calls, repeats=0)


def test_a_feasible_claim_the_verifier_rejects_stops_the_run():
    calls = []
    run = _run(calls, verify=lambda p, point: point != 1)
    with pytest.raises(RuntimeError, match="problem 1"):
        run.method("m", _method([0.0] * 4, calls), 3)
    ok = run.method("m", _method([0.0] * 4, calls, feasible=False), 3)  # no claim, nothing to check
    assert len(ok) == 3


def test_methods_write_after_each_and_resume_keeps_the_complete(tmp_path):
    calls, path = [], tmp_path / "per.parquet"
    run = _run(calls)
    df = run.methods({"a": _method([0.0] * 3, calls), "b": _method([0.0] * 3, calls)}, 2, path)
    assert pd.read_parquet(path).equals(df)
    short = df[~((df["method"] == "b") & (df["problem"] == 1))]
    short.to_parquet(path)
    calls.clear()
    again = run.methods(
        {"a": _method([0.0] * 3, calls), "b": _method([0.0] * 3, calls)}, 2, path, resume=True
    )
    assert calls == [0, 0, 1]  # only b ran again
    assert sorted(again["method"]) == ["a", "a", "b", "b"]


def test_one_optimality_tolerance():
    j = np.array([2.0, 2.0, 0.0, 0.0, -4.0])
    c = np.array(
        [
            2.0 * (1 + OPTIMAL_RTOL),
            2.0 * (1 + 2 * OPTIMAL_RTOL),
            OPTIMAL_ATOL / 2,
            1e-6,
            -4.0 * (1 - OPTIMAL_RTOL),
        ]
    )
    assert near_optimal(c, j).tolist() == [True, False, True, False, True]
    assert not near_optimal(np.nan, 1.0)
    s = cost_stats([1.0, 1.5, np.nan], [1.0, 1.0, 1.0], [True, True, False])
    assert s["optimal_share"] == 0.5 and s["ratio_mean"] == 1.25
    assert np.isnan(cost_stats([1.0], [1.0], [False])["optimal_share"])
    assert within([0.01, 0.0105, 0.011], 0.01, slack=1.05).tolist() == [True, True, False]
    t = time_stats(np.arange(101) / 1e3)
    assert (t["median_ms"], t["p90_ms"], t["p99_ms"]) == pytest.approx((50.0, 90.0, 99.0))


def test_the_front_door_bench_runs_on_the_harness():
    """cvx.bench.run: CoCo's answers timed from outside, the columns the generic summary reads."""
    from types import SimpleNamespace

    from coco_core.cvx import bench
    from coco_core.cvx.coco import CoCoResult

    calls = []

    def solve(th, budget, max_solves, **settings):
        calls.append((float(th["x"]), budget, max_solves, settings))
        ok = th["x"] > 0
        return CoCoResult("feasible" if ok else "no_candidate", 2.0 * th["x"] if ok else np.nan, n_solves=3)

    class Test:  # three labelled problems, as Problems gives them
        index = np.array([10, 11, 12])

        def theta_at(self, k):
            return {"x": np.float64(k)}

        def __len__(self):
            return 3

    test = Test()
    per = bench.run(SimpleNamespace(solve=solve), test, 0.01, 5, 0, {"best_of": 2})
    assert [c[0] for c in calls] == [0.0, 0.0, 1.0, 2.0]  # one warm-up, then each problem
    assert calls[0][1:] == (0.01, 5, {"best_of": 2})
    assert per.columns.tolist() == [
        "method",
        "problem",
        "status",
        "feasible",
        "late",
        "cost",
        "time_s",
        "n_solves",
        "scip_s",
    ]
    assert per["problem"].tolist() == [10, 11, 12] and per["feasible"].tolist() == [False, True, True]
    assert per["cost"].tolist()[1:] == [2.0, 4.0] and per["scip_s"].isna().all()
    assert (per["time_s"] > 0).all()
