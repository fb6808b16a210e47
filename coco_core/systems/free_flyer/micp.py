"""Ground truth: the MICP solved to global optimality with SCIP through PySCIPOpt.

The model is the formulation's standard form (:meth:`.problem.Formulation.standard_form`,
encoded as :data:`.problem.SCIP_ENCODING`) written by the one SCIP model builder,
:func:`coco_core.generic.micp.build_scip` (cvxpy's SCIP interface adds its own overhead to
every solve and rebuilds everything). One thread per solve: parallelise across processes, never
inside SCIP (its concurrent solve, ``solveConcurrent``, crashes; see :mod:`coco_core.solvers`).
"""

from __future__ import annotations

import time

from coco_core.generic.micp import solve_form
from coco_core.solvers import ScipSettings, Solution
from coco_core.status import ERROR
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.problem import N_FACES, Formulation, Scene, Structure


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

    def point(zv, yv):
        x, u = form.layout.split(zv)
        yv = yv.reshape(scene.n_obstacles, config.n_steps, N_FACES)
        return dict(cost=form.cost(zv), x=x, u=u, y=yv, z=zv)

    try:
        std, v = form.standard_form(), form.vectors()
    except Exception as exc:  # noqa: BLE001 - reported as a status, never raised mid-dataset
        return Solution(ERROR, info={"error": repr(exc)})
    return solve_form(std, v, settings, point, t0, "free_flyer", deadline)
