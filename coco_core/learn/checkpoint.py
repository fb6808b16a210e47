"""Predictor checkpoints: one file per trained predictor and its sha256 sidecar.

A checkpoint is a plain dict (tensors, lists, numbers, strings: ``torch.load(weights_only=True)``
reads it) with ``format``/``format_version`` and a ``kind`` string. The class that loads a kind is
the one registered for ("pt", kind) in the registry of :mod:`coco_core.learn.protocols`
(:func:`~coco_core.learn.protocols.register`), so moving a class to another module never breaks
a checkpoint. System-independent: the kind's class rebuilds itself
(``cls.restore(ckpt, config, source)``).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from coco_core.files import check_sha256, write_atomic, write_sha256
from coco_core.learn.protocols import kind_class

FORMAT = "coco-predictor"
FORMAT_VERSION = 1
#: the registry's name for this file format
STORAGE = "pt"


def _plain(obj):
    """numpy scalars/arrays -> Python numbers/tensors, recursively (for ``weights_only`` loads)."""
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_plain(v) for v in obj)
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(obj))
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def save_atomic(obj: dict, path: str | Path) -> None:
    """torch.save to a temporary file, fsync, then rename over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, lambda tmp: torch.save(obj, tmp))


def config_differences(a: Any, b: Any, ignore: tuple[str, ...] = ()) -> list[str]:
    """Fields where two configs (dataclasses with ``to_dict``) differ, as 'name: a != b'."""
    da, db = a.to_dict(), b.to_dict()
    return [f"{k}: {da[k]!r} != {db[k]!r}" for k in da if k not in ignore and da[k] != db[k]]


def read_checkpoint(path: str | Path) -> dict:
    """The checkpoint dict, checked against its sha256 sidecar (see :func:`check_sha256`: a
    mismatch is an error, a missing sidecar a warning) and for format."""
    check_sha256(path)
    try:
        ckpt = torch.load(Path(path), map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as exc:  # unpickling, zip and torch errors alike: the file is unreadable
        raise ValueError(f"{path}: not a readable checkpoint ({exc})") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise ValueError(f"{path}: not a coco predictor checkpoint")
    if ckpt.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: checkpoint format {ckpt.get('format_version')}, expected {FORMAT_VERSION}")
    try:
        kind_class(STORAGE, ckpt.get("kind"))
    except KeyError as exc:
        raise ValueError(f"{path}: {exc.args[0]}") from None
    return ckpt


def from_checkpoint(ckpt: dict, config: Any = None, source: str = "checkpoint") -> Any:
    """Rebuild a predictor; refuses another problem config than ``config`` (when given).

    Predictors that take any number of obstacles (CocoCNN) accept a config that differs only
    in ``n_obstacles``. The kind's registered class does the work (``restore``).
    """
    return kind_class(STORAGE, ckpt["kind"]).restore(ckpt, config, source)


def load_predictor(path: str | Path, config: Any = None) -> Any:
    """Any predictor from its checkpoint file (see :func:`from_checkpoint`)."""
    return from_checkpoint(read_checkpoint(path), config, str(path))


def main(argv: list[str] | None = None) -> int:
    """``python -m coco_core.learn.checkpoint checksum FILE...``: write each checkpoint's sha256 sidecar."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m coco_core.learn.checkpoint")
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("checksum", help="write <file>.sha256 next to each checkpoint")
    c.add_argument("files", type=Path, nargs="+")
    args = ap.parse_args(argv)
    for path in args.files:
        if not path.is_file():
            print(f"error: {path} is not a file", file=sys.stderr)
            return 2
        print(write_sha256(path))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
