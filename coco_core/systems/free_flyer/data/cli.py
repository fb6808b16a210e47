"""The free-flyer's ``python -m coco_core generate`` (:data:`GENERATE`: a named profile's
dataset), and ``python -m coco_core.systems.free_flyer.data audit``: a random sample re-solved
with SCIP's default settings, cost and status compared with the stored rows."""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

import numpy as np

from coco_core.systems.base import Command
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.data.load import load_rows, read_manifest
from coco_core.systems.free_flyer.data.profiles import PROFILES, make_profile
from coco_core.systems.free_flyer.data.rows import generate
from coco_core.systems.free_flyer.micp import ScipSettings, solve_micp
from coco_core.systems.free_flyer.problem import Scene


def audit(root: Path, sample: int = 200, seed: int = 0, progress: bool = True) -> dict:
    """Re-solve a random sample with SCIP's default settings; compare cost and status."""
    from coco_core.progress import progress as show

    manifest = read_manifest(root)
    if not manifest.get("complete"):
        warnings.warn(
            f"{root}: the dataset is unfinished (manifest not complete): auditing only the shards "
            "written so far; run `python -m coco_core generate` again to finish it",
            stacklevel=2,
        )
    cfg = FreeFlyerConfig.from_dict(manifest["config"])
    rows = load_rows(root)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(rows), size=min(sample, len(rows)), replace=False)
    settings = ScipSettings(preset="default", gap=1e-6, time_limit=120.0)
    worst, disagree = 0.0, []
    for i in show(pick, desc="audit", disable=not progress):
        r = rows.iloc[int(i)]
        scene = Scene(np.array(r["x0"]), np.array(r["xg"]), np.stack(r["obstacles"]), cfg)
        sol = solve_micp(cfg, scene, settings)
        if sol.status != r["status"]:
            disagree.append(
                {"index": int(r["index"]), "split": r["split"], "stored": r["status"], "now": sol.status}
            )
        elif sol.optimal:
            worst = max(worst, abs(sol.cost - r["cost"]) / max(1.0, abs(sol.cost)))
    return {
        "complete": bool(manifest.get("complete")),
        "sample": len(pick),
        "seed": seed,
        "max_rel_cost_diff": worst,
        "status_disagreements": disagree,
        "settings": settings.to_dict(),
    }


def _generate_arguments(g) -> None:
    g.add_argument(
        "--profile", choices=sorted(PROFILES), default="ci", help="default ci; --out data/<profile>"
    )
    g.add_argument("--n", type=int, default=None, help="total feasible problems (split 9:1)")
    g.add_argument("--seed", type=int, default=None)
    g.add_argument("--steps", type=int, default=None, help="horizon (config n_steps)")
    g.add_argument("--obstacles", type=int, default=None, help="boxes per scene")
    g.add_argument("--shard-size", type=int, default=None, help="problems per shard")
    ex = g.add_mutually_exclusive_group()
    ex.add_argument("--workers", type=int, default=2, help="solver processes (default 2)")
    ex.add_argument("--scheduler", default=None, help="dask scheduler address, e.g. tcp://host:8786")
    g.add_argument("--no-progress", action="store_true")
    g.add_argument(
        "--rows-from",
        type=Path,
        default=None,
        help="a dataset of the same scenes and SCIP settings (e.g. data/paper for --profile ci): "
        "its rows are taken, not solved again, where it has them",
    )


def _generate(system, args) -> int:
    changes = {}
    if args.steps is not None:
        changes["n_steps"] = args.steps
    if args.obstacles is not None:
        changes["n_obstacles"] = args.obstacles
    profile = make_profile(args.profile, args.n, args.seed, args.shard_size, **changes)
    out = args.out or Path("data") / args.profile
    generate(
        profile,
        out,
        workers=args.workers,
        scheduler=args.scheduler,
        progress=not args.no_progress,
        rows_from=args.rows_from,
    )
    return 0


#: ``python -m coco_core generate`` for the free-flyer
GENERATE = Command(_generate_arguments, _generate, "a dataset of a named profile, both splits")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m coco_core.systems.free_flyer.data audit",
        description="Re-solve a sample of a dataset with SCIP's default settings (generate: "
        "python -m coco_core generate).",
    )
    sub = ap.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("audit", help="re-solve a sample with SCIP defaults")
    a.add_argument("root", type=Path)
    a.add_argument("--sample", type=int, default=200)
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--out", type=Path, default=None, help="write the report as JSON here")
    args = ap.parse_args(argv)
    report = audit(args.root, args.sample, args.seed)
    text = json.dumps(report, indent=1)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0
