"""Training of the grasping predictors (torch, one thread): the CoCo classifier over strategies
and the regression baseline on y. Saved as plain arrays (``.npz``) plus the training record;
inference runs in numpy (:class:`coco_core.systems.grasping.online.NumpyMLP`)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from coco_core.files import check_sha256, write_sha256
from coco_core.systems.grasping.online import NumpyMLP, features


def _mlp(n_in: int, n_out: int, hidden: tuple[int, ...]):
    import torch.nn as nn

    layers, k = [], n_in
    for h in hidden:
        layers += [nn.Linear(k, h), nn.ReLU()]
        k = h
    layers.append(nn.Linear(k, n_out))
    return nn.Sequential(*layers)


def train_mlp(
    X: np.ndarray,
    target: np.ndarray,
    kind: str,
    n_out: int,
    seed: int,
    hidden=(128, 128),
    epochs: int = 150,
    batch: int = 256,
    lr: float = 1e-3,
    Xval=None,
    tval=None,
) -> tuple[NumpyMLP, dict]:
    """kind "classify" (target: class index, cross-entropy) or "multilabel" (target: y in
    {0,1}^n, logistic loss). Returns the network and its record (losses, seed, time)."""
    import torch

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    mean, std = X.mean(0), X.std(0) + 1e-8
    net = _mlp(X.shape[1], n_out, tuple(hidden))
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs)
    Xt = torch.tensor((X - mean) / std, dtype=torch.float32)
    if kind == "classify":
        tt = torch.tensor(target, dtype=torch.long)
        lossf = torch.nn.CrossEntropyLoss()
    elif kind == "multilabel":
        tt = torch.tensor(target, dtype=torch.float32)
        lossf = torch.nn.BCEWithLogitsLoss()
    else:
        raise ValueError(f"kind must be 'classify' or 'multilabel', got {kind!r}")
    gen = torch.Generator().manual_seed(seed)
    t0 = time.perf_counter()
    losses = []
    for _ in range(epochs):
        perm = torch.randperm(len(Xt), generator=gen)
        tot = 0.0
        for k in range(0, len(Xt), batch):
            idx = perm[k : k + batch]
            opt.zero_grad()
            loss = lossf(net(Xt[idx]), tt[idx])
            loss.backward()
            opt.step()
            tot += float(loss.detach()) * len(idx)
        sched.step()
        losses.append(tot / len(Xt))
    lin = [m for m in net if isinstance(m, torch.nn.Linear)]
    out = NumpyMLP(
        [m.weight.detach().numpy() for m in lin], [m.bias.detach().numpy() for m in lin], mean, std
    )
    rec = {
        "kind": kind,
        "seed": seed,
        "hidden": list(hidden),
        "epochs": epochs,
        "batch": batch,
        "lr": lr,
        "train_s": time.perf_counter() - t0,
        "final_loss": losses[-1],
        "n_train": len(X),
    }
    if Xval is not None:
        s = out(Xval)
        rec["val_accuracy"] = (
            float((s.argmax(1) == tval).mean())
            if kind == "classify"
            else float(((s > 0) == (tval > 0.5)).all(1).mean())
        )
    return out, rec


def save(net: NumpyMLP, path: Path, record: dict, extra: dict | None = None) -> None:
    arrays = {f"W{k}": w for k, w in enumerate(net.W)} | {f"b{k}": b for k, b in enumerate(net.b)}
    arrays |= {"mean": net.mean, "std": net.std} | (extra or {})
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)
    write_sha256(path)  # checked by load
    path.with_suffix(".json").write_text(json.dumps(record, indent=1) + "\n")


def load(path: Path) -> tuple[NumpyMLP, dict]:
    check_sha256(path)  # a corrupt or replaced file is refused before it is parsed
    z = np.load(path, allow_pickle=False)
    n = sum(1 for k in z.files if k.startswith("W"))
    net = NumpyMLP([z[f"W{k}"] for k in range(n)], [z[f"b{k}"] for k in range(n)], z["mean"], z["std"])
    return net, {k: z[k] for k in z.files if not k.startswith(("W", "b")) and k not in ("mean", "std")}


__all__ = ["features", "load", "save", "train_mlp"]
