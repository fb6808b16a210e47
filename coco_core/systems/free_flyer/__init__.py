"""The free-flyer among boxes (the paper's benchmark), by concept; importing it registers
``"free_flyer"``.

``config`` (:class:`FreeFlyerConfig`), ``problem`` (:class:`Scene`, the one
:class:`Formulation`), ``micp`` (SCIP, the ground truth), ``pinned`` (Clarabel with the binaries
pinned, and the position screen), ``verify`` (the independent checker), ``solution`` (the
result record), ``sampler``, ``render`` (the CNN's images), ``strategies`` (per-obstacle
strategy classes), ``features`` and ``predictors`` (CoCo and the baselines, on
:mod:`coco_core.learn`), ``online`` (the online solver), ``system`` (the adapter to
:mod:`coco_core.systems.base`), ``data/`` (its datasets), ``train``, ``evaluate`` (Figures 2
and 3), ``closed_loop``, ``dagger``, ``coverage``, ``figures`` (the notebooks' tables and
figures), ``bench`` and ``solver_candidates`` (benchmarks). The controller's public face is
:mod:`coco_core.control`.
"""

from coco_core.systems import register
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.problem import Formulation, Scene
from coco_core.systems.free_flyer.system import FreeFlyer

register("free_flyer", FreeFlyer)

__all__ = ["FreeFlyer", "FreeFlyerConfig", "Formulation", "Scene"]
