"""The small solved datasets the tests share (``tests/conftest.py`` generates each once)."""

import dataclasses

from coco_core.systems.free_flyer.data import make_profile

#: the data tests' profile; ``reference_root`` is it, generated with two workers
REFERENCE_PROFILE = make_profile("ci", n=60, seed=3, shard_size=20)

DATASETS = {
    "tiny": (dataclasses.replace(make_profile("ci", n=100), shard_size=25), 1),  # ~130 solves
    # "scenes" and "online" are read through load_dataset only (the first `target` feasible
    # problems by index, whatever the shard size): their shards are sized so that the first
    # round of shards reaches the targets with few problems to spare (320 and 125 solves; one
    # shard per split of 300 and 100 solved 600 and 200 for the same datasets)
    "scenes": (make_profile("ci", n=260, seed=21, shard_size=40), 2),
    # the online solver's tests: on "scenes", screening each combination runs into
    # max_candidates (256) on some problems where the pairwise search goes on, which the
    # equivalence test of the two excludes by its premise
    "online": (make_profile("ci", n=80, seed=5, shard_size=25), 2),
    "reference": (REFERENCE_PROFILE, 2),
}
