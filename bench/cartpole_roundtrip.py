"""The cvxpy front door checked on a known problem: the cart-pole restated in cvxpy
(:mod:`coco_core.systems.cartpole.cvxpy_model`) against the hand-written system.

``python -m bench.cartpole_roundtrip --out results/cvxpy`` runs three stages, each
resumable (the labels live in a dataset store, the models in ``--work``):

1. **SCIP.** The first ``--n-scip`` draws of the test stream, each solved by SCIP on both
   standard forms at a tight gap; statuses compared, costs compared, and each optimum checked
   by the other system's verifier and cost (the same point, the same problem).
2. **Training.** The first ``--n-train`` draws of the hand-written training stream, labelled
   again through ``CoCo.train`` (SCIP on the cvxpy form); the hand-written classifier is
   trained on the committed labels of the same draws, with the same settings (bounded by
   ``--max-epochs``, not by time, so that a busy machine trains both alike).
3. **Online.** Both on the first ``--n-test`` problems of the committed test split, one after
   the other per problem in one process, one thread, the same budget and ``max_solves``:
   feasible share, optimal share (J <= (1 + 1e-3) J*), median and p99 of the wall time.

Writes ``<out>/roundtrip_scip.csv`` (per draw), ``<out>/roundtrip.csv`` (the online summary)
and ``<out>/roundtrip.json`` (settings, seeds, sizes, the SCIP comparison).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]


def _scip_stage(hand, mine, indices, seed: int, gap: float, time_limit: float) -> pd.DataFrame:
    from coco_core.generic.micp import solve_micp
    from coco_core.solvers import ScipSettings

    settings = ScipSettings(gap=gap, time_limit=time_limit)
    rows = []
    n = len(indices)
    for k, i in enumerate(indices):
        th = hand.check_theta(hand.sample(seed, i))
        a = solve_micp(hand, th, settings)
        b = solve_micp(mine, {"x0": th["x0"]}, settings)
        row = {
            "index": i,
            "time_limit_s": time_limit,
            "status_hand": a.status,
            "status_cvxpy": b.status,
            "cost_hand": a.cost,
            "cost_cvxpy": b.cost,
        }
        if a.z is not None and b.z is not None:
            # each optimum through the other system: its verifier and its cost
            row["hand_point_ok_in_cvxpy"] = mine.verify({"x0": th["x0"]}, a.z, a.y).ok
            row["cvxpy_point_ok_in_hand"] = hand.verify(th, b.z, b.y).ok
            row["cost_of_cvxpy_point_in_hand"] = hand.cost(th, b.z, b.y)
        rows.append(row)
        if (k + 1) % 10 == 0:
            print(f"[scip] {k + 1}/{n}", file=sys.stderr, flush=True)
    return pd.DataFrame(rows)


def _incumbents(df: pd.DataFrame) -> dict:
    both = df[df.cost_hand.notna() & df.cost_cvxpy.notna()]
    rel = (both.cost_cvxpy - both.cost_hand).abs() / both.cost_hand.abs().clip(lower=1e-9)
    return {
        "both_with_a_point": len(both),
        "both_with_a_point_rel_cost_diff_max": float(rel.max()) if len(rel) else None,
        "both_with_a_point_within_1e-6": int((rel <= 1e-6).sum()),
        "feasibility_equal": int(
            ((df.status_hand == "infeasible") == (df.status_cvxpy == "infeasible")).sum()
        ),
    }


def _hand_ranker(hand, data: Path, n_train: int, settings, path: Path):
    from coco_core.generic.dataset import fingerprint, load_problems
    from coco_core.generic.predictors import GlobalClassifier, load_ranker

    if path.exists():
        return load_ranker(path)
    train, _ = load_problems(data, "train", hand)
    train = train.subset(np.flatnonzero(train.index < n_train))
    meta = {
        "system": hand.name,
        "config": hand.config_dict(),
        "data": str(data),
        "data_fingerprint": fingerprint(data, "train"),
        "n_problems": len(train),
        "draws": n_train,
    }
    r = GlobalClassifier.train(train.features, train.y, settings, meta)
    r.save(path)
    return r


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m bench.cartpole_roundtrip", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "cvxpy")
    ap.add_argument("--work", type=Path, default=ROOT / "build" / "roundtrip")
    ap.add_argument("--data", type=Path, default=ROOT / "data" / "cartpole")
    ap.add_argument("--n-scip", type=int, default=200)
    ap.add_argument("--scip-gap", type=float, default=1e-6)
    ap.add_argument("--scip-time-limit", type=float, default=10.0)
    ap.add_argument(
        "--scip-retry-time-limit",
        type=float,
        default=120.0,
        help="stage scip-retry: the longer limit (scip-summary: only the summary)",
    )
    ap.add_argument("--n-train", type=int, default=8000, help="draws of the training stream (seed 1)")
    ap.add_argument("--n-test", type=int, default=1000)
    ap.add_argument("--minutes", type=float, default=60.0, help="a time limit out of reach: epochs bound it")
    ap.add_argument("--max-epochs", type=int, default=400)
    ap.add_argument("--max-solves", type=int, default=10)
    ap.add_argument("--budget-ms", type=float, default=10.0)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument(
        "--stages",
        nargs="+",
        default=["scip", "scip-retry", "train", "online"],
        choices=["scip", "scip-retry", "scip-summary", "train", "online"],
    )
    args = ap.parse_args(argv)

    from coco_core.threads import limit_threads

    limit_threads()
    from coco_core import CoCo
    from coco_core.cvx.system import CvxpySystem
    from coco_core.generic.dataset import load_problems, read_manifest
    from coco_core.learn.train_loop import MlpTrainSettings
    from coco_core.online.solver import OnlineSolver, settings_for
    from coco_core.systems.cartpole.cvxpy_model import cartpole_problem
    from coco_core.systems.cartpole.system import CartPole

    hand = CartPole()
    problem = cartpole_problem(hand.config)
    args.out.mkdir(parents=True, exist_ok=True)
    args.work.mkdir(parents=True, exist_ok=True)
    manifest = read_manifest(args.data)
    seeds = {k: v["seed"] for k, v in manifest["splits"].items()}
    meta_path = args.out / "roundtrip.json"
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    meta.pop("command", None)
    meta.setdefault("commands", []).append(
        "python -m bench.cartpole_roundtrip " + " ".join(argv if argv is not None else sys.argv[1:])
    )

    if {"scip", "scip-retry", "scip-summary"} & set(args.stages):
        mine = CvxpySystem(problem)
        path = args.out / "roundtrip_scip.csv"
        if "scip" in args.stages:
            df = _scip_stage(
                hand, mine, range(args.n_scip), seeds["test"], args.scip_gap, args.scip_time_limit
            )
        else:
            df = pd.read_csv(path)
            if "time_limit_s" not in df:  # written before the column existed: the first pass's limit
                df.insert(1, "time_limit_s", args.scip_time_limit)
        if "scip-retry" in args.stages:  # the draws that hit the time limit on either side, longer
            late = df.index[(df.status_hand == "time_limit") | (df.status_cvxpy == "time_limit")]
            again = _scip_stage(
                hand,
                mine,
                df.loc[late, "index"].tolist(),
                seeds["test"],
                args.scip_gap,
                args.scip_retry_time_limit,
            )
            df = pd.concat([df.drop(index=late), again]).sort_values("index").reset_index(drop=True)
        df.to_csv(path, index=False)
        both = df[(df.status_hand == "optimal") & (df.status_cvxpy == "optimal")]
        rel = (both.cost_cvxpy - both.cost_hand).abs() / both.cost_hand.abs().clip(lower=1e-9)
        meta["scip"] = {
            "draws": args.n_scip,
            "seed": seeds["test"],
            "gap": args.scip_gap,
            "time_limit_s": sorted(set(df.time_limit_s.astype(float))),
            "statuses_equal": int((df.status_hand == df.status_cvxpy).sum()),
            "both_optimal": len(both),
            "rel_cost_diff_max": float(rel.max()) if len(rel) else None,
            "rel_cost_diff_median": float(rel.median()) if len(rel) else None,
            "within_1e-6": int((rel <= 1e-6).sum()),
            # every draw both solved to a point, certified or at the time limit (the incumbents)
            **_incumbents(df),
            "hand_points_verified_by_cvxpy": int(both.hand_point_ok_in_cvxpy.sum()),
            "cvxpy_points_verified_by_hand": int(both.cvxpy_point_ok_in_hand.sum()),
            "status_pairs": df.groupby(["status_hand", "status_cvxpy"])
            .size()
            .rename("n")
            .reset_index()
            .to_dict("records"),
        }
        meta_path.write_text(json.dumps(meta, indent=1))

    settings = MlpTrainSettings(minutes=args.minutes, max_epochs=args.max_epochs, seed=0)
    model_dir = args.work / f"cvxpy-{args.n_train}"
    hand_path = args.work / f"hand-{args.n_train}.npz"
    if "train" in args.stages:
        thetas = [{"x0": hand.sample(seeds["train"], i)["x0"]} for i in range(args.n_train)]
        coco = CoCo(problem)
        report = coco.train(
            thetas,
            data=args.work / f"data-{args.n_train}",
            workers=args.workers,
            minutes=args.minutes,
            max_epochs=args.max_epochs,
            seed=0,
        )
        coco.save(model_dir)
        r = _hand_ranker(hand, args.data, args.n_train, settings, hand_path)
        meta["train"] = {
            "draws": args.n_train,
            "seed": seeds["train"],
            "cvxpy": {k: report[k] for k in ("n_optimal", "n_infeasible", "n_skipped", "n_strategies")},
            "hand_n_optimal": r.meta["n_problems"],
            "settings": settings.to_dict(),
        }
        meta_path.write_text(json.dumps(meta, indent=1))

    if "online" in args.stages:
        from coco_core.generic.evaluate import summarize
        from coco_core.generic.predictors import load_ranker
        from coco_core.reproduction import machine

        coco = CoCo.load(model_dir, problem)
        ranker = load_ranker(hand_path)
        budget = args.budget_ms / 1e3
        hand_solver = OnlineSolver(
            hand, ranker, settings_for(ranker, hand, max_solves=args.max_solves, time_budget=budget)
        )
        test, _ = load_problems(args.data, "test", hand)
        n = min(args.n_test, len(test))
        solve = {
            "hand": lambda th: hand_solver.solve(th),
            "cvxpy": lambda th: coco.solve({"x0": th["x0"]}, budget=budget, max_solves=args.max_solves),
        }
        for f in solve.values():  # first-call costs, untimed
            f(test.theta_at(0))
        rows = []
        for i in range(n):
            th = test.theta_at(i)
            for who in ("hand", "cvxpy") if i % 2 == 0 else ("cvxpy", "hand"):
                t0 = time.perf_counter()
                a = solve[who](th)
                wall = time.perf_counter() - t0
                rows.append(
                    {
                        "method": who,
                        "problem": int(test.index[i]),
                        "status": a.status,
                        "feasible": a.status == "feasible",
                        "late": bool(a.late),
                        "cost": a.cost if who == "hand" else a.value,
                        "time_s": wall,
                        "n_solves": a.n_solves,
                    }
                )
            if (i + 1) % 200 == 0:
                print(f"[online] {i + 1}/{n}", file=sys.stderr, flush=True)
        per = pd.DataFrame(rows)
        per.to_csv(args.work / "roundtrip_online.csv", index=False)
        summary = summarize(per, test, budget)  # the generic evaluation's columns and rules
        summary.to_csv(args.out / "roundtrip.csv", index=False, float_format="%.4f")
        med = summary.set_index("method").median_ms
        meta["online"] = {
            "n_test": n,
            "budget_ms": args.budget_ms,
            "max_solves": args.max_solves,
            "median_ratio_cvxpy_over_hand": float(med["cvxpy"] / med["hand"]),
            "machine": machine(),
        }
        meta_path.write_text(json.dumps(meta, indent=1))
        print(summary.to_string(index=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
