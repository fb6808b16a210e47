"""CoCo on a problem stated in cvxpy: ``CoCo(problem).train(thetas)``, then ``.solve(θ)``.

``compile`` turns a DPP cvxpy problem with boolean variables into the standard form of
:mod:`coco_core.systems.base` once; ``system`` wraps it as a :class:`~coco_core.systems.base.System`
whose verifier evaluates the user's own constraints with cvxpy; ``coco`` is the front door.
"""

from coco_core.cvx.coco import CoCo, CoCoResult

__all__ = ["CoCo", "CoCoResult"]
