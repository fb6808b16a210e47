"""The one training loop (coco_core.learn.train_loop): each recipe's stopping and selection, the
MLP recipe against the former generic loop bit for bit, and the one numpy inference engine."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from coco_core.learn.numpy_engine import Mlp, NumpyMirror
from coco_core.learn.train_loop import MlpTrainSettings, TrainSettings, _cosine_annealing, fit_mlp, mlp, run

torch.set_num_threads(1)


def _scripted(scores, settings, seed=0):
    """``run`` on a tiny regression whose epoch scores are ``scores`` in turn; returns the
    state, the weights after each epoch and the final weights."""
    torch.manual_seed(seed)
    net = mlp(3, (4,), 1)
    X, y = torch.randn(32, 3), torch.randn(32, 1)
    seen, it = [], iter(scores)

    def snapshot(row, is_best, state):
        seen.append([p.detach().clone() for p in net.parameters()])

    state = run(
        net,
        settings,
        len(X),
        order=lambda epoch: torch.arange(len(X)),
        batches=lambda rows: (((X[rows[i : i + 8]],), y[rows[i : i + 8]]) for i in range(0, len(rows), 8)),
        loss=nn.functional.mse_loss,
        evaluate=lambda: {"score": next(it)},
        primary="score",
        on_epoch=snapshot,
    )
    return state, seen, [p.detach().clone() for p in net.parameters()]


def _same(a, b) -> bool:
    return all(torch.equal(u, v) for u, v in zip(a, b))


def test_patience_stops_and_the_best_epoch_is_kept():
    s = MlpTrainSettings(max_epochs=50, patience=2, batch_size=8, minutes=math.inf)
    state, seen, final = _scripted([0.1, 0.5, 0.3, 0.2, 0.9, 0.9], s)
    assert (state.epoch, state.stopped_by, state.best_epoch, state.best_score) == (4, "patience", 2, 0.5)
    assert _same(final, seen[1]) and not _same(final, seen[-1])
    assert [r["val_score"] for r in state.history] == [0.1, 0.5, 0.3, 0.2]


def test_select_last_keeps_the_final_epoch():
    s = MlpTrainSettings(max_epochs=50, patience=2, batch_size=8, select="last", minutes=math.inf)
    state, seen, final = _scripted([0.1, 0.5, 0.3, 0.2, 0.9], s)
    assert state.stopped_by == "patience" and state.best_epoch == 2 and state.best_state is None
    assert _same(final, seen[-1]) and not _same(final, seen[1])


def test_the_per_step_recipe_has_no_patience():
    state, seen, final = _scripted([0.5, 0.1, 0.1, 0.1, 0.1], TrainSettings(epochs=5, batch_size=8))
    assert (state.epoch, state.stopped_by, state.best_epoch) == (5, "epochs", 1)
    assert _same(final, seen[0])


def test_cosine_recipe_sets_the_rates_of_torchs_scheduler():
    for t_max in (1, 7, 40):
        opt = torch.optim.Adam([nn.Parameter(torch.zeros(1))], lr=1e-3)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, t_max)
        rates = []
        for _ in range(t_max):
            rates.append(opt.param_groups[0]["lr"])
            opt.step()
            sched.step()
        assert list(_cosine_annealing(1e-3, t_max)) == rates  # the same floats, not close ones
    s = MlpTrainSettings(max_epochs=7, schedule="cosine")
    assert s.lr_at(0, 0, 0.0, 0) == 1e-3 and s.lr_at(0, 0, 0.0, 6) == _cosine_annealing(1e-3, 7)[6]


def _former_train_mlp(X, loss_fn, n_out, metric_fn, s):
    """The generic layer's former loop, as it stood before the loops became one (the reference
    the one loop must reproduce bit for bit on runs that the clock does not stop)."""
    torch.manual_seed(s.seed)
    rng = np.random.default_rng(s.seed)
    n = len(X)
    if s.val_share > 0:
        perm = rng.permutation(n)
        n_val = max(1, int(round(s.val_share * n))) if n > 10 else 0
        val, tr = perm[:n_val], perm[n_val:]
    else:
        n_val, val, tr = 0, np.zeros(0, int), np.arange(n)
    mean, std = X[tr].mean(0), X[tr].std(0) + 1e-8
    Xt = torch.tensor((X - mean) / std, dtype=torch.float32)
    layers, width = [], X.shape[1]
    for h in s.hidden:
        layers += [nn.Linear(width, h), nn.ReLU()]
        width = h
    layers.append(nn.Linear(width, n_out))
    net = nn.Sequential(*layers)
    opt = torch.optim.Adam(net.parameters(), lr=s.lr, weight_decay=s.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, s.max_epochs) if s.schedule == "cosine" else None
    gen = torch.Generator().manual_seed(s.seed) if s.own_generator else None
    best, best_state, since, epoch = -np.inf, None, 0, 0
    tr_t = torch.tensor(tr)
    while epoch < s.max_epochs:
        epoch += 1
        net.train()
        order = tr_t[torch.randperm(len(tr_t), generator=gen)]
        for i in range(0, len(order), s.batch_size):
            idx = order[i : i + s.batch_size]
            opt.zero_grad()
            loss_fn(net(Xt[idx]), idx).backward()
            opt.step()
        if sched is not None:
            sched.step()
        net.eval()
        with torch.no_grad():
            ev = val if n_val else tr
            score = float(metric_fn(net(Xt[torch.tensor(ev)]), torch.tensor(ev)))
        if score > best:
            best, since = score, 0
            if s.select == "best":
                best_state = [p.detach().clone() for p in net.parameters()]
        else:
            since += 1
        if since >= s.patience:
            break
    if best_state is not None:
        with torch.no_grad():
            for p, b in zip(net.parameters(), best_state):
                p.copy_(b)
    lin = [m for m in net if isinstance(m, nn.Linear)]
    return [m.weight.detach().numpy().T.astype(float).copy() for m in lin], epoch, best


@pytest.mark.parametrize(
    "recipe",
    [
        dict(patience=3, max_epochs=60, seed=2),  # the cart-pole's: constant, best, patience
        dict(max_epochs=6, val_share=0.0, schedule="cosine", select="last", own_generator=True, seed=5),
    ],
)
def test_mlp_recipe_reproduces_the_former_loop(recipe):
    rng = np.random.default_rng(1)
    X = rng.standard_normal((300, 4))
    labels = torch.tensor((X[:, 0] + 0.3 * rng.standard_normal(300) > 0).astype(int))

    def loss(out, idx):
        return nn.functional.cross_entropy(out, labels[idx])

    def acc(out, idx):
        return (out.argmax(1) == labels[idx]).float().mean()

    s = MlpTrainSettings(hidden=(16, 16), minutes=math.inf, batch_size=32, **recipe)
    W, epochs, best = _former_train_mlp(X, loss, 2, acc, s)
    net, log = fit_mlp(X, loss, 2, acc, s)
    assert (log["epochs"], log["val_metric"]) == (epochs, best)
    assert all(a.tobytes() == b.tobytes() for a, b in zip(W, net.W)) and len(W) == len(net.W) == 3
    if recipe["max_epochs"] == 60:
        assert epochs < 60  # patience, not the epoch budget, stopped it


def test_mlp_and_the_mirror_run_one_engine():
    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.body = mlp(5, (7, 6), 3)

        def mirror_layers(self):
            return (), self.body

    torch.manual_seed(0)
    net = Net()
    x = np.random.default_rng(0).standard_normal((4, 5)).astype(np.float32)
    z = Mlp.from_torch(net.body, np.zeros(5), np.ones(5))(x)
    want = z - z.max(axis=1, keepdims=True)
    want = want - np.log(np.exp(want).sum(axis=1, keepdims=True))
    assert NumpyMirror(net)(x).tobytes() == want.tobytes()
    with torch.no_grad():
        np.testing.assert_allclose(z, net.body(torch.from_numpy(x)).numpy(), rtol=1e-5, atol=1e-6)


def test_settings_are_validated_and_the_rankers_load_without_torch():
    for bad in (
        {"hidden": (0,)},
        {"patience": 0},
        {"minutes": -1.0},
        {"minutes": 0},
        {"own_generator": 1},
        {"lr": "1e-3"},
        {"seed": -1},  # numpy's generators take no negative seed: refused here, not in fit_mlp
    ):
        with pytest.raises(ValueError, match=next(iter(bad))):
            MlpTrainSettings(**bad)
    assert MlpTrainSettings(max_epochs=np.int64(5), minutes=1).to_dict()["max_epochs"] == 5
    code = (
        "import sys; import coco_core.generic.predictors, coco_core.learn.train_loop; "
        "sys.exit('torch' in sys.modules)"
    )
    root = Path(__file__).resolve().parents[1]
    assert subprocess.run([sys.executable, "-c", code], cwd=root, check=False).returncode == 0
