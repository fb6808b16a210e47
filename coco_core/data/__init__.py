"""Datasets of solved MICPs: deterministic, sharded, resumable generation and a checked loader.

Layout of ``data/<profile>/``::

    manifest.json              config, seeds, solver, counts, sha256 of every shard
    .lock                      held (fcntl.flock) by the one `generate` run writing here
    train-00000.parquet ...    one row per attempted problem, in index order
    test-00000.parquet ...
    .journal/<shard>.jsonl     rows of shards still in progress (append-only, fsync'd)

Problem i of a split is ``sample_scene(i, (seed, split_id))``: it depends on nothing else, so
the dataset is the same whatever the number of workers, the scheduler or interruptions (only
the timing columns differ). A split keeps adding shards, in index order, until the feasible
rows of its shards reach the target; shards past the shortest such prefix are dropped, so the
shard set does not depend on how far ahead the workers ran. Solved rows go to the journal the
moment they arrive; a killed run loses only what was in flight.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import fcntl
import hashlib
import json
import multiprocessing as mp
import os
import sys
import time
import warnings
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from multiprocessing.connection import wait
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from coco_core import __version__
from coco_core.solution import ERROR, OPTIMAL, STATUSES, Solution
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.micp import ScipSettings, solve_micp
from coco_core.systems.free_flyer.problem import Scene, Structure
from coco_core.systems.free_flyer.sampler import SamplerConfig, sample_scene

SPLITS = {"train": 0, "test": 1}
TIMING_COLUMNS = ("solve_time", "build_time")


@dataclass(frozen=True)
class Profile:
    """How many feasible problems each split needs, and how they are cut into shards."""

    name: str
    n_train: int
    n_test: int
    shard_size: int
    seed: int = 0
    config: FreeFlyerConfig = field(default_factory=FreeFlyerConfig)
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    scip: ScipSettings = field(default_factory=ScipSettings)

    def target(self, split: str) -> int:
        return self.n_train if split == "train" else self.n_test


PROFILES = {
    "ci": Profile("ci", n_train=1500, n_test=300, shard_size=250),
    "paper": Profile("paper", n_train=90_000, n_test=10_000, shard_size=2_000),
    # the path-safe problem with a terminal rest (the controller's), same scenes as "paper"
    "path": Profile(
        "path",
        n_train=90_000,
        n_test=10_000,
        shard_size=2_000,
        config=FreeFlyerConfig(collision="path", terminal="rest"),
    ),
    # Coverage (issue 13): box sets only from the reference's older generators, half
    # "overlap" (no overlap rejection), half "find_obs" (overlaps, boxes past the table edge);
    # its own seed. Its train split is added to the paper's (a 3:1 mix of paper and coverage
    # problems); its test split is the overlap-heavy test set.
    "cover": Profile(
        "cover",
        n_train=30_000,
        n_test=5_000,
        shard_size=2_000,
        seed=13,
        sampler=SamplerConfig(p_overlap=0.5, p_find_obs=0.5),
    ),
    "path-cover": Profile(
        "path-cover",
        n_train=30_000,
        n_test=5_000,
        shard_size=2_000,
        seed=13,
        config=FreeFlyerConfig(collision="path", terminal="rest"),
        sampler=SamplerConfig(p_overlap=0.5, p_find_obs=0.5),
    ),
    # test sets only, for generalization cells (other horizons or obstacle counts via the CLI)
    "gen": Profile("gen", n_train=0, n_test=1_000, shard_size=500),
}


def make_profile(
    name: str, n: int | None = None, seed: int | None = None, shard_size: int | None = None, **config_changes
) -> Profile:
    """A named profile, optionally with another total size (split 9:1), seed, shard size or config."""
    if name not in PROFILES:
        raise ValueError(f"unknown profile {name!r}; choose from {sorted(PROFILES)}")
    p = PROFILES[name]
    changes: dict = {}
    if n is not None:
        if n < 2:
            raise ValueError(f"--n must be >= 2, got {n}")
        if p.n_train == 0:  # a test-only profile
            changes.update(n_test=n)
        else:
            n_test = max(1, n // 10)
            changes.update(n_train=n - n_test, n_test=n_test)
    if seed is not None:
        changes["seed"] = seed
    if shard_size is not None:
        if shard_size < 1:
            raise ValueError(f"shard_size must be >= 1, got {shard_size}")
        changes["shard_size"] = shard_size
    if config_changes:
        changes["config"] = p.config.replace(**config_changes)
    return dataclasses.replace(p, **changes)


# ---------------------------------------------------------------------------------------------
# One problem: the function every worker, local or on a cluster, runs.


_STRUCTURES: dict = {}


def _scene_of(profile: Profile, split: str, index: int) -> Scene:
    return sample_scene(index, (profile.seed, SPLITS[split]), profile.config, profile.sampler)


def _row(index: int, scene: Scene, sol: Solution | None, error: str | None = None) -> dict:
    """A dataset row: every SCHEMA column, from a scene and its solution (None: not solved)."""
    point = sol is not None and sol.has_point
    row = {
        "index": index,
        "x0": scene.x0.tolist(),
        "xg": scene.xg.tolist(),
        "obstacles": scene.boxes.tolist(),
        "status": ERROR if sol is None else sol.status,
        "cost": float(sol.cost) if point else None,
        "x": sol.x.tolist() if point else None,
        "u": sol.u.tolist() if point else None,
        "y": sol.y.ravel().astype(int).tolist() if point else None,
        "solve_time": float("nan") if sol is None else float(sol.solve_time),
        "build_time": float("nan") if sol is None else float(sol.build_time),
        "nodes": 0 if sol is None else int(sol.nodes),
        "gap": float(sol.gap) if point else None,
        "error": error,
    }
    assert list(row) == SCHEMA.names
    return row


def solve_problem(profile: Profile, split: str, index: int) -> dict:
    """Sample problem ``index`` of ``split`` and solve it; returns a dataset row."""
    cfg = profile.config
    scene = _scene_of(profile, split, index)
    key = (cfg, scene.n_obstacles)
    if key not in _STRUCTURES:
        _STRUCTURES[key] = Structure(cfg, scene.n_obstacles)
    return _row(index, scene, solve_micp(cfg, scene, profile.scip, _STRUCTURES[key]))


def error_row(profile: Profile, split: str, index: int, reason: str) -> dict:
    return _row(index, _scene_of(profile, split, index), None, reason)


SCHEMA = pa.schema(
    [
        ("index", pa.int64()),
        ("x0", pa.list_(pa.float64())),
        ("xg", pa.list_(pa.float64())),
        ("obstacles", pa.list_(pa.list_(pa.float64()))),
        ("status", pa.string()),
        ("cost", pa.float64()),
        ("x", pa.list_(pa.list_(pa.float64()))),
        ("u", pa.list_(pa.list_(pa.float64()))),
        ("y", pa.list_(pa.int8())),
        ("solve_time", pa.float64()),
        ("build_time", pa.float64()),
        ("nodes", pa.int64()),
        ("gap", pa.float64()),
        ("error", pa.string()),
    ]
)


# ---------------------------------------------------------------------------------------------
# Executors: local worker processes, or a dask.distributed cluster. Both yield rows.


def _worker_main(conn, profile: Profile) -> None:
    """Worker loop: receive (split, index), send back the row. Dies with SCIP if SCIP dies."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    while True:
        task = conn.recv()
        if task is None:
            return
        _test_crash_hook(*task)
        conn.send(solve_problem(profile, split=task[0], index=task[1]))


def _test_crash_hook(split: str, index: int) -> None:
    """Tests simulate a SCIP segfault: COCO_TEST_CRASH_AT="train:3,test:0" kills the worker on
    those problems; with COCO_TEST_CRASH_ONCE_DIR set, only on the first attempt of each."""
    crash_at = os.environ.get("COCO_TEST_CRASH_AT")
    if not crash_at or f"{split}:{index}" not in crash_at.split(","):
        return
    once_dir = os.environ.get("COCO_TEST_CRASH_ONCE_DIR")
    if once_dir:
        marker = Path(once_dir) / f"{split}-{index}"
        if marker.exists():
            return
        marker.touch()
    os._exit(139)


class LocalExecutor:
    """K worker processes. A worker that dies is replaced; its problem is retried once, then
    recorded with status ``error``."""

    def __init__(self, profile: Profile, workers: int, prefetch: int = 2):
        if workers < 1:
            raise ValueError(f"--workers must be >= 1, got {workers}")
        self.profile, self.n, self.prefetch = profile, workers, prefetch
        self.ctx = mp.get_context("spawn")

    def _spawn(self):
        parent, child = self.ctx.Pipe()
        proc = self.ctx.Process(target=_worker_main, args=(child, self.profile), daemon=True)
        proc.start()
        child.close()
        return {"proc": proc, "conn": parent, "tasks": []}

    def run(self, tasks: Iterator[tuple[str, int]]) -> Iterator[tuple[str, dict]]:
        workers = [self._spawn() for _ in range(self.n)]
        retry: list[tuple[str, int]] = []
        attempts: Counter = Counter()
        exhausted = False

        def next_task():
            nonlocal exhausted
            if retry:
                return retry.pop()
            if exhausted:
                return None
            try:
                return next(tasks)
            except StopIteration:
                exhausted = True
                return None

        try:
            while True:
                for w in workers:
                    while len(w["tasks"]) < self.prefetch:
                        t = next_task()
                        if t is None:
                            break
                        w["tasks"].append(t)
                        try:
                            w["conn"].send(t)
                        except OSError:
                            # The worker died since its last reply; the receive below sees the
                            # EOF and requeues everything it held, this task included.
                            break
                busy = [w for w in workers if w["tasks"]]
                if not busy:
                    return
                for conn in wait([w["conn"] for w in busy]):
                    w = next(w for w in busy if w["conn"] is conn)
                    try:
                        row = conn.recv()
                    except (EOFError, OSError):
                        culprit, *rest = w["tasks"]
                        attempts[culprit] += 1
                        w["proc"].join(timeout=5)
                        code = w["proc"].exitcode
                        retry.extend(reversed(rest))
                        if attempts[culprit] >= 2:
                            split, index = culprit
                            reason = f"worker died twice (exit code {code})"
                            yield split, error_row(self.profile, split, index, reason)
                        else:
                            retry.append(culprit)
                        workers[workers.index(w)] = self._spawn()
                        continue
                    split, _ = w["tasks"].pop(0)
                    yield split, row
        finally:
            for w in workers:
                with contextlib.suppress(OSError):
                    w["conn"].send(None)
            for w in workers:
                w["proc"].join(timeout=2)
                if w["proc"].is_alive():
                    w["proc"].kill()


def _solve_chunk(profile: Profile, split: str, indices: list[int]) -> list[dict]:
    return [solve_problem(profile, split, i) for i in indices]


class DaskExecutor:
    """The same per-problem function on a dask.distributed cluster, in chunks. A chunk whose
    worker died is retried one problem at a time; a problem that fails again becomes an
    ``error`` row."""

    def __init__(self, profile: Profile, address: str, chunk: int = 25):
        from distributed import Client

        self.profile, self.chunk = profile, chunk
        self.client = Client(address)

    def run(self, tasks: Iterator[tuple[str, int]]) -> Iterator[tuple[str, dict]]:
        from distributed import as_completed

        n_threads = max(1, sum(self.client.nthreads().values()))
        window = 4 * n_threads
        pending = as_completed()
        meta: dict = {}

        def submit(split, indices, single=False):
            fut = self.client.submit(_solve_chunk, self.profile, split, indices, pure=False, retries=0)
            meta[fut.key] = (split, indices, single)
            pending.add(fut)

        def fill():
            while pending.count() < window:
                chunk = []
                for t in tasks:
                    chunk.append(t)
                    if len(chunk) == self.chunk or t[0] != chunk[0][0]:
                        break
                if not chunk:
                    return
                # a chunk never straddles splits
                if chunk[-1][0] != chunk[0][0]:
                    last = chunk.pop()
                    submit(chunk[0][0], [i for _, i in chunk])
                    submit(last[0], [last[1]])
                else:
                    submit(chunk[0][0], [i for _, i in chunk])

        fill()
        while pending.count():
            fut = next(pending)
            split, indices, single = meta.pop(fut.key)
            try:
                rows = fut.result()
            except Exception as exc:  # noqa: BLE001 - KilledWorker and friends
                if single:
                    yield split, error_row(self.profile, split, indices[0], f"dask task failed: {exc!r}")
                else:
                    for i in indices:
                        submit(split, [i], single=True)
                continue
            finally:
                fut.release()
            for row in rows:
                yield split, row
            fill()

    def close(self):
        self.client.close()


# ---------------------------------------------------------------------------------------------
# Storage: journal, shards, manifest.


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _write_atomic(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _rows_to_table(rows: list[dict]) -> pa.Table:
    cols = {name: [r.get(name) for r in rows] for name in SCHEMA.names}
    return pa.table(cols, schema=SCHEMA)


def solver_info(profile: Profile) -> dict:
    import pyscipopt

    return {
        "name": "SCIP",
        "version": str(pyscipopt.Model().version()),
        "pyscipopt": pyscipopt.__version__,
        "settings": profile.scip.to_dict(),
    }


def profile_header(profile: Profile) -> dict:
    """What a dataset is a function of; a resume or a loader refuses anything else."""
    return {
        "profile": profile.name,
        "seed": profile.seed,
        "config": profile.config.to_dict(),
        "sampler": profile.sampler.to_dict(),
        "targets": {s: profile.target(s) for s in SPLITS},
        "shard_size": profile.shard_size,
        "solver": solver_info(profile),
        **({"mix": profile.sampler.mix()} if profile.sampler.p_overlap or profile.sampler.p_find_obs else {}),
    }


class Store:
    """The files of one dataset directory."""

    def __init__(self, root: Path, profile: Profile):
        self.root, self.profile = Path(root), profile
        self.journal_dir = self.root / ".journal"
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock = self._acquire_lock()
        try:
            self.journal_dir.mkdir(exist_ok=True)
            self.header = profile_header(profile)
            self.manifest = self._load_manifest()
        except BaseException:
            self._release_lock()
            raise
        self._journals: dict = {}
        #: shards whose file no longer matched the manifest's sha256: dropped, to be re-solved
        self.corrupt: list[str] = []

    def _acquire_lock(self):
        """An exclusive flock on ``<root>/.lock``: two writers on one folder would interleave
        shards and manifest. Held until :meth:`close` (or the process's end)."""
        path = self.root / ".lock"
        f = open(path, "a+")  # noqa: SIM115 - held open while writing
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "unknown"
            f.close()
            raise RuntimeError(
                f"{self.root} is being written by another `generate` run (pid {holder}, lock {path}); "
                "wait for it to finish (it resumes where it stands) or pass another --out"
            ) from None
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()}\n")
        f.flush()
        return f

    def _release_lock(self) -> None:
        if self._lock is not None:
            fcntl.flock(self._lock.fileno(), fcntl.LOCK_UN)
            self._lock.close()
            self._lock = None

    def _load_manifest(self) -> dict:
        path = self.root / "manifest.json"
        if not path.exists():
            return {**self.header, "package_version": __version__, "shards": {}, "complete": False}
        manifest = json.loads(path.read_text())
        for key, value in self.header.items():
            if key == "solver":
                value = {k: v for k, v in value.items() if k != "version"}
                stored = {k: v for k, v in manifest[key].items() if k != "version"}
            else:
                stored = manifest.get(key)
            if json.dumps(stored, sort_keys=True) != json.dumps(value, sort_keys=True):
                raise ValueError(
                    f"{path}: existing dataset has another {key!r} ({stored}) than requested ({value}); "
                    "use another --out directory or delete it"
                )
        return manifest

    def shard_name(self, split: str, k: int) -> str:
        return f"{split}-{k:05d}"

    def shard_indices(self, k: int) -> range:
        n = self.profile.shard_size
        return range(k * n, (k + 1) * n)

    def done_shard(self, split: str, k: int) -> dict | None:
        """The manifest entry of a finished shard whose file is present and matches its
        sha256. A mismatching file is moved aside (``<file>.corrupt``), its entry dropped and
        its name recorded in :attr:`corrupt`, so the shard is solved again."""
        name = self.shard_name(split, k)
        entry = self.manifest["shards"].get(name)
        if not entry or not (self.root / entry["file"]).exists():
            return None
        path = self.root / entry["file"]
        if _sha256(path) != entry["sha256"]:
            os.replace(path, path.with_name(path.name + ".corrupt"))
            del self.manifest["shards"][name]
            self.manifest["complete"] = False
            self.save_manifest()
            self.corrupt.append(name)
            return None
        return entry

    def journal_rows(self, split: str, k: int) -> dict[int, dict]:
        """Rows already solved for an unfinished shard; a torn last line is ignored."""
        path = self.journal_dir / f"{self.shard_name(split, k)}.jsonl"
        rows: dict[int, dict] = {}
        if path.exists():
            for line in path.read_text().splitlines():
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:
                    continue
                rows[row["index"]] = row
        return rows

    def append(self, split: str, k: int, row: dict) -> None:
        name = self.shard_name(split, k)
        f = self._journals.get(name)
        if f is None:
            f = self._journals[name] = open(self.journal_dir / f"{name}.jsonl", "a")  # noqa: SIM115 - kept open
        f.write(json.dumps(row) + "\n")
        f.flush()
        os.fsync(f.fileno())

    def write_shard(self, split: str, k: int, rows: list[dict]) -> dict:
        name = self.shard_name(split, k)
        rows = sorted(rows, key=lambda r: r["index"])
        path = self.root / f"{name}.parquet"
        table = _rows_to_table(rows)
        _write_atomic(path, lambda p: pq.write_table(table, p, compression="zstd", compression_level=9))
        counts = Counter(r["status"] for r in rows)
        entry = {
            "file": path.name,
            "split": split,
            "first_index": rows[0]["index"],
            "rows": len(rows),
            "counts": {s: counts.get(s, 0) for s in STATUSES},
            "sha256": _sha256(path),
        }
        self.manifest["shards"][name] = entry
        self.save_manifest()
        f = self._journals.pop(name, None)
        if f is not None:
            f.close()
        (self.journal_dir / f"{name}.jsonl").unlink(missing_ok=True)
        return entry

    def drop_shard(self, split: str, k: int) -> None:
        name = self.shard_name(split, k)
        entry = self.manifest["shards"].pop(name, None)
        if entry:
            (self.root / entry["file"]).unlink(missing_ok=True)
        f = self._journals.pop(name, None)
        if f is not None:
            f.close()
        (self.journal_dir / f"{name}.jsonl").unlink(missing_ok=True)

    def save_manifest(self) -> None:
        shards = self.manifest["shards"]
        self.manifest["shards"] = dict(sorted(shards.items()))
        totals: dict = {}
        for split in SPLITS:
            c = Counter()
            for e in shards.values():
                if e["split"] == split:
                    c.update(e["counts"])
            totals[split] = {s: c.get(s, 0) for s in STATUSES}
        self.manifest["counts"] = totals
        text = json.dumps(self.manifest, indent=1, sort_keys=False)
        _write_atomic(self.root / "manifest.json", lambda p: p.write_text(text))

    def close(self) -> None:
        for f in self._journals.values():
            f.close()
        self._journals.clear()
        self._release_lock()


# ---------------------------------------------------------------------------------------------
# Generation.


class _Plan:
    """Feasible counts of completed shards, and which shards to open next."""

    def __init__(self, store: Store):
        self.store = store
        self.feasible: dict[str, dict[int, int]] = {s: {} for s in SPLITS}
        for name, e in list(store.manifest["shards"].items()):  # done_shard may drop one
            k = int(name.rsplit("-", 1)[1])
            if store.done_shard(e["split"], k):
                self.feasible[e["split"]][k] = e["counts"][OPTIMAL]

    def needed(self, split: str) -> int:
        """Length of the shortest prefix of completed shards reaching the target, or -1."""
        if self.store.profile.target(split) <= 0:
            return 0
        total, k = 0, 0
        while k in self.feasible[split]:
            total += self.feasible[split][k]
            k += 1
            if total >= self.store.profile.target(split):
                return k
        return -1

    def to_open(self, split: str) -> list[int]:
        """Unfinished shards, in order, enough to reach the target at the observed feasible rate."""
        size, done = self.store.profile.shard_size, self.feasible[split]
        if len(done) >= 3 and not sum(done.values()):
            raise RuntimeError(
                f"{split}: no feasible problem in the first {len(done) * size}; check the config and sampler"
            )
        rate = max(sum(done.values()) / (len(done) * size), 0.01) if done else 0.9
        missing = self.store.profile.target(split) - sum(done.values())
        n_open = max(1, int(np.ceil(missing / max(rate * size, 1.0))))
        out, k = [], 0
        while len(out) < n_open:
            if k not in done:
                out.append(k)
            k += 1
        return out


def generate(
    profile: Profile,
    out: Path,
    workers: int = 2,
    scheduler: str | None = None,
    progress: bool = True,
) -> dict:
    """Generate (or resume) a dataset; returns the manifest."""
    from coco_core.progress import progress as show

    store = Store(out, profile)
    try:
        plan = _Plan(store)
        for name in store.corrupt:
            print(
                f"{out}: shard {name} does not match its sha256 in the manifest (moved to "
                f"{name}.parquet.corrupt); solving it again",
                file=sys.stderr,
            )
        executor = DaskExecutor(profile, scheduler) if scheduler else LocalExecutor(profile, workers)
    except BaseException:
        store.close()
        raise
    t_start, solved = time.perf_counter(), 0
    try:
        for split in SPLITS:
            target = profile.target(split)
            bar = show(
                total=target,
                desc=f"{profile.name}/{split} feasible",
                unit="prob",
                disable=not progress,
                smoothing=0.05,
            )
            bar.update(min(target, sum(plan.feasible[split].values())))
            while plan.needed(split) < 0:
                shards = {k: store.journal_rows(split, k) for k in plan.to_open(split)}
                left = {k: set(store.shard_indices(k)) - set(rows) for k, rows in shards.items()}
                for k in [k for k, todo in left.items() if not todo]:  # journalled in full before a kill
                    plan.feasible[split][k] = store.write_shard(split, k, list(shards[k].values()))["counts"][
                        OPTIMAL
                    ]
                if plan.needed(split) >= 0:
                    break
                bar.update(sum(r["status"] == OPTIMAL for rows in shards.values() for r in rows.values()))
                tasks = ((split, i) for k in sorted(left) for i in sorted(left[k]))
                for _, row in executor.run(tasks):
                    k = row["index"] // profile.shard_size
                    store.append(split, k, row)
                    shards[k][row["index"]] = row
                    left[k].discard(row["index"])
                    solved += 1
                    bar.update(row["status"] == OPTIMAL and bar.n < target)
                    if not left[k]:
                        entry = store.write_shard(split, k, list(shards[k].values()))
                        plan.feasible[split][k] = entry["counts"][OPTIMAL]
                        if plan.needed(split) >= 0:
                            break
            # Shards past the shortest sufficient prefix go: the shard set is deterministic.
            n_needed = plan.needed(split)
            for name, e in list(store.manifest["shards"].items()):
                if e["split"] == split and int(name.rsplit("-", 1)[1]) >= n_needed:
                    store.drop_shard(split, int(name.rsplit("-", 1)[1]))
            for path in store.journal_dir.glob(f"{split}-*.jsonl"):  # unfinished, or stale after a kill
                k = int(path.stem.rsplit("-", 1)[1])
                if k >= n_needed:
                    store.drop_shard(split, k)
                else:
                    path.unlink()
            bar.close()
        store.manifest["complete"] = True
        store.save_manifest()
    finally:
        if isinstance(executor, DaskExecutor):
            executor.close()
        store.close()
    _summary(store.manifest, solved, time.perf_counter() - t_start, store.corrupt)
    return store.manifest


def _summary(manifest: dict, solved: int, elapsed: float, corrupt: list[str] = ()) -> None:
    print(f"\n{manifest['profile']}: solved {solved} problems this run in {elapsed:.1f} s", file=sys.stderr)
    if corrupt:
        print(f"  re-solved {len(corrupt)} corrupt shard(s): {', '.join(corrupt)}", file=sys.stderr)
    if solved:
        print(f"  {elapsed / solved * 1e3:.2f} ms per problem (wall, all workers)", file=sys.stderr)
    for split, counts in manifest["counts"].items():
        parts = ", ".join(f"{k} {v}" for k, v in counts.items())
        print(f"  {split}: {parts}", file=sys.stderr)


# ---------------------------------------------------------------------------------------------
# Loading.


@dataclass
class Dataset:
    """The feasible rows of one split as arrays, plus the config they were solved under."""

    config: FreeFlyerConfig
    index: np.ndarray  # (n,)
    x0: np.ndarray  # (n, 4)
    xg: np.ndarray  # (n, 4)
    obstacles: np.ndarray  # (n, n_obs, 4)
    cost: np.ndarray  # (n,)
    x: np.ndarray  # (n, steps + 1, 4)
    u: np.ndarray  # (n, steps, 2)
    y: np.ndarray  # (n, n_obs, steps, 4) int8
    solve_time: np.ndarray

    def __len__(self) -> int:
        return len(self.index)

    def scene(self, i: int) -> Scene:
        return Scene(self.x0[i], self.xg[i], self.obstacles[i], self.config)

    def scenes(self) -> Iterable[Scene]:
        return (self.scene(i) for i in range(len(self)))

    def subset(self, idx) -> Dataset:
        idx = np.asarray(idx)
        return Dataset(self.config, *(getattr(self, f)[idx] for f in list(self.__dataclass_fields__)[1:]))


def concat_datasets(parts: list[Dataset]) -> Dataset:
    """One dataset of several solved under one config with one obstacle count (indices keep
    their per-part values; split validation per part first)."""
    if not parts:
        raise ValueError("no datasets to concatenate")
    first = parts[0]
    for d in parts[1:]:
        if d.config != first.config:
            raise ValueError(f"cannot mix datasets solved under {first.config} and {d.config}")
        if d.obstacles.shape[1:] != first.obstacles.shape[1:]:
            raise ValueError(
                f"cannot mix {first.obstacles.shape[1]} and {d.obstacles.shape[1]} obstacles per problem"
            )
    fields = list(Dataset.__dataclass_fields__)[1:]
    return Dataset(first.config, *(np.concatenate([getattr(d, f) for d in parts]) for f in fields))


def read_manifest(root: Path) -> dict:
    path = Path(root) / "manifest.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: generate the dataset first (make data)")
    return json.loads(path.read_text())


def fingerprint(root: Path, split: str = "train") -> str:
    """A short hash of what one split of a dataset holds (its shards' checksums and target)."""
    m = read_manifest(root)
    items = sorted((e["file"], e["sha256"]) for e in m["shards"].values() if e["split"] == split)
    payload = json.dumps(
        {"shards": items, "target": m["targets"][split], "config": m["config"]}, sort_keys=True
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def _shard_tables(root: Path, manifest: dict, split: str | None, verify: bool = True) -> list[pa.Table]:
    """The shards of one split (None: all), each checked against its manifest checksum."""
    tables = []
    for e in manifest["shards"].values():
        if split is not None and e["split"] != split:
            continue
        path = Path(root) / e["file"]
        if not path.exists():
            raise FileNotFoundError(f"{path}: shard listed in the manifest is missing")
        if verify and _sha256(path) != e["sha256"]:
            raise ValueError(f"{path}: sha256 does not match the manifest; the shard is corrupt or edited")
        t = pq.read_table(path)
        tables.append(t.append_column("split", pa.array([e["split"]] * len(t))))
    if not tables:
        raise ValueError(f"{root}: no shards for split {split!r}")
    return tables


def load_rows(root: Path, split: str | None = None, verify: bool = True) -> pd.DataFrame:
    """Every attempted row of a dataset (or of one split), checksums verified."""
    return pa.concat_tables(_shard_tables(root, read_manifest(root), split, verify)).to_pandas()


def _stack(col: pa.ChunkedArray, shape: tuple[int, ...], dtype=float) -> np.ndarray:
    arr = col.combine_chunks()
    while isinstance(arr.type, pa.ListType):
        arr = arr.flatten()
    return arr.to_numpy(zero_copy_only=False).astype(dtype).reshape(shape)


def load_dataset(root: Path, split: str = "train", config: FreeFlyerConfig | None = None) -> Dataset:
    """The first ``target`` feasible problems of a split, as arrays.

    Refuses a dataset whose shards fail their checksum, or that was solved under another
    config than ``config`` (when given).
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {sorted(SPLITS)}, got {split!r}")
    root = Path(root)
    manifest = read_manifest(root)
    stored = FreeFlyerConfig.from_dict(manifest["config"])
    if config is not None and stored != config:
        raise ValueError(f"{root} was solved under config {stored}, not {config}")
    if not manifest.get("complete"):
        raise ValueError(f"{root}: generation has not finished; rerun `python -m coco_core.data generate`")
    t = pa.concat_tables(_shard_tables(root, manifest, split))
    mask = pa.compute.equal(t["status"], OPTIMAL)
    t = t.filter(mask).sort_by("index").slice(0, manifest["targets"][split])
    n = len(t)
    n_obs = len(t["obstacles"][0]) if n else stored.n_obstacles
    steps = stored.n_steps
    return Dataset(
        config=stored,
        index=t["index"].to_numpy(),
        x0=_stack(t["x0"], (n, 4)),
        xg=_stack(t["xg"], (n, 4)),
        obstacles=_stack(t["obstacles"], (n, n_obs, 4)),
        cost=t["cost"].to_numpy(),
        x=_stack(t["x"], (n, steps + 1, 4)),
        u=_stack(t["u"], (n, steps, 2)),
        y=_stack(t["y"], (n, n_obs, steps, 4), np.int8),
        solve_time=t["solve_time"].to_numpy(),
    )


# ---------------------------------------------------------------------------------------------
# Audit.


def audit(root: Path, sample: int = 200, seed: int = 0, progress: bool = True) -> dict:
    """Re-solve a random sample with SCIP's default settings; compare cost and status."""
    from coco_core.progress import progress as show

    manifest = read_manifest(root)
    if not manifest.get("complete"):
        warnings.warn(
            f"{root}: the dataset is unfinished (manifest not complete): auditing only the shards "
            "written so far; run `python -m coco_core.data generate` again to finish it",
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


# ---------------------------------------------------------------------------------------------
# CLI.


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m coco_core.data", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="generate or resume a dataset")
    g.add_argument("--profile", choices=sorted(PROFILES), default="ci")
    g.add_argument("--n", type=int, default=None, help="total feasible problems (split 9:1)")
    g.add_argument("--seed", type=int, default=None)
    g.add_argument("--steps", type=int, default=None, help="horizon (config n_steps)")
    g.add_argument("--obstacles", type=int, default=None, help="boxes per scene")
    g.add_argument("--shard-size", type=int, default=None, help="problems per shard")
    g.add_argument("--out", type=Path, default=None, help="default: data/<profile>")
    ex = g.add_mutually_exclusive_group()
    ex.add_argument("--workers", type=int, default=2)
    ex.add_argument("--scheduler", default=None, help="dask scheduler address, e.g. tcp://host:8786")
    g.add_argument("--no-progress", action="store_true")
    a = sub.add_parser("audit", help="re-solve a sample with SCIP defaults")
    a.add_argument("root", type=Path)
    a.add_argument("--sample", type=int, default=200)
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--out", type=Path, default=None, help="write the report as JSON here")
    args = ap.parse_args(argv)
    if args.cmd == "generate":
        changes = {}
        if args.steps is not None:
            changes["n_steps"] = args.steps
        if args.obstacles is not None:
            changes["n_obstacles"] = args.obstacles
        profile = make_profile(args.profile, args.n, args.seed, args.shard_size, **changes)
        out = args.out or Path("data") / args.profile
        generate(profile, out, workers=args.workers, scheduler=args.scheduler, progress=not args.no_progress)
        return 0
    report = audit(args.root, args.sample, args.seed)
    text = json.dumps(report, indent=1)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
