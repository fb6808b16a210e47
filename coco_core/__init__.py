"""coco: learned strategies for online mixed-integer control (CoCo), with open-source solvers.

Layout: each system is a package under :mod:`coco_core.systems` (the paper's free-flyer in
:mod:`coco_core.systems.free_flyer`), the system-independent learning machinery is
:mod:`coco_core.learn`, CoCo for any system :mod:`coco_core.generic`, the free-flyer's datasets
:mod:`coco_core.data`; the modules here run the artifact (training, evaluation, control,
benchmarks, reports). The free-flyer's old module paths (``coco_core.problem``,
``coco_core.models``...) still import.
"""

from coco_core.solution import Solution
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.problem import Formulation, Scene

__version__ = "0.1.0"
__all__ = ["FreeFlyerConfig", "Formulation", "Scene", "Solution", "__version__"]
