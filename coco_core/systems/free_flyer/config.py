"""Configuration of the free-flyer MICP: one frozen dataclass, the reference values as defaults.

Every constant of the problem lives here once. The MICP, the pinned convex problem and the
verifier all read it from an instance of :class:`FreeFlyerConfig`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from coco_core.checks import Plain, choice

#: The 12 ft x 9 ft granite table of the reference, in metres.
TABLE = (3.6576, 2.7432)
#: 2 N of thrust on a 16.72 kg robot.
UMAX = 2.0 / 16.72

Cost = Literal["quadratic", "norm"]
Collision = Literal["knots", "path"]
Terminal = Literal["free", "rest"]


@dataclass(frozen=True)
class FreeFlyerConfig(Plain):
    """The planar free-flyer among axis-aligned boxes.

    ``n_steps`` counts inputs (the paper's N = 5); there are ``n_steps + 1`` knots.
    ``big_m`` is either a number (the reference's 100) or ``"tight"``: the smallest M per
    face that keeps a relaxed face trivially satisfied anywhere on the table.
    ``cost="quadratic"`` is the reference code's sum of weighted squares;
    ``cost="norm"`` is the paper's text, a sum of unsquared weighted 2-norms
    ``||Q^1/2 (x_k - xg)|| + ||R^1/2 u_k||``.

    ``collision="knots"`` is the paper's problem: every knot t = 1..N lies outside every box,
    and the path between knots may cut a corner. ``collision="path"`` keeps the whole
    continuous path out: per box and *segment* t = 0..N-1 one face is enforced at both end
    knots, pushed out by :attr:`path_margin` = umax dt^2 / 8, the largest distance between the
    zero-order-hold parabola and its chord (the binaries keep their shape, (box, segment, face)).
    ``terminal="rest"`` adds v_N = 0: then "the rest of a plan, then stay" is always a safe
    continuation, which a receding-horizon controller needs.
    """

    n_steps: int = 5
    n_obstacles: int = 8
    dt: float = 0.75
    pos_max: tuple[float, float] = TABLE
    vel_max: float = 0.2
    umax: float = UMAX
    q_diag: tuple[float, float, float, float] = (2.0, 2.0, 1.0, 1.0)
    r_diag: tuple[float, float] = (0.1, 0.1)
    big_m: float | Literal["tight"] = 100.0
    cost: Cost = "quadratic"
    collision: Collision = "knots"
    terminal: Terminal = "free"

    def __post_init__(self) -> None:
        for name, size in (("pos_max", 2), ("q_diag", 4), ("r_diag", 2)):
            value = getattr(self, name)
            try:
                ok = len(value) == size and all(isinstance(v, (int, float)) for v in value)
            except TypeError:
                ok = False
            if not ok:
                raise ValueError(f"{name} must be {size} numbers, got {value!r}")
        if not isinstance(self.n_steps, int) or self.n_steps < 1:
            raise ValueError(f"n_steps must be a positive integer, got {self.n_steps!r}")
        if not isinstance(self.n_obstacles, int) or self.n_obstacles < 0:
            raise ValueError(f"n_obstacles must be a non-negative integer, got {self.n_obstacles!r}")
        for name in ("dt", "vel_max", "umax"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        if len(self.pos_max) != 2 or not all(math.isfinite(v) and v > 0 for v in self.pos_max):
            raise ValueError(f"pos_max must be two positive finite numbers, got {self.pos_max!r}")
        if len(self.q_diag) != 4 or not all(math.isfinite(v) and v >= 0 for v in self.q_diag):
            raise ValueError(f"q_diag must be four non-negative numbers, got {self.q_diag!r}")
        if len(self.r_diag) != 2 or not all(math.isfinite(v) and v > 0 for v in self.r_diag):
            raise ValueError(f"r_diag must be two positive numbers, got {self.r_diag!r}")
        if self.big_m != "tight" and not (
            isinstance(self.big_m, (int, float)) and math.isfinite(self.big_m) and self.big_m > 0
        ):
            raise ValueError(f"big_m must be a positive number or 'tight', got {self.big_m!r}")
        choice("cost", self.cost, ("quadratic", "norm"))
        choice("collision", self.collision, ("knots", "path"))
        choice("terminal", self.terminal, ("free", "rest"))

    @property
    def path_margin(self) -> float:
        """How far a face is pushed out in the path-safe problem (0 for the knot-only one):
        within a step, |p(s) - chord(s)| = |u| s (dt - s) / 2 <= umax dt^2 / 8 per axis."""
        return self.umax * self.dt**2 / 8.0 if self.collision == "path" else 0.0

    @property
    def n_knots(self) -> int:
        return self.n_steps + 1

    @property
    def x_min(self) -> np.ndarray:
        """Lower state bound of every knot: (p_x, p_y, v_x, v_y)."""
        return np.array([0.0, 0.0, -self.vel_max, -self.vel_max])

    @property
    def x_max(self) -> np.ndarray:
        return np.array([self.pos_max[0], self.pos_max[1], self.vel_max, self.vel_max])

    @property
    def goal(self) -> np.ndarray:
        """The reference's fixed goal: 90 % of the table's extent, at rest."""
        return np.array([0.9 * self.pos_max[0], 0.9 * self.pos_max[1], 0.0, 0.0])

    def to_dict(self) -> dict:
        """Plain fields; ``collision`` and ``terminal`` only when not the paper's, so manifests
        and checkpoints of the knot-only problem read as before they existed."""
        out = dataclasses.asdict(self)
        for key, default in (("collision", "knots"), ("terminal", "free")):
            if out[key] == default:
                del out[key]
        return out
