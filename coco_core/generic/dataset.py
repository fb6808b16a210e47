"""Datasets for any registered system: parquet shards plus a manifest, resumable.

``python -m coco_core generate --system cartpole --out data/cartpole --split test --n 10000
--seed 2`` walks problem indices 0, 1, 2, ... of the stream ``seed``
(θ_i = ``system.sample(seed, i)``), solves each with SCIP (after the convex relaxation, whose
infeasibility proves the MICP infeasible in a millisecond), and stops once ``n`` problems
have a certified optimum. Every index is recorded, infeasible ones too, so the share of
feasible draws is part of the data.

Layout: ``<out>/manifest.json`` (system, config, solver settings, per split its seed, target,
shards with sha256 and counts, ``complete``); ``<out>/<split>-<k>.parquet`` holds indices
``[k S, (k + 1) S)``; ``<split>-<k>.journal.jsonl`` the rows of the shard in progress, one
line each, fsync'd as solved. An interrupted run resumes from the journal; a rerun with the
same arguments on a complete split does nothing, a larger ``--n`` extends it. A run with
another system, config, seed or solver settings is refused. The files, the executors and the
plan are :mod:`coco_core.store`'s (its ``"splits"`` layout); this module is the θ-row codec.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from coco_core.generic.micp import objective_form, solve_micp
from coco_core.generic.pinned import Relaxation
from coco_core.solvers import ScipSettings, Solution
from coco_core.store import generate as store
from coco_core.store.codec import RowCodec
from coco_core.store.store import read_manifest, read_shard
from coco_core.systems import Command, System, get_system

#: SCIP's settings for ground truth: a relative gap of 1e-4 (a tenth of the 1e-3 that the
#: optimal share allows). At SCIP's default 1e-6 single cart-pole problems could take very
#: long (the convex quadratic is outer-approximated by cuts); see the cart-pole notes.
GROUND_TRUTH = ScipSettings(gap=1e-4, time_limit=30.0)


def solve_row(system: System, relax: Relaxation, seed: int, index: int, settings: ScipSettings) -> dict:
    """The record of problem ``index``: θ, status, cost, binaries, continuous solution, times."""
    theta = system.check_theta(system.sample(seed, index))
    t0 = time.perf_counter()
    rel = relax.solve(theta)
    t_rel = time.perf_counter() - t0
    row = {"index": index, **{f"theta_{k}": np.asarray(v, float).ravel().tolist() for k, v in theta.items()}}
    if rel == "infeasible":
        return {
            **row,
            "status": "infeasible",
            "proof": "relaxation",
            "cost": None,
            "y": None,
            "z": None,
            "solve_time": t_rel,
            "nodes": 0,
            "gap": None,
        }
    r: Solution = solve_micp(system, theta, settings)
    point = r.z is not None and r.status == "optimal"
    if point:
        verdict = system.verify(theta, r.z, r.y)
        if not verdict.ok:  # never trust a solver's status alone
            r = Solution("error", info={"error": f"SCIP's optimum failed the verifier: {verdict.reason}"})
            point = False
    return {
        **row,
        "status": r.status,
        "proof": "scip" if r.status in ("optimal", "infeasible") else None,
        "cost": r.cost if point else None,
        "y": r.y.astype(int).tolist() if point else None,
        "z": r.z.tolist() if point else None,
        "solve_time": r.solve_time + r.build_time,
        "nodes": r.nodes,
        "gap": r.gap if point else None,
        "error": r.error,
    }


SCHEMA_FIXED = [
    ("index", pa.int64()),
    ("status", pa.string()),
    ("proof", pa.string()),
    ("cost", pa.float64()),
    ("y", pa.list_(pa.int8())),
    ("z", pa.list_(pa.float64())),
    ("solve_time", pa.float64()),
    ("nodes", pa.int64()),
    ("gap", pa.float64()),
    ("error", pa.string()),
]


def schema(system: System) -> pa.Schema:
    return pa.schema([(f"theta_{p.name}", pa.list_(pa.float64())) for p in system.params] + SCHEMA_FIXED)


class ThetaRows(RowCodec):
    """The row codec of a system on the :class:`System` interface: θ, then SCIP's answer."""

    layout = "splits"

    def __init__(self, system: System, settings: ScipSettings, shard_size: int, seeds: dict[str, int]):
        self.system, self.settings, self.shard_size, self.seeds = system, settings, shard_size, seeds
        self.schema, self.splits, self._relax = schema(system), tuple(seeds), None

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_relax": None}  # rebuilt in each worker

    def header(self) -> dict:
        return {
            "system": self.system.name,
            "config": self.system.config_dict(),
            "solver": {
                "name": "SCIP",
                "settings": self.settings.to_dict(),
                "prefilter": "convex relaxation (Clarabel)",
                "objective": objective_form(self.system.form.scip),
            },
            "shard_size": self.shard_size,
        }

    def solve(self, split: str, index: int) -> dict:
        if self._relax is None:
            self._relax = Relaxation(self.system)
        return solve_row(self.system, self._relax, self.seeds[split], index, self.settings)

    def error_row(self, split: str, index: int, reason: str) -> dict:
        theta = self.system.sample(self.seeds[split], index)
        row = {f"theta_{k}": np.asarray(v, float).ravel().tolist() for k, v in theta.items()}
        return {
            "index": index,
            **row,
            "status": "error",
            "nodes": 0,
            "solve_time": float("nan"),
            "error": reason,
        }


def generate(
    system: System,
    out: Path,
    split: str,
    n: int,
    seed: int,
    shard_size: int = 1000,
    settings: ScipSettings = GROUND_TRUTH,
    progress: bool = True,
    max_index: int | None = None,
    workers: int = 1,
    scheduler: str | None = None,
) -> dict:
    """Solve problems of ``split`` until ``n`` have a certified optimum (or ``max_index``);
    returns the split's manifest record.

    ``workers``: 1 solves in this process, more in that many worker processes (a worker that
    dies is replaced, its problem retried once, then recorded as ``error``); the dataset is the
    same (a shard ends at the first index where the count of optima reaches ``n``, whatever
    finished beyond it), for solves well inside SCIP's wall-clock time limit. ``scheduler``:
    the address of a dask.distributed scheduler whose workers solve instead."""
    codec = ThetaRows(system, settings, shard_size, {split: seed})
    manifest = store.generate(
        codec,
        out,
        {split: n},
        workers=workers,
        scheduler=scheduler,
        in_process=workers == 1,
        progress=progress,
        seeds={split: seed},
        max_index=max_index,
    )
    return manifest["splits"][split]


def load_split(root: Path, split: str, verify: bool = True):
    """All rows of a split as a pandas DataFrame (checksums checked), plus the manifest."""
    import pandas as pd

    root = Path(root)
    manifest = read_manifest(root)
    if split not in manifest["splits"]:
        raise ValueError(f"{root} has no split {split!r}; it has {sorted(manifest['splits'])}")
    frames = [read_shard(root, sh, verify).to_pandas() for sh in manifest["splits"][split]["shards"]]
    return pd.concat(frames, ignore_index=True), manifest


def fingerprint(root: Path, split: str) -> str:
    """A hash of a split's shard checksums: what a model was trained on."""
    shards = read_manifest(root)["splits"][split]["shards"]
    return hashlib.sha256("".join(s["sha256"] for s in shards).encode()).hexdigest()[:16]


def require_system(root: Path, system: System) -> dict:
    """The manifest of the dataset at ``root``; raises ValueError when there is none or it
    holds another system's problems."""
    manifest = read_manifest(root)
    name = manifest.get("system")
    if name != system.name:
        fix = f"pass --system {name}" if name else "its manifest names no system: generate it with this one"
        raise ValueError(f"{root} is not a {system.name} dataset: {fix}")
    return manifest


def system_of(manifest: dict) -> System:
    """The system a dataset was made with."""
    return get_system(manifest["system"], **_config_args(manifest["config"]))


def _config_args(config: dict) -> dict:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in config.items()}


@dataclass
class Problems:
    """The optimal rows of a split as arrays: θ per parameter, features, y*, z*, J*."""

    theta: dict[str, np.ndarray]
    features: np.ndarray
    y: np.ndarray
    z: np.ndarray
    cost: np.ndarray
    index: np.ndarray
    solve_time: np.ndarray

    def __len__(self) -> int:
        return len(self.cost)

    def theta_at(self, i: int) -> dict[str, np.ndarray]:
        return {k: v[i] for k, v in self.theta.items()}

    def subset(self, idx) -> Problems:
        return Problems(
            {k: v[idx] for k, v in self.theta.items()},
            self.features[idx],
            self.y[idx],
            self.z[idx],
            self.cost[idx],
            self.index[idx],
            self.solve_time[idx],
        )


def load_problems(root: Path, split: str, system: System | None = None) -> tuple[Problems, System]:
    """The certified-optimal problems of a split (what training and evaluation use)."""
    df, manifest = load_split(root, split)
    system = system or system_of(manifest)
    df = df[df["status"] == "optimal"].reset_index(drop=True)
    theta = {
        p.name: np.stack(df[f"theta_{p.name}"].to_numpy()).reshape(len(df), *p.shape) for p in system.params
    }
    thetas = [{k: v[i] for k, v in theta.items()} for i in range(len(df))]
    feats = np.stack([system.features(t) for t in thetas]) if len(df) else np.zeros((0, system.n_features))
    return (
        Problems(
            theta,
            feats,
            np.stack(df["y"].to_numpy()).astype(np.int8)
            if len(df)
            else np.zeros((0, system.form.n_y), np.int8),
            np.stack(df["z"].to_numpy()) if len(df) else np.zeros((0, system.form.n_z)),
            df["cost"].to_numpy(float),
            df["index"].to_numpy(int),
            df["solve_time"].to_numpy(float),
        ),
        system,
    )


def _generate_arguments(g) -> None:
    g.add_argument("--split", required=True, help="the split's name (train, test, ...)")
    g.add_argument("--n", type=int, required=True, help="certified-optimal problems wanted")
    g.add_argument("--seed", type=int, required=True, help="the split's problem stream")
    g.add_argument("--shard-size", type=int, default=1000, help="problems per shard (default 1000)")
    ex = g.add_mutually_exclusive_group()
    ex.add_argument("--workers", type=int, default=1, help="solver processes (default 1)")
    ex.add_argument("--scheduler", default=None, help="dask scheduler address, e.g. tcp://host:8786")
    g.add_argument("--no-progress", action="store_true")


def _generate(system: System, args) -> int:
    if args.n < 1 or args.shard_size < 1 or args.seed < 0 or args.workers < 1:
        raise ValueError("--n, --shard-size and --workers must be >= 1, --seed >= 0")
    generate(
        system,
        args.out or Path("data") / system.name,
        args.split,
        args.n,
        args.seed,
        args.shard_size,
        progress=not args.no_progress,
        workers=args.workers,
        scheduler=args.scheduler,
    )
    return 0


#: ``python -m coco_core generate --system NAME`` for a system without its own
GENERATE = Command(
    _generate_arguments, _generate, "the θ-row dataset, one split a run (--out default data/<system>)"
)
