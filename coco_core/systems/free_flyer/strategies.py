"""Logical strategies: which big-M faces an optimal trajectory must relax, per obstacle.

The task-specific strategy of obstacle j is the set of faces (index ``4 t + f``, t = 0..N-1 for
knots 1..N) that the optimal trajectory violates: those must be relaxed (y = 1); every other
face could be enforced. It is stored as an integer bitmask over the ``4 N`` faces. A
:class:`StrategyDictionary` maps masks to class ids shared by all obstacles, and keeps as each
class's *pin* the MICP's own binary block of the first training (problem, obstacle) with that
mask, as the reference does. Pinning a problem's own class reproduces its optimum: the pin
relaxes every violated face and enforces only faces the optimum satisfies.
"""

from __future__ import annotations

import numpy as np

from coco_core.generic.strategies import StrategyDictionary as Dictionary
from coco_core.systems.free_flyer.problem import FACE_AXIS, FACE_SIGN, N_FACES

#: A face counts as violated when the knot is more than this far (m) on its wrong side.
VIOLATION_TOL = 1e-5


def violated_faces(x: np.ndarray, boxes: np.ndarray, tol: float = VIOLATION_TOL, config=None) -> np.ndarray:
    """Boolean (..., n_obs, N, 4): face f of box j violated at knot t + 1, or, for a path-safe
    ``config``, the face pushed out by ``config.path_margin`` violated at either end of
    segment t (knot t or t + 1).

    ``x`` is (..., N + 1, 4) and ``boxes`` (..., n_obs, 4); leading batch axes broadcast.
    """
    path = config is not None and config.collision == "path"
    p = x[..., :, :2] if path else x[..., 1:, :2]  # (..., N [+ 1], 2)
    coord = p[..., None, :, FACE_AXIS]  # (..., 1, N [+ 1], 4)
    offset = (FACE_SIGN * boxes)[..., :, None, :]  # (..., n_obs, 1, 4)
    if not path:
        return FACE_SIGN * coord - offset > tol
    broken = FACE_SIGN * coord - (offset - config.path_margin) > tol
    return broken[..., :-1, :] | broken[..., 1:, :]


def masks_from_faces(faces: np.ndarray) -> np.ndarray:
    """Bitmask int64 (..., n_obs) from a boolean (..., n_obs, N, 4) array; bit 4t+f."""
    flat = faces.reshape(*faces.shape[:-2], -1).astype(np.int64)
    if flat.shape[-1] > 63:
        raise ValueError(f"{flat.shape[-1]} faces per obstacle do not fit an int64 mask (at most 15 steps)")
    weights = np.left_shift(np.int64(1), np.arange(flat.shape[-1], dtype=np.int64))
    return flat @ weights


def strategy_masks(x: np.ndarray, boxes: np.ndarray, tol: float = VIOLATION_TOL, config=None) -> np.ndarray:
    """Per-obstacle strategy masks of optimal trajectories: (..., n_obs) int64 (``config``:
    see :func:`violated_faces`; None is the knot-only problem)."""
    return masks_from_faces(violated_faces(x, boxes, tol, config))


class StrategyDictionary(Dictionary):
    """Class ids for per-obstacle strategies, shared by all obstacles: the one
    :class:`coco_core.generic.strategies.StrategyDictionary` keyed by each strategy's face mask.

    Ids are deterministic: classes sorted by training frequency (descending), ties by mask.
    ``pins[c]`` is the (N, 4) binary block to pin for class c.
    """

    def __init__(self, n_steps: int, masks: np.ndarray, pins: np.ndarray, counts: np.ndarray):
        self.n_steps = int(n_steps)
        self.masks = np.asarray(masks, dtype=np.int64)  # (n_classes,)
        super().__init__(np.asarray(pins, dtype=np.int8), np.asarray(counts), self.masks.tolist())

    @classmethod
    def fit(cls, masks: np.ndarray, y: np.ndarray) -> StrategyDictionary:
        """From training masks (n, n_obs) and the MICP's binaries (n, n_obs, N, 4)."""
        n, n_obs = masks.shape
        rows = Dictionary.fit(y.reshape(n * n_obs, *y.shape[2:]), masks.ravel().tolist())
        return cls(y.shape[2], rows.keys, rows.pins, rows.counts)

    def extended(self, masks: np.ndarray, y: np.ndarray) -> StrategyDictionary:
        """This dictionary with the strategies of (masks, y) it lacks appended (by frequency,
        ties by mask), so existing class ids keep their meaning; counts add up."""
        new = StrategyDictionary.fit(masks, y)
        known = self.labels(new.masks)
        add = known < 0
        counts = self.counts.copy()
        counts[known[~add]] += new.counts[~add]
        return StrategyDictionary(
            self.n_steps,
            np.concatenate([self.masks, new.masks[add]]),
            np.concatenate([self.pins, new.pins[add]]).astype(np.int8),
            np.concatenate([counts, new.counts[add]]),
        )

    def labels(self, masks: np.ndarray) -> np.ndarray:
        """Class ids for masks; -1 where the strategy was never seen in training."""
        return self.label_keys(np.asarray(masks).ravel().tolist()).reshape(np.shape(masks))

    def to_dict(self) -> dict:
        return {
            "n_steps": self.n_steps,
            "masks": self.masks.tolist(),
            "pins": self.pins.reshape(len(self), -1).tolist(),
            "counts": self.counts.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> StrategyDictionary:
        n = d["n_steps"]
        pins = np.array(d["pins"], dtype=np.int8).reshape(-1, n, N_FACES)
        return cls(n, np.array(d["masks"], dtype=np.int64), pins, np.array(d["counts"]))
