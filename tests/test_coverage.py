"""Coverage (issue 13): the sampler's reference modes, warm starts that grow the class set,
training on several datasets, a DAgger round end to end, and the overlap count."""

import json

import numpy as np
import pytest
import torch

from coco_core.__main__ import main
from coco_core.learn.checkpoint import load_predictor
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.coverage import overlap_pairs
from coco_core.systems.free_flyer.dagger import main as dagger_main
from coco_core.systems.free_flyer.data import load_dataset, load_rows, make_profile
from coco_core.systems.free_flyer.sampler import SamplerConfig, group_mode, sample_scene
from coco_core.systems.free_flyer.strategies import StrategyDictionary

torch.set_num_threads(1)
CFG = FreeFlyerConfig()


def _pairs_slow(b):
    n = len(b)
    return sum(
        b[i, 0] < b[j, 1] and b[j, 0] < b[i, 1] and b[i, 2] < b[j, 3] and b[j, 2] < b[i, 3]
        for i in range(n)
        for j in range(i + 1, n)
    )


def test_default_sampler_is_unchanged_by_the_new_modes():
    # with both coverage shares 0 the draws are the paper's; shares change only other groups' boxes
    plain, explicit = SamplerConfig(), SamplerConfig(p_overlap=0.0, p_find_obs=0.0)
    for i in range(40):
        a, b = sample_scene(i, (0, 0), CFG, plain), sample_scene(i, (0, 0), CFG, explicit)
        assert np.array_equal(a.boxes, b.boxes) and np.array_equal(a.x0, b.x0)
        assert _pairs_slow(a.boxes) == 0
        assert (a.boxes[:, [0, 2]] >= 0).all() and (a.boxes[:, 1] <= CFG.pos_max[0]).all()
    assert "p_overlap" not in plain.to_dict()  # old manifests still match


def test_mode_shares_and_what_each_mode_makes():
    sc = SamplerConfig(p_overlap=0.3, p_find_obs=0.3)
    modes = [group_mode(g, (4, 0), sc) for g in range(3000)]
    share = {m: modes.count(m) / len(modes) for m in set(modes)}
    for m, want in sc.mix().items():
        assert abs(share[m] - want) < 0.04, (m, share[m], want)
    past_edge = overlap_any = 0
    for i in range(0, 600, 2):  # one problem per group
        s = sample_scene(i, (4, 0), CFG, sc)
        mode = group_mode(i // sc.group_size, (4, 0), sc)
        over = (s.boxes[:, 1] > CFG.pos_max[0]) | (s.boxes[:, 3] > CFG.pos_max[1])
        if mode in ("random", "between", "overlap"):
            assert not over.any()  # only find_obs crosses the table edge
        if mode in ("random", "between"):
            assert _pairs_slow(s.boxes) == 0
        past_edge += over.any()
        overlap_any += _pairs_slow(s.boxes) > 0
        assert not s.boxes_containing(s.x0[:2]).size  # the start is never inside a box
        s.check(CFG)  # every box is one the formulation holds (big-M valid, on the table)
    assert past_edge > 0 and overlap_any > 50


def test_overlap_pairs_matches_brute_force():
    rng = np.random.default_rng(0)
    lo = rng.uniform(0, 2, size=(50, 6, 2))
    side = rng.uniform(0.1, 1.0, size=(50, 6, 2))
    boxes = np.stack([lo[..., 0], lo[..., 0] + side[..., 0], lo[..., 1], lo[..., 1] + side[..., 1]], -1)
    assert overlap_pairs(boxes).tolist() == [_pairs_slow(b) for b in boxes]


def test_extended_dictionary_keeps_old_ids():
    y = np.zeros((3, 2, 2, 4), np.int8)
    masks = np.array([[1, 2], [1, 1], [2, 2]])
    d = StrategyDictionary.fit(masks, y)
    e = d.extended(np.array([[5, 1], [5, 7]]), np.zeros((2, 2, 2, 4), np.int8))
    assert e.masks[: len(d)].tolist() == d.masks.tolist()
    assert e.labels(np.array([5, 7])).tolist() == [len(d), len(d) + 1]  # 5 is the more frequent
    assert e.counts[d.labels(np.array([1]))[0]] == d.counts[d.labels(np.array([1]))[0]] + 1


def test_extra_data_and_warm_start(tiny_root, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    common = ["--no-progress", "--threads", "1", "--epochs", "1", "--model", "coco"]
    assert main(["train", "--data", str(tiny_root), "--extra", str(tiny_root), "--out", str(a), *common]) == 0
    m = json.loads((a / "coco.metrics.json").read_text())
    assert [p["n_train"] for p in m["mix"]] == [m["n_train"] // 2] * 2
    first = load_predictor(a / "coco.pt")
    # warm start on a dataset with strategies the first model never saw: ids kept, classes added
    other = tmp_path / "other"
    from coco_core.systems.free_flyer.data import generate

    generate(make_profile("ci", n=40, seed=77, shard_size=50), other, workers=1, progress=False)
    assert main(["train", "--data", str(other), "--init", str(a / "coco.pt"), "--out", str(b), *common]) == 0
    second = load_predictor(b / "coco.pt")
    n0 = len(first.dictionary)
    assert second.dictionary.masks[:n0].tolist() == first.dictionary.masks.tolist()
    assert len(second.dictionary) >= n0
    scene = load_dataset(other, "train").scene(0)
    assert second.obstacle_log_probs(scene).shape == (scene.n_obstacles, len(second.dictionary))
    assert json.loads((b / "coco.metrics.json").read_text())["init"] == str(a / "coco.pt")


def test_dagger_round_labels_visited_states_with_provenance(tiny_root, tmp_path):
    model = tmp_path / "m"
    args = ["--no-progress", "--threads", "1", "--epochs", "1", "--model", "coco", "--out", str(model)]
    assert main(["train", "--data", str(tiny_root), *args]) == 0
    out = tmp_path / "r1"
    argv = ["rollout", "--model", str(model / "coco.pt"), "--data", str(tiny_root), "--round", "1"]
    argv += ["--out", str(out), "--episodes", "2", "--steps", "3", "--workers", "1"]
    assert dagger_main(argv) == 0
    rows = load_rows(out)
    assert set(rows["source"]) == {"rollout"} and set(rows["round"]) == {1}
    assert (rows["step"] >= 1).all() and rows["episode"].nunique() == 2
    assert (rows["index"] // 4 == rows["episode"]).all()
    src = load_dataset(tiny_root, "train")
    for _, r in rows.iterrows():  # the scene's boxes and goal, the visited state as the start
        j = int(np.flatnonzero(src.index == r["origin_index"])[0])
        assert np.allclose(np.stack(r["obstacles"]), src.obstacles[j])
    data = load_dataset(out, "train")
    assert len(data) == (rows["status"] == "optimal").sum() > 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["source"] == "rollout" and manifest["model_sha256"]
    # a rerun resumes: nothing is re-solved, the same shards come back
    before = {k: v["sha256"] for k, v in manifest["shards"].items()}
    assert dagger_main(argv) == 0
    after = json.loads((out / "manifest.json").read_text())["shards"]
    assert {k: v["sha256"] for k, v in after.items()} == before


def test_bad_sampler_shares():
    with pytest.raises(ValueError, match="p_overlap"):
        SamplerConfig(p_overlap=1.5)
    with pytest.raises(ValueError, match="<= 1"):
        SamplerConfig(p_overlap=0.6, p_find_obs=0.6)
