"""Strategies of a solved problem, as the paper and mlopt define them: the optimal binaries
y* and the set of inequality rows tight at the optimum; and the dictionary of classes.

CoCo classifies over whole assignments y* (the authors' cart-pole and grasping classifiers);
the tight set is reported beside it (how many distinct (y*, tight set) pairs appear), since
pinning y* alone already reproduces the optimum of its problem. With a decomposition
(:class:`coco_core.systems.Groups`), each group of binaries has its own dictionary.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass

import numpy as np

from coco_core.systems.base import StandardForm, Vectors

#: a row counts as tight when its slack is within this of zero, relative to 1 + |b|
TIGHT_TOL = 1e-6


def keys(y: np.ndarray) -> list[bytes]:
    """Each row of y (n, n_y) as a hashable key."""
    y = np.asarray(y, dtype=np.uint8).reshape(len(y), -1)
    return [row.tobytes() for row in np.packbits(y, axis=1)]


def tight_rows(
    form: StandardForm, v: Vectors, z: np.ndarray, y: np.ndarray, tol: float = TIGHT_TOL
) -> np.ndarray:
    """Boolean per inequality row and per finite bound (lb then ub): tight at (z, y)."""
    slack = v.b_in - form.A_in @ z - form.B_in @ y
    rows = slack <= tol * (1 + np.abs(v.b_in))
    lo = np.isfinite(form.lb) & (z - form.lb <= tol * (1 + np.abs(form.lb)))
    hi = np.isfinite(form.ub) & (form.ub - z <= tol * (1 + np.abs(form.ub)))
    return np.concatenate([rows, lo, hi])


def growth(keys_in_order: list, sizes) -> list[dict]:
    """Distinct strategies and the Good-Turing unseen mass among the first N draws, per N."""
    out = []
    for n in sizes:
        head = keys_in_order[:n]
        c = Counter(head)
        out.append(
            {
                "n": len(head),
                "distinct": len(c),
                "unseen_mass": float(sum(v == 1 for v in c.values()) / max(1, len(head))),
            }
        )
    return out


@dataclass
class StrategyDictionary:
    """Classes of strategies sorted by training frequency (descending; ties by key), so class
    ids are deterministic. ``pins[c]`` is class c's binaries (the first training row with its
    key); ``keys[c]`` its key: by default the bits of the pin, or whatever key a system gives
    its strategies (the free-flyer: the mask of faces a per-obstacle strategy relaxes)."""

    pins: np.ndarray  # (n_classes, ...) int8
    counts: np.ndarray  # (n_classes,)
    keys: list | None = None

    def __post_init__(self) -> None:
        pins = np.asarray(self.pins, dtype=np.int8)
        self.pins = pins.reshape(len(self.counts), -1) if pins.ndim < 2 else pins
        if self.keys is None:
            self.keys = keys(self.pins)
        self._lookup = {k: c for c, k in enumerate(self.keys)}

    def __len__(self) -> int:
        return len(self.counts)

    @classmethod
    def fit(cls, y: np.ndarray, row_keys: list | None = None) -> StrategyDictionary:
        """From training rows y (n, ...) and, optionally, each row's strategy key."""
        y = np.asarray(y, dtype=np.int8)
        ks = keys(y) if row_keys is None else list(row_keys)
        counts = Counter(ks)
        first = {}
        for i, k in enumerate(ks):
            first.setdefault(k, i)
        order = sorted(counts, key=lambda k: (-counts[k], k))
        pins = np.stack([y[first[k]] for k in order]) if order else np.zeros((0, *y.shape[1:]), np.int8)
        return cls(pins, np.array([counts[k] for k in order]), None if row_keys is None else order)

    def label_keys(self, ks) -> np.ndarray:
        """Class ids of strategy keys; -1 where the strategy was never seen in training."""
        return np.array([self._lookup.get(k, -1) for k in ks], dtype=np.int64)

    def labels(self, y: np.ndarray) -> np.ndarray:
        """Class ids of assignments; -1 where the assignment was never seen in training."""
        return self.label_keys(keys(y))

    def assignment(self, classes: np.ndarray) -> np.ndarray:
        """The pins of the given classes (one per group)."""
        return self.pins[np.asarray(classes)]

    def good_turing_unseen(self) -> float:
        """Good-Turing estimate of the probability mass of strategies absent from training."""
        return float(np.sum(self.counts == 1) / max(1, np.sum(self.counts)))

    def to_dict(self) -> dict:
        return {"pins": self.pins.tolist(), "counts": self.counts.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> StrategyDictionary:
        return cls(np.array(d["pins"], dtype=np.int8), np.array(d["counts"], dtype=np.int64))

    def save(self, path) -> None:
        with open(path, "w") as f:
            json.dump(self.to_dict(), f)

    @classmethod
    def load(cls, path) -> StrategyDictionary:
        with open(path) as f:
            return cls.from_dict(json.load(f))


def growth_table(data, split: str = "train", steps: int = 12):
    """Distinct strategies (y*, and y* with its tight set) and the Good-Turing unseen mass
    among the first N problems of a split, for N on a log grid up to the split's size; and
    how many problems of the test split have a y* never seen in training."""
    import pandas as pd

    from coco_core.generic.dataset import load_problems

    probs, system = load_problems(data, split)
    ky = keys(probs.y)
    kt = []
    for i in range(len(probs)):
        th = probs.theta_at(i)
        v = system.vectors(th)
        tight = tight_rows(system.form, v, probs.z[i], probs.y[i].astype(float))
        kt.append(ky[i] + np.packbits(tight).tobytes())
    n = len(probs)
    sizes = sorted({int(round(v)) for v in np.geomspace(min(50, n), n, steps)} | {n}) if n else []
    rows = []
    for a, b in zip(growth(ky, sizes), growth(kt, sizes)):
        rows.append(
            {
                "n": a["n"],
                "distinct_y": a["distinct"],
                "unseen_mass_y": a["unseen_mass"],
                "distinct_y_tight": b["distinct"],
                "unseen_mass_y_tight": b["unseen_mass"],
            }
        )
    return pd.DataFrame(rows)


def extrapolate(table, target: float = 0.01) -> dict:
    """A power law m(N) = a N^-b fitted (log-log least squares) to the unseen mass of y* over
    the larger half of the grid, and the N where it would reach ``target``: a sizing estimate
    for the training split, not a measurement."""
    t = table[table["unseen_mass_y"] > 0]
    t = t[t["n"] >= t["n"].median()] if len(t) >= 4 else t
    if len(t) < 2:
        return {}
    slope, icpt = np.polyfit(np.log(t["n"]), np.log(t["unseen_mass_y"]), 1)
    if slope >= 0:
        return {"unseen_fit_slope": float(slope)}
    n_target = float(np.exp((np.log(target) - icpt) / slope))
    return {"unseen_fit_slope": float(slope), f"n_for_unseen_{target:g}": round(n_target)}


def test_coverage(data) -> dict:
    """Share of test problems whose y* is in the training dictionary (what a perfect
    global classifier could reach)."""
    from coco_core.generic.dataset import load_problems

    train, _ = load_problems(data, "train")
    test, _ = load_problems(data, "test")
    d = StrategyDictionary.fit(train.y)
    seen = d.labels(test.y) >= 0
    return {
        "n_train": len(train),
        "n_test": len(test),
        "n_classes": len(d),
        "test_seen_share": float(seen.mean()),
    }


def main(argv: list[str] | None = None) -> int:
    import argparse
    from pathlib import Path

    ap = argparse.ArgumentParser(
        prog="python -m coco_core.generic.strategies", description="strategy counts of a dataset as N grows"
    )
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True, help="CSV; a .json beside it gets the test coverage")
    args = ap.parse_args(argv)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    table = growth_table(args.data)
    table.to_csv(args.out, index=False, float_format="%.5f")
    info = {**test_coverage(args.data), **extrapolate(table)}
    args.out.with_suffix(".json").write_text(json.dumps(info, indent=1))
    print(table.to_string(index=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
