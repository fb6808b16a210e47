"""The predictors' inputs from a free-flyer scene, all O(1): positions (box coordinates and
the goal included) divided by the table size, velocities by ``vel_max``. (The CNN's images come
from :mod:`.render`.)"""

from __future__ import annotations

import functools

import numpy as np

from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.problem import Scene


@functools.lru_cache(maxsize=32)
def _scales(config: FreeFlyerConfig) -> tuple[np.ndarray, np.ndarray]:
    """The divisors of a state [px, py, vx, vy] and of a box [x_min, x_max, y_min, y_max]."""
    px, py = config.pos_max
    states = np.array([px, py, config.vel_max, config.vel_max])
    boxes = np.array([px, px, py, py])
    states.setflags(write=False)
    boxes.setflags(write=False)
    return states, boxes


def scaled_states(x0: np.ndarray, config: FreeFlyerConfig) -> np.ndarray:
    """Start states (..., 4) with positions / table size and velocities / vel_max."""
    return (np.asarray(x0) / _scales(config)[0]).astype(np.float32)


def scaled_boxes(boxes: np.ndarray, config: FreeFlyerConfig) -> np.ndarray:
    """Boxes (..., 4) as fractions of the table: ``[x_min, x_max] / px``, ``[y_min, y_max] / py``."""
    return (np.asarray(boxes) / _scales(config)[1]).astype(np.float32)


def scaled_goals(xg: np.ndarray, config: FreeFlyerConfig) -> np.ndarray:
    """Goal positions (..., 2) / table size, from goal states (..., 4). The goal's velocity is
    left out: every goal the sampler draws is at rest, so it would be a constant input."""
    return (np.asarray(xg)[..., :2] / _scales(config)[0][:2]).astype(np.float32)


def obstacle_extras(
    x0: np.ndarray,
    boxes: np.ndarray,
    config: FreeFlyerConfig,
    with_boxes: bool,
    xg: np.ndarray | None = None,
) -> np.ndarray:
    """One scene's per-obstacle extra inputs, (n_obs, 8) float32: :func:`scaled_states` of x0
    (4,) on every row, then each box's :func:`scaled_boxes` (not when not ``with_boxes``), then,
    when the goal ``xg`` (4,) is given, :func:`scaled_goals` of it on every row (2 more
    columns). Written into one array: the same divisions and casts as calling each."""
    states, box_scale = _scales(config)
    n_base = 8 if with_boxes else 4
    out = np.empty((len(boxes), n_base if xg is None else n_base + 2), np.float32)
    out[:, :4] = np.asarray(x0) / states
    if with_boxes:
        out[:, 4:8] = np.asarray(boxes) / box_scale
    if xg is not None:
        out[:, n_base:] = np.asarray(xg)[:2] / states[:2]
    return out


def problem_features(x0: np.ndarray, boxes: np.ndarray, config: FreeFlyerConfig) -> np.ndarray:
    """The flat parameter vector [x0, all boxes] (B, 4 + 4 n_obs) of the fixed-size models."""
    boxes = np.asarray(boxes)
    flat = scaled_boxes(boxes, config).reshape(len(boxes), -1)
    return np.concatenate([scaled_states(x0, config), flat], axis=1)


def scene_arrays(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """One scene as a batch of one: x0 (1, 4), boxes (1, n_obs, 4)."""
    return scene.x0[None], scene.boxes[None]
