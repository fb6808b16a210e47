"""The files of one dataset directory: the writer lock, the journal, the shards and the manifest,
each written atomically, in one of two manifest layouts.

- ``"profiles"``: every split of a named profile in one manifest, shards keyed by name
  (``<split>-<k:05d>.parquet``, journals in ``.journal/``), totals per split; the dataset is
  complete when every split is.
- ``"splits"``: splits added one at a time, each with its own seed and target that a later run
  may raise (``<split>-<k:04d>.parquet``, journals beside them as ``.journal.jsonl``); the
  shard that reaches the target ends at the row that reaches it.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from coco_core.files import (
    acquire_writer_lock,
    read_jsonl,
    release_writer_lock,
    sha256_file,
    write_atomic,
    write_text_atomic,
)
from coco_core.status import SOLUTION_STATUSES
from coco_core.store.codec import RowCodec


class DatasetMissing(FileNotFoundError, ValueError):
    """A folder without a manifest: no dataset has been generated there."""


def read_manifest(root: Path) -> dict:
    path = Path(root) / "manifest.json"
    if not path.is_file():
        raise DatasetMissing(
            f"{path} not found: generate the dataset first (see the README's `make` targets)"
        )
    return json.loads(path.read_text())


def read_shard(root: Path, entry: dict, verify: bool = True) -> pa.Table:
    """One shard of a manifest, checked against its sha256."""
    path = Path(root) / entry["file"]
    if not path.exists():
        raise FileNotFoundError(f"{path}: shard listed in the manifest is missing")
    if verify and sha256_file(path) != entry["sha256"]:
        raise ValueError(
            f"{path}: sha256 does not match the manifest; the shard is corrupt or edited: regenerate it"
        )
    return pq.read_table(path)


def _same_field(key: str, stored, value) -> bool:
    """Whether a manifest's header field equals the requested one (SCIP's version may differ
    between machines)."""
    if key == "solver":
        value = {k: v for k, v in value.items() if k != "version"}
        stored = {k: v for k, v in (stored or {}).items() if k != "version"}
    return json.dumps(stored, sort_keys=True) == json.dumps(value, sort_keys=True)


class SourceRows:
    """The rows of the dataset at ``root``, a dataset of the same problems as ``codec``'s: the
    header fields the codec's rows depend on (``codec.row_keys``) must be equal. Shards are
    read (and checked against their sha256) as their rows are asked for; nothing is written."""

    def __init__(self, codec: RowCodec, root: Path):
        if not codec.row_keys:
            raise ValueError(f"{type(codec).__name__} declares no row_keys: its datasets cannot lend rows")
        manifest, header = read_manifest(root), codec.header()
        for key in codec.row_keys:
            if not _same_field(key, manifest.get(key), header[key]):
                raise ValueError(
                    f"{root}: its {key!r} ({manifest.get(key)}) is not this dataset's ({header[key]}); "
                    "rows can only come from a dataset of the same problems and solver settings"
                )
        layout = LAYOUTS[codec.layout]
        self.codec, self.root, self._loaded, self.taken = codec, Path(root), {}, 0
        self._spans = {
            split: [(layout.span(e), e) for e in layout.manifest_entries(manifest, split, 1).values()]
            for split in codec.splits
        }

    def get(self, split: str, index: int) -> dict | None:
        """Row ``index`` of ``split``, or None where the dataset has none. The first row taken
        from each shard is checked to hold the problem its index draws (``codec.check_row``:
        drawing every problem again could cost as much as solving it)."""
        for (first, n), entry in self._spans[split]:
            if first <= index < first + n:
                key = (split, first)
                if key not in self._loaded:
                    rows = {r["index"]: r for r in read_shard(self.root, entry).to_pylist()}
                    self._loaded[key] = rows
                    if index in rows:
                        self.codec.check_row(split, index, rows[index])
                return self._loaded[key].get(index)
        return None

    def take(self, split: str, indices, have: dict) -> dict[int, dict]:
        """The rows of ``indices`` this dataset has, except those in ``have``."""
        out = {i: r for i in indices if i not in have and (r := self.get(split, i)) is not None}
        self.taken += len(out)
        return out


class Store:
    """One dataset directory, held by this process (its lock) until :meth:`close`.

    A layout (subclass) defines its manifest: ``_new_manifest``, ``manifest_entries`` (a
    manifest's shards of one split, by shard number), ``span`` (an entry's first index and row
    count), ``_entry`` (a written shard's entry), ``_put`` (record an entry, or with None
    remove it), its file names and the hooks below."""

    #: the shard that reaches a split's target ends at the row that reaches it
    cut: bool = False
    compression_level: int | None = None
    name_format: str
    journal_format: str

    def __init__(self, root: Path, codec: RowCodec):
        self.root, self.codec, self.shard_size = Path(root), codec, codec.shard_size
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock = acquire_writer_lock(self.root)
        try:
            self.header = codec.header()
            path = self.root / "manifest.json"
            if path.exists():
                self.manifest = json.loads(path.read_text())
                self._check_header(path)
            else:
                self.manifest = self._new_manifest()
            self._saved = json.dumps(self.manifest, indent=1) if path.exists() else None
            self.journal_path("x").parent.mkdir(exist_ok=True)
        except BaseException:
            self._release()
            raise
        self._journals: dict = {}
        #: shards whose file no longer matched the manifest's sha256: dropped, to be re-solved
        self.corrupt: list[str] = []

    def _check_header(self, path: Path) -> None:
        for key, value in self.header.items():
            if not _same_field(key, self.manifest.get(key), value):
                raise ValueError(
                    f"{path}: existing dataset has another {key!r} ({self.manifest.get(key)}) than "
                    f"requested ({value}); use another --out directory or delete it"
                )

    def _release(self) -> None:
        if self._lock is not None:
            release_writer_lock(self._lock)
            self._lock = None

    # hooks of a layout, around a split and a run and before every save
    def open_split(self, split: str, target: int, seed: int | None = None) -> None: ...
    def finish_split(self, split: str, complete: bool, n_optimal: int) -> None: ...
    def finish(self) -> None: ...
    def _before_save(self) -> None: ...

    def entries(self, split: str) -> dict[int, dict]:
        """Shard number -> manifest entry, for ``split``."""
        return self.manifest_entries(self.manifest, split, self.shard_size)

    def name(self, split: str, k: int) -> str:
        return self.name_format.format(split=split, k=k)

    def journal_path(self, name: str) -> Path:
        return self.root / self.journal_format.format(name=name)

    def journal_names(self, split: str) -> list[tuple[int, Path]]:
        """(shard number, path) of every journal of ``split`` on disk."""
        paths = self.root.glob(self.journal_format.format(name=f"{split}-*"))
        return [(int(p.name.split(".")[0].rsplit("-", 1)[1]), p) for p in paths]

    # ---- shared
    def shard_indices(self, k: int, max_index: int | None = None) -> range:
        end = (k + 1) * self.shard_size
        return range(k * self.shard_size, end if max_index is None else min(end, max_index))

    def done(self, split: str) -> dict[int, int]:
        """Finished shards of ``split`` whose file is present and matches its sha256, as shard
        number -> optimal rows. A mismatching file is moved aside (``<file>.corrupt``), its
        entry dropped and its name recorded in :attr:`corrupt`, so the shard is solved again."""
        out = {}
        for k, entry in self.entries(split).items():
            path = self.root / entry["file"]
            if not path.exists():
                continue
            if sha256_file(path) != entry["sha256"]:
                os.replace(path, path.with_name(path.name + ".corrupt"))
                self._put(split, k, None)
                self.save()
                self.corrupt.append(self.name(split, k))
                continue
            out[k] = entry["counts"].get("optimal", 0)
        return out

    def journal_rows(self, split: str, k: int) -> dict[int, dict]:
        """Rows already solved for an unfinished shard; a torn last line is ignored."""
        return read_jsonl(self.journal_path(self.name(split, k)), "index")

    def append(self, split: str, k: int, row: dict) -> None:
        name = self.name(split, k)
        f = self._journals.get(name)
        if f is None:
            f = self._journals[name] = open(self.journal_path(name), "a")  # noqa: SIM115 - kept open
        f.write(json.dumps(row) + "\n")
        f.flush()
        os.fsync(f.fileno())

    def _close_journal(self, name: str, remove: bool) -> None:
        f = self._journals.pop(name, None)
        if f is not None:
            f.close()
        if remove:
            self.journal_path(name).unlink(missing_ok=True)

    def write_shard(self, split: str, k: int, rows: list[dict]) -> int:
        """Write shard ``k`` from its rows and record it; returns its optimal rows."""
        name = self.name(split, k)
        rows = sorted(rows, key=lambda r: r["index"])
        path = self.root / f"{name}.parquet"
        schema = self.codec.schema
        table = pa.table({c: [r.get(c) for r in rows] for c in schema.names}, schema=schema)
        level = self.compression_level
        write_atomic(path, lambda p: pq.write_table(table, p, compression="zstd", compression_level=level))
        entry = self._entry(split, k, path, rows)
        self._put(split, k, entry)
        self.save()
        self._close_journal(name, remove=True)
        return entry["counts"].get("optimal", 0)

    def drop_shard(self, split: str, k: int) -> None:
        entry = self.entries(split).get(k)
        if entry:
            self._put(split, k, None)
            (self.root / entry["file"]).unlink(missing_ok=True)
        self._close_journal(self.name(split, k), remove=True)

    def save(self) -> None:
        """Write the manifest, unless nothing changed (a no-op run leaves the file, and make, alone)."""
        self._before_save()
        text = json.dumps(self.manifest, indent=1)
        if text == self._saved:
            return
        write_text_atomic(self.root / "manifest.json", text)
        self._saved = text

    def close(self) -> None:
        for name in list(self._journals):
            self._close_journal(name, remove=False)
        self._release()


class ProfileStore(Store):
    """Every split of a named profile in one manifest (see the module docstring)."""

    compression_level = 9
    name_format, journal_format = "{split}-{k:05d}", ".journal/{name}.jsonl"

    def _new_manifest(self) -> dict:
        return {**self.header, **self.codec.stamp(), "shards": {}, "complete": False}

    @staticmethod
    def manifest_entries(manifest: dict, split: str, shard_size: int) -> dict[int, dict]:
        shards = manifest["shards"].items()
        return {int(name.rsplit("-", 1)[1]): e for name, e in shards if e["split"] == split}

    @staticmethod
    def span(entry: dict) -> tuple[int, int]:
        return entry["first_index"], entry["rows"]

    def _entry(self, split: str, k: int, path: Path, rows: list[dict]) -> dict:
        counts = Counter(r["status"] for r in rows)
        return {
            "file": path.name,
            "split": split,
            "first_index": rows[0]["index"],
            "rows": len(rows),
            "counts": {s: counts.get(s, 0) for s in SOLUTION_STATUSES},
            "sha256": sha256_file(path),
        }

    def _put(self, split: str, k: int, entry: dict | None) -> None:
        if entry is None:
            self.manifest["shards"].pop(self.name(split, k), None)
            self.manifest["complete"] = False
        else:
            self.manifest["shards"][self.name(split, k)] = entry

    def finish(self) -> None:
        self.manifest["complete"] = True
        self.save()

    def _before_save(self) -> None:
        shards = self.manifest["shards"] = dict(sorted(self.manifest["shards"].items()))
        totals: dict = {}
        for split in self.codec.splits:
            c = Counter()
            for e in shards.values():
                if e["split"] == split:
                    c.update(e["counts"])
            totals[split] = {s: c.get(s, 0) for s in SOLUTION_STATUSES}
        self.manifest["counts"] = totals


class SplitStore(Store):
    """Splits added one at a time, each with its seed and a target a later run may raise."""

    cut = True
    name_format, journal_format = "{split}-{k:04d}", "{name}.journal.jsonl"

    def _new_manifest(self) -> dict:
        return {**self.header, "splits": {}}

    def open_split(self, split: str, target: int, seed: int | None = None) -> None:
        d = self.manifest["splits"].setdefault(split, {"seed": seed, "target": target, "shards": []})
        if d["seed"] != seed:
            raise ValueError(f"split {split} was drawn with seed {d['seed']}, not {seed}")
        if target != d["target"]:
            d["target"] = target
            d["complete"] = False

    @staticmethod
    def manifest_entries(manifest: dict, split: str, shard_size: int) -> dict[int, dict]:
        shards = manifest["splits"].get(split, {"shards": []})["shards"]
        return {e["first"] // shard_size: e for e in shards}

    @staticmethod
    def span(entry: dict) -> tuple[int, int]:
        return entry["first"], entry["n"]

    def _entry(self, split: str, k: int, path: Path, rows: list[dict]) -> dict:
        return {
            "file": path.name,
            "first": k * self.shard_size,
            "n": len(rows),
            "sha256": sha256_file(path),
            "counts": dict(Counter(r["status"] for r in rows)),
        }

    def _put(self, split: str, k: int, entry: dict | None) -> None:
        d = self.manifest["splits"][split]
        shards = [e for e in d["shards"] if e["first"] // self.shard_size != k]
        if entry is not None:
            shards.append(entry)
        d["shards"] = sorted(shards, key=lambda e: e["first"])

    def finish_split(self, split: str, complete: bool, n_optimal: int) -> None:
        d = self.manifest["splits"][split]
        d["complete"], d["n_optimal"] = complete, n_optimal
        self.save()


#: manifest layout -> store class (a codec names its layout)
LAYOUTS = {"profiles": ProfileStore, "splits": SplitStore}
