"""The one dataset store (coco_core.store), through the free-flyer's codec and the θ-row codec."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from coco_core.generic.dataset import generate as generate_theta
from coco_core.generic.dataset import load_split
from coco_core.store.executors import LocalExecutor
from coco_core.systems import get_system
from coco_core.systems.free_flyer.data import (
    TIMING_COLUMNS,
    FreeFlyerRows,
    generate,
    load_dataset,
    load_rows,
    make_profile,
)
from coco_core.systems.free_flyer.verify import verify
from tests.datasets import REFERENCE_PROFILE as PROFILE


def comparable(root: Path) -> pd.DataFrame:
    rows = load_rows(root).drop(columns=list(TIMING_COLUMNS))
    return rows.sort_values(["split", "index"]).reset_index(drop=True)


#: a smaller profile of the reference's scenes (same seed and shard size): its rows are the
#: reference's rows of the same indices
SMALL = make_profile("ci", n=20, seed=3, shard_size=20)


def same_rows(rows: pd.DataFrame, reference: Path) -> pd.DataFrame:
    """The reference's comparable rows at the (split, index) of ``rows``, in their order."""
    ref = comparable(reference).set_index(["split", "index"])
    keys = pd.MultiIndex.from_frame(rows[["split", "index"]])
    assert keys.isin(ref.index).all(), "the smaller run went past the reference's problems"
    return ref.loc[keys].reset_index()[rows.columns]


def manifest(root: Path) -> dict:
    m = json.loads((root / "manifest.json").read_text())
    return {k: m[k] for k in ("config", "seed", "targets", "counts")} | {
        "files": sorted(e["file"] for e in m["shards"].values())
    }


@pytest.fixture(scope="module")
def reference(reference_root) -> Path:
    return reference_root


def test_dataset_contents(reference):
    m = json.loads((reference / "manifest.json").read_text())
    assert m["complete"] and m["solver"]["name"] == "SCIP" and m["package_version"]
    rows = load_rows(reference)
    assert {"index", "x0", "xg", "obstacles", "status", "cost", "x", "u", "y", "nodes"} <= set(rows.columns)
    train = load_dataset(reference, "train")
    assert len(train) == PROFILE.n_train and len(load_dataset(reference, "test")) == PROFILE.n_test
    assert train.x.shape == (len(train), 6, 4) and train.y.shape == (len(train), 8, 5, 4)
    for i in range(len(train)):
        assert not verify(train.config, train.scene(i), train.x[i], train.u[i])
    # infeasible rows are kept with their status, and counted in the manifest
    assert m["counts"]["train"]["optimal"] >= PROFILE.n_train
    assert (rows["status"] != "optimal").sum() == sum(
        v for s in m["counts"].values() for k, v in s.items() if k != "optimal"
    )


def _spy_spawns(monkeypatch) -> list:
    """The worker processes every LocalExecutor starts from now on."""
    spawned, real_spawn = [], LocalExecutor._spawn

    def spy(self):
        w = real_spawn(self)
        spawned.append(w["proc"])
        return w

    monkeypatch.setattr(LocalExecutor, "_spawn", spy)
    return spawned


def test_same_dataset_with_one_worker(reference, tmp_path, monkeypatch):
    spawned = _spy_spawns(monkeypatch)
    generate(PROFILE, tmp_path, workers=1, progress=False)
    pd.testing.assert_frame_equal(comparable(tmp_path), comparable(reference))
    assert manifest(tmp_path) == manifest(reference)
    # one worker for both splits, ended with the run
    assert len(spawned) == 1 and not spawned[0].is_alive()


def test_workers_are_kept_between_runs_only_when_none_holds_a_task(monkeypatch):
    """A finished run leaves its workers to the next; a run stopped with problems in flight
    ends them (their replies must not reach the next run); close() ends what is left."""
    spawned = _spy_spawns(monkeypatch)
    executor = LocalExecutor(FreeFlyerRows(PROFILE), workers=1, prefetch=2)
    first = list(executor.run(iter([("train", 0), ("train", 1)])))
    assert [r["index"] for _, r in first] == [0, 1] and len(spawned) == 1 and spawned[0].is_alive()
    rows = executor.run(iter([("test", 0), ("test", 1), ("test", 2)]))
    assert next(rows)[1]["index"] == 0 and len(spawned) == 1  # the same worker
    rows.close()  # test:1 is in flight
    assert not spawned[0].is_alive()
    again = list(executor.run(iter([("test", 1)])))
    assert len(spawned) == 2 and [(s, r["index"]) for s, r in again] == [("test", 1)]
    executor.close()
    assert not any(p.is_alive() for p in spawned)


def _lines(path) -> int:
    """Lines of a journal that the writer may finish (and delete) at any moment."""
    try:
        return len(path.read_text().splitlines())
    except FileNotFoundError:
        return 0


def test_resume_after_kill_equals_uninterrupted_run(reference, tmp_path):
    cmd = [
        sys.executable,
        "-m",
        "coco_core",
        "generate",
        "--profile",
        "ci",
        "--n",
        "60",
        "--seed",
        "3",
        "--shard-size",
        "20",
        "--out",
        str(tmp_path),
        "--workers",
        "2",
        "--no-progress",
    ]
    env = dict(os.environ)
    for _kill_after in (25, 50):
        proc = subprocess.Popen(
            cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
        )
        deadline = time.time() + 120
        while time.time() < deadline:
            done = sum(_lines(p) for p in (tmp_path / ".journal").glob("*.jsonl"))
            shards = len(list(tmp_path.glob("*.parquet")))
            if done + 20 * shards >= _kill_after:
                break
            time.sleep(0.02)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert (
        not (tmp_path / "manifest.json").exists()
        or not json.loads((tmp_path / "manifest.json").read_text())["complete"]
    )
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    pd.testing.assert_frame_equal(comparable(tmp_path), comparable(reference))
    assert manifest(tmp_path) == manifest(reference)


def test_dead_worker_is_retried_then_recorded(reference, tmp_path, monkeypatch):
    monkeypatch.setenv("COCO_TEST_CRASH_AT", "train:2,train:5")
    monkeypatch.setenv("COCO_TEST_CRASH_ONCE_DIR", str(tmp_path / "marks"))
    (tmp_path / "marks").mkdir()
    once = tmp_path / "once"
    generate(SMALL, once, workers=2, progress=False)
    pd.testing.assert_frame_equal(comparable(once), same_rows(comparable(once), reference))

    monkeypatch.delenv("COCO_TEST_CRASH_ONCE_DIR")
    always = tmp_path / "always"
    generate(SMALL, always, workers=2, progress=False)
    rows = comparable(always).set_index(["split", "index"])
    assert rows.loc[("train", 2), "status"] == "error" and rows.loc[("train", 5), "status"] == "error"
    assert "died twice" in rows.loc[("train", 2), "error"]
    ref = comparable(reference).set_index(["split", "index"])
    same = [k for k in ref.index if k in rows.index and k not in {("train", 2), ("train", 5)}]
    assert (rows.loc[same, "status"] == ref.loc[same, "status"]).all()


def test_worker_found_dead_when_sending_is_retried(monkeypatch):
    """A worker can die between two replies; the next send then hits a broken pipe. That must
    count as a death (problem retried), not end the run."""
    spawned = _spy_spawns(monkeypatch)
    executor = LocalExecutor(FreeFlyerRows(PROFILE), workers=1, prefetch=1)
    tasks = [("train", i) for i in range(3)]
    rows = executor.run(iter(tasks))
    first = next(rows)
    spawned[0].kill()
    spawned[0].join()
    rest = list(rows)
    got = sorted((s, r["index"]) for s, r in [first, *rest])
    assert got == tasks and len(spawned) == 2
    assert all(r["status"] != "error" for _, r in rest)


def test_dask_local_cluster_gives_the_same_dataset(reference, tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        generate(SMALL, tmp_path / "dask", scheduler=cluster.scheduler_address, progress=False)
    pd.testing.assert_frame_equal(
        comparable(tmp_path / "dask"), same_rows(comparable(tmp_path / "dask"), reference)
    )
    # the same shards and counts as a run in this process (its rows taken from the reference)
    generate(SMALL, tmp_path / "here", workers=1, progress=False, rows_from=reference)
    assert manifest(tmp_path / "dask") == manifest(tmp_path / "here")


def test_loader_refuses_corrupt_shard_and_other_config(reference, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(reference, copy)
    with pytest.raises(ValueError, match="solved under config"):
        load_dataset(copy, "train", PROFILE.config.replace(n_steps=7))
    shard = sorted(copy.glob("train-*.parquet"))[0]
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="sha256 does not match"):
        load_dataset(copy, "train")
    with pytest.raises(ValueError, match="another 'seed'"):
        generate(make_profile("ci", n=60, seed=4, shard_size=20), copy, workers=1, progress=False)


def test_bad_profile_arguments():
    with pytest.raises(ValueError, match="unknown profile"):
        make_profile("huge")
    with pytest.raises(ValueError, match="--n"):
        make_profile("ci", n=1)
    assert np.isclose(make_profile("ci", n=100).n_test, 10)


def _reopen(root: Path) -> dict:
    m = json.loads((root / "manifest.json").read_text())
    m["complete"] = False
    (root / "manifest.json").write_text(json.dumps(m))
    return m


def test_resume_from_fully_journalled_shard_and_stale_journal(reference, tmp_path):
    """Kills between a shard's last journal line and its parquet, or between its manifest entry
    and the journal's removal, leave the dataset recoverable and identical."""
    import shutil

    root = tmp_path / "d"
    shutil.copytree(reference, root)
    m = _reopen(root)
    name = "train-00001"
    entry = m["shards"].pop(name)
    rows = pq.read_table(root / entry["file"]).to_pylist()
    (root / entry["file"]).unlink()
    (root / "manifest.json").write_text(json.dumps(m))
    journal = root / ".journal"
    journal.mkdir(exist_ok=True)
    (journal / f"{name}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    # and a stale journal of a shard that is already complete
    (journal / "train-00000.jsonl").write_text("")
    generate(PROFILE, root, workers=1, progress=False)
    pd.testing.assert_frame_equal(comparable(root), comparable(reference))
    assert manifest(root) == manifest(reference)
    assert not list(journal.glob("*.jsonl"))


def test_incomplete_dataset_is_refused(reference, tmp_path):
    import shutil

    root = tmp_path / "d"
    shutil.copytree(reference, root)
    _reopen(root)
    with pytest.raises(ValueError, match="has not finished"):
        load_dataset(root, "train")


def test_test_only_profile_for_generalization_cells(tmp_path):
    profile = make_profile("gen", n=20, shard_size=10, n_obstacles=11)
    generate(profile, tmp_path, workers=1, progress=False)
    test = load_dataset(tmp_path, "test")
    assert len(test) == 20 and test.obstacles.shape[1] == 11
    assert not list(tmp_path.glob("train-*.parquet"))


def test_second_generate_on_one_folder_is_refused(reference, tmp_path):
    import fcntl
    import shutil

    root = tmp_path / "d"
    shutil.copytree(reference, root)
    with open(root / ".lock", "a+") as held:  # another run holds the folder
        fcntl.flock(held.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(RuntimeError, match="being written by another `generate` run.*another --out"):
            generate(PROFILE, root, workers=1, progress=False)
    assert generate(PROFILE, root, workers=1, progress=False)["complete"]  # released: fine again


def test_generate_detects_and_resolves_a_corrupt_shard(reference, tmp_path, capsys):
    import shutil

    root = tmp_path / "d"
    shutil.copytree(reference, root)
    shard = root / "train-00001.parquet"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    generate(PROFILE, root, workers=1, progress=False)
    err = capsys.readouterr().err
    assert "train-00001 does not match its sha256" in err
    assert "re-solved 1 corrupt shard(s): train-00001" in err
    assert "solved 20 problems" in err and (root / "train-00001.parquet.corrupt").exists()
    pd.testing.assert_frame_equal(comparable(root), comparable(reference))
    assert manifest(root) == manifest(reference)


def test_audit_warns_on_an_unfinished_dataset(reference, tmp_path):
    import shutil

    from coco_core.systems.free_flyer.data import audit

    root = tmp_path / "d"
    shutil.copytree(reference, root)
    _reopen(root)
    with pytest.warns(UserWarning, match="unfinished"):
        report = audit(root, sample=2, progress=False)
    assert report["complete"] is False


# ---- the θ-row codec (systems on the System interface)


def test_dataset_same_with_workers_and_resumed(tmp_path):
    """Two worker processes, or a run cut by max_index and resumed, give the serial dataset:
    the same rows (all but the solve times) in the same shards, ending at the same index."""
    s = get_system("cartpole")

    def rows(root):
        df, _ = load_split(root, "test")
        return df.drop(columns=["solve_time"]).to_json()

    serial = generate_theta(s, tmp_path / "a", "test", 5, seed=5, shard_size=8, progress=False)
    assert serial["shards"][-1]["n"] < 8  # the target is met mid-shard: rows past it are cut
    generate_theta(s, tmp_path / "b", "test", 5, seed=5, shard_size=8, progress=False, workers=2)
    generate_theta(s, tmp_path / "c", "test", 5, seed=5, shard_size=8, progress=False, max_index=8)
    done = generate_theta(s, tmp_path / "c", "test", 5, seed=5, shard_size=8, progress=False, workers=2)
    assert done["complete"] and done["n_optimal"] == 5
    assert rows(tmp_path / "a") == rows(tmp_path / "b") == rows(tmp_path / "c")
    # a journal left by a parallel run: out of order, holes before the cut, rows past it
    last = len(serial["shards"]) - 1
    more, _ = load_split(tmp_path / "a", "test")
    generate_theta(s, tmp_path / "e", "test", 9, seed=5, shard_size=8, progress=False)
    extra, _ = load_split(tmp_path / "e", "test")
    generate_theta(s, tmp_path / "f", "test", 5, seed=5, shard_size=8, progress=False, max_index=8 * last)
    first, cut = 8 * last, int(more["index"].max())
    keep = [i for i in range(first, first + 8) if (i - first) % 2 == 1 or i > cut]
    journal = tmp_path / "f" / f"test-{last:04d}.journal.jsonl"
    recs = extra.set_index("index").loc[sorted(keep, reverse=True)].reset_index()
    with open(journal, "w") as fh:
        for r in recs.to_dict("records"):
            r = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in r.items()}
            fh.write(
                json.dumps({k: (None if isinstance(v, float) and np.isnan(v) else v) for k, v in r.items()})
                + "\n"
            )
    generate_theta(s, tmp_path / "f", "test", 5, seed=5, shard_size=8, progress=False, workers=2)
    assert rows(tmp_path / "f") == rows(tmp_path / "a")
    with pytest.raises(ValueError, match="workers"):
        generate_theta(s, tmp_path / "d", "test", 1, seed=5, workers=0)


def test_dataset_has_one_writer(tmp_path):
    """A second writer on the same folder is refused while the first holds it."""
    from coco_core.files import acquire_writer_lock, release_writer_lock

    s = get_system("example")
    (tmp_path / "d").mkdir()
    held = acquire_writer_lock(tmp_path / "d")
    with pytest.raises(RuntimeError, match="being written by another `generate` run"):
        generate_theta(s, tmp_path / "d", "train", 5, seed=1, shard_size=50, progress=False)
    release_writer_lock(held)
    assert generate_theta(s, tmp_path / "d", "train", 5, seed=1, shard_size=50, progress=False)["complete"]


def test_dataset_refuses_another_seed(tmp_path):
    s = get_system("example")
    generate_theta(s, tmp_path, "train", 3, seed=1, shard_size=10, progress=False)
    with pytest.raises(ValueError, match="seed 1, not 2"):
        generate_theta(s, tmp_path, "train", 3, seed=2, shard_size=10, progress=False)


def test_rows_are_taken_from_a_dataset_of_the_same_problems(reference, tmp_path, capsys):
    """A smaller profile of the same scenes takes every row from the bigger dataset (solving
    none): the same rows, timings included; a source of other scenes, or one whose row holds
    another scene than its index draws, is refused."""
    import dataclasses

    small = dataclasses.replace(make_profile("ci", n=30, seed=3), shard_size=10)
    out = tmp_path / "small"
    m = generate(small, out, workers=1, progress=True, rows_from=reference)
    assert "solved 0 problems" in capsys.readouterr().err
    assert m["rows_from"]["dataset"] == str(reference) and m["complete"]
    ref = load_rows(reference).set_index(["split", "index"])
    got = load_rows(out).set_index(["split", "index"])
    assert len(got) >= 30 and got.index.isin(ref.index).all()
    pd.testing.assert_frame_equal(got, ref.loc[got.index])

    with pytest.raises(ValueError, match="'seed'"):
        generate(
            make_profile("ci", n=30, seed=4),
            tmp_path / "other",
            workers=1,
            progress=False,
            rows_from=reference,
        )
    assert not (tmp_path / "other").exists()  # refused before the folder is made or locked
    with pytest.raises(ValueError, match="the dataset being generated"):
        generate(small, out, workers=1, progress=False, rows_from=out)

    # a copy of the source whose first train row holds another start (the manifest updated to match)
    bad = tmp_path / "bad"
    bad.mkdir()
    meta = json.loads((reference / "manifest.json").read_text())
    for e in meta["shards"].values():
        (bad / e["file"]).write_bytes((reference / e["file"]).read_bytes())
    entry = meta["shards"]["train-00000"]
    table = pq.read_table(bad / entry["file"])
    rows = table.to_pylist()
    rows[0]["x0"] = [v + 0.01 for v in rows[0]["x0"]]
    pq.write_table(type(table).from_pylist(rows, schema=table.schema), bad / entry["file"])
    from coco_core.files import sha256_file

    entry["sha256"] = sha256_file(bad / entry["file"])
    (bad / "manifest.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="another scene"):
        generate(small, tmp_path / "from-bad", workers=1, progress=False, rows_from=bad)
