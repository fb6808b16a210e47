"""The free-flyer's datasets of solved MICPs: its row codec, named profiles, loaders and audit,
on the one dataset store (:mod:`coco_core.store`, its ``"profiles"`` layout).

Layout of ``data/<profile>/``::

    manifest.json              config, seeds, solver, counts, sha256 of every shard
    .lock                      held (fcntl.flock) by the one `generate` run writing here
    train-00000.parquet ...    one row per attempted problem, in index order
    test-00000.parquet ...
    .journal/<shard>.jsonl     rows of shards still in progress (append-only, fsync'd)

Problem i of a split is ``sample_scene(i, (seed, split_id))``: it depends on nothing else, so
the dataset is the same whatever the number of workers, the scheduler or interruptions (only
the timing columns differ). A split keeps adding shards, in index order, until the feasible
rows of its shards reach the target; shards past the shortest such prefix are dropped.

By concept: :mod:`.profiles` (what a dataset is), :mod:`.rows` (the row codec and
:func:`generate`), :mod:`.load` (:class:`Dataset` and the checked loaders) and :mod:`.cli`
(``python -m coco_core generate``, ``python -m coco_core.systems.free_flyer.data audit`` and :func:`audit`).
"""

from coco_core.systems.free_flyer.data.cli import audit
from coco_core.systems.free_flyer.data.load import (
    Dataset,
    concat_datasets,
    fingerprint,
    load_dataset,
    load_rows,
    read_manifest,
)
from coco_core.systems.free_flyer.data.profiles import PROFILES, SPLITS, Profile, make_profile
from coco_core.systems.free_flyer.data.rows import (
    SCHEMA,
    TIMING_COLUMNS,
    FreeFlyerRows,
    generate,
    solver_info,
)

__all__ = [
    "PROFILES",
    "SCHEMA",
    "SPLITS",
    "TIMING_COLUMNS",
    "Dataset",
    "FreeFlyerRows",
    "Profile",
    "audit",
    "concat_datasets",
    "fingerprint",
    "generate",
    "load_dataset",
    "load_rows",
    "make_profile",
    "read_manifest",
    "solver_info",
]
