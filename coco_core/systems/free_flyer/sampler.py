"""Scene sampler after the reference data generation.

Box sides are drawn in [0.25, 0.75] m and inflated by 0.025 m on every side (so 0.30-0.80 m);
lower corners in [0.05, pos_max - 0.05 - 0.75]. Two generators are mixed: ``"random"`` spreads
non-overlapping boxes over the table, ``"between"`` places them up-and-right of an anchor start
(between the start and the goal). A box set is shared by ``group_size`` consecutive problems
(the reference also reuses a box set for several consecutive problems). Start positions are
uniform over the table, rejected while inside a box; start velocities uniform in
[-vel_max, vel_max]^2.

Two more generators follow the authors' older ones (``SamplerConfig.p_overlap``,
``p_find_obs``; both 0 by default, which keeps the paper distribution draw for draw):
``"overlap"`` is ``"random"`` without overlap rejection (the Julia-era generator behind the
paper's numbers); ``"find_obs"`` is ``"between"`` as the reference's ``find_obs`` makes it: each
box's lower corner is clamped to at least the anchor, so boxes may extend past the table edge
(up to anchor + 0.8 m), a box that intersects an accepted one is redrawn once and then kept
whatever it touches, and the anchor is drawn half the time over the table's lower-left quarter
(the Julia "between" mode). :func:`group_mode` says which generator made a problem's boxes.

Determinism: problem i's scene depends only on (seed, i); ``seed`` is an int or a tuple of
ints (datasets use (seed, split)). The box set of group g = i // group_size is drawn from
``default_rng([*seed, g, 0])``; problem i's start from ``default_rng([*seed, i, 1])``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.problem import Scene, inside_boxes


@dataclass(frozen=True)
class SamplerConfig:
    side_min: float = 0.25
    side_max: float = 0.75
    inflate: float = 0.025
    margin: float = 0.05
    p_between: float = 0.5  # share of the non-overlap-mode box sets from "between"
    p_overlap: float = 0.0  # share of box sets from "overlap" (no overlap rejection)
    p_find_obs: float = 0.0  # share of box sets from "find_obs" (overlaps, past the edge)
    group_size: int = 2
    random_goal: bool = False
    max_tries: int = 1000

    def __post_init__(self) -> None:
        if not 0 < self.side_min <= self.side_max:
            raise ValueError("need 0 < side_min <= side_max")
        if not 0.0 <= self.p_between <= 1.0:
            raise ValueError(f"p_between must be in [0, 1], got {self.p_between}")
        for name in ("p_overlap", "p_find_obs"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if self.p_overlap + self.p_find_obs > 1.0 + 1e-12:
            raise ValueError(f"p_overlap + p_find_obs must be <= 1, got {self.p_overlap} + {self.p_find_obs}")
        if self.group_size < 1:
            raise ValueError(f"group_size must be >= 1, got {self.group_size}")

    def to_dict(self) -> dict:
        """Every field; the coverage shares only when set (so the manifests of datasets made
        before them still match)."""
        d = asdict(self)
        for name in ("p_overlap", "p_find_obs"):
            if not d[name]:
                del d[name]
        return d

    def mix(self) -> dict[str, float]:
        """Expected share of box sets per generator."""
        rest = 1.0 - self.p_overlap - self.p_find_obs
        return {
            "random": rest * (1.0 - self.p_between),
            "between": rest * self.p_between,
            "overlap": self.p_overlap,
            "find_obs": self.p_find_obs,
        }


def _overlaps(box: np.ndarray, boxes: list[np.ndarray]) -> bool:
    return any(box[0] < b[1] and b[0] < box[1] and box[2] < b[3] and b[2] < box[3] for b in boxes)


def _draw_boxes(
    rng: np.random.Generator, n: int, config: FreeFlyerConfig, sc: SamplerConfig, low: np.ndarray
) -> np.ndarray:
    """n non-overlapping inflated boxes with lower corners in [low, pos_max - margin - side_max]."""
    hi_corner = np.array(config.pos_max) - sc.margin - sc.side_max
    low = np.minimum(np.maximum(low, sc.margin), hi_corner)
    for _ in range(sc.max_tries):
        boxes: list[np.ndarray] = []
        for _ in range(sc.max_tries):
            if len(boxes) == n:
                break
            corner = rng.uniform(low, hi_corner)
            side = rng.uniform(sc.side_min, sc.side_max, size=2)
            box = np.array([corner[0], corner[0] + side[0], corner[1], corner[1] + side[1]])
            box += np.array([-1.0, 1.0, -1.0, 1.0]) * sc.inflate
            if not _overlaps(box, boxes):
                boxes.append(box)
        if len(boxes) == n:
            return np.array(boxes).reshape(n, 4)
        low = np.full(2, sc.margin)  # too crowded up-and-right: fall back to the whole table
    raise RuntimeError(f"could not place {n} non-overlapping boxes")


def _draw_overlapping(rng: np.random.Generator, n: int, config: FreeFlyerConfig, sc: SamplerConfig):
    """n inflated boxes over the table, no overlap rejection (the Julia-era generator)."""
    hi_corner = np.array(config.pos_max) - sc.margin - sc.side_max
    corner = rng.uniform(sc.margin, hi_corner, size=(n, 2))
    side = rng.uniform(sc.side_min, sc.side_max, size=(n, 2))
    boxes = np.stack([corner[:, 0], corner[:, 0] + side[:, 0], corner[:, 1], corner[:, 1] + side[:, 1]], 1)
    return boxes + np.array([-1.0, 1.0, -1.0, 1.0]) * sc.inflate


def _draw_find_obs(rng, n: int, config: FreeFlyerConfig, sc: SamplerConfig, anchor: np.ndarray):
    """n boxes up-and-right of the anchor as the reference's ``find_obs``: the lower corner is
    clamped to at least the anchor (so a box may extend past the table edge); a box that
    intersects an accepted one is redrawn once, and the redraw is kept whatever it touches."""
    hi_corner = np.array(config.pos_max) - sc.margin - sc.side_max
    boxes: list[np.ndarray] = []
    for _ in range(n):
        for attempt in range(2):
            corner = np.maximum(rng.uniform(sc.margin, hi_corner), anchor)
            side = rng.uniform(sc.side_min, sc.side_max, size=2)
            box = np.array([corner[0], corner[0] + side[0], corner[1], corner[1] + side[1]])
            box += np.array([-1.0, 1.0, -1.0, 1.0]) * sc.inflate
            if attempt == 1 or not _overlaps(box, boxes):
                break
        boxes.append(box)
    return np.array(boxes).reshape(n, 4)


def group_mode(
    group: int,
    seed: int | tuple[int, ...],
    sampler: SamplerConfig,
    config: FreeFlyerConfig = FreeFlyerConfig(),
) -> str:
    """The generator of box set ``group``: "random", "between", "overlap" or "find_obs"."""
    return _group_draws(group, seed, config, sampler)[2]


def _group_draws(group: int, seed, config: FreeFlyerConfig, sampler: SamplerConfig):
    """(rng of the group's boxes, anchor, generator). Draws in the paper's order, so that
    with p_overlap = p_find_obs = 0 the scenes are those of the original sampler."""
    seeds = list(seed) if isinstance(seed, tuple) else [seed]
    g_rng = np.random.default_rng([*seeds, group, 0])
    anchor = g_rng.uniform(0.0, config.pos_max)
    mode = "between" if g_rng.uniform() < sampler.p_between else "random"
    if sampler.p_overlap or sampler.p_find_obs:
        u = np.random.default_rng([*seeds, group, 2]).uniform()
        if u < sampler.p_overlap:
            mode = "overlap"
        elif u < sampler.p_overlap + sampler.p_find_obs:
            mode = "find_obs"
            if u < sampler.p_overlap + 0.5 * sampler.p_find_obs:  # half: the lower-left quarter
                anchor = anchor * 0.5
    return g_rng, anchor, mode


def _draw_start(rng: np.random.Generator, config: FreeFlyerConfig, boxes: np.ndarray, tries: int):
    for _ in range(tries):
        p = rng.uniform(0.0, config.pos_max)
        if not inside_boxes(boxes, p).any():
            v = rng.uniform(-config.vel_max, config.vel_max, size=2)
            return np.r_[p, v]
    raise RuntimeError("could not place a start state outside the boxes")


def sample_scene(
    index: int,
    seed: int | tuple[int, ...],
    config: FreeFlyerConfig = FreeFlyerConfig(),
    sampler: SamplerConfig = SamplerConfig(),
    n_obstacles: int | None = None,
) -> Scene:
    """The scene of problem ``index`` under ``seed``."""
    if index < 0:
        raise ValueError(f"index must be >= 0, got {index}")
    n = config.n_obstacles if n_obstacles is None else n_obstacles
    group = index // sampler.group_size
    seeds = list(seed) if isinstance(seed, tuple) else [seed]
    g_rng, anchor, mode = _group_draws(group, seed, config, sampler)
    if mode == "between":
        boxes = _draw_boxes(g_rng, n, config, sampler, low=anchor)
    elif mode == "random":
        boxes = _draw_boxes(g_rng, n, config, sampler, low=np.zeros(2))
    elif mode == "overlap":
        boxes = _draw_overlapping(g_rng, n, config, sampler)
    else:
        boxes = _draw_find_obs(g_rng, n, config, sampler, anchor)
    xg = config.goal
    if sampler.random_goal:
        xg = np.r_[g_rng.uniform(0.0, config.pos_max), 0.0, 0.0]
    i_rng = np.random.default_rng([*seeds, index, 1])
    at_anchor = inside_boxes(boxes, anchor)
    if index % sampler.group_size == 0 and not at_anchor.any():
        # The group's first problem starts at the anchor the "between" boxes were placed from.
        x0 = np.r_[anchor, i_rng.uniform(-config.vel_max, config.vel_max, size=2)]
    else:
        x0 = _draw_start(i_rng, config, boxes, sampler.max_tries)
    return Scene(x0, xg, boxes, config)
