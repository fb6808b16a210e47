"""What a system declares to the store: its row codec."""

from __future__ import annotations

import pyarrow as pa


class RowCodec:
    """One problem's row of one system: its schema, how it is solved, and what the dataset is
    a function of.

    A codec is sent to every worker process (it must pickle); it solves problem ``index`` of
    ``split`` from the index alone. ``layout`` names the manifest layout its datasets use
    (:data:`coco_core.store.store.LAYOUTS`); ``splits`` the splits its datasets may hold, in
    the order a run fills them; ``shard_size`` the problems per shard.
    """

    schema: pa.Schema
    layout: str
    splits: tuple[str, ...]
    shard_size: int
    #: the header fields a row is a function of, besides its split and index: datasets that
    #: agree on them hold the same problems, so one may take its rows from the other
    #: (:class:`coco_core.store.executors.ReuseExecutor`); empty: never
    row_keys: tuple[str, ...] = ()

    def header(self) -> dict:
        """The manifest fields a resume must match (config, seeds, solver settings, ...)."""
        raise NotImplementedError

    def stamp(self) -> dict:
        """Fields a new manifest records once, never checked on resume (a package version)."""
        return {}

    def solve(self, split: str, index: int) -> dict:
        """The row of problem ``index`` of ``split``: a value for every schema column."""
        raise NotImplementedError

    def error_row(self, split: str, index: int, reason: str) -> dict:
        """The row recorded when problem ``index`` could not be solved (status ``error``)."""
        raise NotImplementedError

    def check_row(self, split: str, index: int, row: dict) -> None:
        """ValueError unless ``row`` (taken from another dataset) holds problem ``index`` of
        ``split`` as this codec draws it."""
