"""One dataset store for every system: solved MICPs as parquet shards, a manifest and a journal.

A dataset is a function of what its **row codec** declares (:class:`.codec.RowCodec`: the
schema of one problem's row, how a row is solved, and the header a resume must match), never of
the number of workers, the scheduler or interruptions. Problem ``i`` of a split depends on
``i`` alone; a split takes shards in index order until the optimal rows of its shards reach
the target. Solved rows go to an append-only, fsync'd journal the moment they arrive, so a
killed run loses only what was in flight and the next run resumes; one writer holds the
folder's lock; every shard's sha256 is in the manifest, a loader refuses a shard that does not
match it, and a resume moves it aside and solves it again.

By concept: :mod:`.codec` (what a system declares), :mod:`.store` (the files of one dataset
directory, in its manifest layout), :mod:`.executors` (solving: in this process, local worker
processes, or a dask.distributed cluster) and :mod:`.generate` (the plan: which shards, when
a split is done). The systems' codecs: ``coco_core.systems.free_flyer.data`` (scenes and
trajectories, named profiles) and :mod:`coco_core.generic.dataset` (θ rows, for every system
on the :class:`~coco_core.systems.System` interface).
"""
