"""The grasping MI-SOCP: SCIP ground truth, the pinned SOCP (Clarabel), brute force, verifier.

Problem (the authors'): maximise w'a over y in {0,1}^n, a in R^d_+, forces f[j, i] in R^3 (per
contact j and wrench direction i, in the contact frame), subject to, for each direction i,
sum_j G_j f[j, i] = a_i V[:, i]; ||f[j, i, 0:2]|| <= mu f[j, i, 2]; f[j, i, 2] <= F_max y_j;
sum y <= K. y = 0, a = 0 is always feasible (quality 0).

Given y the directions decouple (each has its own forces), so the reachable a form a box
[0, a*(S)] for the selected set S, and for w >= 0 the optimum is w'a*(S): a*(S) does not
depend on w. :func:`reach_table` uses that for the exhaustive oracle; the pinned SOCP is still
solved per call so every answer comes with forces the verifier checks.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field

import clarabel
import numpy as np
import scipy.sparse as sp

from coco_core.checks import choice
from coco_core.solvers import ClarabelSettings, set_limits
from coco_core.status import near_optimal
from coco_core.systems.grasping.config import GraspConfig
from coco_core.systems.grasping.geometry import Geometry, build_geometry

OPTIMAL, FEASIBLE, TIME_LIMIT, ERROR = "optimal", "feasible", "time_limit", "error"


@dataclass(frozen=True, eq=False)
class Grasp:
    """An answer: y (n,) in {0,1}, a (d,), forces (n, d, 3) or None, quality w'a.

    ``status`` is "optimal" (a solver certified it: SCIP within its gap, or the pinned SOCP for
    this y), "time_limit" (SCIP's incumbent when the limit hit), or "error" (with ``info``)."""

    status: str
    y: np.ndarray | None = None
    a: np.ndarray | None = None
    forces: np.ndarray | None = None
    quality: float = float("nan")
    solve_time: float = float("nan")
    gap: float = float("nan")
    nodes: int = 0
    info: dict = field(default_factory=dict)


def check_w(cfg: GraspConfig, w) -> np.ndarray:
    """w as a float array of length d, finite and >= 0, or a ValueError saying what is wrong."""
    w = np.asarray(w, dtype=float)
    if w.shape != (cfg.n_dir,):
        raise ValueError(f"w must hold {cfg.n_dir} weights (one per wrench direction), got shape {w.shape}")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError("w must be finite and >= 0 (the quality weights of the wrench directions)")
    return w


# ---------------------------------------------------------------------------------------------
# SCIP: the full MI-SOCP


@dataclass(frozen=True)
class GraspScipSettings:
    """SCIP parameters for the grasping MI-SOCP; one thread (parallelise across processes)."""

    gap: float = 1e-6
    time_limit: float = 600.0
    threads: int = 1
    seed: int = 0
    feastol: float = 1e-7
    cone: str = "sqrt"
    preset: str = "default"

    def __post_init__(self) -> None:
        choice("cone", self.cone, ("sqrt", "square"))
        choice("preset", self.preset, ("default", "fast"))

    def apply(self, model) -> None:
        set_limits(model, self.time_limit, self.gap, self.threads, self.seed)
        model.setParam("numerics/feastol", float(self.feastol))
        if self.preset == "fast":
            from pyscipopt import SCIP_PARAMSETTING

            model.setPresolve(SCIP_PARAMSETTING.FAST)
            model.setHeuristics(SCIP_PARAMSETTING.FAST)


def solve_scip(
    cfg: GraspConfig, w, settings: GraspScipSettings = GraspScipSettings(), geom: Geometry | None = None
) -> Grasp:
    """The MI-SOCP solved by SCIP, the cones as ``sqrt(ft0^2 + ft1^2) <= mu fn`` (``cone="sqrt"``,
    the default; ``"square"`` writes ``ft0^2 + ft1^2 <= mu^2 fn^2``, which left SCIP's answers
    measurably outside the cones). ``solve_time`` is the wall clock around ``optimize`` (the
    model build is timed apart, in ``info["build_s"]``)."""
    from pyscipopt import Model, quicksum, sqrt

    w = check_w(cfg, w)
    g = geom or build_geometry(cfg)
    n, d, mu, fmax = cfg.n_points, cfg.n_dir, cfg.mu, cfg.f_max
    t0 = time.perf_counter()
    m = Model()
    settings.apply(m)
    y = [m.addVar(vtype="B", name=f"y{j}") for j in range(n)]
    a = [m.addVar(lb=0.0, name=f"a{i}") for i in range(d)]
    f = [
        [
            [m.addVar(lb=-mu * fmax if c < 2 else 0.0, ub=mu * fmax if c < 2 else fmax) for c in range(3)]
            for i in range(d)
        ]
        for j in range(n)
    ]
    for i in range(d):
        for r in range(6):
            terms = [
                (g.G[j, r, c], f[j][i][c]) for j in range(n) for c in range(3) if abs(g.G[j, r, c]) > 1e-15
            ]
            m.addCons(quicksum(v * x for v, x in terms) == g.V[r, i] * a[i])
    for j in range(n):
        for i in range(d):
            ft0, ft1, fn = f[j][i]
            if settings.cone == "sqrt":
                m.addCons(sqrt(ft0 * ft0 + ft1 * ft1) <= mu * fn)
            else:
                m.addCons(ft0 * ft0 + ft1 * ft1 <= mu * mu * fn * fn)
            m.addCons(fn <= fmax * y[j])
    m.addCons(quicksum(y) <= cfg.max_contacts)
    m.setObjective(quicksum(float(w[i]) * a[i] for i in range(d)), "maximize")
    build = time.perf_counter() - t0
    t1 = time.perf_counter()
    m.optimize()
    elapsed = time.perf_counter() - t1
    st = m.getStatus()
    info = {"scip_status": st, "build_s": build}
    if m.getNSols() == 0:
        status = TIME_LIMIT if st == "timelimit" else ERROR
        return Grasp(status, solve_time=elapsed, info={**info, "reason": f"SCIP found no solution ({st})"})
    sol = m.getBestSol()
    yv = np.array([round(m.getSolVal(sol, v)) for v in y], dtype=float)
    av = np.array([m.getSolVal(sol, v) for v in a])
    fv = np.array([[[m.getSolVal(sol, x) for x in f[j][i]] for i in range(d)] for j in range(n)])
    status = OPTIMAL if st == "optimal" else (TIME_LIMIT if st in ("timelimit", "gaplimit") else ERROR)
    if st == "gaplimit":
        status = OPTIMAL
    return Grasp(
        status,
        yv,
        av,
        fv,
        float(w @ av),
        elapsed,
        float(m.getGap()),
        int(m.getNNodes()),
        info={**info, "dual_bound": m.getDualbound()},
    )


# ---------------------------------------------------------------------------------------------
# The pinned SOCP: one Clarabel problem per selected set S, built once, q updated per w


#: Clarabel's own tolerances, at most 100 iterations (presolve off: in-place updates are refused
#: once it has dropped a row)
PINNED_CLARABEL = ClarabelSettings(tol=1e-8, max_iter=100, iterative_refinement=True)


class PinnedGrasp:
    """The SOCP left when the contacts ``S`` are pinned (y_j = 1 for j in S, 0 otherwise).

    Variables z = [a (d), f (|S|, d, 3)] (contacts outside S carry no force, so they have no
    variables). Rows: the wrench equalities (zero cone, 6d), a >= 0 and f_n <= F_max
    (non-negative cone), and one cone (mu f_n, f_t0, f_t1) per (contact, direction). Every
    contact slot stores all 18 entries of its G (zeros too), so one solver serves every set of
    the same size: :meth:`set_contacts` rewrites A's data in place, and :meth:`solve` updates
    only q from w (the only vector θ changes)."""

    def __init__(self, cfg: GraspConfig, contacts, geom: Geometry | None = None, settings=None):
        S = self._check(cfg, contacts)
        self.cfg, self.geom = cfg, geom or build_geometry(cfg)
        d, k, mu = cfg.n_dir, len(S), cfg.mu
        self.k, self.nz = k, d + 3 * k * d

        def fi(s, i, c):
            return d + (s * d + i) * 3 + c

        rows, cols, tags = [], [], []  # tag: (slot, r, c) of a G entry, or a fixed value
        r = 0
        for i in range(d):  # wrench equalities: sum_s G f - V a = 0
            for q in range(6):
                for s in range(k):
                    for c in range(3):
                        rows.append(r), cols.append(fi(s, i, c)), tags.append((s, q, c))
                if self.geom.V[q, i] != 0.0:
                    rows.append(r), cols.append(i), tags.append(-self.geom.V[q, i])
                r += 1
        n_eq = r
        for i in range(d):  # -a <= 0
            rows.append(r), cols.append(i), tags.append(-1.0)
            r += 1
        for s in range(k):  # f_n <= F_max
            for i in range(d):
                rows.append(r), cols.append(fi(s, i, 2)), tags.append(1.0)
                r += 1
        n_nn = r - n_eq
        for s in range(k):  # (mu f_n, f_t0, f_t1) in SOC: s = -A z
            for i in range(d):
                for c, v in ((2, -mu), (0, -1.0), (1, -1.0)):
                    rows.append(r), cols.append(fi(s, i, c)), tags.append(v)
                    r += 1
        order = sp.csc_matrix((np.arange(1.0, len(rows) + 1), (rows, cols)), shape=(r, self.nz))
        order.sort_indices()
        self._perm = order.data.astype(int) - 1  # data position -> entry
        self._tags = tags
        self._g_pos = np.array([p for p, e in enumerate(self._perm) if isinstance(tags[e], tuple)])
        self._g_tag = np.array([tags[self._perm[p]] for p in self._g_pos], dtype=int)
        self.A = order.copy()
        self.A.data = np.array([0.0 if isinstance(tags[e], tuple) else tags[e] for e in self._perm])
        self.contacts = S
        self._write_g(S)
        b = np.zeros(r)
        b[n_eq + d : n_eq + n_nn] = cfg.f_max
        cones = [clarabel.ZeroConeT(n_eq), clarabel.NonnegativeConeT(n_nn)]
        cones += [clarabel.SecondOrderConeT(3)] * (k * d)
        self._q = np.zeros(self.nz)
        P = sp.csc_matrix((self.nz, self.nz))
        self.solver = clarabel.DefaultSolver(P, self._q, self.A, b, cones, settings or PINNED_CLARABEL.make())

    @staticmethod
    def _check(cfg: GraspConfig, contacts) -> tuple[int, ...]:
        S = tuple(sorted(int(j) for j in contacts))
        if len(set(S)) != len(S) or any(not 0 <= j < cfg.n_points for j in S):
            raise ValueError(f"contacts must be distinct indices in 0..{cfg.n_points - 1}, got {contacts!r}")
        if len(S) > cfg.max_contacts:
            raise ValueError(f"at most {cfg.max_contacts} contacts may be pinned, got {len(S)}")
        return S

    def _write_g(self, S: tuple[int, ...]) -> None:
        if S:
            t = self._g_tag
            self.A.data[self._g_pos] = self.geom.G[np.asarray(S)[t[:, 0]], t[:, 1], t[:, 2]]

    def set_contacts(self, contacts) -> None:
        """Pin another set of the same size: A's data rewritten in place (same sparsity)."""
        S = self._check(self.cfg, contacts)
        if len(S) != self.k:
            raise ValueError(f"this pinned problem has {self.k} contact slots; got {len(S)} contacts")
        self.contacts = S
        self._write_g(S)
        self.solver.update(A=self.A.data)

    def solve(self, w) -> Grasp:
        """max w'a for these contacts; status "optimal" when Clarabel solved it."""
        cfg = self.cfg
        d = cfg.n_dir
        t0 = time.perf_counter()
        self._q[:d] = -np.asarray(w, dtype=float)
        self.solver.update(q=self._q)
        sol = self.solver.solve()
        elapsed = time.perf_counter() - t0
        if sol.status not in (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved):
            return Grasp(ERROR, solve_time=elapsed, info={"reason": f"Clarabel: {sol.status}"})
        z = np.asarray(sol.x)
        a = np.maximum(z[:d], 0.0)
        forces = np.zeros((cfg.n_points, d, 3))
        if self.contacts:
            forces[list(self.contacts)] = z[d:].reshape(len(self.contacts), d, 3)
        y = np.zeros(cfg.n_points)
        y[list(self.contacts)] = 1.0
        return Grasp(OPTIMAL, y, a, forces, float(np.asarray(w, dtype=float) @ a), elapsed)


def no_grasp(cfg: GraspConfig) -> Grasp:
    """The trivial answer y = 0, a = 0, no force: always feasible, quality 0."""
    n, d = cfg.n_points, cfg.n_dir
    return Grasp(FEASIBLE, np.zeros(n), np.zeros(d), np.zeros((n, d, 3)), 0.0, 0.0)


# ---------------------------------------------------------------------------------------------
# Brute force


def subsets(cfg: GraspConfig, sizes=None):
    """All selected sets of the given sizes (default: exactly min(K, n), which dominate the
    smaller ones since adding a contact never shrinks the reachable box)."""
    n, K = cfg.n_points, cfg.max_contacts
    sizes = [min(K, n)] if sizes is None else sizes
    for k in sizes:
        yield from itertools.combinations(range(n), k)


def _each_set(cfg: GraspConfig, sizes, w):
    """(S, the pinned SOCP's answer for w) for every selected set S; one solver per set size,
    its contacts rewritten in place."""
    g = build_geometry(cfg)
    pinned: dict[int, PinnedGrasp] = {}
    for s in subsets(cfg, sizes):
        p = pinned.get(len(s))
        if p is None:
            p = pinned[len(s)] = PinnedGrasp(cfg, s, g)
        else:
            p.set_contacts(s)
        yield s, p.solve(w)


def reach_table(cfg: GraspConfig, sizes=None, progress=None) -> tuple[list[tuple[int, ...]], np.ndarray]:
    """a*(S) for every selected set S (rows), from one Clarabel solve with w = 1 each (the
    directions decouple, so the maximiser of 1'a is the per-direction maximum)."""
    sets, rows = [], []
    for s, ans in _each_set(cfg, sizes, np.ones(cfg.n_dir)):
        if ans.status != OPTIMAL:
            raise RuntimeError(f"the pinned SOCP for contacts {s} did not solve: {ans.info}")
        sets.append(s)
        rows.append(ans.a)
        if progress is not None and len(sets) % 1000 == 0:
            progress(len(sets))
    return sets, np.array(rows)


def brute_force(cfg: GraspConfig, w, sizes=None) -> Grasp:
    """The exhaustive optimum: every selected set's pinned SOCP solved with this w (tiny
    instances only: C(n, K) solves)."""
    w = check_w(cfg, w)
    best = no_grasp(cfg)
    sizes = range(0, min(cfg.max_contacts, cfg.n_points) + 1) if sizes is None else sizes
    for _, ans in _each_set(cfg, sizes, w):
        if ans.status == OPTIMAL and ans.quality > best.quality:
            best = ans
    return best


# ---------------------------------------------------------------------------------------------
# The independent verifier


@dataclass(frozen=True)
class GraspCheck:
    """What :func:`verify` found: ``ok`` and, when not, the reasons; the quality recomputed."""

    ok: bool
    quality: float
    reasons: tuple[str, ...] = ()
    max_wrench_residual: float = 0.0
    max_cone_violation: float = 0.0


def verify(cfg: GraspConfig, w, y, a, forces, tol: float = 1e-6, geom: Geometry | None = None) -> GraspCheck:
    """Checks an answer from scratch, sharing no code with the solvers: y binary with
    sum y <= K, a >= 0, every wrench equality sum_j G_j f[j, i] = a_i V[:, i], every friction
    cone, f_n <= F_max y_j (so no force at an unselected contact), and quality = w'a
    recomputed. ``tol`` is absolute (forces are O(1))."""
    w = check_w(cfg, w)
    g = geom or build_geometry(cfg)
    n, d = cfg.n_points, cfg.n_dir
    reasons = []
    y = np.asarray(y, dtype=float)
    a = np.asarray(a, dtype=float)
    f = np.asarray(forces, dtype=float)
    if y.shape != (n,) or a.shape != (d,) or f.shape != (n, d, 3):
        return GraspCheck(
            False,
            float("nan"),
            (f"shapes y {y.shape}, a {a.shape}, forces {f.shape}; want ({n},), ({d},), ({n}, {d}, 3)",),
        )
    if not (np.all(np.isfinite(y)) and np.all(np.isfinite(a)) and np.all(np.isfinite(f))):
        return GraspCheck(False, float("nan"), ("non-finite values",))
    if np.any((y != 0.0) & (y != 1.0)):
        reasons.append("y is not binary")
    if y.sum() > cfg.max_contacts:
        reasons.append(f"{int(y.sum())} contacts selected, at most {cfg.max_contacts} allowed")
    if a.min() < -tol:
        reasons.append(f"a has a negative entry {a.min():.3g}")
    # sum_j G_j f[j, i] for every direction at once: (6, 3n) @ (3n, d)
    wrench = g.G.transpose(1, 0, 2).reshape(6, -1) @ f.transpose(0, 2, 1).reshape(-1, d)
    res = float(np.abs(wrench - g.V * a[None, :]).max())
    if res > tol:
        reasons.append(f"wrench equality residual {res:.3g} > {tol:g}")
    fn, ft = f[:, :, 2], np.hypot(f[:, :, 0], f[:, :, 1])
    cone = float(np.max(ft - cfg.mu * fn))
    if cone > tol:
        reasons.append(f"friction cone violated by {cone:.3g}")
    if fn.min() < -tol:
        reasons.append(f"negative normal force {fn.min():.3g}")
    over = float(np.max(fn - cfg.f_max * y[:, None]))
    if over > tol:
        reasons.append(
            f"normal force exceeds F_max y by {over:.3g} (force at an unselected contact or above F_max)"
        )
    return GraspCheck(not reasons, float(w @ a), tuple(reasons), res, max(cone, 0.0))


def quality_ratio(quality: float, optimum: float) -> float:
    """quality / optimum (1 when both are 0)."""
    if optimum <= 0:
        return 1.0 if quality >= optimum - 1e-12 else 0.0
    return quality / optimum


def success(quality: float, optimum: float) -> bool:
    """The benchmark's criterion: the quality (a maximum, so its cost is -quality) within the
    one optimality tolerance of the optimum."""
    return math.isfinite(quality) and bool(near_optimal(-quality, -optimum))
