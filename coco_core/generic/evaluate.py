"""Evaluation of every method on a dataset's test split, for any system.

``python -m coco_core.generic.evaluate --data data/cartpole --models models/cartpole
--out results/cartpole`` writes ``summary.csv`` (one row per method) and
``per_problem.parquet``. Per method and test problem: the status, whether the answer was
verified feasible by the system's checker (never a solver's status alone), its cost against
the ground truth J*, the end-to-end wall time and the number of convex solves.

Columns of the summary: ``feasible_pct`` = verified feasible within the cap (``--cap-ms``;
a late answer counts as a failure), ``optimal_pct_of_feasible`` = of those, J <= J*(1 +
1e-3), ``mean_cost_ratio`` J / J* over the feasible, ``median_ms``/``p99_ms`` of the wall
time over all problems, ``mean_solves``. SCIP capped runs SCIP with the cap as its
end-to-end deadline (model building included) and counts its verified incumbent (also at
the ``--scip-caps-ms``, e.g. the 28.7 ms of the authors' capped Mosek); ``scip`` is the
ground truth itself with the times recorded when the dataset was made, ``scip_uncapped``
the same solver re-timed in this run on the first ``--n-scip`` problems.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from coco_core.generic.dataset import GROUND_TRUTH, Problems, load_problems
from coco_core.generic.micp import solve_micp
from coco_core.generic.predictors import load_ranker
from coco_core.online.solver import OnlineSolver, settings_for
from coco_core.status import OPTIMAL_RTOL
from coco_core.systems.base import System

METHODS = ("coco_plus", "coco", "groups", "regression", "knn")


def timed_answers(solver: OnlineSolver, thetas, repeats: int = 1):
    """The answer to each θ in turn, after one untimed solve of the first (first-call costs
    stay out of the times); with ``repeats`` > 1, the fastest of that many solves (they give
    the same answer, only the time varies)."""
    thetas = iter(thetas)
    first = next(thetas, None)
    if first is None:
        return
    solver.warm_up(first)
    for theta in itertools.chain([first], thetas):
        yield min((solver.solve(theta) for _ in range(repeats)), key=lambda a: a.time_total)


def run_online(
    name: str, solver: OnlineSolver, test: Problems, n: int, progress: bool = True
) -> pd.DataFrame:
    rows, last = [], time.monotonic()
    for i, a in enumerate(timed_answers(solver, (test.theta_at(i) for i in range(n)))):
        rows.append(
            {
                "method": name,
                "problem": int(test.index[i]),
                "status": a.status,
                "feasible": a.feasible,
                "late": a.late,
                "cost": a.cost,
                "time_s": a.time_total,
                "n_solves": a.n_solves,
            }
        )
        if progress and time.monotonic() - last > 30:
            last = time.monotonic()
            print(f"[{name}] {i + 1}/{n}", file=sys.stderr, flush=True)
    return pd.DataFrame(rows)


def run_scip_capped(
    system: System, test: Problems, n: int, cap: float, progress: bool = True, name: str = "scip_capped"
) -> pd.DataFrame:
    """SCIP with ``cap`` seconds end to end (model building included); its verified incumbent
    counts. ``cap = inf``: uncapped, timed in this run (the ``scip`` row's re-measure)."""
    rows, last = [], time.monotonic()
    for i in range(n):
        theta = test.theta_at(i)
        t0 = time.perf_counter()
        r = solve_micp(system, theta, GROUND_TRUTH, deadline=t0 + cap if np.isfinite(cap) else None)
        ok = r.z is not None and system.verify(theta, r.z, r.y).ok
        elapsed = time.perf_counter() - t0
        rows.append(
            {
                "method": name,
                "problem": int(test.index[i]),
                "status": r.status,
                "feasible": ok,
                "late": elapsed > cap * 1.05,
                "cost": r.cost if ok else np.nan,
                "time_s": elapsed,
                "n_solves": 0,
            }
        )
        if progress and time.monotonic() - last > 30:
            last = time.monotonic()
            print(f"[{name}] {i + 1}/{n}", file=sys.stderr, flush=True)
    return pd.DataFrame(rows)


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
    """One row per method; ``caps`` maps the SCIP capped rows to their caps (default ``cap``)."""
    caps = caps or {}
    jstar = pd.Series(test.cost, index=test.index)
    out = []
    for name, g in df.groupby("method", sort=False):
        js = jstar.loc[g["problem"]].to_numpy()
        ok = g["feasible"].to_numpy() & ~g["late"].to_numpy()
        if name.startswith("scip_capped"):
            ok &= g["time_s"].to_numpy() <= caps.get(name, cap) * 1.05
        elif not name.startswith("scip"):
            ok &= g["time_s"].to_numpy() <= cap
        cost = g["cost"].to_numpy()
        ratio = cost[ok] / js[ok]
        opt = cost[ok] <= js[ok] * (1 + OPTIMAL_RTOL) + 1e-9
        t = g["time_s"].to_numpy() * 1e3
        out.append(
            {
                "method": name,
                "n": len(g),
                "feasible_pct": 100 * ok.mean(),
                "optimal_pct_of_feasible": 100 * opt.mean() if ok.any() else np.nan,
                "mean_cost_ratio": ratio.mean() if ok.any() else np.nan,
                "median_ms": float(np.median(t)),
                "p99_ms": float(np.percentile(t, 99)),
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m coco_core.generic.evaluate", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--models", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--n", type=int, default=None, help="first n test problems (default: all)")
    ap.add_argument("--cap-ms", type=float, default=10.0)
    ap.add_argument("--methods", nargs="+", default=list(METHODS))
    ap.add_argument("--no-scip", action="store_true", help="skip SCIP capped")
    ap.add_argument("--scip-caps-ms", type=float, nargs="*", default=[], help="more SCIP capped rows")
    ap.add_argument("--n-scip", type=int, default=0, help="SCIP uncapped re-timed on the first N")
    args = ap.parse_args(argv)
    try:
        s = evaluate(
            args.data,
            args.models,
            args.out,
            args.n,
            args.cap_ms / 1e3,
            args.methods,
            not args.no_scip,
            tuple(c / 1e3 for c in args.scip_caps_ms),
            args.n_scip,
        )
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(s.to_string(index=False), file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
