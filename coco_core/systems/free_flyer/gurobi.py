"""Gurobi as an optional baseline: the free-flyer MICP as one compact gurobipy model.

The model is built once per :class:`.problem.Structure` from its arrays (``A_eq``, the face
rows ``G`` with their binaries ``row_bin``, the cardinality rows ``C``, the input cones, ``P``
and the bounds): no constraint is typed again here. Per problem only the right-hand sides
(``b_eq``, the faces' ``h``), the linear objective ``q`` and its constant change, so each
solve pays neither a model build nor a Python expression tree. One thread.

``gurobipy`` is not a dependency of coco: ``make gurobi`` installs it (the pip package carries
a size-limited licence that holds this model at the paper's 5 steps and 8 boxes). Without it,
:func:`available` says why and :class:`GurobiMicp` raises :class:`GurobiUnavailable` with the
same message, which the benchmarks print before skipping the row.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, replace

import numpy as np
import scipy.sparse as sp

from coco_core.solvers import Solution
from coco_core.status import ERROR, INFEASIBLE, OPTIMAL, TIME_LIMIT
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.problem import N_FACES, Formulation, Scene, Structure

#: the version ``make gurobi`` installs (and the one the committed results were measured with)
GUROBI_VERSION = "13.0.3"
INSTALL_HINT = "install it with `make gurobi` (pip gurobipy==" + GUROBI_VERSION + ", size-limited licence)"


class GurobiUnavailable(RuntimeError):
    """gurobipy is not installed (a licence too small for a model fails at the solve instead:
    :meth:`GurobiMicp.solve` answers ``error`` with Gurobi's message)."""


def _import():
    try:
        import gurobipy
    except ImportError as exc:
        raise GurobiUnavailable(f"gurobipy is not installed ({exc.msg}); {INSTALL_HINT}") from None
    return gurobipy


def available() -> tuple[bool, str]:
    """(True, version) when gurobipy imports, else (False, the reason and how to install it)."""
    try:
        gp = _import()
    except GurobiUnavailable as exc:
        return False, str(exc)
    return True, ".".join(map(str, gp.gurobi.version()))


@dataclass(frozen=True)
class GurobiSettings:
    """Gurobi parameters, applied once to the model. ``params`` holds any further parameter by
    its Gurobi name (``make gurobi-tune`` compares a few; the chosen ones are the defaults)."""

    gap: float = 1e-4
    time_limit: float = 60.0
    threads: int = 1
    seed: int = 0
    #: integrality tolerance: with M = 100 a binary 1e-5 off moves a face by 1 mm, which the
    #: verifier rejects, so it is tightened
    int_feas_tol: float = 1e-9
    #: chosen by ``make gurobi-tune`` on the training split (``results/gurobi_tuning.csv``)
    params: tuple[tuple[str, float], ...] = (("Heuristics", 0.0), ("Cuts", 0))

    def apply(self, model) -> None:
        model.Params.OutputFlag = 0
        model.Params.Threads = self.threads
        model.Params.MIPGap = self.gap
        model.Params.TimeLimit = self.time_limit
        model.Params.Seed = self.seed
        model.Params.IntFeasTol = self.int_feas_tol
        for name, value in self.params:
            model.setParam(name, value)

    def to_dict(self) -> dict:
        out = asdict(self)
        out["params"] = dict(self.params)
        return out


class GurobiMicp:
    """The MICP of one (config, number of boxes) as a gurobipy model, built once; :meth:`solve`
    sets one scene's data and solves. Supports the quadratic cost (the paper's Figure 2); the
    knot-only and the path-safe collision rows alike (both are ``G z <= h + m y[row_bin]``)."""

    def __init__(
        self, config: FreeFlyerConfig, n_obstacles: int, settings: GurobiSettings = GurobiSettings()
    ):
        gp = _import()
        if config.cost != "quadratic":
            raise ValueError("GurobiMicp models the quadratic cost only (the paper's Figure 2)")
        self.gp = gp
        self.config, self.settings = config, settings
        self.structure = s = Structure(config, n_obstacles)
        lay = s.layout
        self.env = gp.Env(empty=True)
        self.env.setParam("OutputFlag", 0)
        self.env.start()
        self.model = m = gp.Model("free_flyer", env=self.env)
        settings.apply(m)
        self._limited = False  # the time limit was last set from a deadline
        lb = np.where(np.isfinite(s.lb), s.lb, -gp.GRB.INFINITY)
        ub = np.where(np.isfinite(s.ub), s.ub, gp.GRB.INFINITY)
        self.z = m.addMVar(lay.n_z, lb=lb, ub=ub, name="z")
        self.y = m.addMVar(s.n_binaries, vtype=gp.GRB.BINARY, name="y")
        self.eq = m.addMConstr(s.A_eq, self.z, "=", np.zeros(s.A_eq.shape[0]), name="dyn")
        # face rows: G z - m * y[row_bin] <= h, as one matrix over [z, y]
        self._m_row = None
        self.face = None
        self._set_faces(np.full(s.G.shape[0], np.nan))
        m.addMConstr(s.C, self.y, "<", np.full(s.C.shape[0], s.c_max), name="card")
        for k, c in enumerate(s.socs):
            # ||F[1:] z + g[1:]|| <= F[0] z + g[0] with F[0] = 0: the input bound, a convex
            # quadratic row (g[1:] = 0 for every input cone)
            F = c.F.tocsr()
            if F[0].nnz or np.any(c.g[1:]):
                raise ValueError("only input-bound cones ||u_t|| <= umax are modelled")
            Q = (F[1:].T @ F[1:]).tocoo()
            m.addMQConstr(Q, None, "<", float(c.g[0]) ** 2, self.z, self.z, name=f"soc{k}")
        self._P = (0.5 * s.P).tocoo()
        m.setMObjective(self._P, None, 0.0, xQ_L=self.z, xQ_R=self.z, sense=gp.GRB.MINIMIZE)
        m.update()

    def _set_faces(self, m_rows: np.ndarray) -> None:
        """(Re)build the face rows when the big-M per row changes (never for a numeric
        ``big_m``: the rows are built once); their right-hand side is set per scene."""
        s = self.structure
        if self.face is not None and np.array_equal(m_rows, self._m_row):
            return
        if self.face is not None:
            self.model.remove(self.face)
        n_rows = s.G.shape[0]
        spread = sp.csr_matrix(
            (-np.nan_to_num(m_rows, nan=0.0), (np.arange(n_rows), s.row_bin)), shape=(n_rows, s.n_binaries)
        )
        self.face = self.model.addMConstr(
            sp.hstack([s.G, spread]).tocsr(), None, "<", np.zeros(n_rows), name="face"
        )
        self._m_row = m_rows.copy()

    @property
    def n_vars(self) -> int:
        return self.model.NumVars

    @property
    def n_constrs(self) -> int:
        return self.model.NumConstrs + self.model.NumQConstrs

    def load(self, scene: Scene) -> Formulation:
        """Set one scene's right-hand sides and objective (the matrices stay as built)."""
        form = Formulation(self.config, scene, self.structure)
        if form.m.size and not np.array_equal(form.m, self._m_row):
            self._set_faces(form.m)
        self.eq.RHS = form.b_eq
        self.face.RHS = form.h
        self.z.Obj = form.q
        self.model.ObjCon = form.c0
        # each problem stands alone: no incumbent or basis carried over from the last scene
        self.model.reset(1)
        return form

    def solve(self, scene: Scene, deadline: float | None = None) -> Solution:
        """Solve the MICP of a scene to within ``settings.gap``; ``solve_time`` is the wall time
        of the whole call (data update included), ``info["runtime"]`` Gurobi's own.
        ``deadline`` (a ``time.perf_counter()`` value) caps the call: Gurobi's time limit is
        what is left after the data update (never more than ``settings.time_limit``)."""
        t0 = time.perf_counter()
        GRB = self.gp.GRB
        try:
            form = self.load(scene)
            if deadline is not None or self._limited:
                left = self.settings.time_limit if deadline is None else deadline - time.perf_counter()
                self.model.Params.TimeLimit = max(min(left, self.settings.time_limit), 1e-6)
                self._limited = deadline is not None
            self.model.optimize()
        except self.gp.GurobiError as exc:  # a licence limit or a numerical failure
            return Solution(ERROR, solve_time=time.perf_counter() - t0, info={"error": repr(exc)})
        raw = self.model.Status
        info = {"gurobi_status": int(raw), "runtime": float(self.model.Runtime)}
        nodes = int(self.model.NodeCount)
        # the objective is bounded below (a convex quadratic in bounded states and inputs), so
        # "infeasible or unbounded" is infeasible
        if raw in (GRB.INFEASIBLE, GRB.INF_OR_UNBD):
            return Solution(INFEASIBLE, solve_time=time.perf_counter() - t0, nodes=nodes, info=info)
        status = {GRB.OPTIMAL: OPTIMAL, GRB.TIME_LIMIT: TIME_LIMIT}.get(raw, ERROR)
        if self.model.SolCount == 0:
            st = TIME_LIMIT if status == TIME_LIMIT else ERROR
            return Solution(st, solve_time=time.perf_counter() - t0, nodes=nodes, info=info)
        zv = self.z.X
        yv = np.rint(self.y.X).astype(np.int8).reshape(scene.n_obstacles, self.config.n_steps, N_FACES)
        gap = float(self.model.MIPGap)
        t1 = time.perf_counter()
        x, u = form.layout.split(zv)
        return Solution(
            status, cost=form.cost(zv), x=x, u=u, y=yv, gap=gap, solve_time=t1 - t0, nodes=nodes, info=info
        )

    def close(self) -> None:
        self.model.dispose()
        self.env.dispose()


class GurobiCapped:
    """Gurobi on the harness of Figure 2 (``solve(scene) -> OnlineResult``), capped end to end
    at ``time_limit`` seconds (Gurobi gets what the data update leaves) or uncapped (None).
    A solution counts only when the independent verifier accepts it: ``optimal`` when Gurobi
    proved it within its gap, ``feasible`` for an incumbent at the time limit."""

    def __init__(
        self,
        config: FreeFlyerConfig,
        time_limit: float | None = 0.010,
        settings: GurobiSettings = GurobiSettings(),
    ):
        self.config, self.cap, self.settings = config, time_limit, settings
        self._models: dict[int, GurobiMicp] = {}

    def solve(self, scene: Scene):
        from coco_core.online.solver import OnlineResult
        from coco_core.status import FEASIBLE
        from coco_core.systems.free_flyer.verify import verify

        n = scene.n_obstacles
        if n not in self._models:
            self._models[n] = GurobiMicp(self.config, n, self.settings)
        g = self._models[n]
        t0 = time.perf_counter()
        sol = g.solve(scene, deadline=None if self.cap is None else t0 + self.cap)
        total = time.perf_counter() - t0
        common = dict(n_solves=1, time_total=total, time_solves=sol.solve_time, info={"gurobi": sol.status})
        common["solver_time"] = sol.info.get("runtime", sol.solve_time)
        if sol.has_point and not verify(self.config, scene, sol.x, sol.u):
            late = self.cap is not None and total > self.cap
            status = OPTIMAL if sol.optimal else FEASIBLE
            return OnlineResult(status, sol.cost, sol.x, sol.u, late=late, **common)
        if sol.has_point:
            return OnlineResult(ERROR, reason="the verifier rejected Gurobi's solution", **common)
        if sol.status not in (TIME_LIMIT, INFEASIBLE):
            why = sol.info.get("error", f"Gurobi status {sol.info.get('gurobi_status')}")
            return OnlineResult(ERROR, reason=why, **common)
        return OnlineResult(sol.status, **common)


#: the parameter sets ``make gurobi-tune`` compares, by name (each on top of GurobiSettings'
#: gap, threads and integrality tolerance; "Gurobi defaults" sets nothing more)
TUNING = {
    "Gurobi defaults": (),
    "presolve off": (("Presolve", 0),),
    "presolve conservative": (("Presolve", 1),),
    "outer approximation": (("MIQCPMethod", 1),),
    "QCP relaxation per node": (("MIQCPMethod", 0),),
    "heuristics off": (("Heuristics", 0.0),),
    "cuts off": (("Cuts", 0),),
    "MIPFocus 1 (feasibility)": (("MIPFocus", 1),),
    "MIPFocus 2 (optimality)": (("MIPFocus", 2),),
    "presolve conservative, cuts off": (("Presolve", 1), ("Cuts", 0)),
    "heuristics off, cuts off": (("Heuristics", 0.0), ("Cuts", 0)),
    "heuristics off, cuts off, presolve conservative": (("Heuristics", 0.0), ("Cuts", 0), ("Presolve", 1)),
    "heuristics off, cuts off, MIPFocus 2": (("Heuristics", 0.0), ("Cuts", 0), ("MIPFocus", 2)),
    "heuristics off, cuts off, QCP relaxation per node": (
        ("Heuristics", 0.0),
        ("Cuts", 0),
        ("MIQCPMethod", 0),
    ),
    "heuristics off, cuts off, presolve aggressive": (("Heuristics", 0.0), ("Cuts", 0), ("Presolve", 2)),
    "heuristics off, cuts off, symmetry off": (("Heuristics", 0.0), ("Cuts", 0), ("Symmetry", 0)),
}


def tune(data_root, n: int, split: str = "train", progress: bool = True):
    """Each parameter set of :data:`TUNING` on the first n problems of ``split`` (the training
    split by default, so the choice is not made on the test problems the benchmarks report),
    in rotating order per problem: median, p90, p99 wall time of :meth:`GurobiMicp.solve`,
    statuses, solutions the verifier rejects, and the largest cost difference to the SCIP
    label (relative, signed: negative would mean below SCIP's optimum)."""
    import pandas as pd

    from coco_core.progress import progress as show
    from coco_core.systems.free_flyer.data import load_dataset
    from coco_core.systems.free_flyer.verify import verify
    from coco_core.threads import limit_threads

    limit_threads()
    data = load_dataset(data_root, split)
    n_obs = data.obstacles.shape[1]
    chosen = GurobiSettings()
    variants = {"chosen, IntFeasTol 1e-5": {"int_feas_tol": 1e-5}, "chosen, MIPGap 1e-6": {"gap": 1e-6}}
    names = list(TUNING) + list(variants)
    settings = {k: GurobiSettings(params=v) for k, v in TUNING.items()}
    settings.update({k: replace(chosen, **v) for k, v in variants.items()})
    models = {k: GurobiMicp(data.config, n_obs, s) for k, s in settings.items()}
    rec = {k: {"t": [], "optimal": 0, "unverified": 0, "rel": []} for k in names}
    n = min(n, len(data))
    for i in show(range(n), desc="gurobi-tune", disable=not progress):
        scene = data.scene(i)
        k = i % len(names)
        for name in names[k:] + names[:k]:
            t0 = time.perf_counter()
            sol = models[name].solve(scene)
            r = rec[name]
            r["t"].append(time.perf_counter() - t0)
            if sol.optimal:
                r["optimal"] += 1
                r["unverified"] += bool(verify(data.config, scene, sol.x, sol.u))
                r["rel"].append((sol.cost - data.cost[i]) / max(1.0, abs(data.cost[i])))
    rows = []
    for name in names:
        r, ms = rec[name], np.array(rec[name]["t"]) * 1e3
        rel = np.array(r["rel"]) if r["rel"] else np.array([np.nan])
        rows.append(
            {
                "settings": name,
                "chosen": settings[name] == chosen,
                "params": repr(settings[name].to_dict()),
                "split": split,
                "n": len(ms),
                "time_median_ms": float(np.median(ms)),
                "time_p90_ms": float(np.percentile(ms, 90)),
                "time_p99_ms": float(np.percentile(ms, 99)),
                "optimal": r["optimal"],
                "unverified": r["unverified"],
                "max_rel_cost_above_scip": float(np.nanmax(rel)),
                "min_rel_cost_above_scip": float(np.nanmin(rel)),
            }
        )
    for model in models.values():
        model.close()
    return pd.DataFrame(rows)


def main(argv: list[str] | None = None) -> int:
    """``python -m coco_core.systems.free_flyer.gurobi check``: exit 0 and print the version
    and the size of the Figure-2 model when gurobipy imports and its licence solves that
    model; otherwise print why (and how to install it) and exit 3, so that a Makefile recipe
    can skip its Gurobi step with that message."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m coco_core.systems.free_flyer.gurobi")
    ap.add_argument("which", choices=["check"])
    ap.parse_args(argv)
    ok, why = available()
    if not ok:
        print(f"Gurobi skipped: {why}")
        return 3
    config = FreeFlyerConfig()  # the paper's problem (Figure 2)
    model = GurobiMicp(config, config.n_obstacles)
    try:
        model.model.optimize()  # a licence too small for the model fails here, not at build
    except model.gp.GurobiError as exc:
        print(f"Gurobi skipped: the licence does not hold the Figure-2 model ({exc})")
        return 3
    print(
        f"gurobipy {why}; the Figure-2 model ({config.n_steps} steps, {config.n_obstacles} boxes): "
        f"{model.n_vars} variables, {model.n_constrs} constraints"
    )
    model.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
