"""coco: learned strategies for online mixed-integer control (CoCo), with open-source solvers.

What each folder and root module is:

- :mod:`coco_core.systems`: the problem interface (``systems/base.py``: the ``System`` ABC and
  its standard form) and the registry; one package per system under it, holding everything
  that belongs to that system: ``free_flyer/`` (the paper's benchmark: its formulation, SCIP
  model, pinned problem and screen, verifier, sampler, renderer, predictors and their
  training, its row codec and profiles, its Figure-2/3 evaluation, controller internals,
  closed loop, DAgger, coverage, figures), ``cartpole/``, ``grasping/``, ``pwa/`` and
  ``example/`` (the smallest one).
- :mod:`coco_core.online`: the one online solver (θ -> ranked candidates -> pinned solves until
  one is verified), its candidate loop and the candidate enumeration with a system's screen.
- :mod:`coco_core.generic`: what a system on the interface gets by default: SCIP on the
  standard form, the pinned convex problem, strategies, rankers, the θ-row dataset codec and
  evaluation.
- ``evaluate``: the one evaluation harness (problems x methods, every counted answer checked
  by the system's verifier, the summary rules).
- :mod:`coco_core.store`: the one dataset store (parquet shards with sha256 in a manifest, a
  journal to resume from, one writer's lock, local or dask executors); each system declares
  its row codec.
- :mod:`coco_core.cvx`: the front door for a problem stated in cvxpy (``CoCo(problem)``,
  ``.train(thetas)``, ``.solve(θ)``): the problem compiled once into the standard form, a
  verifier that evaluates the user's own constraints with cvxpy.
- :mod:`coco_core.learn`: the system-independent learning machinery (checkpoints and their
  kind registry, the training loop, numpy inference).
- :mod:`coco_core.native`: compiled pieces of the online path, each with a numpy fallback.
- ``status`` (the one status vocabulary and optimality tolerance), ``solvers`` (solver
  settings and ``Solution``, the record every solve answers), ``checks``, ``files``,
  ``progress``, ``threads``, ``layout``: small shared helpers.
- ``control`` (the controller's public face: ``from coco_core.control import Controller``),
  ``__main__`` and ``commands`` (``python -m coco_core solve|generate|train|evaluate``) and
  ``report`` (the notebooks' tooling) sit on top.

Beside the package, never imported by it: ``bench/`` (the benchmarks the Makefile runs) and
``tools/`` (the HTML pages' check).

Generic layers never import a system; systems are found through the registry.
"""

from coco_core.solvers import Solution
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.problem import Formulation, Scene

__version__ = "0.1.0"
__all__ = ["CoCo", "CoCoResult", "FreeFlyerConfig", "Formulation", "Scene", "Solution", "__version__"]


def __getattr__(name: str):
    """``from coco_core import CoCo`` imports cvxpy only when asked for."""
    if name in ("CoCo", "CoCoResult"):
        from coco_core.cvx import coco

        return getattr(coco, name)
    raise AttributeError(f"module 'coco_core' has no attribute {name!r}")
