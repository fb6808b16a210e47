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

By concept: :mod:`.profiles` (what a dataset is), :mod:`.executors` (solving: local worker
processes or dask), :mod:`.store` (the row schema, journal, shards and manifest),
:mod:`.generation`, :mod:`.load` (:class:`Dataset` and the checked loaders), :mod:`.auditing`
and :mod:`.cli` (``python -m coco_core.systems.free_flyer.data generate|audit``). Every name is
re-exported here.
"""

from coco_core.systems.free_flyer.data.auditing import audit
from coco_core.systems.free_flyer.data.cli import main
from coco_core.systems.free_flyer.data.executors import (
    _STRUCTURES,
    DaskExecutor,
    LocalExecutor,
    _scene_of,
    _solve_chunk,
    _test_crash_hook,
    _worker_main,
    error_row,
    solve_problem,
)
from coco_core.systems.free_flyer.data.generation import _Plan, _summary, generate
from coco_core.systems.free_flyer.data.load import (
    Dataset,
    _shard_tables,
    _stack,
    concat_datasets,
    fingerprint,
    load_dataset,
    load_rows,
    read_manifest,
)
from coco_core.systems.free_flyer.data.profiles import PROFILES, SPLITS, Profile, make_profile
from coco_core.systems.free_flyer.data.store import (
    SCHEMA,
    TIMING_COLUMNS,
    Store,
    _row,
    _rows_to_table,
    _sha256,
    _write_atomic,
    profile_header,
    solver_info,
)

__all__ = [
    "PROFILES",
    "SCHEMA",
    "SPLITS",
    "TIMING_COLUMNS",
    "DaskExecutor",
    "Dataset",
    "LocalExecutor",
    "Profile",
    "Store",
    "audit",
    "concat_datasets",
    "error_row",
    "fingerprint",
    "generate",
    "load_dataset",
    "load_rows",
    "main",
    "make_profile",
    "profile_header",
    "read_manifest",
    "solve_problem",
    "solver_info",
    # private names other modules (and tests) import
    "_STRUCTURES",
    "_Plan",
    "_row",
    "_rows_to_table",
    "_scene_of",
    "_sha256",
    "_shard_tables",
    "_solve_chunk",
    "_stack",
    "_summary",
    "_test_crash_hook",
    "_worker_main",
    "_write_atomic",
]
