"""The one online solver of CoCo, for every system: a problem in, a verified point out, within
a control period.

problem -> the ranker's candidates (whole assignments; or, for a group ranker over a shared
dictionary whose system declares a group screen, per-group strategies combined best-first with
the screen and the clash search, :class:`coco_core.online.candidates.GroupCandidates`) -> the
system's attempt on each (pinned convex solve, independent verifier), within the budgets of the
candidate loop (:func:`coco_core.online.search.search`). What a system adds it declares through
the online hooks of :class:`coco_core.systems.base.System` (the base gives defaults); this
module never asks a system what it can do any other way.

The answer says no more than is known, in the one vocabulary of :mod:`coco_core.status`
(``feasible``, with ``late`` set when it came back after the budget; ``time_limit``;
``infeasible`` only when the system's proof holds; ``no_candidate``); ``error`` when something
raised or every convex solve failed numerically.
"""

from __future__ import annotations

import functools
import itertools
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from coco_core.generic.pinned import PinnedProblem, Relaxation
from coco_core.learn.protocols import GroupRanker, Ranker, ranking_protocol
from coco_core.online.candidates import GroupCandidates, check_log_probs, insert_after
from coco_core.online.search import OnlineSettings, search
from coco_core.status import ERROR, FEASIBLE, INFEASIBLE, NO_CANDIDATE, OPTIMAL, TIME_LIMIT
from coco_core.systems.base import System
from coco_core.threads import limit_threads


def settle(res: OnlineResult, system: System, pinned, out, t0: float, budget: float, what: str):
    """The one status rule, on ``res`` (``n_solves`` set) from a search's outcome ``out`` (its
    ``best``, ``out_of_time``, ``decided`` and ``failures``): ``feasible`` with the best point;
    else ``time_limit`` when the budget was spent; ``infeasible`` only when the system proves
    it; ``error`` when every convex solve failed numerically; else ``no_candidate``, whose
    reason is ``what`` with the failures counted. Then the total time and ``late``."""
    if out.best is not None:
        res.status, res.cost = FEASIBLE, out.best[0]
        for k, v in system.answer_point(out.best[1], out.best[2]).items():
            setattr(res, k, v)
    elif out.out_of_time or time.perf_counter() - t0 > budget:
        # the budget ran out, or the stream itself stopped at the deadline
        res.status = TIME_LIMIT
        res.reason = f"budget of {budget * 1e3:g} ms spent on {res.n_solves} candidates"
    elif (proof := system.proves_infeasible(pinned)) is not None:
        res.status, res.reason = INFEASIBLE, proof
    elif res.n_solves and not out.decided:
        res.reason = f"all {res.n_solves} convex solves failed numerically (no verdict)"
    else:
        failures = ", ".join(f"{v} {k}" for k, v in sorted(out.failures.items()))
        res.status, res.reason = NO_CANDIDATE, f"{what} ({failures})"
    res.time_total = time.perf_counter() - t0
    res.late = res.feasible and res.time_total > budget
    return res


def settings_for(ranker: Ranker, system: System | None = None, **changes) -> OnlineSettings:
    """The online settings a predictor file was made for (a chain's ``meta["online"]``; else
    the system's own defaults, :meth:`~coco_core.systems.base.System.online_defaults`), with
    ``changes`` on top."""
    defaults = {} if system is None else system.online_defaults()
    return OnlineSettings(**{**defaults, **ranker.meta.get("online", {}), **changes})


@dataclass
class OnlineResult:
    """The answer of :class:`OnlineSolver` (and of the harness's SCIP and Gurobi). ``status``:
    see the module docstring (``optimal`` only from a global solver); ``reason``: why there is
    no verified point. The point: ``cost``, ``y`` and what the system's
    :meth:`~coco_core.systems.base.System.answer_point` fills (``z``; the free-flyer's ``x``,
    ``u``). ``n_screened``: candidates rejected without a solve. Seconds: ``time_total`` end to
    end, ``time_render`` building the ranker's inputs (where it reports it), ``time_network``
    the forward pass and enumeration, ``time_solves``, ``time_verify``, ``solver_time`` (the
    solver's own report). ``late``: the answer came back after the budget."""

    status: str
    cost: float = float("nan")
    x: np.ndarray | None = None
    u: np.ndarray | None = None
    n_solves: int = 0
    n_screened: int = 0
    time_total: float = 0.0
    time_render: float = 0.0
    time_network: float = 0.0
    time_solves: float = 0.0
    time_verify: float = 0.0
    solver_time: float = 0.0
    info: dict = field(default_factory=dict)
    late: bool = False
    z: np.ndarray | None = None
    y: np.ndarray | None = None
    reason: str = ""

    @property
    def feasible(self) -> bool:
        """A verified point (certified optimal or not, late or not)."""
        return self.status in (FEASIBLE, OPTIMAL)

    def to_json(self) -> dict:
        """The free-flyer's output line (``python -m coco_core solve``)."""
        return {
            "status": self.status,
            "cost": None if not self.feasible else self.cost,
            "x": None if self.x is None else self.x.tolist(),
            "u": None if self.u is None else self.u.tolist(),
            "n_solves": self.n_solves,
            "n_screened": self.n_screened,
            "time_s": self.time_total,
            "late": self.late,
            **({"error": self.reason or "unknown failure"} if self.status == ERROR else {}),
        }


#: what failed, by the stage of the search that raised
_STAGES = {"predictor": "predictor failed", "solve": "convex solve or verification failed"}
_STAGES["rounding"] = "the relaxation's rounding failed"


class OnlineSolver:
    """Built once per (system, predictor); ``solve(theta)`` per problem. ``ranker`` declares a
    way of ranking (:mod:`coco_core.learn.protocols`; TypeError otherwise) that fits the system
    (:meth:`~coco_core.systems.base.System.check_ranker`). ``settings``: None takes the ranker's
    own (:func:`settings_for`). ``pinned``: a pinned solver to use instead of the system's, for
    every problem (so of one problem size). Pinned solvers are built once per size, outside the
    timed region.

    Thread safety: :meth:`solve` holds a lock (the pinned problems are updated in place), so
    threads sharing one solver take turns; give each thread its own solver to run in parallel.
    """

    def __init__(self, system: System, ranker, settings: OnlineSettings | None = None, pinned=None):
        way = ranking_protocol(ranker)  # TypeError unless declared
        system.check_ranker(ranker)
        settings = settings_for(ranker, system) if settings is None else settings
        self.system, self.ranker, self.settings = system, ranker, settings
        self.by_group = way is GroupRanker and ranker.dictionary is not None
        self._pinned: dict = {}
        self._given = pinned  # None: the system's, one per problem size
        self._timings: dict = {}
        self.candidates = GroupCandidates()
        # the system's convex relaxation, built here when the settings round it (outside the
        # timed region), else on the first rounding (settings replaced after construction)
        self.relaxation = Relaxation(system) if settings.round_relaxation else None
        limit_threads()  # the timed path runs on one thread, whatever OMP_NUM_THREADS says
        self._lock = threading.RLock()

    def pinned(self, size=None):
        """The pinned solver of problems of this size (the system's
        :meth:`~coco_core.systems.base.System.problem_size`), built on first use; the one given
        to the constructor, whatever the size."""
        if self._given is not None:
            return self._given
        p = self._pinned.get(size)
        if p is None:
            p = self._pinned[size] = self.system.pinned_solver(size) or PinnedProblem(self.system)
        return p

    def warm_up(self, theta) -> None:
        """One untimed solve (first-call costs: building the problem size's solver, caches)."""
        self.solve(theta)

    def stream(self, problem, pinned, deadline: float = np.inf):
        """The candidates of ``problem`` (loaded in ``pinned``), best first, as the candidate
        loop takes them: (assignment, the ranker's probability or NaN, passed the screen)."""
        s, system = self.settings, self.system
        screen = system.group_screen(pinned) if self.by_group else None
        if screen is not None:
            lp = self.ranker.group_log_probs(system.ranker_inputs(problem), self._timings)
            where = system.group_data(problem)
            check_log_probs(lp, len(where))
            yield from self.candidates.stream(lp, self.ranker.dictionary.pins, screen, where, s, deadline)
        else:
            for y, p in self.ranker.iter_scored(system.ranker_inputs(problem), s.max_solves):
                yield y, p, False

    def solve(self, theta, extra: tuple = (), extra_at: int = 0) -> OnlineResult:
        """The first verified point among the ranked candidates (or the cheapest, as the
        settings say). ``extra``: assignments to try beside the ranker's (a controller's
        shifted previous strategy), inserted after the ranker's first ``extra_at`` candidates;
        they count against the same budgets. Loading the problem, the forward pass, the solves
        and the verification are all timed."""
        with self._lock:
            return self._solve(theta, extra, extra_at)

    def _solve(self, theta, extra: tuple, extra_at: int) -> OnlineResult:
        s, system = self.settings, self.system
        problem = system.online_problem(theta)
        pinned = self.pinned(system.problem_size(problem))
        self._timings.clear()
        t0 = time.perf_counter()
        try:
            pinned.load(problem)
        except Exception as exc:  # noqa: BLE001 - a status, not a crash
            why = f"loading the problem failed: {type(exc).__name__}: {exc}"
            return OnlineResult(ERROR, time_total=time.perf_counter() - t0, reason=why)
        ranked = self.stream(problem, pinned, t0 + s.time_budget)
        if extra:
            nan = float("nan")
            ranked = insert_after(ranked, tuple((y, nan, False) for y in extra), extra_at)
        attempt = system.candidate_attempt(pinned, problem)
        rounding = functools.partial(self._round, problem) if s.round_relaxation else None
        out = search(itertools.islice(ranked, s.max_candidates), attempt, s, t0, rounding)
        render = self._timings.get("render", 0.0)
        res = OnlineResult(ERROR, n_solves=out.n_solves, n_screened=out.screened, time_render=render)
        res.time_network, res.time_solves = out.time_stream - render, out.time_solves
        res.time_verify, res.solver_time = out.time_verify, out.solver_time
        if out.error is not None:
            stage, exc = out.error
            res.reason = f"{_STAGES[stage]}: {type(exc).__name__}: {exc}"
            res.time_total = time.perf_counter() - t0
            return res
        what = f"none of {out.n_solves} candidate strategies gave a verified point"
        return settle(res, system, pinned, out, t0, s.time_budget, what)

    def _round(self, problem, failures: dict):
        """The candidate loop's rounding of the relaxation (``round_relaxation``)."""
        if self.relaxation is None:
            self.relaxation = Relaxation(self.system)
        status = self.relaxation.solve(problem)
        if status == "optimal":
            return self.system.rounding(problem, self.relaxation.z)
        failures[f"relaxation {status}"] = 1
        return None
