"""The result record every solver in coco returns."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from coco_core.status import ERROR, FEASIBLE, INFEASIBLE, OPTIMAL, TIME_LIMIT

__all__ = ["ERROR", "FEASIBLE", "INFEASIBLE", "OPTIMAL", "SOLUTION_STATUSES", "TIME_LIMIT", "Solution"]

#: the statuses of one solver call (a convex solve's ``optimal`` is its own problem's optimum)
SOLUTION_STATUSES = (OPTIMAL, INFEASIBLE, TIME_LIMIT, ERROR)


@dataclass(frozen=True, eq=False)
class Solution:
    """A solver's answer. ``x``/``u``/``y`` are None when no point was found.

    ``status`` is one of :data:`SOLUTION_STATUSES`; a time-limited solve that holds an incumbent keeps
    ``status="time_limit"`` with the incumbent in x, u, y. ``solve_time`` is wall-clock seconds
    around the solver call; ``build_time`` the model construction before it.
    """

    status: str
    cost: float = float("nan")
    x: np.ndarray | None = None
    u: np.ndarray | None = None
    y: np.ndarray | None = None
    solve_time: float = float("nan")
    build_time: float = 0.0
    nodes: int = 0
    gap: float = float("nan")
    info: dict = field(default_factory=dict)

    @property
    def has_point(self) -> bool:
        return self.x is not None

    @property
    def optimal(self) -> bool:
        return self.status == OPTIMAL
