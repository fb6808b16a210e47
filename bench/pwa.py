"""The PWA hybrid MPC through the front door, end to end:
``python -m bench.pwa --out results/cvxpy``.

Samples ``--n-train`` starts (seed ``--seed``), ``--n-dev`` development ones (seed + 2) and
``--n-test`` held-out ones (seed + 1); trains ``CoCo(pwa_problem())`` on the first, chooses
``best_of`` and ``stop_confidence`` on the second, labels the third with SCIP, then runs CoCo
and SCIP alternately on the feasible held-out starts (:mod:`coco_core.cvx.bench`). Resumable: the
labels live in dataset stores under ``--work``, the model in ``--work/model``. Writes
``<out>/pwa.csv`` (one summary row) and ``<out>/pwa.json`` (settings, seeds, training report).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.pwa", description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "cvxpy")
    ap.add_argument("--work", type=Path, default=ROOT / "build" / "pwa")
    ap.add_argument("--n-train", type=int, default=3000)
    ap.add_argument("--n-test", type=int, default=1000)
    ap.add_argument("--n-scip", type=int, default=300, help="held-out problems SCIP is timed on")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--max-epochs", type=int, default=2000)
    ap.add_argument("--budget-ms", type=float, default=10.0)
    ap.add_argument("--max-solves", type=int, default=None)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument(
        "--n-dev",
        type=int,
        default=300,
        help="draws (seed + 2) that choose best_of and stop_confidence; 0: neither",
    )
    args = ap.parse_args(argv)

    from coco_core import CoCo
    from coco_core.cvx import bench
    from coco_core.generic.dataset import load_problems
    from coco_core.systems.pwa.problem import PwaConfig, pwa_problem, sample_starts
    from coco_core.threads import limit_threads

    config = PwaConfig()
    problem = pwa_problem(config)
    model = args.work / f"model-{args.n_train}"
    if (model / "coco.json").exists():
        coco = CoCo.load(model, problem)
    else:
        coco = CoCo(problem)
        train = sample_starts(config, args.seed, args.n_train)
        limit_threads()
        coco.train(
            train,
            data=args.work / f"train-{args.n_train}",
            workers=args.workers,
            minutes=args.minutes,
            max_epochs=args.max_epochs,
        )
        coco.save(model)
    settings = _tune(coco, config, args, bench) if args.n_dev else {}
    test = sample_starts(config, args.seed + 1, args.n_test)
    data = args.work / f"test-{args.n_test}"
    truth = bench.label(coco, test, data, workers=args.workers)
    problems, _ = load_problems(data, "test", coco.system)
    limit_threads()
    per = bench.run(coco, problems, args.budget_ms / 1e3, args.max_solves, args.n_scip, settings)
    per.to_csv(args.work / "per_problem.csv", index=False)
    summary = bench.summarize(per, problems, args.budget_ms / 1e3)
    summary["n_test_draws"] = args.n_test
    summary["best_of"] = settings.get("best_of", 1)
    summary["stop_confidence"] = settings.get("stop_confidence")
    summary["n_infeasible_draws"] = int((truth.status == "infeasible").sum())
    args.out.mkdir(parents=True, exist_ok=True)
    pd.DataFrame([summary]).to_csv(args.out / "pwa.csv", index=False, float_format="%.4f")
    meta = {
        "command": "python -m bench.pwa " + " ".join(argv or sys.argv[1:]),
        "config": asdict(config),
        "seeds": {"train": args.seed, "test": args.seed + 1, "dev": args.seed + 2},
        "online_settings": settings,
        "train": coco.report,
        "summary": summary,
    }
    (args.out / "pwa.json").write_text(json.dumps(meta, indent=1, default=float))
    print(json.dumps(summary, indent=1, default=float))
    return 0


#: the candidates of the online choice: the cheapest of the first ``best_of`` verified answers,
#: unless the classifier's probability of the first reaches ``stop_confidence``
GRID = [
    {"best_of": b, "stop_confidence": c}
    for b in (1, 2, 3)
    for c in (None, 0.9, 0.95, 0.99)
    if b > 1 or c is None
]


def _tune(coco, config, args, bench) -> dict:
    """The online choice on the development draws (never the test draws), budget unbounded so
    the choice does not depend on the machine's load: the fewest mean convex solves among the
    settings whose optimal share is within 0.5 points of the best. -> ``<out>/pwa_tuning.csv``."""
    from coco_core.generic.dataset import load_problems
    from coco_core.systems.pwa.problem import sample_starts

    dev = sample_starts(config, args.seed + 2, args.n_dev)
    data = args.work / f"dev-{args.n_dev}"
    bench.label(coco, dev, data, workers=args.workers)
    problems, _ = load_problems(data, "test", coco.system)
    rows = []
    for g in GRID:
        s = bench.summarize(bench.run(coco, problems, 1.0, args.max_solves, 0, g), problems, 1.0)
        optimal = s["feasible_pct"] * s["optimal_pct_of_feasible"] / 100  # of all dev problems
        rows.append({**g, "optimal_pct": optimal, "mean_solves": s["mean_solves"]})
    table = pd.DataFrame(rows)
    args.out.mkdir(parents=True, exist_ok=True)
    table.to_csv(args.out / "pwa_tuning.csv", index=False, float_format="%.4f")
    good = table[table.optimal_pct >= table.optimal_pct.max() - 0.5]
    pick = good.sort_values(["mean_solves", "best_of"]).iloc[0]
    out = {"best_of": int(pick.best_of)}
    if pd.notna(pick.stop_confidence):
        out["stop_confidence"] = float(pick.stop_confidence)
    return out


if __name__ == "__main__":
    raise SystemExit(main())
