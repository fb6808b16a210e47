"""The small solved datasets the tests share (``tests/conftest.py`` generates each once)."""

import dataclasses
from pathlib import Path

from coco_core.systems.free_flyer.data import make_profile

ROOT = Path(__file__).resolve().parent.parent

#: the data tests' profile; ``reference_root`` is it, generated with two workers
REFERENCE_PROFILE = make_profile("ci", n=60, seed=3, shard_size=20)

DATASETS = {
    # the first scenes of the paper's profile: their rows come from the committed data/paper
    "tiny": (dataclasses.replace(make_profile("ci", n=100), shard_size=25), 1, ROOT / "data" / "paper"),
    # "scenes" and "online" are read through load_dataset only (the first `target` feasible
    # problems by index, whatever the shard size). "scenes" are the paper's first scenes too,
    # their rows from data/paper; "online"'s shards are sized so that the first round of shards
    # reaches the target with few problems to spare (125 solves)
    "scenes": (make_profile("ci", n=260, shard_size=40), 2, ROOT / "data" / "paper"),
    # the online solver's tests: on "scenes", screening each combination runs into
    # max_candidates (256) on some problems where the pairwise search goes on, which the
    # equivalence test of the two excludes by its premise
    "online": (make_profile("ci", n=80, seed=5, shard_size=25), 2),
    "reference": (REFERENCE_PROFILE, 2),
    # the controller's problem with goals drawn over the table (path-goal), for goal inputs
    "goal": (make_profile("path-goal", n=40, shard_size=20), 1),
}
