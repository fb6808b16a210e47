"""CoCo with relax-and-branch repair: the per-obstacle CNN's confident strategies pinned, the
others relaxed, and a small best-first branch and bound over the network's classes for the
obstacles the relaxed trajectory actually hits (an opt-in method beside the paper's rule).

Why. At long horizons and with many boxes the CNN's top class is right for most obstacles but
not for all, and the joint enumeration of :mod:`coco_core.online.candidates` must then guess
every wrong obstacle at once: the right combination sits deep in a combinatorial stream. Most
wrong guesses concern boxes the optimal trajectory never touches, where any strategy that
leaves the box alone is as good. Relaxing an obstacle (every face binary set to 1) drops its
constraints: the pinned convex problem then bounds from below every strategy of that obstacle,
and when its trajectory misses the box the answer holds for the whole problem.

The search, per problem:

- one forward pass;
- the root pins every obstacle whose best class has probability >= ``confident`` and passes
  the screen alone, and relaxes the others (a second root relaxes all, tried when the first
  has no point);
- a node's pinned solve gives a lower bound over its subtree. A point the independent verifier
  accepts is an incumbent; a point that enters relaxed boxes gets children: first
  (``round_hits``) every box it enters rounded, held at each knot on the face the trajectory is
  least inside of (and, ``round_one_side``, on one face for all the knots inside it); then, for
  the box it enters deepest, one child per class among its ``branch_k`` best classes that
  pass the screen alone (screened when first branched on);
- until the first incumbent the search dives (``dive``: the first child of the node just
  solved comes next), then takes nodes best bound first (ties: the deeper, then the likelier).
  It stops when the incumbent is within ``gap`` of every open bound (optimal over the tree),
  after ``extra_solves`` solves past the first incumbent, at ``max_solves``, or when the next
  solve would not fit the budget (``improve_budget`` for the solves past the first incumbent);
- with no point and budget left, the paper's candidate stream (:class:`OnlineSolver`'s own
  search, on the same forward pass) goes on for what is left of the budget.

The answer keeps the online solver's contract (:mod:`coco_core.online.solver`): every point
returned passed the independent verifier, ``infeasible`` only when the screen proves it,
``time_limit`` when the budget ran out first, ``no_candidate`` otherwise.
"""

from __future__ import annotations

import heapq
import itertools
import time
from dataclasses import dataclass

import numpy as np

from coco_core import checks
from coco_core.online.candidates import check_log_probs
from coco_core.online.search import OnlineSettings, search
from coco_core.online.solver import OnlineResult, OnlineSolver, settle
from coco_core.status import ERROR
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.system import FreeFlyer
from coco_core.systems.free_flyer.verify import TOL, face_distances, verify

#: a relaxed obstacle in a node's assignment
FREE = -1
#: violations that name a box a relaxed obstacle may have caused (index: (knot or step, box))
_BOX_KINDS = ("collision", "path")


@dataclass(frozen=True)
class RepairSettings:
    """The relax-and-branch search (module docstring). ``confident``: top-1 probability at which
    the root pins an obstacle's strategy (> 1: relax every obstacle); ``branch_k``: classes per
    branched obstacle; ``max_solves``: pinned solves in the tree; ``extra_solves``: solves past
    the first verified point to close the gap (None: until the tree proves it or the budget
    ends); ``fallback``: the paper's candidate stream after a tree with no point."""

    confident: float = 0.9
    branch_k: int = 3
    max_solves: int = 8
    extra_solves: int | None = 2
    fallback: bool = True
    #: a branched obstacle's classes stop once their probabilities add up to this (>= 1: all
    #: ``branch_k``)
    branch_mass: float = 1.0
    #: until the first verified point, go on with the likeliest child of the node just solved
    #: (depth first) instead of the best bound
    dive: bool = True
    #: seconds from the start within which solves past the first verified point may end (None:
    #: the whole budget): what bounds the time of the answers that were found early
    improve_budget: float | None = 0.005
    #: a node whose trajectory enters relaxed boxes first tries them all rounded: each held, at
    #: every knot, on the face the trajectory is least inside of (knot collisions only)
    round_hits: bool = True
    #: after that rounding, a second: each entered box held on one face (the least entered, summed
    #: over the knots inside it) at every knot inside it
    round_one_side: bool = True
    #: the search stops once no open bound is below the incumbent by more than this share of it
    gap: float = 1e-3

    def __post_init__(self) -> None:
        object.__setattr__(self, "confident", checks.number("confident", self.confident, 0.0))
        object.__setattr__(self, "branch_k", checks.integer("branch_k", self.branch_k, 1))
        object.__setattr__(self, "max_solves", checks.integer("max_solves", self.max_solves, 1))
        if self.extra_solves is not None:
            object.__setattr__(self, "extra_solves", checks.integer("extra_solves", self.extra_solves, 0))
        object.__setattr__(self, "fallback", checks.flag("fallback", self.fallback))
        object.__setattr__(self, "branch_mass", checks.number("branch_mass", self.branch_mass, 0.0))
        object.__setattr__(self, "dive", checks.flag("dive", self.dive))
        object.__setattr__(self, "round_one_side", checks.flag("round_one_side", self.round_one_side))
        object.__setattr__(self, "round_hits", checks.flag("round_hits", self.round_hits))
        if self.improve_budget is not None:
            object.__setattr__(
                self, "improve_budget", checks.number("improve_budget", self.improve_budget, 0.0)
            )
        object.__setattr__(self, "gap", checks.number("gap", self.gap, 0.0))


class _Tree:
    """One problem's search state: the nodes, the incumbent and the counts."""

    __slots__ = ("first", "best", "n_solves", "n_screened", "decided", "failures", "out_of_time")
    __slots__ += ("t_solves", "t_verify", "solver_s")

    def __init__(self) -> None:
        self.best = None  # (cost, Solution, y)
        self.first = None  # (solves, cost) at the first verified point
        self.n_solves = self.n_screened = self.decided = 0
        self.t_solves = self.t_verify = self.solver_s = 0.0
        self.failures: dict = {}
        self.out_of_time = False


class RepairSolver(OnlineSolver):
    """The free-flyer's online solver with relax-and-branch repair (module docstring); the
    fallback uses ``settings`` (:class:`OnlineSettings`, whose ``time_budget`` is the budget of
    the whole call) and the tree ``repair``. Same interface and answer as :class:`OnlineSolver`."""

    def __init__(
        self,
        system: FreeFlyer,
        ranker,
        settings: OnlineSettings | None = None,
        repair: RepairSettings = RepairSettings(),
    ):
        super().__init__(system, ranker, settings)
        if not self.by_group:
            raise TypeError("relax-and-branch repair needs a per-obstacle ranker over a dictionary (CocoCNN)")
        if not isinstance(repair, RepairSettings):
            raise TypeError(f"repair must be RepairSettings, got {type(repair).__name__}")
        self.repair = repair

    def _solve(self, theta, extra: tuple, extra_at: int) -> OnlineResult:
        if extra:  # a controller's shifted strategy: the plain search takes it
            return super()._solve(theta, extra, extra_at)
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
        tree, res = _Tree(), OnlineResult(ERROR)
        stage = "predictor"
        try:
            lp = np.asarray(self.ranker.group_log_probs(system.ranker_inputs(problem), self._timings))
            check_log_probs(lp, problem.n_obstacles)
            t_net = time.perf_counter()
            res.time_render = self._timings.get("render", 0.0)
            res.time_network = t_net - t0 - res.time_render
            stage = "solve"
            out_of_time = self._tree(problem, pinned, lp, tree, t0)
        except Exception as exc:  # noqa: BLE001 - a status, not a crash
            res.reason = f"{stage} failed: {type(exc).__name__}: {exc}"
            res.time_total = time.perf_counter() - t0
            return res
        fell_back = None
        if tree.best is None and self.repair.fallback and not out_of_time:
            fell_back = self._fallback(problem, pinned, lp, t0)
        res.n_solves, res.n_screened = tree.n_solves, tree.n_screened
        res.time_solves, res.time_verify, res.solver_time = tree.t_solves, tree.t_verify, tree.solver_s
        if fell_back is not None:
            res.n_solves += fell_back.n_solves
            res.n_screened += fell_back.screened
            res.time_network += fell_back.time_stream
            res.time_solves += fell_back.time_solves
            res.time_verify += fell_back.time_verify
            res.solver_time += fell_back.solver_time
            out_of_time = fell_back.out_of_time
            if fell_back.error is not None:
                stage, exc = fell_back.error
                res.reason = f"fallback {stage} failed: {type(exc).__name__}: {exc}"
                res.time_total = time.perf_counter() - t0
                return res
            if fell_back.best is not None:
                tree.best = (fell_back.best[0], fell_back.best[1], fell_back.best[2])
            for k, v in fell_back.failures.items():
                tree.failures[k] = tree.failures.get(k, 0) + v
            tree.decided += fell_back.decided
        res.info["tree"] = fell_back is None
        res.info["first"] = tree.first
        tree.out_of_time = out_of_time
        return settle(
            res,
            system,
            pinned,
            tree,
            t0,
            s.time_budget,
            f"no verified point from {res.n_solves} pinned solves",
        )

    def _fallback(self, problem, pinned, lp: np.ndarray, t0: float):
        """The paper's candidate stream (on the forward pass already made) for what is left of
        the budget."""
        s, system = self.settings, self.system
        screen = system.group_screen(pinned)
        pins = self.ranker.dictionary.pins
        where = system.group_data(problem)
        ranked = self.candidates.stream(lp, pins, screen, where, s, t0 + s.time_budget)
        attempt = self.system.candidate_attempt(pinned, problem)
        return search(itertools.islice(ranked, s.max_candidates), attempt, s, t0)

    def _tree(self, problem, pinned, lp: np.ndarray, tree: _Tree, t0: float) -> bool:
        """The best-first relax-and-branch search; True when the budget stopped it."""
        r, budget = self.repair, self.settings.time_budget
        improve = budget if r.improve_budget is None else min(budget, r.improve_budget)
        config, pins = self.system.config, self.ranker.dictionary.pins
        n_obs, n_steps = problem.n_obstacles, config.n_steps
        boxes = problem.boxes
        children = _Children(lp, pins, boxes, pinned.screen, self.candidates, self.settings.screen_depth, r)
        root = children.root()
        free_root = (FREE,) * n_obs
        y = np.ones((n_obs, n_steps, 4), np.float64)
        steps = np.arange(n_steps)
        knots = config.collision != "path"  # knot collisions: checked here before the verifier
        tie = itertools.count()
        heap = [(-np.inf, 0, 0.0, next(tie), root)]
        seen = {root}
        slowest, after_best, clock = 0.0, 0, time.perf_counter

        def relax_all(node) -> None:
            if node is root and root != free_root and free_root not in seen:
                seen.add(free_root)  # the confident pins clash: relax them all
                heapq.heappush(heap, (-np.inf, 0, 0.0, next(tie), free_root))

        dive = None  # before the first verified point: the likeliest child next (depth first)
        while heap or dive is not None or (tree.best is None and free_root not in seen):
            if not heap and dive is None:  # nothing verified under the confident pins
                seen.add(free_root)
                heap.append((-np.inf, 0, 0.0, next(tie), free_root))
            if dive is not None and r.dive:
                (bound, neg_depth, _, _, node), dive = dive, None
            else:
                bound, neg_depth, _, _, node = heapq.heappop(heap)
            if tree.best is not None and bound >= tree.best[0] - r.gap * abs(tree.best[0]):
                break  # the incumbent is optimal (within the gap) over every open node
            if tree.n_solves >= r.max_solves:
                break
            if tree.best is not None and r.extra_solves is not None and after_best >= r.extra_solves:
                break
            now = clock() - t0
            if now > budget:
                return True
            if tree.best is not None and now + 2 * slowest > improve:
                break  # another solve must not push a held answer past the budget
            y[:] = 1.0
            for j, c in enumerate(node):
                if type(c) is tuple:  # a rounding: one face held per knot
                    y[j, steps, c] = 0.0
                elif c != FREE:
                    y[j] = pins[c]
            ts = clock()
            sol = pinned.solve(y)
            tm = clock()
            tree.t_solves += tm - ts
            tree.solver_s += sol.solve_time
            if "screened" in sol.info:
                tree.n_screened += 1
                tree.failures["screened"] = tree.failures.get("screened", 0) + 1
                tree.decided += 1
                relax_all(node)
                continue
            tree.n_solves += 1
            after_best += tree.best is not None
            slowest = max(slowest, tm - ts)
            tree.decided += sol.status in ("optimal", "infeasible")
            if not sol.optimal:
                tree.failures[sol.status] = tree.failures.get(sol.status, 0) + 1
                relax_all(node)
                continue
            if tree.best is not None and sol.cost >= tree.best[0]:
                continue  # the subtree cannot do better
            free = [j for j, c in enumerate(node) if type(c) is not tuple and c == FREE]
            hit: dict[int, float] = {}
            rounded, sided = {}, {}
            if knots and free:  # how deep each knot gets inside each relaxed box
                inside = face_distances(sol.x[1:, :2], boxes[free])  # (knot, box, face)
                depth = inside.min(axis=-1).max(axis=0)
                hit = {free[i]: float(depth[i]) for i in np.flatnonzero(depth > TOL)}
                if r.round_hits and hit:  # per knot, the face the trajectory is least inside of
                    nearest = inside.argmin(axis=-1)  # (knot, box)
                    entered = np.flatnonzero(depth > TOL)
                    rounded = {free[i]: tuple(nearest[:, i].tolist()) for i in entered}
                    if r.round_one_side:  # one face for all the knots inside the box
                        inner = inside[:, entered, :].min(axis=-1) > TOL  # (knot, entered)
                        side = (
                            np.where(inner[..., None], inside[:, entered, :], 0.0).sum(axis=0).argmin(axis=-1)
                        )
                        one = np.where(inner, side[None, :], nearest[:, entered])
                        sided = {free[i]: tuple(one[:, m].tolist()) for m, i in enumerate(entered)}
            if not hit:
                found = verify(config, problem, sol.x, sol.u)
                tree.t_verify += clock() - tm
                if not found:
                    if tree.best is None:
                        tree.first = (tree.n_solves, sol.cost)
                    tree.best = (sol.cost, sol, y.copy())
                    continue
                for v in found:
                    if v.kind in _BOX_KINDS and node[v.index[1]] == FREE:
                        hit[v.index[1]] = max(hit.get(v.index[1], 0.0), v.amount)
                    else:
                        hit = {}
                        break
                if not hit:
                    tree.failures["verifier"] = tree.failures.get("verifier", 0) + 1
                    continue  # a pinned obstacle or another constraint failed: no repair by branching
            else:
                tree.t_verify += clock() - tm
            j = max(hit, key=hit.get)  # the box it enters deepest
            kids = [(node[:j] + (c,) + node[j + 1 :], score) for c, score in children.of(j)]
            # first the roundings: every box it enters held on its nearest face at each knot,
            # then on one face for all the knots inside it
            kids[:0] = [(tuple(g.get(b, c) for b, c in enumerate(node)), 0.0) for g in (rounded, sided) if g]
            for kid, score in kids:
                if kid not in seen:
                    seen.add(kid)
                    item = (sol.cost, neg_depth - 1, -score, next(tie), kid)
                    if dive is None and tree.best is None and r.dive:
                        dive = item  # the likeliest child first (children come likeliest first)
                    else:
                        heapq.heappush(heap, item)
        return False


class _Children:
    """Each obstacle's classes to branch on, screened alone on first use (only the obstacles the
    search branches on pay for the screen), and the root's confident pins."""

    def __init__(self, lp, pins, boxes, screen, candidates, depth: int, r: RepairSettings):
        self.lp, self.pins, self.boxes, self.screen, self.r = lp, pins, boxes, screen, r
        self.depth = max(depth, r.branch_k)
        self.masks = None if screen is None else candidates.masks(screen, pins)
        self._of: dict = {}

    def _screened(self, rows: np.ndarray, cls: np.ndarray) -> np.ndarray:
        """True where class cls[i] may hold for obstacle rows[i] alone."""
        if self.screen is None or not len(rows):
            return np.ones(len(rows), bool)
        return ~self.screen.rejects_classes(self.boxes, self.masks, rows, cls)

    def root(self) -> tuple:
        """Every obstacle whose best class is confident and passes the screen, pinned to it."""
        n_obs = len(self.lp)
        if not n_obs:
            return ()
        best = self.lp.argmax(axis=1)
        p = np.exp(self.lp[np.arange(n_obs), best])
        sure = np.flatnonzero(p >= self.r.confident)
        ok = self._screened(sure, best[sure])
        node = [FREE] * n_obs
        for j in sure[ok]:
            node[j] = int(best[j])
        return tuple(node)

    def of(self, j: int) -> list:
        """(class, log-probability) of obstacle j's branches: its best screened classes, at most
        ``branch_k``, until their probability adds up to ``branch_mass``."""
        out = self._of.get(j)
        if out is None:
            row = self.lp[j]
            k = min(self.depth, len(row))
            top = np.argpartition(-row, k - 1)[:k] if k < len(row) else np.arange(len(row))
            top = top[np.argsort(-row[top], kind="stable")]
            top = top[np.isfinite(row[top])]
            top = top[self._screened(np.full(len(top), j), top)][: self.r.branch_k]
            out, mass = [], 0.0
            for c in top.tolist():
                out.append((c, float(row[c])))
                mass += float(np.exp(row[c]))
                if mass >= self.r.branch_mass:
                    break
            self._of[j] = out
        return out


def repair_solver(
    predictor,
    config: FreeFlyerConfig,
    settings: OnlineSettings = OnlineSettings(),
    repair: RepairSettings = RepairSettings(),
) -> RepairSolver:
    """The relax-and-branch online solver of the free-flyer for a per-obstacle predictor."""
    return RepairSolver(FreeFlyer(config), predictor, settings, repair)
