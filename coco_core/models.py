"""The old home of the predictors, split by concept (see the README's layout); this module
re-exports every name it had, so old imports keep working:

- :mod:`coco_core.learn.checkpoint`: the checkpoint format, sha256 sidecars, the kind registry
  and :func:`load_predictor`;
- :mod:`coco_core.learn.train_loop`: :class:`TrainSettings`, :class:`FitState`, the loop;
- :mod:`coco_core.learn.numpy_engine`: :class:`NumpyMirror`;
- :mod:`coco_core.systems.free_flyer.features` and :mod:`~coco_core.systems.free_flyer.predictors`:
  the free-flyer's inputs and its five predictors.

``python -m coco_core.models checksum FILE...`` still writes checkpoint sidecars. Patching a
name here does not reach its defining module: patch that module.
"""

from coco_core.learn.checkpoint import (
    FORMAT,
    FORMAT_VERSION,
    KINDS,
    _plain,
    check_sha256,
    config_differences,
    file_sha256,
    from_checkpoint,
    load_predictor,
    main,
    read_checkpoint,
    save_atomic,
    sha256_path,
    write_sha256,
)
from coco_core.learn.numpy_engine import NumpyMirror
from coco_core.learn.train_loop import BatchHook, EpochHook, FitState, TrainSettings, _lr_at
from coco_core.systems.free_flyer.features import problem_features, scaled_boxes, scaled_states
from coco_core.systems.free_flyer.features import scene_arrays as _scene_arrays
from coco_core.systems.free_flyer.predictors import (
    EVAL_SCENES,
    KNN_CHUNK,
    AssignmentPredictor,
    CocoCNN,
    FixedSizeCoco,
    GlobalClassifier,
    KnnBaseline,
    PerObstaclePredictor,
    Predictor,
    RegressionBaseline,
    TorchPredictor,
    _class_metrics,
    _class_stats,
    _Classification,
    _CocoNet,
    _MlpNet,
    _ProblemTorchPredictor,
    mlp,
)

__all__ = [
    "EVAL_SCENES",
    "FORMAT",
    "FORMAT_VERSION",
    "KINDS",
    "KNN_CHUNK",
    "AssignmentPredictor",
    "BatchHook",
    "CocoCNN",
    "EpochHook",
    "FitState",
    "FixedSizeCoco",
    "GlobalClassifier",
    "KnnBaseline",
    "NumpyMirror",
    "PerObstaclePredictor",
    "Predictor",
    "RegressionBaseline",
    "TorchPredictor",
    "TrainSettings",
    "_Classification",
    "_CocoNet",
    "_MlpNet",
    "_ProblemTorchPredictor",
    "_class_metrics",
    "_class_stats",
    "_lr_at",
    "_plain",
    "_scene_arrays",
    "check_sha256",
    "config_differences",
    "file_sha256",
    "from_checkpoint",
    "load_predictor",
    "main",
    "mlp",
    "problem_features",
    "read_checkpoint",
    "save_atomic",
    "scaled_boxes",
    "scaled_states",
    "sha256_path",
    "write_sha256",
]

if __name__ == "__main__":
    raise SystemExit(main())
