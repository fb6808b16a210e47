"""Synthetic scene images for the CoCo CNN: exact, anti-aliased, vectorised box rasterisation.

An image covers the table ``[0, pos_max_x] x [0, pos_max_y]``. Column c spans
``x in [c dx, (c + 1) dx]`` and row r spans ``y in [r dy, (r + 1) dy]``: row 0 is the edge
y = 0, so the array is the table seen with the y axis pointing *down* (show it with
``imshow(..., origin="lower")``). Channels are RGB in [0, 1]: white background, every other box
blue, the queried box red, drawn last (on top).

Each pixel holds the exact area average of that colouring (a box filter), so a box never
shrinks or vanishes: a box smaller than a pixel still tints it, and the coverage of a box summed
over the image equals its area on the table divided by the pixel area. Axis-aligned boxes make
the coverage separable: the fraction of pixel (r, c) inside a box is the product of its 1-D
overlaps with row r and column c, clipped to the table by construction.

With per-pixel coverages ``a_q`` of the queried box and ``s`` of all boxes together, the blue
share is ``a_b = min(s - a_q, 1 - a_q)`` and the pixel is ``(1 - a_b, 1 - a_b - a_q, 1 - a_q)``.
That is exact whenever the boxes' interiors are pairwise disjoint, which the sampler guarantees.
For overlapping boxes the blue share of a pixel can be overstated where they overlap inside it
(never understated: no box shrinks); pixels fully inside a box are always exact.
"""

from __future__ import annotations

import numpy as np

from coco_core import native as _native

Size = int | tuple[int, int]


def image_shape(size: Size) -> tuple[int, int]:
    """(H, W) from an int (square) or an (H, W) pair."""
    h, w = (size, size) if isinstance(size, int) else size
    if h < 1 or w < 1:
        raise ValueError(f"image size must be positive, got {size!r}")
    return int(h), int(w)


_EDGES: dict = {}


def _edges(extent: float, n: int) -> np.ndarray:
    """The edges of n equal cells of [0, extent], built once per (extent, n)."""
    edges = _EDGES.get((extent, n))
    if edges is None:
        edges = _EDGES[extent, n] = np.linspace(0.0, extent, n + 1, dtype=np.float64)
        edges.setflags(write=False)
    return edges


def axis_coverage(lo: np.ndarray, hi: np.ndarray, extent: float, n: int) -> np.ndarray:
    """Fraction of each of n equal cells of [0, extent] inside [lo, hi]: shape (*lo.shape, n).

    Intervals partly or wholly off [0, extent] are clipped; an empty overlap gives 0.
    """
    edges = _edges(extent, n)
    lo = np.asarray(lo, np.float64)[..., None]
    hi = np.asarray(hi, np.float64)[..., None]
    overlap = np.minimum(hi, edges[1:]) - np.maximum(lo, edges[:-1])
    return (np.maximum(overlap, 0.0) * (n / extent)).astype(np.float32)


def box_coverage(boxes: np.ndarray, pos_max: tuple[float, float], size: Size = 32) -> tuple:
    """Separable per-box coverage: rows (..., n_obs, H) and columns (..., n_obs, W).

    The coverage of box k at pixel (r, c) is ``rows[..., k, r] * cols[..., k, c]``.
    """
    h, w = image_shape(size)
    b = np.asarray(boxes, np.float64)
    cols = axis_coverage(b[..., 0], b[..., 1], float(pos_max[0]), w)
    rows = axis_coverage(b[..., 2], b[..., 3], float(pos_max[1]), h)
    return rows, cols


def _compose(query: np.ndarray, total: np.ndarray) -> np.ndarray:
    """RGB (..., 3, H, W) from the queried box's coverage and the coverage of all boxes.

    The channel axis is the fastest in memory (a transposed view of (..., H, W, 3)): torch
    convolutions in ``channels_last`` format take it without a copy.
    """
    blue = np.minimum(total - query, 1.0 - query)
    np.maximum(blue, 0.0, out=blue)
    white = np.maximum(1.0 - blue - query, 0.0)
    return np.moveaxis(np.stack([1.0 - blue, white, 1.0 - query], axis=-1), -1, -3)


def render_queries(boxes: np.ndarray, pos_max: tuple[float, float], size: Size = 32) -> np.ndarray:
    """Every query image of every scene: (B, n_obs, 3, H, W) float32 from boxes (B, n_obs, 4).

    Image (b, j) shows scene b with obstacle j red. Boxes are ``[x_min, x_max, y_min, y_max]``.
    """
    boxes = np.asarray(boxes)
    if boxes.ndim != 3 or boxes.shape[-1] != 4:
        raise ValueError(f"boxes must have shape (B, n_obs, 4), got {boxes.shape}")
    rows, cols = box_coverage(boxes, pos_max, size)
    query = rows[..., :, None] * cols[..., None, :]  # (B, n_obs, H, W)
    total = query.sum(axis=1, keepdims=True)
    return _compose(query, total)


def render_samples(
    boxes: np.ndarray, query: np.ndarray, pos_max: tuple[float, float], size: Size = 32
) -> np.ndarray:
    """One image per sample: (B, 3, H, W) for scenes boxes (B, n_obs, 4), red box ``query[b]``.

    The training loop's batches are (problem, obstacle) pairs; this renders them without
    computing the other obstacles' images of the same scenes.
    """
    boxes = np.asarray(boxes)
    if boxes.ndim != 3 or boxes.shape[-1] != 4:
        raise ValueError(f"boxes must have shape (B, n_obs, 4), got {boxes.shape}")
    query = np.asarray(query, np.int64)
    if query.shape != boxes.shape[:1]:
        raise ValueError(f"query must have shape ({len(boxes)},), got {query.shape}")
    rows, cols = box_coverage(boxes, pos_max, size)
    total = np.matmul(rows.transpose(0, 2, 1), cols)  # (B, H, W): sum over boxes
    pick = np.arange(len(boxes))
    mine = rows[pick, query][:, :, None] * cols[pick, query][:, None, :]
    return _compose(mine, total)


def render_scene(boxes: np.ndarray, pos_max: tuple[float, float], size: Size = 32) -> np.ndarray:
    """The query images of one scene: (n_obs, 3, H, W), for the online hot path."""
    return render_queries(np.asarray(boxes)[None], pos_max, size)[0]


def _patch_order(h: int, w: int, levels: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column of every pixel in conv-patch order (see :func:`render_patches`)."""
    two = (2,) * (2 * levels)
    idx = np.indices((h >> levels, w >> levels, *two)).reshape(2 * levels + 2, -1)
    rows, cols = idx[0] << levels, idx[1] << levels
    for k in range(levels):  # level L first: weight 2^(L-1), down to level 1: weight 1
        rows = rows + (idx[2 + 2 * k] << (levels - 1 - k))
        cols = cols + (idx[3 + 2 * k] << (levels - 1 - k))
    return rows, cols


_ORDERS: dict = {}
_NATIVE: dict = {}  # (layout, table) -> native.PatchRenderer, or None: numpy


def _order(h: int, w: int, levels: int) -> np.ndarray:
    """Where each value of :func:`render_patches`' rows is read in [blue plane, query plane]."""
    key = (h, w, levels)
    if key not in _ORDERS:
        r_idx, c_idx = (a.reshape(-1, 4) for a in _patch_order(h, w, levels))
        flat = r_idx * w + c_idx  # (patch, 4): each patch's pixels in a row-major (H, W) image
        # read from [blue plane, query plane]: per patch 4 blue shares, then 4 coverages
        # int32: what the native path reads, and np.take takes it as well
        _ORDERS[key] = np.concatenate([flat, flat + h * w], axis=1).ravel().astype(np.int32)
    return _ORDERS[key]


_LAYOUTS: dict = {}


def patch_layout(pos_max: tuple[float, float], size: Size = 32, levels: int = 3) -> tuple:
    """What a compiled consumer needs to render :func:`render_patches`' pixels itself
    (coco_core/native/net.c): (edges_x, edges_y, order, w, h, scale_x, scale_y), ``order``
    where each value of a row is read in [blue plane, query plane], the arrays kept here for
    good (their addresses are passed on every call)."""
    h, w = image_shape(size)
    ext = (float(pos_max[0]), float(pos_max[1]))
    key = (h, w, levels, ext)
    out = _LAYOUTS.get(key)
    if out is None:
        if h % 2**levels or w % 2**levels:
            raise ValueError(f"image size {size!r} is not a multiple of 2^{levels}")
        ex, ey = _edges(ext[0], w), _edges(ext[1], h)
        out = _LAYOUTS[key] = (ex, ey, _order(h, w, levels), w, h, w / float(ex[-1]), h / float(ey[-1]))
    return out


def render_patches(
    boxes: np.ndarray, pos_max: tuple[float, float], size: Size = 32, levels: int = 3, native: bool = True
) -> np.ndarray:
    """One scene's query images as the two numbers their colours are made of, the blue share
    and the queried box's coverage: (n_obs, H * W / 4, 8) float32, pixels in the order a
    stack of ``levels`` 2x2 stride-2 convolutions reads them, (I, J, d_L, e_L, ..., d_1, e_1)
    with pixel row ``2^L I + 2^(L-1) d_L + ... + d_1`` (columns alike, with J and e), each
    first-layer patch as its 4 pixels' blue shares, then their 4 coverages. Every layer's patches are then
    contiguous rows, so each layer is one GEMM without transposes.

    The RGB pixel is ``(1 - blue, 1 - blue - query, 1 - query)`` (:func:`_compose`; its clip at
    0 never binds, since blue <= 1 - query): an affine map that a first layer absorbs.

    ``native``: use the compiled renderer (:mod:`coco_core.native`, the same numbers bit for
    bit) when it is available; False: always this numpy code, the reference.
    """
    h, w = image_shape(size)
    if h % 2**levels or w % 2**levels:
        raise ValueError(f"image size {size!r} is not a multiple of 2^{levels}")
    key = (h, w, levels)
    _order(h, w, levels)
    if native:
        b = np.asarray(boxes, np.float64)
        if b.ndim == 2 and b.shape[1] == 4:
            ext = (float(pos_max[0]), float(pos_max[1]))
            fast = _NATIVE.get((key, ext), False)
            if fast is False:
                ex, ey = _edges(ext[0], w), _edges(ext[1], h)
                fast = _NATIVE[key, ext] = _native.patch_renderer(ex, ey, _ORDERS[key])
            if fast is not None:
                return fast(b).reshape(len(b), h * w // 4, 8)
    rows, cols = box_coverage(np.asarray(boxes)[None], pos_max, size)
    n = rows.shape[1]
    # both planes in image order (one outer product), then one gather into patch order: the
    # same products and sums as gathering rows and columns first
    planes = np.empty((n, 2, h, w), np.float32)
    query = np.multiply(rows[0][:, :, None], cols[0][:, None, :], out=planes[:, 1])
    blue = np.minimum(query.sum(axis=0) - query, 1.0 - query, out=planes[:, 0])
    np.maximum(blue, 0.0, out=blue)
    # np.take: the result in C order (fancy indexing on the last axis is slower here)
    return np.take(planes.reshape(n, 2 * h * w), _ORDERS[key], axis=1).reshape(n, h * w // 4, 8)
