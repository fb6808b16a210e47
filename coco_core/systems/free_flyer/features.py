"""The predictors' inputs from a free-flyer scene, all O(1): positions (box coordinates
included) divided by the table size, velocities by ``vel_max``. (The CNN's images come from
:mod:`.render`.)"""

from __future__ import annotations

import numpy as np

from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.problem import Scene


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


def scene_arrays(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """One scene as a batch of one: x0 (1, 4), boxes (1, n_obs, 4)."""
    return scene.x0[None], scene.boxes[None]
