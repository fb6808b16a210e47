"""Task-oriented grasping (the authors' third system): an MI-SOCP choosing at most 4 of 30
contacts on a cylinder. Importing this package registers ``"grasping"``."""

from coco_core.systems import register
from coco_core.systems.grasping.system import GraspingSystem

register("grasping", GraspingSystem)

__all__ = ["GraspingSystem"]
