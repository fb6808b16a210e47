"""The front door's benchmark harness: a trained :class:`~coco_core.cvx.coco.CoCo` against SCIP
on held-out θ, one thread, the two alternating problem by problem in one process.

The ground truth J* of each θ comes from the dataset store (SCIP at the ground-truth gap,
labelled once, resumable); the timed SCIP is the same model solved again inside the loop.
A CoCo answer counts as feasible when it is verified and in the budget, optimal when it is
also J <= (1 + OPTIMAL_RTOL) J*.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from coco_core.status import OPTIMAL_RTOL


def label(coco, thetas: list[dict], data: Path, workers: int = 1) -> pd.DataFrame:
    """SCIP's status and optimum for every θ (through the store: resumable)."""
    from coco_core.cvx.system import ListedSystem
    from coco_core.generic.dataset import GROUND_TRUTH, generate, load_split

    listed = ListedSystem(coco.system, [coco.check_theta(t) for t in thetas])
    generate(listed, data, "test", len(thetas), seed=0, shard_size=1000, settings=GROUND_TRUTH,
             max_index=len(thetas), workers=workers)
    df, _ = load_split(data, "test")
    return df[["index", "status", "cost", "solve_time"]].sort_values("index").reset_index(drop=True)


def run(coco, thetas: list[dict], truth: pd.DataFrame, budget: float, max_solves: int | None,
        n_scip: int) -> pd.DataFrame:
    """Per feasible θ: CoCo's answer and wall time; SCIP's wall time on the first ``n_scip``."""
    from coco_core.generic.dataset import GROUND_TRUTH
    from coco_core.generic.micp import solve_micp

    feasible = truth[truth.status == "optimal"]
    rows = []
    first = coco.check_theta(thetas[int(feasible["index"].iloc[0])])
    coco.solve(first, budget=budget, max_solves=max_solves)  # first-call costs, untimed
    for k, (i, j_star) in enumerate(zip(feasible["index"], feasible["cost"])):
        th = thetas[int(i)]
        t0 = time.perf_counter()
        r = coco.solve(th, budget=budget, max_solves=max_solves)
        wall = time.perf_counter() - t0
        ok = r.status == "feasible" and not r.late and wall <= budget
        row = {
            "index": int(i),
            "status": r.status,
            "feasible": ok,
            "optimal": ok and r.value <= j_star + OPTIMAL_RTOL * abs(j_star) + 1e-9,
            "cost": r.value,
            "cost_star": j_star,
            "time_s": wall,
            "n_solves": r.n_solves,
            "scip_s": np.nan,
        }
        if k < n_scip:
            t0 = time.perf_counter()
            s = solve_micp(coco.system, coco.check_theta(th), GROUND_TRUTH)
            row["scip_s"] = time.perf_counter() - t0
            row["scip_status"] = s.status
        rows.append(row)
        if (k + 1) % 200 == 0:
            print(f"[bench] {k + 1}/{len(feasible)}", file=sys.stderr, flush=True)
    return pd.DataFrame(rows)


def summarize(per: pd.DataFrame, budget: float) -> dict:
    n = len(per)
    feas = per.feasible.sum()
    coco_med = float(per.time_s.median())
    scip = per.scip_s.dropna()
    return {
        "n_feasible_problems": n,
        "feasible_within_budget_pct": 100 * feas / n,
        "optimal_pct_of_feasible": 100 * per.optimal.sum() / max(feas, 1),
        "coco_median_ms": 1e3 * coco_med,
        "coco_p99_ms": 1e3 * float(per.time_s.quantile(0.99)),
        "mean_solves": float(per.n_solves.mean()),
        "scip_n": int(len(scip)),
        "scip_median_ms": 1e3 * float(scip.median()) if len(scip) else np.nan,
        "speedup_median": float(scip.median()) / coco_med if len(scip) else np.nan,
        "budget_ms": 1e3 * budget,
    }
