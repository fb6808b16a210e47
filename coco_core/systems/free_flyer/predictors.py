"""Strategy predictors: CoCo (the CNN and the fixed-size MLP) and three baselines, one interface.

Every predictor is built from a :class:`FreeFlyerConfig`, learns from a training
:class:`~coco_core.data.Dataset` with ``fit``, scores itself on held-out data with ``evaluate``
and travels as one checkpoint file (``save`` / :func:`load_predictor`). Two kinds of output feed
the online solver:

* per-obstacle predictors (:class:`CocoCNN`, :class:`FixedSizeCoco`) give
  ``obstacle_log_probs(scene) -> (n_obs, n_classes)`` over the classes of ``.dictionary``;
* full-assignment predictors (:class:`RegressionBaseline`, :class:`KnnBaseline`,
  :class:`GlobalClassifier`) give ``candidates(scene, k)``: binaries (n_obs, N, 4) in try order.

Inputs are scaled so that all features are O(1): positions (box coordinates included) divided by
the table size, velocities by ``vel_max``; images are the renderer's [0, 1] RGB. The goal is not
an input: the datasets fix it at ``config.goal`` (``prepare`` warns when it varies).
"""

from __future__ import annotations

import copy
import hashlib
import math
import os
import sys
import threading
import time
import warnings
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from coco_core import __version__, checks
from coco_core.data import Dataset
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.problem import N_FACES, Scene
from coco_core.systems.free_flyer.render import render_patches, render_queries, render_samples
from coco_core.systems.free_flyer.strategies import StrategyDictionary, global_keys, strategy_masks

FORMAT = "coco-predictor"
FORMAT_VERSION = 1
#: scenes per forward pass when scoring many scenes (bounds memory, not results)
EVAL_SCENES = 512
#: queries per distance matrix in the k-NN baseline (64 x 90k floats = 23 MB)
KNN_CHUNK = 64


# ---------------------------------------------------------------------------------------------
# Features.


def scaled_states(x0: np.ndarray, config: FreeFlyerConfig) -> np.ndarray:
    """Start states (..., 4) with positions / table size and velocities / vel_max."""
    px, py = config.pos_max
    return (np.asarray(x0) / np.array([px, py, config.vel_max, config.vel_max])).astype(np.float32)


def scaled_boxes(boxes: np.ndarray, config: FreeFlyerConfig) -> np.ndarray:
    """Boxes (..., 4) as fractions of the table: ``[x_min, x_max] / px``, ``[y_min, y_max] / py``."""
    px, py = config.pos_max
    return (np.asarray(boxes) / np.array([px, px, py, py])).astype(np.float32)


def problem_features(x0: np.ndarray, boxes: np.ndarray, config: FreeFlyerConfig) -> np.ndarray:
    """The flat parameter vector [x0, all boxes] (B, 4 + 4 n_obs) of the fixed-size models."""
    boxes = np.asarray(boxes)
    flat = scaled_boxes(boxes, config).reshape(len(boxes), -1)
    return np.concatenate([scaled_states(x0, config), flat], axis=1)


def mlp(n_in: int, hidden: tuple[int, ...], n_out: int) -> nn.Sequential:
    """ReLU feed-forward net: n_in -> hidden... -> n_out (logits)."""
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(n_in, width), nn.ReLU()]
        n_in = width
    layers.append(nn.Linear(n_in, n_out))
    return nn.Sequential(*layers)


def _scene_arrays(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    return scene.x0[None], scene.boxes[None]


# ---------------------------------------------------------------------------------------------
# Training settings and the base class.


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


class Predictor:
    """Shared interface: hyperparameters, config, seed, checkpointing, scoring."""

    kind: ClassVar[str] = ""
    defaults: ClassVar[dict] = {}
    train_defaults: ClassVar[dict] = {}
    metric_names: ClassVar[tuple[str, ...]] = ()
    #: a predictor that takes any number of obstacles ignores n_obstacles when loaded
    any_obstacle_count: ClassVar[bool] = False

    def __init__(self, config: FreeFlyerConfig, seed: int = 0, **hparams):
        unknown = sorted(set(hparams) - set(self.defaults))
        if unknown:
            raise ValueError(
                f"{self.kind}: unknown hyperparameters {unknown}; known: {sorted(self.defaults)}"
            )
        self.config, self.seed = config, int(seed)
        self.hparams = {**self.defaults, **hparams}
        self.dictionary: StrategyDictionary | None = None
        self.n_obstacles: int | None = None
        self.info: dict = {}

    @property
    def primary_metric(self) -> str:
        return self.metric_names[0]

    def train_settings(self, **changes) -> TrainSettings:
        """This kind's default settings, with ``changes`` (None values ignored)."""
        given = {k: v for k, v in changes.items() if v is not None}
        return replace(TrainSettings(**self.train_defaults), **given)

    def prepare(self, train: Dataset) -> None:
        """Derive what the model is a function of (classes, scalers) from training data only."""
        if train.config != self.config:
            raise ValueError(f"training data was solved under {train.config}, the model is for {self.config}")
        if len(train) == 0:
            raise ValueError("no training problems")
        if np.ptp(train.xg, axis=0).max() > 0:
            warnings.warn("goal states vary across training problems but are not a model input", stacklevel=2)
        self.n_obstacles = train.obstacles.shape[1]
        self.info["n_train"] = len(train)

    def check_obstacles(self, n_obs: int) -> None:
        if not self.any_obstacle_count and n_obs != self.n_obstacles:
            raise ValueError(
                f"{type(self).__name__} was trained for {self.n_obstacles} obstacles and cannot take a "
                f"scene with {n_obs}; CocoCNN takes any number"
            )

    def n_parameters(self) -> int:
        return 0

    def n_samples(self, data: Dataset) -> int:
        """Training samples a dataset makes (one per problem; per obstacle for CoCo)."""
        return len(data)

    def fit(self, train: Dataset, val: Dataset | None = None, settings: TrainSettings | None = None, **_):
        raise NotImplementedError

    def evaluate(self, data: Dataset) -> dict[str, float]:
        raise NotImplementedError

    # --- checkpoints

    def _state(self) -> dict:
        return {}

    def _set_state(self, state: dict) -> None:
        pass

    def checkpoint(self, training: FitState | None = None) -> dict:
        """The plain dict ``save`` writes (tensors, lists, numbers, strings only)."""
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "kind": self.kind,
            "hparams": _plain(self.hparams),
            "seed": self.seed,
            "config": self.config.to_dict(),
            "n_obstacles": self.n_obstacles,
            "dictionary": None if self.dictionary is None else self.dictionary.to_dict(),
            "state": self._state(),
            "info": _plain(self.info),
            "versions": {"coco_core": __version__, "torch": str(torch.__version__), "numpy": np.__version__},
            "training": None if training is None else _plain(training.to_dict()),
        }

    def save(self, path: str | Path, training: FitState | None = None) -> None:
        """Write the checkpoint atomically (a crash mid-write never clobbers the old file), and
        its sha256 sidecar ``<path>.sha256``, checked by :func:`read_checkpoint`."""
        save_atomic(self.checkpoint(training), path)
        write_sha256(path)


def _plain(obj):
    """numpy scalars/arrays -> Python numbers/tensors, recursively (for ``weights_only`` loads)."""
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_plain(v) for v in obj)
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(obj))
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def save_atomic(obj: dict, path: str | Path) -> None:
    """torch.save to a temporary file, fsync, then rename over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def sha256_path(path: str | Path) -> Path:
    """The checksum sidecar of a checkpoint: ``<file>.sha256``, in ``sha256sum`` format."""
    path = Path(path)
    return path.with_name(path.name + ".sha256")


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_sha256(path: str | Path) -> Path:
    """Write (atomically) the sidecar ``<path>.sha256`` of an existing checkpoint."""
    path, side = Path(path), sha256_path(path)
    tmp = side.with_name(side.name + ".tmp")
    tmp.write_text(f"{file_sha256(path)}  {path.name}\n")
    os.replace(tmp, side)
    return side


def check_sha256(path: str | Path) -> None:
    """Raise if the checkpoint does not match its sidecar; warn if it has none."""
    path, side = Path(path), sha256_path(path)
    if not side.exists():
        warnings.warn(
            f"{path} has no {side.name}: its integrity cannot be checked "
            f"(write one with `make checksums` once you trust the file)",
            stacklevel=3,
        )
        return
    parts = side.read_text().split()
    want = parts[0].lower() if parts else ""
    if len(want) != 64 or any(c not in "0123456789abcdef" for c in want):
        raise ValueError(f"{side}: not a sha256 sidecar (expected '<64 hex digits>  {path.name}')")
    got = file_sha256(path)
    if got != want:
        raise ValueError(
            f"{path}: sha256 {got} does not match {side.name} ({want}); the checkpoint is corrupt "
            "or was replaced: restore it (git checkout / retrain), or if you trust it, rewrite the "
            "sidecar with `make checksums`"
        )


# ---------------------------------------------------------------------------------------------
# Neural predictors: one training loop for all.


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


class TorchPredictor(Predictor):
    """A predictor backed by a torch module ``self.net``.

    Subclasses define the samples (``_samples``: arrays built once per dataset), how a batch of
    sample indices becomes tensors (``_batch``), the loss, and additive per-batch statistics
    (``_stats``) from which ``_metrics`` computes the scores.
    """

    def __init__(self, config: FreeFlyerConfig, seed: int = 0, **hparams):
        super().__init__(config, seed, **hparams)
        self.net: nn.Module | None = None

    def _build(self) -> nn.Module:
        raise NotImplementedError

    def _samples(self, data: Dataset) -> dict:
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

    def ensure_built(self, train: Dataset) -> None:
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
    def evaluate(self, data: Dataset, batch_size: int = 1024) -> dict[str, float]:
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
        train: Dataset,
        val: Dataset | None = None,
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
        # ~60x slower on x86 (measured: 93 ms against 1.5 ms for a 256x512 @ 512x512 step);
        # flushing them to zero costs nothing in accuracy. Restored after training.
        flushing = torch.set_flush_denormal(True)
        try:
            return self._fit(train, val, settings, on_batch, on_epoch, resume)
        finally:
            self._mirror = None  # the weights changed: PerObstaclePredictor.mirror copies them anew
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

    def _train_samples(self, data: Dataset) -> dict:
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


def _class_stats(logits: torch.Tensor, labels: torch.Tensor, ks: tuple[int, ...]) -> dict[str, float]:
    """Additive sums: cross-entropy over labelled samples; top-k hits where -1 is always a miss."""
    valid = labels >= 0
    out = {"n": float(len(labels)), "n_valid": float(valid.sum())}
    if valid.any():
        out["loss_sum"] = float(F.cross_entropy(logits[valid], labels[valid], reduction="sum"))
    top = logits.topk(min(max(ks), logits.shape[1]), dim=1).indices
    for k in ks:
        out[f"hits{k}"] = float((top[:, :k] == labels[:, None]).any(dim=1).sum())
    return out


def _class_metrics(sums: dict[str, float], ks: tuple[int, ...]) -> dict[str, float]:
    n = max(sums.get("n", 0.0), 1.0)
    out = {f"top{k}": sums.get(f"hits{k}", 0.0) / n for k in ks}
    out["loss"] = sums.get("loss_sum", math.nan) / max(sums.get("n_valid", 0.0), 1.0)
    out["unseen"] = 1.0 - sums.get("n_valid", 0.0) / n
    return out


# ---------------------------------------------------------------------------------------------
# Per-obstacle predictors (CoCo).


class _Classification:
    """Cross-entropy over class ids (-1: no class) and top-k hit rates: shared by the classifiers."""

    ks: ClassVar[tuple[int, ...]]

    def _loss(self, out: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return F.cross_entropy(out, target, ignore_index=-1)

    def _stats(self, out: torch.Tensor, target: torch.Tensor) -> dict[str, float]:
        return _class_stats(out, target, self.ks)

    def _metrics(self, sums: dict[str, float]) -> dict[str, float]:
        return _class_metrics(sums, self.ks)


class PerObstaclePredictor(_Classification, TorchPredictor):
    """One sample per (problem, obstacle); one class per obstacle from a shared dictionary."""

    metric_names = ("top1", "top2")
    ks: ClassVar[tuple[int, ...]] = (1, 2)

    def prepare(self, train: Dataset) -> None:
        super().prepare(train)
        self.dictionary = StrategyDictionary.fit(
            strategy_masks(train.x, train.obstacles, config=self.config), train.y
        )
        self.info["n_classes"] = len(self.dictionary)

    def n_samples(self, data: Dataset) -> int:
        return len(data) * data.obstacles.shape[1]

    def extend_classes(self, train: Dataset) -> int:
        """Warm start on new data: append the strategies of ``train`` the dictionary lacks, and
        grow the output layer for them (zero weights, the lowest existing bias), so the trained
        classes keep their logits. Returns the number of classes added."""
        if self.net is None:
            raise RuntimeError("extend_classes needs a trained model (load a checkpoint first)")
        if train.config != self.config:
            raise ValueError(f"training data was solved under {train.config}, the model is for {self.config}")
        old = len(self.dictionary)
        self.dictionary = self.dictionary.extended(
            strategy_masks(train.x, train.obstacles, config=self.config), train.y
        )
        added = len(self.dictionary) - old
        last = [m for m in self.net.modules() if isinstance(m, nn.Linear)][-1]
        if last.out_features != old:
            raise ValueError(f"the output layer has {last.out_features} logits for {old} classes")
        if added:
            with torch.no_grad():
                last.weight = nn.Parameter(
                    torch.cat([last.weight, last.weight.new_zeros(added, last.in_features)])
                )
                last.bias = nn.Parameter(torch.cat([last.bias, last.bias.min().expand(added).clone()]))
            last.out_features = len(self.dictionary)
        self.info.update(n_classes=len(self.dictionary), n_train=len(train))
        self._mirror = None
        return added

    def _labels(self, data: Dataset) -> np.ndarray:
        return self.dictionary.labels(strategy_masks(data.x, data.obstacles, config=self.config)).ravel()

    def _samples(self, data: Dataset) -> dict:
        self.check_obstacles(data.obstacles.shape[1])
        n, n_obs = data.obstacles.shape[:2]
        return {
            "n": n * n_obs,
            "n_obs": n_obs,
            "boxes": data.obstacles,
            "states": scaled_states(data.x0, self.config),
            "scaled": scaled_boxes(data.obstacles, self.config),
            "labels": torch.from_numpy(self._labels(data)),
        }

    def _scene_inputs(self, x0: np.ndarray, boxes: np.ndarray) -> tuple[torch.Tensor, ...]:
        """Network inputs for every obstacle of every scene, obstacle-major within a scene."""
        raise NotImplementedError

    @torch.inference_mode()
    def obstacle_log_probs_batch(self, x0: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """Log-probabilities (B, n_obs, n_classes) for B scenes with the same obstacle count."""
        x0, boxes = np.asarray(x0, np.float64), np.asarray(boxes, np.float64)
        self.check_obstacles(boxes.shape[1])
        self.net.eval()
        B, n_obs = boxes.shape[:2]
        out = np.zeros((B, n_obs, len(self.dictionary)), np.float32)
        if n_obs == 0:
            return out
        for a in range(0, B, EVAL_SCENES):
            logits = self.net(*self._scene_inputs(x0[a : a + EVAL_SCENES], boxes[a : a + EVAL_SCENES]))
            out[a : a + EVAL_SCENES] = F.log_softmax(logits, dim=1).reshape(-1, n_obs, out.shape[2]).numpy()
        return out

    def obstacle_log_probs(self, scene: Scene, timings: dict | None = None) -> np.ndarray:
        """Log-probabilities (n_obs, n_classes) of every obstacle's strategy: one forward pass.

        The online hot path: the net runs as a few numpy matmuls (:class:`NumpyMirror`), which
        for one scene is several times faster than torch's per-op dispatch; ``timings`` (if
        given) receives the seconds spent building inputs (``render``) and in the net.
        """
        t0 = time.perf_counter()
        x0, boxes = _scene_arrays(scene)
        self.check_obstacles(boxes.shape[1])
        if boxes.shape[1] == 0:
            return np.zeros((0, len(self.dictionary)), np.float32)
        mirror = self.mirror()
        if mirror.fused is not None and hasattr(self, "_patch_inputs"):
            inputs = self._patch_inputs(x0[0], boxes[0])
            t1 = time.perf_counter()
            out = mirror.patches(*inputs)
        else:
            inputs = [t.numpy() for t in self._scene_inputs(x0, boxes)]
            t1 = time.perf_counter()
            out = mirror(*inputs)
        if timings is not None:
            timings["render"] = t1 - t0
            timings["network"] = time.perf_counter() - t1
        return out

    def mirror(self) -> NumpyMirror:
        """The numpy copy of the net, rebuilt when the net is replaced (load, build) or after
        :meth:`fit`; weights changed in place by other means need :meth:`refresh_mirror`.
        (Summing the parameters' versions on every call cost ~30 us of the hot path.)"""
        if getattr(self, "_mirror", None) is None or self._mirror_net is not self.net:
            self._mirror, self._mirror_net = NumpyMirror(self.net), self.net
        return self._mirror

    def refresh_mirror(self) -> None:
        """Forget the numpy copy: the next forward pass copies the net's weights again."""
        self._mirror = None


class NumpyMirror:
    """A trained per-obstacle net as numpy: conv layers with kernel = stride as patch matmuls,
    then the ReLU MLP, then log-softmax. Mirrors ``_CocoNet`` and ``_MlpNet`` exactly (tests
    compare it with torch)."""

    def __init__(self, net: nn.Module, dtype=np.float32):
        with torch.no_grad():
            convs = [m for m in getattr(net, "conv", []) if isinstance(m, nn.Conv2d)]
            for m in convs:
                if m.kernel_size != m.stride or m.padding != (0, 0) or m.kernel_size != (2, 2):
                    raise ValueError("NumpyMirror handles 2x2 stride-2 convolutions without padding only")
            # float64 on purpose: weight decay leaves float32 subnormals in the weights, and
            # float32 matmuls over subnormals run ~20x slower; in float64 they are normal numbers.
            self.convs = [
                (
                    m.weight.permute(2, 3, 1, 0).reshape(-1, m.out_channels).double().numpy(),
                    m.bias.double().numpy(),
                )
                for m in convs
            ]
            head = net.head if hasattr(net, "head") else net.body
            self.linears = [
                (m.weight.T.double().numpy().copy(), m.bias.double().numpy())
                for m in head
                if isinstance(m, nn.Linear)
            ]
        self.fused = self._fuse(dtype) if len(self.convs) and self.convs[0][0].shape[0] == 12 else None
        self._scratch = threading.local()  # patches' buffers, per thread

    def _fuse(self, dtype) -> list:
        """Weights for :meth:`patches`: the first layer takes (blue, query) instead of RGB, and
        the head's first layer reads the conv features in (row, column, channel) order.
        float32 weights have their subnormals flushed to zero (they would slow every matmul)."""

        def cast(a):
            a = np.asarray(a, dtype)
            a[np.abs(a) < np.finfo(dtype).tiny] = 0.0
            return a

        w1, b1 = self.convs[0]
        w1 = w1.reshape(2, 2, 3, -1)  # (dy, dx, RGB, out); RGB = (1 - blue, 1 - blue - q, 1 - q)
        blue, query = -(w1[:, :, 0] + w1[:, :, 1]).reshape(4, -1), -(w1[:, :, 1] + w1[:, :, 2]).reshape(4, -1)
        first = (cast(np.vstack([blue, query])), cast(b1 + w1.sum(axis=(0, 1, 2))))
        layers = [(cast(w), cast(b)) for w, b in self.convs[1:]]
        w0, b0 = self.linears[0]
        c = self.convs[-1][0].shape[1]
        n_conv = w0.shape[0] - self._n_extra(w0, c)
        side = int(round((n_conv // c) ** 0.5))
        conv_rows = w0[:n_conv].reshape(c, side, side, -1).transpose(1, 2, 0, 3).reshape(n_conv, -1)
        head = [(cast(np.vstack([conv_rows, w0[n_conv:]])), cast(b0))]
        head += [(cast(w), cast(b)) for w, b in self.linears[1:]]
        return [first, layers, head]

    @staticmethod
    def _n_extra(w0: np.ndarray, c: int) -> int:
        """Rows of the head's first layer that are not conv features (x0 and the box: 8 or 4)."""
        for extra in (8, 4):
            side2 = (w0.shape[0] - extra) / c
            if side2 == int(side2) and int(side2**0.5) ** 2 == int(side2):
                return extra
        raise ValueError("cannot split the head's first layer into conv features and extra inputs")

    def patches(self, pixels: np.ndarray, extra: np.ndarray) -> np.ndarray:
        """Log-probabilities from :func:`.render.render_patches`' output: each conv
        layer one GEMM over contiguous patches, no transposes. The layers write into buffers
        kept per thread and row count (a fresh 128 KiB array per call is an mmap and its page
        faults); bias and ReLU run in place. The result is a new array."""
        first, layers, head = self.fused
        n = len(pixels)
        key = (pixels.shape, extra.shape)
        bufs = getattr(self._scratch, "bufs", None)
        if bufs is None or bufs[0] != key:
            bufs = self._scratch.bufs = (key, *self._buffers(pixels.shape, extra.shape[1]))
        convs, biases, feats, hidden = bufs[1:]
        x = pixels.reshape(-1, 8)
        for (w, _), out, b in zip((first, *layers), convs, biases):
            np.matmul(x.reshape(-1, w.shape[0]), w, out=out)
            flat = out.reshape(n, -1)
            flat += b  # one obstacle's biases per row: a 16-wide broadcast is a slow inner loop
            np.maximum(flat, 0.0, out=flat)
            x = out
        n_conv = x.size // n
        feats[:, :n_conv] = x.reshape(n, -1)
        feats[:, n_conv:] = extra
        h = feats
        for (w, b), out in zip(head[:-1], hidden):
            np.matmul(h, w, out=out)
            out += b
            np.maximum(out, 0.0, out=out)
            h = out
        w, b = head[-1]
        h = h @ w
        h += b
        h -= h.max(axis=1, keepdims=True)
        # exp of a shifted logit below -87 is a float32 subnormal (or 0), ~10x slower to
        # compute; such terms (< 2e-38 each, beside the max's 1) are summed as 0 instead
        e = np.maximum(h, -87.0)
        np.exp(e, out=e)
        e *= h > -87.0
        h -= np.log(e.sum(axis=1, keepdims=True))
        return h

    def _buffers(self, shape: tuple, n_extra: int) -> tuple:
        """Scratch arrays for :meth:`patches` on pixels of ``shape``: per conv layer the output
        and its bias tiled over one obstacle's patches, the head's input, per hidden head layer."""
        first, layers, head = self.fused
        dtype = head[0][0].dtype
        size, convs, biases = int(np.prod(shape)), [], []
        for w, b in (first, *layers):
            size = size // w.shape[0]
            convs.append(np.empty((size, w.shape[1]), dtype))
            biases.append(np.tile(b, size // shape[0]))
            size *= w.shape[1]
        feats = np.empty((shape[0], head[0][0].shape[0]), dtype)
        hidden = [np.empty((shape[0], w.shape[1]), dtype) for w, _ in head[:-1]]
        return convs, biases, feats, hidden

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state.pop("_scratch", None)  # per-thread buffers: neither picklable nor worth copying
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._scratch = threading.local()

    def __call__(self, *inputs: np.ndarray) -> np.ndarray:
        if self.convs:
            image, extra = inputs
            x = image.transpose(0, 2, 3, 1).astype(np.float64)  # NHWC
            for w, b in self.convs:
                n, h, wd, c = x.shape
                x = x.reshape(n, h // 2, 2, wd // 2, 2, c).transpose(0, 1, 3, 2, 4, 5)
                # one 2-D GEMM over all patches (a 4-D matmul loops over small ones)
                x = np.maximum(x.reshape(-1, 4 * c) @ w + b, 0.0).reshape(n, h // 2, wd // 2, -1)
            h = np.concatenate([x.transpose(0, 3, 1, 2).reshape(len(x), -1), extra], axis=1)
        else:
            h = inputs[0].astype(np.float64)
        for i, (w, b) in enumerate(self.linears):
            h = h @ w + b
            if i + 1 < len(self.linears):
                np.maximum(h, 0.0, out=h)
        h = h - h.max(axis=1, keepdims=True)
        return h - np.log(np.exp(h).sum(axis=1, keepdims=True))


class _CocoNet(nn.Module):
    """3 conv layers (kernel 2, stride 2) -> flattened features ++ extra inputs -> MLP."""

    def __init__(self, image_size: int, channels: int, n_extra: int, hidden: tuple[int, ...], n_out: int):
        super().__init__()
        c = channels
        self.conv = nn.Sequential(
            nn.Conv2d(3, c, 2, stride=2),
            nn.ReLU(),
            nn.Conv2d(c, c, 2, stride=2),
            nn.ReLU(),
            nn.Conv2d(c, c, 2, stride=2),
            nn.ReLU(),
            nn.Flatten(),
        )
        self.head = mlp(c * (image_size // 8) ** 2 + n_extra, hidden, n_out)

    def forward(self, image: torch.Tensor, extra: torch.Tensor) -> torch.Tensor:
        return self.head(torch.cat([self.conv(image), extra], dim=1))


class CocoCNN(PerObstaclePredictor):
    """The paper's task-specific classifier; takes scenes with any number of obstacles.

    Input: the query image (3 x 32 x 32, :mod:`.render`) through 3 conv layers of 16
    channels -> 256 features, concatenated with the scaled start state x0 (4) and, unlike the
    reference (``box_features=False`` restores it), the queried box's scaled coordinates (4):
    a 32-pixel image resolves the table only to ~10 cm, the coordinates give the exact geometry.
    Then 3 ReLU layers of 128 and one logit per strategy class.
    """

    kind = "coco"
    any_obstacle_count = True
    defaults = {"image_size": 32, "channels": 16, "hidden": (128, 128, 128), "box_features": True}
    train_defaults = {"epochs": 40, "batch_size": 256, "lr": 1e-3}

    def __init__(self, config: FreeFlyerConfig, seed: int = 0, **hparams):
        super().__init__(config, seed, **hparams)
        if self.hparams["image_size"] % 8:
            raise ValueError(f"image_size must be a multiple of 8, got {self.hparams['image_size']}")

    def _build(self) -> nn.Module:
        h = self.hparams
        n_extra = 8 if h["box_features"] else 4
        net = _CocoNet(h["image_size"], h["channels"], n_extra, tuple(h["hidden"]), len(self.dictionary))
        return net.to(memory_format=torch.channels_last)  # ~30 % faster on CPU; see render._compose

    def _extra(self, states: np.ndarray, query_boxes: np.ndarray) -> torch.Tensor:
        parts = [states, query_boxes] if self.hparams["box_features"] else [states]
        return torch.from_numpy(np.concatenate(parts, axis=1))

    def _batch(self, samples: dict, idx: np.ndarray):
        i, j = np.divmod(idx, samples["n_obs"])
        image = render_samples(samples["boxes"][i], j, self.config.pos_max, self.hparams["image_size"])
        extra = self._extra(samples["states"][i], samples["scaled"][i, j])
        return (torch.from_numpy(image), extra), samples["labels"][idx]

    def _patch_inputs(self, x0: np.ndarray, boxes: np.ndarray):
        """One scene's inputs for :meth:`NumpyMirror.patches`: (blue, query) in conv-patch
        order (:func:`render_patches`) and the extra features."""
        pixels = render_patches(boxes, self.config.pos_max, self.hparams["image_size"])
        states = np.broadcast_to(scaled_states(x0[None], self.config), (len(boxes), 4))
        if not self.hparams["box_features"]:
            return pixels, states
        return pixels, np.concatenate([states, scaled_boxes(boxes, self.config)], axis=1)

    def _scene_inputs(self, x0: np.ndarray, boxes: np.ndarray):
        B, n_obs = boxes.shape[:2]
        size = self.hparams["image_size"]
        image = render_queries(boxes, self.config.pos_max, size).reshape(B * n_obs, 3, size, size)
        states = np.repeat(scaled_states(x0, self.config), n_obs, axis=0)
        extra = self._extra(states, scaled_boxes(boxes, self.config).reshape(B * n_obs, 4))
        return torch.from_numpy(image), extra


class _MlpNet(nn.Module):
    """An :func:`mlp` on one flat feature tensor."""

    def __init__(self, n_in: int, hidden: tuple[int, ...], n_out: int):
        super().__init__()
        self.body = mlp(n_in, hidden, n_out)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.body(features)


class FixedSizeCoco(PerObstaclePredictor):
    """The earlier CoCo classifier: MLP on [x0, all boxes, one-hot obstacle index].

    44 inputs at 8 obstacles -> 3 x 128 -> classes. Its input size fixes the number of
    obstacles: scenes with another count are refused.
    """

    kind = "fixed"
    defaults = {"hidden": (128, 128, 128)}
    train_defaults = {"epochs": 40, "batch_size": 256, "lr": 1e-3}

    def _build(self) -> nn.Module:
        n = self.n_obstacles
        return _MlpNet(4 + 5 * n, tuple(self.hparams["hidden"]), len(self.dictionary))

    def _inputs(self, states: np.ndarray, scaled: np.ndarray, j: np.ndarray) -> torch.Tensor:
        n_obs = scaled.shape[1]
        onehot = np.eye(n_obs, dtype=np.float32)[j]
        return torch.from_numpy(np.concatenate([states, scaled.reshape(len(j), -1), onehot], axis=1))

    def _batch(self, samples: dict, idx: np.ndarray):
        i, j = np.divmod(idx, samples["n_obs"])
        return (self._inputs(samples["states"][i], samples["scaled"][i], j),), samples["labels"][idx]

    def _scene_inputs(self, x0: np.ndarray, boxes: np.ndarray):
        B, n_obs = boxes.shape[:2]
        i, j = np.divmod(np.arange(B * n_obs), n_obs)
        return (self._inputs(scaled_states(x0, self.config)[i], scaled_boxes(boxes, self.config)[i], j),)


# ---------------------------------------------------------------------------------------------
# Full-assignment predictors (baselines).


class AssignmentPredictor(Predictor):
    """Predicts whole binary assignments (n_obs, N, 4); fixed number of obstacles."""

    k_eval: ClassVar[int] = 3

    def _assignment_shape(self) -> tuple[int, int, int]:
        return (self.n_obstacles, self.config.n_steps, N_FACES)

    def candidates_batch(self, x0: np.ndarray, boxes: np.ndarray, k: int) -> list[list[np.ndarray]]:
        raise NotImplementedError

    def candidates(self, scene: Scene, k: int = 1) -> list[np.ndarray]:
        """Up to k distinct int8 assignments (n_obs, N, 4), best first."""
        return self.candidates_batch(*_scene_arrays(scene), k)[0]

    def hit_rates(self, data: Dataset, k: int) -> dict[str, float]:
        """Share of problems whose exact MICP assignment is the first / among the first k."""
        self.check_obstacles(data.obstacles.shape[1])
        truth = global_keys(data.y)
        hits1 = hitsk = 0
        for start in range(0, len(data), EVAL_SCENES):
            part = slice(start, start + EVAL_SCENES)
            for cands, key in zip(self.candidates_batch(data.x0[part], data.obstacles[part], k), truth[part]):
                keys = global_keys(np.stack(cands)) if cands else []
                hits1 += bool(keys) and keys[0] == key
                hitsk += key in keys
        n = max(len(data), 1)
        return {"top1": hits1 / n, f"top{k}": hitsk / n}


class _ProblemTorchPredictor(TorchPredictor, AssignmentPredictor):
    """Torch baselines with one sample per problem and the flat features [x0, boxes]."""

    def _build(self) -> nn.Module:
        n_in = 4 + 4 * self.n_obstacles
        return _MlpNet(n_in, tuple(self.hparams["hidden"]), self._n_outputs())

    def _n_outputs(self) -> int:
        raise NotImplementedError

    def _targets(self, data: Dataset) -> torch.Tensor:
        raise NotImplementedError

    def _samples(self, data: Dataset) -> dict:
        self.check_obstacles(data.obstacles.shape[1])
        feats = problem_features(data.x0, data.obstacles, self.config)
        return {"n": len(data), "features": torch.from_numpy(feats), "targets": self._targets(data)}

    def _batch(self, samples: dict, idx: np.ndarray):
        t = torch.from_numpy(idx)
        return (samples["features"][t],), samples["targets"][t]

    @torch.inference_mode()
    def _logits(self, x0: np.ndarray, boxes: np.ndarray) -> torch.Tensor:
        self.check_obstacles(np.shape(boxes)[1])
        self.net.eval()
        return self.net(torch.from_numpy(problem_features(x0, boxes, self.config)))


class RegressionBaseline(_ProblemTorchPredictor):
    """After Masti & Bemporad: an MLP regresses every binary (BCE), the output is rounded.

    Defaults follow the reference (36 -> 32 x 32 x 32 -> 160 at 8 obstacles and 5 steps).
    Candidate 0 is the rounding; candidate i > 0 flips the i-th least confident bit. A step
    where rounding relaxes all four faces of a box (which the MICP forbids) gets its least
    likely relaxed face enforced.
    """

    kind = "regression"
    defaults = {"hidden": (32, 32, 32)}
    train_defaults = {"epochs": 100, "batch_size": 256, "lr": 2e-3}
    metric_names = ("bit_acc", "exact")

    def _n_outputs(self) -> int:
        return int(np.prod(self._assignment_shape()))

    def _targets(self, data: Dataset) -> torch.Tensor:
        return torch.from_numpy(data.y.reshape(len(data), -1).astype(np.float32))

    def _loss(self, out: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return F.binary_cross_entropy_with_logits(out, target)

    def _stats(self, out: torch.Tensor, target: torch.Tensor) -> dict[str, float]:
        right = (out > 0) == (target > 0.5)
        return {
            "n": float(len(target)),
            "bits": float(target.numel()),
            "right": float(right.sum()),
            "exact": float(right.all(dim=1).sum()),
            "loss_sum": float(F.binary_cross_entropy_with_logits(out, target, reduction="sum")),
        }

    def _metrics(self, sums: dict[str, float]) -> dict[str, float]:
        bits, n = max(sums.get("bits", 0.0), 1.0), max(sums.get("n", 0.0), 1.0)
        return {"bit_acc": sums["right"] / bits, "exact": sums["exact"] / n, "loss": sums["loss_sum"] / bits}

    def _repair(self, y: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Enforce the least likely relaxed face wherever all four faces of a (box, step) are 1."""
        y, p = y.reshape(-1, N_FACES), p.reshape(-1, N_FACES)
        bad = np.flatnonzero(y.sum(axis=1) == N_FACES)
        y[bad, p[bad].argmin(axis=1)] = 0
        return y.reshape(self._assignment_shape())

    def candidates_batch(self, x0: np.ndarray, boxes: np.ndarray, k: int) -> list[list[np.ndarray]]:
        probs = torch.sigmoid(self._logits(x0, boxes)).numpy()
        return [self._candidates_one(p, k) for p in probs]

    def _candidates_one(self, p: np.ndarray, k: int) -> list[np.ndarray]:
        base = (p > 0.5).astype(np.int8)
        order = np.argsort(np.abs(p - 0.5), kind="stable")
        out, seen = [], set()
        for flip in [None, *order[: max(0, k - 1) * 2]]:
            y = base.copy()
            if flip is not None:
                y[flip] ^= 1
            y = self._repair(y, p)
            key = y.tobytes()
            if key not in seen:
                seen.add(key)
                out.append(y)
            if len(out) == k:
                break
        return out


class GlobalClassifier(_Classification, _ProblemTorchPredictor):
    """After Bertsimas & Stellato: one class per full binary assignment, an MLP ranks them.

    Paper-scale data has tens of thousands of distinct assignments, most seen once; only the
    ``max_classes`` most frequent training assignments (ties: first seen) become classes.
    Problems of the others are left out of the loss and count as misses.
    """

    kind = "global"
    defaults = {"hidden": (128, 128, 128), "max_classes": 10_000}
    train_defaults = {"epochs": 60, "batch_size": 256, "lr": 1e-3}
    metric_names = ("top1", "top3")
    ks: ClassVar[tuple[int, ...]] = (1, 3)

    def prepare(self, train: Dataset) -> None:
        super().prepare(train)
        keys = global_keys(train.y)
        counts = Counter(keys)
        first = {}
        for i, key in enumerate(keys):
            first.setdefault(key, i)
        order = sorted(counts, key=lambda key: (-counts[key], first[key]))[: self.hparams["max_classes"]]
        self.assignments = np.stack([train.y[first[key]] for key in order]).astype(np.int8)
        self._lookup = {key: c for c, key in enumerate(order)}
        self.info.update(n_classes=len(order), n_distinct=len(counts))
        self.info["train_coverage"] = sum(counts[key] for key in order) / len(keys)

    def _n_outputs(self) -> int:
        return len(self.assignments)

    def _train_samples(self, data: Dataset) -> dict:
        """Training skips problems whose assignment is not a class: they carry no gradient."""
        samples = self._samples(data)
        keep = torch.from_numpy(np.flatnonzero(samples["targets"].numpy() >= 0))
        return {"n": len(keep), "features": samples["features"][keep], "targets": samples["targets"][keep]}

    def _targets(self, data: Dataset) -> torch.Tensor:
        return torch.tensor([self._lookup.get(key, -1) for key in global_keys(data.y)], dtype=torch.int64)

    def candidates_batch(self, x0: np.ndarray, boxes: np.ndarray, k: int) -> list[list[np.ndarray]]:
        logits = self._logits(x0, boxes)
        top = logits.topk(min(k, logits.shape[1]), dim=1).indices.numpy()
        return [list(self.assignments[row]) for row in top]

    def _state(self) -> dict:
        return {**super()._state(), "assignments": torch.from_numpy(self.assignments)}

    def _set_state(self, state: dict) -> None:
        self.assignments = state["assignments"].numpy().astype(np.int8)
        self._lookup = {key: c for c, key in enumerate(global_keys(self.assignments))}
        super()._set_state(state)


class KnnBaseline(AssignmentPredictor):
    """After Zhu & Martius: assignments of the nearest training problems, in order of distance.

    ``mode="neighbors"`` (default) ranks training problems by Euclidean distance in the
    standardised feature space [x0, boxes] and returns their distinct assignments.
    ``mode="centroids"`` ranks one centroid per distinct assignment instead (the reference's
    variant; with ``standardize=False`` on its raw features).
    """

    kind = "knn"
    defaults = {"mode": "neighbors", "standardize": True}
    metric_names = ("top1", "top3")

    def __init__(self, config: FreeFlyerConfig, seed: int = 0, **hparams):
        super().__init__(config, seed, **hparams)
        if self.hparams["mode"] not in ("neighbors", "centroids"):
            raise ValueError(f"mode must be 'neighbors' or 'centroids', got {self.hparams['mode']!r}")
        self.points: np.ndarray | None = None

    def _raw(self, x0: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """Unscaled [x0, boxes] (metres, m/s), as the reference's 36 features."""
        boxes = np.asarray(boxes, np.float64)
        return np.concatenate([np.asarray(x0, np.float64), boxes.reshape(len(boxes), -1)], axis=1)

    def _features(self, x0: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        return ((self._raw(x0, boxes) - self.mean) / self.scale).astype(np.float32)

    def fit(self, train: Dataset, val: Dataset | None = None, settings=None, on_epoch=None, **_) -> FitState:
        """Store the training set (no optimisation); scores it on val as one "epoch"."""
        t0 = time.perf_counter()
        self.prepare(train)
        raw = self._raw(train.x0, train.obstacles)
        std = raw.std(axis=0)
        self.mean = raw.mean(axis=0) if self.hparams["standardize"] else np.zeros(raw.shape[1])
        self.scale = np.where(std > 0, std, 1.0) if self.hparams["standardize"] else np.ones(raw.shape[1])
        ids: dict[bytes, int] = {}
        inverse = np.array([ids.setdefault(key, len(ids)) for key in global_keys(train.y)], np.int64)
        first = np.unique(inverse, return_index=True)[1]
        self.assignments = train.y[first].astype(np.int8)
        feats = self._features(train.x0, train.obstacles)
        if self.hparams["mode"] == "centroids":
            sums = np.zeros((len(ids), feats.shape[1]))
            np.add.at(sums, inverse, feats)
            feats = (sums / np.bincount(inverse)[:, None]).astype(np.float32)
            inverse = np.arange(len(ids))
        self.points, self.owner = feats, inverse
        self.info.update(n_points=len(feats), n_distinct=len(ids))
        scores = self.evaluate(val if val is not None else train)
        row = {"epoch": 1, "train_loss": math.nan, **{f"val_{k}": v for k, v in scores.items()}}
        row["seconds"] = time.perf_counter() - t0
        state = FitState(1, 0, row["seconds"], scores["top1"], 1, history=[row], stopped_by="stored")
        if on_epoch is not None:
            on_epoch(row, True, state)
        return state

    def evaluate(self, data: Dataset) -> dict[str, float]:
        return {**self.hit_rates(data, self.k_eval), "loss": math.nan}

    def candidates_batch(self, x0: np.ndarray, boxes: np.ndarray, k: int) -> list[list[np.ndarray]]:
        self.check_obstacles(np.shape(boxes)[1])
        q = torch.from_numpy(self._features(x0, boxes))
        points = torch.from_numpy(self.points)
        if getattr(self, "_sq", None) is None or len(self._sq) != len(points):
            self._sq = (points**2).sum(1)  # cached: the hot path queries one scene at a time
        out = []
        for a in range(0, len(q), KNN_CHUNK):  # bounds the (chunk, n_points) distance matrix
            part = q[a : a + KNN_CHUNK]
            # torch, not numpy: its BLAS obeys torch.set_num_threads
            d2 = torch.addmm(self._sq[None], part, points.T, alpha=-2.0) + (part**2).sum(1, keepdim=True)
            out += [self._nearest(row, k) for row in d2.numpy()]
        return out

    def _nearest(self, d2: np.ndarray, k: int) -> list[np.ndarray]:
        """The first k distinct assignments by distance; widens the partial sort if needed."""
        m = min(len(d2), 8 * k)
        while True:
            near = np.argpartition(d2, m - 1)[:m] if m < len(d2) else np.arange(len(d2))
            near = near[np.argsort(d2[near], kind="stable")]
            owners = list(dict.fromkeys(self.owner[near].tolist()))
            if len(owners) >= k or m == len(d2):
                return [self.assignments[o] for o in owners[:k]]
            m = min(len(d2), 4 * m)

    def _state(self) -> dict:
        names = ("points", "owner", "assignments", "mean", "scale")
        return {n: torch.from_numpy(np.ascontiguousarray(getattr(self, n))) for n in names}

    def _set_state(self, state: dict) -> None:
        for name, value in state.items():
            setattr(self, name, value.numpy())

    def n_parameters(self) -> int:
        return 0


# ---------------------------------------------------------------------------------------------
# Loading.

KINDS: dict[str, type[Predictor]] = {
    c.kind: c for c in (CocoCNN, FixedSizeCoco, RegressionBaseline, KnnBaseline, GlobalClassifier)
}


def config_differences(a: FreeFlyerConfig, b: FreeFlyerConfig, ignore: tuple[str, ...] = ()) -> list[str]:
    """Fields where two configs differ, as 'name: a != b'."""
    da, db = a.to_dict(), b.to_dict()
    return [f"{k}: {da[k]!r} != {db[k]!r}" for k in da if k not in ignore and da[k] != db[k]]


def read_checkpoint(path: str | Path) -> dict:
    """The checkpoint dict, checked against its sha256 sidecar (see :func:`check_sha256`: a
    mismatch is an error, a missing sidecar a warning) and for format."""
    check_sha256(path)
    try:
        ckpt = torch.load(Path(path), map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as exc:  # unpickling, zip and torch errors alike: the file is unreadable
        raise ValueError(f"{path}: not a readable checkpoint ({exc})") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise ValueError(f"{path}: not a coco predictor checkpoint")
    if ckpt.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: checkpoint format {ckpt.get('format_version')}, expected {FORMAT_VERSION}")
    if ckpt.get("kind") not in KINDS:
        raise ValueError(f"{path}: unknown predictor kind {ckpt.get('kind')!r}")
    return ckpt


def from_checkpoint(
    ckpt: dict, config: FreeFlyerConfig | None = None, source: str = "checkpoint"
) -> Predictor:
    """Rebuild a predictor; refuses another problem config than ``config`` (when given).

    Predictors that take any number of obstacles (CocoCNN) accept a config that differs only
    in ``n_obstacles``.
    """
    cls = KINDS[ckpt["kind"]]
    stored = FreeFlyerConfig.from_dict(ckpt["config"])
    if config is not None:
        diff = config_differences(stored, config, ("n_obstacles",) if cls.any_obstacle_count else ())
        if diff:
            raise ValueError(
                f"{source}: the {ckpt['kind']} predictor was trained for another config: " + "; ".join(diff)
            )
    model = cls(stored, seed=ckpt["seed"], **ckpt["hparams"])
    model.n_obstacles = ckpt["n_obstacles"]
    model.info = dict(ckpt.get("info") or {})
    if ckpt["dictionary"] is not None:
        model.dictionary = StrategyDictionary.from_dict(ckpt["dictionary"])
    model._set_state(ckpt["state"])
    return model


def main(argv: list[str] | None = None) -> int:
    """``python -m coco_core.models checksum FILE...``: write each checkpoint's sha256 sidecar."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m coco_core.models")
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("checksum", help="write <file>.sha256 next to each checkpoint")
    c.add_argument("files", type=Path, nargs="+")
    args = ap.parse_args(argv)
    for path in args.files:
        if not path.is_file():
            print(f"error: {path} is not a file", file=sys.stderr)
            return 2
        print(write_sha256(path))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


def load_predictor(path: str | Path, config: FreeFlyerConfig | None = None) -> Predictor:
    """Any predictor from its checkpoint file (see :func:`from_checkpoint`)."""
    return from_checkpoint(read_checkpoint(path), config, str(path))
