"""Choosing a chain's online settings on a development split, never on the test split.

``python -m coco_core.generic.tune --data data/cartpole-dev --split dev --chain
models/cartpole/coco_plus.npz --out results/cartpole/tuning.csv`` runs the chain's online
solver with every combination of ``--best-of`` and ``--stop-confidence`` on the split's
problems (its other settings as the file carries them), summarises each as the evaluation does
(verified feasible within the cap, optimal share, median time), and marks the choice: among
the settings with feasible >= ``--min-feasible-pct`` and median <= ``--max-median-ms``, the
highest optimal share, then the lowest median.
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import numpy as np
import pandas as pd

from coco_core.generic.dataset import load_problems
from coco_core.generic.evaluate import run_online, summarize
from coco_core.generic.predictors import load_ranker
from coco_core.online.solver import OnlineSolver, settings_for


def tune(
    data: Path,
    split: str,
    chain: Path,
    best_of: list[int],
    stop_confidence: list[float | None],
    cap: float = 0.010,
    min_feasible_pct: float = 99.9,
    max_median_ms: float = 1.0,
    n: int | None = None,
) -> pd.DataFrame:
    """One row per setting (best_of, stop_confidence), with ``chosen`` True on one of them."""
    problems, system = load_problems(data, split)
    if not len(problems):
        raise ValueError(f"{data}: split {split!r} holds no certified-optimal problems")
    n = len(problems) if n is None else min(n, len(problems))
    ranker = load_ranker(chain)
    rows = []
    for b, c in itertools.product(best_of, stop_confidence):
        name = f"best_of={b} stop_confidence={c}"
        solver = OnlineSolver(
            system, ranker, settings_for(ranker, system, best_of=b, stop_confidence=c, time_budget=cap)
        )
        row = summarize(run_online(name, solver, problems, n, progress=False), problems, cap).iloc[0]
        rows.append({"best_of": b, "stop_confidence": c, **row.drop("method").to_dict()})
        feas, opt, med = row["feasible_pct"], row["optimal_pct_of_feasible"], row["median_ms"]
        print(f"{name}: {feas:.2f} % feasible, {opt:.2f} % optimal, median {med:.3f} ms")
    df = pd.DataFrame(rows)
    ok = (df["feasible_pct"] >= min_feasible_pct) & (df["median_ms"] <= max_median_ms)
    df["chosen"] = False
    if ok.any():
        best = df[ok].sort_values(["optimal_pct_of_feasible", "median_ms"], ascending=[False, True]).index[0]
        df.loc[best, "chosen"] = True
    df["split"], df["n"], df["rule"] = (
        split,
        n,
        f"feasible >= {min_feasible_pct} %, median <= {max_median_ms} ms",
    )
    return df


def _confidence(text: str) -> float | None:
    return None if text.lower() == "none" else float(text)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m coco_core.generic.tune", description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--split", default="dev")
    ap.add_argument("--chain", type=Path, required=True)
    ap.add_argument("--best-of", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--stop-confidence", type=_confidence, nargs="+", default=[None, 0.8, 0.9, 0.95])
    ap.add_argument("--cap-ms", type=float, default=10.0)
    ap.add_argument("--min-feasible-pct", type=float, default=99.9)
    ap.add_argument("--max-median-ms", type=float, default=1.0)
    ap.add_argument("--n", type=int, default=None)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    if args.split == "test":
        ap.error("tuning on the test split would report a tuned result as a held-out one: use a dev split")
    df = tune(
        args.data, args.split, args.chain, args.best_of, args.stop_confidence, args.cap_ms / 1e3,
        args.min_feasible_pct, args.max_median_ms, args.n,
    )  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    df.to_csv(args.out, index=False, float_format="%.4f")
    chosen = df[df["chosen"]]
    if chosen.empty:
        print("no setting meets the rule")
        return 1
    r = chosen.iloc[0]
    sc = "none" if r["stop_confidence"] is None or np.isnan(r["stop_confidence"]) else r["stop_confidence"]
    print(f"chosen: --best-of {int(r['best_of'])} --stop-confidence {sc} -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
