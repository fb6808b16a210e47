import numpy as np
import pytest
import torch

from coco_core.learn.checkpoint import STORAGE, load_predictor, read_checkpoint
from coco_core.learn.protocols import kinds
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.data import load_dataset
from coco_core.systems.free_flyer.predictors import CocoCNN, FixedSizeCoco
from coco_core.systems.free_flyer.problem import N_FACES
from coco_core.systems.free_flyer.sampler import sample_scene
from coco_core.systems.free_flyer.strategies import StrategyDictionary, strategy_masks

torch.set_num_threads(1)
#: the checkpoint kinds (kind -> class), the built-in ones imported
KINDS = kinds(STORAGE)


@pytest.fixture(scope="module")
def data(tiny_root):
    return load_dataset(tiny_root, "train"), load_dataset(tiny_root, "test")


@pytest.fixture(scope="module")
def trained(data):
    train, test = data
    out = {}
    for kind, cls in KINDS.items():
        model = cls(train.config, seed=1)
        model.fit(train, test, model.train_settings(epochs=2))
        out[kind] = model
    return out


def scenes_with(n_obs: int, count: int = 3):
    return [sample_scene(i, 7, n_obstacles=n_obs) for i in range(count)]


@pytest.mark.parametrize("n_obs", [6, 8, 12])
def test_cnn_takes_any_obstacle_count(trained, n_obs):
    model = trained["coco"]
    scenes = scenes_with(n_obs)
    for scene in scenes:
        lp = model.obstacle_log_probs(scene)
        assert lp.shape == (n_obs, len(model.dictionary))
        np.testing.assert_allclose(np.exp(lp).sum(axis=1), 1.0, rtol=1e-5)
    x0 = np.stack([s.x0 for s in scenes])
    boxes = np.stack([s.boxes for s in scenes])
    batch = model.obstacle_log_probs_batch(x0, boxes)
    np.testing.assert_allclose(batch[1], model.obstacle_log_probs(scenes[1]), atol=1e-5)


def test_fixed_size_coco_refuses_other_counts(trained):
    model = trained["fixed"]
    assert model.obstacle_log_probs(scenes_with(8)[0]).shape == (8, len(model.dictionary))
    for n_obs in (6, 12):
        with pytest.raises(ValueError, match=f"trained for 8 obstacles.*with {n_obs}"):
            model.obstacle_log_probs(scenes_with(n_obs)[0])
    with pytest.raises(ValueError, match="obstacles"):
        trained["regression"].candidates(scenes_with(6)[0], 1)


def test_fixed_size_input_is_44_wide(trained):
    assert trained["fixed"].net.body[0].in_features == 4 + 32 + 8


@pytest.mark.parametrize("kind", ["regression", "knn", "global"])
def test_candidates_are_distinct_assignments(trained, data, kind):
    model, (train, _) = trained[kind], data
    for scene in scenes_with(8, 4):
        cands = model.candidates(scene, 3)
        assert 1 <= len(cands) <= 3
        assert len({c.tobytes() for c in cands}) == len(cands)
        for c in cands:
            assert c.shape == (8, train.config.n_steps, N_FACES) and c.dtype == np.int8
    if kind == "regression":  # the MICP's own constraint: some face enforced per (box, step)
        assert all((c.sum(axis=-1) < N_FACES).all() for c in model.candidates(train.scene(0), 5))


def test_knn_returns_a_training_problems_own_assignment_first(trained, data):
    train, _ = data
    for i in (0, 5, 17):
        np.testing.assert_array_equal(trained["knn"].candidates(train.scene(i), 2)[0], train.y[i])


def test_global_classes_are_capped(data):
    train, test = data
    model = KINDS["global"](train.config, max_classes=10)
    model.fit(train, test, model.train_settings(epochs=1))
    assert len(model.candidates(train.scene(0), 50)) == 10
    assert model.info["n_classes"] == 10 and model.info["n_distinct"] > 10


@pytest.mark.parametrize("kind", list(KINDS))
def test_save_load_round_trip(trained, data, tmp_path, kind):
    model, (_, test) = trained[kind], data
    path = tmp_path / f"{kind}.pt"
    model.save(path)
    again = load_predictor(path, test.config)
    ckpt = read_checkpoint(path)
    assert ckpt["kind"] == kind and ckpt["seed"] == 1 and ckpt["config"] == test.config.to_dict()
    assert set(ckpt["versions"]) == {"coco_core", "torch", "numpy"}
    assert again.n_parameters() == model.n_parameters()
    assert again.evaluate(test) == pytest.approx(model.evaluate(test), nan_ok=True)
    for scene in list(test.scenes())[:3]:
        if kind in ("coco", "fixed"):
            np.testing.assert_array_equal(again.obstacle_log_probs(scene), model.obstacle_log_probs(scene))
            np.testing.assert_array_equal(again.dictionary.pins, model.dictionary.pins)
        else:
            a, b = again.candidates(scene, 3), model.candidates(scene, 3)
            assert [x.tobytes() for x in a] == [x.tobytes() for x in b]


def test_load_with_another_config_names_the_fields(trained, data, tmp_path):
    train, _ = data
    for kind in ("coco", "fixed"):
        trained[kind].save(tmp_path / f"{kind}.pt")
    other = train.config.replace(n_steps=7, dt=0.5)
    with pytest.raises(ValueError, match=r"n_steps: 5 != 7.*dt: 0.75 != 0.5"):
        load_predictor(tmp_path / "coco.pt", other)
    # The CNN takes any number of obstacles, the fixed-size network does not.
    assert isinstance(load_predictor(tmp_path / "coco.pt", train.config.replace(n_obstacles=12)), CocoCNN)
    with pytest.raises(ValueError, match="n_obstacles: 8 != 12"):
        load_predictor(tmp_path / "fixed.pt", train.config.replace(n_obstacles=12))
    assert isinstance(load_predictor(tmp_path / "fixed.pt"), FixedSizeCoco)


def test_unknown_hyperparameter_is_refused(data):
    with pytest.raises(ValueError, match="unknown hyperparameters"):
        CocoCNN(data[0].config, hidden_size=3)


def test_cnn_overfits_a_tiny_dataset(data):
    train = data[0].subset(np.arange(40))
    model = CocoCNN(train.config, seed=0)
    model.fit(train, None, model.train_settings(epochs=80, batch_size=32, lr=4e-3))
    labels = model.dictionary.labels(strategy_masks(train.x, train.obstacles))
    chance = np.bincount(labels.ravel()).max() / labels.size
    top1 = model.evaluate(train)["top1"]
    assert top1 > max(0.8, chance + 0.3), (top1, chance)


def test_numpy_mirror_matches_torch_forward():
    """The online hot path's numpy net gives torch's log-probabilities."""
    from coco_core.systems.free_flyer.predictors import CocoCNN, FixedSizeCoco
    from coco_core.systems.free_flyer.sampler import sample_scene

    cfg = FreeFlyerConfig()
    rng = np.random.default_rng(0)
    for cls in (CocoCNN, FixedSizeCoco):
        model = cls(cfg, seed=1)
        n_cls = 7
        model.dictionary = StrategyDictionary(
            cfg.n_steps,
            np.arange(n_cls, dtype=np.int64),
            rng.integers(0, 2, (n_cls, cfg.n_steps, 4)).astype(np.int8),
            np.ones(n_cls, dtype=np.int64),
        )
        model.n_obstacles = cfg.n_obstacles
        model.net = model._build()
        for i in range(3):
            scene = sample_scene(i, 4, cfg)
            timings = {}
            fast = model.obstacle_log_probs(scene, timings)
            slow = model.obstacle_log_probs_batch(scene.x0[None], scene.boxes[None])[0]
            np.testing.assert_allclose(fast, slow, atol=2e-5)
            assert set(timings) == {"render", "network"}
        if cls is CocoCNN:  # scratch buffers: per obstacle count, never shared with a result
            import pickle

            a, b = sample_scene(5, 4, cfg, n_obstacles=3), sample_scene(6, 4, cfg)
            first = model.obstacle_log_probs(b)
            kept = first.copy()
            model.obstacle_log_probs(a)
            np.testing.assert_array_equal(model.obstacle_log_probs(b), kept)
            np.testing.assert_array_equal(first, kept)
            np.testing.assert_array_equal(pickle.loads(pickle.dumps(model)).obstacle_log_probs(b), kept)
