"""coco: learned strategies for online mixed-integer control (CoCo), with open-source solvers."""

from coco_core.config import FreeFlyerConfig
from coco_core.problem import Formulation, Scene
from coco_core.solution import Solution

__version__ = "0.1.0"
__all__ = ["FreeFlyerConfig", "Formulation", "Scene", "Solution", "__version__"]
