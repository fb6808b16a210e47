"""``python -m coco_core.systems.free_flyer.data audit ...`` (see :mod:`.cli`)."""

from coco_core.systems.free_flyer.data.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
