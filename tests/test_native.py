"""The compiled pieces against their numpy references: the renderer's float32 numbers bit for
bit, the position screen's verdicts and clash tables exactly."""

import os

import numpy as np
import pytest

from coco_core import native
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.pinned import PositionScreen
from coco_core.systems.free_flyer.render import render_patches
from tests.test_pinned import _random_scene

# with a compiler the library must build (a broken source fails these tests, not skips them)
needs_native = pytest.mark.skipif(
    native.compiler() is None or os.environ.get("COCO_NATIVE", "1") == "0",
    reason="no C compiler, or COCO_NATIVE=0: numpy path only",
)


def _scenes(rng):
    yield np.zeros((0, 4))
    yield np.array([[0.0, 10.0, 0.0, 10.0]])  # the whole table
    yield np.array([[-5.0, 20.0, 3.0, 3.0]])  # off the table on both sides, zero height
    yield np.array([[1.0, 1.0001, 2.0, 2.00003], [1.0, 1.0001, 2.0, 2.00003]])  # tiny, coincident
    for n in (1, 3, 8, 12, 40):
        for _ in range(20):
            lo = rng.uniform(-1.0, 10.0, size=(n, 2))
            size = rng.exponential(1.5, size=(n, 2))
            yield np.column_stack([lo[:, 0], lo[:, 0] + size[:, 0], lo[:, 1], lo[:, 1] + size[:, 1]])


@needs_native
@pytest.mark.parametrize("size,pos_max", [(32, (10.0, 10.0)), ((16, 24), (7.5, 4.2))])
def test_native_render_equals_numpy(size, pos_max):
    rng = np.random.default_rng(0)
    for boxes in _scenes(rng):
        ref = render_patches(boxes, pos_max, size, native=False)
        got = render_patches(boxes, pos_max, size)
        assert got.dtype == ref.dtype == np.float32 and got.shape == ref.shape
        np.testing.assert_array_equal(got, ref)


def test_build_is_idempotent_and_falls_back(monkeypatch):
    """Building twice gives the same library; without a compiler and without a built library,
    build() says so (the renderer then takes the numpy path)."""
    if native.compiler() is not None:
        assert native.build() == native.build()
    monkeypatch.setattr(native, "compiler", lambda: None)
    monkeypatch.setattr(native, "_name", lambda: "render-missing-for-test.so")
    with pytest.raises(RuntimeError, match="no C compiler"):
        native.build()


@needs_native
@pytest.mark.parametrize("collision", ["knots", "path"])
def test_native_screen_equals_numpy(collision):
    """Single-box verdicts and the pairwise clash table, compiled and numpy, on random
    dictionaries and scenes (both verdicts met, clashes within and across obstacles)."""
    cfg = FreeFlyerConfig(n_steps=5, n_obstacles=4, collision=collision)
    screen, rng = PositionScreen(cfg), np.random.default_rng(3)
    held = rng.random((60, cfg.n_steps, 4)) < rng.uniform(0.1, 0.6, size=(60, 1, 1))
    fast, slow = screen.class_masks(held), screen.class_masks(held, use_native=False)
    assert fast.native is not None and slow.native is None
    seen = set()
    for _ in range(40):
        scene = _random_scene(rng, cfg, 4)
        screen.load(scene)
        rows, cls = rng.integers(4, size=50), rng.integers(60, size=50)
        want = screen.rejects_classes(scene.boxes, slow, rows, cls)
        assert np.array_equal(screen.rejects_classes(scene.boxes, fast, rows, cls), want)
        k = int(rng.integers(1, 7))
        order = rng.integers(60, size=(4, k))
        clash, alone = screen.clash_classes(scene.boxes, fast, order)
        ref_clash, ref_alone = screen.clash_classes(scene.boxes, slow, order)
        assert clash.shape == (4, k, 4, k) and alone.shape == (4, k)
        np.testing.assert_array_equal(clash, ref_clash)
        np.testing.assert_array_equal(alone, ref_alone)
        across = clash.transpose(0, 2, 1, 3)[~np.eye(4, dtype=bool)]  # (pairs, k, k)
        seen |= {("alone", v) for v in want.tolist() + alone.ravel().tolist()}
        seen |= {("pair", v) for v in np.unique(across).tolist()}
    assert seen == {(what, v) for what in ("alone", "pair") for v in (True, False)}


@needs_native
@pytest.mark.parametrize("collision", ["knots", "path"])
def test_native_screen_propagates_nan_as_numpy(collision):
    """Non-finite boxes (which Scene refuses) still get numpy's verdicts: NaN propagates."""
    cfg = FreeFlyerConfig(n_steps=3, n_obstacles=2, collision=collision)
    screen, rng = PositionScreen(cfg), np.random.default_rng(4)
    held = rng.random((20, 3, 4)) < 0.5
    fast, slow = screen.class_masks(held), screen.class_masks(held, use_native=False)
    screen.load(_random_scene(rng, cfg, 2))
    boxes = np.array([[np.nan, 3.0, 0.0, 1.0], [1.0, 2.0, np.inf, -np.inf]])
    rows, cls = np.repeat([0, 1], 20), np.tile(np.arange(20), 2)
    want = screen.rejects_classes(boxes, slow, rows, cls)
    np.testing.assert_array_equal(screen.rejects_classes(boxes, fast, rows, cls), want)
    order = np.arange(8).reshape(2, 4)
    for got, ref in zip(screen.clash_classes(boxes, fast, order), screen.clash_classes(boxes, slow, order)):
        np.testing.assert_array_equal(got, ref)


@needs_native
def test_native_screen_refuses_bad_indices():
    cfg = FreeFlyerConfig(n_steps=5, n_obstacles=2)
    screen = PositionScreen(cfg)
    masks = screen.class_masks(np.zeros((3, 5, 4), bool))
    scene = _random_scene(np.random.default_rng(0), cfg, 2)
    screen.load(scene)
    with pytest.raises(IndexError, match="out of range"):
        screen.rejects_classes(scene.boxes, masks, np.array([0, 2]), np.array([0, 1]))
    with pytest.raises(IndexError, match="out of range"):
        screen.clash_classes(scene.boxes, masks, np.array([[0, 3], [1, 2]]))


@needs_native
@pytest.mark.parametrize(
    "collision,terminal,big_m",
    [("knots", "free", 100.0), ("path", "rest", 100.0), ("path", "free", "tight"), ("knots", "rest", 0.3)],
)
def test_native_pinned_prepare_equals_numpy(collision, terminal, big_m):
    """The compiled scene load and steps before the condensed solve against the numpy ones:
    the same loaded problem (face table, compact flag, free response, linear cost, constant,
    bounds, the screen's reach and boxes) bit for bit; the same verdicts (screened and why,
    infeasible, optimal) and the same optima, bit for bit, on random scenes and pins, screened
    and unscreened, with every verdict met."""
    from coco_core.systems.free_flyer.pinned import PinnedProblem

    cfg = FreeFlyerConfig(n_steps=4, n_obstacles=3, collision=collision, terminal=terminal, big_m=big_m)
    fast, slow = PinnedProblem(cfg, 3), PinnedProblem(cfg, 3, native_prepare=False)
    assert fast._prepare is not None and slow._prepare is None
    assert fast._load_native is not None and slow._load_native is None
    rng = np.random.default_rng(6)
    seen = set()
    for trial in range(400):
        scene = _random_scene(rng, cfg, 3)
        fast.load(scene), slow.load(scene)
        assert fast.compact == slow.compact and fast._cond.const == slow._cond.const
        for get in (
            lambda p: p._h,
            lambda p: p._m,
            lambda p: p._cond.f,
            lambda p: p._cond.f_pos,
            lambda p: p._cond.g,
            lambda p: p._cond.b,
            lambda p: p.screen.hi,
            lambda p: p.screen.lo,
            lambda p: p.screen.boxes,
            lambda p: p.screen.x0,
        ):
            got, want = get(fast), get(slow)
            assert got.shape == want.shape and got.tobytes() == np.ascontiguousarray(want).tobytes()
        b, p = scene.boxes, scene.x0[:2]
        ok = np.stack([p[0] <= b[:, 0], p[0] >= b[:, 1], p[1] <= b[:, 2], p[1] >= b[:, 3]], axis=1)
        for _ in range(4):
            y = (rng.random((3, cfg.n_steps, 4)) < rng.uniform(0.5, 0.95)).astype(float)
            if trial % 2 and ok.any(axis=1).all():  # one face per (box, step) the start satisfies
                y[:] = 1.0
                for j in range(3):
                    y[j, :, rng.choice(np.flatnonzero(ok[j]))] = 0.0
            screened = bool(rng.random() < 0.3)
            a, b = fast.solve(y, None, screened), slow.solve(y, None, screened)
            assert (a.status, a.info.get("screened")) == (b.status, b.info.get("screened"))
            if a.optimal:
                assert a.cost == b.cost and np.array_equal(a.x, b.x) and np.array_equal(a.u, b.u)
            seen.add(a.info.get("screened", a.status))
    want = {"infeasible", "position intervals"} | ({"optimal"} if big_m != 0.3 else set())  # M = 0.3 binds
    want |= {"the start breaks a face enforced on segment 0"} if collision == "path" else set()
    want |= {"opposite faces enforced"} if fast.compact else set()
    assert want <= seen, seen
