"""Closed-loop benchmark: controllers driving the free-flyer through test scenes, step by step.

``python -m coco_core.systems.free_flyer.closed_loop --profile paper`` runs every controller on the first
``--scenes`` feasible problems of the path-safe test split (``data/path``), ``--steps`` steps
each, on the exact zero-order-hold plant, and writes ``<out>/closed_loop.csv`` (one row per
controller) and ``<out>/closed_loop/<controller>.parquet`` (one row per step). A controller
whose Parquet file is complete is skipped, so an interrupted run resumes.

Per step the plant applies the controller's input; the knot is checked against every box, and
the path between knots both at 30 evenly spaced samples and exactly
(:func:`~coco_core.systems.free_flyer.verify.path_depth`). A collision is any depth beyond ``COLLISION_TOL``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from coco_core.control import ESCAPE_SOLVES, SAFE_TOL, CocoPlanner, Controller, ScipPlanner, rollout
from coco_core.files import write_atomic
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.verify import face_distances, path_depth

#: depth (m) beyond which a knot or a path point counts as inside a box
COLLISION_TOL = 1e-6
GOAL_POS, GOAL_SPEED = 0.05, 0.02  # "at the goal": within 5 cm, slower than 2 cm/s
SAMPLES = 30  # path samples per step (besides the exact check)
#: The benchmark's controllers stop, as they did when it was run, where the controller now
#: recovers (``recovery_depth=None``): the default model's row never reaches such a state, so it
#: is the default controller's; the recovery is measured by ``closed_loop_scenarios``.
BENCH = {"recovery_depth": None}
ROOT = Path(__file__).resolve().parents[3]  # the repository (this file: coco_core/systems/free_flyer/)


@dataclass(frozen=True)
class LoopProfile:
    scenes: int
    steps: int


PROFILES = {"paper": LoopProfile(300, 40), "ci": LoopProfile(3, 6)}


def _model(name: str) -> Path:
    return ROOT / "models" / name


def controller_specs(path_config: FreeFlyerConfig) -> dict:
    """name -> (description, factory). Every factory builds a fresh Controller."""
    from coco_core.learn.checkpoint import load_predictor

    free = path_config.replace(terminal="free")

    def coco(model: str, escape_solves: int = 0, **kw):
        planner = lambda: CocoPlanner(load_predictor(_model(model)), escape_solves=escape_solves)  # noqa: E731
        return lambda: Controller(planner(), **{**BENCH, **kw})

    return {
        "coco_path": (
            "CoCo, path-safe model (shifted strategy after the network's first)",
            coco("path/coco.pt"),
        ),
        "coco_path_goal": (
            "CoCo, path-safe, goal-aware, random goals + coverage data + 2 DAgger rounds, "
            "stalls escaped (the default: Controller.load())",
            coco("path-goal/r2/coco.pt", escape_solves=ESCAPE_SOLVES),
        ),
        "coco_path_cover": (
            "CoCo, path-safe, coverage data + 2 DAgger rounds (goal-blind)",
            coco("path-cover/r2/coco.pt"),
        ),
        "coco_path_shift_first": (
            "CoCo, path-safe model, shifted strategy tried first",
            coco("path/coco.pt", shift_at=0),
        ),
        "coco_path_noshift": (
            "CoCo, path-safe model, no shifted strategy",
            coco("path/coco.pt", shift_strategy=False),
        ),
        "coco_paper": ("CoCo, paper (knot-only) model, knots checked", coco("paper/coco.pt", guard="knots")),
        "coco_paper_guarded": ("CoCo, paper model, continuous guard", coco("paper/coco.pt")),
        "regression": ("Regression, path-safe", coco("path/regression.pt")),
        "scip_capped": (
            "SCIP in the loop, capped at 10 ms",
            lambda: Controller(ScipPlanner(path_config, capped=True), **BENCH),
        ),
        "scip_uncapped": (
            "SCIP uncapped (the ideal, not real-time)",
            lambda: Controller(ScipPlanner(path_config, capped=False), budget=3600.0, **BENCH),
        ),
        "scip_uncapped_free": (
            "SCIP uncapped, no terminal rest",
            lambda: Controller(ScipPlanner(free, capped=False), budget=3600.0, **BENCH),
        ),
    }


def stage_cost(config: FreeFlyerConfig, x: np.ndarray, xg: np.ndarray, u: np.ndarray | None) -> float:
    dx = np.asarray(x) - xg
    c = float(dx @ (np.array(config.q_diag) * dx))
    if u is not None:
        c += float(u @ (np.array(config.r_diag) * u))
    return c


def _depth_knot(boxes: np.ndarray, p: np.ndarray) -> float:
    return float(face_distances(p, boxes).min(axis=-1).max()) if len(boxes) else -np.inf


def _depth_sampled(config: FreeFlyerConfig, boxes: np.ndarray, x: np.ndarray, u: np.ndarray) -> float:
    if not len(boxes):
        return -np.inf
    s = np.linspace(0.0, config.dt, SAMPLES)[:, None]
    p = x[:2] + x[2:] * s + 0.5 * u * s * s  # (S, 2)
    return float(face_distances(p, boxes).min(axis=-1).max())


def run_episode(ctl: Controller, config: FreeFlyerConfig, x0, xg, boxes, steps: int) -> list[dict]:
    """One episode on the exact plant; one row per step."""
    boxes = np.asarray(boxes, float).reshape(-1, 4)
    ctl.reset(obstacles=boxes, goal=xg, allow_goal_in_box=True)  # a few paper scenes have it in a box
    x, rows = np.asarray(x0, float), []
    for k in range(steps):
        u, info = ctl.step(x)
        u = np.asarray(u, float)
        x_next = rollout(config, x, u[None])[-1]
        exact = (
            float(path_depth(np.stack([x, x_next]), u[None], config.dt, boxes).max())
            if len(boxes)
            else -np.inf
        )
        rows.append(
            {
                "step": k,
                "x": x.tolist(),
                "u": u.tolist(),
                "status": info["status"],
                "safe": bool(info.get("safe", False)),
                "late": bool(info.get("late", False)),
                "time_s": float(info["time_s"]),
                "n_solves": int(info.get("n_solves", 0)),
                "shifted": bool(info.get("shifted", False)),
                "depth_knot": _depth_knot(boxes, x_next[:2]),
                "depth_sampled": _depth_sampled(config, boxes, x, u),
                "depth_exact": exact,
                "cost": stage_cost(config, x, xg, u),
            }
        )
        x = x_next
    end = {"step": steps, "x": x.tolist(), "u": None, "status": "end", "safe": True, "late": False}
    end |= {"time_s": 0.0, "n_solves": 0, "shifted": False, "depth_knot": _depth_knot(boxes, x[:2])}
    rows.append(
        {**end, "depth_sampled": -np.inf, "depth_exact": -np.inf, "cost": stage_cost(config, x, xg, None)}
    )
    return rows


def run_episodes(
    ctl: Controller, test, n_scenes: int, steps: int, name: str, every: int = 25
) -> pd.DataFrame:
    """One controller on the first ``n_scenes`` problems of a dataset: per-step rows with their
    episode, progress on stderr every ``every`` episodes."""
    t0, rows = time.perf_counter(), []
    for i in range(n_scenes):
        for r in run_episode(ctl, test.config, test.x0[i], test.xg[i], test.obstacles[i], steps):
            rows.append({"episode": i, **r})
        if (i + 1) % every == 0 or i + 1 == n_scenes:
            print(
                f"   {name}: {i + 1}/{n_scenes} episodes, {time.perf_counter() - t0:.0f} s", file=sys.stderr
            )
    return pd.DataFrame(rows)


def episodes_of(steps: pd.DataFrame, config: FreeFlyerConfig, xg_of: dict) -> pd.DataFrame:
    """Per-episode outcomes from per-step rows."""
    out = []
    for ep, g in steps.groupby("episode", sort=True):
        run = g[g["status"] != "end"]
        end = np.asarray(g[g["status"] == "end"]["x"].iloc[0])
        xg = xg_of[ep]
        out.append(
            {
                "episode": ep,
                "goal": bool(np.hypot(*(end[:2] - xg[:2])) <= GOAL_POS and np.hypot(*end[2:]) < GOAL_SPEED),
                "collision_knot": bool((run["depth_knot"] > COLLISION_TOL).any()),
                "collision_path": bool(
                    ((run["depth_sampled"] > COLLISION_TOL) | (run["depth_exact"] > COLLISION_TOL)).any()
                ),
                "no_plan_steps": int(((run["status"] != "planned") | (run["time_s"] > 0.010)).sum()),
                "unsafe_steps": int((~run["safe"] | _at_rest_inside(run)).sum()),
                "cost": float(g["cost"].sum()),
            }
        )
    return pd.DataFrame(out)


def _at_rest_inside(run: pd.DataFrame) -> pd.Series:
    """Steps recorded ``safe`` that braked at rest with the knot inside a box: the check before
    its fix took an empty continuation as safe, so the summary re-checks those from the record."""
    at_rest = np.array([np.abs(np.asarray(x, float)[2:]).sum() <= 1e-9 for x in run["x"]], bool)
    return (run["status"] == "stop") & run["safe"] & (run["depth_knot"] > SAFE_TOL) & at_rest


def summarize(
    name: str, description: str, steps: pd.DataFrame, episodes: pd.DataFrame, ref: pd.DataFrame | None
):
    run = steps[steps["status"] != "end"]
    row = {
        "controller": name,
        "description": description,
        "episodes": len(episodes),
        "steps": len(run),
        "goal_reached": int(episodes["goal"].sum()),
        "collision_knot_episodes": int(episodes["collision_knot"].sum()),
        "collision_path_episodes": int(episodes["collision_path"].sum()),
        "no_plan_steps": int(episodes["no_plan_steps"].sum()),
        "no_plan_share": float(episodes["no_plan_steps"].sum() / max(len(run), 1)),
        "unsafe_steps": int(episodes["unsafe_steps"].sum()),
        "fallback_steps": int((run["status"] == "fallback").sum()),
        "stop_steps": int((run["status"] == "stop").sum()),
        "step_ms_median": float(1e3 * run["time_s"].median()),
        "step_ms_p99": float(1e3 * run["time_s"].quantile(0.99)),
    }
    if ref is not None:
        both = episodes.merge(ref, on="episode", suffixes=("", "_ref"))
        ratio = both["cost"] / both["cost_ref"]
        row["cost_ratio_median"] = float(ratio.median())
        row["cost_ratio_mean"] = float(ratio.mean())
        row["goal_where_ref_goal"] = int((both["goal"] & both["goal_ref"]).sum())
        row["ref_goal"] = int(both["goal_ref"].sum())
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m coco_core.systems.free_flyer.closed_loop", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--profile", choices=sorted(PROFILES), default="ci")
    ap.add_argument(
        "--data", type=Path, default=ROOT / "data" / "path", help="path-safe dataset (test split)"
    )
    ap.add_argument("--scenes", type=int, default=None)
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--controllers", nargs="*", default=None, help="default: all")
    ap.add_argument("--out", type=Path, default=None, help="default: results (paper) or results/<profile>")
    ap.add_argument("--force", action="store_true", help="rerun controllers already done")
    args = ap.parse_args(argv)

    from coco_core.systems.free_flyer.data import load_dataset, read_manifest

    prof = PROFILES[args.profile]
    n_scenes = args.scenes or prof.scenes
    n_steps = args.steps or prof.steps
    out = args.out or (ROOT / "results" if args.profile == "paper" else ROOT / "results" / args.profile)
    (out / "closed_loop").mkdir(parents=True, exist_ok=True)
    test = load_dataset(args.data, "test")
    config = test.config
    if config.collision != "path":
        print(
            f"error: {args.data} is not a path-safe dataset (collision={config.collision!r})", file=sys.stderr
        )
        return 2
    if n_scenes > len(test):
        print(f"error: --scenes {n_scenes} > {len(test)} feasible test problems", file=sys.stderr)
        return 2
    # starts from which no path-safe plan exists are left out: SCIP proved them infeasible
    shards = [e for e in read_manifest(args.data)["shards"].values() if e["split"] == "test"]
    rows = pd.concat([pd.read_parquet(args.data / e["file"], columns=["index", "status"]) for e in shards])
    last = int(test.index[n_scenes - 1])
    excluded = int(((rows["status"] != "optimal") & (rows["index"] <= last)).sum())
    specs = controller_specs(config)
    names = args.controllers or list(specs)
    unknown = set(names) - set(specs)
    if unknown:
        print(f"error: unknown controllers {sorted(unknown)}; choose from {sorted(specs)}", file=sys.stderr)
        return 2
    xg_of = {i: test.xg[i] for i in range(n_scenes)}
    meta = {
        "scenes": n_scenes,
        "steps": n_steps,
        "data": str(
            args.data.resolve().relative_to(ROOT) if args.data.resolve().is_relative_to(ROOT) else args.data
        ),
        "excluded_infeasible_starts": excluded,
    }
    for name in names:
        path = out / "closed_loop" / f"{name}.parquet"
        if path.exists() and not args.force:
            done = pd.read_parquet(path)
            if done["episode"].nunique() == n_scenes and done["step"].max() == n_steps:
                print(f"== {name}: done ({path})", file=sys.stderr)
                continue
        df = run_episodes(specs[name][1](), test, n_scenes, n_steps, name)
        write_atomic(path, lambda tmp, df=df: df.to_parquet(tmp, index=False))
    # the table, from every controller's steps on disk
    table, episodes = [], {}
    for name in specs:
        path = out / "closed_loop" / f"{name}.parquet"
        if path.exists():
            steps = pd.read_parquet(path)
            steps = steps[steps["episode"] < n_scenes]
            episodes[name] = (steps, episodes_of(steps, config, xg_of))
    ref = episodes.get("scip_uncapped", (None, None))[1]
    for name, (steps, eps) in episodes.items():
        table.append(summarize(name, specs[name][0], steps, eps, ref))
    pd.DataFrame(table).to_csv(out / "closed_loop.csv", index=False)
    (out / "closed_loop" / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")
    print(pd.DataFrame(table).drop(columns="description").to_string(index=False), file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
