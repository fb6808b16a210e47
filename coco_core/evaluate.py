"""The one evaluation harness: every method on every test problem, one row each, and the rules
every summary shares.

What the harness does, for any system: one untimed warm-up solve per method (first-call costs
stay out of the times), then each problem in turn (the fastest of ``repeats`` solves where
asked: they give the same answer), the independent verifier's check of every answer counted as
feasible (a method that claims a point its system's verifier rejects is a bug: the run stops
and says which), progress on stderr, the per-problem file rewritten after each finished method
(so a kill keeps the methods done, and ``resume`` keeps those already complete), and the
summary's shares: feasible within the budget, and optimal of those with one tolerance
(:func:`coco_core.status.near_optimal`).

What differs, each system declares where it calls the harness: its methods (``name ->
solve``), how its problems are read, its reference costs J*, the columns of its rows, and which
of the shared numbers its summary reports under which names. The harness reads a method's
answer only through an adapter (:class:`Answer`, :func:`online_answer`), so it knows no
solver's record.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from coco_core.status import near_optimal


@dataclass(frozen=True)
class Answer:
    """What the harness reads of one method's answer to one problem.

    ``feasible``: the method says it holds a point its system's verifier accepted; ``point``:
    what the harness hands back to the verifier to check that claim (None: nothing to check).
    """

    status: str
    feasible: bool
    late: bool
    cost: float
    time_s: float
    n_solves: int
    point: Any = None

    def columns(self) -> dict:
        """The row's columns every system shares (its point excepted)."""
        keys = ("status", "feasible", "late", "cost", "time_s", "n_solves")
        return {k: getattr(self, k) for k in keys}


def online_answer(r) -> Answer:
    """The adapter for the online solver's record (:class:`coco_core.online.solver.OnlineResult`,
    also what the free-flyer's SCIP and Gurobi baselines answer): the point handed to the
    verifier is the record itself, each system's ``verify`` hook reads its fields (z and y; the
    free-flyer's x and u)."""
    return Answer(r.status, r.feasible, r.late, r.cost, r.time_total, r.n_solves, r)


@dataclass(frozen=True)
class Run:
    """How to run one system's methods on its problems.

    ``problem(i)``: the i-th test problem, as the methods take it; ``row(i, problem, raw,
    answer)``: the columns of its row after ``method`` (``raw``: the answer as the method
    returned it, ``answer``: as :attr:`read` reads it); ``read``: the adapter from a method's
    answer to :class:`Answer`; ``verify(problem, point)``: the
    system's independent verifier (True: accepted), asked about every answer that claims a
    feasible point (None: the methods' own checks stand, e.g. a record with no point to check).
    """

    problem: Callable[[int], Any]
    row: Callable[[int, Any, Any, Answer], dict]
    read: Callable[[Any], Answer]
    verify: Callable[[Any, Any], bool] | None = None
    repeats: int = 1
    progress: bool = True

    def __post_init__(self):
        if self.repeats < 1:
            raise ValueError(f"repeats must be >= 1, got {self.repeats}")

    def answers(self, name: str, solve: Callable, n: int, warm_up: bool = True):
        """(i, problem, raw answer, :class:`Answer`) for the first ``n`` problems, after one
        untimed solve of the first; each feasible claim checked."""
        from coco_core.progress import progress

        if n and warm_up:
            solve(self.problem(0))
        for i in progress(range(n), desc=name, disable=not self.progress, mininterval=1.0):
            p = self.problem(i)
            r = solve(p)
            for _ in range(self.repeats - 1):
                r = min(r, solve(p), key=lambda x: self.read(x).time_s)
            a = self.read(r)
            if a.feasible and self.verify is not None and a.point is not None and not self.verify(p, a.point):
                raise RuntimeError(
                    f"{name}: problem {i} answered feasible with a point the verifier rejects; "
                    "the method's own check disagrees with the system's verifier: fix the method"
                )
            yield i, p, r, a

    def rows(self, name: str, solve: Callable, n: int, warm_up: bool = True) -> list[dict]:
        """Per-problem rows of one method on the first ``n`` problems."""
        return [{"method": name, **self.row(*answer)} for answer in self.answers(name, solve, n, warm_up)]

    def method(self, name: str, solve: Callable, n: int, warm_up: bool = True) -> pd.DataFrame:
        """:meth:`rows` as a frame."""
        return pd.DataFrame(self.rows(name, solve, n, warm_up))

    def methods(
        self,
        methods: Mapping[str, Callable],
        n: int,
        path: Path | None = None,
        resume: bool = False,
    ) -> pd.DataFrame:
        """Every method in turn on the first ``n`` problems. ``path``: the per-problem parquet,
        rewritten after each finished method; ``resume``: keep the methods it already holds
        complete (``n`` rows) and run only the others."""
        frames = []
        if resume and path is not None and Path(path).exists():
            old = pd.read_parquet(path)
            done = old.groupby("method")["method"].count()
            keep = [m for m in done.index if done[m] == n]
            frames.append(old[old["method"].isin(keep)])
            print(f"resuming: kept {keep}", file=sys.stderr)
            methods = {k: v for k, v in methods.items() if k not in keep}
        for name, solve in methods.items():
            frames.append(self.method(name, solve, n))
            if path is not None:
                pd.concat(frames, ignore_index=True).to_parquet(path)  # each finished method survives a kill
        return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()


def within(time_s, budget: float, slack: float = 1.0) -> np.ndarray:
    """Which answers came within the budget (``slack``: a factor on it, for solvers whose own
    clock overshoots a deadline by a little)."""
    return np.asarray(time_s, float) <= budget * slack


def cost_stats(cost, reference, counted) -> dict:
    """Of the counted answers: the share within the optimality tolerance of the reference J*,
    and the mean and 90th percentile of J / J* (NaN when none is counted)."""
    counted = np.asarray(counted, bool)
    c, j = np.asarray(cost, float)[counted], np.asarray(reference, float)[counted]
    if not counted.any():
        return {"optimal_share": np.nan, "ratio_mean": np.nan, "ratio_p90": np.nan}
    ratio = c / j
    return {
        "optimal_share": float(near_optimal(c, j).mean()),
        "ratio_mean": float(ratio.mean()),
        "ratio_p90": float(np.quantile(ratio, 0.9)),
    }


def time_stats(time_s) -> dict:
    """Median, 90th and 99th percentile of the wall times over all problems, in ms."""
    ms = np.asarray(time_s, float) * 1e3
    return {
        "median_ms": float(np.median(ms)),
        "p90_ms": float(np.quantile(ms, 0.9)),
        "p99_ms": float(np.quantile(ms, 0.99)),
    }
