import numpy as np
import pytest

from coco_core.generic.strategies import keys as strategy_keys
from coco_core.systems.free_flyer.data import load_dataset
from coco_core.systems.free_flyer.pinned import PinnedProblem
from coco_core.systems.free_flyer.problem import N_FACES
from coco_core.systems.free_flyer.strategies import StrategyDictionary, strategy_masks
from coco_core.systems.free_flyer.verify import verify


def faces_from_mask(mask: int, n_steps: int) -> np.ndarray:
    """The (n_steps, 4) faces of a strategy bitmask (bit 4t+f), the inverse of masks_from_faces."""
    bits = (int(mask) >> np.arange(n_steps * N_FACES)) & 1
    return bits.reshape(n_steps, N_FACES).astype(bool)


@pytest.fixture(scope="module")
def data(scenes_root):
    train = load_dataset(scenes_root, "train")
    masks = strategy_masks(train.x, train.obstacles)
    return train, masks, StrategyDictionary.fit(masks, train.y)


def test_dictionary_is_deterministic_and_consistent(data):
    train, masks, sd = data
    again = StrategyDictionary.fit(masks, train.y)
    assert np.array_equal(again.masks, sd.masks) and np.array_equal(again.pins, sd.pins)
    assert np.all(np.diff(sd.counts) <= 0) and sd.counts.sum() == masks.size
    labels = sd.labels(masks)
    assert labels.min() >= 0 and np.array_equal(sd.masks[labels], masks)
    # a pin relaxes every face its strategy says the optimum violates, and keeps one face per step
    for c in range(len(sd)):
        relaxed = sd.pins[c].astype(bool)
        assert np.all(relaxed[faces_from_mask(sd.masks[c], train.config.n_steps)])
        assert np.all(relaxed.sum(axis=1) <= 3)
    assert sd.labels(np.array([2**40])) == -1
    assert 0 <= sd.good_turing_unseen() <= 1
    restored = StrategyDictionary.from_dict(sd.to_dict())
    assert np.array_equal(restored.pins, sd.pins)
    assert len(set(strategy_keys(train.y))) <= len(train)


def test_own_strategy_reproduces_the_optimum(data):
    train, masks, sd = data
    assert len(train) >= 200
    pinned = PinnedProblem(train.config, train.obstacles.shape[1])
    labels = sd.labels(masks)
    for i in range(len(train)):
        scene = train.scene(i)
        sol = pinned.solve(sd.assignment(labels[i]), scene)
        assert sol.optimal, i
        assert abs(sol.cost - train.cost[i]) <= 1e-5 * max(1.0, train.cost[i]), (i, sol.cost, train.cost[i])
        assert verify(train.config, scene, sol.x, sol.u) == []


def test_other_strategies_are_infeasible_or_no_better(data):
    train, masks, sd = data
    pinned = PinnedProblem(train.config, train.obstacles.shape[1])
    labels = sd.labels(masks)
    rng = np.random.default_rng(0)
    outcomes = set()
    for i in range(len(train)):
        j = int(rng.integers(len(train)))
        sol = pinned.solve(sd.assignment(labels[j]), train.scene(i))
        outcomes.add(sol.status)
        if sol.optimal:
            assert sol.cost >= train.cost[i] * (1 - 1e-5) - 1e-7
            assert verify(train.config, train.scene(i), sol.x, sol.u) == []
        else:
            assert sol.status == "infeasible"
    assert outcomes == {"optimal", "infeasible"}


def test_impossible_strategy_is_infeasible(data):
    """Left of box 0 and right of it at once: the screen sees it, the compact rows see it
    without the screen, and the full big-M rows (an M not implied by the table) let Clarabel
    certify it quickly."""
    train, _, _ = data
    n_obs, scene = train.obstacles.shape[1], train.scene(0)
    y = np.ones((n_obs, train.config.n_steps, 4))
    y[0, 2, [0, 1]] = 0
    sol = PinnedProblem(train.config, n_obs).solve(y, scene)
    assert sol.status == "infeasible" and sol.info["screened"] == "position intervals"
    sol = PinnedProblem(train.config, n_obs, screen=False).solve(y, scene)
    assert sol.status == "infeasible" and sol.info["screened"] == "opposite faces enforced"
    pinned = PinnedProblem(train.config.replace(big_m=0.01), n_obs, screen=False)
    sol = pinned.solve(y, scene)
    assert not pinned.compact
    assert sol.status == "infeasible" and sol.info["iterations"] < 30


def test_screen_never_rejects_a_feasible_candidate(data):
    """Every candidate the screen rejects is infeasible for Clarabel; and it rejects most of the
    infeasible ones among strategies taken from other problems."""
    train, _, _ = data
    n_obs = train.obstacles.shape[1]
    screened, plain = PinnedProblem(train.config, n_obs), PinnedProblem(train.config, n_obs, screen=False)
    rng = np.random.default_rng(3)
    caught = infeasible = 0
    for i in range(40):
        scene = train.scene(i)
        screened.load(scene)
        plain.load(scene)
        for k in [i, *rng.choice(len(train), 5, replace=False)]:
            a, b = screened.solve(train.y[k]), plain.solve(train.y[k])
            assert a.status == b.status or (a.info.get("screened") and b.status == "error")
            if a.optimal:
                assert abs(a.cost - b.cost) <= 1e-9 * max(1.0, b.cost)
            infeasible += b.status == "infeasible"
            caught += "screened" in a.info
    assert infeasible >= 20 and caught >= infeasible // 2, (caught, infeasible)


def test_screen_batch_agrees_with_single_checks(data):
    """``rejects`` (many single-box strategies at once) gives what ``infeasible`` gives for
    each of them alone, on a mix that it accepts and rejects."""
    from coco_core.systems.free_flyer.pinned import PositionScreen

    train, _, _ = data
    n_obs, n_steps = train.obstacles.shape[1], train.config.n_steps
    screen, rng = PositionScreen(train.config), np.random.default_rng(5)
    verdicts = set()
    for i in range(10):
        scene = train.scene(i)
        screen.load(scene)
        k, j = rng.integers(len(train), size=30), rng.integers(n_obs, size=30)
        held = train.y[k, j] == 0
        batch = screen.rejects(scene.boxes[j], held)
        for m in range(30):
            one = np.zeros((n_obs, n_steps, 4), bool)
            one[j[m]] = held[m]
            assert batch[m] == screen.infeasible(one)
            verdicts.add(bool(batch[m]))
    assert verdicts == {True, False}


def test_pairwise_screen_is_the_combination_screen(data):
    """With intervals closed under travel, a combination fails the screen exactly when one of
    its strategies fails alone or two of them clash: ``conflicts`` decides what ``infeasible``
    decides, on problems' own strategies with one obstacle's step changed at random."""
    from coco_core.systems.free_flyer.pinned import PositionScreen

    train, _, _ = data
    screen, rng = PositionScreen(train.config), np.random.default_rng(6)
    verdicts = []
    for i in range(20):
        scene = train.scene(i)
        screen.load(scene)
        for _ in range(10):
            held = train.y[i] == 0
            for j in rng.choice(scene.n_obstacles, size=rng.integers(1, 3), replace=False):
                t = rng.integers(held.shape[1])
                held[j, t] = False
                held[j, t, rng.integers(4)] = True
            lo, hi = screen.closure(scene.boxes, held)
            pairwise = bool(screen.conflicts(lo, hi).any())
            assert pairwise == screen.infeasible(held)
            verdicts.append(pairwise)
    assert 0 < sum(verdicts) < len(verdicts)
