"""The PWA hybrid MPC through the front door, end to end:
``python -m coco_core.systems.pwa.bench --out results/cvxpy``.

Samples ``--n-train`` starts (seed ``--seed``) and ``--n-test`` held-out ones (seed + 1),
trains ``CoCo(pwa_problem())`` on the first, labels the second with SCIP, then runs CoCo and
SCIP alternately on the feasible held-out starts (:mod:`coco_core.cvx.bench`). Resumable: the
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

ROOT = Path(__file__).resolve().parents[3]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m coco_core.systems.pwa.bench", description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "cvxpy")
    ap.add_argument("--work", type=Path, default=ROOT / "build" / "pwa")
    ap.add_argument("--n-train", type=int, default=3000)
    ap.add_argument("--n-test", type=int, default=1000)
    ap.add_argument("--n-scip", type=int, default=300, help="held-out problems SCIP is timed on")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--minutes", type=float, default=2.0)
    ap.add_argument("--budget-ms", type=float, default=10.0)
    ap.add_argument("--max-solves", type=int, default=None)
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args(argv)

    from coco_core import CoCo
    from coco_core.cvx import bench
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
        coco.train(train, data=args.work / f"train-{args.n_train}", workers=args.workers, minutes=args.minutes)
        coco.save(model)
    test = sample_starts(config, args.seed + 1, args.n_test)
    truth = bench.label(coco, test, args.work / f"test-{args.n_test}", workers=args.workers)
    limit_threads()
    per = bench.run(coco, test, truth, args.budget_ms / 1e3, args.max_solves, args.n_scip)
    per.to_csv(args.work / "per_problem.csv", index=False)
    summary = bench.summarize(per, args.budget_ms / 1e3)
    summary["n_test_draws"] = args.n_test
    summary["n_infeasible_draws"] = int((truth.status == "infeasible").sum())
    args.out.mkdir(parents=True, exist_ok=True)
    pd.DataFrame([summary]).to_csv(args.out / "pwa.csv", index=False, float_format="%.4f")
    meta = {
        "command": "python -m coco_core.systems.pwa.bench " + " ".join(argv or sys.argv[1:]),
        "config": asdict(config),
        "seeds": {"train": args.seed, "test": args.seed + 1},
        "train": coco.report,
        "summary": summary,
    }
    (args.out / "pwa.json").write_text(json.dumps(meta, indent=1, default=float))
    print(json.dumps(summary, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
