"""``python -m coco_core.data generate|audit ...`` (see :mod:`coco_core.data.cli`)."""

from coco_core.data.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
