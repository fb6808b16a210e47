"""``python -m coco_core.data generate|audit ...`` (see :func:`coco_core.data.main`)."""

from coco_core.data import main

if __name__ == "__main__":
    raise SystemExit(main())
