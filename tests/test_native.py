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


# ---- the CNN's fused engine (net.c) against its numpy twin


def _untrained_cnn(n_cls: int, channels: int = 16, seed: int = 1):
    """An untrained CocoCNN with n_cls random strategy classes (head widths not a multiple of
    8 among them; conv widths other than 16 take net.c's generic loop)."""
    from coco_core.systems.free_flyer.predictors import CocoCNN
    from coco_core.systems.free_flyer.strategies import StrategyDictionary

    cfg = FreeFlyerConfig()
    model = CocoCNN(cfg, seed=seed, channels=channels)
    pins = np.random.default_rng(seed).integers(0, 2, (n_cls, cfg.n_steps, 4)).astype(np.int8)
    model.dictionary = StrategyDictionary(cfg.n_steps, np.arange(n_cls), pins, np.ones(n_cls, np.int64))
    model.n_obstacles = cfg.n_obstacles
    model.net = model._build()
    return model


def _bits(a: np.ndarray) -> np.ndarray:
    """The float32 values' bit patterns (NaNs as one pattern: their payload is the CPU's)."""
    a = np.ascontiguousarray(a, np.float32)
    return np.where(np.isnan(a), np.float32(np.nan), a).view(np.uint32)


def _twin_log_probs(mirror, pixels, extra):
    return mirror.fused_log_probs(pixels, extra, native=False)


@needs_native
@pytest.mark.parametrize("n_cls,channels", [(7, 16), (399, 16), (20, 12)])
def test_fused_engine_native_equals_its_numpy_twin_bit_for_bit(n_cls, channels):
    """Untrained CNNs (7, 399, 20 classes; 16 and 12 channels), 1 to 11 obstacles (a row
    block of 8 and a remainder): the compiled logits are the twin's bit for bit, and so are
    the log-probabilities with the pixels rendered inside the pass (the online path); close
    to the numpy engine's (OpenBLAS sums in another order); a fresh array every call."""
    from coco_core.systems.free_flyer.sampler import sample_scene

    model = _untrained_cnn(n_cls, channels)
    numpy_mirror = model.mirror()
    model.engine = "fused"
    mirror = model.mirror()
    assert mirror.engine == "fused" and numpy_mirror.engine == "numpy" and numpy_mirror.packed is None
    assert mirror._compiled("net_forward") is not None and mirror._compiled("net_forward_scene") is not None
    kept = []
    for i, n_obs in enumerate((1, 8, 11, 3)):
        scene = sample_scene(i, 4, model.config, n_obstacles=n_obs)
        pixels, extra = model._patch_inputs(scene.x0, scene.boxes)
        logits = mirror.fused_logits(pixels, extra)
        assert logits.shape == (n_obs, n_cls) and logits.dtype == np.float32
        np.testing.assert_array_equal(_bits(logits), _bits(mirror.fused_logits(pixels, extra, native=False)))
        got = model.obstacle_log_probs(scene)
        np.testing.assert_array_equal(_bits(got), _bits(_twin_log_probs(mirror, pixels, extra)))
        np.testing.assert_array_equal(_bits(mirror.patches(pixels, extra)), _bits(got))
        np.testing.assert_allclose(got, numpy_mirror.patches(pixels, extra), rtol=0, atol=1e-4)
        kept.append((got, got.copy()))
    for got, copy in kept:  # no result shares the work buffers
        np.testing.assert_array_equal(got, copy)


def _committed_cnns() -> list:
    from tests.test_committed_models import ROOT, committed_files

    return [p.relative_to(ROOT) for p in committed_files() if p.suffix == ".pt" and p.name == "coco.pt"]


@needs_native
@pytest.mark.parametrize("path", _committed_cnns(), ids=str)
def test_fused_engine_native_equals_its_twin_on_every_committed_cnn(path):
    """Every committed coco CNN (the goal-aware models/path-goal among them), on scenes of its
    obstacle count and of 12: native and twin bit for bit, on render_patches' output and with
    the scene rendered inside the pass; near the numpy engine's numbers, which the fused
    engine leaves as they are."""
    from coco_core.learn.checkpoint import load_predictor
    from coco_core.systems.free_flyer.sampler import sample_scene
    from tests.test_committed_models import ROOT

    model = load_predictor(ROOT / path)
    assert model.renders_patches and model.engine == "numpy"
    scenes = [
        sample_scene(i, 2027, model.config, n_obstacles=n)
        for i, n in enumerate((model.config.n_obstacles, 12))
    ]
    default = [model.obstacle_log_probs(s) for s in scenes]
    model.engine = "fused"
    mirror = model.mirror()
    for scene, ref in zip(scenes, default):
        pixels, extra = model._patch_inputs(scene.x0, scene.boxes, scene.xg)
        assert extra.shape[1] == (10 if model.takes_goal else 8)
        native_logits = mirror.fused_logits(pixels, extra)
        np.testing.assert_array_equal(
            _bits(native_logits), _bits(mirror.fused_logits(pixels, extra, native=False))
        )
        got = model.obstacle_log_probs(scene)
        np.testing.assert_array_equal(_bits(got), _bits(_twin_log_probs(mirror, pixels, extra)))
        assert np.isfinite(got).all()
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-3)
    model.engine = "numpy"  # back: the default engine's numbers, bit for bit
    for scene, ref in zip(scenes, default):
        np.testing.assert_array_equal(_bits(model.obstacle_log_probs(scene)), _bits(ref))


@needs_native
@pytest.mark.parametrize("where", ["conv", "head", "last"])
def test_fused_engine_keeps_nan_weights_nan_as_numpy_does(where):
    """A NaN weight in a conv layer, a hidden head layer or the output layer: the ReLU keeps
    the NaN (as np.maximum does), so native, twin and the numpy engine all give NaN
    log-probabilities, which the online solver reports (tests/test_faults.py); native and twin
    at the same places."""
    import torch
    from torch import nn

    from coco_core.systems.free_flyer.sampler import sample_scene

    model = _untrained_cnn(7)
    convs = [m for m in model.net.modules() if isinstance(m, nn.Conv2d)]
    linears = [m for m in model.net.modules() if isinstance(m, nn.Linear)]
    layer = {"conv": convs[1], "head": linears[1], "last": linears[-1]}[where]
    with torch.no_grad():
        layer.weight[(1,) + (0,) * (layer.weight.ndim - 1)] = float("nan")
    model.refresh_mirror()
    scene = sample_scene(0, 4, model.config, n_obstacles=5)
    pixels, extra = model._patch_inputs(scene.x0, scene.boxes)
    default = model.obstacle_log_probs(scene)
    model.engine = "fused"
    mirror = model.mirror()
    native_logits = mirror.fused_logits(pixels, extra)
    twin_logits = mirror.fused_logits(pixels, extra, native=False)
    assert np.isnan(native_logits).any()
    np.testing.assert_array_equal(_bits(native_logits), _bits(twin_logits))
    got = model.obstacle_log_probs(scene)
    assert np.isnan(got).all() and np.isnan(default).all()


def test_without_the_library_the_fused_engine_is_its_twin(monkeypatch):
    """No native library (COCO_NATIVE=0, no compiler): the fused engine runs its numpy twin,
    rendering first; the same numbers as the compiled pass, where there is one."""
    from coco_core.systems.free_flyer.sampler import sample_scene

    model = _untrained_cnn(7)
    model.engine = "fused"
    scenes = [sample_scene(i, 4, model.config, n_obstacles=n) for i, n in enumerate((3, 9))]
    compiled = [model.obstacle_log_probs(s) for s in scenes]
    monkeypatch.setattr(native, "net_forward", lambda: None)
    monkeypatch.setattr(native, "net_forward_scene", lambda: None)
    model.refresh_mirror()
    mirror = model.mirror()
    assert mirror._compiled("net_forward") is None and mirror._compiled("net_forward_scene") is None
    for scene, want in zip(scenes, compiled):
        pixels, extra = model._patch_inputs(scene.x0, scene.boxes)
        got = model.obstacle_log_probs(scene)
        np.testing.assert_array_equal(_bits(got), _bits(_twin_log_probs(mirror, pixels, extra)))
        np.testing.assert_array_equal(_bits(got), _bits(want))


def test_the_fused_log_softmax_is_accurate():
    """The fused engine's own exp and log (float32 polynomials, as net.c computes them)
    against float64: exp within 4 float32 ulps over (-87, 0], log within 2e-7 + 1 ulp, the
    log-softmax within 2e-6 of the float64 one; terms at or below -87 count 0, as in the
    default engine; a row with a NaN or an infinity is all NaN."""
    from coco_core.learn.numpy_engine import _ordered_exp, _ordered_log, ordered_log_softmax

    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-87, 0, 100_000), [-86.999, -1e-30, 0.0, -0.5, -0.75]]).astype(np.float32)
    want = np.exp(x.astype(np.float64))
    assert np.all(np.abs(_ordered_exp(x) - want) <= 4 * np.spacing(want.astype(np.float32)))
    assert _ordered_exp(np.float32([0.0]))[0] == 1.0
    s = np.concatenate([[1.0, 2.0, np.sqrt(2)], rng.uniform(1, 5000, 100_000)]).astype(np.float32)
    want = np.log(s.astype(np.float64))
    assert np.all(np.abs(_ordered_log(s) - want) <= 2e-7 + np.spacing(want.astype(np.float32)))
    h = (rng.standard_normal((64, 399)) * rng.uniform(0.1, 40, (64, 1))).astype(np.float32)
    h[0, :5] = [10.0, 10.0 - 87.0, 10.0 - 87.5, -1e30, 0.0]
    h64 = h.astype(np.float64) - h.max(axis=1, keepdims=True)
    keep = h64 > -87.0
    ref = h64 - np.log(np.where(keep, np.exp(h64), 0.0).sum(axis=1, keepdims=True))
    got = ordered_log_softmax(h)
    assert got.dtype == np.float32 and np.abs(got - ref).max() <= 2e-6 * np.maximum(1.0, np.abs(ref)).max()
    h[3, 7], h[5, 0] = np.nan, np.inf
    got = ordered_log_softmax(h)
    assert np.isnan(got[[3, 5]]).all() and np.isfinite(np.delete(got, [3, 5], axis=0)).all()


def test_the_library_cannot_contract_or_reorder_float_operations():
    """net.c and its numpy twin agree bit for bit only if the compiler keeps every float32
    product and sum as written: no FMA contraction, no fast-math reassociation."""
    assert "-ffp-contract=off" in native.FLAGS and "-fno-fast-math" in native.FLAGS
    assert not any("fast-math" in f and f != "-fno-fast-math" for f in native.FLAGS)
    assert not any(f.startswith("-Ofast") for f in native.FLAGS)


def test_the_engine_is_opt_in_and_checked():
    """numpy by default (no packed weights); an unknown engine, or the fused one for a net
    without the CNN's patches, is refused saying what to use."""
    from coco_core.learn.numpy_engine import ENGINES, NumpyMirror
    from coco_core.systems.free_flyer.predictors import FixedSizeCoco, set_engine

    assert ENGINES[0] == "numpy"
    model = _untrained_cnn(7)
    assert model.engine == "numpy" and model.mirror().engine == "numpy" and model.mirror().packed is None
    with pytest.raises(ValueError, match="engine must be one of numpy, fused"):
        model.engine = "fast"
    assert set_engine(model, "fused") is model and model.mirror().packed is not None
    fixed = FixedSizeCoco(model.config)
    fixed.dictionary, fixed.n_obstacles = model.dictionary, model.n_obstacles
    fixed.net = fixed._build()
    with pytest.raises(ValueError, match="the fused engine runs the coco CNN only"):
        fixed.engine = "fused"
    with pytest.raises(ValueError, match="use engine='numpy'"):
        NumpyMirror(fixed.net, engine="fused")
    assert set_engine(fixed, "numpy") is fixed
    with pytest.raises(ValueError, match="coco CNN only"):
        set_engine(object(), "fused")
