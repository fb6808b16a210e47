"""Datasets for any registered system: parquet shards plus a manifest, resumable.

``python -m coco_core.generic.dataset generate --system cartpole --out data/cartpole
--split test --n 10000 --seed 2`` walks problem indices 0, 1, 2, ... of the stream ``seed``
(θ_i = ``system.sample(seed, i)``), solves each with SCIP (after the convex relaxation, whose
infeasibility proves the MICP infeasible in a millisecond), and stops once ``n`` problems
have a certified optimum. Every index is recorded, infeasible ones too, so the share of
feasible draws is part of the data.

Layout: ``<out>/manifest.json`` (system, config, solver settings, per split its seed, target,
shards with sha256 and counts, ``complete``); ``<out>/<split>-<k>.parquet`` holds indices
``[k S, (k + 1) S)``; ``<split>-<k>.journal.jsonl`` the rows of the shard in progress, one
line each, flushed as solved. An interrupted run resumes from the journal; a rerun with the
same arguments on a complete split does nothing, a larger ``--n`` extends it. A run with
another system, config, seed or solver settings is refused.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from coco_core.files import sha256_file as _sha256
from coco_core.files import writer_lock
from coco_core.generic.micp import OBJECTIVE_FORM, MicpResult, solve_micp
from coco_core.generic.pinned import Relaxation
from coco_core.solvers import ScipSettings
from coco_core.systems import System, get_system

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
    r: MicpResult = solve_micp(system, theta, settings)
    point = r.z is not None and r.status == "optimal"
    if point:
        verdict = system.verify(theta, r.z, r.y)
        if not verdict.ok:  # never trust a solver's status alone
            r = MicpResult("error", info={"error": f"SCIP's optimum failed the verifier: {verdict.reason}"})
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
        "error": r.info.get("error"),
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


@dataclass
class Split:
    name: str
    seed: int
    target: int


class Store:
    """One dataset directory (see the module docstring)."""

    def __init__(self, root: Path, system: System, settings: ScipSettings, shard_size: int):
        self.root, self.system, self.settings, self.shard_size = Path(root), system, settings, shard_size
        self.root.mkdir(parents=True, exist_ok=True)
        self.path = self.root / "manifest.json"
        header = {
            "system": system.name,
            "config": system.config_dict(),
            "solver": {
                "name": "SCIP",
                "settings": settings.to_dict(),
                "prefilter": "convex relaxation (Clarabel)",
                "objective": OBJECTIVE_FORM,
            },
            "shard_size": shard_size,
        }
        if self.path.exists():
            self.manifest = json.loads(self.path.read_text())
            for k, v in header.items():
                if self.manifest.get(k) != json.loads(json.dumps(v)):
                    raise ValueError(
                        f"{self.root} holds a dataset with another {k} ({self.manifest.get(k)!r}); "
                        "use another --out or the same arguments"
                    )
        else:
            self.manifest = {**header, "splits": {}}

    def save(self) -> None:
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.manifest, indent=1))
        os.replace(tmp, self.path)

    def split(self, s: Split) -> dict:
        d = self.manifest["splits"].setdefault(s.name, {"seed": s.seed, "target": s.target, "shards": []})
        if d["seed"] != s.seed:
            raise ValueError(f"split {s.name} was drawn with seed {d['seed']}, not {s.seed}")
        if s.target != d["target"]:
            d["target"] = s.target
            d["complete"] = False
        return d

    def journal(self, name: str, k: int) -> Path:
        return self.root / f"{name}-{k:04d}.journal.jsonl"

    def read_journal(self, name: str, k: int) -> dict[int, dict]:
        rows = {}
        p = self.journal(name, k)
        if p.exists():
            for line in p.read_text().splitlines():
                try:
                    r = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a line cut by a kill
                rows[r["index"]] = r
        return rows

    def write_shard(self, name: str, k: int, rows: list[dict]) -> dict:
        sch = schema(self.system)
        table = pa.table({f.name: [r.get(f.name) for r in rows] for f in sch}, schema=sch)
        path = self.root / f"{name}-{k:04d}.parquet"
        tmp = path.with_suffix(".tmp")
        pq.write_table(table, tmp, compression="zstd")
        os.replace(tmp, path)
        counts = {}
        for r in rows:
            counts[r["status"]] = counts.get(r["status"], 0) + 1
        return {
            "file": path.name,
            "first": k * self.shard_size,
            "n": len(rows),
            "sha256": _sha256(path),
            "counts": counts,
        }


_WORKER: tuple | None = None


def _init_worker(system: System, seed: int, settings: ScipSettings) -> None:
    global _WORKER
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1)  # numpy is loaded by now: the variable alone would come too late
    _WORKER = (system, Relaxation(system), seed, settings)


def _solve_in_worker(index: int) -> dict:
    system, relax, seed, settings = _WORKER
    return solve_row(system, relax, seed, index, settings)


class _DaskPool:
    """A dask.distributed cluster behind the two calls :func:`_solved` makes of a pool."""

    def __init__(self, address: str, system: System, seed: int, settings: ScipSettings):
        try:
            from distributed import Client
        except ImportError:  # pragma: no cover - distributed is in the lock
            raise ValueError("scheduler= needs the distributed package (dask.distributed)") from None
        self.client = Client(address)
        self.args = (system, seed, settings)

    def submit(self, _fn, index: int):
        return self.client.submit(_solve_remote, *self.args, index, pure=False)

    @staticmethod
    def wait(pending):
        from distributed import wait as dask_wait

        done = dask_wait(list(pending), return_when="FIRST_COMPLETED").done
        return done, None

    def shutdown(self, wait: bool = False, cancel_futures: bool = True) -> None:
        self.client.close()


def _solve_remote(system: System, seed: int, settings: ScipSettings, index: int) -> dict:
    return solve_row(system, Relaxation(system), seed, index, settings)


def _solved(
    system, relax, seed, settings, indices: list[int], pool, workers: int
) -> Iterator[tuple[int, dict]]:
    """(index, row) for every index: in order in this process, or as they finish in ``pool``
    (at most 4 per worker in flight; the rest is cancelled when the caller stops early)."""
    if pool is None:
        for i in indices:
            yield i, solve_row(system, relax, seed, i, settings)
        return
    todo, pending = iter(indices), {}
    window = 4 * workers
    waiter = getattr(pool, "wait", None) or (lambda fs: wait(fs, return_when=FIRST_COMPLETED))
    try:
        while True:
            while len(pending) < window:
                i = next(todo, None)
                if i is None:
                    break
                pending[pool.submit(_solve_in_worker, i)] = i
            if not pending:
                return
            done, _ = waiter(pending)
            for fut in done:
                yield pending.pop(fut), fut.result()
    finally:
        for fut in pending:
            fut.cancel()


def _advance(rows: dict, nxt: int, end: int, have: int, n: int) -> tuple[int, int, int | None]:
    """Walk the contiguous solved prefix from ``nxt``, counting optima into ``have``; the cut is
    the index where the count reaches ``n`` (the shard ends there), None before."""
    while nxt < end and nxt in rows:
        have += rows[nxt]["status"] == "optimal"
        nxt += 1
        if have >= n:
            return nxt, have, nxt - 1
    return nxt, have, None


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
    """Solve problems of ``split`` until ``n`` have a certified optimum (or ``max_index``).

    With ``workers > 1`` the problems are solved in that many processes; the dataset is the
    same (a shard ends at the first index where the count of optima reaches ``n``, whatever
    finished beyond it), for solves well inside SCIP's wall-clock time limit. A worker that
    dies stops the run with an error; the journal keeps every row that was solved, and a rerun
    resumes. ``scheduler``: the address of a dask.distributed scheduler whose workers solve
    instead (4 x ``workers`` problems in flight)."""
    if workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    Path(out).mkdir(parents=True, exist_ok=True)
    with writer_lock(out):  # one writer per dataset folder
        return _generate(system, out, split, n, seed, shard_size, settings, progress, max_index, workers, scheduler)


def _generate(system, out, split, n, seed, shard_size, settings, progress, max_index, workers, scheduler) -> dict:
    store = Store(out, system, settings, shard_size)
    before = json.dumps(store.manifest, sort_keys=True)
    d = store.split(Split(split, seed, n))
    relax = Relaxation(system)
    optimal = sum(sh["counts"].get("optimal", 0) for sh in d["shards"])
    k = len(d["shards"])
    t0, last, solved = time.monotonic(), 0.0, 0
    pool = (
        _DaskPool(scheduler, system, seed, settings)
        if scheduler is not None
        else None
        if workers == 1
        else ProcessPoolExecutor(
            workers,
            mp_context=mp.get_context("spawn"),
            initializer=_init_worker,
            initargs=(system, seed, settings),
        )
    )
    try:
        while optimal < n and (max_index is None or k * shard_size < max_index):
            rows = store.read_journal(split, k)
            jpath = store.journal(split, k)
            first, end = k * shard_size, (k + 1) * shard_size
            if max_index is not None:
                end = min(end, max_index)  # the last shard stops at max_index
            nxt, have, cut = _advance(rows, first, end, optimal, n)
            with open(jpath, "a") as journal:
                todo = [] if cut is not None else [i for i in range(first, end) if i not in rows]
                stream = _solved(system, relax, seed, settings, todo, pool, workers)
                try:
                    for i, r in stream:
                        if cut is not None and i > cut:
                            continue
                        rows[i] = r
                        journal.write(json.dumps(r) + "\n")
                        journal.flush()
                        solved += 1
                        nxt, have, cut = _advance(rows, nxt, end, have, n)
                        if cut is not None:
                            break  # every index up to the cut is in: the shard is written short
                        now = time.monotonic()
                        if progress and now - last > 30:
                            last = now
                            print(
                                f"[{split}] index {nxt}: {have}/{n} optimal, "
                                f"{solved / (now - t0):.1f} problems/s, {(now - t0) / 60:.1f} min",
                                file=sys.stderr,
                                flush=True,
                            )
                finally:
                    stream.close()
            ordered = [rows[i] for i in sorted(rows) if cut is None or i <= cut]
            d["shards"].append(store.write_shard(split, k, ordered))
            optimal += d["shards"][-1]["counts"].get("optimal", 0)
            store.save()
            jpath.unlink()
            k += 1
    finally:
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)
    d["complete"] = optimal >= n
    d["n_optimal"] = optimal
    if json.dumps(store.manifest, sort_keys=True) != before:  # a no-op run leaves the file (and make) alone
        store.save()
    if progress:
        print(
            f"[{split}] {optimal} optimal problems in {sum(s['n'] for s in d['shards'])} draws",
            file=sys.stderr,
        )
    return d


def load_split(root: Path, split: str, verify: bool = True):
    """All rows of a split as a pandas DataFrame (checksums checked), plus the manifest."""
    import pandas as pd

    root = Path(root)
    manifest = read_manifest(root)
    if split not in manifest["splits"]:
        raise ValueError(f"{root} has no split {split!r}; it has {sorted(manifest['splits'])}")
    frames = []
    for sh in manifest["splits"][split]["shards"]:
        path = root / sh["file"]
        if verify and _sha256(path) != sh["sha256"]:
            raise ValueError(f"{path} does not match its sha256 in the manifest: regenerate it")
        frames.append(pq.read_table(path).to_pandas())
    return pd.concat(frames, ignore_index=True), manifest


def read_manifest(root: Path) -> dict:
    path = Path(root) / "manifest.json"
    if not path.is_file():
        raise ValueError(f"{root} has no manifest.json: generate the dataset first")
    return json.loads(path.read_text())


def fingerprint(root: Path, split: str) -> str:
    """A hash of a split's shard checksums: what a model was trained on."""
    shards = read_manifest(root)["splits"][split]["shards"]
    return hashlib.sha256("".join(s["sha256"] for s in shards).encode()).hexdigest()[:16]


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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m coco_core.generic.dataset", description=__doc__.split("\n")[0]
    )
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="solve problems of one split until n are optimal")
    g.add_argument("--system", required=True)
    g.add_argument("--out", type=Path, required=True)
    g.add_argument("--split", required=True)
    g.add_argument("--n", type=int, required=True, help="certified-optimal problems wanted")
    g.add_argument("--seed", type=int, required=True)
    g.add_argument("--shard-size", type=int, default=1000)
    g.add_argument("--workers", type=int, default=1, help="solver processes (default 1)")
    g.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    if args.n < 1 or args.shard_size < 1 or args.seed < 0:
        print("error: --n and --shard-size must be >= 1, --seed >= 0", file=sys.stderr)
        return 2
    try:
        system = get_system(args.system)
        generate(
            system,
            args.out,
            args.split,
            args.n,
            args.seed,
            args.shard_size,
            progress=not args.no_progress,
            workers=args.workers,
        )
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
