"""Generation: deterministic, sharded, resumable (see :mod:`coco_core.store`)."""

from __future__ import annotations

import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from coco_core.files import sha256_file
from coco_core.status import OPTIMAL
from coco_core.store.codec import RowCodec
from coco_core.store.executors import DaskExecutor, InlineExecutor, LocalExecutor
from coco_core.store.store import LAYOUTS, SourceRows, Store


def open_store(codec: RowCodec, out: Path) -> Store:
    """The dataset directory ``out`` in the codec's layout, locked for this process."""
    return LAYOUTS[codec.layout](out, codec)


def generate(
    codec: RowCodec,
    out: Path,
    targets: dict[str, int],
    workers: int = 2,
    scheduler: str | None = None,
    in_process: bool = False,
    progress: bool = True,
    seeds: dict[str, int] | None = None,
    max_index: int | None = None,
    rows_from: Path | None = None,
) -> dict:
    """Fill each split of ``targets`` (in order) until its shards hold that many optimal rows,
    or its problems reach ``max_index``; returns the manifest.

    ``workers`` local processes solve (this process alone with ``in_process``), or the workers
    of the dask.distributed scheduler at ``scheduler``. ``seeds``: the seed each split records
    (layouts that keep one per split). ``rows_from``: a dataset of the same problems (another
    size of the same profile, say) whose rows are taken instead of solved where it has them;
    the manifest records it (``rows_from``: its path and its manifest's sha256)."""
    if workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    source = None
    if rows_from is not None:  # checked before the folder is made, locked or written
        if Path(rows_from).resolve() == Path(out).resolve():
            raise ValueError(f"--rows-from {rows_from} is the dataset being generated: name another dataset")
        source = SourceRows(codec, Path(rows_from))
        sha = sha256_file(Path(rows_from) / "manifest.json")
    store = open_store(codec, out)
    try:
        if scheduler:
            executor = DaskExecutor(codec, scheduler)
        else:
            executor = InlineExecutor(codec) if in_process else LocalExecutor(codec, workers)
    except BaseException:
        store.close()
        raise
    if source is not None:
        store.manifest["rows_from"] = {"dataset": str(rows_from), "manifest_sha256": sha}
    t_start, solved = time.perf_counter(), 0
    try:
        for split, target in targets.items():
            store.open_split(split, target, (seeds or {}).get(split))
            solved += _fill(store, executor, split, target, max_index, progress, source)
        store.finish()
    finally:
        executor.close()
        store.close()
    if progress or store.corrupt:
        _summary(store, targets, solved, time.perf_counter() - t_start, 0 if source is None else source.taken)
    return store.manifest


def _needed(done: dict[int, int], target: int) -> int:
    """Length of the shortest prefix of finished shards reaching the target, or -1."""
    if target <= 0:
        return 0
    total, k = 0, 0
    while k in done:
        total += done[k]
        k += 1
        if total >= target:
            return k
    return -1


def _to_open(done: dict[int, int], target: int, size: int, split: str, max_index: int | None) -> list[int]:
    """Unfinished shards, in order, enough to reach the target at the observed optimal rate
    (none left below ``max_index``: empty)."""
    if len(done) >= 3 and not sum(done.values()):
        raise RuntimeError(
            f"{split}: no feasible problem in the first {len(done) * size}; check the config and sampler"
        )
    rate = max(sum(done.values()) / (len(done) * size), 0.01) if done else 0.9
    n_open = max(1, int(np.ceil((target - sum(done.values())) / max(rate * size, 1.0))))
    out, k = [], 0
    while len(out) < n_open and (max_index is None or k * size < max_index):
        if k not in done:
            out.append(k)
        k += 1
    return out


def _fill(
    store: Store,
    executor,
    split: str,
    target: int,
    max_index: int | None,
    progress: bool,
    source: SourceRows | None = None,
) -> int:
    """Solve shards of one split until it is done (taking the rows ``source`` has instead of
    solving them); returns the problems solved."""
    from coco_core.progress import progress as show

    seen = len(store.corrupt)
    done = store.done(split)
    for name in store.corrupt[seen:]:
        print(
            f"{store.root}: shard {name} does not match its sha256 in the manifest (moved to "
            f"{name}.parquet.corrupt); solving it again",
            file=sys.stderr,
        )
    bar = show(total=target, desc=f"{split} optimal", unit="prob", disable=not progress, smoothing=0.05)
    bar.update(min(target, sum(done.values())))
    solved = 0
    shards: dict[int, dict[int, dict]] = {}
    left: dict[int, set[int]] = {}

    def write(k: int, rows: list[dict]) -> None:
        done[k] = store.write_shard(split, k, rows)
        del shards[k], left[k]

    def flush() -> bool:
        """Write every shard that is ready; True once the split is done. Without a cut, a shard
        is ready when all its rows are in; with one, shards go in order, and the shard where the
        optimal rows reach the target ends at that row."""
        if not store.cut:
            for k in [k for k in shards if not left[k]]:
                write(k, list(shards[k].values()))
            return _needed(done, target) >= 0
        while _needed(done, target) < 0:
            k = next(k for k in range(len(done) + 1) if k not in done)
            if k not in shards:
                break
            rows, have, cut = shards[k], sum(done[j] for j in range(k)), None
            for i in store.shard_indices(k, max_index):
                if i not in rows:
                    break
                have += rows[i]["status"] == OPTIMAL
                if have >= target:
                    cut = i
                    break
            if cut is None and left[k]:
                break
            write(k, [r for i, r in rows.items() if cut is None or i <= cut])
        return _needed(done, target) >= 0

    while _needed(done, target) < 0:
        opened = _to_open(done, target, store.shard_size, split, max_index)
        if not opened:
            break
        for k in opened:
            shards[k] = store.journal_rows(split, k)
            if source is not None:
                shards[k].update(source.take(split, store.shard_indices(k, max_index), shards[k]))
            left[k] = set(store.shard_indices(k, max_index)) - set(shards[k])
        if flush():  # shards journalled in full before a kill
            break
        bar.update(sum(r["status"] == OPTIMAL for rows in shards.values() for r in rows.values()))
        tasks = ((split, i) for k in sorted(left) for i in sorted(left[k]))
        for _, row in executor.run(tasks):
            k = row["index"] // store.shard_size
            if k not in shards:  # in flight when its shard was cut
                continue
            store.append(split, k, row)
            shards[k][row["index"]] = row
            left[k].discard(row["index"])
            solved += 1
            bar.update(row["status"] == OPTIMAL and bar.n < target)
            if (not left[k] or store.cut) and flush():
                break
    # Shards past the shortest sufficient prefix go: the shard set is deterministic.
    n_needed = _needed(done, target)
    for k in [k for k in done if 0 <= n_needed <= k]:
        store.drop_shard(split, k)
        del done[k]
    for k, path in store.journal_names(split):  # unfinished, or stale after a kill
        if 0 <= n_needed <= k:
            store.drop_shard(split, k)
        elif k in done:
            path.unlink()
    bar.close()
    store.finish_split(split, n_needed >= 0, sum(done.values()))
    return solved


def _summary(store: Store, targets: dict, solved: int, elapsed: float, reused: int = 0) -> None:
    print(f"\n{store.root}: solved {solved} problems this run in {elapsed:.1f} s", file=sys.stderr)
    if reused:
        print(f"  took {reused} rows from {store.manifest['rows_from']['dataset']}", file=sys.stderr)
    if store.corrupt:
        print(
            f"  re-solved {len(store.corrupt)} corrupt shard(s): {', '.join(store.corrupt)}", file=sys.stderr
        )
    if solved:
        print(f"  {elapsed / solved * 1e3:.2f} ms per problem (wall, all workers)", file=sys.stderr)
    for split in targets:
        counts = sum((Counter(e["counts"]) for e in store.entries(split).values()), Counter())
        print(f"  {split}: {', '.join(f'{k} {v}' for k, v in counts.items())}", file=sys.stderr)
