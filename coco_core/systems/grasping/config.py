"""Configuration of the task-oriented grasping MI-SOCP: one frozen dataclass, the authors' values.

The defaults are the authors' constants (their repository, StanfordASL/CoCo:
``manipulation/manipulation.py``, ``manipulation/config/default.p``): 30 candidate contacts
on a cylinder of height 2 and radius 1 (a 5 x 6 grid of heights and angles perturbed
by a Halton sequence), at most 4 contacts, unit normal force bound, friction 0.1, and the 12
wrench directions V = [I_6, -I_6]. Smaller grids and fewer directions make the tiny instances
the tests solve by brute force.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from coco_core.checks import Plain, choice

#: the 12 wrench directions of the authors, as (axis, sign): columns of [I_6, -I_6]
ALL_DIRECTIONS = tuple(range(12))


@dataclass(frozen=True)
class GraspConfig(Plain):
    """One grasping problem family. ``directions`` picks columns of V = [I_6, -I_6] (0..11).

    ``mu`` is the friction coefficient (fixed at 0.1 as the authors did; it is part of θ in
    their code but never varied). θ is ``w``, one non-negative weight per direction.

    ``top_frame="authors"`` keeps the authors' frame at the top disk: their rotation for a
    normal of -z is diag(-1, -1, 1), which leaves the contact z axis pointing *out* of the top
    face, so a top contact's "normal" force pulls. Every quality of theirs comes from that
    geometry, so it is the default; ``"inward"`` uses diag(1, -1, -1), a pushing contact.
    """

    n_heights: int = 5
    n_angles: int = 6
    height: float = 2.0
    radius: float = 1.0
    halton_scale: float = 0.02
    max_contacts: int = 4
    f_max: float = 1.0
    mu: float = 0.1
    directions: tuple[int, ...] = ALL_DIRECTIONS
    top_frame: str = "authors"

    def __post_init__(self) -> None:
        choice("GraspConfig.top_frame", self.top_frame, ("authors", "inward"))
        for name in ("n_heights", "n_angles", "max_contacts"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"GraspConfig.{name} must be a positive integer, got {v!r}")
        for name in ("height", "radius", "f_max", "mu"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not v > 0:
                raise ValueError(f"GraspConfig.{name} must be a positive number, got {v!r}")
        if not isinstance(self.halton_scale, (int, float)) or not 0 <= self.halton_scale < 0.5:
            raise ValueError(f"GraspConfig.halton_scale must be in [0, 0.5), got {self.halton_scale!r}")
        d = tuple(self.directions)
        if not d or len(set(d)) != len(d) or any(not isinstance(i, int) or not 0 <= i < 12 for i in d):
            raise ValueError(
                f"GraspConfig.directions must be distinct column indices of [I_6, -I_6] in 0..11, got {d!r}"
            )
        object.__setattr__(self, "directions", d)

    @property
    def n_points(self) -> int:
        return self.n_heights * self.n_angles

    @property
    def n_dir(self) -> int:
        return len(self.directions)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["directions"] = list(self.directions)
        return d


#: the authors' problem
REFERENCE = GraspConfig()
#: a tiny instance the tests enumerate exhaustively: 9 candidates, 6 directions, 3 contacts
#: (every direction reachable; 2-height grids put half the points on the disks and reach little)
TINY = GraspConfig(n_heights=3, n_angles=3, max_contacts=3, directions=(0, 2, 4, 6, 8, 10))
