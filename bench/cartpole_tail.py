"""The cart-pole's tail benchmark: CoCo+ with the pinned problem solved on the full standard
form (:class:`~coco_core.generic.pinned.PinnedProblem`) and condensed to the cart forces
(:class:`~coco_core.systems.cartpole.pinned.CondensedPinned`, the system's own pinned solver),
both with the reach screen, on the test split and on fresh draws, the two variants alternating
problem by problem in one process.

``python -m bench.cartpole_tail --out results/cartpole/tail.csv`` writes one row
per (problems, variant): the median, p99 and share within the budget of the wall time, the
mean number of candidates solved (a screened one counts, as in the online solver) and of
Clarabel solves, and how many answers differ from the other variant's when the budget is
unbounded: ``answers_differ`` by status, cost to 1e-9 relative or the chosen y;
``cost_differ_1e-6`` by cost beyond 1e-6 relative; ``status_or_y_differ`` by status or chosen y
alone. Fresh draws are ``system.sample(seed, i)`` for a new seed: a draw counts as a problem
when CoCo+ (either variant, unbounded) verifies a point for it or SCIP finds one (asked only
for the draws CoCo+ misses and the relaxation does not prove infeasible; most uniform draws
are infeasible), so the share within the budget is over feasible problems, like the test
split's.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from coco_core.generic.dataset import GROUND_TRUTH, load_problems, read_manifest
from coco_core.generic.micp import solve_micp
from coco_core.generic.pinned import PinnedProblem, Relaxation
from coco_core.generic.predictors import load_ranker
from coco_core.online.solver import OnlineSolver, settings_for
from coco_core.systems import get_system
from coco_core.systems.cartpole.pinned import CondensedPinned

VARIANTS = ("full_form", "condensed")


def _solvers(system, ranker, budget: float) -> dict[str, OnlineSolver]:
    out = {}
    for name in VARIANTS:
        pinned = PinnedProblem(system) if name == "full_form" else CondensedPinned(system)
        out[name] = OnlineSolver(system, ranker, settings_for(ranker, system, time_budget=budget), pinned)
    return out


def _count_clarabel(solver: OnlineSolver) -> list[int]:
    """Wrap the solver's pinned solve to count the solves Clarabel ran (per call: box[0])."""
    pinned = solver.pinned()
    box, solve = [0], pinned.solve

    def counted(y):
        r = solve(y)
        box[0] += "screened" not in r.info
        return r

    pinned.solve = counted
    return box


def run(system, ranker, thetas: list, budget: float, progress: str = "") -> pd.DataFrame:
    """Both variants on every θ, alternating which goes first; one row per (θ, variant)."""
    solvers = _solvers(system, ranker, budget)
    counts = {name: _count_clarabel(s) for name, s in solvers.items()}
    for s in solvers.values():
        s.warm_up(thetas[0])
    rows, last = [], time.monotonic()
    for i, theta in enumerate(thetas):
        order = VARIANTS if i % 2 == 0 else VARIANTS[::-1]
        for name in order:
            counts[name][0] = 0
            a = solvers[name].solve(theta)
            rows.append(
                {
                    "i": i,
                    "variant": name,
                    "status": a.status,
                    "late": a.late,
                    "cost": a.cost,
                    "y": None if a.y is None else np.asarray(a.y, np.int8).tobytes(),
                    "time_s": a.time_total,
                    "n_solves": a.n_solves,
                    "n_clarabel": counts[name][0],
                }
            )
        if progress and time.monotonic() - last > 30:
            last = time.monotonic()
            print(f"[{progress}] {i + 1}/{len(thetas)}", file=sys.stderr, flush=True)
    return pd.DataFrame(rows)


def differences(unbounded: pd.DataFrame) -> pd.DataFrame:
    """Per θ, where the variants' unbounded answers differ: ``any`` (status, cost to 1e-9
    relative, or y), ``cost_1e6`` (cost beyond 1e-6 relative), ``status_or_y``."""
    a = unbounded[unbounded.variant == VARIANTS[0]].set_index("i").sort_index()
    b = unbounded[unbounded.variant == VARIANTS[1]].set_index("i").sort_index()
    both_nan = a.cost.isna() & b.cost.isna()
    status_or_y = (a.status != b.status) | (a.y.map(_bytes) != b.y.map(_bytes))
    cost_9 = ~(np.isclose(a.cost, b.cost, rtol=1e-9, atol=0.0) | both_nan)
    cost_6 = ~(np.isclose(a.cost, b.cost, rtol=1e-6, atol=0.0) | both_nan)
    return pd.DataFrame({"any": status_or_y | cost_9, "cost_1e6": cost_6, "status_or_y": status_or_y})


def _bytes(y) -> bytes:
    return y if isinstance(y, bytes) else b""


def summarize(timed: pd.DataFrame, diff: pd.DataFrame, problems: str, seed: int, budget: float) -> list[dict]:
    out = []
    for name in VARIANTS:
        g = timed[timed.variant == name]
        t = g.time_s.to_numpy() * 1e3
        ok = (g.status == "feasible") & ~g.late & (g.time_s <= budget)
        out.append(
            {
                "problems": problems,
                "seed": seed,
                "variant": name,
                "n": len(g),
                "median_ms": float(np.median(t)),
                "p99_ms": float(np.percentile(t, 99)),
                "max_ms": float(t.max()),
                "within_budget_pct": 100 * float(ok.mean()),
                "mean_solves": float(g.n_solves.mean()),
                "mean_clarabel_solves": float(g.n_clarabel.mean()),
                "answers_differ": int(diff["any"].sum()),
                "cost_differ_1e-6": int(diff.cost_1e6.sum()),
                "status_or_y_differ": int(diff.status_or_y.sum()),
            }
        )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.cartpole_tail", description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=Path("data/cartpole"))
    ap.add_argument("--model", type=Path, default=Path("models/cartpole/coco_plus.npz"))
    ap.add_argument("--n-test", type=int, default=None, help="first N test problems (default: all)")
    ap.add_argument("--fresh-seed", type=int, default=11)
    ap.add_argument("--n-fresh", type=int, default=4000, help="fresh draws (about 1/4 are feasible)")
    ap.add_argument("--scip-cap-s", type=float, default=60.0, help="SCIP's cap on a draw CoCo+ misses")
    ap.add_argument("--budget-ms", type=float, default=10.0)
    ap.add_argument("--out", type=Path, default=Path("results/cartpole/tail.csv"))
    args = ap.parse_args(argv)
    budget = args.budget_ms / 1e3
    ranker = load_ranker(args.model)
    test, system = load_problems(args.data, "test")
    n = len(test) if args.n_test is None else min(args.n_test, len(test))
    rows = []
    thetas = [test.theta_at(i) for i in range(n)]
    diff = differences(run(system, ranker, thetas, np.inf, "test, unbounded"))
    timed = run(system, ranker, thetas, budget, "test")
    seed = read_manifest(args.data)["splits"]["test"]["seed"]
    rows += summarize(timed, diff, "test", seed, budget)

    fresh_system = get_system("cartpole", **system.config_dict())
    draws = [fresh_system.check_theta(fresh_system.sample(args.fresh_seed, i)) for i in range(args.n_fresh)]
    unb = run(system, ranker, draws, np.inf, "fresh, unbounded")
    found = unb[unb.status == "feasible"].i.unique()
    feasible = set(found.tolist())
    missed = [i for i in range(len(draws)) if i not in feasible]
    n_unknown = 0
    relax = Relaxation(system)
    for k, i in enumerate(missed):
        if relax.solve(draws[i]) == "infeasible":
            continue  # the relaxation proves the MICP infeasible
        r = solve_micp(system, draws[i], GROUND_TRUTH, deadline=time.perf_counter() + args.scip_cap_s)
        if r.z is not None and system.verify(draws[i], r.z, r.y).ok:
            feasible.add(i)
        elif r.status != "infeasible":
            n_unknown += 1
        if k % 200 == 0:
            print(f"[fresh, SCIP] {k + 1}/{len(missed)}", file=sys.stderr, flush=True)
    keep = sorted(feasible)
    diff = differences(unb[unb.i.isin(keep)])
    timed = run(system, ranker, [draws[i] for i in keep], budget, "fresh")
    what = f"fresh ({len(draws)} draws, {n_unknown} undecided)"
    rows += summarize(timed, diff, what, args.fresh_seed, budget)
    out = pd.DataFrame(rows)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    out.to_csv(args.out, index=False, float_format="%.4f")
    print(out.to_string(index=False), file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
