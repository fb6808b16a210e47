"""Generation: deterministic, sharded, resumable (see :mod:`coco_core.systems.free_flyer.data`)."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from coco_core.systems.free_flyer.data.executors import DaskExecutor, LocalExecutor
from coco_core.systems.free_flyer.data.profiles import SPLITS, Profile
from coco_core.systems.free_flyer.data.store import Store
from coco_core.systems.free_flyer.solution import OPTIMAL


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
