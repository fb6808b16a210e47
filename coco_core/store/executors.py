"""Solving problems: the executors that run a codec's per-problem function (in this process,
in local worker processes, or on a dask.distributed cluster). Each yields (split, row)."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
from collections import Counter
from collections.abc import Iterator
from multiprocessing.connection import wait
from pathlib import Path

from coco_core.store.codec import RowCodec


class InlineExecutor:
    """Every problem in this process, in order: no process to start (a crash ends the run)."""

    def __init__(self, codec: RowCodec):
        self.codec = codec

    def run(self, tasks: Iterator[tuple[str, int]]) -> Iterator[tuple[str, dict]]:
        for split, index in tasks:
            yield split, self.codec.solve(split, index)

    def close(self) -> None:
        pass


def _worker_main(conn, codec: RowCodec) -> None:
    """Worker loop: receive (split, index), send back the row. Dies with SCIP if SCIP dies."""
    from threadpoolctl import threadpool_limits

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    threadpool_limits(limits=1)  # numpy is loaded by now: the variable alone comes too late
    while True:
        task = conn.recv()
        if task is None:
            return
        _test_crash_hook(*task)
        conn.send(codec.solve(*task))


def _test_crash_hook(split: str, index: int) -> None:
    """Tests simulate a SCIP segfault: COCO_TEST_CRASH_AT="train:3,test:0" kills the worker on
    those problems; with COCO_TEST_CRASH_ONCE_DIR set, only on the first attempt of each."""
    crash_at = os.environ.get("COCO_TEST_CRASH_AT")
    if not crash_at or f"{split}:{index}" not in crash_at.split(","):
        return
    once_dir = os.environ.get("COCO_TEST_CRASH_ONCE_DIR")
    if once_dir:
        marker = Path(once_dir) / f"{split}-{index}"
        if marker.exists():
            return
        marker.touch()
    os._exit(139)


class LocalExecutor:
    """K worker processes. A worker that dies is replaced; its problem is retried once, then
    recorded with status ``error``. A run that ends with no problem in flight leaves its
    workers to the next run (a run stopped early ends them); :meth:`close` ends them."""

    def __init__(self, codec: RowCodec, workers: int, prefetch: int = 2):
        if workers < 1:
            raise ValueError(f"--workers must be >= 1, got {workers}")
        self.codec, self.n, self.prefetch = codec, workers, prefetch
        self.ctx = mp.get_context("spawn")
        self._idle: list[dict] = []  # workers of the last run, none of them holding a task
        self._closed = False

    def _spawn(self):
        parent, child = self.ctx.Pipe()
        proc = self.ctx.Process(target=_worker_main, args=(child, self.codec), daemon=True)
        proc.start()
        child.close()
        return {"proc": proc, "conn": parent, "tasks": []}

    @staticmethod
    def _stop(workers: list[dict]) -> None:
        for w in workers:
            with contextlib.suppress(OSError):
                w["conn"].send(None)
        for w in workers:
            w["proc"].join(timeout=2)
            if w["proc"].is_alive():
                w["proc"].kill()

    def close(self) -> None:
        """End the workers a finished run left (and those of a run still open, when it ends)."""
        self._closed = True
        idle, self._idle = self._idle, []
        self._stop(idle)

    def run(self, tasks: Iterator[tuple[str, int]]) -> Iterator[tuple[str, dict]]:
        workers, self._idle = self._idle, []
        workers += [self._spawn() for _ in range(self.n - len(workers))]
        retry: list[tuple[str, int]] = []
        attempts: Counter = Counter()
        exhausted = False

        def next_task():
            nonlocal exhausted
            if retry:
                return retry.pop()
            if exhausted:
                return None
            try:
                return next(tasks)
            except StopIteration:
                exhausted = True
                return None

        try:
            while True:
                for w in workers:
                    while len(w["tasks"]) < self.prefetch:
                        t = next_task()
                        if t is None:
                            break
                        w["tasks"].append(t)
                        try:
                            w["conn"].send(t)
                        except OSError:
                            # The worker died since its last reply; the receive below sees the
                            # EOF and requeues everything it held, this task included.
                            break
                busy = [w for w in workers if w["tasks"]]
                if not busy:
                    return
                for conn in wait([w["conn"] for w in busy]):
                    w = next(w for w in busy if w["conn"] is conn)
                    try:
                        row = conn.recv()
                    except (EOFError, OSError):
                        culprit, *rest = w["tasks"]
                        attempts[culprit] += 1
                        w["proc"].join(timeout=5)
                        code = w["proc"].exitcode
                        retry.extend(reversed(rest))
                        if attempts[culprit] >= 2:
                            split, index = culprit
                            reason = f"worker died twice (exit code {code})"
                            yield split, self.codec.error_row(split, index, reason)
                        else:
                            retry.append(culprit)
                        workers[workers.index(w)] = self._spawn()
                        continue
                    split, _ = w["tasks"].pop(0)
                    yield split, row
        finally:
            # No reply is pending from a worker holding no task, so the next run can use it;
            # a worker with tasks in flight (a run stopped early, an error) is ended.
            if not self._closed and not retry and not any(w["tasks"] for w in workers):
                self._idle = workers
            else:
                self._stop(workers)


def _solve_chunk(codec: RowCodec, split: str, indices: list[int]) -> list[dict]:
    return [codec.solve(split, i) for i in indices]


class DaskExecutor:
    """The same per-problem function on a dask.distributed cluster, in chunks. A chunk whose
    worker died is retried one problem at a time; a problem that fails again becomes an
    ``error`` row."""

    def __init__(self, codec: RowCodec, address: str, chunk: int = 25):
        from distributed import Client

        self.codec, self.chunk = codec, chunk
        self.client = Client(address)

    def run(self, tasks: Iterator[tuple[str, int]]) -> Iterator[tuple[str, dict]]:
        from distributed import as_completed

        n_threads = max(1, sum(self.client.nthreads().values()))
        window = 4 * n_threads
        pending = as_completed()
        meta: dict = {}

        def submit(split, indices, single=False):
            fut = self.client.submit(_solve_chunk, self.codec, split, indices, pure=False, retries=0)
            meta[fut.key] = (split, indices, single)
            pending.add(fut)

        def fill():
            while pending.count() < window:
                chunk = []
                for t in tasks:
                    chunk.append(t)
                    if len(chunk) == self.chunk or t[0] != chunk[0][0]:
                        break
                if not chunk:
                    return
                # a chunk never straddles splits
                if chunk[-1][0] != chunk[0][0]:
                    last = chunk.pop()
                    submit(chunk[0][0], [i for _, i in chunk])
                    submit(last[0], [last[1]])
                else:
                    submit(chunk[0][0], [i for _, i in chunk])

        fill()
        while pending.count():
            fut = next(pending)
            split, indices, single = meta.pop(fut.key)
            try:
                rows = fut.result()
            except Exception as exc:  # noqa: BLE001 - KilledWorker and friends
                if single:
                    yield split, self.codec.error_row(split, indices[0], f"dask task failed: {exc!r}")
                else:
                    for i in indices:
                        submit(split, [i], single=True)
                continue
            finally:
                fut.release()
            for row in rows:
                yield split, row
            fill()

    def close(self):
        self.client.close()
