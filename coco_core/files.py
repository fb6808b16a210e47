"""File helpers every store shares: atomic writes, and the sha256 that manifests and checkpoint
sidecars record."""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import warnings
from pathlib import Path


def write_atomic(path: str | Path, write) -> None:
    """``write(tmp)``, fsync, then rename over ``path``: a reader sees the old file or the new."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_text_atomic(path: str | Path, text: str) -> None:
    write_atomic(path, lambda tmp: tmp.write_text(text))


def read_jsonl(path: str | Path, key: str) -> dict:
    """The complete lines of an append-only JSON-lines journal, by their ``key`` field (a later
    line wins); a torn last line, from a run killed mid-write, is dropped."""
    out = {}
    if Path(path).exists():
        for line in Path(path).read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            out[rec[key]] = rec
    return out


def sha256_file(path: str | Path) -> str:
    """The hex sha256 of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def sha256_path(path: str | Path) -> Path:
    """The checksum sidecar of a checkpoint: ``<file>.sha256``, in ``sha256sum`` format."""
    path = Path(path)
    return path.with_name(path.name + ".sha256")


def write_sha256(path: str | Path) -> Path:
    """Write (atomically) the sidecar ``<path>.sha256`` of an existing checkpoint."""
    path, side = Path(path), sha256_path(path)
    write_text_atomic(side, f"{sha256_file(path)}  {path.name}\n")
    return side


def check_sha256(path: str | Path) -> None:
    """Raise if the checkpoint does not match its sidecar; warn if it has none."""
    path, side = Path(path), sha256_path(path)
    if not side.exists():
        warnings.warn(
            f"{path} has no {side.name}: its integrity cannot be checked "
            f"(write one with `make checksums` once you trust the file)",
            stacklevel=3,
        )
        return
    parts = side.read_text().split()
    want = parts[0].lower() if parts else ""
    if len(want) != 64 or any(c not in "0123456789abcdef" for c in want):
        raise ValueError(f"{side}: not a sha256 sidecar (expected '<64 hex digits>  {path.name}')")
    got = sha256_file(path)
    if got != want:
        raise ValueError(
            f"{path}: sha256 {got} does not match {side.name} ({want}); the checkpoint is corrupt "
            "or was replaced: restore it (git checkout / retrain), or if you trust it, rewrite the "
            "sidecar with `make checksums`"
        )


def acquire_writer_lock(root: str | Path):
    """An exclusive flock on ``<root>/.lock`` (holding this process's pid), for the one run
    writing a dataset: two writers on one folder would interleave shards and manifest. Returns
    the open file (the lock is held until :func:`release_writer_lock` or the process's end);
    RuntimeError, saying who holds it, when another run does."""
    path = Path(root) / ".lock"
    f = open(path, "a+")  # noqa: SIM115 - held open while writing
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        holder = f.read().strip() or "unknown"
        f.close()
        raise RuntimeError(
            f"{root} is being written by another `generate` run (pid {holder}, lock {path}); "
            "wait for it to finish (it resumes where it stands) or pass another --out"
        ) from None
    f.seek(0)
    f.truncate()
    f.write(f"{os.getpid()}\n")
    f.flush()
    return f


def release_writer_lock(f) -> None:
    fcntl.flock(f.fileno(), fcntl.LOCK_UN)
    f.close()
