"""Task-oriented grasping (the authors' third system): an MI-SOCP choosing at most 4 of 30
contacts on a cylinder. Importing this package registers ``"grasping"``; the system's module
is imported on first use, so it never imports this package mid-way."""

from coco_core.systems import register


def _grasping(**config):
    from coco_core.systems.grasping.system import GraspingSystem

    return GraspingSystem(**config)


register("grasping", _grasping)
