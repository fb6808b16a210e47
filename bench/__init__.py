"""The benchmarks beside the package: each writes a table under ``results/`` from a Makefile
target (one thread, ratios compared within one run). They use :mod:`coco_core`; the package
never imports them."""
