"""Predictors for any system: θ's features in, candidate assignments y out, best first.

Every predictor declares a way of ranking of :mod:`coco_core.learn.protocols` (an assignment,
scored or group ranker: ``candidates(features, k)`` returns at most k assignments (k, n_y),
``iter_scored`` them with probabilities), is registered there as an ("npz", kind) and is saved
as one ``.npz`` (:class:`NpzFile`, :func:`load_ranker`). They are trained with torch under a
time budget and run online in numpy (a few matrix products; no torch on the online path).

- :class:`GlobalClassifier` (CoCo as the authors ran the cart-pole and grasping): one class
  per whole assignment seen in training; the top-k classes by probability.
- :class:`GroupClassifier` (the decomposition ablation): one dictionary per group of
  binaries and one softmax head per group on a shared trunk; combinations of the groups'
  classes are visited in decreasing joint log-probability (the groups taken as independent
  given θ), each combination one candidate.
- :class:`Regression` (the authors' baseline): a sigmoid per binary, rounded (at most
  ``meta["max_ones"]`` ones, the most likely first, where the system caps them): one candidate.
- :class:`Knn`: the strategies of the nearest training problems, nearest first, repeats
  dropped.
- :class:`ValueRanked`: strategies ordered by a cached value each, linear in the leading
  features: a classifier's top ``pool`` (grasping's CoCo top 10 ranked by w'a*(S)), or every
  strategy of the dictionary with no classifier (grasping's exhaustive table).
- :class:`Constant`: the same assignments for every θ (grasping's no-grasp baseline, y = 0).

- :class:`Chain`: several of the above in turn (new candidates only), with the online
  settings it was made for.

``python -m coco_core train --system NAME --data DIR --kind coco --out FILE`` trains one;
``... --kind chain --parts coco.npz:10 groups.npz:30 --best-of 3 --round-relaxation --out FILE``
chains trained ones.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import ClassVar

import numpy as np

from coco_core.files import check_sha256, write_sha256
from coco_core.generic.strategies import StrategyDictionary
from coco_core.learn.numpy_engine import Mlp
from coco_core.learn.protocols import AssignmentRanker, GroupRanker, ScoredRanker, kind_class, register
from coco_core.learn.train_loop import MlpTrainSettings, fit_mlp
from coco_core.systems.base import Command, Groups, System


class NpzFile:
    """The file every generic ranker is saved as: one ``.npz`` of its ``arrays()`` and its
    metadata, rebuilt by the class registered for ("npz", kind) with ``from_arrays(arrays,
    meta)`` (:func:`load_ranker`)."""

    storage: ClassVar[str] = "npz"
    meta: dict

    def arrays(self) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def save(self, path: Path) -> None:
        """One ``.npz``: the arrays, and the metadata as JSON (system, config, training)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, meta=np.array(json.dumps({"kind": self.kind, **self.meta})), **self.arrays())
        tmp.replace(path)
        write_sha256(path)  # checked by load_ranker


# ---- the classifiers' loss and metric (for coco_core.learn.train_loop.fit_mlp)


def _ce_fns(labels: np.ndarray, n_classes: int):
    import torch

    target = torch.tensor(labels)

    def loss(out, idx):
        return torch.nn.functional.cross_entropy(out, target[idx])

    def acc(out, idx):
        return (out.argmax(1) == target[idx]).float().mean()

    return loss, acc


# ---- predictors


@register
class GlobalClassifier(NpzFile, ScoredRanker):
    kind = "coco"

    def __init__(self, dictionary: StrategyDictionary, net: Mlp, meta: dict):
        self.dictionary, self.net, self.meta = dictionary, net, meta

    @classmethod
    def train(cls, X, y, s: MlpTrainSettings, meta: dict) -> GlobalClassifier:
        d = StrategyDictionary.fit(y)
        loss, acc = _ce_fns(d.labels(y), len(d))
        net, log = fit_mlp(X, loss, len(d), acc, s)
        return cls(d, net, {**meta, "train": s.to_dict(), "log": log, "n_classes": len(d)})

    def _top(self, features: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        logits = self.net(features[None])[0]
        k = min(k, len(logits))
        top = np.argpartition(-logits, k - 1)[:k]
        return top[np.argsort(-logits[top], kind="stable")], logits

    def candidates(self, features: np.ndarray, k: int) -> np.ndarray:
        return self.dictionary.pins[self._top(features, k)[0]]

    def iter_scored(self, features: np.ndarray, k: int) -> Iterator[tuple[np.ndarray, float]]:
        top, logits = self._top(features, k)
        e = np.exp(logits - logits.max())
        p = e[top] / e.sum()
        for c, pc in zip(top.tolist(), p.tolist()):
            yield self.dictionary.pins[c], pc

    def arrays(self) -> dict:
        return {"pins": self.dictionary.pins, "counts": self.dictionary.counts, **self.net.arrays()}

    @classmethod
    def from_arrays(cls, a, meta) -> GlobalClassifier:
        return cls(StrategyDictionary(a["pins"], a["counts"]), Mlp.from_arrays(a), meta)


@register
class GroupClassifier(NpzFile, GroupRanker):
    kind = "groups"

    def __init__(self, groups: Groups, dicts: list[StrategyDictionary], net: Mlp, meta: dict, n_y: int):
        self.groups, self.dicts, self.net, self.meta, self.n_y = groups, dicts, net, meta, n_y
        self.offsets = np.cumsum([0] + [len(d) for d in dicts])

    @classmethod
    def train(cls, X, y, groups: Groups, s: MlpTrainSettings, meta: dict) -> GroupClassifier:
        import torch

        dicts = [StrategyDictionary.fit(y[:, g]) for g in groups.index]
        labels = [torch.tensor(d.labels(y[:, g])) for d, g in zip(dicts, groups.index)]
        off = np.cumsum([0] + [len(d) for d in dicts])

        def loss(out, idx):
            return sum(
                torch.nn.functional.cross_entropy(out[:, off[j] : off[j + 1]], lab[idx])
                for j, lab in enumerate(labels)
            )

        def acc(out, idx):
            ok = torch.ones(len(idx), dtype=torch.bool)
            for j, lab in enumerate(labels):
                ok &= out[:, off[j] : off[j + 1]].argmax(1) == lab[idx]
            return ok.float().mean()

        net, log = fit_mlp(X, loss, int(off[-1]), acc, s)
        meta = {
            **meta,
            "train": s.to_dict(),
            "log": log,
            "n_classes": [len(d) for d in dicts],
            "groups": groups.kind,
        }
        return cls(groups, dicts, net, meta, y.shape[1])

    def group_log_probs(self, features: np.ndarray, timings: dict | None = None) -> list[np.ndarray]:
        """Each group's log-softmax over its own dictionary (one forward pass); the
        combinations come from :meth:`GroupRanker.iter_scored`."""
        out = self.net(features[None])[0]
        lps = []
        for j in range(len(self.dicts)):
            z = out[self.offsets[j] : self.offsets[j + 1]]
            lps.append(z - (z.max() + np.log(np.exp(z - z.max()).sum())))
        return lps

    def group_pins(self, j: int) -> np.ndarray:
        return self.dicts[j].pins

    def assemble(self, parts: list[np.ndarray]) -> np.ndarray:
        y = np.zeros(self.n_y, np.int8)
        for index, pins in zip(self.groups.index, parts):
            y[index] = pins
        return y

    def arrays(self) -> dict:
        out = {f"g{j}_pins": d.pins for j, d in enumerate(self.dicts)}
        out.update({f"g{j}_counts": d.counts for j, d in enumerate(self.dicts)})
        out.update({f"g{j}_index": np.asarray(g) for j, g in enumerate(self.groups.index)})
        return {**out, **self.net.arrays()}

    @classmethod
    def from_arrays(cls, a, meta) -> GroupClassifier:
        n = sum(1 for k in a if k.endswith("_pins"))
        dicts = [StrategyDictionary(a[f"g{j}_pins"], a[f"g{j}_counts"]) for j in range(n)]
        groups = Groups(tuple(a[f"g{j}_index"] for j in range(n)), kind=meta.get("groups", "group"))
        n_y = int(sum(len(g) for g in groups.index))
        return cls(groups, dicts, Mlp.from_arrays(a), meta, n_y)


@register
class Regression(NpzFile, AssignmentRanker):
    """A sigmoid per binary; the candidate is every binary with logit > 0, or, where
    ``meta["max_ones"]`` caps them (grasping's at most K contacts), the most likely of those
    up to the cap."""

    kind = "regression"

    def __init__(self, net: Mlp, meta: dict):
        self.net, self.meta = net, meta

    @classmethod
    def train(cls, X, y, s: MlpTrainSettings, meta: dict) -> Regression:
        import torch

        target = torch.tensor(y, dtype=torch.float32)

        def loss(out, idx):
            return torch.nn.functional.binary_cross_entropy_with_logits(out, target[idx])

        def exact(out, idx):
            return ((out > 0).float() == target[idx]).all(1).float().mean()

        net, log = fit_mlp(X, loss, y.shape[1], exact, s)
        return cls(net, {**meta, "train": s.to_dict(), "log": log})

    def candidates(self, features: np.ndarray, k: int) -> np.ndarray:
        out = self.net(features[None])
        cap = self.meta.get("max_ones")
        if cap is None:
            return (out > 0).astype(np.int8)
        s = out[0]
        top = np.argsort(-s)[: int(cap)]
        y = np.zeros((1, len(s)), np.int8)
        y[0, top[s[top] > 0.0]] = 1
        return y

    def arrays(self) -> dict:
        return self.net.arrays()

    @classmethod
    def from_arrays(cls, a, meta) -> Regression:
        return cls(Mlp.from_arrays(a), meta)


@register
class Knn(NpzFile, AssignmentRanker):
    kind = "knn"

    def __init__(
        self, X: np.ndarray, labels: np.ndarray, dictionary: StrategyDictionary, meta: dict, n_near: int = 64
    ):
        self.mean, self.std = X.mean(0), X.std(0) + 1e-8
        self.X = (X - self.mean) / self.std
        self.sq = np.einsum("ij,ij->i", self.X, self.X)
        self.labels, self.dictionary, self.meta, self.n_near = labels, dictionary, meta, n_near

    @classmethod
    def train(cls, X, y, meta: dict) -> Knn:
        d = StrategyDictionary.fit(y)
        return cls(np.asarray(X, float), d.labels(y), d, meta)

    def candidates(self, features: np.ndarray, k: int) -> np.ndarray:
        """The ``n_near`` nearest are shortlisted by |x|^2 - 2 x'q (one matrix-vector product)
        and ordered by their exact squared distance."""
        q = (features - self.mean) / self.std
        approx = self.sq - 2.0 * (self.X @ q)
        m = min(self.n_near, len(approx))
        near = np.argpartition(approx, m - 1)[:m]
        d2 = np.sum((self.X[near] - q) ** 2, axis=1)
        near = near[np.argsort(d2, kind="stable")]
        _, first = np.unique(self.labels[near], return_index=True)
        classes = self.labels[near][np.sort(first)][:k]
        return self.dictionary.pins[classes]

    def arrays(self) -> dict:
        return {
            "X": self.X * self.std + self.mean,
            "labels": self.labels,
            "pins": self.dictionary.pins,
            "counts": self.dictionary.counts,
        }

    @classmethod
    def from_arrays(cls, a, meta) -> Knn:
        return cls(a["X"], a["labels"], StrategyDictionary(a["pins"], a["counts"]), meta)


@register
class ValueRanked(NpzFile, ScoredRanker):
    """Strategies ordered by a cached value of each, largest first: ``values[c] @ x[:m]`` for
    the features x (m = ``values.shape[1]``), exact where a strategy's pinned optimum is linear
    in the leading features (grasping: w'a*(S), a*(S) from the reach table). With a classifier
    (``net``), the pool is its top ``meta["pool"]`` classes by logit; without, every class of
    the dictionary. The probability given with each candidate is the classifier's (NaN without
    one)."""

    kind = "ranked"

    def __init__(
        self, dictionary: StrategyDictionary, values: np.ndarray, meta: dict, net: Mlp | None = None
    ):
        if values.ndim != 2 or len(values) != len(dictionary):
            raise ValueError(f"values must be (n_classes = {len(dictionary)}, m), got {values.shape}")
        self.dictionary, self.values, self.meta, self.net = dictionary, values, meta, net
        self.pool = len(dictionary) if net is None else min(int(meta.get("pool", 1)), len(dictionary))

    def _order(self, features: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray | None]:
        x = features[: self.values.shape[1]]
        if self.net is None:
            v = self.values @ x
            if k == 1:
                return np.array([int(np.argmax(v))]), None
            k = min(k, len(v))
            top = np.argpartition(-v, k - 1)[:k]
            return top[np.argsort(-v[top], kind="stable")], None
        logits = self.net(features[None])[0]
        pool = np.argpartition(-logits, self.pool - 1)[: self.pool]
        v = self.values[pool] @ x
        return pool[np.argsort(-v, kind="stable")][:k], logits

    def iter_scored(self, features: np.ndarray, k: int) -> Iterator[tuple[np.ndarray, float]]:
        order, logits = self._order(features, k)
        if logits is None:
            p = [float("nan")] * len(order)
        else:
            e = np.exp(logits - logits.max())
            p = (e[order] / e.sum()).tolist()
        for c, pc in zip(order.tolist(), p):
            yield self.dictionary.pins[c], pc

    def candidates(self, features: np.ndarray, k: int) -> np.ndarray:
        return self.dictionary.pins[self._order(features, k)[0]]

    def arrays(self) -> dict:
        out = {"pins": self.dictionary.pins, "counts": self.dictionary.counts, "values": self.values}
        return out | ({} if self.net is None else self.net.arrays())

    @classmethod
    def from_arrays(cls, a, meta) -> ValueRanked:
        net = Mlp.from_arrays(a) if "W0" in a else None
        return cls(StrategyDictionary(a["pins"], a["counts"]), a["values"], meta, net)


@register
class Constant(NpzFile, AssignmentRanker):
    """The same assignments, in order, for every θ (a baseline; grasping's no-grasp, y = 0)."""

    kind = "constant"

    def __init__(self, pins: np.ndarray, meta: dict):
        self.pins, self.meta = np.asarray(pins, np.int8).reshape(len(pins), -1), meta

    def candidates(self, features: np.ndarray, k: int) -> np.ndarray:
        return self.pins[:k]

    def arrays(self) -> dict:
        return {"pins": self.pins}

    @classmethod
    def from_arrays(cls, a, meta) -> Constant:
        return cls(a["pins"], meta)


@register
class Chain(NpzFile, ScoredRanker):
    """Several predictors' candidates in turn: the first ``k_1`` of the first, then the first
    ``k_2`` of the next that are new, ...; ``meta["online"]`` holds the online settings the
    chain was made for (``max_solves`` = k_1 + k_2 + ..., ``best_of``, ``stop_confidence``,
    ``round_relaxation``, ``round_after``), which the evaluation and the CLI apply. One file,
    the parts' arrays under ``p<j>_`` prefixes."""

    kind = "chain"

    def __init__(self, parts: list[tuple[AssignmentRanker, int]], meta: dict):
        if not parts:
            raise ValueError("a chain needs at least one predictor")
        for r, k in parts:
            if isinstance(r, Chain) or k < 1:
                raise ValueError("a chain's parts are single predictors, each with k >= 1")
        self.parts, self.meta = parts, meta

    @classmethod
    def of(cls, parts: list[tuple[AssignmentRanker, int]], online: dict) -> Chain:
        first = parts[0][0].meta
        for r, _ in parts[1:]:
            if (r.meta.get("system"), r.meta.get("config")) != (first.get("system"), first.get("config")):
                raise ValueError("a chain's predictors must be trained for the same system and config")
        meta = {
            "system": first.get("system"),
            "config": first.get("config"),
            "online": online,
            "parts": [{"kind": r.kind, "k": int(k), "meta": r.meta} for r, k in parts],
        }
        return cls(parts, meta)

    def iter_scored(self, features: np.ndarray, k: int) -> Iterator[tuple[np.ndarray, float]]:
        """Lazily: a later part runs only once the earlier ones' candidates are used up. Each
        candidate keeps the probability its own predictor gave it."""
        seen, given = set(), 0
        for r, kj in self.parts:
            for y, p in r.iter_scored(features, kj):
                key = y.tobytes()
                if key not in seen:
                    seen.add(key)
                    yield y, p
                    given += 1
                    if given == k:
                        return

    def arrays(self) -> dict:
        return {f"p{j}_{name}": a for j, (r, _) in enumerate(self.parts) for name, a in r.arrays().items()}

    @classmethod
    def from_arrays(cls, a, meta) -> Chain:
        parts = []
        for j, p in enumerate(meta["parts"]):
            pre = f"p{j}_"
            sub = {name[len(pre) :]: v for name, v in a.items() if name.startswith(pre)}
            parts.append((kind_class(NpzFile.storage, p["kind"]).from_arrays(sub, p["meta"]), p["k"]))
        return cls(parts, meta)


#: the kinds :func:`train_kind` trains from a dataset alone
TRAINABLE = ("coco", "groups", "regression", "knn")


def load_ranker(path: Path) -> AssignmentRanker:
    """A saved predictor; raises ValueError saying what is wrong with the file."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"model {path} not found: train one with `make cartpole` or pass --model")
    check_sha256(path)  # a corrupt or replaced file is refused before it is parsed
    with np.load(path, allow_pickle=False) as a:
        meta = json.loads(str(a["meta"]))
        arrays = {k: a[k] for k in a.files if k != "meta"}
    try:
        cls = kind_class(NpzFile.storage, meta.get("kind"))
    except KeyError as exc:
        raise ValueError(f"{path}: {exc.args[0]}") from None
    return cls.from_arrays(arrays, meta)


def per_step_groups(n_steps: int, per: int) -> Groups:
    """Consecutive blocks of ``per`` binaries (the cart-pole's 4 bits of one step)."""
    return Groups(tuple(np.arange(per * t, per * (t + 1)) for t in range(n_steps)), kind="step")


def train_kind(
    kind: str,
    data: Path,
    out: Path,
    settings: MlpTrainSettings,
    groups: Groups | None = None,
    system: System | None = None,
) -> AssignmentRanker:
    """Train one predictor on the train split of a dataset and save it (``system``: the one
    the data was made with, for a system the registry cannot rebuild)."""
    from coco_core.generic.dataset import fingerprint, load_problems

    train, system = load_problems(data, "train", system)
    meta = {
        "system": system.name,
        "config": system.config_dict(),
        "data": str(data),
        "data_fingerprint": fingerprint(data, "train"),
        "n_problems": len(train),
    }
    if kind == "coco":
        r = GlobalClassifier.train(train.features, train.y, settings, meta)
    elif kind == "groups":
        g = groups or system.groups()
        if g is None:
            raise ValueError(f"{system.name} declares no decomposition; pass groups")
        r = GroupClassifier.train(train.features, train.y, g.check(system.form.n_y), settings, meta)
    elif kind == "regression":
        r = Regression.train(train.features, train.y, settings, meta)
    elif kind == "knn":
        r = Knn.train(train.features, train.y, meta)
    else:
        raise ValueError(f"unknown kind {kind!r}; one of {sorted(TRAINABLE)}")
    r.save(out)
    return r


def _train_arguments(t) -> None:
    t.add_argument(
        "--kind",
        required=True,
        choices=[*sorted(TRAINABLE), "chain"],
        help="the predictor; chain: one file of trained ones (--parts) tried in turn",
    )
    t.add_argument("--minutes", type=float, default=2.0, help="training time cap (default 2)")
    t.add_argument("--hidden", type=int, nargs="+", default=[32, 32, 32], help="hidden layer widths")
    t.add_argument(
        "--groups",
        choices=["system", "step"],
        default="system",
        help="for --kind groups: the system's decomposition, or one group per step",
    )
    t.add_argument("--seed", type=int, default=0)
    t.add_argument(
        "--parts", nargs="+", default=None, metavar="FILE:K", help="--kind chain: e.g. coco.npz:10"
    )
    t.add_argument("--best-of", type=int, default=1, help="--kind chain: solve this many, keep the best")
    t.add_argument("--stop-confidence", type=float, default=None, help="--kind chain: best-of stops here")
    t.add_argument("--round-relaxation", action="store_true", help="--kind chain: then round the relaxation")
    t.add_argument("--round-after", type=int, default=None, help="--kind chain: after this many failed")


def _train(system: System, args) -> int:
    """``--out``: the predictor's file (default models/<system>/<kind>.npz)."""
    if (args.kind == "chain") != (args.parts is not None):
        raise ValueError("--kind chain takes --parts FILE:K ...; the other kinds take no --parts")
    if args.kind == "chain":
        return _chain(args)
    from coco_core.generic.dataset import require_system, system_of

    data = args.data or Path("data") / system.name
    manifest = require_system(data, system)
    out = args.out or Path("models") / system.name / f"{args.kind}.npz"
    s = MlpTrainSettings(hidden=tuple(args.hidden), minutes=args.minutes, seed=args.seed)
    groups = None
    if args.kind == "groups" and args.groups == "step":
        trained = system_of(manifest)
        groups = per_step_groups(trained.config.n_steps, trained.form.n_y // trained.config.n_steps)
    r = train_kind(args.kind, data, out, s, groups)
    print(f"{args.kind} -> {out}: {json.dumps(r.meta.get('log', {}))}", file=sys.stderr)
    return 0


def _chain(args) -> int:
    """One :class:`Chain` file of ``--parts`` with the online settings it was made for."""
    if args.out is None:
        raise ValueError("--kind chain needs --out, the chain's file")
    parts = []
    for spec in args.parts:
        path, sep, k = spec.rpartition(":")
        if not sep or not k.isdigit():
            raise ValueError(f"--parts takes FILE:K (K a positive integer), got {spec!r}")
        parts.append((load_ranker(Path(path)), int(k)))
    online = {
        "max_solves": sum(k for _, k in parts),  # every part's candidates may be tried
        "best_of": args.best_of,
        "stop_confidence": args.stop_confidence,
        "round_relaxation": args.round_relaxation,
        "round_after": args.round_after,
    }
    from coco_core.online.search import OnlineSettings

    OnlineSettings(**online)  # validated before anything is written
    Chain.of(parts, online).save(args.out)
    print(f"chain -> {args.out}", file=sys.stderr)
    return 0


#: ``python -m coco_core train --system NAME`` for a system without its own
TRAIN = Command(
    _train_arguments, _train, "the generic rankers, one a run (--out default models/<system>/<kind>.npz)"
)
