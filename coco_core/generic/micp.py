"""Ground truth for any system: its standard form handed to SCIP through PySCIPOpt.

A diagonal P (the cart-pole's) is written as one epigraph per square term, any other P as
one convex quadratic constraint (:data:`OBJECTIVE_FORM`). The model is rebuilt per θ from the
same arrays the pinned problem reads (cached as Python row lists per form). One thread per
solve, with the tuned :class:`~coco_core.solvers.ScipSettings` the free-flyer uses too.
"""

from __future__ import annotations

import math
import time
import weakref

import numpy as np
import scipy.sparse as sp

from coco_core.solvers import ScipSettings, Solution, solve_scip
from coco_core.systems.base import StandardForm, System, Theta

#: how the quadratic objective reaches SCIP (recorded in every dataset manifest)
OBJECTIVE_FORM = "diagonal P: one epigraph per square term; otherwise one quadratic constraint"

_ROWS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _rows(m: sp.csr_matrix) -> list[list[tuple[int, float]]]:
    m = m.tocsr()
    return [
        list(zip(m.indices[a:b].tolist(), m.data[a:b].tolist())) for a, b in zip(m.indptr[:-1], m.indptr[1:])
    ]


def _form_rows(f: StandardForm) -> dict:
    if f not in _ROWS:
        _ROWS[f] = {
            "Aeq": _rows(f.A_eq),
            "Beq": _rows(f.B_eq),
            "Ain": _rows(f.A_in),
            "Bin": _rows(f.B_in),
            "socF": [_rows(c.F) for c in f.socs],
            "socH": [None if c.H is None else _rows(c.H) for c in f.socs],
            "P": sp.triu(f.P).tocoo(),
        }
    return _ROWS[f]


def build_scip(system: System, theta: Theta, settings: ScipSettings = ScipSettings()):
    """The SCIP model of one problem; returns (model, z variables, y variables, vectors)."""
    from pyscipopt import Model, quicksum, sqrt

    f = system.form
    v = system.vectors(theta).check(f)
    R = _form_rows(f)
    model = Model(system.name)
    settings.apply(model)
    lb = [None if not math.isfinite(a) else a for a in f.lb.tolist()]
    ub = [None if not math.isfinite(a) else a for a in f.ub.tolist()]
    z = [model.addVar(f"z{i}", lb=lb[i], ub=ub[i]) for i in range(f.n_z)]
    y = [model.addVar(f"y{i}", vtype="B") for i in range(f.n_y)]

    def expr(zrow, yrow, const=0.0):
        terms = [c * z[i] for i, c in zrow] + [c * y[i] for i, c in (yrow or [])]
        return quicksum(terms) + const

    for r, (a, b) in enumerate(zip(R["Aeq"], R["Beq"])):
        model.addCons(expr(a, b) == float(v.b_eq[r]))
    for r, (a, b) in enumerate(zip(R["Ain"], R["Bin"])):
        model.addCons(expr(a, b) <= float(v.b_in[r]))
    for F, H, g in zip(R["socF"], R["socH"], v.soc_g):
        H = H or [[] for _ in F]
        head = expr(F[0], H[0], float(g[0]))
        tail = [expr(F[i], H[i], float(g[i])) for i in range(1, len(F))]
        model.addCons(head >= 0)
        if tail:
            # ||tail|| <= head as SCIP's sqrt expression: the squared form ||tail||^2 <= head^2
            # left SCIP's answers measurably outside the cone (seen on the grasping MISOCP)
            model.addCons(sqrt(quicksum(e * e for e in tail)) <= head)
    lin = quicksum(float(v.q[i]) * z[i] for i in np.flatnonzero(v.q)) + quicksum(
        float(f.r[i]) * y[i] for i in np.flatnonzero(f.r)
    )
    P = R["P"]
    if P.nnz and np.all(P.row == P.col):
        # a diagonal P: one epigraph t_i >= p_i z_i^2 / 2 per term. SCIP outer-approximates each
        # square by its own tangents, a much tighter relaxation than tangents of the sum: on the
        # cart-pole it solves markedly faster, with the same optima.
        ts = []
        for i, c in zip(P.row.tolist(), P.data.tolist()):
            t = model.addVar(f"t{i}", lb=0.0)
            model.addCons(0.5 * c * z[i] * z[i] <= t)
            ts.append(t)
        model.setObjective(lin + quicksum(ts), "minimize")
        model.addObjoffset(float(v.c))  # SCIP's gap is on the original objective, offset included
    elif P.nnz:
        # 1/2 z'Pz from the upper triangle: diagonal entries once, off-diagonal ones doubled
        quad = quicksum((0.5 if i == j else 1.0) * c * z[i] * z[j] for i, j, c in zip(P.row, P.col, P.data))
        tau = model.addVar("tau", lb=None)
        model.addCons(lin + quad + v.c <= tau)  # the constant in: SCIP's gap is relative to it
        model.setObjective(tau, "minimize")
    else:
        model.setObjective(lin, "minimize")
        model.addObjoffset(v.c)
    return model, z, y, v


def solve_micp(
    system: System, theta: Theta, settings: ScipSettings = ScipSettings(), deadline: float | None = None
) -> Solution:
    """Solve one problem to global optimality (within ``settings.gap``). ``deadline`` (a
    ``time.perf_counter()`` value) caps the whole call, model building included."""
    t0 = time.perf_counter()
    try:
        model, z, y, v = build_scip(system, theta, settings)
        if deadline is not None:
            model.setParam("limits/time", max(min(settings.time_limit, deadline - time.perf_counter()), 1e-6))
    except Exception as exc:  # noqa: BLE001 - a status, never raised mid-dataset
        return Solution("error", info={"error": repr(exc)})
    return solve_scip(
        model, z, y, t0, lambda zv, yv: dict(cost=objective(system.form, v, zv, yv), z=zv, y=yv)
    )


def objective(form: StandardForm, v, z: np.ndarray, y: np.ndarray) -> float:
    """The standard form's objective at (z, y)."""
    return float(0.5 * z @ (form.P @ z) + v.q @ z + form.r @ y + v.c)
