import csv
import json
import re

import numpy as np
import pytest
import torch

from coco_core.__main__ import main
from coco_core.learn.checkpoint import load_predictor, read_checkpoint
from coco_core.systems.free_flyer import train as train_mod
from coco_core.systems.free_flyer.data import load_dataset

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def root(tiny_root):
    return tiny_root


def run(root, out, *extra) -> int:
    args = ["--data", str(root), "--out", str(out), "--no-progress", "--threads", "1", *extra]
    return main(["train", *args])


def read_curve(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_split_is_by_group_seeded_and_disjoint(root):
    data = load_dataset(root, "train")
    tr, va = train_mod.split_validation(data, 0.2, seed=3, group_size=2)
    assert len(tr) + len(va) == len(data) and 0.1 < len(va) / len(data) < 0.3
    assert not set(tr.index // 2) & set(va.index // 2)
    again = train_mod.split_validation(data, 0.2, seed=3, group_size=2)[1]
    np.testing.assert_array_equal(again.index, va.index)
    assert not np.array_equal(train_mod.split_validation(data, 0.2, seed=4, group_size=2)[1].index, va.index)


def test_coco_training_writes_files_and_reduces_loss(root, tmp_path):
    assert run(root, tmp_path, "--model", "coco", "--epochs", "6", "--lr", "3e-3", "--batch-size", "64") == 0
    curve = read_curve(tmp_path / "coco.curve.csv")
    assert list(curve[0]) == [
        "epoch",
        "train_loss",
        "val_loss",
        "val_top1",
        "val_top2",
        "val_unseen",
        "seconds",
    ]
    assert [int(r["epoch"]) for r in curve] == list(range(1, 7))
    assert float(curve[-1]["train_loss"]) < 0.8 * float(curve[0]["train_loss"])
    metrics = json.loads((tmp_path / "coco.metrics.json").read_text())
    assert metrics["n_parameters"] > 0 and metrics["train_seconds"] > 0 and metrics["threads"] == 1
    assert 0 <= metrics["val_top1"] <= metrics["val_top2"] <= 1
    best = max(curve, key=lambda r: float(r["val_top1"]))
    assert metrics["val_top1"] == pytest.approx(float(best["val_top1"]))
    model = load_predictor(tmp_path / "coco.pt")
    assert model.info["best"]["epoch"] == metrics["best_epoch"]
    assert not list(tmp_path.glob("*.tmp"))


def test_every_kind_reports_its_own_metric(root, tmp_path):
    assert run(root, tmp_path, "--model", "all", "--epochs", "1") == 0
    keys = {
        "coco": "top2",
        "fixed": "top2",
        "regression": "bit_acc",
        "knn": "top3",
        "global": "candidates_top3",
    }
    for kind, key in keys.items():
        metrics = json.loads((tmp_path / f"{kind}.metrics.json").read_text())
        assert 0.0 <= metrics[f"val_{key}"] <= 1.0, kind
        assert (tmp_path / f"{kind}.pt").exists() and (tmp_path / f"{kind}.curve.csv").exists()
    assert json.loads((tmp_path / "knn.metrics.json").read_text())["n_parameters"] == 0


def test_resume_continues_the_curve(root, tmp_path):
    run(root, tmp_path, "--model", "fixed", "--epochs", "2")
    first = read_checkpoint(tmp_path / "fixed.last.pt")["training"]
    assert first["epoch"] == 2
    run(root, tmp_path, "--model", "fixed", "--epochs", "4", "--resume")
    curve = read_curve(tmp_path / "fixed.curve.csv")
    assert [int(r["epoch"]) for r in curve] == [1, 2, 3, 4]
    assert float(curve[2]["seconds"]) > float(curve[1]["seconds"])


def test_time_cap_stops_training(root, tmp_path):
    run(root, tmp_path, "--model", "coco", "--epochs", "50", "--max-minutes", "0.002", "--batch-size", "32")
    metrics = json.loads((tmp_path / "coco.metrics.json").read_text())
    assert metrics["stopped_by"] == "max_seconds" and metrics["epochs"] < 50
    assert (tmp_path / "coco.pt").exists()


def test_interruption_keeps_the_best_checkpoint(root, tmp_path, monkeypatch):
    calls = {"n": 0}
    original = train_mod.Run.on_batch

    def interrupt_later(self, loss):
        calls["n"] += 1
        if calls["n"] > 40:
            raise KeyboardInterrupt
        original(self, loss)

    monkeypatch.setattr(train_mod.Run, "on_batch", interrupt_later)
    assert run(root, tmp_path, "--model", "fixed", "--epochs", "50", "--batch-size", "64") == 130
    model = load_predictor(tmp_path / "fixed.pt")
    assert model.info["best"]["epoch"] >= 1
    assert len(read_curve(tmp_path / "fixed.curve.csv")) >= 2


@pytest.mark.parametrize(
    "extra,match",
    [
        (["--epochs", "-1"], "--epochs must be an integer >= 1, got -1"),
        (["--epochs", "0"], "--epochs must be"),
        (["--lr", "nan"], "--lr must be a positive number"),
        (["--val-fraction", "1.5"], r"--val-fraction must be in \[0, 1\)"),
        (["--hparams", "{global: 3"], "--hparams is not valid JSON"),
        (["--hparams", "[1, 2]"], "must be a JSON object of kind -> object"),
        (["--hparams", '{"global": 5}'], "must be a JSON object of kind -> object"),
        (["--hparams", '{"nope": {}}'], "unknown kind 'nope'"),
        (["--hparams", '{"global": {"max_clases": 5}}'], r"global has no hyperparameters \['max_clases'\]"),
    ],
)
def test_bad_train_arguments_are_clear_errors(extra, match, capsys):
    assert main(["train", "--data", "d", "--out", "o", *extra]) == 2
    assert re.search(match, capsys.readouterr().err)


def test_knn_refit_keeps_its_committed_files_byte_identical(root, tmp_path, capsys):
    """KNN's checkpoint is not committed: a refit that reproduces the metrics leaves the metrics
    and curve files untouched (same bytes, same mtime), prints no NaN; a different outcome is
    rewritten."""
    assert run(root, tmp_path, "--model", "knn", "--skip-existing") == 0
    metrics, curve = tmp_path / "knn.metrics.json", tmp_path / "knn.curve.csv"
    before = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in (metrics, curve)}
    (tmp_path / "knn.pt").unlink()
    capsys.readouterr()
    assert run(root, tmp_path, "--model", "knn", "--skip-existing") == 0
    assert (tmp_path / "knn.pt").exists()
    assert {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in (metrics, curve)} == before
    err = capsys.readouterr().err
    assert "left as it is" in err and "nan" not in err.lower()
    m = json.loads(metrics.read_text())
    m["val_top1"] = 0.123456  # a committed file the refit does not reproduce
    metrics.write_text(json.dumps(m))
    (tmp_path / "knn.pt").unlink()
    assert run(root, tmp_path, "--model", "knn", "--skip-existing") == 0
    assert json.loads(metrics.read_text())["val_top1"] != 0.123456
    assert "differs" in capsys.readouterr().err
