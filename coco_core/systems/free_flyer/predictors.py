"""Strategy predictors: CoCo (the CNN and the fixed-size MLP) and three baselines, one interface.

Every predictor is built from a :class:`FreeFlyerConfig`, learns from a training
:class:`~coco_core.systems.free_flyer.data.Dataset` with ``fit``, scores itself on held-out data with
``evaluate`` and travels as one checkpoint file (``save`` /
:func:`~coco_core.learn.checkpoint.load_predictor`, which finds the class by its registered
``kind``). Each declares one of the ways of ranking of :mod:`coco_core.learn.protocols`:

* per-obstacle predictors (:class:`CocoCNN`, :class:`FixedSizeCoco`) are group rankers whose
  groups are the obstacles: ``obstacle_log_probs(scene) -> (n_obs, n_classes)`` (also
  ``group_log_probs``) over the classes of ``.dictionary``;
* full-assignment predictors (:class:`RegressionBaseline`, :class:`KnnBaseline`,
  :class:`GlobalClassifier`) are assignment rankers: ``candidates(scene, k)``, binaries
  (n_obs, N, 4) in try order.

The training loop is :class:`~coco_core.learn.train_loop.TorchFit` (the one loop's per-step
recipe), the numpy copy of a net for the online path
:class:`~coco_core.learn.numpy_engine.NumpyMirror`, the inputs
:mod:`.features` (all O(1)) and :mod:`.render` (the [0, 1] RGB images). The goal is an input
of the CNN trained with ``goal_input=True`` only (its scaled position among the per-obstacle
extra inputs); every other predictor is goal-blind, trained for the datasets' fixed goal
(``prepare`` warns when the training goals vary and the model does not take them).
"""

from __future__ import annotations

import math
import time
import warnings
from collections import Counter
from dataclasses import replace
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from coco_core import __version__
from coco_core.checks import choice
from coco_core.generic.strategies import keys as strategy_keys
from coco_core.learn.checkpoint import (
    FORMAT,
    FORMAT_VERSION,
    _plain,
    config_differences,
    save_atomic,
    write_sha256,
)
from coco_core.learn.numpy_engine import ENGINES, NumpyMirror, check_engine
from coco_core.learn.protocols import AssignmentRanker, GroupRanker, register
from coco_core.learn.train_loop import FitState, TorchFit, TrainSettings, mlp
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.data import Dataset
from coco_core.systems.free_flyer.features import (
    obstacle_extras,
    problem_features,
    scaled_boxes,
    scaled_goals,
    scaled_states,
    scene_arrays,
)
from coco_core.systems.free_flyer.problem import N_FACES, Scene
from coco_core.systems.free_flyer.render import patch_layout, render_patches, render_queries, render_samples
from coco_core.systems.free_flyer.strategies import StrategyDictionary, strategy_masks

#: scenes per forward pass when scoring many scenes (bounds memory, not results)
EVAL_SCENES = 512
#: queries per distance matrix in the k-NN baseline (a chunk holds 64 x n_train float32 distances)
KNN_CHUNK = 64


class Predictor:
    """Shared interface: hyperparameters, config, seed, checkpointing, scoring."""

    kind: ClassVar[str] = ""
    storage: ClassVar[str] = "pt"
    defaults: ClassVar[dict] = {}
    train_defaults: ClassVar[dict] = {}
    metric_names: ClassVar[tuple[str, ...]] = ()
    #: a predictor that takes any number of obstacles ignores n_obstacles when loaded
    any_obstacle_count: ClassVar[bool] = False

    @property
    def takes_goal(self) -> bool:
        """Whether the goal is an input (the ``goal_input`` hyperparameter of the kinds that
        have one); a goal-blind model was trained for its data's goal."""
        return bool(self.hparams.get("goal_input", False))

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
        self._note_goals(train)
        self.n_obstacles = train.obstacles.shape[1]
        self.info["n_train"] = len(train)

    def _note_goals(self, train: Dataset) -> None:
        """Record in ``info`` that the training goals vary (``goals_vary``; absent when they are
        all one goal), and warn when they do but the model does not take the goal."""
        if len(train) and np.ptp(train.xg, axis=0).max() > 0:
            self.info["goals_vary"] = True
            if not self.takes_goal:
                hint = (
                    "train it with goal_input=True (python -m coco_core train --goal-input)"
                    if "goal_input" in self.defaults
                    else "only the coco CNN takes the goal (goal_input=True, --goal-input)"
                )
                warnings.warn(
                    f"the training goals vary but are not an input of this {self.kind} model: it will "
                    f"be goal-blind (one prediction whatever the goal); {hint}",
                    stacklevel=3,
                )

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
        its sha256 sidecar ``<path>.sha256``, checked by
        :func:`~coco_core.learn.checkpoint.read_checkpoint`."""
        save_atomic(self.checkpoint(training), path)
        write_sha256(path)

    @classmethod
    def restore(
        cls, ckpt: dict, config: FreeFlyerConfig | None = None, source: str = "checkpoint"
    ) -> Predictor:
        """Rebuild a predictor of this kind from its checkpoint dict (see
        :func:`coco_core.learn.checkpoint.from_checkpoint`)."""
        stored = FreeFlyerConfig.from_dict(ckpt["config"])
        if config is not None:
            diff = config_differences(stored, config, ("n_obstacles",) if cls.any_obstacle_count else ())
            if diff:
                raise ValueError(
                    f"{source}: the {ckpt['kind']} predictor was trained for another config: "
                    + "; ".join(diff)
                )
        model = cls(stored, seed=ckpt["seed"], **ckpt["hparams"])
        model.n_obstacles = ckpt["n_obstacles"]
        model.info = dict(ckpt.get("info") or {})
        if ckpt["dictionary"] is not None:
            model.dictionary = StrategyDictionary.from_dict(ckpt["dictionary"])
        model._set_state(ckpt["state"])
        return model


class TorchPredictor(TorchFit, Predictor):
    """A predictor backed by a torch module ``self.net``, trained by :class:`TorchFit`'s loop
    (whose hooks a subclass defines)."""

    def __init__(self, config: FreeFlyerConfig, seed: int = 0, **hparams):
        super().__init__(config, seed, **hparams)
        self.net: nn.Module | None = None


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


class PerObstaclePredictor(_Classification, TorchPredictor, GroupRanker):
    """One sample per (problem, obstacle); one class per obstacle from a shared dictionary:
    a :class:`~coco_core.learn.protocols.GroupRanker` whose groups are the obstacles."""

    metric_names = ("top1", "top2")
    ks: ClassVar[tuple[int, ...]] = (1, 2)
    #: its online inputs come as conv patches (:meth:`_patch_inputs`, for NumpyMirror.patches)
    renders_patches: ClassVar[bool] = False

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
        self._note_goals(train)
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
            "goals": scaled_goals(data.xg, self.config),
            "labels": torch.from_numpy(self._labels(data)),
        }

    def _scene_inputs(
        self, x0: np.ndarray, boxes: np.ndarray, xg: np.ndarray | None = None
    ) -> tuple[torch.Tensor, ...]:
        """Network inputs for every obstacle of every scene, obstacle-major within a scene
        (``xg`` (B, 4): the goals, read only by a model that takes the goal)."""
        raise NotImplementedError

    def _patch_inputs(
        self, x0: np.ndarray, boxes: np.ndarray, xg: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """One scene's inputs for :meth:`NumpyMirror.patches` (where ``renders_patches``)."""
        raise NotImplementedError

    def _scene_patch_inputs(
        self, x0: np.ndarray, boxes: np.ndarray, xg: np.ndarray | None = None
    ) -> tuple[np.ndarray, tuple]:
        """One scene's extra inputs and the image layout for :meth:`NumpyMirror.scene_patches`."""
        raise NotImplementedError

    @property
    def engine(self) -> str:
        """The online forward pass's engine (:data:`coco_core.learn.numpy_engine.ENGINES`):
        ``numpy``, the default, or ``fused`` (the coco CNN only: the compiled pass, or its numpy
        twin where the library is not built; its numbers differ from numpy's in the last
        bits). Setting it rebuilds the numpy copy of the net on next use."""
        return self.__dict__.get("_engine", ENGINES[0])

    @engine.setter
    def engine(self, name: str) -> None:
        check_engine(name)
        if name == "fused" and not self.renders_patches:
            raise ValueError(f"the fused engine runs the coco CNN only; this {self.kind} model runs on numpy")
        self._engine = name
        self._mirror = None

    @torch.inference_mode()
    def obstacle_log_probs_batch(
        self, x0: np.ndarray, boxes: np.ndarray, xg: np.ndarray | None = None
    ) -> np.ndarray:
        """Log-probabilities (B, n_obs, n_classes) for B scenes with the same obstacle count;
        ``xg`` (B, 4), the goals, is required by a model that takes the goal."""
        x0, boxes = np.asarray(x0, np.float64), np.asarray(boxes, np.float64)
        self.check_obstacles(boxes.shape[1])
        if self.takes_goal:
            if xg is None:
                raise ValueError(f"this {self.kind} model takes the goal: pass xg, the goals (B, 4)")
            xg = np.asarray(xg, np.float64)
            if xg.shape != (len(x0), 4):
                raise ValueError(f"xg must be the goals (B, 4) = {(len(x0), 4)}, got shape {xg.shape}")
        self.net.eval()
        B, n_obs = boxes.shape[:2]
        out = np.zeros((B, n_obs, len(self.dictionary)), np.float32)
        if n_obs == 0:
            return out
        for a in range(0, B, EVAL_SCENES):
            part = slice(a, a + EVAL_SCENES)
            goals = None if xg is None else xg[part]
            logits = self.net(*self._scene_inputs(x0[part], boxes[part], goals))
            out[a : a + EVAL_SCENES] = F.log_softmax(logits, dim=1).reshape(-1, n_obs, out.shape[2]).numpy()
        return out

    def obstacle_log_probs(self, scene: Scene, timings: dict | None = None) -> np.ndarray:
        """Log-probabilities (n_obs, n_classes) of every obstacle's strategy: one forward pass.

        The online hot path: the net runs as a few numpy matmuls (:class:`NumpyMirror`), which
        for one scene is faster than torch's per-op dispatch, or under the ``fused``
        :attr:`engine` as one compiled call that renders the pixels as it convolves;
        ``timings`` (if given) receives the seconds spent building inputs (``render``: the
        images and extra inputs, or in the compiled call the extra inputs only) and in the net.
        """
        t0 = time.perf_counter()
        x0, boxes = scene_arrays(scene)
        self.check_obstacles(boxes.shape[1])
        if boxes.shape[1] == 0:
            return np.zeros((0, len(self.dictionary)), np.float32)
        mirror = self.mirror()
        if mirror.fused is not None and self.renders_patches:
            out = None
            if mirror.engine == "fused":  # compiled: the pixels are rendered inside the pass
                extra, layout = self._scene_patch_inputs(x0[0], boxes[0], scene.xg)
                t1 = time.perf_counter()
                out = mirror.scene_patches(boxes[0], extra, layout)
            if out is None:
                inputs = self._patch_inputs(x0[0], boxes[0], scene.xg)
                t1 = time.perf_counter()
                out = mirror.patches(*inputs)
        else:
            inputs = [t.numpy() for t in self._scene_inputs(x0, boxes, scene.xg[None])]
            t1 = time.perf_counter()
            out = mirror(*inputs)
        if timings is not None:
            timings["render"] = t1 - t0
            timings["network"] = time.perf_counter() - t1
        return out

    def group_log_probs(self, scene: Scene, timings: dict | None = None) -> np.ndarray:
        """:meth:`obstacle_log_probs` under the ranker interface's name (the groups are the
        obstacles)."""
        return self.obstacle_log_probs(scene, timings)

    def mirror(self) -> NumpyMirror:
        """The numpy copy of the net, rebuilt when the net is replaced (load, build) or after
        :meth:`fit`; weights changed in place by other means need :meth:`refresh_mirror`.
        (Summing the parameters' versions on every call cost measurable time on the hot path.)"""
        if getattr(self, "_mirror", None) is None or self._mirror_net is not self.net:
            self._mirror, self._mirror_net = NumpyMirror(self.net, engine=self.engine), self.net
        return self._mirror

    def refresh_mirror(self) -> None:
        """Forget the numpy copy: the next forward pass copies the net's weights again."""
        self._mirror = None

    def _weights_changed(self) -> None:
        self.refresh_mirror()  # after fit: the mirror copies the new weights on next use


def set_engine(predictor: Predictor, engine: str) -> Predictor:
    """Run ``predictor``'s online forward pass on ``engine`` (:data:`coco_core.learn.
    numpy_engine.ENGINES`) and return it: ``numpy`` suits every kind (the default; a no-op
    for the kinds with no other), ``fused`` the coco CNN only (:attr:`PerObstaclePredictor.
    engine`); a ValueError says what to use instead."""
    check_engine(engine)
    if isinstance(predictor, PerObstaclePredictor):
        predictor.engine = engine
    elif engine != ENGINES[0]:
        kind = getattr(predictor, "kind", type(predictor).__name__)
        raise ValueError(f"the fused engine runs the coco CNN only; this {kind} model runs on numpy")
    return predictor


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
        self.n_extra = n_extra  # the extra inputs after the conv features (for NumpyMirror)
        self.head = mlp(c * (image_size // 8) ** 2 + n_extra, hidden, n_out)

    def forward(self, image: torch.Tensor, extra: torch.Tensor) -> torch.Tensor:
        return self.head(torch.cat([self.conv(image), extra], dim=1))

    def mirror_layers(self) -> tuple[nn.Sequential, nn.Sequential]:
        """What :class:`NumpyMirror` copies: the conv stack, then the MLP head."""
        return self.conv, self.head


@register
class CocoCNN(PerObstaclePredictor):
    """The paper's task-specific classifier; takes scenes with any number of obstacles.

    Input: the query image (3 x 32 x 32, :mod:`.render`) through 3 conv layers of 16
    channels -> 256 features, concatenated with the scaled start state x0 (4) and, unlike the
    reference (``box_features=False`` restores it), the queried box's scaled coordinates (4):
    a 32-pixel image resolves the table only to a 32nd of its side, the coordinates give the exact
    geometry. With ``goal_input=True`` (default False: the paper's fixed goal, and every model
    trained before the goal was an input), the scaled goal position (2) follows them, so one
    model plans toward any goal: exact coordinates, as for the box, where a goal channel in
    the image would place it only to a pixel and leave the renderer as it is.
    Then 3 ReLU layers of 128 and one logit per strategy class.
    """

    kind = "coco"
    any_obstacle_count = True
    renders_patches = True
    defaults = {
        "image_size": 32,
        "channels": 16,
        "hidden": (128, 128, 128),
        "box_features": True,
        "goal_input": False,
    }
    train_defaults = {"epochs": 40, "batch_size": 256, "lr": 1e-3}

    def __init__(self, config: FreeFlyerConfig, seed: int = 0, **hparams):
        super().__init__(config, seed, **hparams)
        if self.hparams["image_size"] % 8:
            raise ValueError(f"image_size must be a multiple of 8, got {self.hparams['image_size']}")
        if not isinstance(self.hparams["goal_input"], bool):
            raise ValueError(f"goal_input must be True or False, got {self.hparams['goal_input']!r}")

    def _build(self) -> nn.Module:
        h = self.hparams
        n_extra = (8 if h["box_features"] else 4) + (2 if h["goal_input"] else 0)
        net = _CocoNet(h["image_size"], h["channels"], n_extra, tuple(h["hidden"]), len(self.dictionary))
        return net.to(memory_format=torch.channels_last)  # faster on CPU; see render._compose

    def _extra(self, states: np.ndarray, query_boxes: np.ndarray, goals: np.ndarray | None) -> torch.Tensor:
        """The extra inputs (n, 4 to 10): states, the queried boxes (``box_features``), the
        scaled goal positions (``goal_input``: ``goals`` (n, 2))."""
        parts = [states, query_boxes] if self.hparams["box_features"] else [states]
        if self.takes_goal:
            parts.append(goals)
        return torch.from_numpy(np.concatenate(parts, axis=1))

    def _batch(self, samples: dict, idx: np.ndarray):
        i, j = np.divmod(idx, samples["n_obs"])
        image = render_samples(samples["boxes"][i], j, self.config.pos_max, self.hparams["image_size"])
        extra = self._extra(samples["states"][i], samples["scaled"][i, j], samples["goals"][i])
        return (torch.from_numpy(image), extra), samples["labels"][idx]

    def _patch_inputs(self, x0: np.ndarray, boxes: np.ndarray, xg: np.ndarray | None = None):
        """One scene's inputs for :meth:`NumpyMirror.patches`: (blue, query) in conv-patch
        order (:func:`render_patches`) and the extra features (the goal ``xg`` (4,) among them
        when the model takes it)."""
        pixels = render_patches(boxes, self.config.pos_max, self.hparams["image_size"])
        goal = xg if self.takes_goal else None
        return pixels, obstacle_extras(x0, boxes, self.config, self.hparams["box_features"], goal)

    def _scene_patch_inputs(self, x0: np.ndarray, boxes: np.ndarray, xg: np.ndarray | None = None):
        layout = patch_layout(self.config.pos_max, self.hparams["image_size"])
        goal = xg if self.takes_goal else None
        return obstacle_extras(x0, boxes, self.config, self.hparams["box_features"], goal), layout

    def _scene_inputs(self, x0: np.ndarray, boxes: np.ndarray, xg: np.ndarray | None = None):
        B, n_obs = boxes.shape[:2]
        size = self.hparams["image_size"]
        image = render_queries(boxes, self.config.pos_max, size).reshape(B * n_obs, 3, size, size)
        states = np.repeat(scaled_states(x0, self.config), n_obs, axis=0)
        goals = np.repeat(scaled_goals(xg, self.config), n_obs, axis=0) if self.takes_goal else None
        extra = self._extra(states, scaled_boxes(boxes, self.config).reshape(B * n_obs, 4), goals)
        return torch.from_numpy(image), extra


class _MlpNet(nn.Module):
    """An :func:`mlp` on one flat feature tensor."""

    def __init__(self, n_in: int, hidden: tuple[int, ...], n_out: int):
        super().__init__()
        self.body = mlp(n_in, hidden, n_out)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.body(features)

    def mirror_layers(self) -> tuple[tuple, nn.Sequential]:
        """What :class:`NumpyMirror` copies: no convolutions, the MLP."""
        return (), self.body


@register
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

    def _scene_inputs(self, x0: np.ndarray, boxes: np.ndarray, xg: np.ndarray | None = None):
        B, n_obs = boxes.shape[:2]
        i, j = np.divmod(np.arange(B * n_obs), n_obs)
        return (self._inputs(scaled_states(x0, self.config)[i], scaled_boxes(boxes, self.config)[i], j),)


# ---------------------------------------------------------------------------------------------
# Full-assignment predictors (baselines).


class AssignmentPredictor(Predictor, AssignmentRanker):
    """Predicts whole binary assignments (n_obs, N, 4); fixed number of obstacles."""

    k_eval: ClassVar[int] = 3

    def _assignment_shape(self) -> tuple[int, int, int]:
        return (self.n_obstacles, self.config.n_steps, N_FACES)

    def candidates_batch(self, x0: np.ndarray, boxes: np.ndarray, k: int) -> list[list[np.ndarray]]:
        raise NotImplementedError

    def candidates(self, scene: Scene, k: int = 1) -> list[np.ndarray]:
        """Up to k distinct int8 assignments (n_obs, N, 4), best first."""
        return self.candidates_batch(*scene_arrays(scene), k)[0]

    def hit_rates(self, data: Dataset, k: int) -> dict[str, float]:
        """Share of problems whose exact MICP assignment is the first / among the first k."""
        self.check_obstacles(data.obstacles.shape[1])
        truth = strategy_keys(data.y)
        hits1 = hitsk = 0
        for start in range(0, len(data), EVAL_SCENES):
            part = slice(start, start + EVAL_SCENES)
            for cands, key in zip(self.candidates_batch(data.x0[part], data.obstacles[part], k), truth[part]):
                keys = strategy_keys(np.stack(cands)) if cands else []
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


@register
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


@register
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
        choice("mode", self.hparams["mode"], ("neighbors", "centroids"))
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
        inverse = np.array([ids.setdefault(key, len(ids)) for key in strategy_keys(train.y)], np.int64)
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


@register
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
        keys = strategy_keys(train.y)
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
        return torch.tensor([self._lookup.get(key, -1) for key in strategy_keys(data.y)], dtype=torch.int64)

    def candidates_batch(self, x0: np.ndarray, boxes: np.ndarray, k: int) -> list[list[np.ndarray]]:
        logits = self._logits(x0, boxes)
        top = logits.topk(min(k, logits.shape[1]), dim=1).indices.numpy()
        return [list(self.assignments[row]) for row in top]

    def _state(self) -> dict:
        return {**super()._state(), "assignments": torch.from_numpy(self.assignments)}

    def _set_state(self, state: dict) -> None:
        self.assignments = state["assignments"].numpy().astype(np.int8)
        self._lookup = {key: c for c, key in enumerate(strategy_keys(self.assignments))}
        super()._set_state(state)
