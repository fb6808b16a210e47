"""Moved to :mod:`coco_core.systems.free_flyer.predictors`: this module is that one under its
old name (an alias in ``sys.modules``), so old imports and pickles keep working.
``python -m coco_core.models checksum FILE...`` still writes checkpoint sidecars."""

import sys

from coco_core.systems.free_flyer import predictors as _moved

if __name__ == "__main__":
    raise SystemExit(_moved.main())
sys.modules[__name__] = _moved
