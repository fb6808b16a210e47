"""The one candidate loop of CoCo's online solvers: ranked candidates in, the best verified
point out, within a solve budget and a wall-clock budget.

Every online solver in coco (the free-flyer's, and the generic one that serves every other
system) builds its candidate stream and a function that tries one candidate (its pinned convex
solve and the independent verifier), then calls :func:`search`. The stopping rules live here
once:

- the budget: a candidate is taken only while ``time_budget`` (end to end from ``t0``) lasts,
  at most ``max_solves`` of them are solved, at most ``max_candidates`` are looked at;
- ``extra_solves``: after the first verified point, this many more solves (each only when the
  slowest solve so far, twice, still fits the budget), keeping the cheapest;
- ``best_of = m``: solve until m candidates were solved and keep the cheapest verified one (or
  the first that holds after them); ``stop_confidence``: a verified candidate the ranker gave
  at least this probability ends the search when it is the cheapest so far;
- ``round_after``: when given a rounding of the relaxation, it is tried once that many solved
  candidates gave no verified point, or after every ranked candidate.

A candidate the screen rejects costs no solve and counts in ``screened``, not in ``n_solves``.
The loop says what happened (:class:`Outcome`); each solver turns that into its answer and
status (:mod:`coco_core.status`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from coco_core import checks


@dataclass(frozen=True)
class OnlineSettings:
    """The online settings of every system (see the module docstring for the stopping rules;
    a system may declare its own defaults, :meth:`coco_core.systems.base.System.online_defaults`).
    ``top_k``, ``screen_depth``, ``pair_screen`` and ``widen_to`` steer the enumeration of
    per-group strategies (:class:`coco_core.online.candidates.GroupCandidates`);
    ``round_relaxation`` adds the system's rounding of the relaxation as a last candidate."""

    max_solves: int = 16  # convex solves of ranked candidates; screened ones do not count
    time_budget: float = 0.010  # seconds, the 100 Hz control period
    top_k: int = 4  # classes kept per group
    #: after the first verified feasible candidate, try this many more and keep the cheapest
    #: (0: stop at the first feasible one, the paper's rule)
    extra_solves: int = 0
    #: candidates looked at in all, screened or solved: the stop when the budget is unbounded
    max_candidates: int = 256
    #: per group, this many best classes go through the screen on their own, and top_k is
    #: taken among the survivors (0: no per-group screen)
    screen_depth: int = 32
    #: enumerate only the combinations that pass a pairwise screen instead of generating
    #: every combination and screening each
    pair_screen: bool = True
    #: with pair_screen, once no untried clash-free combination of the top_k classes is left,
    #: top_k doubles up to this many classes per group (<= top_k: never)
    widen_to: int = 16
    #: solve until this many candidates were solved, keeping the cheapest verified one
    best_of: int = 1
    #: a verified candidate the ranker gave at least this probability ends the search when it is
    #: the cheapest so far (None: never)
    stop_confidence: float | None = None
    #: try the system's rounding of the convex relaxation, once ``round_after`` (>= 1) solved
    #: candidates gave no verified point (None: only after every ranked candidate)
    round_relaxation: bool = False
    round_after: int | None = None

    def __post_init__(self) -> None:
        # numpy integers are accepted (stored as int); True, floats and None are refused
        for name, minimum in (
            ("max_solves", 1),
            ("top_k", 1),
            ("max_candidates", 1),
            ("screen_depth", 0),
            ("widen_to", 0),
            ("extra_solves", 0),
            ("best_of", 1),
        ):
            object.__setattr__(self, name, checks.integer(name, getattr(self, name), minimum))
        budget = checks.number("time_budget", self.time_budget, 0.0, allow_inf=True)
        object.__setattr__(self, "time_budget", budget)  # seconds; inf: no wall-clock budget
        object.__setattr__(self, "pair_screen", checks.flag("pair_screen", self.pair_screen))
        if not isinstance(self.round_relaxation, bool):
            raise ValueError(f"round_relaxation must be True or False, got {self.round_relaxation!r}")
        if self.stop_confidence is not None:
            c = checks.number("stop_confidence", self.stop_confidence, 0.0)
            if c > 1.0:
                raise ValueError(f"stop_confidence must be a probability in [0, 1] or None, got {c}")
            object.__setattr__(self, "stop_confidence", c)
        if self.round_after is not None:
            object.__setattr__(self, "round_after", checks.integer("round_after", self.round_after, 1))


class Tried(NamedTuple):
    """One candidate's verdict (an attempt on the hot path may return a plain tuple of the
    same fields, in this order). ``screened``: rejected without a solve; else ``solved`` with
    ``ok`` (the verifier accepted ``point``, of cost ``cost``) or the failure ``why``;
    ``decided``: the convex solver reached a verdict (optimal or infeasible), as opposed to a
    numerical failure; ``solve_s``/``verify_s``/``solver_s``: the seconds of the solve, the
    verification and the solver's own report."""

    screened: bool
    ok: bool = False
    cost: float = float("nan")
    point: Any = None
    why: str = ""
    decided: bool = True
    solve_s: float = 0.0
    verify_s: float = 0.0
    solver_s: float = 0.0


class Outcome:
    """What :func:`search` found: the best verified point (``best``: cost, point, candidate,
    the clock when it was found), the counts and times, whether the budget ran out
    (``out_of_time``), the failures by reason, and ``error`` (the stage and the exception)
    when something raised."""

    __slots__ = ("best", "n_solves", "screened", "decided", "out_of_time", "failures", "time_stream")
    __slots__ += ("time_solves", "time_verify", "solver_time", "error")

    def __init__(self) -> None:
        self.best: tuple | None = None
        self.n_solves = self.screened = self.decided = 0
        self.out_of_time = False
        self.failures: dict = {}
        self.time_stream = self.time_solves = self.time_verify = self.solver_time = 0.0
        self.error: tuple[str, BaseException] | None = None


def search(
    stream: Iterator[tuple[Any, float, bool]],
    attempt: Callable[[Any, bool], Tried],
    s,
    t0: float,
    rounding: Callable[[dict], Any] | None = None,
) -> Outcome:
    """Try the candidates of ``stream`` ((candidate, ranker's probability or NaN, passed the
    screen already) triples, best first) with ``attempt`` until a stopping rule of the settings
    ``s`` holds (see the module docstring). ``rounding``, when given, returns one more
    candidate (or None, having noted why in the failures dict it is given) from the relaxation;
    it is tried once, as ``s.round_after`` says, and does not count against ``max_solves``."""
    out, budget = Outcome(), s.time_budget
    best, extra, slowest, tried, ranked = None, s.extra_solves, 0.0, [], 0
    rounded = rounding is None
    t_mark = time.perf_counter()

    def one(y, checked: bool, from_ranker: bool = True) -> bool:
        """Try y; True when it is the new best verified point."""
        nonlocal best, extra, slowest, ranked
        if rounding is not None:
            tried.append(y)
        screened, ok, cost, point, why, decided, solve_s, verify_s, solver_s = attempt(y, checked)
        out.time_solves += solve_s
        out.time_verify += verify_s
        out.solver_time += solver_s
        out.decided += decided
        if screened:
            out.screened += 1
            out.failures["screened"] = out.failures.get("screened", 0) + 1
            return False
        out.n_solves += 1
        ranked += from_ranker
        extra -= best is not None
        slowest = max(slowest, solve_s)
        if ok and (best is None or cost < best[0]):
            best = (cost, point, y, time.perf_counter())
            return True
        if not ok:
            out.failures[why] = out.failures.get(why, 0) + 1
        return False

    def round_now() -> None:
        y = rounding(out.failures)
        if y is not None and not any(np.array_equal(y, c) for c in tried):
            one(y, False, from_ranker=False)

    while True:
        try:
            y, p, checked = next(stream)
        except StopIteration:
            break
        except Exception as exc:  # noqa: BLE001 - a status, not a crash
            out.error = ("predictor", exc)
            break
        t_now = time.perf_counter()
        out.time_stream += t_now - t_mark  # the forward pass runs lazily, before the first candidate
        if t_now - t0 > budget:
            out.out_of_time = True
            break
        if ranked == s.max_solves:
            break
        # an extra solve must not push the answer past the budget
        if best is not None and extra > 0 and t_now - t0 + 2 * slowest > budget:
            break
        try:
            new_best = one(y, checked)
            if best is None and not rounded and s.round_after is not None and out.n_solves >= s.round_after:
                rounded = True
                if time.perf_counter() - t0 > budget:
                    out.out_of_time = True  # the rounding was due and the budget was spent
                    break
                round_now()
        except Exception as exc:  # noqa: BLE001
            out.error = ("solve", exc)
            break
        t_mark = time.perf_counter()
        if new_best and s.stop_confidence is not None and p >= s.stop_confidence:
            break  # a confident candidate that verified (and is the cheapest so far)
        if best is not None and extra <= 0 and out.n_solves >= s.best_of:
            break
    if out.error is None and best is None and not rounded:
        if time.perf_counter() - t0 > budget:
            out.out_of_time = True
        else:
            try:
                round_now()
            except Exception as exc:  # noqa: BLE001
                out.error = ("rounding", exc)
    out.best = best
    return out
