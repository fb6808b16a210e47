"""The small solved datasets the tests share (``tests/conftest.py`` generates each once)."""

import dataclasses

from coco_core.data import make_profile

#: the data tests' profile; ``reference_root`` is it, generated with two workers
REFERENCE_PROFILE = make_profile("ci", n=60, seed=3, shard_size=20)

DATASETS = {
    "tiny": (dataclasses.replace(make_profile("ci", n=100), shard_size=25), 1),  # ~130 solves
    "scenes": (make_profile("ci", n=260, seed=21, shard_size=300), 2),
    # the online solver's tests: on "scenes", screening each combination runs into
    # max_candidates (256) on some problems where the pairwise search goes on, which the
    # equivalence test of the two excludes by its premise
    "online": (make_profile("ci", n=80, seed=5, shard_size=100), 2),
    "reference": (REFERENCE_PROFILE, 2),
}
