"""Every committed predictor (``models/*/*.pt``, ``models/*/*.npz``) loads and gives, bit for bit,
the outputs recorded in ``tests/committed_outputs.json`` on fixed scenes: the torch forward,
the numpy mirror on the compiled and on the numpy render (the online hot path) and the
mirror's unfused form, each as a sha256 of the output bytes, on the CPU model the record names
(elsewhere the outputs test skips: float32 sums round differently on other CPUs).

The record holds what the goal-blind models computed before the CNN could take the goal
(issue 27): written on one thread, the same digests as the tree before that change (702b0b3).
Regenerate it only for a change meant to move the outputs:
``python -m tests.test_committed_models --write``.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
RECORD = Path(__file__).with_name("committed_outputs.json")
#: the scenes' seed, and how many scenes of the model's obstacle count (plus one of 12 for a CNN)
SEED, N_SCENES = 2027, 3


def committed_files() -> list[Path]:
    """The model files git tracks (models the ci profile or a run trains beside them are not
    committed)."""
    listed = subprocess.run(
        ["git", "ls-files", "models"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    return sorted(ROOT / f for f in listed if Path(f).suffix in (".pt", ".npz"))


def _cpu() -> str:
    """What decides the float32 rounding here: the CPU model, the kernels numpy's OpenBLAS
    picked for it and torch's instruction set (other libraries' BLAS, loaded or not, aside)."""
    import numpy  # noqa: F401 - loads OpenBLAS, so that threadpoolctl sees it
    import torch
    from threadpoolctl import threadpool_info

    from coco_core.reproduction import cpu_model

    mine = [i for i in threadpool_info() if "numpy" in Path(i["filepath"]).parent.name]  # numpy's own
    blas = "/".join(sorted(i.get("architecture") or "?" for i in mine))
    return f"{cpu_model()}; numpy's OpenBLAS {blas}; torch {torch.backends.cpu.get_cpu_capability()}"


def _digest(arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _pt_outputs(path: Path) -> dict[str, str]:
    import torch

    from coco_core.learn.checkpoint import load_predictor
    from coco_core.systems.free_flyer import render
    from coco_core.systems.free_flyer.predictors import PerObstaclePredictor
    from coco_core.systems.free_flyer.sampler import sample_scene

    torch.set_num_threads(1)
    model = load_predictor(path)
    counts = [model.config.n_obstacles] * N_SCENES
    if model.any_obstacle_count:
        counts.append(12)
    scenes = [sample_scene(i, SEED, model.config, n_obstacles=n) for i, n in enumerate(counts)]
    if not isinstance(model, PerObstaclePredictor):
        return {"candidates": _digest(c for s in scenes for c in model.candidates(s, 3))}

    def goal(s):  # the goal, for a model that takes it
        return (s.xg[None],) if model.takes_goal else ()

    out = {
        "torch": _digest(
            model.obstacle_log_probs_batch(s.x0[None], s.boxes[None], *goal(s))[0] for s in scenes
        ),
        "mirror": _digest(model.obstacle_log_probs(s) for s in scenes),
    }
    mirror = model.mirror()
    out["mirror_unfused"] = _digest(
        mirror(*[t.numpy() for t in model._scene_inputs(s.x0[None], s.boxes[None], *goal(s))]) for s in scenes
    )
    if model.renders_patches:  # the same forward on the numpy render
        native = render.render_patches

        def numpy_render(*args, **kw):
            return native(*args, **{**kw, "native": False})

        render_patches = sys.modules[type(model).__module__].render_patches
        try:
            sys.modules[type(model).__module__].render_patches = numpy_render
            out["mirror_numpy_render"] = _digest(model.obstacle_log_probs(s) for s in scenes)
        finally:
            sys.modules[type(model).__module__].render_patches = render_patches
    return out


def _feature_dim(ranker) -> int:
    if hasattr(ranker, "parts"):  # a chain: the first part's inputs
        return _feature_dim(ranker.parts[0][0])
    return int(np.shape(getattr(ranker, "net", ranker).mean)[0])


def _npz_outputs(path: Path) -> dict[str, str]:
    from coco_core.generic.predictors import load_ranker

    ranker = load_ranker(path)
    rng = np.random.default_rng(SEED)
    features = rng.standard_normal((N_SCENES, _feature_dim(ranker)))
    out = {"candidates": _digest(np.asarray(ranker.candidates(f, 3)) for f in features)}
    if hasattr(ranker, "group_log_probs"):
        out["group_log_probs"] = _digest(lp for f in features for lp in ranker.group_log_probs(f))
    return out


def outputs(path: Path) -> dict[str, str]:
    """On one thread, as the online solver runs (OpenBLAS splits a product's sums by thread)."""
    import torch
    from threadpoolctl import threadpool_limits

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with threadpool_limits(limits=1):
            return _pt_outputs(path) if path.suffix == ".pt" else _npz_outputs(path)
    finally:
        torch.set_num_threads(threads)


def test_the_record_names_every_committed_model():
    record = json.loads(RECORD.read_text())["models"]
    assert sorted(record) == sorted(str(p.relative_to(ROOT)) for p in committed_files())


@pytest.mark.parametrize("path", committed_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_committed_model_outputs_are_unchanged(path):
    """Bit for bit on the CPU model the record was written on; float32 sums round differently
    on other CPUs (OpenBLAS picks its kernels by CPU), where the test says so and skips."""
    record = json.loads(RECORD.read_text())
    if record["cpu"] != _cpu():
        pytest.skip(f"outputs recorded on {record['cpu']!r}, this is {_cpu()!r}: bit-identity holds per CPU")
    got = outputs(path)
    assert got == record["models"][str(path.relative_to(ROOT))], f"{path}: outputs differ from {RECORD.name}"


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        raise SystemExit("usage: python -m tests.test_committed_models --write")
    record = {"cpu": _cpu(), "models": {str(p.relative_to(ROOT)): outputs(p) for p in committed_files()}}
    RECORD.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
    print(f"{RECORD}: {len(record['models'])} models")
