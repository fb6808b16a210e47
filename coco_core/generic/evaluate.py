"""Evaluation of every method on a dataset's test split, for any system (on the one harness,
:mod:`coco_core.evaluate`).

``python -m coco_core evaluate --system cartpole --data data/cartpole --models
models/cartpole --out results/cartpole`` writes ``summary.csv`` (one row per method) and
``per_problem.parquet``. Per method and test problem: the status, whether the answer was
verified feasible by the system's checker (never a solver's status alone), its cost against
the ground truth J*, the end-to-end wall time and the number of convex solves.

Columns of the summary: ``feasible_pct`` = verified feasible within the cap (``--cap-ms``;
a late answer counts as a failure), ``optimal_pct_of_feasible`` = of those, within the one
optimality tolerance of J* (:func:`coco_core.status.near_optimal`), ``mean_cost_ratio``
J / J* over the feasible, ``median_ms``/``p99_ms`` of the wall time over all problems,
``mean_solves``. SCIP capped runs SCIP with the cap as its
end-to-end deadline (model building included) and counts its verified incumbent (also at
the ``--scip-caps-ms``, e.g. the 28.7 ms of the authors' capped Mosek); ``scip`` is the
ground truth itself with the times recorded when the dataset was made, ``scip_uncapped``
the same solver re-timed in this run on the first ``--n-scip`` problems.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from coco_core.evaluate import Answer, Run, cost_stats, online_answer, time_stats, within
from coco_core.generic.dataset import GROUND_TRUTH, Problems, load_problems
from coco_core.generic.micp import solve_micp
from coco_core.generic.predictors import load_ranker
from coco_core.online.solver import OnlineSolver, settings_for
from coco_core.status import OPTIMAL_RTOL
from coco_core.systems.base import Command, System

METHODS = ("coco_plus", "coco", "groups", "regression", "knn")


def harness(system: System, test: Problems, progress: bool = True, repeats: int = 1) -> Run:
    """The harness over a labelled split of any system: its θ, its rows, its verifier."""

    def row(i: int, theta, raw, a: Answer) -> dict:
        return {"problem": int(test.index[i]), **a.columns()}

    def accepted(theta, r) -> bool:
        return system.verify(theta, r.z, r.y).ok

    return Run(test.theta_at, row, online_answer, accepted, repeats, progress)


def run_online(
    name: str, solver: OnlineSolver, test: Problems, n: int, progress: bool = True
) -> pd.DataFrame:
    """Per-problem rows of one online solver on the first ``n`` test problems."""
    return harness(solver.system, test, progress).method(name, solver.solve, n)


class ScipCapped:
    """SCIP with ``cap`` seconds end to end (model building included), its incumbent checked by
    the verifier inside the timed call; ``cap = inf``: uncapped, timed in this run (the ``scip``
    row's re-measure). Answers the harness's :class:`~coco_core.evaluate.Answer`."""

    def __init__(self, system: System, cap: float):
        self.system, self.cap = system, cap

    def solve(self, theta) -> Answer:
        t0 = time.perf_counter()
        r = solve_micp(
            self.system, theta, GROUND_TRUTH, deadline=t0 + self.cap if np.isfinite(self.cap) else None
        )
        ok = r.z is not None and self.system.verify(theta, r.z, r.y).ok
        elapsed = time.perf_counter() - t0
        cost = r.cost if ok else np.nan
        return Answer(r.status, ok, elapsed > self.cap * 1.05, cost, elapsed, 0)


def run_scip_capped(
    system: System, test: Problems, n: int, cap: float, progress: bool = True, name: str = "scip_capped"
) -> pd.DataFrame:
    """SCIP capped (:class:`ScipCapped`) on the first ``n`` test problems, no warm-up."""
    run = dataclasses.replace(harness(system, test, progress), read=lambda a: a)
    return run.method(name, ScipCapped(system, cap).solve, n, warm_up=False)


def scip_uncapped(test: Problems, n: int) -> pd.DataFrame:
    return pd.DataFrame(
        {
            "method": "scip",
            "problem": test.index[:n],
            "status": "optimal",
            "feasible": True,
            "late": False,
            "cost": test.cost[:n],
            "time_s": test.solve_time[:n],
            "n_solves": 0,
        }
    )


def summarize(df: pd.DataFrame, test: Problems, cap: float, caps: dict | None = None) -> pd.DataFrame:
    """One row per method; ``caps`` maps the SCIP capped rows to their caps (default ``cap``).
    An answer counts when verified and within its budget; the optimal share and the cost ratio
    are of those."""
    caps = caps or {}
    jstar = pd.Series(test.cost, index=test.index)
    out = []
    for name, g in df.groupby("method", sort=False):
        js = jstar.loc[g["problem"]].to_numpy()
        ok = g["feasible"].to_numpy() & ~g["late"].to_numpy()
        if name.startswith("scip_capped"):
            ok &= within(g["time_s"], caps.get(name, cap), slack=1.05)
        elif not name.startswith("scip"):
            ok &= within(g["time_s"], cap)
        costs, times = cost_stats(g["cost"], js, ok), time_stats(g["time_s"])
        out.append(
            {
                "method": name,
                "n": len(g),
                "feasible_pct": 100 * ok.mean(),
                "optimal_pct_of_feasible": 100 * costs["optimal_share"],
                "mean_cost_ratio": costs["ratio_mean"],
                "median_ms": times["median_ms"],
                "p99_ms": times["p99_ms"],
                "mean_solves": g["n_solves"].mean(),
            }
        )
    return pd.DataFrame(out)


def evaluate(
    data: Path,
    models: Path,
    out: Path,
    n: int | None,
    cap: float,
    methods,
    scip: bool = True,
    scip_caps: tuple[float, ...] = (),
    n_scip: int = 0,
) -> pd.DataFrame:
    """Every method on the first ``n`` test problems. SCIP capped at ``cap`` and at each of
    ``scip_caps`` (seconds); SCIP uncapped re-timed here on the first ``n_scip`` problems (the
    ``scip_uncapped`` row), beside the ground truth's own times from generation (``scip``)."""
    bad = [c for c in scip_caps if not (np.isfinite(c) and c > 0)]
    if bad or not (np.isfinite(cap) and cap > 0) or n_scip < 0:
        raise ValueError("the caps must be finite numbers > 0 and --n-scip >= 0")
    if scip_caps and not scip:
        raise ValueError("--scip-caps-ms asks for SCIP rows that --no-scip leaves out")
    scip_caps = tuple(sorted(set(scip_caps) - {cap}))  # each cap once; the main cap is its own row
    test, system = load_problems(data, "test")
    n = len(test) if n is None else min(n, len(test))
    frames = []
    for m in methods:
        path = models / f"{m}.npz"
        if not path.is_file():
            print(f"skipping {m}: {path} not found", file=sys.stderr)
            continue
        ranker = load_ranker(path)
        solver = OnlineSolver(system, ranker, settings_for(ranker, system, time_budget=cap))
        frames.append(run_online(m, solver, test, n))
    caps = {}
    if scip:
        for c in (cap, *scip_caps):
            name = "scip_capped" if c == cap else f"scip_capped_{c * 1e3:g}ms"
            caps[name] = c
            frames.append(run_scip_capped(system, test, n, c, name=name))
    if n_scip:
        frames.append(run_scip_capped(system, test, min(n_scip, n), np.inf, name="scip_uncapped"))
    frames.append(scip_uncapped(test, n))
    df = pd.concat(frames, ignore_index=True)
    summary = summarize(df, test, cap, caps)
    out.mkdir(parents=True, exist_ok=True)
    df.to_parquet(out / "per_problem.parquet", index=False)
    summary.to_csv(out / "summary.csv", index=False, float_format="%.4f")
    meta = {
        "data": str(data),
        "models": str(models),
        "n": n,
        "cap_s": cap,
        "scip_caps_s": list(scip_caps),
        "n_scip_uncapped": min(n_scip, n),
        "opt_tol": OPTIMAL_RTOL,
        "scip": "the ground truth: times recorded at dataset generation (SCIP, relative gap 1e-4)",
        "scip_uncapped": "SCIP at the ground truth's settings, re-timed in this run",
    }
    (out / "summary_meta.json").write_text(json.dumps(meta, indent=1))
    return summary


def _evaluate_arguments(ap) -> None:
    ap.add_argument("--n", type=int, default=None, help="first n test problems (default: all)")
    ap.add_argument("--cap-ms", type=float, default=10.0, help="the time budget (default 10)")
    ap.add_argument(
        "--methods", nargs="+", default=list(METHODS), help="predictor files <models>/<method>.npz"
    )
    ap.add_argument("--no-scip", action="store_true", help="skip SCIP capped")
    ap.add_argument("--scip-caps-ms", type=float, nargs="*", default=[], help="more SCIP capped rows")
    ap.add_argument("--n-scip", type=int, default=0, help="SCIP uncapped re-timed on the first N")


def _evaluate(system: System, args) -> int:
    from coco_core.generic.dataset import require_system

    data = args.data or Path("data") / system.name
    require_system(data, system)
    s = evaluate(
        data,
        args.models or Path("models") / system.name,
        args.out or Path("results") / system.name,
        args.n,
        args.cap_ms / 1e3,
        args.methods,
        not args.no_scip,
        tuple(c / 1e3 for c in args.scip_caps_ms),
        args.n_scip,
    )
    print(s.to_string(index=False), file=sys.stderr)
    return 0


#: ``python -m coco_core evaluate --system NAME`` for a system without its own
EVALUATE = Command(
    _evaluate_arguments,
    _evaluate,
    "every predictor, SCIP capped and the ground truth on the test split "
    "(defaults data/<system>, models/<system>, results/<system>)",
)
