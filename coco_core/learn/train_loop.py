"""The one training loop of every torch predictor: its two recipes, its resumable state, its hosts.

:func:`run` is the loop: Adam over minibatches in a fresh order each epoch, at the learning
rate the recipe gives each step; it stops when the epochs or the wall clock run out or, where
the recipe has patience, when the primary validation score has not improved for that many
epochs, and ends with the weights of the best epoch by that score (or of the last, where the
recipe says so). What a sample, a batch, a loss and a score are, the caller gives as hooks.

Two recipes, two frozen settings classes the loop reads alike (``epochs``, ``batch_size``,
``lr``, ``weight_decay``, ``max_seconds``, ``patience``, ``select``, ``lr_at``):

- :class:`TrainSettings`: linear warm-up, then a cosine per step by the more used-up budget; no
  patience; the best epoch. The free-flyer's predictors train so through :class:`TorchFit`.
- :class:`MlpTrainSettings`: a constant or per-epoch cosine-annealed learning rate, patience,
  the best or the last epoch, with the network (``hidden``), its seed and the held-out share.
  The numpy MLP rankers of the generic layer and grasping train so through :func:`fit_mlp`.

Nothing here knows a system. torch is imported when training starts, so that the settings and
the numpy rankers that record them load without it.
"""

from __future__ import annotations

import copy
import math
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np

from coco_core import checks
from coco_core.learn.numpy_engine import Mlp

if TYPE_CHECKING:
    import torch
    from torch import nn


@dataclass(frozen=True)
class TrainSettings(checks.Plain):
    """The per-step recipe: Adam (L2 weight decay, as the reference), budget, schedule.

    The learning rate warms up linearly, then follows a cosine to ``final_lr_ratio * lr``;
    progress is whichever budget (epochs or ``max_seconds``) is more used up, so a wall-clock
    cap still ends training at a low learning rate. No patience; the best epoch is kept.
    """

    epochs: int = 20
    batch_size: int = 512
    lr: float = 2e-3
    weight_decay: float = 1e-5
    max_seconds: float | None = None
    warmup_steps: int = 200
    final_lr_ratio: float = 0.02

    #: what the loop reads of every recipe, fixed in this one (class attributes, not fields)
    patience = None
    select = "best"

    def __post_init__(self) -> None:
        # numpy numbers are accepted; True, strings and None are refused (see coco_core.checks)
        for name, minimum in (("epochs", 1), ("batch_size", 1), ("warmup_steps", 0)):
            object.__setattr__(self, name, checks.integer(name, getattr(self, name), minimum))
        for name in ("lr", "weight_decay", "final_lr_ratio"):
            object.__setattr__(self, name, checks.number(name, getattr(self, name), 0.0))
        if self.max_seconds is not None:
            seconds = checks.number("max_seconds", self.max_seconds, 0.0, allow_inf=True)
            object.__setattr__(self, "max_seconds", seconds)

    def lr_at(self, step: int, total_steps: int, elapsed: float, epoch: int) -> float:
        """Linear warm-up (at most 5 % of the steps), then cosine decay by the more advanced budget."""
        warmup = min(self.warmup_steps, total_steps // 20)
        if step < warmup:
            return self.lr * (step + 1) / warmup
        progress = (step - warmup) / max(1, total_steps - warmup)
        if self.max_seconds:
            progress = max(progress, elapsed / self.max_seconds)
        cos = 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))
        return self.lr * (self.final_lr_ratio + (1.0 - self.final_lr_ratio) * cos)


@dataclass(frozen=True)
class MlpTrainSettings:
    """The per-epoch recipe of a ReLU MLP on standardised features (:func:`fit_mlp`).

    Training stops at ``minutes``, ``max_epochs`` or after ``patience`` epochs without a better
    validation score; a run stopped by patience or epochs is deterministic (seeded by ``seed``).
    """

    hidden: tuple[int, ...] = (32, 32, 32)
    minutes: float = 2.0
    max_epochs: int = 2000
    batch_size: int = 128
    lr: float = 1e-3
    weight_decay: float = 1e-5
    seed: int = 0
    #: the share of rows held out to score the epochs; 0 trains on every row and scores those
    val_share: float = 0.1
    patience: int = 200
    #: "constant" learning rate, or "cosine" annealing to 0 over ``max_epochs``
    schedule: str = "constant"
    #: keep the "best" validation epoch's weights, or the "last" epoch's
    select: str = "best"
    #: shuffle from a generator of its own seeded by ``seed`` (grasping's recipe) instead of
    #: torch's global stream (the cart-pole's)
    own_generator: bool = False

    def __post_init__(self) -> None:
        hidden = self.hidden if isinstance(self.hidden, (tuple, list)) else (self.hidden,)
        object.__setattr__(self, "hidden", tuple(checks.integer("hidden", h, 1) for h in hidden))
        for name, minimum in (("max_epochs", 1), ("batch_size", 1), ("patience", 1), ("seed", 0)):
            object.__setattr__(self, name, checks.integer(name, getattr(self, name), minimum))
        for name in ("lr", "weight_decay"):
            object.__setattr__(self, name, checks.number(name, getattr(self, name), 0.0))
        object.__setattr__(self, "minutes", checks.number("minutes", self.minutes, 0.0, allow_inf=True))
        if self.minutes == 0:
            raise ValueError("minutes must be a number > 0 (inf for no wall-clock limit), got 0")
        object.__setattr__(self, "own_generator", checks.flag("own_generator", self.own_generator))
        checks.choice("schedule", self.schedule, ("constant", "cosine"))
        checks.choice("select", self.select, ("best", "last"))
        if not 0 <= checks.number("val_share", self.val_share) < 1:
            raise ValueError(f"val_share must be in [0, 1), got {self.val_share!r}")
        lrs = _cosine_annealing(self.lr, self.max_epochs) if self.schedule == "cosine" else ()
        object.__setattr__(self, "_epoch_lrs", lrs)

    @property
    def epochs(self) -> int:
        return self.max_epochs

    @property
    def max_seconds(self) -> float:
        return 60.0 * self.minutes

    def to_dict(self) -> dict:
        return {
            f.name: list(self.hidden) if f.name == "hidden" else getattr(self, f.name) for f in fields(self)
        }

    def lr_at(self, step: int, total_steps: int, elapsed: float, epoch: int) -> float:
        return self.lr if self.schedule == "constant" else self._epoch_lrs[min(epoch, self.max_epochs - 1)]


def _cosine_annealing(lr: float, t_max: int) -> tuple[float, ...]:
    """The learning rate of each epoch under torch's ``CosineAnnealingLR(T_max=t_max)`` stepped
    once per epoch: its recursive form, so each rate is the same float torch would set."""
    out = [lr]
    for e in range(1, t_max):
        ratio = (1 + math.cos(math.pi * e / t_max)) / (1 + math.cos(math.pi * (e - 1) / t_max))
        out.append(ratio * (out[-1] - 0.0) + 0.0)  # eta_min = 0.0, as torch adds it
    return tuple(out)


@dataclass
class FitState:
    """Everything needed to continue an interrupted ``fit``: stored in the "last" checkpoint."""

    epoch: int = 0
    step: int = 0
    elapsed: float = 0.0
    best_score: float = -math.inf
    best_epoch: int = 0
    best_state: dict | None = None
    optimizer: dict | None = None
    history: list | None = None
    stopped_by: str = ""

    def to_dict(self) -> dict:
        return asdict(self)


Settings = TrainSettings | MlpTrainSettings
EpochHook = Callable[[dict, bool, FitState], None]
BatchHook = Callable[[float], None]
Batch = tuple[tuple["torch.Tensor", ...], "torch.Tensor"]


def run(
    net: nn.Module,
    s: Settings,
    n: int,
    order: Callable[[int], Any],
    batches: Callable[[Any], Iterable[Batch]],
    loss: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    evaluate: Callable[[], dict[str, float]],
    primary: str,
    state: FitState | None = None,
    on_batch: BatchHook | None = None,
    on_epoch: EpochHook | None = None,
) -> FitState:
    """Train ``net`` on ``n`` samples; returns the state (resumable from ``state``).

    Each epoch ``order(epoch)`` gives the samples' order and ``batches(order)`` their
    ``(inputs, target)`` batches, ``loss(net(*inputs), target)`` is minimised, and
    ``evaluate()`` scores the epoch (``primary`` the score to maximise). ``on_epoch(row,
    is_best, state)`` runs after every epoch with its learning-curve row, while the net holds
    that epoch's weights.
    """
    import torch

    state = state or FitState(history=[])
    state.stopped_by = ""
    opt = torch.optim.Adam(net.parameters(), lr=s.lr, weight_decay=s.weight_decay)
    if state.optimizer is not None:
        opt.load_state_dict(state.optimizer)
    total = s.epochs * math.ceil(n / s.batch_size)
    eval_time = 0.0
    while not _stop(state, s, eval_time):
        t0 = time.perf_counter() - state.elapsed
        rows = batches(order(state.epoch))
        train_loss, n_batches = _epoch(net, s, opt, loss, rows, state, total, t0, eval_time, on_batch)
        if n_batches == 0:
            break
        t_eval = time.perf_counter()
        net.eval()
        scores = evaluate()
        eval_time = time.perf_counter() - t_eval
        state.epoch += 1
        state.elapsed = time.perf_counter() - t0
        row = {"epoch": state.epoch, "train_loss": train_loss, **{f"val_{k}": v for k, v in scores.items()}}
        row["seconds"] = state.elapsed
        state.history.append(row)
        is_best = scores[primary] > state.best_score
        if is_best:
            state.best_score, state.best_epoch = scores[primary], state.epoch
            if s.select == "best":
                state.best_state = copy.deepcopy(net.state_dict())
        state.optimizer = opt.state_dict()
        if on_epoch is not None:
            on_epoch(row, is_best, state)
    if state.best_state is not None:
        net.load_state_dict(state.best_state)
    net.eval()
    return state


def _stop(state: FitState, s: Settings, eval_time: float) -> bool:
    """Before an epoch: out of epochs, out of patience, or (after the first) out of time."""
    if state.epoch >= s.epochs:
        state.stopped_by = "epochs"
    elif s.patience is not None and state.epoch - state.best_epoch >= s.patience:
        state.stopped_by = "patience"
    elif state.epoch and s.max_seconds and state.elapsed + eval_time >= s.max_seconds:
        state.stopped_by = "max_seconds"
    return bool(state.stopped_by)


def _epoch(net, s, opt, loss_fn, batches, state, total, t0, eval_time, on_batch) -> tuple[float, int]:
    """One pass over the batches; stops early (after at least one step) when the wall-clock
    budget, less the time the last evaluation took, is spent."""
    net.train()
    total_loss, n_seen, n_batches = 0.0, 0, 0
    for inputs, target in batches:
        elapsed = time.perf_counter() - t0
        if s.max_seconds and n_batches and elapsed + eval_time >= s.max_seconds:
            state.stopped_by = "max_seconds"
            break
        for group in opt.param_groups:
            group["lr"] = s.lr_at(state.step, total, elapsed, state.epoch)
        loss = loss_fn(net(*inputs), target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        state.step += 1
        value = float(loss.detach())
        total_loss += value * len(target)
        n_seen += len(target)
        n_batches += 1
        if on_batch is not None:
            on_batch(value)
    return total_loss / max(1, n_seen), n_batches


def mlp(n_in: int, hidden: tuple[int, ...], n_out: int) -> nn.Sequential:
    """ReLU feed-forward net: n_in -> hidden... -> n_out (logits)."""
    from torch import nn

    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(n_in, width), nn.ReLU()]
        n_in = width
    layers.append(nn.Linear(n_in, n_out))
    return nn.Sequential(*layers)


def fit_mlp(X: np.ndarray, loss_fn, n_out: int, metric_fn, s: MlpTrainSettings) -> tuple[Mlp, dict]:
    """:func:`run` with the MLP recipe: a ReLU MLP on standardised ``X``; returns it as a numpy
    :class:`~coco_core.learn.numpy_engine.Mlp` and a training log. ``loss_fn(out, idx)`` and
    ``metric_fn(out, idx)`` index the targets themselves. ``val_share = 0`` trains on every row
    (the metric is then the training one)."""
    import torch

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
    net = mlp(X.shape[1], s.hidden, n_out)
    gen = torch.Generator().manual_seed(s.seed) if s.own_generator else None
    tr_t, ev_t = torch.tensor(tr), torch.tensor(val if n_val else tr)

    def order(epoch: int) -> torch.Tensor:
        return tr_t[torch.randperm(len(tr_t), generator=gen)]

    def batches(rows: torch.Tensor) -> Iterator[Batch]:
        for i in range(0, len(rows), s.batch_size):
            idx = rows[i : i + s.batch_size]
            yield (Xt[idx],), idx

    def evaluate() -> dict[str, float]:
        with torch.no_grad():
            return {"metric": float(metric_fn(net(Xt[ev_t]), ev_t))}

    state = run(net, s, len(tr), order, batches, loss_fn, evaluate, "metric")
    log = {
        "epochs": state.epoch,
        "seconds": round(state.elapsed, 1),
        "val_metric": state.best_score,
        "final_loss": state.history[-1]["train_loss"] if state.history else 0.0,
        "n_train": len(tr),
        "n_val": n_val,
    }
    return Mlp.from_torch(net, mean, std), log


class TorchFit:
    """:func:`run` with the per-step recipe, as a mixin for a predictor holding a torch module
    ``self.net``.

    The host class defines the samples (``_samples``: arrays built once per dataset), how a batch
    of sample indices becomes tensors (``_batch``), the network (``_build``), the loss, and
    additive per-batch statistics (``_stats``) from which ``_metrics`` computes the scores; it
    provides ``seed``, ``info``, ``primary_metric``, ``train_settings()`` and ``prepare(train)``.
    """

    net: nn.Module | None

    def _build(self) -> nn.Module:
        raise NotImplementedError

    def _samples(self, data: Any) -> dict:
        raise NotImplementedError

    def _batch(self, samples: dict, idx: np.ndarray) -> Batch:
        raise NotImplementedError

    def _loss(self, out: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _stats(self, out: torch.Tensor, target: torch.Tensor) -> dict[str, float]:
        raise NotImplementedError

    def _metrics(self, sums: dict[str, float]) -> dict[str, float]:
        raise NotImplementedError

    def n_parameters(self) -> int:
        return 0 if self.net is None else sum(p.numel() for p in self.net.parameters())

    def ensure_built(self, train: Any) -> None:
        """Prepare and build the network unless a loaded checkpoint already did."""
        import torch

        if self.net is None:
            self.prepare(train)
            torch.manual_seed(self.seed)
            self.net = self._build()

    def _state(self) -> dict:
        return {"net": self.net.state_dict() if self.net is not None else None}

    def _set_state(self, state: dict) -> None:
        import torch

        torch.manual_seed(self.seed)
        self.net = self._build()
        self.net.load_state_dict(state["net"])
        self.net.eval()

    def evaluate(self, data: Any, batch_size: int = 1024) -> dict[str, float]:
        """Scores on a dataset (loss and the kind's metrics)."""
        import torch

        if self.net is None:
            raise RuntimeError("model is not trained")
        self.net.eval()
        with torch.inference_mode():
            samples = self._samples(data)
            sums: Counter = Counter()
            for start in range(0, samples["n"], batch_size):
                idx = np.arange(start, min(start + batch_size, samples["n"]))
                inputs, target = self._batch(samples, idx)
                sums.update(self._stats(self.net(*inputs), target))
        return self._metrics(dict(sums))

    def fit(
        self,
        train: Any,
        val: Any | None = None,
        settings: TrainSettings | None = None,
        on_batch: BatchHook | None = None,
        on_epoch: EpochHook | None = None,
        resume: FitState | None = None,
    ) -> FitState:
        """Train; keeps (and ends with) the weights of the best epoch by the primary val metric.

        ``on_epoch(row, is_best, state)`` runs after every epoch with its learning-curve row,
        while the model holds that epoch's weights; ``resume`` continues from a saved
        :class:`FitState`. Batches are assembled (rendered) one ahead in a helper thread.
        """
        import torch

        # Weight decay drives unused weights into float32 subnormals, and matmuls over those run
        # far slower on x86; flushing them to zero costs nothing in accuracy. Restored after
        # training. (The MLP recipe does not flush: its committed rankers were trained without.)
        flushing = torch.set_flush_denormal(True)
        try:
            s = settings or self.train_settings()
            self.ensure_built(train)
            samples = self._train_samples(train)
            self.info["train_settings"] = s.to_dict()
            seed, n = self.seed, samples["n"]
            return run(
                self.net,
                s,
                n,
                order=lambda epoch: np.random.default_rng([seed, epoch]).permutation(n),
                batches=lambda perm: self._prefetch(samples, perm, s.batch_size),
                loss=self._loss,
                evaluate=lambda: self.evaluate(val if val is not None else train),
                primary=self.primary_metric,
                state=resume,
                on_batch=on_batch,
                on_epoch=on_epoch,
            )
        finally:
            self._weights_changed()
            if flushing:
                torch.set_flush_denormal(False)

    def _weights_changed(self) -> None:
        """After ``fit`` (which changed the weights): forget anything copied from them."""

    def _train_samples(self, data: Any) -> dict:
        return self._samples(data)

    def _prefetch(self, samples: dict, perm: np.ndarray, batch_size: int) -> Iterator[Batch]:
        """Yield the batches of ``perm`` in order, building the next one while this one trains."""
        with ThreadPoolExecutor(max_workers=1) as pool:
            ahead = None
            for start in range(0, len(perm), batch_size):
                job = pool.submit(self._batch, samples, perm[start : start + batch_size])
                if ahead is not None:
                    yield ahead.result()
                ahead = job
            if ahead is not None:
                yield ahead.result()
