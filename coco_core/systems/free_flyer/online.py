"""The online CoCo solver of the free-flyer: a scene in, a verified trajectory out, within a
control period.

scene -> one batched forward pass over all obstacles -> combinations of per-obstacle strategies
enumerated best-first by joint score (:class:`coco_core.online.candidates.GroupCandidates`,
with the position screen as its screen hook) -> pinned convex solves until the first feasible
one that the independent verifier accepts, within a solve budget and a wall-clock budget.

The screen (:class:`.pinned.PositionScreen`, a necessary condition: it never rejects a
feasible strategy) checks each obstacle's ``screen_depth`` best classes alone against the
positions reachable from the start; with each strategy's intervals closed under travel it is
pairwise, so the enumeration walks only clash-free combinations (``pair_screen``). At long
horizons most combinations clash; generating and screening them one by one had used up the
candidate stream (and the budget) on combinations sharing one bad pair.

The reference implementation instead takes all top-1 first and then samples combinations of
top-2 choices with weights 1 / (1 + number of second choices), at most 3 solves: it never
looks past second choices and ignores how close the second choice is. Best-first visits the
same all-top-1 first, and then spends the next solves where the network is least sure.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from coco_core.learn.protocols import GroupRanker, ranking_protocol
from coco_core.online.candidates import GroupCandidates, check_log_probs, insert_after
from coco_core.online.search import OnlineSettings, Tried, search
from coco_core.status import ERROR, FEASIBLE, INFEASIBLE, NO_CANDIDATE, OPTIMAL, TIME_LIMIT
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.pinned import PinnedProblem
from coco_core.systems.free_flyer.problem import Scene
from coco_core.systems.free_flyer.verify import verify
from coco_core.threads import limit_threads


@dataclass
class OnlineResult:
    """What a control loop gets back. ``status``: feasible (a verified feasible trajectory: the
    optimum of its pinned problem, not certified globally optimal; every answer of
    :class:`OnlineSolver`), optimal (verified and certified globally optimal: only a global
    solver such as :class:`coco_core.systems.free_flyer.evaluate.ScipCapped` gives it),
    infeasible (proved: the start breaks every face of a box, so no strategy can hold),
    no_candidate (every candidate failed; nothing is proved about the MICP), time_limit (the
    budget ran out before any feasible answer) or error
    (``info["error"]`` says why). ``late``: the answer (feasible or optimal) is reported,
    but it came after the time budget, i.e. too late for its control period."""

    status: str
    cost: float = float("nan")
    x: np.ndarray | None = None
    u: np.ndarray | None = None
    n_solves: int = 0  # convex solves run
    n_screened: int = 0  # candidates rejected by the position screen, without a solve
    time_total: float = 0.0
    time_render: float = 0.0  # building the network's inputs (images)
    time_network: float = 0.0  # forward pass and candidate enumeration
    time_solves: float = 0.0
    time_verify: float = 0.0
    solver_time: float = 0.0  # solver-reported share, as the paper accounted time
    info: dict = field(default_factory=dict)
    late: bool = False  # a feasible answer found after the time budget

    @property
    def feasible(self) -> bool:
        """A verified feasible trajectory (certified optimal or not, late or not)."""
        return self.status in (FEASIBLE, OPTIMAL)

    def to_json(self) -> dict:
        return {
            "status": self.status,
            "cost": None if not self.feasible else self.cost,
            "x": None if self.x is None else self.x.tolist(),
            "u": None if self.u is None else self.u.tolist(),
            "n_solves": self.n_solves,
            "n_screened": self.n_screened,
            "time_s": self.time_total,
            "late": self.late,
            **({"error": str(self.info.get("error", "unknown failure"))} if self.status == ERROR else {}),
        }


def _reason(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def check_predictor_config(predictor, config: FreeFlyerConfig) -> None:
    """Raise ValueError if the predictor was built for another problem than ``config`` (another
    horizon, dt, table, cost...): its strategies would not fit the solver's problem. The
    obstacle count is not compared (a predictor checks the count it can take on each call)."""
    if not isinstance(config, FreeFlyerConfig):
        raise TypeError(f"config must be a FreeFlyerConfig, got {type(config).__name__}")
    theirs = getattr(predictor, "config", None)
    if not isinstance(theirs, FreeFlyerConfig):
        return  # a predictor without a config (a test oracle) is taken on trust
    a, b = dataclasses.asdict(theirs), dataclasses.asdict(config)
    diff = [f"{k}: predictor {a[k]!r} != solver {b[k]!r}" for k in a if k != "n_obstacles" and a[k] != b[k]]
    if diff:
        raise ValueError(
            "the predictor was trained for another problem than the solver's config ("
            + "; ".join(diff)
            + "): load the model trained for this config, or build the solver with the model's config"
        )


def _locked(method):
    """Run the method under the instance's ``_lock``."""

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        with self._lock:
            return method(self, *args, **kwargs)

    return wrapper


class OnlineSolver:
    """CoCo online, or any predictor on the same harness.

    ``predictor`` declares a way of ranking (:mod:`coco_core.learn.protocols`): a
    :class:`~coco_core.learn.protocols.GroupRanker` whose groups are the obstacles gives
    per-obstacle log-probabilities (``group_log_probs(scene, timings)`` over the shared
    ``dictionary`` of pins: CoCo and the fixed-size CoCo), enumerated here with the screen; any
    other declared way gives full assignments in try order (``candidates(scene, k)``:
    regression, KNN, global classifier). Anything else is a TypeError.

    Thread safety: one solver may be shared between threads; :meth:`solve` holds a lock, so
    calls on one solver run one at a time (the per-size Clarabel problems are updated in place
    and cannot serve two solves at once). For solves in parallel, give each thread its own
    OnlineSolver. The predictor's config must match ``config`` (checked here, ValueError).
    """

    def __init__(self, predictor, config: FreeFlyerConfig, settings: OnlineSettings = OnlineSettings()):
        check_predictor_config(predictor, config)
        self.predictor, self.config, self.settings = predictor, config, settings
        self._pinned: dict[int, PinnedProblem] = {}
        self.per_obstacle = ranking_protocol(predictor) is GroupRanker
        self._timings: dict = {}
        self.candidates = GroupCandidates()
        limit_threads()  # the timed path runs on one thread, whatever OMP_NUM_THREADS says
        self._lock = threading.RLock()

    def pinned(self, n_obstacles: int) -> PinnedProblem:
        if n_obstacles not in self._pinned:
            self._pinned[n_obstacles] = PinnedProblem(self.config, n_obstacles)
        return self._pinned[n_obstacles]

    def warm_up(self, scene: Scene) -> None:
        """Build the per-size problem and run the network once, outside any timed call."""
        self.solve(scene)

    def _assignments(self, scene: Scene, screen=None, deadline: float = np.inf) -> Iterator[np.ndarray]:
        s = self.settings
        if self.per_obstacle:
            self._timings.clear()
            lp = self.predictor.group_log_probs(scene, self._timings)
            check_log_probs(lp, scene.n_obstacles)
            yield from self.candidates.stream(
                lp, self.predictor.dictionary.pins, screen, scene.boxes, s, deadline
            )
        else:
            nan = float("nan")
            for y in self.predictor.candidates(scene, s.max_solves):
                yield y, nan, False

    @_locked
    def solve(self, scene: Scene, extra: tuple = (), extra_at: int = 0) -> OnlineResult:
        """The first verified feasible trajectory among the ranked candidates.

        ``extra``: assignments to try beside the predictor's (a controller's shifted previous
        strategy), inserted after the predictor's first ``extra_at`` candidates; they count
        against the same budgets.

        The per-size solver is built once, outside the timed region (call :meth:`warm_up` once
        per obstacle count to keep first-call costs out as well); loading the scene, the
        forward pass, the solves and the verification are all timed.
        """
        s = self.settings
        pinned = self.pinned(scene.n_obstacles)
        t0 = time.perf_counter()
        try:
            pinned.load(scene)
        except Exception as exc:  # noqa: BLE001
            return OnlineResult(ERROR, time_total=time.perf_counter() - t0, info={"error": _reason(exc)})
        deadline = t0 + s.time_budget
        nan = float("nan")
        extra = tuple((y, nan, False) for y in extra)
        ranked = insert_after(self._assignments(scene, pinned.screen, deadline), extra, extra_at)
        stream = itertools.islice(ranked, s.max_candidates)
        config = self.config

        def attempt(y, checked: bool) -> Tried:
            ts = time.perf_counter()
            sol = pinned.solve(y, None, checked)
            tm = time.perf_counter()
            decided = sol.status in (OPTIMAL, INFEASIBLE)
            # the fields of Tried, as a plain tuple (this runs per candidate)
            if "screened" in sol.info:
                return True, False, nan, None, "", decided, tm - ts, 0.0, sol.solve_time
            if not sol.optimal:
                return False, False, nan, None, sol.status, decided, tm - ts, 0.0, sol.solve_time
            ok = not verify(config, scene, sol.x, sol.u)
            tv = time.perf_counter() - tm
            return False, ok, sol.cost, sol, "" if ok else "verifier", decided, tm - ts, tv, sol.solve_time

        out = search(stream, attempt, s, t0)
        times = (out.time_stream, out.time_solves, out.time_verify, out.solver_time)
        counts = (out.n_solves, out.screened)
        if out.error is not None:
            return OnlineResult(
                ERROR,
                n_solves=out.n_solves,
                time_total=time.perf_counter() - t0,
                info={"error": _reason(out.error[1])},
            )
        if out.best is not None:
            res = self._result(FEASIBLE, counts, t0, *times, out.best[1], out.best[2])
            res.late = res.time_total > s.time_budget
            return res
        if out.out_of_time or time.perf_counter() - t0 > s.time_budget:
            # the budget ran out, or the stream itself stopped at the deadline
            return self._result(TIME_LIMIT, counts, t0, *times)
        if pinned.screen is not None and pinned.screen.proves_infeasible():
            return self._result(INFEASIBLE, counts, t0, *times)
        if out.n_solves and not out.decided:
            res = self._result(ERROR, counts, t0, *times)  # no verdict at all
            res.info["error"] = f"all {out.n_solves} convex solves failed numerically (no verdict)"
            return res
        return self._result(NO_CANDIDATE, counts, t0, *times)

    def _result(
        self, status, counts, t0, t_net, t_solves, t_verify, solver, sol=None, y=None
    ) -> OnlineResult:
        render = self._timings.get("render", 0.0)
        point = {} if sol is None else {"cost": sol.cost, "x": sol.x, "u": sol.u, "info": {"y": y}}
        return OnlineResult(
            status,
            n_solves=counts[0],
            n_screened=counts[1],
            time_total=time.perf_counter() - t0,
            time_render=render,
            time_network=t_net - render,
            time_solves=t_solves,
            time_verify=t_verify,
            solver_time=solver,
            **point,
        )
