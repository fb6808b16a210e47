"""The compiled renderer against the numpy reference: the same float32 numbers, bit for bit."""

import numpy as np
import pytest

from coco_core import native
from coco_core.systems.free_flyer.render import render_patches

needs_native = pytest.mark.skipif(native.library() is None, reason="no C compiler: numpy path only")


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
