"""coco: learned strategies for online mixed-integer control (CoCo), with open-source solvers."""

from coco_core.solution import Solution
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.problem import Formulation, Scene

__version__ = "0.1.0"
__all__ = ["FreeFlyerConfig", "Formulation", "Scene", "Solution", "__version__"]
