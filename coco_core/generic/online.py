"""The online solver for any system: θ -> ranked candidate assignments -> pinned convex
solves, in order, until one is verified feasible by the system's own checker.

Budget: candidates are tried while the wall-clock budget (``time_budget``, end to end from
the call) lasts and at most ``max_solves`` of them. ``best_of = m`` keeps solving until m
candidates have been solved (screened ones do not count) and returns the cheapest verified
one, or, when none of those m holds, the first that does after them. ``round_relaxation``
adds one last candidate when every ranked one failed: the system's rounding of the convex
relaxation's solution (:meth:`~coco_core.systems.base.System.rounding`).

The answer says no more than is known: ``feasible`` (a verified point; the optimum of its
pinned problem, never certified globally optimal), ``late`` is set when that point came
after the budget (only the solve that was running when the budget ran out can finish
late), ``time_limit`` when the budget ran out before any feasible candidate, and
``no_candidate`` when every candidate was tried and failed: the MICP may still be
feasible, nothing was proved about it.
"""

from __future__ import annotations

import itertools
import json
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from coco_core import checks
from coco_core.generic.pinned import PinnedProblem, Relaxation
from coco_core.generic.predictors import Ranker
from coco_core.status import ERROR, FEASIBLE, NO_CANDIDATE, TIME_LIMIT
from coco_core.systems.base import System, Theta


@dataclass(frozen=True)
class OnlineSettings:
    """``best_of``: solve until that many candidates were solved and keep the cheapest verified
    one (1: the first verified, the authors' rule), except that a verified candidate the
    predictor gave probability >= ``stop_confidence`` ends the search at once when it is the
    cheapest so far (None: never). ``round_relaxation``: try the system's rounding of the
    relaxation once ``round_after`` (>= 1) solved candidates gave no verified point (None: only
    after every ranked candidate)."""

    max_solves: int = 10  # the authors' top 10
    time_budget: float = 0.010  # seconds
    best_of: int = 1
    stop_confidence: float | None = None
    round_relaxation: bool = False
    round_after: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "max_solves", checks.integer("max_solves", self.max_solves, 1))
        object.__setattr__(self, "best_of", checks.integer("best_of", self.best_of, 1))
        if not isinstance(self.round_relaxation, bool):
            raise ValueError(f"round_relaxation must be True or False, got {self.round_relaxation!r}")
        if self.stop_confidence is not None:
            c = checks.number("stop_confidence", self.stop_confidence, 0.0)
            if c > 1.0:
                raise ValueError(f"stop_confidence must be a probability in [0, 1] or None, got {c}")
            object.__setattr__(self, "stop_confidence", c)
        if self.round_after is not None:
            object.__setattr__(self, "round_after", checks.integer("round_after", self.round_after, 1))
        object.__setattr__(
            self, "time_budget", checks.number("time_budget", self.time_budget, 0.0, allow_inf=True)
        )


def settings_for(ranker: Ranker, **changes) -> OnlineSettings:
    """The online settings a predictor file was made for (a chain's ``meta["online"]``; the
    defaults otherwise), with ``changes`` on top."""
    return OnlineSettings(**{**ranker.meta.get("online", {}), **changes})


@dataclass
class OnlineAnswer:
    status: str
    cost: float = float("nan")
    z: np.ndarray | None = None
    y: np.ndarray | None = None
    n_solves: int = 0
    time_s: float = 0.0
    time_predict: float = 0.0
    time_solves: float = 0.0
    late: bool = False
    reason: str = ""
    info: dict = field(default_factory=dict)

    @property
    def feasible(self) -> bool:
        return self.status == FEASIBLE


class OnlineSolver:
    """Built once per (system, predictor); ``solve(theta)`` per problem.

    Thread safety: :meth:`solve` holds a lock (the pinned problem is updated in place), so
    threads sharing one solver take turns; give each thread its own solver to run in parallel.
    """

    def __init__(self, system: System, ranker: Ranker, settings: OnlineSettings = OnlineSettings()):
        meta_system = ranker.meta.get("system")
        if meta_system is not None and meta_system != system.name:
            raise ValueError(f"the predictor was trained for {meta_system!r}, not {system.name!r}")
        if ranker.meta.get("config") not in (None, json.loads(json.dumps(system.config_dict()))):
            raise ValueError("the predictor was trained for another configuration of the system; retrain it")
        self.system, self.ranker, self.settings = system, ranker, settings
        self.pinned = system.pinned_solver() or PinnedProblem(system)
        self.relaxation = Relaxation(system) if settings.round_relaxation else None
        self._lock = threading.RLock()

    def warm_up(self, theta: Theta) -> None:
        """One untimed solve (first-call costs: allocation, caches)."""
        self.solve(theta)

    def solve(self, theta: Theta) -> OnlineAnswer:
        with self._lock:
            return self._solve(theta)

    def _solve(self, theta: Theta) -> OnlineAnswer:
        s, t0 = self.settings, time.perf_counter()
        deadline = t0 + s.time_budget
        try:
            stream = self.ranker.iter_scored(self.system.features(theta), s.max_solves)
            first = next(stream, None)  # the forward pass (later candidates come lazily)
        except Exception as exc:  # noqa: BLE001 - a status, not a crash
            return OnlineAnswer(ERROR, time_s=time.perf_counter() - t0, reason=f"predictor failed: {exc!r}")
        t1 = time.perf_counter()
        self.pinned.load(theta)
        n, t_solves, failures, best, out_of_time = 0, 0.0, {}, None, False
        tried: list[np.ndarray] = []

        def attempt(y) -> bool:
            """Solve one candidate; True when it is the new best verified point."""
            nonlocal n, t_solves, best
            tried.append(y)
            if self.system.screen(theta, y) is not None:
                failures["screened"] = failures.get("screened", 0) + 1
                return False
            ts = time.perf_counter()
            r = self.pinned.solve(y)
            n += 1
            ok = r.status == "optimal" and self.system.verify(theta, r.z, y).ok
            t_solves += time.perf_counter() - ts
            if ok:
                if best is None or r.cost < best[0]:
                    best = (r.cost, r.z, np.asarray(y, np.int8), time.perf_counter())
                    return True
            else:
                why = "verifier" if r.status == "optimal" else r.status
                failures[why] = failures.get(why, 0) + 1
            return False

        def round_now() -> None:
            status = self.relaxation.solve(theta)
            if status == "optimal":
                y = self.system.rounding(theta, self.relaxation.z)
                if y is not None and not any(np.array_equal(y, c) for c in tried):
                    attempt(y)
            else:
                failures[f"relaxation {status}"] = 1

        def stopped(why: str) -> OnlineAnswer:
            return OnlineAnswer(
                ERROR,
                n_solves=n,
                time_s=time.perf_counter() - t0,
                time_predict=t1 - t0,
                time_solves=t_solves,
                reason=why,
            )

        rounded = not s.round_relaxation
        ranked = itertools.chain([] if first is None else [first], stream)
        while True:
            try:
                y, p = next(ranked)
            except StopIteration:
                break
            except Exception as exc:  # noqa: BLE001 - a status, not a crash
                return stopped(f"predictor failed: {exc!r}")
            if time.perf_counter() >= deadline:
                out_of_time = True
                break
            try:
                new_best = attempt(y)
                if best is None and not rounded and s.round_after is not None and n >= s.round_after:
                    rounded = True
                    if time.perf_counter() < deadline:
                        round_now()
                    else:
                        out_of_time = True  # the rounding was due and the budget was spent
                        break
            except Exception as exc:  # noqa: BLE001
                return stopped(f"convex solve or verification failed: {exc!r}")
            if new_best and s.stop_confidence is not None and p >= s.stop_confidence:
                break  # a confident candidate that verified (and is the cheapest so far)
            if best is not None and n >= s.best_of:
                break
        if best is None and not rounded:
            if time.perf_counter() >= deadline:
                out_of_time = True
            else:
                try:
                    round_now()
                except Exception as exc:  # noqa: BLE001
                    return stopped(f"the relaxation's rounding failed: {exc!r}")
        end = time.perf_counter()
        common = dict(n_solves=n, time_s=end - t0, time_predict=t1 - t0, time_solves=t_solves)
        if best is not None:
            return OnlineAnswer(FEASIBLE, best[0], best[1], best[2], late=best[3] > deadline, **common)
        if out_of_time:
            return OnlineAnswer(
                TIME_LIMIT, reason=f"budget of {s.time_budget * 1e3:g} ms spent on {n} candidates", **common
            )
        what = ", ".join(f"{v} {k}" for k, v in sorted(failures.items()))
        return OnlineAnswer(
            NO_CANDIDATE, reason=f"none of {n} candidate strategies gave a verified point ({what})", **common
        )
