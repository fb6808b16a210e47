"""Loading: a split's feasible problems as arrays, every shard checked against its manifest
checksum."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa

from coco_core.status import OPTIMAL
from coco_core.store.store import read_manifest, read_shard
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.data.profiles import SPLITS
from coco_core.systems.free_flyer.problem import Scene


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
        t = read_shard(root, e, verify)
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
        raise ValueError(f"{root}: generation has not finished; rerun `python -m coco_core generate`")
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
