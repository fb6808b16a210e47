"""Closed-loop data (DAgger): roll the controller out on training scenes, label the states it
visits with SCIP, store them as a dataset that training can add (``train --extra``).

``python -m coco_core.systems.free_flyer.dagger rollout --model M --round R --data D [--data D2]
--out data/dagger/...``

Each round rolls the controller (:class:`coco_core.control.Controller` with the CoCo planner of
checkpoint ``M``) out for ``--steps`` steps from the starts of ``--episodes`` training scenes,
drawn (seeded) evenly from each ``--data`` train split. Every visited state after the start
becomes a problem: that scene's boxes and goal, the state as x0. A state at the goal (within
5 cm, under 2 cm/s) counts once per episode: an episode that parks would otherwise fill the
round with one problem. A state within ``STATE_TOL`` (1e-6) of a velocity or table bound is
clipped onto it, as the controller does. Rows keep the dataset schema plus their provenance (``source`` =
"rollout", ``round``, ``episode``, ``step``, the scene's dataset and index); the manifest records
the model (and its sha256), the seed and the scenes. States are written first (``states.parquet``)
and labelled shard by shard, so an interrupted round resumes where it stopped.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from coco_core.control import STATE_TOL
from coco_core.files import sha256_file, write_atomic, write_text_atomic
from coco_core.status import ERROR, SOLUTION_STATUSES
from coco_core.systems.free_flyer.data import SCHEMA, Profile, load_dataset, solver_info
from coco_core.systems.free_flyer.data.rows import row as _row
from coco_core.systems.free_flyer.micp import ScipSettings, solve_micp
from coco_core.systems.free_flyer.problem import Scene, Structure

GOAL_POS, GOAL_SPEED = 0.05, 0.02
SHARD = 2000
PROVENANCE = pa.schema(
    [
        ("source", pa.string()),
        ("round", pa.int64()),
        ("episode", pa.int64()),
        ("step", pa.int64()),
        ("origin", pa.string()),
        ("origin_index", pa.int64()),
    ]
)


def pick_scenes(roots: list[Path], episodes: int, seed: int, round_: int) -> list[tuple[Path, int]]:
    """(dataset, row) pairs: ``episodes`` training scenes, evenly from each dataset, seeded."""
    rng = np.random.default_rng([seed, round_, 7])
    per = [episodes // len(roots) + (k < episodes % len(roots)) for k in range(len(roots))]
    out = []
    for root, n in zip(roots, per):
        size = len(load_dataset(root, "train"))
        out += [(root, int(i)) for i in np.sort(rng.choice(size, size=min(n, size), replace=False))]
    return out


def collect_states(model: Path, roots: list[Path], episodes: int, steps: int, seed: int, round_: int):
    """Roll the controller out; one row per visited state (DataFrame)."""
    from coco_core.control import CocoPlanner, Controller
    from coco_core.learn.checkpoint import load_predictor
    from coco_core.systems.free_flyer.closed_loop import run_episode

    ctl = Controller(CocoPlanner(load_predictor(model)))
    data = {root: load_dataset(root, "train") for root in roots}
    config = next(iter(data.values())).config
    rows, t0 = [], time.perf_counter()
    scenes = pick_scenes(roots, episodes, seed, round_)
    for ep, (root, i) in enumerate(scenes):
        d = data[root]
        xg = d.xg[i]
        parked = False
        for r in run_episode(ctl, config, d.x0[i], xg, d.obstacles[i], steps)[1:]:
            x = np.asarray(r["x"])
            at_goal = np.hypot(*(x[:2] - xg[:2])) <= GOAL_POS and np.hypot(*x[2:]) < GOAL_SPEED
            if at_goal and parked:
                continue
            parked |= at_goal
            rows.append(
                {
                    "episode": ep,
                    "step": int(r["step"]),
                    "origin": str(root),
                    "origin_index": int(d.index[i]),
                    "x0": x.tolist(),
                    "xg": xg.tolist(),
                    "obstacles": d.obstacles[i].tolist(),
                }
            )
        if (ep + 1) % 50 == 0 or ep + 1 == len(scenes):
            print(
                f"   rollout round {round_}: {ep + 1}/{len(scenes)} episodes, {len(rows)} states, "
                f"{time.perf_counter() - t0:.0f} s",
                file=sys.stderr,
            )
    df = pd.DataFrame(rows)
    df.insert(0, "index", df["episode"] * (steps + 1) + df["step"])  # index // (steps + 1): the episode
    return df, config


_STRUCT: dict = {}


def _label(task: tuple) -> dict:
    """One state -> a dataset row (the start is checked as any scene is; a bad one is an error row)."""
    config, settings, rec = task
    x0 = np.asarray(rec["x0"], float)
    # the controller accepts a state within STATE_TOL of a bound and plans from it clipped onto
    # the bound (velocities at the speed limit are common along a path); so does the label
    near = (x0 >= config.x_min - STATE_TOL) & (x0 <= config.x_max + STATE_TOL)
    x0 = np.where(near, np.clip(x0, config.x_min, config.x_max), x0)
    try:
        scene = Scene(x0, rec["xg"], rec["obstacles"], config)
    except ValueError as exc:
        row = {name: None for name in SCHEMA.names}
        row |= {"index": rec["index"], "x0": list(rec["x0"]), "xg": list(rec["xg"])}
        row |= {"obstacles": [list(b) for b in rec["obstacles"]], "status": ERROR, "error": str(exc)}
        row |= {"solve_time": float("nan"), "build_time": float("nan"), "nodes": 0}
        return row
    key = (config, scene.n_obstacles)
    if key not in _STRUCT:
        _STRUCT[key] = Structure(config, scene.n_obstacles)
    return _row(rec["index"], scene, solve_micp(config, scene, settings, _STRUCT[key]))


def label_states(states: pd.DataFrame, config, out: Path, round_: int, workers: int, settings) -> dict:
    """Solve every state with SCIP into shards under ``out``; returns the shard entries."""
    shards = {}
    recs = states.to_dict("records")
    t0, done = time.perf_counter(), 0
    with mp.get_context("spawn").Pool(workers) as pool:
        for k in range(0, len(recs), SHARD):
            name = f"train-{k // SHARD:05d}"
            path = out / f"{name}.parquet"
            chunk = recs[k : k + SHARD]
            if path.exists() and pq.read_metadata(path).num_rows == len(chunk):
                rows = pq.read_table(path).to_pylist()
            else:
                rows = pool.map(_label, [(config, settings, r) for r in chunk], chunksize=16)
                table = pa.table({n: [r.get(n) for r in rows] for n in SCHEMA.names}, schema=SCHEMA)
                for field in PROVENANCE:
                    values = (
                        ["rollout"] * len(chunk)
                        if field.name == "source"
                        else (
                            [round_] * len(chunk) if field.name == "round" else [r[field.name] for r in chunk]
                        )
                    )
                    table = table.append_column(field, pa.array(values, field.type))
                write_atomic(path, lambda p, t=table: pq.write_table(t, p))
            counts = {s: sum(r["status"] == s for r in rows) for s in SOLUTION_STATUSES}
            shards[name] = {
                "file": path.name,
                "split": "train",
                "first_index": k,
                "rows": len(chunk),
                "counts": counts,
                "sha256": sha256_file(path),
            }
            done += len(chunk)
            rate = done / max(time.perf_counter() - t0, 1e-9)
            print(f"   label round {round_}: {done}/{len(recs)} states, {rate:.0f}/s", file=sys.stderr)
    return shards


def rollout_round(args: argparse.Namespace) -> dict:
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    states_path = out / "states.parquet"
    if states_path.exists():
        states = pd.read_parquet(states_path)
        config = load_dataset(args.data[0], "train").config
        print(f"== round {args.round}: {len(states)} states from {states_path}", file=sys.stderr)
    else:
        states, config = collect_states(
            args.model, args.data, args.episodes, args.steps, args.seed, args.round
        )
        write_atomic(states_path, lambda p: states.to_parquet(p, index=False))
    settings = ScipSettings()
    shards = label_states(states, config, out, args.round, args.workers, settings)
    total = {s: sum(e["counts"][s] for e in shards.values()) for s in SOLUTION_STATUSES}
    manifest = {
        "profile": f"dagger-round{args.round}",
        "source": "rollout",
        "round": args.round,
        "model": str(args.model),
        "model_sha256": sha256_file(Path(args.model)),
        "seed": args.seed,
        "episodes": args.episodes,
        "steps": args.steps,
        "scenes_from": [str(r) for r in args.data],
        "config": config.to_dict(),
        # validation splits by episode: rows of one rollout stay on one side
        "sampler": {"group_size": args.steps + 1},
        "targets": {"train": total["optimal"], "test": 0},
        "shard_size": SHARD,
        "solver": solver_info(Profile("dagger", 0, 0, SHARD, config=config, scip=settings)),
        "shards": shards,
        "counts": {"train": total},
        "complete": True,
    }
    write_text_atomic(out / "manifest.json", json.dumps(manifest, indent=1) + "\n")
    print(f"== round {args.round}: {total} -> {out}", file=sys.stderr)
    return manifest


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m coco_core.systems.free_flyer.dagger", description=__doc__.split("\n")[0]
    )
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("rollout", help="one DAgger round: roll out, label with SCIP, write a dataset")
    r.add_argument("--model", type=Path, required=True, help="the CoCo checkpoint that drives")
    r.add_argument("--data", type=Path, action="append", required=True, help="training scenes (repeatable)")
    r.add_argument("--round", type=int, required=True)
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--episodes", type=int, default=300)
    r.add_argument("--steps", type=int, default=40)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    if args.episodes < 1 or args.steps < 1 or args.workers < 1 or args.round < 1:
        ap.error("--episodes, --steps, --workers and --round must be >= 1")
    rollout_round(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
