"""The side-by-side comparison of the paper's Figure 2 (and Figure 3's cells), on the one
evaluation harness (:mod:`coco_core.evaluate`): what the free-flyer declares to it.

Every method maps a scene to an :class:`~coco_core.online.solver.OnlineResult`; its
trajectory counts as feasible only when the independent verifier accepts it. Times are
wall-clock, end to end, from the scene in to the trajectory out (one thread); ``solver_time``
is the share the paper accounted (network forward pass + solver-reported times). Cost ratios
are J / J* against the dataset's global optimum.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from coco_core.evaluate import Run, cost_stats, online_answer, time_stats, within
from coco_core.online.search import OnlineSettings
from coco_core.online.solver import OnlineResult
from coco_core.status import ERROR, FEASIBLE, INFEASIBLE, OPTIMAL, TIME_LIMIT
from coco_core.systems.base import Command
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.micp import ScipSettings, solve_micp
from coco_core.systems.free_flyer.problem import Scene, Structure
from coco_core.systems.free_flyer.system import online_solver
from coco_core.systems.free_flyer.verify import verify


class ScipCapped:
    """SCIP with a time limit; a timeout without an incumbent is a failure, never a crash.

    ``end_to_end=True`` caps the whole call (model building included: SCIP gets what is left);
    ``False`` caps SCIP's own clock only, as the paper capped its MICP solver.
    """

    def __init__(self, config: FreeFlyerConfig, time_limit: float = 0.010, end_to_end: bool = True):
        self.config, self.cap, self.end_to_end = config, time_limit, end_to_end
        self.settings = ScipSettings(time_limit=time_limit)
        self._structures: dict[int, Structure] = {}

    def solve(self, scene: Scene) -> OnlineResult:
        n = scene.n_obstacles
        if n not in self._structures:
            self._structures[n] = Structure(self.config, n)
        t0 = time.perf_counter()
        deadline = t0 + self.cap if self.end_to_end else None
        sol = solve_micp(self.config, scene, self.settings, self._structures[n], deadline)
        total = time.perf_counter() - t0
        if sol.has_point and not verify(self.config, scene, sol.x, sol.u):
            status = OPTIMAL if sol.optimal else FEASIBLE  # a time-limited incumbent is not certified
            point = dict(cost=sol.cost, x=sol.x, u=sol.u, late=total > self.cap)
        else:
            status, point = (sol.status if sol.status in (TIME_LIMIT, INFEASIBLE) else ERROR), {}
        times = dict(time_total=total, time_solves=sol.solve_time, solver_time=sol.solve_time)
        return OnlineResult(status, n_solves=1, info={"scip": sol.status}, **times, **point)


def harness(test, progress: bool = True) -> Run:
    """The harness over a free-flyer test split: its scenes, its rows (J* from the dataset, the
    paper's time accounting), the independent verifier."""

    def row(i: int, scene: Scene, r: OnlineResult, a) -> dict:
        return {
            "index": int(test.index[i]),
            "n_obstacles": scene.n_obstacles,
            "status": r.status,
            "feasible": r.feasible,
            "late": r.late,
            "cost": r.cost,
            "cost_opt": float(test.cost[i]),
            "n_solves": r.n_solves,
            "n_screened": r.n_screened,
            "time_total": r.time_total,
            "time_render": r.time_render,
            "time_network": r.time_network,
            "time_solves": r.time_solves,
            "time_verify": r.time_verify,
            "solver_time": r.solver_time + r.time_network + r.time_render,
        }

    def accepted(scene: Scene, r: OnlineResult) -> bool:
        return not verify(test.config, scene, r.x, r.u)

    return Run(test.scene, row, online_answer, accepted, progress=progress)


def run_method(name: str, method, test, n: int | None = None, progress: bool = True) -> pd.DataFrame:
    """Per-problem records of one method on the first n test problems."""
    n = len(test) if n is None else min(n, len(test))
    return harness(test, progress).method(name, method.solve, n)


def summarize(df: pd.DataFrame, cap: float = 0.010) -> pd.DataFrame:
    """One row per method: the paper's metrics, end-to-end and as the paper accounted time;
    the optimal share and cost ratios over every verified answer, in the budget or not."""
    out = []
    for name, g in df.groupby("method", sort=False):
        feasible = g["feasible"].to_numpy(bool)
        costs = cost_stats(g["cost"], g["cost_opt"], feasible)
        times = time_stats(g["time_total"])
        out.append(
            {
                "method": name,
                "n": len(g),
                "feasible": feasible.mean(),
                "feasible_within_cap": (feasible & within(g["time_total"], cap)).mean(),
                "feasible_within_cap_solver_time": (feasible & within(g["solver_time"], cap)).mean(),
                "optimal_share_of_feasible": costs["optimal_share"],
                "cost_ratio_mean": costs["ratio_mean"],
                "cost_ratio_p90": costs["ratio_p90"],
                "time_median_ms": times["median_ms"],
                "time_p90_ms": times["p90_ms"],
                "time_p99_ms": times["p99_ms"],
                "solver_time_median_ms": float(g["solver_time"].median() * 1e3),
                "render_median_ms": float(g["time_render"].median() * 1e3),
                "network_median_ms": float(g["time_network"].median() * 1e3),
                "solves_mean": float(g["n_solves"].mean()),
                "cap_ms": cap * 1e3,
            }
        )
    return pd.DataFrame(out)


def build_methods(
    models_dir: Path, config: FreeFlyerConfig, settings: OnlineSettings, kinds=None, extra_solves: int = 2
) -> dict:
    """The harness's methods: SCIP capped two ways, every predictor checkpoint found (first
    feasible candidate, the paper's rule), and CoCo keeping the best of ``extra_solves`` more."""
    from coco_core.learn.checkpoint import load_predictor

    names = {
        "coco": "CoCo (CNN)",
        "fixed": "CoCo (fixed-size)",
        "regression": "Regression",
        "knn": "KNN",
        "global": "Global classifier",
    }
    cap = f"{settings.time_budget * 1e3:g} ms"
    methods: dict = {}
    if kinds is None or "scip" in kinds:
        methods[f"SCIP ({cap} cap)"] = ScipCapped(config, settings.time_budget, end_to_end=True)
        methods[f"SCIP ({cap} solver-time cap)"] = ScipCapped(config, settings.time_budget, end_to_end=False)
    if kinds is not None and "gurobi" in kinds:  # optional (`make gurobi`), only when asked for
        from coco_core.systems.free_flyer import gurobi

        ok, why = gurobi.available()
        if ok:
            methods[f"Gurobi ({cap} cap)"] = gurobi.GurobiCapped(config, settings.time_budget)
            methods["Gurobi (tuned, uncapped)"] = gurobi.GurobiCapped(config, None)
        else:
            print(f"Gurobi rows skipped: {why}", file=sys.stderr)
    for kind, label in names.items():
        path = Path(models_dir) / f"{kind}.pt"
        if (kinds is None or kind in kinds) and path.exists():
            model = load_predictor(path, config)
            methods[label] = online_solver(model, config, settings)
            if kind == "coco" and extra_solves:
                more = dataclasses.replace(settings, extra_solves=extra_solves)
                methods[f"{label} +{extra_solves} solves"] = online_solver(model, config, more)
    return methods


#: Figure 3's further row: the CNN with relax-and-branch repair (:mod:`.repair`)
REPAIR_LABEL = "CoCo (CNN + repair)"


def generalization(
    gen_root: Path,
    model_paths: list[Path],
    settings: OnlineSettings,
    progress: bool = True,
    repair=None,
    n: int | None = None,
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The paper's Figure 3: each CoCo CNN on every test cell ``<gen_root>/steps<S>_obs<N>`` with
    its horizon, and the fixed-size CoCo where its obstacle count applies. ``repair``
    (:class:`~.repair.RepairSettings`, None: none) adds a row per cell for the CNN with
    relax-and-branch repair, after the others (their rows are computed as without it). ``n``:
    the first n problems of each cell (None: all).

    Returns (one row per cell and method, per-problem records).
    """
    from coco_core.learn.checkpoint import load_predictor
    from coco_core.systems.free_flyer.data import load_dataset
    from coco_core.systems.free_flyer.figures import REFERENCE_GENERALIZATION

    models = [load_predictor(p) for p in model_paths]
    rows, frames = [], []
    for cell in sorted(Path(gen_root).glob("steps*_obs*")):
        test = load_dataset(cell, "test")
        steps, n_obs = test.config.n_steps, test.obstacles.shape[1]
        for model in models:
            if model.config.replace(n_obstacles=test.config.n_obstacles) != test.config:
                continue  # another horizon or problem
            if not model.any_obstacle_count and model.n_obstacles != n_obs:
                continue
            label = {"coco": "CoCo (CNN)", "fixed": "CoCo (fixed-size)"}.get(model.kind, model.kind)
            solvers = [(label, online_solver(model, test.config, settings))]
            if repair is not None and model.kind == "coco":
                from coco_core.systems.free_flyer.repair import repair_solver

                solvers.append((REPAIR_LABEL, repair_solver(model, test.config, settings, repair)))
            for name, solver in solvers:
                df = run_method(f"{name} {cell.name}", solver, test, n, progress=progress)
                df["steps"], df["obstacles"], df["method"] = steps, n_obs, name
                frames.append(df)
                summ = summarize(df, settings.time_budget).iloc[0]
                ref = REFERENCE_GENERALIZATION.get(n_obs, {}).get(steps, np.nan)
                rows.append(
                    {
                        "steps": steps,
                        "obstacles": n_obs,
                        "method": name,
                        "n": int(summ["n"]),
                        "feasible_within_cap": summ["feasible_within_cap"],
                        "optimal_share_of_feasible": summ["optimal_share_of_feasible"],
                        "time_median_ms": summ["time_median_ms"],
                        "time_p90_ms": summ["time_p90_ms"],
                        "solves_mean": summ["solves_mean"],
                        "reference_success": ref,
                        "data": str(cell),
                    }
                )
    if not rows:
        raise ValueError(f"no test cell under {gen_root} matched the models {model_paths}")
    return pd.DataFrame(rows), pd.concat(frames, ignore_index=True)


def add_arguments(ap) -> None:
    """Figure 2's arguments (beside the shared ``--data``, default data/paper; ``--models``,
    default models/<data dir name>; ``--out``, default results), and Figure 3's."""
    ap.add_argument(
        "--n", type=int, default=None, help="test problems (default: all; per cell with --generalization)"
    )
    ap.add_argument("--start", type=int, default=0, help="skip this many test problems first")
    ap.add_argument("--tag", default=None, help="output name prefix (default: fig2, or fig3)")
    ap.add_argument("--max-solves", type=int, default=OnlineSettings.max_solves)
    ap.add_argument("--cap-ms", type=float, default=10.0)
    ap.add_argument(
        "--methods",
        nargs="*",
        default=None,
        help="scip, gurobi (optional, only when named) and/or predictor kinds (default: scip and all found)",
    )
    ap.add_argument("--extra-solves", type=int, default=2, help="for the CoCo variant that keeps the best")
    ap.add_argument(
        "--resume", action="store_true", help="keep methods already complete in the per-problem file"
    )
    ap.add_argument(
        "--generalization", type=Path, default=None, help="Figure 3 instead: test cells under this folder"
    )
    ap.add_argument(
        "--model-dirs",
        type=Path,
        nargs="+",
        default=None,
        help="with --generalization: one folder per horizon",
    )
    ap.add_argument(
        "--no-pair-screen",
        action="store_true",
        help="ablation: screen each enumerated combination instead of enumerating clash-free ones",
    )
    ap.add_argument(
        "--widen-to",
        type=int,
        default=OnlineSettings.widen_to,
        help="classes per obstacle the pairwise search may widen to (0: never)",
    )
    ap.add_argument(
        "--repair",
        action="store_true",
        help="with --generalization: a further row per cell, the CNN with relax-and-branch repair",
    )
    ap.add_argument(
        "--threads", type=int, default=1, help="torch threads: one, as a controller would run (timed)"
    )


def run(system, args) -> int:
    """Figure 2 on ``--data``'s test split, or Figure 3 on ``--generalization``'s cells."""
    from coco_core.systems.free_flyer.data import load_dataset

    args.data = args.data or Path("data/paper")
    args.out = args.out or Path("results")
    if args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    import torch

    torch.set_num_threads(args.threads)
    if os.environ.get("OMP_NUM_THREADS") != str(args.threads):
        # numpy's BLAS (the network's forward pass) sizes its pool from this at import time
        print(
            f"warning: OMP_NUM_THREADS is {os.environ.get('OMP_NUM_THREADS')!r}, not {args.threads}: "
            "numpy may time with more threads; the Makefile sets it",
            file=sys.stderr,
        )
    args.tag = args.tag or ("fig2" if args.generalization is None else "fig3")
    settings = OnlineSettings(
        max_solves=args.max_solves,
        time_budget=args.cap_ms / 1e3,
        pair_screen=not args.no_pair_screen,
        widen_to=args.widen_to,
    )
    if args.generalization is not None:
        dirs = args.model_dirs or [args.models or Path("models") / "paper"]
        paths = sorted(p for d in dirs for p in Path(d).glob("*.pt") if p.stem in ("coco", "fixed"))
        repair = None
        if args.repair:
            from coco_core.systems.free_flyer.repair import RepairSettings

            repair = RepairSettings()
        table, per = generalization(args.generalization, paths, settings, repair=repair, n=args.n)
        args.out.mkdir(parents=True, exist_ok=True)
        table.to_csv(args.out / f"{args.tag}_generalization.csv", index=False)
        per.to_parquet(args.out / f"{args.tag}_per_problem.parquet")
        print(table.to_string())
        return 0
    test = load_dataset(args.data, "test")
    if not 0 <= args.start <= len(test):
        raise ValueError(f"--start must be in [0, {len(test)}], got {args.start}")
    if args.start:
        test = test.subset(np.arange(args.start, len(test)))
    models = args.models or Path("models") / args.data.name
    methods = build_methods(models, test.config, settings, args.methods, args.extra_solves)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"{args.tag}_per_problem.parquet"
    n = len(test) if args.n is None else min(args.n, len(test))
    solves = {name: method.solve for name, method in methods.items()}
    df = harness(test).methods(solves, n, path, args.resume)
    summary = summarize(df, settings.time_budget)
    summary.to_csv(args.out / f"{args.tag}_summary.csv", index=False)
    meta = {
        "data": str(args.data),
        "models": str(models),
        "n": int(summary["n"].max()),
        "settings": settings.__dict__,
    }
    from coco_core.reproduction import machine_line as machine

    meta["machine"] = machine()
    (args.out / f"{args.tag}_meta.json").write_text(json.dumps(meta, indent=1) + "\n")
    with pd.option_context("display.width", 200, "display.max_columns", 30):
        print(summary.T.to_string())
    return 0


#: ``python -m coco_core evaluate`` for the free-flyer
EVALUATE = Command(
    add_arguments, run, "Figure 2 (every method on the test split) or Figure 3 (--generalization)"
)
