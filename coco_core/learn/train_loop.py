"""The training loop every torch predictor shares: settings, resumable state, the loop.

:class:`TorchFit` is a mixin for a class that holds a torch module ``self.net`` and defines the
hooks below; it gives ``fit`` (Adam, warm-up then cosine learning rate, epoch and wall-clock
budgets, the best epoch kept by the primary validation metric, resumable from a
:class:`FitState`), ``evaluate`` and the ``state`` a checkpoint stores. It knows nothing of
any system: what a sample, a batch and a score are is the host class's business.
"""

from __future__ import annotations

import copy
import math
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from coco_core import checks


@dataclass(frozen=True)
class TrainSettings:
    """Optimiser (Adam with L2 weight decay, as the reference) and budget.

    The learning rate warms up linearly, then follows a cosine to ``final_lr_ratio * lr``;
    progress is whichever budget (epochs or ``max_seconds``) is more used up, so a wall-clock
    cap still ends training at a low learning rate.
    """

    epochs: int = 20
    batch_size: int = 512
    lr: float = 2e-3
    weight_decay: float = 1e-5
    max_seconds: float | None = None
    warmup_steps: int = 200
    final_lr_ratio: float = 0.02

    def __post_init__(self) -> None:
        # numpy numbers are accepted; True, strings and None are refused (see coco_core.checks)
        for name, minimum in (("epochs", 1), ("batch_size", 1), ("warmup_steps", 0)):
            object.__setattr__(self, name, checks.integer(name, getattr(self, name), minimum))
        for name in ("lr", "weight_decay", "final_lr_ratio"):
            object.__setattr__(self, name, checks.number(name, getattr(self, name), 0.0))
        if self.max_seconds is not None:
            seconds = checks.number("max_seconds", self.max_seconds, 0.0, allow_inf=True)
            object.__setattr__(self, "max_seconds", seconds)

    def to_dict(self) -> dict:
        return asdict(self)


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


EpochHook = Callable[[dict, bool, "FitState"], None]
BatchHook = Callable[[float], None]


def _lr_at(s: TrainSettings, step: int, total_steps: int, elapsed: float) -> float:
    """Linear warm-up (at most 5 % of the steps), then cosine decay by the more advanced budget."""
    warmup = min(s.warmup_steps, total_steps // 20)
    if step < warmup:
        return s.lr * (step + 1) / warmup
    progress = (step - warmup) / max(1, total_steps - warmup)
    if s.max_seconds:
        progress = max(progress, elapsed / s.max_seconds)
    cos = 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))
    return s.lr * (s.final_lr_ratio + (1.0 - s.final_lr_ratio) * cos)


class TorchFit:
    """The training loop of a predictor backed by a torch module ``self.net``.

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

    def _batch(self, samples: dict, idx: np.ndarray) -> tuple[tuple[torch.Tensor, ...], torch.Tensor]:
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
        if self.net is None:
            self.prepare(train)
            torch.manual_seed(self.seed)
            self.net = self._build()

    def _state(self) -> dict:
        return {"net": self.net.state_dict() if self.net is not None else None}

    def _set_state(self, state: dict) -> None:
        torch.manual_seed(self.seed)
        self.net = self._build()
        self.net.load_state_dict(state["net"])
        self.net.eval()

    @torch.inference_mode()
    def evaluate(self, data: Any, batch_size: int = 1024) -> dict[str, float]:
        """Scores on a dataset (loss and the kind's metrics)."""
        if self.net is None:
            raise RuntimeError("model is not trained")
        self.net.eval()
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
        # Weight decay drives unused weights into float32 subnormals, and matmuls over those run
        # far slower on x86;
        # flushing them to zero costs nothing in accuracy. Restored after training.
        flushing = torch.set_flush_denormal(True)
        try:
            return self._fit(train, val, settings, on_batch, on_epoch, resume)
        finally:
            self._weights_changed()
            if flushing:
                torch.set_flush_denormal(False)

    def _fit(self, train, val, settings, on_batch, on_epoch, resume) -> FitState:
        s = settings or self.train_settings()
        self.ensure_built(train)
        samples = self._train_samples(train)
        state = resume or FitState(history=[])
        state.stopped_by = ""
        opt = torch.optim.Adam(self.net.parameters(), lr=s.lr, weight_decay=s.weight_decay)
        if state.optimizer is not None:
            opt.load_state_dict(state.optimizer)
        total = s.epochs * math.ceil(samples["n"] / s.batch_size)
        self.info["train_settings"] = s.to_dict()
        eval_time = 0.0
        while not self._stop(state, s, eval_time):
            t0 = time.perf_counter() - state.elapsed
            loss, n_batches = self._train_epoch(samples, opt, s, state, total, t0, eval_time, on_batch)
            if n_batches == 0:
                break
            t_eval = time.perf_counter()
            scores = self.evaluate(val if val is not None else train)
            eval_time = time.perf_counter() - t_eval
            state.epoch += 1
            state.elapsed = time.perf_counter() - t0
            self._end_epoch(state, loss, scores, opt, on_epoch)
        if state.best_state is not None:
            self.net.load_state_dict(state.best_state)
        self.net.eval()
        return state

    @staticmethod
    def _stop(state: FitState, s: TrainSettings, eval_time: float) -> bool:
        """Before an epoch: out of epochs, or (after the first) out of wall-clock time."""
        if state.epoch >= s.epochs:
            state.stopped_by = "epochs"
        elif state.epoch and s.max_seconds and state.elapsed + eval_time >= s.max_seconds:
            state.stopped_by = "max_seconds"
        return bool(state.stopped_by)

    def _weights_changed(self) -> None:
        """After ``fit`` (which changed the weights): forget anything copied from them."""

    def _train_samples(self, data: Any) -> dict:
        return self._samples(data)

    def _train_epoch(self, samples, opt, s, state, total, t0, eval_time, on_batch) -> tuple[float, int]:
        """One pass over a fresh permutation; stops early (after at least one step) when the
        wall-clock budget, less the time the last evaluation took, is spent."""
        self.net.train()
        perm = np.random.default_rng([self.seed, state.epoch]).permutation(samples["n"])
        total_loss, n_seen, n_batches = 0.0, 0, 0
        for inputs, target in self._prefetch(samples, perm, s.batch_size):
            elapsed = time.perf_counter() - t0
            if s.max_seconds and n_batches and elapsed + eval_time >= s.max_seconds:
                state.stopped_by = "max_seconds"
                break
            for group in opt.param_groups:
                group["lr"] = _lr_at(s, state.step, total, elapsed)
            loss = self._loss(self.net(*inputs), target)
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

    def _prefetch(self, samples: dict, perm: np.ndarray, batch_size: int):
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

    def _end_epoch(self, state: FitState, loss: float, scores: dict, opt, on_epoch) -> None:
        row = {"epoch": state.epoch, "train_loss": loss, **{f"val_{k}": v for k, v in scores.items()}}
        row["seconds"] = state.elapsed
        state.history.append(row)
        score = scores[self.primary_metric]
        is_best = score > state.best_score
        if is_best:
            state.best_score, state.best_epoch = score, state.epoch
            state.best_state = copy.deepcopy(self.net.state_dict())
        state.optimizer = opt.state_dict()
        if on_epoch is not None:
            on_epoch(row, is_best, state)
