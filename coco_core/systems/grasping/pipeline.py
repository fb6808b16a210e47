"""The grasping artifact: reach table, datasets, predictors, evaluation (``make grasping``).

Stages (each resumable: a stage whose output exists is skipped, and the SCIP stages append one
row per problem to a CSV and continue where it stopped):

- ``table``: a*(S) for all C(30, 4) = 27,405 four-contact sets, one Clarabel SOCP each (w = 1;
  the directions decouple given y, so a*(S) does not depend on w). max_S w'a*(S) is then the
  exact optimum of any w >= 0 (tests check it against brute force and SCIP).
- ``data``: per w distribution, train / val / test w drawn from seeds (recorded in the
  manifest), labelled by the table: optimum, optimal set, and its index in the strategy
  dictionary (the distinct optimal sets of the training split).
- ``scip``: SCIP uncapped on the first ``--n-scip`` test problems of each distribution, and
  capped at ``--scip-cap`` seconds on the first ``--n-scip-capped``; every answer verified.
- ``train``: the CoCo classifier over strategies and the regression baseline (the generic
  trainer, :mod:`coco_core.systems.grasping.learn`'s recipe).
- ``evaluate``: every method on the test split, each a generic ranker run by the generic
  online solver (:func:`solvers`), each answer checked by the independent verifier;
  per-problem CSVs and a summary.

``python -m coco_core generate|train|evaluate --system grasping`` run them: generate the
table, the data and the strategy counts; train the predictors; evaluate SCIP, then every
method (``--summarize-only``: the summary alone). The evaluation needs the table and the data
splits (generate rebuilds them in minutes).
"""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import numpy as np

from coco_core.evaluate import Run, online_answer
from coco_core.generic.predictors import Constant, Knn, Regression, ValueRanked, load_ranker
from coco_core.generic.strategies import StrategyDictionary
from coco_core.online.solver import OnlineSolver, settings_for
from coco_core.status import FEASIBLE
from coco_core.systems.base import Command
from coco_core.systems.grasping import learn
from coco_core.systems.grasping import model as M
from coco_core.systems.grasping.config import REFERENCE, GraspConfig
from coco_core.systems.grasping.system import W_DISTS, GraspingSystem, sample_w

DATA = Path("data/grasping")
MODELS = Path("models/grasping")
RESULTS = Path("results/grasping")
#: seeds of the splits, per distribution (recorded in the manifest)
SEEDS = {"train": 101, "val": 202, "test": 303}
DIST_OFFSET = {"rand": 0, "randn": 1000}


def log(msg: str) -> None:
    print(f"[grasping {time.strftime('%H:%M:%S')}] {msg}", flush=True)


# ---- table


def table_path(data: Path = DATA) -> Path:
    return data / "reach.npz"


def build_table(cfg: GraspConfig = REFERENCE, data: Path = DATA) -> Path:
    out = table_path(data)
    if out.exists():
        log(f"table: {out} exists")
        return out
    data.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    sets, A = M.reach_table(
        cfg,
        progress=lambda k: (
            log(f"table: {k} sets solved ({time.perf_counter() - t0:.0f} s)") if k % 5000 == 0 else None
        ),
    )
    tmp = out.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, sets=np.array(sets, dtype=np.int8), reach=A, config=json.dumps(cfg.to_dict()))
    tmp.replace(out)
    log(f"table: {len(sets)} sets in {time.perf_counter() - t0:.0f} s -> {out}")
    return out


def load_table(data: Path = DATA) -> tuple[np.ndarray, np.ndarray]:
    z = np.load(table_path(data))
    return z["sets"].astype(int), z["reach"]


# ---- data


def split_seed(dist: str, split: str) -> int:
    return SEEDS[split] + DIST_OFFSET[dist]


def draw(dist: str, split: str, n: int, cfg: GraspConfig = REFERENCE) -> np.ndarray:
    s = split_seed(dist, split)
    return np.array([sample_w(dist, cfg.n_dir, s, i) for i in range(n)])


def label(W: np.ndarray, sets: np.ndarray, reach: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(optimum, index into ``sets`` of the optimal set) per row of W."""
    opt, best = np.empty(len(W)), np.empty(len(W), dtype=int)
    for k in range(0, len(W), 500):  # chunks: the full product would be n x 27,405
        Q = W[k : k + 500] @ reach.T
        best[k : k + 500] = Q.argmax(1)
        opt[k : k + 500] = Q[np.arange(len(Q)), best[k : k + 500]]
    return opt, best


def build_data(sizes: dict[str, int], data: Path = DATA) -> None:
    sets, reach = load_table(data)
    manifest = {
        "seeds": {d: {s: split_seed(d, s) for s in SEEDS} for d in W_DISTS},
        "sizes": sizes,
        "table": str(table_path(data)),
    }
    for dist in W_DISTS:
        for split, n in sizes.items():
            out = data / f"{split}_{dist}.npz"
            if out.exists() and len(np.load(out)["w"]) == n:
                continue
            W = draw(dist, split, n)
            opt, best = label(W, sets, reach)
            np.savez_compressed(out, w=W, optimum=opt, set_index=best, seed=split_seed(dist, split))
            log(f"data: {out} ({n} problems)")
    (data / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")


def load_split(dist: str, split: str, data: Path = DATA) -> dict:
    z = np.load(data / f"{split}_{dist}.npz")
    return {k: z[k] for k in z.files}


def strategy_growth(data: Path = DATA) -> list[dict]:
    """Distinct optimal sets among the first N training problems, for growing N."""
    rows = []
    for dist in W_DISTS:
        idx = load_split(dist, "train", data)["set_index"]
        for n in (100, 300, 1000, 3000, 10000, 20000, 30000):
            if n <= len(idx):
                rows.append({"dist": dist, "n_train": n, "strategies": len(np.unique(idx[:n]))})
    return rows


# ---- train


def strategies_of(data: Path = DATA, dist: str = "randn") -> tuple[np.ndarray, np.ndarray]:
    """The strategy dictionary (distinct optimal sets of the training split, by first
    appearance) and each training problem's class."""
    idx = load_split(dist, "train", data)["set_index"]
    uniq, first = np.unique(idx, return_index=True)
    order = uniq[np.argsort(first)]
    pos = {int(s): k for k, s in enumerate(order)}
    return order, np.array([pos[int(s)] for s in idx])


def build_models(data: Path = DATA, models: Path = MODELS, epochs: int = 40) -> None:
    import torch

    torch.set_num_threads(1)
    sets, reach = load_table(data)
    for dist in W_DISTS:
        system = GraspingSystem(w_dist=dist)
        tr, va = load_split(dist, "train", data), load_split(dist, "val", data)
        order, cls = strategies_of(data, dist)
        pos = {int(s): k for k, s in enumerate(order)}
        vcls = np.array([pos.get(int(s), -1) for s in va["set_index"]])
        X, Xv = learn.features(system, tr["w"]), learn.features(system, va["w"])
        out = models / f"coco_{dist}.npz"
        if not out.exists():
            log(f"train: CoCo classifier {dist}, {len(order)} strategies, {len(cls)} problems")
            r = learn.train_coco(system, X, cls, sets[order], reach[order], 11, epochs, Xv, vcls)
            r.meta["record"] |= {
                "dist": dist,
                "n_strategies": int(len(order)),
                "val_in_dictionary": float((vcls >= 0).mean()),
            }
            _save(r, out)
            log(f"train: {out} val accuracy {r.meta['record']['val_accuracy']:.4f}")
        out = models / f"regression_{dist}.npz"
        if not out.exists():
            Y = learn.pins_of(sets[tr["set_index"]], REFERENCE.n_points).astype(float)
            Yv = learn.pins_of(sets[va["set_index"]], REFERENCE.n_points).astype(float)
            log(f"train: regression {dist}")
            r = learn.train_regression(system, X, Y, 12, epochs, Xv, Yv)
            r.meta["record"] |= {"dist": dist}
            _save(r, out)
            log(f"train: {out} val exact-y accuracy {r.meta['record']['val_accuracy']:.4f}")


def _save(ranker, path: Path) -> None:
    """The predictor file and its training record beside it (``.json``)."""
    ranker.save(path)
    path.with_suffix(".json").write_text(json.dumps(ranker.meta["record"], indent=1) + "\n")


def solvers(dist: str, data: Path = DATA, models: Path = MODELS) -> dict[str, OnlineSolver]:
    """Every online method of the benchmark for one w distribution: each a generic ranker run
    by the generic online solver, with the system's reduced pinned solve."""
    system = GraspingSystem(w_dist=dist)
    sets, reach = load_table(data)
    ranked = load_ranker(models / f"coco_{dist}.npz")
    reg = load_ranker(models / f"regression_{dist}.npz")
    tr = load_split(dist, "train", data)
    n = REFERENCE.n_points
    meta = learn.meta_of(system, learn.ONLINE_ONE, {})
    table = StrategyDictionary(learn.pins_of(sets, n), np.zeros(len(sets), np.int64))
    knn = Knn.train(learn.features(system, tr["w"]), learn.pins_of(sets[tr["set_index"]], n), meta)
    rankers = {
        "coco_top1": learn.top1(ranked),
        "coco_top10_ranked": ranked,
        "regression": reg,
        "knn": knn,
        "no_grasp": Constant(np.zeros((1, n)), meta),
        "exhaustive_table": ValueRanked(table, reach, meta),
    }
    return {name: OnlineSolver(system, r, settings_for(r, system)) for name, r in rankers.items()}


def _by_score(ranker: Regression, system: GraspingSystem, theta, y) -> list[int]:
    """The contacts of y, the regression's most likely first (how its rows list them)."""
    s = ranker.net(system.features(theta)[None])[0]
    return [int(j) for j in np.argsort(-s) if y[j]]


def answer_row(system: GraspingSystem, a) -> dict:
    """The verified quality (the pinned optimum's w'a) and contacts of an online answer."""
    ok = a.status == FEASIBLE
    return {
        "status": a.status,
        "quality": -a.cost if ok else float("nan"),
        "time_s": a.time_total,
        "contacts": " ".join(map(str, np.flatnonzero(a.y))) if ok else "",
        "reason": a.reason,
    }


# ---- SCIP (resumable: one CSV row per problem)

SCIP_FIELDS = [
    "i",
    "status",
    "quality",
    "optimum",
    "ratio",
    "success",
    "verified",
    "time_s",
    "gap",
    "nodes",
    "contacts",
    "coco_time_s",
    "coco_quality",
    "coco_ranked_time_s",
    "coco_ranked_quality",
    "reason",
]


def _done_rows(path: Path) -> dict[int, dict]:
    """The rows already written; a file with an older header is rewritten with the current one
    (new columns blank), so appended rows line up."""
    if not path.exists():
        return {}
    with path.open() as fh:
        rd = csv.DictReader(fh)
        rows = list(rd)
        header = rd.fieldnames
    if header != SCIP_FIELDS:
        tmp = path.with_suffix(".tmp")
        with tmp.open("w", newline="") as fh:
            wr = csv.DictWriter(fh, SCIP_FIELDS)
            wr.writeheader()
            wr.writerows({k: r.get(k, "") for k in SCIP_FIELDS} for r in rows)
        tmp.replace(path)
    return {int(r["i"]): r for r in rows}


def run_scip(
    n: int | dict, cap: float | None, data: Path = DATA, results: Path = RESULTS, models: Path = MODELS
) -> None:
    """SCIP (uncapped when ``cap`` is None) on the first ``n`` test problems of each
    distribution; CoCo (top-1) timed on the same problem right after, in the same process."""
    results.mkdir(parents=True, exist_ok=True)
    tag = "scip" if cap is None else f"scip_cap{cap:g}s"
    counts = n if isinstance(n, dict) else dict.fromkeys(W_DISTS, n)
    for dist in counts:  # in the order given
        n = counts[dist]
        te = load_split(dist, "test", data)
        path = results / f"{tag}_{dist}.csv"
        done = _done_rows(path)
        todo = [i for i in range(min(n, len(te["w"]))) if i not in done]
        if not todo:
            continue
        ms = solvers(dist, data, models)
        coco, ranked = ms["coco_top1"], ms["coco_top10_ranked"]
        system = coco.system
        theta0 = system.check_theta({"w": te["w"][0]})
        coco.warm_up(theta0)  # first-call setup (the pinned solver's build) stays out of the timings
        ranked.warm_up(theta0)
        new = not path.exists()
        with path.open("a", newline="") as fh:
            wr = csv.DictWriter(fh, SCIP_FIELDS)
            if new:
                wr.writeheader()
            for k, i in enumerate(todo):
                w, opt = te["w"][i], float(te["optimum"][i])
                st = M.GraspScipSettings() if cap is None else M.GraspScipSettings(time_limit=cap)
                g = M.solve_scip(REFERENCE, w, st)
                row = {
                    "i": i,
                    "status": g.status,
                    "time_s": g.solve_time,
                    "gap": g.gap,
                    "nodes": g.nodes,
                    "optimum": opt,
                    "reason": g.info.get("reason", ""),
                }
                if g.y is not None:
                    chk = M.verify(REFERENCE, w, g.y, g.a, g.forces)
                    q = chk.quality if chk.ok else float("nan")
                    row |= {
                        "verified": chk.ok,
                        "quality": q,
                        "ratio": M.quality_ratio(q, opt) if chk.ok else 0.0,
                        "success": chk.ok and M.success(q, opt),
                        "contacts": " ".join(map(str, np.flatnonzero(g.y))),
                        "reason": "; ".join(chk.reasons),
                    }
                else:
                    row |= {"verified": False, "quality": float("nan"), "ratio": 0.0, "success": False}
                theta = system.check_theta({"w": w})
                c, c2 = answer_row(system, coco.solve(theta)), answer_row(system, ranked.solve(theta))
                row |= {"coco_time_s": c["time_s"], "coco_quality": c["quality"]}
                row |= {"coco_ranked_time_s": c2["time_s"], "coco_ranked_quality": c2["quality"]}
                wr.writerow(row)
                fh.flush()
                log(
                    f"{tag} {dist}: {len(done) + k + 1}/{min(n, len(te['w']))} i={i} {g.status} "
                    f"{g.solve_time:.2f} s ratio {row['ratio']:.6f}"
                )


# ---- evaluate


EVAL_FIELDS = [
    "method",
    "i",
    "status",
    "quality",
    "optimum",
    "ratio",
    "success",
    "time_s",
    "contacts",
    "reason",
]


def harness(solver: OnlineSolver, thetas: list, optimum, repeats: int = 1) -> Run:
    """The harness over one distribution's test split for one method: the verified quality
    against the table's optimum, the contacts (the regression's most likely first)."""
    system = solver.system

    def row(i: int, theta, a, answer) -> dict:
        r = answer_row(system, a)
        ok, q, opt = r["status"] == FEASIBLE, r["quality"], float(optimum[i])
        if ok and isinstance(solver.ranker, Regression):  # listed most likely first
            r["contacts"] = " ".join(map(str, _by_score(solver.ranker, system, theta, a.y)))
        return {
            "i": i,
            "status": r["status"],
            "quality": q,
            "optimum": opt,
            "ratio": M.quality_ratio(q, opt) if ok else 0.0,
            "success": ok and M.success(q, opt),
            "time_s": r["time_s"],
            "contacts": r["contacts"],
            "reason": r["reason"],
        }

    def accepted(theta, r) -> bool:
        return system.verify(theta, r.z, r.y).ok

    return Run(thetas.__getitem__, row, online_answer, accepted, repeats, progress=False)


def evaluate(data: Path = DATA, results: Path = RESULTS, repeats: int = 1, models: Path = MODELS) -> None:
    """Every method on every test problem; per-problem rows, verified answers only count."""
    results.mkdir(parents=True, exist_ok=True)
    for dist in W_DISTS:
        te = load_split(dist, "test", data)
        ms = solvers(dist, data, models)
        rows = []
        for name, solver in ms.items():
            thetas = [solver.system.check_theta({"w": w}) for w in te["w"]]
            t0 = time.perf_counter()
            rows += harness(solver, thetas, te["optimum"], repeats).rows(name, solver.solve, len(thetas))
            log(f"evaluate {dist}: {name} on {len(te['w'])} problems in {time.perf_counter() - t0:.1f} s")
        with (results / f"per_problem_{dist}.csv").open("w", newline="") as fh:
            wr = csv.DictWriter(fh, EVAL_FIELDS)
            wr.writeheader()
            wr.writerows(
                {k: (f"{v:.10g}" if isinstance(v, float) else v) for k, v in r.items()} for r in rows
            )
    summarize(results)


def _stats(name: str, dist: str, rows: list[dict]) -> dict:
    ratio = np.array([float(r["ratio"]) for r in rows])
    t = np.array([float(r["time_s"]) for r in rows])
    succ = np.array([str(r["success"]) == "True" for r in rows])
    ver = np.array(
        [
            r["status"] in ("feasible", "optimal", "time_limit") and str(r.get("verified", "True")) == "True"
            for r in rows
        ]
    )
    return {
        "dist": dist,
        "method": name,
        "n": len(rows),
        "success_pct": 100 * succ.mean(),
        "verified_pct": 100 * ver.mean(),
        "ratio_mean": ratio.mean(),
        "ratio_min": ratio.min(),
        "ratio_p1": np.percentile(ratio, 1),
        "time_median_ms": 1e3 * np.median(t),
        "time_mean_ms": 1e3 * t.mean(),
        "time_p90_ms": 1e3 * np.percentile(t, 90),
        "time_max_ms": 1e3 * t.max(),
    }


def summarize(results: Path = RESULTS) -> None:
    """summary.csv (every method, both distributions) and speedup.csv (SCIP vs CoCo, same run)."""
    out, speed = [], []
    for dist in W_DISTS:
        p = results / f"per_problem_{dist}.csv"
        if p.exists():
            with p.open() as fh:
                rows = list(csv.DictReader(fh))
            for name in dict.fromkeys(r["method"] for r in rows):
                mine = [r for r in rows if r["method"] == name]
                out.append(_stats(name, dist, mine))
        for f in sorted(results.glob(f"scip*_{dist}.csv")):
            with f.open() as fh:
                rows = list(csv.DictReader(fh))
            if not rows:
                continue
            name = f.stem[: -len(dist) - 1]
            out.append(_stats(name, dist, rows))
            ts = np.array([float(r["time_s"]) for r in rows])
            for col, label in (("coco_time_s", "coco_top1"), ("coco_ranked_time_s", "coco_top10_ranked")):
                tc = np.array([float(r[col]) if r.get(col) else np.nan for r in rows])
                ok = np.isfinite(tc)
                if not ok.any():
                    continue
                speed.append(
                    {
                        "dist": dist,
                        "solver": name,
                        "coco": label,
                        "n": int(ok.sum()),
                        "solver_median_s": np.median(ts[ok]),
                        "coco_median_ms": 1e3 * np.median(tc[ok]),
                        "speedup_of_medians": np.median(ts[ok]) / np.median(tc[ok]),
                        "median_speedup": float(np.median(ts[ok] / tc[ok])),
                    }
                )
    _write(results / "summary.csv", out)
    _write(results / "speedup.csv", speed)
    log(f"summary: {results / 'summary.csv'}, {results / 'speedup.csv'}")


def _write(path: Path, rows: list[dict]) -> None:
    if not rows:
        return
    with path.open("w", newline="") as fh:
        wr = csv.DictWriter(fh, list(rows[0]))
        wr.writeheader()
        for r in rows:
            wr.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})


def _generate_arguments(g) -> None:
    g.add_argument("--n-train", type=int, default=30000, help="problems per distribution (default 30000)")
    g.add_argument("--n-val", type=int, default=2000)
    g.add_argument("--n-test", type=int, default=1000)
    g.add_argument(
        "--results", type=Path, default=RESULTS, help=f"strategies.csv goes here (default {RESULTS})"
    )


def _generate(system, args) -> int:
    data = args.out or DATA
    build_table(data=data)
    build_data({"train": args.n_train, "val": args.n_val, "test": args.n_test}, data)
    args.results.mkdir(parents=True, exist_ok=True)
    _write(args.results / "strategies.csv", strategy_growth(data))
    return 0


def _train_arguments(t) -> None:
    t.add_argument("--epochs", type=int, default=40, help="per predictor (default 40)")


def _train(system, args) -> int:
    build_models(args.data or DATA, args.out or MODELS, epochs=args.epochs)
    return 0


def _evaluate_arguments(e) -> None:
    e.add_argument(
        "--n-scip", type=int, default=30, help="uncapped SCIP on the first N test problems per distribution"
    )
    e.add_argument("--n-scip-rand", type=int, default=10, help="the same for softmax(rand)")
    e.add_argument("--n-scip-capped", type=int, default=200)
    e.add_argument("--scip-cap", type=float, default=0.1, help="seconds")
    e.add_argument("--summarize-only", action="store_true", help="only rewrite the summary of the CSVs")


def _evaluate(system, args) -> int:
    data, results = args.data or DATA, args.out or RESULTS
    if not args.summarize_only:
        models = args.models or MODELS
        run_scip(args.n_scip_capped, args.scip_cap, data, results, models)
        run_scip(
            {"randn": args.n_scip, "rand": args.n_scip_rand}, None, data, results, models
        )  # 2020's first
        evaluate(data, results, models=models)
    else:
        summarize(results)
    return 0


_FOLDERS = f"(defaults {DATA}, {MODELS}, {RESULTS})"
#: ``python -m coco_core generate|train|evaluate --system grasping``: the stages of ``make grasping``
GENERATE = Command(
    _generate_arguments, _generate, f"the reach table and both w distributions' splits {_FOLDERS}"
)
TRAIN = Command(_train_arguments, _train, f"the CoCo classifier and the regression MLP {_FOLDERS}")
EVALUATE = Command(_evaluate_arguments, _evaluate, f"SCIP capped and uncapped, then every method {_FOLDERS}")
