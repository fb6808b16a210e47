"""Candidate enumeration for any system whose binaries split into groups over one shared
dictionary of strategy classes (the free-flyer's obstacles): per-group log-probabilities in,
whole assignments out, best first, with an optional screen hook.

Candidate rule. Each group j gets log-probabilities ``l_j(c)`` over the shared classes. A
combination (c_1..c_n) scores ``sum_j l_j(c_j)``, the log-probability of the joint strategy if
the groups' strategies were independent given θ. :func:`best_first` visits combinations in
exactly decreasing score (a heap over rank vectors, starting from all top-1 and stepping one
group's rank at a time), each group within its ``top_k`` classes.

Screening (a system's :class:`GroupScreen`, a necessary condition: it never rejects a feasible
strategy). Each group's ``screen_depth`` best classes are checked alone; the impossible ones
are dropped before enumeration (:func:`screen_classes`), so ``top_k`` counts only classes that
could hold. When the screen is pairwise (a combination fails it exactly when two of its
groups' choices clash), one clash table is built and :func:`compatible_first` enumerates only
clash-free combinations, best first; when none of the top_k classes' clash-free combinations
is left, the search restarts with twice as many classes per group, up to ``widen_to``
(:class:`GroupCandidates`).

This module imports no system; the compiled search is :mod:`coco_core.native`.
"""

from __future__ import annotations

import heapq
import itertools
import time
from collections.abc import Iterator
from typing import Any, Protocol

import numpy as np

from coco_core import native as _native


class GroupScreen(Protocol):
    """A system's screen of single-group strategies and of pairs of them, for the loaded
    problem. ``where`` is the problem's per-group data (the free-flyer: its boxes)."""

    def group_masks(self, pins: np.ndarray) -> Any:
        """The dictionary's classes (``pins``, one row per class) in the screen's terms, once
        per dictionary."""

    def rejects_classes(self, where, masks: Any, rows: np.ndarray, cls: np.ndarray) -> np.ndarray:
        """(M,) True where class ``cls[m]`` cannot hold for group ``rows[m]`` alone."""

    def clash_classes(self, where, masks: Any, order: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For each group's classes ``order`` (n, k): the clash table (n, k, n, k), True where
        two choices cannot hold together, and (n, k) True where a choice fails alone."""


#: most strategies (obstacles x classes) in one pairwise clash table: it takes about
#: MAX_CLASH_ROWS^2 * 2 * n_steps bytes while built, so with many
#: boxes fewer classes per obstacle enter the pairwise search (1,000 boxes: 4)
MAX_CLASH_ROWS = 4096


#: memory for compatible_first's open nodes (bytes, roughly): caps its expansions when the
#: masks are large (many boxes); 12 boxes x 16 classes keep the full 100,000
MAX_SEARCH_BYTES = 200_000_000


def _top_classes(log_probs: np.ndarray, k: int) -> np.ndarray:
    """(n_obs, k) ids of each obstacle's k best classes, unordered; 1 <= k <= n_classes."""
    n_obs, n_cls = log_probs.shape
    if k < n_cls:
        return np.argpartition(-log_probs, k - 1, axis=1)[:, :k]
    return np.tile(np.arange(n_cls), (n_obs, 1))


def _ranked_classes(log_probs: np.ndarray, top_k: int) -> tuple[np.ndarray, np.ndarray]:
    """(n_obs, k) class ids of each obstacle's top_k classes by rank, and their scores."""
    top = _top_classes(log_probs, min(top_k, log_probs.shape[1]))
    obs = np.arange(len(top))[:, None]  # plain indexing: what take_along_axis does, fewer calls
    by_rank = np.argsort(-log_probs[obs, top], axis=1, kind="stable")
    order = top[obs, by_rank]
    return order, log_probs[obs, order]


def best_first(log_probs: np.ndarray, top_k: int) -> Iterator[np.ndarray]:
    """Class combinations in decreasing joint log-probability, each obstacle within its top_k.

    Classes at -inf (ruled out) are never used; an obstacle with none left ends the stream.
    """
    n_obs, n_cls = log_probs.shape
    if n_obs == 0:
        yield np.zeros(0, dtype=np.int64)
        return
    order, ranked = _ranked_classes(log_probs, top_k)
    limit = np.isfinite(ranked).sum(axis=1).tolist()  # usable ranks per obstacle
    if min(limit) == 0:
        return
    start = (0,) * n_obs
    heap = [(-float(ranked[:, 0].sum()), start)]
    seen = {start}
    while heap:
        neg, ranks = heapq.heappop(heap)
        yield order[np.arange(n_obs), ranks]
        for j in range(n_obs):
            if ranks[j] + 1 < limit[j]:
                nxt = ranks[:j] + (ranks[j] + 1,) + ranks[j + 1 :]
                if nxt not in seen:
                    seen.add(nxt)
                    score = neg + float(ranked[j, ranks[j]] - ranked[j, ranks[j] + 1])
                    heapq.heappush(heap, (score, nxt))


def compatible_first(
    ranked: np.ndarray,
    clash: np.ndarray,
    max_nodes: int = 100_000,
    deadline: float = np.inf,
    native: bool = True,
) -> Iterator[tuple]:
    """Rank vectors in decreasing joint score, skipping every combination with a clashing pair.

    ``ranked`` (n_obs, k): each obstacle's scores by rank (-inf: unusable); ``clash``
    (n_obs, k, n_obs, k): True where two obstacles' choices cannot hold together. A best-first
    search over partial assignments, obstacle by obstacle: a node's bound is its score so far
    plus each remaining obstacle's best choice still compatible with it (forward checking), so
    complete assignments come out in exactly decreasing score, and a clash prunes a whole
    subtree instead of being met once per combination. The search stops after ``max_nodes``
    expansions or at ``deadline`` (a ``time.perf_counter`` value), so it never outlives the budget.

    Each obstacle's usable choices are one Python int (bit i: its i-th best choice), so the
    best one still allowed is the lowest set bit and forward checking is an ``&`` per
    obstacle: a node costs a few microseconds instead of a dozen numpy calls on tiny arrays.
    ``native``: run the search compiled (:mod:`coco_core.native`; the same rank vectors in the
    same order) when the library is available and k <= 62.
    """
    n_obs, k = ranked.shape
    if n_obs == 0:
        yield ()
        return
    # choices in decreasing score per obstacle (bit i = the i-th best), mapped back on output
    by_score = np.argsort(-ranked, axis=1, kind="stable")
    obs = np.arange(n_obs)[:, None]
    scores = ranked[obs, by_score]
    usable = np.isfinite(scores)
    if not usable[:, 0].all():
        return
    # the caller's ranks are already by score but for holes at -inf (the identity then)
    identity = bool((by_score == np.arange(k)).all())
    sorted_clash = (
        clash
        if identity
        else clash[obs[:, :, None, None], by_score[:, :, None, None], obs[None, None], by_score[None, None]]
    )
    # bits[j][a][o]: obstacle o's choices that clash with choice a of obstacle j
    bits, usable = _bitmasks(sorted_clash.reshape(n_obs * k * n_obs, k)), _bitmasks(usable)
    names = by_score.tolist()
    search = None
    if native and k <= 62:  # the same search compiled (coco_core.native)
        search = _native.best_first_search(scores, bits, usable, max_nodes, deadline)
    if search is not None:
        for ranks in search:
            yield tuple(names[o][a] for o, a in enumerate(ranks))
        return
    bits = bits.reshape(n_obs, k, n_obs).tolist()
    masks = _arc_consistent(usable.tolist(), bits)
    if masks is None:
        return
    scores = scores.tolist()
    heap = [(-sum(s[0] for s in scores), 0, 0.0, (), tuple(masks))]
    tie = itertools.count(1)
    for _ in range(max_nodes):
        if not heap or time.perf_counter() > deadline:
            return
        _, _, g, ranks, allowed = heapq.heappop(heap)
        j = len(ranks)
        if j == n_obs:
            yield tuple(names[o][a] for o, a in enumerate(ranks))
            continue
        mine, rest_masks = allowed[0], allowed[1:]
        row_scores, row_bits = scores[j], bits[j]
        while mine:
            low = mine & -mine
            mine ^= low
            a = low.bit_length() - 1
            kid = []
            rest = 0.0
            for o, m in enumerate(rest_masks, j + 1):
                m &= ~row_bits[a][o]
                if not m:
                    break
                kid.append(m)
                rest += scores[o][(m & -m).bit_length() - 1]
            else:
                g_kid = g + row_scores[a]
                heapq.heappush(heap, (-(g_kid + rest), next(tie), g_kid, (*ranks, a), tuple(kid)))


def _arc_consistent(masks: list, bits: list) -> list | None:
    """Each obstacle's usable choices (bit masks) less those that clash with every usable
    choice of some other obstacle, repeated until nothing changes (arc consistency); None when
    an obstacle is left with none, i.e. no clash-free combination exists. Only choices in no
    clash-free combination are removed, so the search yields the same combinations."""
    n = len(masks)
    masks = list(masks)
    changed = True
    while changed:
        changed = False
        for o in range(n):
            m, keep = masks[o], masks[o]
            while m:
                low = m & -m
                m ^= low
                row = bits[o][low.bit_length() - 1]
                for p in range(n):
                    if p != o and not masks[p] & ~row[p]:
                        keep ^= low
                        break
            if keep != masks[o]:
                if not keep:
                    return None
                masks[o], changed = keep, True
    return masks


def _bitmasks(flags: np.ndarray) -> np.ndarray:
    """(..., k) booleans -> (...,) Python ints with bit i set where flags[..., i]."""
    k = flags.shape[-1]
    if k <= 62:
        return flags.astype(np.int64) @ (np.int64(1) << np.arange(k, dtype=np.int64))
    weights = np.array([1 << i for i in range(k)], dtype=object)
    return flags.astype(object) @ weights


def screen_classes(
    log_probs: np.ndarray, pins: np.ndarray, where, screen: GroupScreen, depth: int, masks=None
) -> np.ndarray:
    """log_probs with -inf where a group's own class (among its ``depth`` best) cannot hold.

    A class whose pin alone, for its group, fails the screen rules out every combination that
    uses it, so it is dropped before enumeration instead of after. ``where``: the problem's
    per-group data the screen reads (the free-flyer's boxes); ``masks``:
    ``screen.group_masks(pins)``, computed once per dictionary (built here when None).
    """
    n_obs, n_cls = log_probs.shape
    d = min(depth, n_cls)
    if d == 0 or n_obs == 0:
        return log_probs
    if masks is None:
        masks = screen.group_masks(pins)
    top = _top_classes(log_probs, d)
    out = np.full_like(log_probs, -np.inf)
    rows = np.repeat(np.arange(n_obs), d)
    cls = top.ravel()
    keep = ~screen.rejects_classes(where, masks, rows, cls)
    rows, cls = rows[keep], cls[keep]
    out[rows, cls] = log_probs[rows, cls]
    return out


class NonFiniteOutput(ValueError):
    """The predictor gave NaN or +inf: a corrupt model or an input far outside its training."""


def check_log_probs(lp: np.ndarray, n_obstacles: int) -> None:
    """Raise :class:`NonFiniteOutput` unless ``lp`` is (n_obstacles, n) log-probabilities
    (finite or -inf: a class ruled out)."""
    lp = np.asarray(lp)
    if lp.ndim != 2 or lp.shape[0] != n_obstacles:
        raise ValueError(f"predictor gave log-probabilities of shape {lp.shape} for {n_obstacles} obstacles")
    if lp.dtype.kind == "f" and lp.max(initial=-np.inf) < np.inf:  # one pass: NaN, +inf fail it
        return
    bad = np.isnan(lp) | np.isposinf(lp)
    if bad.any():
        rows = np.flatnonzero(bad.any(axis=1))
        raise NonFiniteOutput(
            f"network output is not finite (NaN or +inf) for obstacles {rows[:10].tolist()}: the model "
            "weights may be corrupt, or the scene far outside the training range"
        )


def insert_after(stream: Iterator, extra: tuple, at: int) -> Iterator:
    """``stream`` with ``extra`` inserted after its first ``at`` items (at the end if shorter)."""
    yield from itertools.islice(stream, at)
    yield from extra
    yield from stream


class GroupCandidates:
    """The candidate stream of one solver: per-group log-probabilities and the dictionary's
    pins in, distinct assignments out, best first, screened when a screen is given.

    The settings ``s`` of each call: ``top_k``, classes kept per group; ``screen_depth``, per
    group, this many best classes go through the screen alone (0: none); ``pair_screen``,
    enumerate only clash-free combinations; ``widen_to``, with pair_screen, top_k doubles up to
    this many classes once no untried clash-free combination is left (<= top_k: never). The
    screen's masks of a dictionary are built once per pins array.
    """

    def __init__(self) -> None:
        self._class_masks: dict = {}  # id(screen) -> (pins, the screen's masks of them)

    def masks(self, screen: GroupScreen, pins: np.ndarray):
        """The screen's per-class masks of the dictionary's pins, built once per pins array."""
        cached = self._class_masks.get(id(screen))
        if cached is None or cached[0] is not pins:
            cached = self._class_masks[id(screen)] = (pins, screen.group_masks(pins))
        return cached[1]

    def stream(
        self, lp: np.ndarray, pins: np.ndarray, screen: GroupScreen | None, where, s, deadline: float = np.inf
    ) -> Iterator[tuple[np.ndarray, float, bool]]:
        """(assignment, NaN, passed the screen already) triples, best first, each assignment
        once: the candidate stream of :func:`coco_core.online.search.search` (the joint score
        is not a calibrated probability, so none is given)."""
        if screen is not None and s.screen_depth and s.pair_screen and len(lp):
            classes = self._lazy_screen(lp, pins, screen, where, s, deadline)
        else:
            if screen is not None and s.screen_depth:
                masks = self.masks(screen, pins)
                lp = screen_classes(lp, pins, where, screen, s.screen_depth, masks)
            if screen is not None and s.pair_screen:
                classes = self._compatible(lp, pins, screen, where, s, deadline)
            else:
                classes = ((c, False) for c in best_first(lp, s.top_k))
        seen: set[bytes] = set()
        nan = float("nan")
        for c, checked in classes:
            y = pins[c]
            key = y.tobytes()
            if key not in seen:  # two classes can share a pin
                seen.add(key)
                yield y, nan, checked

    def _lazy_screen(self, lp, pins, screen: GroupScreen, where, s, deadline: float) -> Iterator:
        """:func:`screen_classes` then :meth:`_compatible`, with the first candidate early: the
        all-top-1 combination goes out unscreened (the solve screens it as a whole, which
        rejects it whenever one of its strategies fails alone), and the full screen (depth
        classes per group) runs only if the stream goes on: most problems stop at the first
        candidate. The caller skips the repeat."""
        masks = self.masks(screen, pins)
        best = lp.argmax(axis=1)
        if np.isfinite(lp[np.arange(len(lp)), best]).all():
            yield best, False
        lp = screen_classes(lp, pins, where, screen, s.screen_depth, masks)
        yield from self._compatible(lp, pins, screen, where, s, deadline)

    def _compatible(self, lp, pins, screen: GroupScreen, where, s, deadline: float) -> Iterator:
        """Class combinations that pass the screen, best first. The all-top-1 combination goes
        first unchecked (most problems stop there, and the solve screens it); the clash table is
        built only if the stream goes on. When the clash-free combinations of the top_k classes
        run out, the search restarts with twice as many classes (up to ``widen_to``;
        combinations already tried are skipped by the caller)."""
        masks = self.masks(screen, pins)
        order, ranked = _ranked_classes(lp, s.top_k)
        n_obs = len(order)
        if np.isfinite(ranked[:, 0]).all():
            yield order[:, 0], False
        if n_obs == 0:
            return
        usable = int(np.isfinite(lp).sum(axis=1).max())
        same = np.arange(n_obs)
        k_cap = max(1, MAX_CLASH_ROWS // n_obs)  # the clash table's memory grows as (n_obs k)^2
        order, ranked = order[:, :k_cap], ranked[:, :k_cap]
        while True:
            k = order.shape[1]
            clash, alone = screen.clash_classes(where, masks, order)
            ranked = np.where(alone, -np.inf, ranked)
            # each search node holds an (n_obs, k) mask, and a node pushes up to k children
            nodes = int(min(100_000, MAX_SEARCH_BYTES // (n_obs * k * k)))
            for ranks in compatible_first(ranked, clash, max_nodes=max(nodes, 1), deadline=deadline):
                yield order[same, list(ranks)], True  # clash-free: it passes the screen
            if k >= min(s.widen_to, usable, k_cap) or time.perf_counter() > deadline:
                return
            order, ranked = _ranked_classes(lp, min(2 * k, s.widen_to, k_cap))
