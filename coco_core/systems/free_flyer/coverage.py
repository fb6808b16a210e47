"""Old and new CoCo models side by side on three test sets: the original test split, the
overlap-heavy split (the ``cover`` profiles' test split: boxes from the reference's older
generators, overlapping and past the table edge, its own seed), and the closed loop.

``python -m coco_core.systems.free_flyer.coverage --out results/coverage`` writes, per (model, test set), a
per-problem (or per-step) Parquet file under ``<out>/`` (a finished one is skipped: the run
resumes) and the tables ``<out>/summary.csv`` (one row per model and test set) and
``<out>/by_overlap.csv`` (the single-solve splits, by whether a scene holds an overlapping box
pair). Every counted answer passed the independent verifier (the online harness checks it).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from coco_core.evaluate import cost_stats, within
from coco_core.files import write_atomic
from coco_core.status import OPTIMAL_RTOL
from coco_core.systems.free_flyer.evaluate import run_method, summarize

ROOT = Path(__file__).resolve().parents[3]  # the repository (this file: coco_core/systems/free_flyer/)
CAP = 0.010


@dataclass(frozen=True)
class Model:
    name: str
    checkpoint: str  # relative to the repository root
    family: str  # "paper" (knot-only formulation) or "path" (path-safe, the controller's)
    description: str


MODELS = (
    Model("paper", "models/paper/coco.pt", "paper", "paper formulation, paper distribution (Figures 2, 3)"),
    Model("paper-cover", "models/paper-cover/coco.pt", "paper", "paper formulation, + coverage data"),
    Model("path", "models/path/coco.pt", "path", "path-safe, paper distribution (the controller before)"),
    Model("path-cover-r0", "models/path-cover/r0/coco.pt", "path", "path-safe, + coverage data"),
    Model("path-cover-r1", "models/path-cover/r1/coco.pt", "path", "r0 + DAgger round 1"),
    Model("path-cover-r2", "models/path-cover/r2/coco.pt", "path", "r1 + DAgger round 2"),
)
#: family -> (test set name -> dataset whose test split it is)
SPLITS = {
    "paper": {"original": "data/paper", "overlap": "data/cover"},
    "path": {"original": "data/path", "overlap": "data/path-cover"},
}


def overlap_pairs(boxes: np.ndarray) -> np.ndarray:
    """Per scene (B, n, 4), the number of box pairs whose interiors intersect."""
    b = np.asarray(boxes)
    lo_x, hi_x, lo_y, hi_y = (b[..., k] for k in range(4))
    hit = (
        (lo_x[:, :, None] < hi_x[:, None, :])
        & (lo_x[:, None, :] < hi_x[:, :, None])
        & (lo_y[:, :, None] < hi_y[:, None, :])
        & (lo_y[:, None, :] < hi_y[:, :, None])
    )
    n = b.shape[1]
    return hit[:, np.triu_indices(n, 1)[0], np.triu_indices(n, 1)[1]].sum(axis=1)


def single_solve(model: Model, set_name: str, root: str, out: Path, n: int | None) -> pd.DataFrame:
    """Per-problem records of the online solver with this model on a test split."""
    from coco_core.learn.checkpoint import load_predictor
    from coco_core.online.search import OnlineSettings
    from coco_core.systems.free_flyer.data import load_dataset
    from coco_core.systems.free_flyer.system import online_solver

    path = out / f"{model.name}__{set_name}.parquet"
    test = load_dataset(ROOT / root, "test")
    n = len(test) if n is None else min(n, len(test))
    if path.exists():
        df = pd.read_parquet(path)
        if len(df) == n:
            return df
    solver = online_solver(
        load_predictor(ROOT / model.checkpoint), test.config, OnlineSettings(time_budget=CAP)
    )
    df = run_method(model.name, solver, test, n)
    df["overlap_pairs"] = overlap_pairs(test.obstacles[:n])
    df["test_set"] = set_name
    write_atomic(path, lambda tmp: df.to_parquet(tmp, index=False))
    return df


def closed_loop(model: Model, set_name: str, root: str, out: Path, scenes: int, steps: int) -> pd.DataFrame:
    """Per-step records of the controller with this model on the first test scenes."""
    from coco_core.control import CocoPlanner, Controller
    from coco_core.learn.checkpoint import load_predictor
    from coco_core.systems.free_flyer.closed_loop import run_episodes
    from coco_core.systems.free_flyer.data import load_dataset

    path = out / f"{model.name}__loop_{set_name}.parquet"
    if path.exists():
        df = pd.read_parquet(path)
        if df["episode"].nunique() == scenes and df["step"].max() == steps:
            return df
    test = load_dataset(ROOT / root, "test")
    ctl = Controller(CocoPlanner(load_predictor(ROOT / model.checkpoint)))
    df = run_episodes(ctl, test, scenes, steps, f"{model.name} loop {set_name}", every=100)
    df["overlap_pairs"] = np.repeat(overlap_pairs(test.obstacles[:scenes]), steps + 1)
    write_atomic(path, lambda tmp: df.to_parquet(tmp, index=False))
    return df


def single_row(model: Model, set_name: str, df: pd.DataFrame) -> dict:
    s = summarize(df, CAP).iloc[0].to_dict()
    keep = (
        "n",
        "feasible_within_cap",
        "optimal_share_of_feasible",
        "cost_ratio_mean",
        "time_median_ms",
        "time_p99_ms",
    )
    return {"model": model.name, "test_set": set_name, **{k: s[k] for k in keep}}


def loop_row(model: Model, set_name: str, steps: pd.DataFrame, xg_of: dict, config) -> dict:
    from coco_core.systems.free_flyer.closed_loop import episodes_of

    run = steps[steps["status"] != "end"]
    eps = episodes_of(steps, config, xg_of)
    ratio = {}
    ref_path = ROOT / "results" / "closed_loop" / "scip_uncapped.parquet"
    if set_name == "original" and ref_path.exists():  # SCIP uncapped on the same scenes (make closed-loop)
        ref = pd.read_parquet(ref_path)
        ref = episodes_of(ref[ref["episode"].isin(eps["episode"])], config, xg_of)
        both = eps.merge(ref, on="episode", suffixes=("", "_ref"))
        r = both["cost"] / both["cost_ref"]
        ratio = {"cost_vs_scip_median": float(r.median()), "cost_vs_scip_mean": float(r.mean())}
    return {
        "model": model.name,
        "test_set": f"closed_loop_{set_name}",
        "n": len(eps),
        "steps": len(run),
        "no_plan_steps": int(eps["no_plan_steps"].sum()),
        "no_plan_share": float(eps["no_plan_steps"].sum() / max(len(run), 1)),
        "goal_reached": int(eps["goal"].sum()),
        "collision_path_episodes": int(eps["collision_path"].sum()),
        "unsafe_steps": int(eps["unsafe_steps"].sum()),
        "time_median_ms": float(1e3 * run["time_s"].median()),
        "time_p99_ms": float(1e3 * run["time_s"].quantile(0.99)),
        **ratio,
    }


def by_overlap(df: pd.DataFrame) -> list[dict]:
    rows = []
    for has, g in df.groupby(df["overlap_pairs"] > 0):
        feasible = g["feasible"].to_numpy(bool)
        costs = cost_stats(g["cost"], g["cost_opt"], feasible)
        rows.append(
            {
                "model": g["method"].iloc[0],
                "test_set": g["test_set"].iloc[0],
                "overlapping_pair": bool(has),
                "n": len(g),
                "feasible_within_cap": float((feasible & within(g["time_total"], CAP)).mean()),
                "optimal_share_of_feasible": costs["optimal_share"],
                "cost_ratio_mean": costs["ratio_mean"],
            }
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m coco_core.systems.free_flyer.coverage", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "coverage")
    ap.add_argument("--models", nargs="*", default=None, help="default: every model whose checkpoint exists")
    ap.add_argument("--n", type=int, default=None, help="test problems per split (default: all)")
    ap.add_argument("--scenes", type=int, default=300, help="closed-loop episodes per scene set")
    ap.add_argument("--steps", type=int, default=40, help="closed-loop steps per episode")
    ap.add_argument("--no-loop", action="store_true", help="skip the closed loop")
    args = ap.parse_args(argv)
    from coco_core.systems.free_flyer.data import load_dataset
    from coco_core.threads import limit_threads

    known = {m.name: m for m in MODELS}
    unknown = set(args.models or ()) - set(known)
    if unknown:
        ap.error(f"unknown models {sorted(unknown)}; choose from {sorted(known)}")
    models = [known[n] for n in (args.models or known) if (ROOT / known[n].checkpoint).exists()]
    args.out.mkdir(parents=True, exist_ok=True)
    rows, overlap = [], []
    limit_threads()
    for m in models:
        for set_name, root in SPLITS[m.family].items():
            df = single_solve(m, set_name, root, args.out, args.n)
            rows.append(single_row(m, set_name, df))
            overlap += by_overlap(df)
            print(f"== {m.name} on {set_name}: {rows[-1]}", file=sys.stderr)
        if m.family == "path" and not args.no_loop:
            for set_name, root in SPLITS["path"].items():
                test = load_dataset(ROOT / root, "test")
                steps = closed_loop(m, set_name, root, args.out, args.scenes, args.steps)
                xg_of = {i: test.xg[i] for i in range(args.scenes)}
                rows.append(loop_row(m, set_name, steps, xg_of, test.config))
                print(f"== {m.name} closed loop on {set_name}: {rows[-1]}", file=sys.stderr)
    pd.DataFrame(rows).to_csv(args.out / "summary.csv", index=False)
    pd.DataFrame(overlap).to_csv(args.out / "by_overlap.csv", index=False)
    meta = {
        "cap_s": CAP,
        "optimal_rtol": OPTIMAL_RTOL,
        "models": [m.__dict__ for m in models],
        "splits": SPLITS,
    }
    meta |= {"scenes": args.scenes, "steps": args.steps, "n": args.n}
    (args.out / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")
    print(pd.DataFrame(rows).to_string(index=False), file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
