"""The files of one dataset directory: the row schema, the journal, the shards and the
manifest, each written atomically."""

from __future__ import annotations

import json
import os
from collections import Counter
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from coco_core import __version__
from coco_core.files import acquire_writer_lock, release_writer_lock
from coco_core.files import sha256_file as _sha256
from coco_core.systems.free_flyer.data.profiles import SPLITS, Profile
from coco_core.systems.free_flyer.problem import Scene
from coco_core.systems.free_flyer.solution import ERROR, SOLUTION_STATUSES, Solution

TIMING_COLUMNS = ("solve_time", "build_time")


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
        """An exclusive flock on ``<root>/.lock``, held until :meth:`close` (or the process's
        end): see :func:`coco_core.files.acquire_writer_lock`."""
        return acquire_writer_lock(self.root)

    def _release_lock(self) -> None:
        if self._lock is not None:
            release_writer_lock(self._lock)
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
            "counts": {s: counts.get(s, 0) for s in SOLUTION_STATUSES},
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
            totals[split] = {s: c.get(s, 0) for s in SOLUTION_STATUSES}
        self.manifest["counts"] = totals
        text = json.dumps(self.manifest, indent=1, sort_keys=False)
        _write_atomic(self.root / "manifest.json", lambda p: p.write_text(text))

    def close(self) -> None:
        for f in self._journals.values():
            f.close()
        self._journals.clear()
        self._release_lock()
