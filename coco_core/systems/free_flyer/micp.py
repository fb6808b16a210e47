"""Ground truth: the MICP solved to global optimality with SCIP through PySCIPOpt.

The model is built directly from :class:`.problem.Formulation` (cvxpy's SCIP
interface adds its own overhead to every solve and rebuilds everything). One thread per solve:
parallelise across processes, never inside SCIP (its concurrent solve, ``solveConcurrent``,
crashes; see :mod:`coco_core.solvers`).
"""

from __future__ import annotations

import math
import time
import weakref

import numpy as np
import scipy.sparse as sp

from coco_core.solvers import ScipSettings, Solution, set_limits, solve_scip  # noqa: F401 - re-exported
from coco_core.status import ERROR
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.problem import N_FACES, Formulation, Scene, Structure

_ROWS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _row_lists(matrix: sp.spmatrix) -> list[list[tuple[int, float]]]:
    m = matrix.tocsr()
    return [
        list(zip(m.indices[a:b].tolist(), m.data[a:b].tolist())) for a, b in zip(m.indptr[:-1], m.indptr[1:])
    ]


def _structure_rows(s: Structure) -> dict:
    """Sparse rows as Python lists, cached per structure: slicing scipy rows dominated build time."""
    if s not in _ROWS:
        _ROWS[s] = {
            "eq": _row_lists(s.A_eq),
            "face": _row_lists(s.G),
            "card": _row_lists(s.C),
            "socs": [_row_lists(c.F) for c in s.socs],
        }
    return _ROWS[s]


def _affine(z, row: list[tuple[int, float]], const: float):
    from pyscipopt import quicksum

    return quicksum(v * z[i] for i, v in row) + const


def build_scip(form: Formulation, settings: ScipSettings = ScipSettings()):
    """The SCIP model of a formulation; returns (model, z variables, y variables)."""
    from pyscipopt import Model, quicksum

    s, lay = form.structure, form.layout
    model = Model("free_flyer")
    settings.apply(model)
    lb = [None if not math.isfinite(v) else v for v in s.lb]
    ub = [None if not math.isfinite(v) else v for v in s.ub]
    z = [model.addVar(f"z{i}", lb=lb[i], ub=ub[i]) for i in range(lay.n_z)]
    y = [model.addVar(f"y{r}", vtype="B") for r in range(s.n_binaries)]

    rows = _structure_rows(s)
    for r, row in enumerate(rows["eq"]):
        model.addCons(_affine(z, row, 0.0) == form.b_eq[r])
    h, m, row_bin = form.h.tolist(), form.m.tolist(), s.row_bin.tolist()
    for r, ((i, v),) in enumerate(rows["face"]):  # one entry per face row: SIGN * p
        model.addCons(v * z[i] - m[r] * y[row_bin[r]] <= h[r])
    for row in rows["card"]:
        model.addCons(quicksum(v * y[i] for i, v in row) <= s.c_max)
    for F, g in zip(rows["socs"], form.soc_g):
        tail = [_affine(z, F[i], g[i]) for i in range(1, len(F))]
        if F[0]:
            head = _affine(z, F[0], g[0])
            model.addCons(quicksum(e * e for e in tail) <= head * head)
            model.addCons(head >= 0)
        else:
            model.addCons(quicksum(e * e for e in tail) <= float(g[0]) ** 2)

    tau = model.addVar("tau", lb=None)
    obj = quicksum(form.q[i] * z[i] for i in np.flatnonzero(form.q))
    # The constant c0 belongs in the objective: SCIP's relative gap is measured against it.
    if s.P.nnz:
        P = s.P.tocoo()
        obj = obj + quicksum(0.5 * v * z[i] * z[j] for i, j, v in zip(P.row, P.col, P.data))
        model.addCons(obj + form.c0 <= tau)
        model.setObjective(tau, "minimize")
    else:
        model.delVar(tau)
        model.setObjective(obj, "minimize")
        model.addObjoffset(form.c0)
    return model, z, y


def solve_micp(
    config: FreeFlyerConfig,
    scene: Scene,
    settings: ScipSettings = ScipSettings(),
    structure: Structure | None = None,
    deadline: float | None = None,
) -> Solution:
    """Solve the MICP of a scene to global optimality (within ``settings.gap``).

    ``deadline`` (a ``time.perf_counter()`` value) caps the whole call, model building
    included: SCIP gets whatever time is left once the model is built.
    """
    t0 = time.perf_counter()
    form = Formulation(config, scene, structure)
    try:
        model, z, y = build_scip(form, settings)
        if deadline is not None:
            left = min(settings.time_limit, deadline - time.perf_counter())
            model.setParam("limits/time", max(left, 1e-6))
    except Exception as exc:  # noqa: BLE001 - reported as a status, never raised mid-dataset
        return Solution(ERROR, info={"error": repr(exc)})

    def point(zv, yv):
        x, u = form.layout.split(zv)
        yv = yv.reshape(scene.n_obstacles, config.n_steps, N_FACES)
        return dict(cost=form.cost(zv), x=x, u=u, y=yv, z=zv)

    return solve_scip(model, z, y, t0, point)
