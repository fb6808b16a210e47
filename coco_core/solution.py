"""The result record every solver in coco returns."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

OPTIMAL = "optimal"  # certified optimal (SCIP's MICP optimum, or a convex solve's optimum)
#: a verified feasible answer that no solver certified optimal (the online solver's answers,
#: SCIP's time-limited incumbents in :class:`coco_core.evaluate.ScipCapped`)
FEASIBLE = "feasible"
INFEASIBLE = "infeasible"
TIME_LIMIT = "time_limit"
ERROR = "error"
STATUSES = (OPTIMAL, INFEASIBLE, TIME_LIMIT, ERROR)  # of a Solution (FEASIBLE is an OnlineResult's)


@dataclass(frozen=True, eq=False)
class Solution:
    """A solver's answer. ``x``/``u``/``y`` are None when no point was found.

    ``status`` is one of :data:`STATUSES`; a time-limited solve that holds an incumbent keeps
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
