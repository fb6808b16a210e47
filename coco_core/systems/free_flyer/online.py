"""The online CoCo solver: parameters in, verified trajectory out, within a control period.

scene -> one batched forward pass over all obstacles -> combinations of per-obstacle strategies
enumerated best-first by joint score -> pinned convex solves until the first feasible one that
the independent verifier accepts, within a solve budget and a wall-clock budget.

Screening (:class:`.pinned.PositionScreen`, a necessary condition: it never rejects a
feasible strategy). Each obstacle's ``screen_depth`` best classes are checked alone against the
positions reachable from the start; the impossible ones are dropped before enumeration, so
``top_k`` counts only classes that could hold. Each combination is checked again before its
solve; a rejected one costs microseconds and no solve, so the budget goes to candidates that
could hold.

Pairwise enumeration (``pair_screen``). With each strategy's intervals closed under travel,
the screen is pairwise: a combination fails it exactly when two of its obstacles' choices
clash. So if the all-top-1 combination does not hold, one (n_obs * top_k)^2 clash table is
built and :func:`compatible_first` enumerates only clash-free combinations, best first. At
long horizons most combinations clash; generating and screening them one by one had used up
the candidate stream (and the budget) on combinations sharing one bad pair. When no untried
clash-free combination of the top_k classes is left, the search restarts with twice as many
classes per obstacle, up to ``widen_to`` (long horizons, many boxes: the top few classes of
every obstacle often hold no clash-free combination at all).

Candidate rule. Each obstacle j gets log-probabilities ``l_j(c)`` over the shared classes. A
combination (c_1..c_n) scores ``sum_j l_j(c_j)``, the log-probability of the joint strategy
if the obstacles' strategies were independent given θ. Combinations are visited in exactly
decreasing score (a heap over rank vectors, starting from all top-1 and stepping one
obstacle's rank at a time), limited to each obstacle's ``top_k`` classes. The reference instead
takes all top-1 first and then samples combinations of top-2 choices with weights
1 / (1 + number of second choices), at most 3 solves: it never looks past second choices and
ignores how close the second choice is. Best-first visits the same all-top-1 first, and then
spends the next solves where the network is least sure.
"""

from __future__ import annotations

import dataclasses
import functools
import heapq
import itertools
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from coco_core import checks
from coco_core import native as _native
from coco_core.learn.protocols import ObstacleRanker, ranking_protocol
from coco_core.status import ERROR, FEASIBLE, INFEASIBLE, NO_CANDIDATE, OPTIMAL, TIME_LIMIT
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.pinned import PinnedProblem
from coco_core.systems.free_flyer.problem import Scene
from coco_core.systems.free_flyer.verify import verify
from coco_core.threads import limit_threads

#: most strategies (obstacles x classes) in one pairwise clash table: it takes about
#: MAX_CLASH_ROWS^2 * 2 * n_steps bytes while built, so with many
#: boxes fewer classes per obstacle enter the pairwise search (1,000 boxes: 4)
MAX_CLASH_ROWS = 4096
#: memory for compatible_first's open nodes (bytes, roughly): caps its expansions when the
#: masks are large (many boxes); 12 boxes x 16 classes keep the full 100,000
MAX_SEARCH_BYTES = 200_000_000

#: an OnlineResult's statuses
ONLINE_STATUSES = (FEASIBLE, OPTIMAL, INFEASIBLE, NO_CANDIDATE, TIME_LIMIT, ERROR)


@dataclass(frozen=True)
class OnlineSettings:
    max_solves: int = 16  # convex solves; candidates the screen rejects do not count
    time_budget: float = 0.010  # seconds, the 100 Hz control period
    top_k: int = 4  # classes kept per obstacle
    #: after the first verified feasible candidate, try this many more and keep the cheapest
    #: (0: stop at the first feasible one, the paper's rule)
    extra_solves: int = 0
    #: candidates looked at in all, screened or solved: the stop when the budget is unbounded
    max_candidates: int = 256
    #: per obstacle, this many best classes go through the position screen on their own, and
    #: top_k is taken among the survivors (0: no per-obstacle screen)
    screen_depth: int = 32
    #: enumerate only the combinations that pass the position screen (its pairwise form: see
    #: PositionScreen.closure) instead of generating every combination and screening each
    pair_screen: bool = True
    #: with pair_screen, once no untried clash-free combination of the top_k classes is left,
    #: top_k doubles up to this many classes per obstacle (<= top_k: never)
    widen_to: int = 16

    def __post_init__(self) -> None:
        # numpy integers are accepted (stored as int); True, floats and None are refused
        for name, minimum in (
            ("max_solves", 1),
            ("top_k", 1),
            ("max_candidates", 1),
            ("screen_depth", 0),
            ("widen_to", 0),
            ("extra_solves", 0),
        ):
            object.__setattr__(self, name, checks.integer(name, getattr(self, name), minimum))
        budget = checks.number("time_budget", self.time_budget, 0.0, allow_inf=True)
        object.__setattr__(self, "time_budget", budget)  # seconds; inf: no wall-clock budget
        object.__setattr__(self, "pair_screen", checks.flag("pair_screen", self.pair_screen))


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


def _top_classes(log_probs: np.ndarray, k: int) -> np.ndarray:
    """(n_obs, k) ids of each obstacle's k best classes, unordered; 1 <= k <= n_classes."""
    n_obs, n_cls = log_probs.shape
    if k < n_cls:
        return np.argpartition(-log_probs, k - 1, axis=1)[:, :k]
    return np.tile(np.arange(n_cls), (n_obs, 1))


def _ranked_classes(log_probs: np.ndarray, top_k: int) -> tuple[np.ndarray, np.ndarray]:
    """(n_obs, k) class ids of each obstacle's top_k classes by rank, and their scores."""
    top = _top_classes(log_probs, min(top_k, log_probs.shape[1]))
    obs = np.arange(len(top))[:, None]  # plain indexing: what take_along_axis does, fewer calls
    by_rank = np.argsort(-log_probs[obs, top], axis=1, kind="stable")
    order = top[obs, by_rank]
    return order, log_probs[obs, order]


def best_first(log_probs: np.ndarray, top_k: int) -> Iterator[np.ndarray]:
    """Class combinations in decreasing joint log-probability, each obstacle within its top_k.

    Classes at -inf (ruled out) are never used; an obstacle with none left ends the stream.
    """
    n_obs, n_cls = log_probs.shape
    if n_obs == 0:
        yield np.zeros(0, dtype=np.int64)
        return
    order, ranked = _ranked_classes(log_probs, top_k)
    limit = np.isfinite(ranked).sum(axis=1).tolist()  # usable ranks per obstacle
    if min(limit) == 0:
        return
    start = (0,) * n_obs
    heap = [(-float(ranked[:, 0].sum()), start)]
    seen = {start}
    while heap:
        neg, ranks = heapq.heappop(heap)
        yield order[np.arange(n_obs), ranks]
        for j in range(n_obs):
            if ranks[j] + 1 < limit[j]:
                nxt = ranks[:j] + (ranks[j] + 1,) + ranks[j + 1 :]
                if nxt not in seen:
                    seen.add(nxt)
                    score = neg + float(ranked[j, ranks[j]] - ranked[j, ranks[j] + 1])
                    heapq.heappush(heap, (score, nxt))


def compatible_first(
    ranked: np.ndarray,
    clash: np.ndarray,
    max_nodes: int = 100_000,
    deadline: float = np.inf,
    native: bool = True,
) -> Iterator[tuple]:
    """Rank vectors in decreasing joint score, skipping every combination with a clashing pair.

    ``ranked`` (n_obs, k): each obstacle's scores by rank (-inf: unusable); ``clash``
    (n_obs, k, n_obs, k): True where two obstacles' choices cannot hold together. A best-first
    search over partial assignments, obstacle by obstacle: a node's bound is its score so far
    plus each remaining obstacle's best choice still compatible with it (forward checking), so
    complete assignments come out in exactly decreasing score, and a clash prunes a whole
    subtree instead of being met once per combination. The search stops after ``max_nodes``
    expansions or at ``deadline`` (a ``time.perf_counter`` value), so it never outlives the budget.

    Each obstacle's usable choices are one Python int (bit i: its i-th best choice), so the
    best one still allowed is the lowest set bit and forward checking is an ``&`` per
    obstacle: a node costs a few microseconds instead of a dozen numpy calls on tiny arrays.
    ``native``: run the search compiled (:mod:`coco_core.native`; the same rank vectors in the
    same order) when the library is available and k <= 62.
    """
    n_obs, k = ranked.shape
    if n_obs == 0:
        yield ()
        return
    # choices in decreasing score per obstacle (bit i = the i-th best), mapped back on output
    by_score = np.argsort(-ranked, axis=1, kind="stable")
    obs = np.arange(n_obs)[:, None]
    scores = ranked[obs, by_score]
    usable = np.isfinite(scores)
    if not usable[:, 0].all():
        return
    # the caller's ranks are already by score but for holes at -inf (the identity then)
    identity = bool((by_score == np.arange(k)).all())
    sorted_clash = (
        clash
        if identity
        else clash[obs[:, :, None, None], by_score[:, :, None, None], obs[None, None], by_score[None, None]]
    )
    # bits[j][a][o]: obstacle o's choices that clash with choice a of obstacle j
    bits, usable = _bitmasks(sorted_clash.reshape(n_obs * k * n_obs, k)), _bitmasks(usable)
    names = by_score.tolist()
    search = None
    if native and k <= 62:  # the same search compiled (coco_core.native)
        search = _native.best_first_search(scores, bits, usable, max_nodes, deadline)
    if search is not None:
        for ranks in search:
            yield tuple(names[o][a] for o, a in enumerate(ranks))
        return
    bits = bits.reshape(n_obs, k, n_obs).tolist()
    masks = _arc_consistent(usable.tolist(), bits)
    if masks is None:
        return
    scores = scores.tolist()
    heap = [(-sum(s[0] for s in scores), 0, 0.0, (), tuple(masks))]
    tie = itertools.count(1)
    for _ in range(max_nodes):
        if not heap or time.perf_counter() > deadline:
            return
        _, _, g, ranks, allowed = heapq.heappop(heap)
        j = len(ranks)
        if j == n_obs:
            yield tuple(names[o][a] for o, a in enumerate(ranks))
            continue
        mine, rest_masks = allowed[0], allowed[1:]
        row_scores, row_bits = scores[j], bits[j]
        while mine:
            low = mine & -mine
            mine ^= low
            a = low.bit_length() - 1
            kid = []
            rest = 0.0
            for o, m in enumerate(rest_masks, j + 1):
                m &= ~row_bits[a][o]
                if not m:
                    break
                kid.append(m)
                rest += scores[o][(m & -m).bit_length() - 1]
            else:
                g_kid = g + row_scores[a]
                heapq.heappush(heap, (-(g_kid + rest), next(tie), g_kid, (*ranks, a), tuple(kid)))


def _arc_consistent(masks: list, bits: list) -> list | None:
    """Each obstacle's usable choices (bit masks) less those that clash with every usable
    choice of some other obstacle, repeated until nothing changes (arc consistency); None when
    an obstacle is left with none, i.e. no clash-free combination exists. Only choices in no
    clash-free combination are removed, so the search yields the same combinations."""
    n = len(masks)
    masks = list(masks)
    changed = True
    while changed:
        changed = False
        for o in range(n):
            m, keep = masks[o], masks[o]
            while m:
                low = m & -m
                m ^= low
                row = bits[o][low.bit_length() - 1]
                for p in range(n):
                    if p != o and not masks[p] & ~row[p]:
                        keep ^= low
                        break
            if keep != masks[o]:
                if not keep:
                    return None
                masks[o], changed = keep, True
    return masks


def _bitmasks(flags: np.ndarray) -> np.ndarray:
    """(..., k) booleans -> (...,) Python ints with bit i set where flags[..., i]."""
    k = flags.shape[-1]
    if k <= 62:
        return flags.astype(np.int64) @ (np.int64(1) << np.arange(k, dtype=np.int64))
    weights = np.array([1 << i for i in range(k)], dtype=object)
    return flags.astype(object) @ weights


def screen_classes(
    log_probs: np.ndarray, pins: np.ndarray, boxes: np.ndarray, screen, depth: int, masks=None
) -> np.ndarray:
    """log_probs with -inf where an obstacle's own class (among its ``depth`` best) cannot hold.

    A class whose pin alone, for its box, empties the position intervals rules out every
    combination that uses it, so it is dropped before enumeration instead of after.
    ``masks``: ``screen.class_masks(pins == 0)``, computed once per dictionary (the same
    verdicts, without rebuilding the masks per scene).
    """
    n_obs, n_cls = log_probs.shape
    d = min(depth, n_cls)
    if d == 0 or n_obs == 0:
        return log_probs
    top = _top_classes(log_probs, d)
    out = np.full_like(log_probs, -np.inf)
    rows = np.repeat(np.arange(n_obs), d)
    cls = top.ravel()
    if masks is None:
        keep = ~screen.rejects(boxes[rows], pins[cls] == 0)
    else:
        keep = ~screen.rejects_classes(boxes, masks, rows, cls)
    rows, cls = rows[keep], cls[keep]
    out[rows, cls] = log_probs[rows, cls]
    return out


class NonFiniteOutput(ValueError):
    """The predictor gave NaN or +inf: a corrupt model or an input far outside its training."""


def check_log_probs(lp: np.ndarray, n_obstacles: int) -> None:
    """Raise :class:`NonFiniteOutput` unless ``lp`` is (n_obstacles, n) log-probabilities
    (finite or -inf: a class ruled out)."""
    lp = np.asarray(lp)
    if lp.ndim != 2 or lp.shape[0] != n_obstacles:
        raise ValueError(f"predictor gave log-probabilities of shape {lp.shape} for {n_obstacles} obstacles")
    if lp.dtype.kind == "f" and lp.max(initial=-np.inf) < np.inf:  # one pass: NaN, +inf fail it
        return
    bad = np.isnan(lp) | np.isposinf(lp)
    if bad.any():
        rows = np.flatnonzero(bad.any(axis=1))
        raise NonFiniteOutput(
            f"network output is not finite (NaN or +inf) for obstacles {rows[:10].tolist()}: the model "
            "weights may be corrupt, or the scene far outside the training range"
        )


def _insert(stream: Iterator, extra: tuple, at: int) -> Iterator:
    """``stream`` with ``extra`` inserted after its first ``at`` items (at the end if shorter)."""
    yield from itertools.islice(stream, at)
    yield from extra
    yield from stream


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

    ``predictor`` declares one of the two ranking protocols (:mod:`coco_core.learn.protocols`):
    an :class:`~coco_core.learn.protocols.ObstacleRanker` gives per-obstacle log-probabilities
    (``obstacle_log_probs(scene, timings)`` and a ``dictionary`` of pins: CoCo and the fixed-size
    CoCo), an :class:`~coco_core.learn.protocols.AssignmentRanker` full assignments in try order
    (``candidates(scene, k)``: regression, KNN, global classifier). Anything else is a TypeError.

    Thread safety: one solver may be shared between threads; :meth:`solve` holds a lock, so
    calls on one solver run one at a time (the per-size Clarabel problems are updated in place
    and cannot serve two solves at once). For solves in parallel, give each thread its own
    OnlineSolver. The predictor's config must match ``config`` (checked here, ValueError).
    """

    def __init__(self, predictor, config: FreeFlyerConfig, settings: OnlineSettings = OnlineSettings()):
        check_predictor_config(predictor, config)
        self.predictor, self.config, self.settings = predictor, config, settings
        self._pinned: dict[int, PinnedProblem] = {}
        self.per_obstacle = ranking_protocol(predictor) is ObstacleRanker
        self._timings: dict = {}
        self._class_masks: dict = {}  # id(screen) -> (pins, the screen's masks of them)
        limit_threads()  # the timed path runs on one thread, whatever OMP_NUM_THREADS says
        self._lock = threading.RLock()

    def pinned(self, n_obstacles: int) -> PinnedProblem:
        if n_obstacles not in self._pinned:
            self._pinned[n_obstacles] = PinnedProblem(self.config, n_obstacles)
        return self._pinned[n_obstacles]

    def _masks(self, screen, pins: np.ndarray) -> tuple:
        """The screen's per-class masks of the dictionary's pins, built once per pins array."""
        cached = self._class_masks.get(id(screen))
        if cached is None or cached[0] is not pins:
            cached = self._class_masks[id(screen)] = (pins, screen.class_masks(pins == 0))
        return cached[1]

    def warm_up(self, scene: Scene) -> None:
        """Build the per-size problem and run the network once, outside any timed call."""
        self.solve(scene)

    def _assignments(self, scene: Scene, screen=None, deadline: float = np.inf) -> Iterator[np.ndarray]:
        s = self.settings
        if self.per_obstacle:
            self._timings.clear()
            lp = self.predictor.obstacle_log_probs(scene, self._timings)
            check_log_probs(lp, scene.n_obstacles)
            pins = self.predictor.dictionary.pins
            if screen is not None and s.screen_depth and s.pair_screen and scene.n_obstacles:
                stream = self._lazy_screen(lp, pins, scene, screen, deadline)
            else:
                if screen is not None and s.screen_depth:
                    masks = self._masks(screen, pins)
                    lp = screen_classes(lp, pins, scene.boxes, screen, s.screen_depth, masks)
                if screen is not None and s.pair_screen:
                    stream = self._compatible(lp, pins, scene, screen, deadline)
                else:
                    stream = ((classes, False) for classes in best_first(lp, s.top_k))
            seen: set[bytes] = set()
            for classes, checked in stream:
                y = pins[classes]
                key = y.tobytes()
                if key not in seen:  # two classes can share a pin
                    seen.add(key)
                    yield y, checked
        else:
            for y in self.predictor.candidates(scene, s.max_solves):
                yield y, False

    def _lazy_screen(self, lp, pins, scene: Scene, screen, deadline: float) -> Iterator[np.ndarray]:
        """:func:`screen_classes` then :meth:`_compatible`, with the first candidate early: the
        all-top-1 combination goes out unscreened (the solve screens it as a whole, which
        rejects it whenever one of its strategies fails alone), and the full screen (depth
        classes per obstacle) runs only if the stream goes on: most scenes stop at the first
        candidate. The caller skips the repeat."""
        s, masks = self.settings, self._masks(screen, pins)
        best = lp.argmax(axis=1)
        if np.isfinite(lp[np.arange(len(lp)), best]).all():
            yield best, False
        lp = screen_classes(lp, pins, scene.boxes, screen, s.screen_depth, masks)
        yield from self._compatible(lp, pins, scene, screen, deadline)

    def _compatible(self, lp, pins, scene: Scene, screen, deadline: float) -> Iterator[np.ndarray]:
        """Class combinations that pass the position screen, best first. The all-top-1
        combination goes first unchecked (most scenes stop there, and the solve screens it);
        the clash table is built only if the stream goes on. When the clash-free combinations
        of the top_k classes run out, the search restarts with twice as many classes (up to
        ``widen_to``; combinations already tried are skipped by the caller)."""
        s, masks = self.settings, self._masks(screen, pins)
        order, ranked = _ranked_classes(lp, s.top_k)
        n_obs = len(order)
        if np.isfinite(ranked[:, 0]).all():
            yield order[:, 0], False
        if n_obs == 0:
            return
        usable = int(np.isfinite(lp).sum(axis=1).max())
        same = np.arange(n_obs)
        k_cap = max(1, MAX_CLASH_ROWS // n_obs)  # the clash table's memory grows as (n_obs k)^2
        order, ranked = order[:, :k_cap], ranked[:, :k_cap]
        while True:
            k = order.shape[1]
            clash, alone = screen.clash_classes(scene.boxes, masks, order)
            ranked = np.where(alone, -np.inf, ranked)
            # each search node holds an (n_obs, k) mask, and a node pushes up to k children
            nodes = int(min(100_000, MAX_SEARCH_BYTES // (n_obs * k * k)))
            for ranks in compatible_first(ranked, clash, max_nodes=max(nodes, 1), deadline=deadline):
                yield order[same, list(ranks)], True  # clash-free: it passes the position screen
            if k >= min(s.widen_to, usable, k_cap) or time.perf_counter() > deadline:
                return
            order, ranked = _ranked_classes(lp, min(2 * k, s.widen_to, k_cap))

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
        extra = tuple((y, False) for y in extra)
        stream = itertools.islice(
            _insert(self._assignments(scene, pinned.screen, deadline), extra, extra_at), s.max_candidates
        )
        t_net = t_solves = t_verify = solver = 0.0
        n, screened, status, verdicts = 0, 0, NO_CANDIDATE, 0
        best, extra, slowest = None, s.extra_solves, 0.0
        t_mark = time.perf_counter()
        try:
            for y, checked in stream:
                t_now = time.perf_counter()
                t_net += t_now - t_mark  # the forward pass runs lazily, before the first candidate
                if t_now - t0 > s.time_budget:
                    status = TIME_LIMIT
                    break
                if n == s.max_solves:
                    break
                # an extra solve must not push the answer past the budget
                if best is not None and (extra == 0 or t_now - t0 + 2 * slowest > s.time_budget):
                    break
                sol = pinned.solve(y, None, checked)
                t_mark = time.perf_counter()
                t_solves += t_mark - t_now
                solver += sol.solve_time
                verdicts += sol.status in (OPTIMAL, INFEASIBLE)
                if "screened" in sol.info:
                    screened += 1
                    continue
                n += 1
                extra -= best is not None
                slowest = max(slowest, t_mark - t_now)
                if sol.optimal:
                    ok = not verify(self.config, scene, sol.x, sol.u)
                    t_verify += time.perf_counter() - t_mark
                    t_mark = time.perf_counter()
                    if ok and (best is None or sol.cost < best[0].cost):
                        best = (sol, y)
                    if best is not None and extra == 0:
                        break
        except Exception as exc:  # noqa: BLE001 - a controller gets a status, not a traceback
            return OnlineResult(
                ERROR, n_solves=n, time_total=time.perf_counter() - t0, info={"error": _reason(exc)}
            )
        counts = (n, screened)
        if best is None and status == NO_CANDIDATE and time.perf_counter() - t0 > s.time_budget:
            status = TIME_LIMIT  # the stream itself stopped at the deadline
        if best is not None:
            res = self._result(FEASIBLE, counts, t0, t_net, t_solves, t_verify, solver, *best)
            res.late = res.time_total > s.time_budget
            return res
        if status == NO_CANDIDATE and pinned.screen is not None and pinned.screen.proves_infeasible():
            return self._result(INFEASIBLE, counts, t0, t_net, t_solves, t_verify, solver)
        if status == NO_CANDIDATE and n and not verdicts:
            status = ERROR  # every candidate ended in a numerical failure: no verdict at all
            res = self._result(status, counts, t0, t_net, t_solves, t_verify, solver)
            res.info["error"] = f"all {n} convex solves failed numerically (no verdict)"
            return res
        return self._result(status, counts, t0, t_net, t_solves, t_verify, solver)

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
