"""The front door's benchmark harness: a trained :class:`~coco_core.cvx.coco.CoCo` against SCIP
on held-out θ, one thread, the two alternating problem by problem in one process.

The ground truth J* of each θ comes from the dataset store (SCIP at the ground-truth gap,
labelled once, resumable); the timed SCIP is the same model solved again inside the loop.
Rows and summary are the generic evaluation's (:mod:`coco_core.generic.evaluate`, on the one
harness :mod:`coco_core.evaluate`): feasible is verified and in the budget, optimal is also
within the one tolerance of J* (:func:`coco_core.status.near_optimal`).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pandas as pd


def label(coco, thetas: list[dict], data: Path, workers: int = 1) -> pd.DataFrame:
    """SCIP's status and optimum for every θ (through the store: resumable)."""
    from coco_core.cvx.system import ListedSystem
    from coco_core.generic.dataset import GROUND_TRUTH, generate, load_split

    listed = ListedSystem(coco.system, [coco.check_theta(t) for t in thetas])
    generate(
        listed,
        data,
        "test",
        len(thetas),
        seed=0,
        shard_size=1000,
        settings=GROUND_TRUTH,
        max_index=len(thetas),
        workers=workers,
    )
    df, _ = load_split(data, "test")
    return df[["index", "status", "cost", "solve_time"]].sort_values("index").reset_index(drop=True)


def run(coco, test, budget: float, max_solves: int | None, n_scip: int, settings: dict | None = None):
    """Per problem of ``test`` (the optimal rows of a labelled split,
    :class:`~coco_core.generic.dataset.Problems`), on the harness (:mod:`coco_core.evaluate`):
    CoCo's answer and wall time; SCIP's wall time on the first ``n_scip``, right after
    (``settings``: more online settings, see :meth:`coco_core.cvx.coco.CoCo.solver`)."""
    from coco_core.evaluate import Answer, Run
    from coco_core.generic.dataset import GROUND_TRUTH
    from coco_core.generic.micp import solve_micp

    settings = settings or {}

    def solve(th) -> tuple:
        t0 = time.perf_counter()
        r = coco.solve(th, budget=budget, max_solves=max_solves, **settings)
        return r, time.perf_counter() - t0

    def read(answer) -> Answer:  # the front door's record, timed from outside
        r, wall = answer
        return Answer(r.status, r.status == "feasible", r.late, r.value, wall, r.n_solves)

    def row(k: int, th, raw, a: Answer) -> dict:
        out = {"problem": int(test.index[k]), **a.columns(), "scip_s": np.nan}
        if k < n_scip:
            t0 = time.perf_counter()
            solve_micp(coco.system, th, GROUND_TRUTH)
            out["scip_s"] = time.perf_counter() - t0
        return out

    return Run(test.theta_at, row, read).method("coco", solve, len(test))


def summarize(per: pd.DataFrame, test, budget: float) -> dict:
    """The generic evaluation's summary row, with SCIP's median and the speed-up."""
    from coco_core.generic.evaluate import summarize as generic

    row = generic(per, test, budget).iloc[0].to_dict()
    scip = per.scip_s.dropna()
    row.update(
        {
            "scip_n": int(len(scip)),
            "scip_median_ms": 1e3 * float(scip.median()) if len(scip) else np.nan,
            "speedup_median": float(scip.median()) / float(per.time_s.median()) if len(scip) else np.nan,
            "budget_ms": 1e3 * budget,
        }
    )
    return row
