"""The free-flyer among boxes (the paper's benchmark), by concept; importing it registers
``"free_flyer"``.

``config`` (:class:`FreeFlyerConfig`), ``problem`` (:class:`Scene`, the one
:class:`Formulation`), ``micp`` (SCIP, the ground truth), ``pinned`` (Clarabel with the binaries
pinned), ``verify`` (the independent checker), ``sampler``, ``render`` (the CNN's images),
``strategies`` (per-obstacle strategy classes), ``predictors`` (CoCo and the baselines),
``online`` (the online solver) and ``system`` (the adapter to :mod:`coco_core.systems.base`).
"""

from coco_core.systems import register
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.problem import Formulation, Scene
from coco_core.systems.free_flyer.system import FreeFlyer

register("free_flyer", FreeFlyer)

__all__ = ["FreeFlyer", "FreeFlyerConfig", "Formulation", "Scene"]
