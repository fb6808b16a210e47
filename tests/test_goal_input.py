"""The CoCo CNN with the goal as an input (``goal_input=True``, issue 27): trained on a tiny
random-goal dataset, its numpy mirror equals its torch forward, the goal moves its output, it
survives a checkpoint, the training command gives and warns, the controller takes any goal."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from coco_core.__main__ import main
from coco_core.control import CocoPlanner, Controller, trained_goal
from coco_core.learn.checkpoint import load_predictor, read_checkpoint
from coco_core.systems.free_flyer.data import load_dataset
from coco_core.systems.free_flyer.predictors import CocoCNN
from coco_core.systems.free_flyer.problem import Scene

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def data(goal_root):
    return load_dataset(goal_root, "train"), load_dataset(goal_root, "test")


@pytest.fixture(scope="module")
def aware(data):
    train, test = data
    assert np.ptp(train.xg, axis=0).max() > 0  # the premise: the training goals vary
    model = CocoCNN(train.config, seed=1, goal_input=True)
    model.fit(train, test, model.train_settings(epochs=2))
    return model


def with_goal(scene: Scene, xg) -> Scene:
    return Scene(scene.x0, np.asarray(xg, float), scene.boxes, scene.config)


def test_the_goal_is_two_more_extra_inputs(aware, data):
    assert aware.takes_goal and aware.info["goals_vary"]
    assert aware.net.head[0].in_features == 16 * 4 * 4 + 8 + 2
    assert aware.mirror().n_extra == 10
    blind = CocoCNN(data[0].config, seed=1)
    assert not blind.takes_goal and blind.hparams["goal_input"] is False
    with pytest.raises(ValueError, match="goal_input must be True or False"):
        CocoCNN(data[0].config, goal_input=1)


def test_numpy_mirror_equals_torch_with_the_goal(aware, data):
    """The online path (compiled render, fused patches) and the unfused mirror give torch's
    log-probabilities, as for the goal-blind CNN."""
    _, test = data
    mirror = aware.mirror()
    for scene in list(test.scenes())[:4]:
        fast = aware.obstacle_log_probs(scene)
        slow = aware.obstacle_log_probs_batch(scene.x0[None], scene.boxes[None], scene.xg[None])[0]
        np.testing.assert_allclose(fast, slow, atol=2e-5)
        inputs = [t.numpy() for t in aware._scene_inputs(scene.x0[None], scene.boxes[None], scene.xg[None])]
        np.testing.assert_allclose(mirror(*inputs), slow, atol=2e-5)
    x0 = np.stack([s.x0 for s in test.scenes()])
    batch = aware.obstacle_log_probs_batch(x0, test.obstacles, test.xg)
    np.testing.assert_allclose(batch[1], aware.obstacle_log_probs(test.scene(1)), atol=2e-5)
    with pytest.raises(ValueError, match="takes the goal: pass xg"):
        aware.obstacle_log_probs_batch(x0, test.obstacles)


def test_the_goal_changes_the_output_of_a_goal_aware_net_only(aware, data):
    train, test = data
    blind = CocoCNN(train.config, seed=1)
    with pytest.warns(UserWarning, match="goal-blind"):
        blind.fit(train, test, blind.train_settings(epochs=1))
    assert blind.info["goals_vary"]
    scene = test.scene(0)
    goals = ([0.5, 0.5, 0, 0], [3.0, 2.0, 0, 0])
    a, b = (aware.obstacle_log_probs(with_goal(scene, g)) for g in goals)
    assert np.abs(a - b).max() > 1e-4
    a, b = (blind.obstacle_log_probs(with_goal(scene, g)) for g in goals)
    np.testing.assert_array_equal(a, b)


def test_save_load_round_trip_keeps_the_goal_input(aware, data, tmp_path):
    _, test = data
    path = tmp_path / "coco.pt"
    aware.save(path)
    ckpt = read_checkpoint(path)
    assert ckpt["hparams"]["goal_input"] is True and ckpt["info"]["goals_vary"] is True
    again = load_predictor(path, test.config)
    assert again.takes_goal and again.info["goals_vary"]
    for scene in list(test.scenes())[:3]:
        for xg in (scene.xg, [1.0, 2.0, 0.0, 0.0]):
            s = with_goal(scene, xg)
            np.testing.assert_array_equal(again.obstacle_log_probs(s), aware.obstacle_log_probs(s))
    assert again.evaluate(test) == pytest.approx(aware.evaluate(test), nan_ok=True)


def test_the_controller_takes_any_free_goal_from_a_goal_aware_model(aware, data, tmp_path):
    _, test = data
    path = tmp_path / "coco.pt"
    aware.save(path)
    ctl = Controller.load(path, budget=1.0)
    assert ctl.trained_goal is None
    scene = test.scene(0)
    for goal in ([0.4, 0.3], [3.2, 2.1, 0.0, 0.0]):
        if scene.boxes_containing(np.asarray(goal[:2])).size:
            continue
        ctl.reset(obstacles=scene.boxes, goal=goal)
        u, info = ctl.step(scene.x0)
        assert u.shape == (2,) and info["status"] in ("planned", "fallback", "stop")
    ctl.update(goal=[2.0, 0.3])
    with pytest.raises(ValueError, match="outside the table"):
        ctl.reset(obstacles=scene.boxes, goal=[9.0, 1.0])


def test_trained_goal_of_each_kind_of_model(aware, data):
    """Goal-aware on varied goals: any goal; goal-aware on one goal: that goal; goal-blind on
    varied goals: no goal is the trained one; goal-blind on the fixed goal: the config's."""
    config = data[0].config

    def planner(goal_input, info):
        model = CocoCNN(config, goal_input=goal_input)
        model.info = info
        return type("Planner", (), {"predictor": model, "source": None, "config": config})()

    assert trained_goal(CocoPlanner(aware)) == (None, "")
    goal, how = trained_goal(planner(True, {"n_train": 10}))
    assert np.array_equal(goal, config.goal) and "takes the goal, but every training problem" in how
    goal, how = trained_goal(planner(False, {"goals_vary": True}))
    assert np.isnan(goal).all() and "had random goals" in how
    goal, how = trained_goal(planner(False, {}))
    assert np.array_equal(goal, config.goal) and "fixed goal" in how
    boxes = [[1.2, 1.6, 0.5, 1.1]]
    with pytest.raises(ValueError, match="allow_untrained_goal"):
        Controller(planner(False, {"goals_vary": True})).reset(obstacles=boxes)
    with pytest.raises(ValueError, match="takes the goal, but"):
        Controller(planner(True, {})).reset(obstacles=boxes, goal=[2.0, 1.4])


def train(*args):
    return main(["train", "--no-progress", "--epochs", "1", *args])


def test_train_command_goal_input_and_its_warning(goal_root, tmp_path, capsys):
    out = tmp_path / "aware"
    assert train("--model", "coco", "--goal-input", "--data", str(goal_root), "--out", str(out)) == 0
    assert "goal-blind" not in capsys.readouterr().err
    metrics = json.loads((out / "coco.metrics.json").read_text())
    assert metrics["hparams"]["goal_input"] is True and metrics["train_args"]["goal_input"] is True
    model = load_predictor(out / "coco.pt")
    assert model.takes_goal and Controller.load(out / "coco.pt").trained_goal is None

    blind = tmp_path / "blind"
    with pytest.warns(UserWarning, match="goal-blind"):
        assert train("--model", "coco", "--data", str(goal_root), "--out", str(blind)) == 0
    err = capsys.readouterr().err
    assert "random_goal: true" in err and "coco model will be goal-blind" in err and "--goal-input" in err
    assert "goal_input" not in json.loads((blind / "coco.metrics.json").read_text())["train_args"]
    assert np.isnan(Controller.load(blind / "coco.pt").trained_goal).all()

    assert train("--model", "fixed", "--goal-input", "--data", str(goal_root), "--out", str(blind)) == 2
    assert "only the coco CNN takes the goal" in capsys.readouterr().err
    assert (
        train(
            "--model",
            "coco",
            "--init",
            str(blind / "coco.pt"),
            "--goal-input",
            "--data",
            str(goal_root),
            "--out",
            str(tmp_path / "warm"),
        )
        == 2
    )
    assert "does not take the goal: drop --goal-input" in capsys.readouterr().err
    hp = json.dumps({"coco": {"goal_input": False}})
    assert train("--goal-input", "--hparams", hp, "--data", str(goal_root), "--out", str(blind)) == 2
    assert "contradicts --hparams" in capsys.readouterr().err
