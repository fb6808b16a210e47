"""Moved to :mod:`coco_core.systems.free_flyer.strategies`: this module is that one under its old name
(an alias in ``sys.modules``), so old imports, monkeypatches and pickles keep working."""

import sys

from coco_core.systems.free_flyer import strategies as _moved

sys.modules[__name__] = _moved
