"""Grasping's predictors on the generic stack: the recipe the one training loop runs for them,
how their rankers are made, and the one-time converter of the checkpoints written before.

CoCo is a :class:`~coco_core.generic.predictors.ValueRanked` file: the classifier over the
strategy dictionary (the distinct optimal sets of the training split, by first appearance)
with each strategy's a*(S) cached, so its top 10 are ranked by w'a*(S); the same network run
alone (:func:`top1`) is the authors' one solve. The regression baseline is a
:class:`~coco_core.generic.predictors.Regression` capped at K contacts.

``python -m coco_core.systems.grasping.learn convert FILE.npz ...`` rewrites checkpoints of
the former format (arrays W<k> (out, in), b<k>, mean, std and, for CoCo, the strategy table
beside them; no metadata) as generic predictor files, in place; files already converted are
left alone. The networks' outputs are unchanged (the weights are stored transposed, bit for
bit).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from coco_core.files import check_sha256
from coco_core.generic.predictors import GlobalClassifier, Regression, ValueRanked, _ce_fns
from coco_core.generic.strategies import StrategyDictionary
from coco_core.learn.numpy_engine import Mlp
from coco_core.learn.train_loop import MlpTrainSettings, fit_mlp
from coco_core.systems.grasping.system import GraspingSystem

#: CoCo's pool: the classifier's top 10 strategies, ranked by w'a*(S)
POOL = 10
#: the online settings the files are made for: no budget (answers are timed, never cut off);
#: CoCo tries its ranked pool in order, the regression its one candidate
ONLINE_COCO = {"max_solves": POOL, "time_budget": float("inf")}
ONLINE_ONE = {"max_solves": 1, "time_budget": float("inf")}


def recipe(seed: int, epochs: int = 40) -> MlpTrainSettings:
    """The grasping recipe: (128, 128) ReLU, Adam 1e-3 with cosine annealing for a fixed
    number of epochs on every training row, the last epoch's weights."""
    return MlpTrainSettings(
        hidden=(128, 128),
        minutes=float("inf"),
        max_epochs=epochs,
        batch_size=256,
        lr=1e-3,
        weight_decay=0.0,
        seed=seed,
        val_share=0.0,
        patience=epochs + 1,
        schedule="cosine",
        select="last",
        own_generator=True,
    )


def features(system: GraspingSystem, W: np.ndarray) -> np.ndarray:
    """The system's features of each row of W."""
    return np.stack([system.features({"w": w}) for w in np.atleast_2d(W)])


def pins_of(sets: np.ndarray, n_points: int) -> np.ndarray:
    """y (n_sets, n_points) of contact sets (rows of contact indices)."""
    y = np.zeros((len(sets), n_points), np.int8)
    for r, s in enumerate(sets):
        y[r, np.asarray(s, int)] = 1
    return y


def meta_of(system: GraspingSystem, online: dict, record: dict) -> dict:
    return {"system": system.name, "config": system.config_dict(), "online": online, "record": record}


def coco(system, net: Mlp, sets: np.ndarray, reach: np.ndarray, counts, record: dict) -> ValueRanked:
    """The CoCo file's ranker: the network over ``sets`` (its classes, in order), a*(S) cached."""
    d = StrategyDictionary(pins_of(sets, system.cfg.n_points), np.asarray(counts, np.int64))
    meta = meta_of(system, ONLINE_COCO, record) | {"pool": POOL}
    return ValueRanked(d, np.ascontiguousarray(reach, float), meta, net)


def top1(ranked: ValueRanked) -> GlobalClassifier:
    """The same network's most likely strategy alone (the authors' CoCo: one pinned solve)."""
    return GlobalClassifier(ranked.dictionary, ranked.net, {**ranked.meta, "online": ONLINE_ONE})


def regression(system, net: Mlp, record: dict) -> Regression:
    return Regression(net, meta_of(system, ONLINE_ONE, record) | {"max_ones": system.cfg.max_contacts})


def train_coco(system, X, classes, sets, reach, seed: int, epochs: int, Xval, vclasses) -> ValueRanked:
    """CoCo trained on (features, class) by the MLP recipe; the record carries the
    validation accuracy (unseen validation strategies count as misses)."""
    loss, acc = _ce_fns(classes, len(sets))
    s = recipe(seed, epochs)
    net, log = fit_mlp(X, loss, len(sets), acc, s)
    record = {
        "kind": "classify",
        "train": s.to_dict(),
        "log": log,
        "val_accuracy": float((net(Xval).argmax(1) == vclasses).mean()),
    }
    return coco(system, net, sets, reach, np.bincount(classes, minlength=len(sets)), record)


def train_regression(system, X, Y, seed: int, epochs: int, Xval, Yval) -> Regression:
    r = Regression.train(X, Y, recipe(seed, epochs), {})
    record = {
        "kind": "multilabel",
        "train": r.meta["train"],
        "log": r.meta["log"],
        "val_accuracy": float(((r.net(Xval) > 0) == (Yval > 0.5)).all(1).mean()),
    }
    return regression(system, r.net, record)


# ---- the former checkpoint format


def convert(path: Path) -> bool:
    """Rewrite one checkpoint of the former format as a generic predictor file (in place, its
    sha256 sidecar rewritten); False when it already is one. The training record beside it
    (``.json``) goes into the file's metadata and stays where it is."""
    path = Path(path)
    check_sha256(path)
    with np.load(path, allow_pickle=False) as z:
        a = {k: z[k] for k in z.files}
    if "meta" in a:
        return False
    n = sum(1 for k in a if k.startswith("W"))
    # W (out, in) C-order transposed is (in, out) F-order: saved and loaded as is, h @ W runs
    # the same product as the former h @ W.T
    net = Mlp([a[f"W{k}"].T for k in range(n)], [a[f"b{k}"] for k in range(n)], a["mean"], a["std"])
    side = path.with_suffix(".json")
    record = json.loads(side.read_text()) if side.exists() else {}
    dist = record.get("dist") or path.stem.rpartition("_")[2]
    system = GraspingSystem(w_dist=dist)
    if "sets" in a:
        r = coco(system, net, a["sets"].astype(int), a["reach"], np.zeros(len(a["sets"]), np.int64), record)
    else:
        r = regression(system, net, record)
    r.save(path)
    return True


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m coco_core.systems.grasping.learn", description=__doc__.split("\n")[0]
    )
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("convert", help="rewrite former-format checkpoints as generic predictor files")
    c.add_argument("files", type=Path, nargs="+")
    args = ap.parse_args(argv)
    for f in args.files:
        print(f"{f}: {'converted' if convert(f) else 'already a generic predictor file'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
