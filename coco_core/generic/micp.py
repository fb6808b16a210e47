"""Ground truth for any system: its standard form handed to SCIP through PySCIPOpt.

The one SCIP model builder: :func:`build_scip` writes a :class:`StandardForm` with the
vectors of one problem, the cones and the quadratic cost as the form's
:class:`~coco_core.systems.base.ScipEncoding` says (the generic systems' default: a diagonal
P as one epigraph per square term, any other P as one convex quadratic constraint,
:data:`OBJECTIVE_FORM`; cones as SCIP's sqrt expression). The model is rebuilt per problem
from the same arrays the pinned problem reads (cached as Python row lists per form). One
thread per solve, with the tuned :class:`~coco_core.solvers.ScipSettings`.
"""

from __future__ import annotations

import math
import time
import weakref

import numpy as np
import scipy.sparse as sp

from coco_core.solvers import ScipSettings, Solution, solve_scip
from coco_core.status import ERROR
from coco_core.systems.base import ScipEncoding, StandardForm, System, Theta, Vectors

#: how the default encoding's quadratic objective reaches SCIP (recorded in every dataset manifest)
OBJECTIVE_FORM = "diagonal P: one epigraph per square term; otherwise one quadratic constraint"

_ROWS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
#: the same per matrix object, so that a form built per problem (the free-flyer's with its
#: "tight" big-M) reuses the rows of the θ-free matrices it shares; dropped with the matrix
_MATRIX: dict[tuple[str, int], object] = {}


def _rows(m: sp.csr_matrix) -> list[list[tuple[int, float]]]:
    m = m.tocsr()
    return [
        list(zip(m.indices[a:b].tolist(), m.data[a:b].tolist())) for a, b in zip(m.indptr[:-1], m.indptr[1:])
    ]


def _per_matrix(kind: str, m, make):
    key = (kind, id(m))
    if key not in _MATRIX:
        _MATRIX[key] = make(m)
        weakref.finalize(m, _MATRIX.pop, key, None)
    return _MATRIX[key]


def _form_rows(f: StandardForm) -> dict:
    if f not in _ROWS:
        rows = lambda m: _per_matrix("rows", m, _rows)  # noqa: E731
        _ROWS[f] = {
            "Aeq": rows(f.A_eq),
            "Beq": rows(f.B_eq),
            "Ain": rows(f.A_in),
            "Bin": rows(f.B_in),
            "socF": [rows(c.F) for c in f.socs],
            "socH": [None if c.H is None else rows(c.H) for c in f.socs],
            "P": _per_matrix("triu", f.P, lambda P: sp.triu(P).tocoo()),
        }
    return _ROWS[f]


def objective_form(encoding: ScipEncoding) -> str:
    """What a dataset manifest records of the encoding (:data:`OBJECTIVE_FORM` for the default)."""
    text = OBJECTIVE_FORM if encoding.quadratic == "auto" else "one quadratic constraint"
    return text if encoding.cones == "sqrt" else f"{text}; cones squared"


def build_scip(form: StandardForm, v: Vectors, settings: ScipSettings = ScipSettings(), name: str = ""):
    """The SCIP model of one problem (the form and its checked vectors); returns (model, z
    variables, y variables). Variables z, y (and epigraphs) and constraints are added in the
    form's order: equalities, inequalities, cones, then the objective's."""
    from pyscipopt import Model, quicksum, sqrt

    R, enc = _form_rows(form), form.scip
    model = Model(name)
    settings.apply(model)
    lb = [None if not math.isfinite(a) else a for a in form.lb.tolist()]
    ub = [None if not math.isfinite(a) else a for a in form.ub.tolist()]
    z = [model.addVar(f"z{i}", lb=lb[i], ub=ub[i]) for i in range(form.n_z)]
    y = [model.addVar(f"y{i}", vtype="B") for i in range(form.n_y)]

    def expr(zrow, yrow, const=0.0):
        terms = [c * z[i] for i, c in zrow] + [c * y[i] for i, c in (yrow or [])]
        return quicksum(terms) + const

    for r, (a, b) in enumerate(zip(R["Aeq"], R["Beq"])):
        model.addCons(expr(a, b) == float(v.b_eq[r]))
    for r, (a, b) in enumerate(zip(R["Ain"], R["Bin"])):
        model.addCons(expr(a, b) <= float(v.b_in[r]))
    for F, H, g in zip(R["socF"], R["socH"], v.soc_g):
        H = H or [[] for _ in F]
        tail = [expr(F[i], H[i], float(g[i])) for i in range(1, len(F))]
        if enc.cones == "squared":
            if F[0] or H[0]:
                head = expr(F[0], H[0], float(g[0]))
                if tail:
                    model.addCons(quicksum(e * e for e in tail) <= head * head)
                model.addCons(head >= 0)
            elif tail:  # a constant head: one convex quadratic
                model.addCons(quicksum(e * e for e in tail) <= float(g[0]) ** 2)
            continue
        head = expr(F[0], H[0], float(g[0]))
        model.addCons(head >= 0)
        if tail:
            # ||tail|| <= head as SCIP's sqrt expression: the squared form ||tail||^2 <= head^2
            # left SCIP's answers measurably outside the cone (seen on the grasping MISOCP)
            model.addCons(sqrt(quicksum(e * e for e in tail)) <= head)
    lin = quicksum(float(v.q[i]) * z[i] for i in np.flatnonzero(v.q)) + quicksum(
        float(form.r[i]) * y[i] for i in np.flatnonzero(form.r)
    )
    P = R["P"]
    if P.nnz and enc.quadratic == "auto" and np.all(P.row == P.col):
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
    return model, z, y


def solve_form(
    form: StandardForm,
    v: Vectors,
    settings: ScipSettings,
    point,
    t0: float,
    name: str = "",
    deadline: float | None = None,
) -> Solution:
    """Build and solve one problem's model; ``point(z, y)`` gives the record's point fields.
    ``t0``: when the call began; ``deadline`` (a ``time.perf_counter()`` value) caps the whole
    call, model building included: SCIP gets whatever time is left once the model is built."""
    try:
        model, z, y = build_scip(form, v, settings, name)
        if deadline is not None:
            model.setParam("limits/time", max(min(settings.time_limit, deadline - time.perf_counter()), 1e-6))
    except Exception as exc:  # noqa: BLE001 - a status, never raised mid-dataset
        return Solution(ERROR, info={"error": repr(exc)})
    return solve_scip(model, z, y, t0, point)


def solve_micp(
    system: System, theta: Theta, settings: ScipSettings = ScipSettings(), deadline: float | None = None
) -> Solution:
    """Solve one problem to global optimality (within ``settings.gap``). ``deadline`` (a
    ``time.perf_counter()`` value) caps the whole call, model building included."""
    t0 = time.perf_counter()
    f = system.form
    try:
        v = system.vectors(theta).check(f)
    except Exception as exc:  # noqa: BLE001 - a status, never raised mid-dataset
        return Solution(ERROR, info={"error": repr(exc)})
    point = lambda zv, yv: dict(cost=objective(f, v, zv, yv), z=zv, y=yv)  # noqa: E731
    return solve_form(f, v, settings, point, t0, system.name, deadline)


def objective(form: StandardForm, v, z: np.ndarray, y: np.ndarray) -> float:
    """The standard form's objective at (z, y)."""
    return float(0.5 * z @ (form.P @ z) + v.q @ z + form.r @ y + v.c)
