"""The online solver for any system on the problem interface: θ -> the ranker's candidate
assignments -> pinned convex solves, in order, until one is verified feasible by the system's
own checker. The stopping rules (budget, ``max_solves``, ``best_of``, ``stop_confidence``, the
relaxation's rounding) are the one candidate loop's (:mod:`coco_core.online.search`); the
system's hooks give the screen, the pinned-solve reduction and the rounding.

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

from coco_core.generic.pinned import PinnedProblem, Relaxation
from coco_core.learn.protocols import Ranker, ranking_protocol
from coco_core.online.search import OnlineSettings, Tried, search
from coco_core.status import ERROR, FEASIBLE, NO_CANDIDATE, TIME_LIMIT
from coco_core.systems.base import System, Theta


def settings_for(ranker: Ranker, system: System | None = None, **changes) -> OnlineSettings:
    """The online settings a predictor file was made for (a chain's ``meta["online"]``; else
    the system's own defaults, :meth:`~coco_core.systems.base.System.online_defaults`), with
    ``changes`` on top."""
    defaults = {} if system is None else system.online_defaults()
    return OnlineSettings(**{**defaults, **ranker.meta.get("online", {}), **changes})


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
    """Built once per (system, predictor); ``solve(theta)`` per problem. ``ranker`` declares a
    way of ranking (:mod:`coco_core.learn.protocols`; TypeError otherwise); every way gives the
    scored stream (``iter_scored``) the candidate loop takes.

    Thread safety: :meth:`solve` holds a lock (the pinned problem is updated in place), so
    threads sharing one solver take turns; give each thread its own solver to run in parallel.
    """

    def __init__(self, system: System, ranker: Ranker, settings: OnlineSettings | None = None):
        ranking_protocol(ranker)  # TypeError unless declared; every declared way gives iter_scored
        meta_system = ranker.meta.get("system")
        if meta_system is not None and meta_system != system.name:
            raise ValueError(f"the predictor was trained for {meta_system!r}, not {system.name!r}")
        if ranker.meta.get("config") not in (None, json.loads(json.dumps(system.config_dict()))):
            raise ValueError("the predictor was trained for another configuration of the system; retrain it")
        settings = settings_for(ranker, system) if settings is None else settings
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
        try:
            stream = self.ranker.iter_scored(self.system.features(theta), s.max_solves)
            first = next(stream, None)  # the forward pass (later candidates come lazily)
        except Exception as exc:  # noqa: BLE001 - a status, not a crash
            return OnlineAnswer(ERROR, time_s=time.perf_counter() - t0, reason=f"predictor failed: {exc!r}")
        t1 = time.perf_counter()
        self.pinned.load(theta)
        system, pinned, relaxation = self.system, self.pinned, self.relaxation
        ranked = itertools.chain([] if first is None else [first], stream)
        triples = ((y, p, False) for y, p in itertools.islice(ranked, s.max_candidates))

        def attempt(y, checked: bool) -> Tried:
            if system.screen(theta, y) is not None:
                return Tried(True)
            ts = time.perf_counter()
            r = pinned.solve(y)
            ok = r.status == "optimal" and system.verify(theta, r.z, y).ok
            why = "" if ok else ("verifier" if r.status == "optimal" else r.status)
            decided = r.status in ("optimal", "infeasible")
            return Tried(False, ok, r.cost, r.z, why, decided, time.perf_counter() - ts)

        def rounding(failures: dict):
            status = relaxation.solve(theta)
            if status == "optimal":
                return system.rounding(theta, relaxation.z)
            failures[f"relaxation {status}"] = 1
            return None

        out = search(triples, attempt, s, t0, rounding if s.round_relaxation else None)
        common = dict(
            n_solves=out.n_solves,
            time_s=time.perf_counter() - t0,
            time_predict=t1 - t0,
            time_solves=out.time_solves,
        )
        if out.error is not None:
            stage, exc = out.error
            what = {"predictor": "predictor failed", "rounding": "the relaxation's rounding failed"}
            why = f"{what.get(stage, 'convex solve or verification failed')}: {exc!r}"
            return OnlineAnswer(ERROR, reason=why, **common)
        if out.best is not None:
            cost, z, y, found = out.best
            late = found > t0 + s.time_budget
            return OnlineAnswer(FEASIBLE, cost, z, np.asarray(y, np.int8), late=late, **common)
        if out.out_of_time:
            why = f"budget of {s.time_budget * 1e3:g} ms spent on {out.n_solves} candidates"
            return OnlineAnswer(TIME_LIMIT, reason=why, **common)
        what = ", ".join(f"{v} {k}" for k, v in sorted(out.failures.items()))
        why = f"none of {out.n_solves} candidate strategies gave a verified point ({what})"
        return OnlineAnswer(NO_CANDIDATE, reason=why, **common)
