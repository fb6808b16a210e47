import numpy as np
import pytest

from coco_core.systems.free_flyer.render import box_coverage, render_queries, render_samples, render_scene

TABLE = (3.6576, 2.7432)
WHITE, BLUE, RED = np.ones(3), np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])


def reference_image(boxes: np.ndarray, query: int, table, shape) -> np.ndarray:
    """Slow, exact box filter: split each pixel at every box edge inside it and colour each
    sub-cell by its centre (red inside the queried box, else blue inside any box, else white)."""
    h, w = shape
    dx, dy = table[0] / w, table[1] / h
    img = np.zeros((3, h, w))
    for r in range(h):
        for c in range(w):
            x0, x1, y0, y1 = c * dx, (c + 1) * dx, r * dy, (r + 1) * dy
            xs = sorted({x0, x1, *(v for v in boxes[:, :2].ravel() if x0 < v < x1)})
            ys = sorted({y0, y1, *(v for v in boxes[:, 2:].ravel() if y0 < v < y1)})
            acc = np.zeros(3)
            for xa, xb in zip(xs[:-1], xs[1:]):
                for ya, yb in zip(ys[:-1], ys[1:]):
                    px, py = (xa + xb) / 2, (ya + yb) / 2
                    inside = (boxes[:, 0] < px) & (px < boxes[:, 1]) & (boxes[:, 2] < py) & (py < boxes[:, 3])
                    colour = RED if inside[query] else BLUE if inside.any() else WHITE
                    acc += (xb - xa) * (yb - ya) * colour
            img[:, r, c] = acc / (dx * dy)
    return img


def random_box(rng: np.random.Generator, table) -> np.ndarray:
    """Sizes from a hundredth of a pixel to a third of the table; some stick off the table."""
    size = np.exp(rng.uniform(np.log(0.002), np.log(1.2), size=2))
    lo = rng.uniform(-0.3, np.array(table) + 0.1)
    return np.array([lo[0], lo[0] + size[0], lo[1], lo[1] + size[1]])


def disjoint_boxes(rng: np.random.Generator, n: int, table) -> np.ndarray:
    boxes: list[np.ndarray] = []
    while len(boxes) < n:
        b = random_box(rng, table)
        if all(b[1] <= o[0] or o[1] <= b[0] or b[3] <= o[2] or o[3] <= b[2] for o in boxes):
            boxes.append(b)
    return np.array(boxes)


def clipped_area(b: np.ndarray, table) -> float:
    w = max(0.0, min(b[1], table[0]) - max(b[0], 0.0))
    h = max(0.0, min(b[3], table[1]) - max(b[2], 0.0))
    return w * h


@pytest.mark.parametrize("shape,seed", [((32, 32), 0), ((12, 20), 1), ((16, 16), 2)])
def test_matches_slow_reference_for_disjoint_boxes(shape, seed):
    rng = np.random.default_rng(seed)
    scenes = np.stack([disjoint_boxes(rng, 5, TABLE) for _ in range(3 if shape == (32, 32) else 4)])
    fast = render_queries(scenes, TABLE, shape)
    assert fast.shape == (len(scenes), 5, 3, *shape) and fast.dtype == np.float32
    for b, boxes in enumerate(scenes):
        for j in range(5) if shape != (32, 32) else (0, 3):
            np.testing.assert_allclose(fast[b, j], reference_image(boxes, j, TABLE, shape), atol=2e-6)


def test_tiny_box_is_visible_and_exact():
    boxes = np.array([[1.0, 1.001, 1.0, 1.0005], [2.0, 2.5, 0.5, 0.9]])
    img = render_scene(boxes, TABLE)
    pix = (TABLE[0] / 32) * (TABLE[1] / 32)
    red_share = 1.0 - img[0, 2]  # blue channel drops by exactly the red share
    assert red_share.max() > 0
    np.testing.assert_allclose(red_share.sum(), 0.001 * 0.0005 / pix, rtol=1e-2)  # float32 pixels
    rows, cols = box_coverage(boxes, TABLE)
    np.testing.assert_allclose(rows[0].sum() * cols[0].sum(), 0.001 * 0.0005 / pix, rtol=1e-5)
    np.testing.assert_allclose(img[0], reference_image(boxes, 0, TABLE, (32, 32)), atol=2e-6)


def test_coverage_sums_to_clipped_area_even_when_overlapping():
    rng = np.random.default_rng(3)
    boxes = np.stack([[random_box(rng, TABLE) for _ in range(7)] for _ in range(5)])
    for shape in [(32, 32), (9, 23)]:
        rows, cols = box_coverage(boxes, TABLE, shape)
        cover = rows[..., :, None] * cols[..., None, :]
        pix = (TABLE[0] / shape[1]) * (TABLE[1] / shape[0])
        want = np.array([[clipped_area(b, TABLE) / pix for b in scene] for scene in boxes])
        np.testing.assert_allclose(cover.sum(axis=(-1, -2)), want, rtol=1e-5, atol=1e-6)
        assert cover.max() <= 1.0 + 1e-6 and cover.min() >= 0.0


def test_overlapping_boxes_never_lose_colour():
    rng = np.random.default_rng(4)
    boxes = np.stack([random_box(rng, TABLE) for _ in range(6)])
    boxes[1] = boxes[0] + np.array([0.05, 0.05, 0.05, 0.05])  # force an overlap
    fast = render_queries(boxes[None], TABLE, (16, 16))[0]
    assert fast.min() >= 0.0 and fast.max() <= 1.0
    for j in (0, 1):
        ref = reference_image(boxes, j, TABLE, (16, 16))
        np.testing.assert_allclose(fast[j, 2], ref[2], atol=2e-6)  # the red box is exact
        assert np.all(fast[j, 1] <= ref[1] + 2e-6)  # white is never overstated


def test_layout_rows_from_y_columns_from_x():
    boxes = np.array(
        [[0.0, TABLE[0] / 4, 0.0, TABLE[1] / 8], [TABLE[0] / 2, TABLE[0], TABLE[1] / 2, TABLE[1]]]
    )
    img = render_scene(boxes, TABLE, 8)
    np.testing.assert_allclose(img[0, :, 0, :2], RED[:, None] * np.ones((1, 2)))  # row 0 = y near 0
    np.testing.assert_allclose(img[0, :, 7, 7], BLUE)
    np.testing.assert_allclose(img[1, :, 7, 7], RED)
    np.testing.assert_allclose(img[1, :, 0, 0], BLUE)
    np.testing.assert_allclose(img[0, :, 0, 7], WHITE)


def test_render_samples_equals_render_queries():
    rng = np.random.default_rng(5)
    scenes = np.stack([disjoint_boxes(rng, 8, TABLE) for _ in range(6)])
    query = rng.integers(0, 8, size=6)
    all_images = render_queries(scenes, TABLE)
    np.testing.assert_allclose(
        render_samples(scenes, query, TABLE), all_images[np.arange(6), query], atol=1e-6
    )


def test_rejects_bad_shapes():
    with pytest.raises(ValueError, match="shape"):
        render_queries(np.zeros((3, 4)), TABLE)
    with pytest.raises(ValueError, match="query"):
        render_samples(np.zeros((2, 3, 4)), np.zeros(3, int), TABLE)


def test_patches_are_the_query_images_reordered():
    """render_patches holds render_scene's pixels (blue = 1 - R, query = 1 - B, G = 1 - both),
    each where a 3-level 2x2 conv stack reads it."""
    from coco_core.systems.free_flyer.config import FreeFlyerConfig
    from coco_core.systems.free_flyer.render import render_patches, render_scene
    from coco_core.systems.free_flyer.sampler import sample_scene

    cfg = FreeFlyerConfig()
    for i in range(3):
        boxes = sample_scene(i, 5, cfg).boxes
        img = render_scene(boxes, cfg.pos_max, 32)  # (n, 3, 32, 32)
        p = render_patches(boxes, cfg.pos_max, 32).reshape(len(boxes), 4, 4, 2, 2, 2, 2, 2, 4)
        # (n, I, J, d3, e3, d2, e2, [blue, query], (d1, e1)) -> (n, channel, row, column)
        p = (
            p.reshape(*p.shape[:-1], 2, 2)
            .transpose(0, 7, 1, 3, 5, 8, 2, 4, 6, 9)
            .reshape(len(boxes), 2, 32, 32)
        )
        blue, query = p[:, 0], p[:, 1]
        np.testing.assert_allclose(img[:, 0], 1 - blue, atol=1e-6)
        np.testing.assert_allclose(img[:, 1], np.maximum(1 - blue - query, 0), atol=1e-6)
        np.testing.assert_allclose(img[:, 2], 1 - query, atol=1e-6)
        assert (1 - blue - query).min() >= -1e-6


def test_patches_equal_the_gathered_form():
    """render_patches (outer product, then one gather into patch order) gives bit for bit what
    gathering the row and column coverages first gave, on overlapping and partly off-table boxes."""
    from coco_core.systems.free_flyer.render import _patch_order, box_coverage, render_patches

    rng = np.random.default_rng(4)
    r_idx, c_idx = (a.reshape(-1, 4) for a in _patch_order(32, 32, 3))
    for n in (0, 1, 5, 9):
        lo = rng.uniform(-0.3, 3.0, size=(n, 2))
        side = rng.uniform(0.01, 1.5, size=(n, 2))
        boxes = np.stack([lo[:, 0], lo[:, 0] + side[:, 0], lo[:, 1], lo[:, 1] + side[:, 1]], axis=1)
        rows, cols = box_coverage(boxes[None], TABLE, 32)
        query = rows[0][:, r_idx] * cols[0][:, c_idx]
        blue = np.minimum(query.sum(axis=0) - query, 1.0 - query)
        np.maximum(blue, 0.0, out=blue)
        want = np.concatenate([blue, query], axis=2)
        got = render_patches(boxes, TABLE, 32)
        assert got.shape == want.shape and got.dtype == want.dtype and np.array_equal(got, want)
