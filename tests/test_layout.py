"""The old module paths (before the free-flyer moved under coco_core/systems/free_flyer/) are
the new modules under their old names: imports written for either layout get the same objects."""

from __future__ import annotations

import importlib
import pickle
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MOVED = {
    "config": "coco_core.systems.free_flyer.config",
    "problem": "coco_core.systems.free_flyer.problem",
    "micp": "coco_core.systems.free_flyer.micp",
    "pinned": "coco_core.systems.free_flyer.pinned",
    "sampler": "coco_core.systems.free_flyer.sampler",
    "render": "coco_core.systems.free_flyer.render",
    "verify": "coco_core.systems.free_flyer.verify",
    "strategies": "coco_core.systems.free_flyer.strategies",
    "online": "coco_core.systems.free_flyer.online",
}


@pytest.mark.parametrize("old", sorted(MOVED))
def test_an_old_module_path_is_the_moved_module(old):
    import coco_core

    module = importlib.import_module(f"coco_core.{old}")
    assert module is importlib.import_module(MOVED[old])
    assert getattr(coco_core, old) is module  # `from coco_core import verify` too


def test_old_and_new_names_are_the_same_objects():
    from coco_core.config import FreeFlyerConfig as OldConfig
    from coco_core.learn.checkpoint import load_predictor
    from coco_core.models import CocoCNN as OldCNN
    from coco_core.models import load_predictor as old_load
    from coco_core.online import OnlineSolver as OldSolver
    from coco_core.problem import Scene as OldScene
    from coco_core.systems.free_flyer.config import FreeFlyerConfig
    from coco_core.systems.free_flyer.online import OnlineSolver
    from coco_core.systems.free_flyer.predictors import CocoCNN
    from coco_core.systems.free_flyer.problem import Scene

    assert OldConfig is FreeFlyerConfig and OldScene is Scene and OldSolver is OnlineSolver
    assert OldCNN is CocoCNN and old_load is load_predictor


def test_every_name_of_the_old_models_module_is_its_new_home():
    import coco_core.models as models
    from coco_core.learn import checkpoint, numpy_engine, train_loop
    from coco_core.systems.free_flyer import features, predictors

    homes = [
        (checkpoint, ("FORMAT", "KINDS", "load_predictor", "read_checkpoint", "from_checkpoint", "main")),
        (checkpoint, ("save_atomic", "sha256_path", "write_sha256", "check_sha256", "config_differences")),
        (train_loop, ("TrainSettings", "FitState", "EpochHook", "BatchHook", "_lr_at")),
        (numpy_engine, ("NumpyMirror",)),
        (features, ("scaled_states", "scaled_boxes", "problem_features")),
        (predictors, ("Predictor", "TorchPredictor", "PerObstaclePredictor", "AssignmentPredictor", "mlp")),
        (predictors, ("CocoCNN", "FixedSizeCoco", "RegressionBaseline", "KnnBaseline", "GlobalClassifier")),
    ]
    for module, names in homes:
        for name in names:
            assert getattr(models, name) is getattr(module, name), name
    assert models._scene_arrays is features.scene_arrays
    assert list(models.KINDS) == ["coco", "fixed", "regression", "knn", "global"]  # the old order


def test_a_pickle_naming_an_old_path_loads():
    from coco_core.systems.free_flyer.config import FreeFlyerConfig

    config = FreeFlyerConfig(n_steps=4)
    # protocol 0 names the class as text ("c<module>\n<name>\n"), so the module can be swapped
    old = pickle.dumps(config, protocol=0).replace(
        b"coco_core.systems.free_flyer.config", b"coco_core.config"
    )
    assert b"coco_core.config" in old and pickle.loads(old) == config


def test_the_old_checksum_command_writes_a_sidecar(tmp_path):
    path = tmp_path / "file.pt"
    path.write_bytes(b"not a checkpoint, only bytes to hash")
    subprocess.run([sys.executable, "-m", "coco_core.models", "checksum", str(path)], cwd=ROOT, check=True)
    assert (tmp_path / "file.pt.sha256").read_text().endswith("  file.pt\n")


CHECKPOINTS = sorted(p for p in (ROOT / "models").rglob("*.pt") if not p.name.endswith(".last.pt"))


@pytest.mark.parametrize("path", CHECKPOINTS, ids=[str(p.relative_to(ROOT)) for p in CHECKPOINTS])
def test_every_committed_checkpoint_loads_by_its_kind(path):
    from coco_core.learn.checkpoint import KINDS, load_predictor, read_checkpoint
    from coco_core.learn.protocols import ranking_protocol

    model = load_predictor(path)
    assert type(model) is KINDS[read_checkpoint(path)["kind"]]
    assert type(model).__module__ == "coco_core.systems.free_flyer.predictors"
    ranking_protocol(model)  # declares one of the two protocols


def test_the_kind_registry():
    from coco_core.learn.checkpoint import predictor_class, register_predictor
    from coco_core.systems.free_flyer.predictors import CocoCNN

    assert predictor_class("coco") is CocoCNN
    assert register_predictor(CocoCNN) is CocoCNN  # the same class again: a no-op
    with pytest.raises(ValueError, match="already registered"):
        register_predictor(type("Impostor", (CocoCNN,), {}))
    with pytest.raises(KeyError):
        predictor_class("no such kind")


def test_a_checkpoint_loads_with_only_the_checkpoint_module_imported():
    """The built-in kinds' module is imported on first lookup."""
    code = (
        "from coco_core.learn.checkpoint import load_predictor\n"
        "m = load_predictor('models/paper/fixed.pt')\n"
        "print(type(m).__module__, type(m).__name__)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["coco_core.systems.free_flyer.predictors", "FixedSizeCoco"]
