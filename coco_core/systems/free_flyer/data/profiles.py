"""What a dataset is: a named profile (split targets, shard size, seed, the config, the
sampler and SCIP's settings)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.micp import ScipSettings
from coco_core.systems.free_flyer.sampler import SamplerConfig

SPLITS = {"train": 0, "test": 1}


@dataclass(frozen=True)
class Profile:
    """How many feasible problems each split needs, and how they are cut into shards."""

    name: str
    n_train: int
    n_test: int
    shard_size: int
    seed: int = 0
    config: FreeFlyerConfig = field(default_factory=FreeFlyerConfig)
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    scip: ScipSettings = field(default_factory=ScipSettings)

    def target(self, split: str) -> int:
        return self.n_train if split == "train" else self.n_test


PROFILES = {
    "ci": Profile("ci", n_train=1500, n_test=300, shard_size=250),
    "paper": Profile("paper", n_train=90_000, n_test=10_000, shard_size=2_000),
    # the path-safe problem with a terminal rest (the controller's), same scenes as "paper"
    "path": Profile(
        "path",
        n_train=90_000,
        n_test=10_000,
        shard_size=2_000,
        config=FreeFlyerConfig(collision="path", terminal="rest"),
    ),
    # Coverage (issue 13): box sets only from the reference's older generators, half
    # "overlap" (no overlap rejection), half "find_obs" (overlaps, boxes past the table edge);
    # its own seed. Its train split is added to the paper's (a 3:1 mix of paper and coverage
    # problems); its test split is the overlap-heavy test set.
    "cover": Profile(
        "cover",
        n_train=30_000,
        n_test=5_000,
        shard_size=2_000,
        seed=13,
        sampler=SamplerConfig(p_overlap=0.5, p_find_obs=0.5),
    ),
    "path-cover": Profile(
        "path-cover",
        n_train=30_000,
        n_test=5_000,
        shard_size=2_000,
        seed=13,
        config=FreeFlyerConfig(collision="path", terminal="rest"),
        sampler=SamplerConfig(p_overlap=0.5, p_find_obs=0.5),
    ),
    # the controller's problem with goals drawn over the table (issue 27: a goal-aware network);
    # its own seed. A goal inside a box makes the problem infeasible, as SCIP proves
    "path-goal": Profile(
        "path-goal",
        n_train=40_000,
        n_test=2_000,
        shard_size=2_000,
        seed=27,
        config=FreeFlyerConfig(collision="path", terminal="rest"),
        sampler=SamplerConfig(random_goal=True),
    ),
    # test sets only, for generalization cells (other horizons or obstacle counts via the CLI)
    "gen": Profile("gen", n_train=0, n_test=1_000, shard_size=500),
}


def make_profile(
    name: str, n: int | None = None, seed: int | None = None, shard_size: int | None = None, **config_changes
) -> Profile:
    """A named profile, optionally with another total size (split 9:1), seed, shard size or config."""
    if name not in PROFILES:
        raise ValueError(f"unknown profile {name!r}; choose from {sorted(PROFILES)}")
    p = PROFILES[name]
    changes: dict = {}
    if n is not None:
        if n < 2:
            raise ValueError(f"--n must be >= 2, got {n}")
        if p.n_train == 0:  # a test-only profile
            changes.update(n_test=n)
        else:
            n_test = max(1, n // 10)
            changes.update(n_train=n - n_test, n_test=n_test)
    if seed is not None:
        changes["seed"] = seed
    if shard_size is not None:
        if shard_size < 1:
            raise ValueError(f"shard_size must be >= 1, got {shard_size}")
        changes["shard_size"] = shard_size
    if config_changes:
        changes["config"] = p.config.replace(**config_changes)
    return dataclasses.replace(p, **changes)
