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
from coco_core.solvers import ScipSettings, Solution
from coco_core.status import OPTIMAL
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.data import SPLITS, load_rows, read_manifest
from coco_core.systems.free_flyer.micp import solve_micp
from coco_core.systems.free_flyer.pinned import PinnedProblem
from coco_core.systems.free_flyer.problem import Scene
from coco_core.systems.free_flyer.sampler import SamplerConfig, sample_scene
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


def compare_datasets(committed: Path, regenerated: Path) -> dict:
    """Every row of a regenerated dataset against the committed one (the same profile and seeds,
    so the same rows): problems and statuses must be identical; optimal costs are counted by how
    far they moved (relative, as :func:`coco_core.reproduction.relative_difference`); where one
    moved beyond SCIP's gap + :data:`coco_core.reproduction.COST_RTOL`, both labels' binaries
    are pinned and solved by Clarabel, which says whether the two are one strategy (the labels
    differ by SCIP's tolerances) or two, and by how much the worse one is worse."""
    manifest = read_manifest(committed)
    config = FreeFlyerConfig.from_dict(manifest["config"])
    gap = ScipSettings(**manifest["solver"]["settings"]).gap
    a, b = load_rows(committed), load_rows(regenerated)
    key = ["split", "index"]
    a, b = a.sort_values(key).reset_index(drop=True), b.sort_values(key).reset_index(drop=True)
    if not a[key].equals(b[key]):
        raise ValueError(f"{regenerated} does not hold the rows of {committed}: another profile or seed?")
    problems_differ = int(
        sum(
            not (np.array_equal(np.stack(p), np.stack(q)) and np.array_equal(x, y))
            for p, q, x, y in zip(a["obstacles"], b["obstacles"], a["x0"], b["x0"])
        )
    )
    status_differ = int((a["status"] != b["status"]).sum())
    both = np.flatnonzero(((a["status"] == OPTIMAL) & (b["status"] == OPTIMAL)).to_numpy())
    rel = np.array([rep.relative_difference(a["cost"][i], b["cost"][i]) for i in both])
    y_differ = int(sum(not np.array_equal(np.asarray(a["y"][i]), np.asarray(b["y"][i])) for i in both))
    pinned: dict[int, PinnedProblem] = {}
    beyond = []
    for i in both[rel > gap + rep.COST_RTOL]:
        boxes = np.stack(a["obstacles"][i])
        p = pinned.setdefault(len(boxes), PinnedProblem(config, len(boxes)))
        scene = Scene(np.asarray(a["x0"][i]), np.asarray(a["xg"][i]), boxes, config)
        shape = (len(boxes), config.n_steps, -1)
        ya, yb = np.asarray(a["y"][i]).reshape(shape), np.asarray(b["y"][i]).reshape(shape)
        pa, pb = p.solve(ya, scene), p.solve(yb, scene)
        beyond.append(
            {
                "split": str(a["split"][i]),
                "index": int(a["index"][i]),
                "committed_cost": float(a["cost"][i]),
                "regenerated_cost": float(b["cost"][i]),
                "committed_gap": float(a["gap"][i]),
                "same_binaries": bool(np.array_equal(ya, yb)),
                "pinned_committed": float(pa.cost),
                "pinned_regenerated": float(pb.cost),
                "pinned_rel_diff": rep.relative_difference(pa.cost, pb.cost),
            }
        )
    return {
        "committed": str(committed),
        "regenerated": str(regenerated),
        "rows": len(a),
        "problems_differ": problems_differ,
        "status_differ": status_differ,
        "optimal_rows": len(both),
        "cost_rel_diff_max": float(rel.max()) if rel.size else 0.0,
        "cost_beyond": {f"{t:g}": int((rel > t).sum()) for t in (1e-9, 1e-6, gap + rep.COST_RTOL)},
        "binaries_differ": y_differ,
        "beyond_gap_and_tolerance": beyond,
        "machine": rep.machine(),
    }


#: the sizes of a from-scratch run per scale: the profile of the training data, the CNN's and
#: every predictor's training cap (minutes), the Figure-3 test cells (5 steps: feasible problems
#: per cell, problems per shard, obstacle counts), as the Makefile's paper and ci profiles set them.
#: At paper scale every committed model stopped by its epoch count, within the Makefile's 28-minute
#: cap; the from-scratch cap is set well above that, so that a slower or busier machine still
#: trains the same epochs instead of stopping early on the clock.
SCALES = {
    "paper": {
        "profile": "paper",
        "train_minutes": 60,
        "gen_n": 1000,
        "gen_shard": 500,
        "gen_obstacles": (6, 7, 8, 9, 10, 11, 12),
    },
    "ci": {"profile": "ci", "train_minutes": 1, "gen_n": 40, "gen_shard": 50, "gen_obstacles": (6, 8, 12)},
}
#: Figure 2's headline columns, per method
FIG2_COLUMNS = ("feasible_within_cap", "optimal_share_of_feasible", "cost_ratio_mean", "time_median_ms")


def from_scratch_steps(
    scale: str, tree: Path, workers: int, kinds: tuple[str, ...] | None = None
) -> list[tuple[str, list[str]]]:
    """The commands of a from-scratch run, named by stage: the same ``python -m coco_core``
    commands the Makefile runs, every output under ``tree`` (data, models, cells, results).
    ``kinds`` (e.g. ``("coco",)``) trains only those predictors, one stage each ("training (coco)"), and
    Figure 2 then holds SCIP's rows and theirs; None: every predictor."""
    s = SCALES[scale]
    data, models, gen, res = tree / "data", tree / "models", tree / "gen", tree / "results"

    def cmd(command: str, *args) -> list[str]:
        return [sys.executable, "-m", "coco_core", command, *map(str, args)]

    def train(kind: str) -> list[str]:
        limit = ("--max-minutes", s["train_minutes"], "--skip-existing")
        return cmd("train", "--data", data, "--model", kind, "--out", models, *limit)

    quiet = ("--workers", workers, "--no-progress")
    fig2 = ("figure 2", cmd("evaluate", "--data", data, "--models", models, "--out", res))
    if kinds is None:
        trained = [("training", train("all")), ("training (knn)", train("knn"))]
    else:
        from coco_core.systems.free_flyer.train import ORDER

        unknown = sorted(set(kinds) - {*ORDER, "all"})
        if unknown or not kinds:
            what = unknown or "(none given)"
            raise ValueError(f"--kinds: unknown predictors {what}; choose from {list(ORDER)}")
        trained = [(f"training ({k})", train(k)) for k in kinds]
    steps = [("data", cmd("generate", "--profile", s["profile"], "--out", data, *quiet)), *trained, fig2]
    for n in s["gen_obstacles"]:
        size = ("--n", s["gen_n"], "--shard-size", s["gen_shard"], "--steps", 5, "--obstacles", n)
        cells = cmd("generate", "--profile", "gen", *size, "--out", gen / f"steps5_obs{n}", *quiet)
        steps.append((f"cells ({n} obstacles)", cells))
    fig3 = cmd("evaluate", "--generalization", gen, "--out", res, "--model-dirs", models)
    steps.append(("figure 3 (5 steps)", fig3))
    return steps


def headline(results: Path, models: Path, data: Path) -> dict[str, float]:
    """The headline numbers of one tree: Figure 2 per method, the 5-step Figure-3 cells, the
    dataset's infeasible share and the CNN's validation top-1; each one only where its file is
    there (a run of some stages or some predictors makes some of them)."""
    import pandas as pd

    from coco_core.systems.free_flyer.figures import dataset_summary

    out = {}
    fig2_file = results / "fig2_summary.csv"
    fig2 = pd.read_csv(fig2_file) if fig2_file.exists() else pd.DataFrame(columns=["method"])
    for method, row in fig2.set_index("method").iterrows():
        for col in FIG2_COLUMNS:
            out[f"figure 2 / {method} / {col}"] = float(row[col])
    fig3_file = results / "fig3_generalization.csv"
    fig3 = pd.read_csv(fig3_file) if fig3_file.exists() else pd.DataFrame(columns=["steps", "method"])
    for _, row in fig3[(fig3["steps"] == 5) & (fig3["method"] == "CoCo (CNN)")].iterrows():
        out[f"figure 3 / 5 steps, {int(row['obstacles'])} obstacles / feasible_within_cap"] = float(
            row["feasible_within_cap"]
        )
    if (data / "manifest.json").exists():
        train = dataset_summary(data).set_index("split").loc["train"]
        out["dataset / train / infeasible_share"] = float(train["infeasible_share"])
    if (models / "coco.metrics.json").exists():
        out["training / coco / val_top1"] = float(
            json.loads((models / "coco.metrics.json").read_text())["val_top1"]
        )
    return out


#: the stage journal of a from-scratch tree: each finished stage, its command and seconds
STAGES_FILE = "stages.json"


def from_scratch(
    scale: str,
    tree: Path,
    out_csv: Path,
    workers: int = 2,
    stages: list[str] | None = None,
    kinds: tuple[str, ...] | None = None,
):
    """Regenerate data, models and Figures 2 and 3 (5 steps) into ``tree`` (never the committed
    folders), then write ``out_csv``: every headline number committed beside regenerated, and the
    seconds each stage took. The rows of other scales already in ``out_csv`` are kept.

    Resumable: each finished stage is recorded in ``tree/stages.json`` with its command and
    seconds, and a rerun skips a stage recorded with the same command (its seconds kept), so an
    interrupted run loses only the stage in flight (and that stage's own files resume: the data
    from its journal, training from the models already saved). ``stages`` (names of
    :func:`from_scratch_steps`) runs only those; the table then holds the numbers they make
    (Figure 2 without the cells, say); ``kinds`` as there."""
    import subprocess

    import pandas as pd

    tree.mkdir(parents=True, exist_ok=True)
    journal = tree / STAGES_FILE
    done = json.loads(journal.read_text()) if journal.exists() else {}
    seconds = {}
    steps = from_scratch_steps(scale, tree, workers, kinds)
    if stages is not None:
        unknown = sorted(set(stages) - {name for name, _ in steps})
        if unknown:
            raise ValueError(f"unknown stages {unknown}; the stages are {[n for n, _ in steps]}")
        steps = [(name, cmd) for name, cmd in steps if name in stages]
    for name, cmd in steps:
        shown = " ".join(cmd[2:])
        if done.get(name, {}).get("command") == shown:
            seconds[name] = done[name]["seconds"]
            print(f"== from scratch ({scale}): {name}: done before ({seconds[name]:.0f} s)", flush=True)
            continue
        print(f"== from scratch ({scale}): {name}: {shown}", flush=True)
        t = time.perf_counter()
        subprocess.run(cmd, check=True)
        seconds[name] = time.perf_counter() - t
        done[name] = {"command": shown, "seconds": seconds[name]}
        journal.write_text(json.dumps(done, indent=1) + "\n")
    committed = headline(Path("results"), Path("models/paper"), Path("data/paper"))
    regenerated = headline(tree / "results", tree / "models", tree / "data")
    rows = [
        {
            "scale": scale,
            "quantity": k,
            "committed": committed.get(k),
            "regenerated": v,
            "difference": v - committed[k] if k in committed else None,
            "seconds": None,
        }
        for k, v in regenerated.items()
    ]
    rows += [
        {
            "scale": scale,
            "quantity": f"seconds / {k}",
            "committed": None,
            "regenerated": None,
            "difference": None,
            "seconds": v,
        }
        for k, v in seconds.items()
    ]
    rows.append(
        {
            "scale": scale,
            "quantity": "seconds / total",
            "committed": None,
            "regenerated": None,
            "difference": None,
            "seconds": sum(seconds.values()),
        }
    )
    table = pd.DataFrame(rows)
    if out_csv.exists():
        old = pd.read_csv(out_csv)
        table = pd.concat([old[old["scale"] != scale], table], ignore_index=True)
    out_csv.parent.mkdir(parents=True, exist_ok=True)
    table.to_csv(out_csv, index=False)
    return table


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(
        prog="python -m coco_core.systems.free_flyer.reproduce", description=__doc__.split("\n")[0]
    )
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("check", help="re-solve a seeded sample of every committed dataset")
    c.add_argument("--data", type=Path, default=Path("data"))
    c.add_argument("--sample", type=int, default=20, help="rows re-solved per dataset (all splits together)")
    c.add_argument("--seed", type=int, default=0, help="the seed of the sample")
    c.add_argument("--out-dir", type=Path, default=Path("results/reproduction"))
    d = sub.add_parser("compare-data", help="every row of a regenerated dataset against the committed one")
    d.add_argument("--committed", type=Path, default=Path("data/paper"))
    d.add_argument("--regenerated", type=Path, default=Path("build/from-scratch/paper/data"))
    d.add_argument("--out", type=Path, default=Path("results/reproduction/from_scratch_data.json"))
    f = sub.add_parser("from-scratch", help="data, training, Figures 2 and 3 (5 steps) in a separate tree")
    f.add_argument("--scale", choices=sorted(SCALES), default="ci")
    f.add_argument("--tree", type=Path, default=None, help="default: build/from-scratch/<scale>")
    f.add_argument("--out", type=Path, default=Path("results/reproduction/from_scratch.csv"))
    f.add_argument("--workers", type=int, default=2)
    f.add_argument(
        "--stages",
        default=None,
        help="comma-separated stage names to run (default: all), e.g. 'data,training,figure 2'",
    )
    f.add_argument(
        "--kinds", default=None, help="comma-separated predictors to train (default: all), e.g. 'coco'"
    )
    args = ap.parse_args(argv)
    if args.cmd == "compare-data":
        report = compare_datasets(args.committed, args.regenerated)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=1, default=float) + "\n")
        bad = report["problems_differ"] or report["status_differ"]
        print(
            f"{args.out}: {report['rows']} rows; problems differ {report['problems_differ']}, statuses "
            f"differ {report['status_differ']}; optimal costs beyond {report['cost_beyond']}; binaries "
            f"differ {report['binaries_differ']}; beyond the gap + tolerance: "
            f"{len(report['beyond_gap_and_tolerance'])}"
        )
        return 1 if bad else 0
    if args.cmd == "from-scratch":
        tree = args.tree or Path("build/from-scratch") / args.scale
        if tree.resolve() in {Path(p).resolve() for p in ("data", "models", "results", "figures", ".")}:
            ap.error(f"--tree {tree} is a committed folder: a from-scratch run writes elsewhere")
        stages = None if args.stages is None else [x.strip() for x in args.stages.split(",") if x.strip()]
        try:
            kinds = (
                None if args.kinds is None else tuple(k for k in args.kinds.replace(" ", "").split(",") if k)
            )
            table = from_scratch(args.scale, tree, args.out, args.workers, stages, kinds)
        except ValueError as e:
            ap.error(str(e))
        print(table[table["scale"] == args.scale].to_string(index=False))
        return 0
    return check_main(args)


def check_main(args) -> int:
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
