"""Fixtures shared by the test modules: small SCIP-solved datasets, each generated once per
session (in the session's temporary folder) and handed to every module that asks for it.

- ``tiny_root``: 100 feasible problems (shards of 25), for the predictors and the training CLI;
  the paper's first scenes, their rows taken from the committed ``data/paper``.
- ``scenes_root``: 260 feasible problems, for the strategies and the screen; the paper's first
  scenes, their rows taken from ``data/paper``.
- ``online_root``: 80 feasible problems (seed 5), for the online solver.
- ``goal_root``: 40 problems of the ``path-goal`` profile (goals drawn over the table), for the
  CNN's goal input.
- ``reference_root``: the data tests' profile (60 problems, shards of 20): the dataset that
  resumed, killed, Dask and one-worker runs must reproduce.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from coco_core.systems.free_flyer.data import generate
from tests.datasets import DATASETS


def _solved(tmp_path_factory, name: str) -> Path:
    root = tmp_path_factory.getbasetemp() / f"solved_{name}"
    if not (root / "manifest.json").exists():
        profile, workers, *source = DATASETS[name]
        generate(profile, root, workers=workers, progress=False, rows_from=(source or [None])[0])
    return root


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory) -> Path:
    return _solved(tmp_path_factory, "tiny")


@pytest.fixture(scope="session")
def scenes_root(tmp_path_factory) -> Path:
    return _solved(tmp_path_factory, "scenes")


@pytest.fixture(scope="session")
def online_root(tmp_path_factory) -> Path:
    return _solved(tmp_path_factory, "online")


@pytest.fixture(scope="session")
def reference_root(tmp_path_factory) -> Path:
    return _solved(tmp_path_factory, "reference")


@pytest.fixture(scope="session")
def goal_root(tmp_path_factory) -> Path:
    return _solved(tmp_path_factory, "goal")
