import sys

from coco_core.native import main

sys.exit(main())
