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

import importlib

#: name -> the submodule that holds it; loaded on first use, so that a solver process (which
#: unpickles the row codec) does not import pandas and the loaders
_WHERE = {
    "audit": "cli",
    **dict.fromkeys(("Dataset", "concat_datasets", "fingerprint", "load_dataset", "load_rows"), "load"),
    "read_manifest": "load",
    **dict.fromkeys(("PROFILES", "SPLITS", "Profile", "make_profile"), "profiles"),
    **dict.fromkeys(("SCHEMA", "TIMING_COLUMNS", "FreeFlyerRows", "generate", "solver_info"), "rows"),
}

__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_WHERE})
