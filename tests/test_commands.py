"""``python -m coco_core generate|train|evaluate --system NAME``: each command on each system,
small, through the one entry point; the help lists every system's arguments; bad input is an
error that says what to fix."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from coco_core.__main__ import main
from coco_core.commands import GENERIC, load_command
from coco_core.systems import get_system

ROOT = Path(__file__).resolve().parents[1]


def test_each_system_names_its_commands_or_takes_the_generic_ones():
    from coco_core.systems.base import Command

    for name in ("free_flyer", "grasping", "cartpole", "example"):
        system = get_system(name)
        for cmd in GENERIC:
            assert isinstance(load_command(cmd, system), Command)
    assert get_system("cartpole").command("train") is None  # the generic rankers
    assert get_system("free_flyer").command("train") != GENERIC["train"]
    with pytest.raises(ValueError, match="callable"):
        Command(None, print, "x")


@pytest.mark.parametrize("cmd", ["generate", "train", "evaluate"])
def test_help_lists_every_systems_arguments(cmd, capsys):
    with pytest.raises(SystemExit) as exc:
        main([cmd, "--system", "cartpole", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "--system cartpole, example:" in out  # the chosen one first, with those sharing it
    assert "--system free_flyer:" in out and "--system grasping:" in out
    own = {"generate": "--profile", "train": "--max-minutes", "evaluate": "--generalization"}[cmd]
    assert own in out  # the free-flyer's own argument, listed for it


def test_bad_input_says_what_to_fix(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["train", "--system", "nope"])
    assert exc.value.code == 2 and "unknown system 'nope'" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # the generic generate needs its split
        main(["generate", "--system", "cartpole", "--n", "3", "--seed", "1"])
    assert "--split" in capsys.readouterr().err
    assert main(["generate", "--system", "cartpole", "--split", "a", "--n", "0", "--seed", "1"]) == 2
    assert "--n, --shard-size and --workers must be >= 1" in capsys.readouterr().err
    assert main(["train", "--system", "cartpole", "--kind", "coco", "--data", str(tmp_path)]) == 2
    assert "generate the dataset first" in capsys.readouterr().err
    assert main(["train", "--system", "cartpole", "--kind", "coco", "--parts", "a:1"]) == 2
    assert "the other kinds take no --parts" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path)]) == 2  # the free-flyer's needs --data
    assert "needs --data" in capsys.readouterr().err


def test_the_free_flyer_generates_trains_and_evaluates(tiny_root, tmp_path):
    from coco_core.systems.free_flyer.data import load_dataset

    out = tmp_path / "d"
    argv = ["generate", "--profile", "ci", "--n", "10", "--seed", "3", "--shard-size", "10"]
    assert main([*argv, "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["complete"] and manifest["targets"] == {"train": 9, "test": 1}
    assert len(load_dataset(out, "train")) == 9 and len(load_dataset(out, "test")) == 1
    models = tmp_path / "m"
    argv = ["train", "--system", "free_flyer", "--data", str(tiny_root), "--out", str(models)]
    assert main([*argv, "--model", "coco", "--epochs", "1", "--no-progress"]) == 0
    assert (models / "coco.pt").is_file() and (models / "coco.metrics.json").is_file()
    res = tmp_path / "r"
    argv = ["evaluate", "--data", str(tiny_root), "--models", str(models), "--out", str(res)]
    assert main([*argv, "--n", "3", "--methods", "coco", "--cap-ms", "10000"]) == 0
    summary = pd.read_csv(res / "fig2_summary.csv")
    assert summary["method"].tolist() == ["CoCo (CNN)", "CoCo (CNN) +2 solves"] and (summary["n"] == 3).all()


def test_the_cartpole_generates_trains_chains_and_evaluates(tmp_path, capsys):
    data, models, res = tmp_path / "d", tmp_path / "m", tmp_path / "r"
    common = ["--system", "cartpole", "--out", str(data), "--shard-size", "5", "--no-progress"]
    assert main(["generate", *common, "--split", "train", "--n", "8", "--seed", "1"]) == 0
    assert main(["generate", *common, "--split", "test", "--n", "3", "--seed", "2"]) == 0
    manifest = json.loads((data / "manifest.json").read_text())
    assert manifest["system"] == "cartpole" and set(manifest["splits"]) == {"train", "test"}
    train = ["train", "--system", "cartpole", "--data", str(data)]
    assert main([*train, "--kind", "knn", "--out", str(models / "knn.npz")]) == 0
    assert main([*train, "--kind", "coco", "--minutes", "0.05", "--out", str(models / "coco.npz")]) == 0
    parts = [f"{models / 'knn.npz'}:3", f"{models / 'coco.npz'}:3"]
    chain = ["train", "--system", "cartpole", "--kind", "chain", "--parts", *parts]
    assert main([*chain, "--best-of", "2", "--out", str(models / "coco_plus.npz")]) == 0
    ev = ["evaluate", "--system", "cartpole", "--data", str(data), "--models", str(models)]
    assert main([*ev, "--out", str(res), "--n", "3", "--cap-ms", "10000", "--no-scip"]) == 0
    summary = pd.read_csv(res / "summary.csv").set_index("method")
    assert {"coco_plus", "coco", "knn", "scip"} <= set(summary.index)
    assert summary.loc["scip", "feasible_pct"] == 100
    capsys.readouterr()
    assert main([*ev, "--system", "example", "--out", str(res)]) == 2  # another system's data
    assert "pass --system cartpole" in capsys.readouterr().err


def test_grasping_generates_trains_and_evaluates(tmp_path, monkeypatch):
    """Its three stages on a small reach table (random reach vectors of 40 four-contact sets
    stand in for the 27,405 SOCPs), so only the wiring and the files are checked here."""
    from coco_core.systems.grasping import pipeline

    rng = np.random.default_rng(0)
    sets = [tuple(sorted(rng.choice(30, 4, replace=False).tolist())) for _ in range(40)]
    monkeypatch.setattr(pipeline.M, "reach_table", lambda cfg, progress=None: (sets, rng.random((40, 12))))
    data, models, res = tmp_path / "d", tmp_path / "m", tmp_path / "r"
    sizes = ["--n-train", "100", "--n-val", "20", "--n-test", "5"]
    assert main(["generate", "--system", "grasping", "--out", str(data), *sizes, "--results", str(res)]) == 0
    assert (data / "reach.npz").is_file() and (data / "test_randn.npz").is_file()
    assert (res / "strategies.csv").is_file()
    argv = ["train", "--system", "grasping", "--data", str(data), "--out", str(models), "--epochs", "1"]
    assert main(argv) == 0
    assert {p.name for p in models.glob("*.npz")} == {
        f"{k}_{d}.npz" for k in ("coco", "regression") for d in ("rand", "randn")
    }
    argv = [
        "evaluate",
        "--system",
        "grasping",
        "--data",
        str(data),
        "--models",
        str(models),
        "--out",
        str(res),
    ]
    assert main([*argv, "--n-scip", "0", "--n-scip-rand", "0", "--n-scip-capped", "1"]) == 0
    per = pd.read_csv(res / "per_problem_randn.csv")
    assert len(per) == 5 * per["method"].nunique() and (res / "summary.csv").is_file()


def test_the_entry_point_runs_as_a_module():
    res = subprocess.run(
        [sys.executable, "-m", "coco_core", "--help"], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    assert res.returncode == 0
    assert all(cmd in res.stdout for cmd in ("generate", "train", "evaluate", "solve"))
