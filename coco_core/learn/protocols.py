"""The ranker interface every predictor of every system declares, and the one registry of
predictor kinds that turns a saved file back into a predictor.

A predictor ranks strategies for an online solver in one of three declared ways, each an ABC
refining the one before (a richer way gives the poorer ones' methods for free):

- :class:`AssignmentRanker`: whole assignments in try order, ``candidates(inputs, k)``;
  ``iter_candidates`` and ``iter_scored`` (probability NaN) are derived from it;
- :class:`ScoredRanker`: whole assignments with the predictor's probability that each is the
  optimal strategy, lazily, ``iter_scored(inputs, k)``; ``candidates`` is derived from it;
- :class:`GroupRanker`: the binaries split into groups (the free-flyer's obstacles, a
  cart-pole block), each taking one class of a dictionary of pins;
  ``group_log_probs(inputs, timings)`` gives each group's log-probabilities, and the scored
  stream is the best-first enumeration of their combinations.

A predictor declares its way by subclassing one of them (or registering with it:
``GroupRanker.register(cls)``, in which case ``cls`` provides every method of that way,
derived ones included). Online solvers dispatch on :func:`ranking_protocol`, never on which
methods an object happens to have.

The registry (:data:`KINDS`, :func:`register`, :func:`kind_class`) is keyed by (storage,
kind): ``storage`` names the file format (``"pt"``: the torch checkpoints of
:mod:`coco_core.learn.checkpoint`, whose classes rebuild themselves with
``restore(ckpt, config, source)``; ``"npz"``: the numpy files of
:func:`coco_core.generic.predictors.load_ranker`, ``from_arrays(arrays, meta)``), so a kind
name such as ``"coco"`` means one class per format and every old file keeps loading.
"""

from __future__ import annotations

import abc
import heapq
import importlib
from collections.abc import Iterator, Sequence
from typing import Any, ClassVar

import numpy as np


class Ranker(abc.ABC):  # noqa: B024 (abstract by intent: a concrete one declares a way below)
    """The base of every predictor: its saved ``kind`` within its file format ``storage``.
    A concrete predictor also declares a way of ranking (one of the subclasses below)."""

    kind: ClassVar[str] = ""
    storage: ClassVar[str] = ""


class AssignmentRanker(Ranker):
    """Whole binary assignments, best first."""

    @abc.abstractmethod
    def candidates(self, inputs: Any, k: int) -> Sequence[np.ndarray]:
        """Up to ``k`` distinct assignments in the order to try them (a list, or an array
        whose rows are the assignments)."""

    def iter_candidates(self, inputs: Any, k: int) -> Iterator[np.ndarray]:
        """:meth:`candidates` one at a time; predictors whose later candidates cost more than
        their first (the group enumeration, chains) compute them only when asked."""
        yield from self.candidates(inputs, k)

    def iter_scored(self, inputs: Any, k: int) -> Iterator[tuple[np.ndarray, float]]:
        """(candidate, the predictor's probability that it is the optimal strategy); NaN where
        the predictor has no such probability (regression, KNN)."""
        for y in self.iter_candidates(inputs, k):
            yield y, float("nan")


class ScoredRanker(AssignmentRanker):
    """Whole assignments with their probabilities, as a lazy stream (:meth:`iter_scored`);
    the plain candidates are derived from it."""

    @abc.abstractmethod
    def iter_scored(self, inputs: Any, k: int) -> Iterator[tuple[np.ndarray, float]]:
        """Up to ``k`` distinct (assignment, probability) pairs, best first."""

    def candidates(self, inputs: Any, k: int) -> np.ndarray:
        return np.stack(list(self.iter_candidates(inputs, k)))

    def iter_candidates(self, inputs: Any, k: int) -> Iterator[np.ndarray]:
        for y, _ in self.iter_scored(inputs, k):
            yield y


class GroupRanker(ScoredRanker):
    """Per-group log-probabilities over a dictionary of pins.

    Group j takes one class c of its dictionary, ``group_pins(j)[c]`` being the binaries class
    c fixes for it; a whole assignment is one class per group (:meth:`assemble`), scored by
    the sum of the groups' log-probabilities (the groups taken as independent given the
    inputs). Where every group shares one dictionary (the free-flyer's obstacles),
    ``dictionary.pins`` holds it, and a solver may enumerate the combinations itself (with a
    screen); :meth:`iter_scored` is the plain best-first enumeration.
    """

    #: the classes every group shares (``dictionary.pins``: one row per class), or None where
    #: each group has its own (then :meth:`group_pins` is overridden)
    dictionary: Any = None

    @abc.abstractmethod
    def group_log_probs(self, inputs: Any, timings: dict | None = None) -> Sequence[np.ndarray]:
        """One log-probability vector per group over that group's classes (-inf: ruled out);
        an (n_groups, n_classes) array where the groups share one dictionary. ``timings``,
        when given, may receive seconds by stage (the free-flyer: ``"render"``, building the
        inputs, and ``"network"``, the forward pass); an implementation that times nothing
        leaves it alone."""

    def group_pins(self, j: int) -> np.ndarray:
        """The pins of group j's classes, one row per class: the shared dictionary's."""
        return self.dictionary.pins

    def assemble(self, parts: list[np.ndarray]) -> np.ndarray:
        """The whole assignment of one pin row per group: stacked, (n_groups, ...)."""
        if not parts:
            return np.zeros((0, *self.group_pins(0).shape[1:]), np.int8)
        return np.stack(parts)

    def iter_scored(self, inputs: Any, k: int) -> Iterator[tuple[np.ndarray, float]]:
        """Combinations by decreasing joint probability, each group within its ``k`` best
        classes (ruled-out ones never used): a heap over rank vectors from all top-1, one
        group's rank stepped at a time."""
        lps, orders = [], []
        for lp in self.group_log_probs(inputs):
            o = np.argsort(-lp, kind="stable")[:k]
            o = o[np.isfinite(lp[o])]
            if len(o) == 0:
                return  # a group with no class left: no assignment holds
            lps.append(lp[o])
            orders.append(o)
        pins = [self.group_pins(j) for j in range(len(orders))]
        start = (0,) * len(lps)
        heap = [(-sum(lp[0] for lp in lps), start)]
        seen = {start}
        given = 0
        while heap and given < k:
            neg, ranks = heapq.heappop(heap)
            given += 1
            yield self.assemble([p[o[r]] for p, o, r in zip(pins, orders, ranks)]), float(np.exp(-neg))
            for j in range(len(ranks)):
                if ranks[j] + 1 < len(lps[j]):
                    nxt = ranks[:j] + (ranks[j] + 1,) + ranks[j + 1 :]
                    if nxt not in seen:
                        seen.add(nxt)
                        heapq.heappush(heap, (neg + lps[j][ranks[j]] - lps[j][ranks[j] + 1], nxt))


#: the ways of ranking, richest first: what :func:`ranking_protocol` answers
WAYS = (GroupRanker, ScoredRanker, AssignmentRanker)


def _way(cls: type) -> type[AssignmentRanker] | None:
    return next((way for way in WAYS if issubclass(cls, way)), None)


def ranking_protocol(predictor: object) -> type[AssignmentRanker]:
    """The richest way of ranking ``predictor`` declares (one of :data:`WAYS`); TypeError if
    it declares none."""
    way = _way(type(predictor))
    if way is None:
        raise TypeError(_undeclared(type(predictor)))
    return way


def _undeclared(cls: type) -> str:
    return (
        f"{cls.__qualname__} declares no ranking protocol: subclass (or register with) one of "
        "coco_core.learn.protocols.GroupRanker (group_log_probs(inputs, timings) over a dictionary "
        "of pins), ScoredRanker (iter_scored(inputs, k)) or AssignmentRanker (candidates(inputs, k))"
    )


# ---- the registry of kinds

#: (storage, kind) -> the class that loads files of that kind, in registration order
KINDS: dict[tuple[str, str], type[Ranker]] = {}
_FF, _GENERIC = "coco_core.systems.free_flyer.predictors", "coco_core.generic.predictors"
#: the built-in kinds: (storage, kind) -> the module that registers it when imported (on first
#: lookup, so loading a file needs no import of the class's module beforehand)
BUILTIN = {
    **{("pt", kind): _FF for kind in ("coco", "fixed", "regression", "knn", "global")},
    **{("npz", kind): _GENERIC for kind in ("coco", "groups", "regression", "knn", "ranked", "constant")},
    ("npz", "chain"): _GENERIC,
}


def register(cls: type[Ranker]) -> type[Ranker]:
    """Class decorator: files of format ``cls.storage`` and kind ``cls.kind`` load as ``cls``.
    Refused (with what to fix): a class with no kind or storage, one that declares no way of
    ranking, and a (storage, kind) already registered by another class (two classes would
    answer to one kind). Registering the same class again is a no-op."""
    kind, storage = getattr(cls, "kind", ""), getattr(cls, "storage", "")
    if not kind or not storage:
        raise ValueError(f"{cls.__qualname__} needs a kind and a storage ('pt' or 'npz') to register under")
    if _way(cls) is None:
        raise TypeError(_undeclared(cls))
    old = KINDS.get((storage, kind))
    if old is not None and old is not cls:
        raise ValueError(
            f"{storage} predictor kind {kind!r} is already registered by {old.__qualname__}; "
            f"give {cls.__qualname__} another kind"
        )
    KINDS[(storage, kind)] = cls
    return cls


def kind_class(storage: str, kind: object) -> type[Ranker]:
    """The class registered for ``kind`` in format ``storage`` (importing a built-in kind's
    module first); KeyError, naming the known kinds, if none."""
    key = (storage, kind)
    if key not in KINDS and key in BUILTIN:
        importlib.import_module(BUILTIN[key])
    if key not in KINDS:
        raise KeyError(f"unknown {storage} predictor kind {kind!r}; known: {sorted(kinds(storage))}")
    return KINDS[key]


def kinds(storage: str) -> dict[str, type[Ranker]]:
    """Every registered kind of format ``storage`` (the built-in ones imported), kind -> class."""
    for module in dict.fromkeys(m for (s, _), m in BUILTIN.items() if s == storage):
        importlib.import_module(module)
    return {kind: cls for (s, kind), cls in KINDS.items() if s == storage}
