"""Closed-loop scenarios beyond the benchmark: the controller where a robot meets the world.

``python -m coco_core.systems.free_flyer.closed_loop_scenarios --scenes N`` drives CoCo
(``Controller.load()``) and SCIP-MPC (SCIP uncapped in the same controller: the same path-safe
formulation, the same options) through N scenes x ``--steps`` steps of each scenario:

- ``exact``: the exact zero-order-hold plant;
- ``goal_change``: at step :data:`GOAL_STEP` a random free goal (``update(goal=...)``; the
  default network takes the goal as an input; a goal-blind ``--model`` runs with
  ``allow_untrained_goal=True``);
- ``process_noise``: the plant's next state gets Gaussian noise (:data:`PROCESS_SIGMA` per
  axis), truncated at :data:`TRUNCATE` sigma;
- ``measurement_noise``: the controller sees the state with such noise (:data:`MEASURE_SIGMA`);
- ``popup``: at step :data:`POPUP_STEP` a box appears ahead of the robot, its nearest point at
  least one braking distance (plus the path margin) away (``update(obstacles=...)``);
- ``boxes12``: sampled 12-box scenes (the model was trained on 8).

In the noise scenarios both controllers declare the truncation bound as their disturbance
(``disturbance=(TRUNCATE * sigma_p, TRUNCATE * sigma_v)``), and ``coco_nominal`` (CoCo with none
declared) runs beside them. Random draws: episode e of a scenario draws from
``default_rng([seed, scenario id, e])``, the same numbers for every controller (the pop-up box's
size and offsets are drawn; where it lands depends on the robot's own state at that step). The
8-box scenes are the path-safe test split's feasible problems from ``--first`` on (the benchmark
uses the first 300), skipping those whose goal lies in a box; the 12-box scenes are sampled with
``--seed``, skipping those whose goal lies in a box or from whose start SCIP finds no plan.

Counts: ``no_plan_steps`` are steps without a new plan within the 10 ms period (for SCIP-MPC,
whose steps take longer, every step), ``not_planned_steps`` those without one at any time (the
planner found none: SCIP-MPC's failed steps); a ``recover`` step counts as planned when its
continuation came from the planner. Per step the true path is checked exactly against the boxes present
(:func:`~coco_core.systems.free_flyer.verify.path_depth`): a collision is a depth beyond
``COLLISION_TOL``, a *deep* one beyond the sampler's inflation (the box it inflates entered).
Each (scenario, controller) appends one JSON line per episode to
``<out>/closed_loop_scenarios/<scenario>/<controller>.jsonl``, so an interrupted run resumes;
the table ``<out>/closed_loop_scenarios.csv`` is rebuilt from those files, with the seed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from coco_core.control import Controller, ScipPlanner, rollout
from coco_core.files import read_jsonl
from coco_core.systems.free_flyer.closed_loop import (
    COLLISION_TOL,
    GOAL_POS,
    GOAL_SPEED,
    ROOT,
    stage_cost,
)
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.sampler import SamplerConfig, sample_scene
from coco_core.systems.free_flyer.verify import face_distances, path_depth

CONTROLLERS = ("scip", "coco", "coco_nominal")
SCENARIOS = ("exact", "goal_change", "process_noise", "measurement_noise", "popup", "boxes12")
GOAL_STEP, POPUP_STEP = 15, 8
PROCESS_SIGMA = (0.002, 0.003)  # m, m/s per axis and step
MEASURE_SIGMA = (0.002, 0.002)
TRUNCATE = 2.0  # noise draws are clipped at this many sigma: the declared bound
INFLATION = SamplerConfig().inflate  # a depth beyond this enters the box the sampler inflated
BUDGET = 0.010  # the control period (s): a slower step has no new plan in time


def _sigma(scenario: str) -> tuple[float, float] | None:
    return {"process_noise": PROCESS_SIGMA, "measurement_noise": MEASURE_SIGMA}.get(scenario)


def controllers(scenario: str, config: FreeFlyerConfig, model: Path) -> dict:
    """name -> factory of a fresh Controller for one scenario."""
    sigma = _sigma(scenario)
    opts = {"disturbance": (TRUNCATE * sigma[0], TRUNCATE * sigma[1])} if sigma else {}
    coco_opts = {**opts, "allow_untrained_goal": scenario == "goal_change"}
    out = {
        "coco": lambda: Controller.load(model, **coco_opts),
        "scip": lambda: Controller(ScipPlanner(config, capped=False), budget=3600.0, **opts),
    }
    if sigma:
        out["coco_nominal"] = lambda: Controller.load(model)
    return out


def _noise(rng: np.random.Generator, sigma, steps: int) -> np.ndarray:
    s = np.array([sigma[0], sigma[0], sigma[1], sigma[1]])
    return np.clip(rng.normal(0.0, 1.0, (steps, 4)), -TRUNCATE, TRUNCATE) * s


def free_goal(rng: np.random.Generator, config: FreeFlyerConfig, boxes: np.ndarray, clear: float = 0.05):
    """A goal at rest uniform over the table (``clear`` from its edges), at least ``clear`` from
    every box; None after 200 tries."""
    lo, hi = np.full(2, clear), np.array(config.pos_max) - clear
    for _ in range(200):
        p = rng.uniform(lo, hi)
        if not len(boxes) or face_distances(p, boxes).min(axis=1).max() < -clear:
            return np.r_[p, 0.0, 0.0]
    return None


def popup_box(config: FreeFlyerConfig, x: np.ndarray, goal: np.ndarray, draws: np.ndarray):
    """The box that appears ahead of the robot at state x: sides ``draws[0:2]``, its nearest point
    a braking distance + the path margin + ``draws[2]`` away along the velocity (or toward the
    goal when nearly at rest), shifted sideways by ``draws[3]`` of its width. None when it would
    hold the goal (or the robot) or leave the table."""
    v = x[2:]
    speed = math.hypot(*v)
    d = v / speed if speed > 0.02 else (goal[:2] - x[:2]) / max(math.hypot(*(goal[:2] - x[:2])), 1e-9)
    side = draws[0:2]
    need = speed**2 / (2 * config.umax) + config.path_margin + draws[2]
    normal = np.array([-d[1], d[0]])
    centre = x[:2] + d * (need + 0.5 * np.abs(side) @ np.abs(d)) + normal * draws[3] * side.mean()
    for _ in range(50):
        box = np.array(
            [
                centre[0] - side[0] / 2,
                centre[0] + side[0] / 2,
                centre[1] - side[1] / 2,
                centre[1] + side[1] / 2,
            ]
        )
        gap = np.maximum(np.maximum(box[[0, 2]] - x[:2], x[:2] - box[[1, 3]]), 0.0)
        if math.hypot(*gap) >= need:
            break
        centre = centre + 0.05 * d
    else:
        return None
    on_table = box[0] < config.pos_max[0] and box[1] > 0 and box[2] < config.pos_max[1] and box[3] > 0
    if not on_table or face_distances(goal[:2], box[None]).min() > -0.05:
        return None
    return box


def run_episode(ctl: Controller, config, scenario: str, x0, xg, boxes, steps: int, rng) -> dict:
    """One episode: its starting boxes and goal, one record per step (the true state, the noise
    drawn, the input, the status, the boxes a recovery relaxed, depths, cost), the end state, the
    final goal and the event (goal change or pop-up)."""
    boxes = np.asarray(boxes, float).reshape(-1, 4)
    sigma = _sigma(scenario)
    noise = _noise(rng, sigma, steps) if sigma else np.zeros((steps, 4))
    new_goal = free_goal(rng, config, boxes) if scenario == "goal_change" else None
    draws = np.r_[rng.uniform(0.3, 0.8, 2), rng.uniform(0.0, 0.3), rng.uniform(-0.5, 0.5)]
    ctl.reset(obstacles=boxes, goal=xg)
    start = {"boxes": boxes.tolist(), "goal0": np.asarray(xg, float).tolist()}
    x, xg, rows, event = np.asarray(x0, float), np.asarray(xg, float), [], None
    for k in range(steps):
        if k == GOAL_STEP and new_goal is not None:
            ctl.update(goal=new_goal)
            xg, event = new_goal, {"step": k, "goal": new_goal.tolist()}
        if k == POPUP_STEP and scenario == "popup":
            box = popup_box(config, x, xg, draws)
            if box is not None:
                kept = ctl.update(obstacles=np.vstack([boxes, box]))
                boxes = np.vstack([boxes, box])
                event = {"step": k, "box": box.tolist(), **kept}
        seen = x + noise[k] if scenario == "measurement_noise" else x
        u, info = ctl.step(seen)
        u = np.asarray(u, float)
        x_next = rollout(config, x, u[None])[-1]
        depth = path_depth(np.stack([x, x_next]), u[None], config.dt, boxes)[0] if len(boxes) else np.zeros(0)
        rows.append(
            {
                "x": x.tolist(),
                "noise": noise[k].tolist() if sigma else None,
                "u": u.tolist(),
                "status": info["status"],
                "planned": info["status"] == "planned" or bool(info.get("planned", False)),
                "safe": bool(info.get("safe", False)),
                "relaxed": list(info.get("relaxed", [])),
                "time_s": float(info["time_s"]),
                "depth": float(depth.max(initial=-np.inf)),
                "new_box_depth": float(depth[-1]) if scenario == "popup" and event else -np.inf,
                "cost": stage_cost(config, x, xg, u),
            }
        )
        x = x_next + (noise[k] if scenario == "process_noise" else 0.0)
    return {**start, "steps": rows, "end": x.tolist(), "goal": xg.tolist(), "event": event}


def outcome(ep: dict) -> dict:
    """Per-episode counts."""
    s = pd.DataFrame(ep["steps"])
    end, xg = np.asarray(ep["end"]), np.asarray(ep["goal"])
    late = s["time_s"] > BUDGET
    return {
        "goal": bool(math.hypot(*(end[:2] - xg[:2])) <= GOAL_POS and math.hypot(*end[2:]) < GOAL_SPEED),
        "collision": bool((s["depth"] > COLLISION_TOL).any()),
        "deep": bool((s["depth"] > INFLATION).any()),
        "new_box_collision": bool((s["new_box_depth"] > COLLISION_TOL).any()),
        "popup": ep["event"] is not None and "box" in (ep["event"] or {}),
        "stop": int((s["status"] == "stop").sum()),
        "recover": int((s["status"] == "recover").sum()),
        "fallback": int((s["status"] == "fallback").sum()),
        "no_plan": int((~s["planned"] | late).sum()),
        "not_planned": int((~s["planned"]).sum()),
        "unsafe": int((~s["safe"]).sum()),
        "unsafe_not_stop": int((~s["safe"] & (s["status"] != "stop")).sum()),
        "cost": float(s["cost"].sum()),
    }


def scenes(scenario: str, n: int, first: int, data: Path, seed: int):
    """(x0, xg, boxes, source index) of the scenario's first n scenes."""
    from coco_core.systems.free_flyer.data import load_dataset

    test = load_dataset(data, "test")
    if scenario == "boxes12":
        out, scip = [], ScipPlanner(test.config, capped=False)
        for i in range(100 * n):
            sc = sample_scene(i, (seed, 12), test.config, SamplerConfig(), n_obstacles=12)
            if face_distances(sc.xg[:2], sc.boxes).min(axis=1).max() > 0:
                continue  # the goal inside a box
            if not scip.plan(sc, (), 60.0).ok:
                continue  # no path-safe plan from the start (as the benchmark, left out)
            out.append((sc.x0, sc.xg, sc.boxes, i))
            if len(out) == n:
                return out
        raise ValueError(f"fewer than {n} usable 12-box scenes")
    out = []
    for i in range(first, len(test)):
        if face_distances(test.xg[i, :2], test.obstacles[i]).min(axis=1).max() > 0:
            continue  # the fixed goal inside a box: reachable by no controller
        out.append((test.x0[i], test.xg[i], test.obstacles[i], int(test.index[i])))
        if len(out) == n:
            return out
    raise ValueError(f"only {len(out)} usable test problems from index {first}: lower --scenes or --first")


def summarize(scenario: str, name: str, eps: pd.DataFrame, times: np.ndarray, ref: pd.DataFrame | None):
    row = {
        "scenario": scenario,
        "controller": name,
        "episodes": len(eps),
        "steps": int(times.size),
        "goal_reached": int(eps["goal"].sum()),
        "collision_episodes": int(eps["collision"].sum()),
        "deep_collision_episodes": int(eps["deep"].sum()),
        "popups": int(eps["popup"].sum()),
        "new_box_collision_episodes": int(eps["new_box_collision"].sum()),
        "stop_steps": int(eps["stop"].sum()),
        "recover_steps": int(eps["recover"].sum()),
        "fallback_steps": int(eps["fallback"].sum()),
        "no_plan_steps": int(eps["no_plan"].sum()),
        "not_planned_steps": int(eps["not_planned"].sum()),
        "unsafe_steps": int(eps["unsafe"].sum()),
        "unsafe_not_stop_steps": int(eps["unsafe_not_stop"].sum()),
        "step_ms_median": float(1e3 * np.median(times)),
        "step_ms_p99": float(1e3 * np.quantile(times, 0.99)),
    }
    if ref is not None:
        both = eps.merge(ref, left_index=True, right_index=True, suffixes=("", "_ref"))
        row["ref_goal"] = int(both["goal_ref"].sum())
        row["goal_where_ref_goal"] = int((both["goal"] & both["goal_ref"]).sum())
        row["cost_ratio_median"] = float((both["cost"] / both["cost_ref"]).median())
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m coco_core.systems.free_flyer.closed_loop_scenarios",
        description=__doc__.split("\n")[0],
    )
    ap.add_argument("--scenes", type=int, default=12, help="episodes per scenario (the issue's target: 300)")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--first", type=int, default=300, help="first test problem of the 8-box scenes")
    ap.add_argument("--seed", type=int, default=27)
    ap.add_argument("--scenarios", nargs="*", default=list(SCENARIOS), choices=SCENARIOS)
    ap.add_argument("--data", type=Path, default=ROOT / "data" / "path")
    ap.add_argument("--model", type=Path, default=None, help="default: Controller.load()'s")
    ap.add_argument("--out", type=Path, default=ROOT / "results")
    ap.add_argument(
        "--controllers",
        nargs="*",
        default=list(CONTROLLERS),
        choices=CONTROLLERS,
        help="which controllers run (the others' finished episodes still enter the table)",
    )
    args = ap.parse_args(argv)
    if args.scenes < 1 or args.steps <= max(GOAL_STEP, POPUP_STEP):
        print(f"error: need --scenes >= 1 and --steps > {GOAL_STEP}", file=sys.stderr)
        return 2
    from coco_core.control import DEFAULT_MODEL

    model = args.model or DEFAULT_MODEL
    base = args.out / "closed_loop_scenarios"
    meta = {
        "seed": args.seed,
        "rng": "numpy default_rng([seed, scenario index in SCENARIOS, episode])",
        "scenes": args.scenes,
        "steps": args.steps,
        "first": args.first,
        "boxes12_seed": [args.seed, 12],
        "process_sigma": PROCESS_SIGMA,
        "measurement_sigma": MEASURE_SIGMA,
        "truncate_sigmas": TRUNCATE,
        "model": str(model.resolve().relative_to(ROOT) if model.resolve().is_relative_to(ROOT) else model),
    }
    meta_path = base / "meta.json"
    learned = {"coco", "coco_nominal"} & set(args.controllers)
    if meta_path.exists() and learned:
        old = json.loads(meta_path.read_text())
        if old.get("model") not in (None, meta["model"]) and any(base.glob("*/coco*.jsonl")):
            print(
                f"error: {base} holds CoCo episodes of model {old['model']}, not {meta['model']}: "
                f"pass another --out, or delete its coco*.jsonl files to rerun them",
                file=sys.stderr,
            )
            return 2
    base.mkdir(parents=True, exist_ok=True)
    if learned or not meta_path.exists():
        meta_path.write_text(json.dumps(meta, indent=1) + "\n")
    table = []
    for scenario in args.scenarios:
        sid = SCENARIOS.index(scenario)
        todo = scenes(scenario, args.scenes, args.first, args.data, args.seed)
        config = None
        specs = None
        results = {}
        for name in CONTROLLERS:
            path = base / scenario / f"{name}.jsonl"
            done = read_jsonl(path, "episode")
            need = [e for e in range(args.scenes) if e not in done]
            if need and name in args.controllers:
                if specs is None:
                    from coco_core.systems.free_flyer.data import load_dataset

                    config = load_dataset(args.data, "test").config
                    specs = controllers(scenario, config, model)
                if name not in specs:
                    continue
                ctl = specs[name]()
                path.parent.mkdir(parents=True, exist_ok=True)
                t0 = time.perf_counter()
                with open(path, "a") as f:
                    for e in need:
                        x0, xg, boxes, src = todo[e]
                        rng = np.random.default_rng([args.seed, sid, e])
                        rec = run_episode(ctl, config, scenario, x0, xg, boxes, args.steps, rng)
                        f.write(json.dumps({"episode": e, "source": src, **rec}) + "\n")
                        f.flush()
                        os.fsync(f.fileno())
                        done[e] = {"episode": e, **rec}
                print(
                    f"   {scenario}/{name}: {len(need)} episodes, {time.perf_counter() - t0:.0f} s",
                    file=sys.stderr,
                )
            if done:
                eps = pd.DataFrame([outcome(done[e]) for e in range(args.scenes) if e in done])
                eps.index = [e for e in range(args.scenes) if e in done]
                times = np.array([s["time_s"] for e in eps.index for s in done[e]["steps"]])
                results[name] = (eps, times)
        ref = results.get("scip", (None, None))[0]
        for name, (eps, times) in results.items():
            table.append(summarize(scenario, name, eps, times, None if name == "scip" else ref))
    df = pd.DataFrame(table)
    df.insert(2, "seed", args.seed)
    df.to_csv(args.out / "closed_loop_scenarios.csv", index=False)
    print(df.to_string(index=False), file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
