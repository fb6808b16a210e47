"""Reproduction on the reader's machine (``make check-reproduction``): every committed dataset
re-solved on a seeded sample and compared with its committed labels.

For each free-flyer dataset (``data/<name>/``, ``data/gen/*``, ``data/dagger/*``), each sampled
row is first re-drawn from its seed with the manifest's sampler (rollout datasets hold visited
states, not draws, so that step is skipped for them) and compared bit for bit; then it is
re-solved with SCIP under the manifest's own settings, and compared as
:func:`coco_core.reproduction.compare_row` says: the status must be the same; an optimal cost
may move within SCIP's gap plus :data:`coco_core.reproduction.COST_RTOL`. Where the optimum's
logical strategy (per obstacle, the faces it lies beyond) differs, both binary assignments are
pinned and solved: a tie is two pinned optima within that tolerance, i.e. an alternative
optimum. Generic-system datasets (the cart-pole) go through
:func:`coco_core.reproduction.check_generic`; the grasping labels come from an exhaustive
table, not from SCIP, and are listed as not re-solved. The report,
``results/reproduction/<machine>.json``, holds every dataset's counts and differences and the
machine (CPU, library versions); the command exits 1, naming the rows, on any status
difference, cost beyond the tolerance, strategy difference that is not a tie, or re-drawn
problem that differs; a row committed as an error that now solves is a warning (no proof
changed: the labeller did).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from coco_core import reproduction as rep
from coco_core.solvers import ScipSettings
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.data import SPLITS, load_rows, read_manifest
from coco_core.systems.free_flyer.micp import solve_micp
from coco_core.systems.free_flyer.pinned import PinnedProblem
from coco_core.systems.free_flyer.problem import Scene
from coco_core.systems.free_flyer.sampler import SamplerConfig, sample_scene
from coco_core.systems.free_flyer.solution import OPTIMAL, Solution
from coco_core.systems.free_flyer.strategies import strategy_masks


def committed_datasets(data: Path) -> list[Path]:
    """Every dataset folder under ``data`` (one or two levels down) holding a manifest, the ci
    profile's (rebuilt by ``make test``, not committed) left out."""
    found = sorted({p.parent for p in [*data.glob("*/manifest.json"), *data.glob("*/*/manifest.json")]})
    return [p for p in found if not p.relative_to(data).parts[0].startswith("ci")]


def _redraw_same(manifest: dict, config: FreeFlyerConfig, row) -> bool | None:
    """Whether the row's problem re-draws bit for bit from its seed (None: not a sampled draw)."""
    if manifest.get("source") == "rollout" or "sampler" not in manifest:
        return None
    sampler = SamplerConfig(**manifest["sampler"])
    scene = sample_scene(int(row["index"]), (manifest["seed"], SPLITS[row["split"]]), config, sampler)
    boxes = np.stack(row["obstacles"])
    return bool(
        np.array_equal(scene.x0, np.asarray(row["x0"]))
        and np.array_equal(scene.xg, np.asarray(row["xg"]))
        and np.array_equal(scene.boxes, boxes)
    )


def _resolve(manifest: dict, config: FreeFlyerConfig, settings: ScipSettings, row, boxes) -> Solution:
    """The row's problem solved again as it was generated: a sampled draw by SCIP under the
    manifest's settings; a rollout state by the DAgger labeller (which clips a state within the
    controller's tolerance of a bound onto it, and records a start it cannot take as an error)."""
    if manifest.get("source") == "rollout":
        from coco_core.systems.free_flyer.dagger import _label

        rec = {"index": int(row["index"]), "x0": np.asarray(row["x0"]), "xg": np.asarray(row["xg"])}
        new = _label((config, settings, rec | {"obstacles": boxes}))
        if new["status"] != OPTIMAL:
            return Solution(new["status"])
        y = np.asarray(new["y"], np.int8).reshape(len(boxes), config.n_steps, -1)
        return Solution(OPTIMAL, float(new["cost"]), np.asarray(new["x"]), np.asarray(new["u"]), y)
    scene = Scene(np.asarray(row["x0"]), np.asarray(row["xg"]), boxes, config)
    return solve_micp(config, scene, settings)


def check_dataset(root: Path, sample: int, seed: int) -> dict:
    """One free-flyer dataset's part of the report (see the module docstring)."""
    manifest = read_manifest(root)
    config = FreeFlyerConfig.from_dict(manifest["config"])
    settings = ScipSettings(**manifest["solver"]["settings"])
    rows = load_rows(root)
    pinned: dict[int, PinnedProblem] = {}
    out, redrawn, redrawn_same = [], 0, 0
    for k in rep.sample_positions(len(rows), sample, seed):
        r = rows.iloc[int(k)]
        boxes = np.stack(r["obstacles"])
        row = {"split": r["split"], "index": int(r["index"])}
        same = _redraw_same(manifest, config, r)
        if same is not None:
            redrawn += 1
            redrawn_same += same
            row["problem_same"] = same
        sol = _resolve(manifest, config, settings, r, boxes)
        row |= rep.compare_row(r["status"], r["cost"], sol.status, sol.cost, settings.gap)
        if row["status_same"] and sol.status == "optimal":
            x_old = np.stack(r["x"])
            y_old = np.asarray(r["y"]).reshape(sol.y.shape)
            old, new = (
                strategy_masks(x_old, boxes, config=config),
                strategy_masks(sol.x, boxes, config=config),
            )
            row["strategy_same"] = bool(np.array_equal(old, new))
            row["binaries_same"] = bool(np.array_equal(y_old, sol.y))
            if not row["strategy_same"]:
                n = len(boxes)
                p = pinned.setdefault(n, PinnedProblem(config, n))
                scene = Scene(np.asarray(sol.x[0]), np.asarray(r["xg"]), boxes, config)
                a, b = p.solve(y_old, scene), p.solve(sol.y, scene)
                both = a.status == b.status == "optimal"
                d = rep.relative_difference(a.cost, b.cost) if both else float("inf")
                row |= {
                    "obstacles_differ": int((old != new).sum()),
                    "pinned_rel_diff": d,
                    "tie": bool(both and d <= settings.gap + rep.COST_RTOL),
                }
        out.append(row)
    extra = {
        "system": "free_flyer",
        "rows": len(rows),
        "problems_redrawn": redrawn,
        "problems_identical": redrawn_same,
        "binaries_differ": sum(not r.get("binaries_same", True) for r in out),
    }
    res = rep.summarize(str(root), out, settings.gap, extra)
    res["problems_differ"] = [r for r in out if r.get("problem_same") is False]
    res["ok"] = res["ok"] and not res["problems_differ"]
    return res


def check_all(data: Path, sample: int, seed: int, progress: bool = True) -> dict:
    """Every committed dataset under ``data``: the whole report."""
    parts, skipped = [], []
    t0 = time.perf_counter()
    for root in committed_datasets(data):
        manifest = read_manifest(root)
        t = time.perf_counter()
        if "system" in manifest:
            part = rep.check_generic(root, sample, seed)
        elif "config" in manifest and "solver" in manifest:
            part = check_dataset(root, sample, seed)
        else:
            skipped.append(
                {
                    "dataset": str(root),
                    "why": "labels from an exhaustive table, not a SCIP solve (make grasping)",
                }
            )
            continue
        part["seconds"] = time.perf_counter() - t
        parts.append(part)
        if progress:
            flag = "ok" if part["ok"] else "FAIL"
            print(
                f"{root}: {part['sample']} rows, max cost diff {part['cost_rel_diff_max']:.1e}, "
                f"{part['strategies_differ']} strategies differ, {flag} ({part['seconds']:.0f} s)",
                flush=True,
            )
    return {
        "sample_per_dataset": sample,
        "seed": seed,
        "cost_rtol_beyond_gap": rep.COST_RTOL,
        "machine": rep.machine(),
        "seconds": time.perf_counter() - t0,
        "ok": all(p["ok"] for p in parts),
        "datasets": parts,
        "not_resolved": skipped,
    }


def failures(report: dict) -> list[str]:
    """One line per row that breaks a rule of the module docstring."""
    lines = []
    for p in report["datasets"]:
        for key in (
            "status_differences",
            "costs_beyond_tolerance",
            "strategies_differ_not_tie",
            "problems_differ",
        ):
            for r in p.get(key, []):
                lines.append(f"{p['dataset']}: {key}: {json.dumps(r)}")
        if p.get("problems_identical", 0) != p.get("problems_redrawn", p.get("problems_compared", 0)):
            lines.append(f"{p['dataset']}: re-drawn problems differ from the committed ones")
    return lines


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(
        prog="python -m coco_core.systems.free_flyer.reproduce", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--data", type=Path, default=Path("data"))
    ap.add_argument("--sample", type=int, default=20, help="rows re-solved per dataset (all splits together)")
    ap.add_argument("--seed", type=int, default=0, help="the seed of the sample")
    ap.add_argument("--out-dir", type=Path, default=Path("results/reproduction"))
    args = ap.parse_args(argv)
    report = check_all(args.data, args.sample, args.seed)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    out = args.out_dir / f"{rep.machine_slug(report['machine']['cpu'])}.json"
    out.write_text(json.dumps(report, indent=1, default=float) + "\n")
    bad = failures(report)
    for line in bad:
        print(f"FAIL {line}", file=sys.stderr)
    for p in report["datasets"]:
        if p.get("stale_errors"):
            print(
                f"WARNING {p['dataset']}: {len(p['stale_errors'])} sampled rows committed as 'error' "
                "now solve "
                f"({', '.join(r['now'] for r in p['stale_errors'])}): the labelling code changed since they "
                "were generated; regenerate the dataset to refresh them",
                file=sys.stderr,
            )
    n = sum(p["sample"] for p in report["datasets"])
    print(
        f"{out}: {len(report['datasets'])} datasets, {n} rows re-solved in {report['seconds']:.0f} s: "
        + ("every status the same, every cost within the tolerance" if not bad else f"{len(bad)} FAILURES")
    )
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
