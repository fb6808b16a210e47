"""Faults around the online solver: corrupt checkpoints, non-finite network output, shared
solvers, mismatched models."""

import contextlib
import json
import shutil
import warnings

import pytest
import torch

from coco_core.__main__ import DEFAULT_MODEL
from coco_core.files import check_sha256, sha256_path
from coco_core.learn.checkpoint import load_predictor, read_checkpoint
from coco_core.online.search import OnlineSettings
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.lines import solve_lines
from coco_core.systems.free_flyer.sampler import sample_scene
from coco_core.systems.free_flyer.system import online_solver

CFG = FreeFlyerConfig()
pytestmark = pytest.mark.skipif(not DEFAULT_MODEL.exists(), reason="no committed paper model")


@pytest.fixture(scope="module")
def model():
    return load_predictor(DEFAULT_MODEL)


def test_committed_checkpoints_carry_a_matching_sha256():
    for path in sorted(DEFAULT_MODEL.parent.parent.glob("**/*.pt")):
        if path.name == "knn.pt" or path.name.endswith(".last.pt"):
            continue
        assert sha256_path(path).exists(), f"{path}: run `make checksums`"
        check_sha256(path)


def test_flipped_bytes_are_caught_at_load(tmp_path):
    path = tmp_path / "coco.pt"
    shutil.copy(DEFAULT_MODEL, path)
    shutil.copy(sha256_path(DEFAULT_MODEL), sha256_path(path))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_checkpoint(path)  # intact, with its sidecar: no warning
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 8] = bytes(b ^ 0xFF for b in data[mid : mid + 8])
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="does not match coco.pt.sha256.*make checksums"):
        load_predictor(path)
    sha256_path(path).unlink()
    # the flip may break the format too; the warning comes first either way
    with pytest.warns(UserWarning, match="has no coco.pt.sha256"), contextlib.suppress(ValueError):
        read_checkpoint(path)


@pytest.mark.parametrize("which", ["cartpole", "grasping"])
def test_npz_models_carry_a_sidecar_checked_at_load(tmp_path, which):
    """The cart-pole and grasping models (.npz) too: committed with a matching sidecar, a
    flipped byte refused at load, save() writing the sidecar."""
    from coco_core.generic.predictors import load_ranker

    committed = sorted((DEFAULT_MODEL.parent.parent / which).glob("*.npz"))
    if not committed:
        pytest.skip(f"no committed {which} models")
    for path in committed:
        check_sha256(path)
    load = load_ranker
    src = committed[0]
    path = tmp_path / src.name
    shutil.copy(src, path)
    shutil.copy(sha256_path(src), sha256_path(path))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loaded = load(path)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="does not match"):
        load(path)
    again = tmp_path / "again.npz"
    loaded.save(again)
    check_sha256(again)
    assert sha256_path(again).read_text().endswith("  again.npz\n")


def test_save_writes_the_sidecar(tmp_path, model):
    model.save(tmp_path / "again.pt")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again = load_predictor(tmp_path / "again.pt")
    assert again.kind == model.kind
    text = sha256_path(tmp_path / "again.pt").read_text()
    assert text.endswith("  again.pt\n") and len(text.split()[0]) == 64


@pytest.mark.parametrize("engine", ["numpy", "fused"])
def test_nan_network_output_is_an_error_with_its_reason(tmp_path, engine):
    broken = load_predictor(DEFAULT_MODEL)
    broken.engine = engine
    with torch.no_grad():
        next(broken.net.parameters()).fill_(float("nan"))
    solver = online_solver(broken, broken.config, OnlineSettings(time_budget=1.0))
    scene = sample_scene(0, 3, CFG)
    r = solver.solve(scene)
    assert r.status == "error" and r.n_solves == 0
    assert "not finite" in r.reason and "not finite" in r.to_json()["error"]
    line = json.dumps({"x0": scene.x0.tolist(), "obstacles": scene.boxes.tolist()})
    (out,) = solve_lines([line], solver, CFG)
    assert out["status"] == "error" and out["error"].startswith("line 1: ") and "not finite" in out["error"]


def test_coordinates_beyond_the_sane_range_are_rejected_per_line():
    good = {"x0": [0.2, 0.2, 0, 0], "obstacles": [[1, 1.5, 1, 1.5]]}
    far = dict(good, obstacles=[[1, 1e39, 1, 1.5]])
    solver = type("S", (), {"warm_up": lambda s, sc: None, "solve": lambda s, sc: 1 / 0})()
    (out,) = solve_lines([json.dumps(far)], solver, CFG)
    assert out["status"] == "error" and "|value| <= 1000" in out["error"]


@pytest.mark.parametrize("change", [{"n_steps": 7}, {"dt": 0.5}, {"cost": "norm"}])
def test_a_model_for_another_problem_is_refused_at_construction(model, change):
    with pytest.raises(ValueError, match=f"trained for another problem.*{next(iter(change))}: predictor"):
        online_solver(model, model.config.replace(**change))
    online_solver(model, model.config.replace(n_obstacles=11))  # the CNN takes any count
