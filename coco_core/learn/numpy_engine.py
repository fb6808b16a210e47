"""The numpy inference engine: trained torch nets copied into numpy for the online hot path.

For one problem, a few numpy matmuls beat torch's per-op dispatch several times over. Two
forms share one ReLU layer stack (:func:`relu_stack`) and one copy of torch's linear layers
(:func:`linear_arrays`), float64: :class:`Mlp`, the generic rankers' network on standardised
features, saved in their ``.npz`` files; and :class:`NumpyMirror`, the free-flyer's per-obstacle
nets (convolutions, then the MLP, then log-softmax). The copy is exact up to float rounding
(the tests compare it with torch). torch is imported only to copy a net.

The free-flyer CNN's forward pass has two engines (:data:`ENGINES`): ``numpy``, the default and
the one every published number comes from (each layer one OpenBLAS GEMM, numpy's exp and log),
and the opt-in ``fused`` (``coco_core/native/net.c``: the convolutions fused per output patch,
the weights packed once in one buffer, the scene rendered inside the pass, the log-softmax in
the same call, no allocation per call but the result), whose sums run in a fixed order of its
own and whose exp and log are float32 polynomials; its numpy twin
(:meth:`NumpyMirror.fused_log_probs` with ``native=False``) does the same float32 operations in
the same order, so where the library is not built the fused engine gives the same numbers,
only slower. The two engines' numbers differ in the last bits.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from torch import nn


#: the forward-pass engines of :class:`NumpyMirror` (the default first)
ENGINES = ("numpy", "fused")


def check_engine(engine: str) -> str:
    """``engine`` if it is one of :data:`ENGINES`; else a ValueError naming them."""
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    return engine


def linear_arrays(modules: Iterable[nn.Module]) -> list[tuple[np.ndarray, np.ndarray]]:
    """(W (in, out), b) as float64 of every ``nn.Linear`` among ``modules``, in order."""
    import torch
    from torch import nn

    with torch.no_grad():
        return [
            (m.weight.T.double().numpy().copy(), m.bias.double().numpy())
            for m in modules
            if isinstance(m, nn.Linear)
        ]


def relu_stack(h: np.ndarray, layers: Iterable[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """``h @ W + b`` per layer, ReLU between layers (none after the last)."""
    layers = list(layers)
    for i, (w, b) in enumerate(layers):
        h = h @ w + b
        if i + 1 < len(layers):
            np.maximum(h, 0.0, out=h)
    return h


@dataclass
class Mlp:
    """ReLU network weights: ``W[i]`` (in, out), ``b[i]``; inputs standardised by mean/std."""

    W: list[np.ndarray]
    b: list[np.ndarray]
    mean: np.ndarray
    std: np.ndarray

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return relu_stack((np.asarray(x, float) - self.mean) / self.std, zip(self.W, self.b))

    @classmethod
    def from_torch(cls, net: nn.Module, mean: np.ndarray, std: np.ndarray) -> Mlp:
        """A trained torch MLP (its linear layers in module order) on inputs standardised so."""
        layers = linear_arrays(net.modules())
        return cls([w for w, _ in layers], [b for _, b in layers], mean, std)

    def arrays(self, prefix: str = "") -> dict[str, np.ndarray]:
        out = {f"{prefix}mean": self.mean, f"{prefix}std": self.std}
        for i, (W, b) in enumerate(zip(self.W, self.b)):
            out[f"{prefix}W{i}"], out[f"{prefix}b{i}"] = W, b
        return out

    @classmethod
    def from_arrays(cls, a, prefix: str = "") -> Mlp:
        n = sum(1 for k in a if k.startswith(f"{prefix}W"))
        return cls(
            [a[f"{prefix}W{i}"] for i in range(n)],
            [a[f"{prefix}b{i}"] for i in range(n)],
            a[f"{prefix}mean"],
            a[f"{prefix}std"],
        )


class MirroredNet(Protocol):
    """A net :class:`NumpyMirror` can copy: it names its layers in order, and may say how many
    extra inputs its head reads after the conv features (``n_extra``; else they are inferred)."""

    def mirror_layers(self) -> tuple[Iterable[nn.Module], Iterable[nn.Module]]:
        """(its 2x2 stride-2 convolutions, none for a plain MLP; the ReLU MLP after them, whose
        first layer reads the flattened conv features and then the extra inputs)."""
        ...


def _f32(text: str) -> np.float32:
    """A float32 constant written exactly, in C's hex-float notation (as net.c writes it)."""
    return np.float32(float.fromhex(text))


# net.c's constants of its exp and log (each exactly a float32)
_LOG2E, _LN2_HI, _LN2_LO = _f32("0x1.715476p+0"), _f32("0x1.62e4p-1"), _f32("0x1.7f7d1cp-20")
_EXP = [_f32(h) for h in ("0x1.a01a02p-13", "0x1.6c16c2p-10", "0x1.111112p-7", "0x1.555556p-5")]
_EXP += [_f32(h) for h in ("0x1.555556p-3", "0x1p-1", "0x1p0", "0x1p0")]
_LOG = [_f32(h) for h in ("0x1.745d18p-3", "0x1.c71c72p-3", "0x1.24924ap-2", "0x1.99999ap-2")]
_LOG += [_f32(h) for h in ("0x1.555556p-1", "0x1p1")]
_SQRT_HALF, _FLOOR, _ONE = _f32("0x1.6a09e6p-1"), np.float32(-87.0), np.float32(1.0)


def _ordered_exp(x: np.ndarray) -> np.ndarray:
    """net.c's exp_ordered on float32 -87 < x <= 0: x = k ln2 + r, e^r by Horner to r^7,
    times 2^k built from its bits; every operation a float32 one, rounded as in C."""
    kf = np.rint(x * _LOG2E)
    r = (x - kf * _LN2_HI) - kf * _LN2_LO
    p = np.full_like(x, _EXP[0])
    for c in _EXP[1:]:
        p = p * r + c
    return p * ((kf.astype(np.int32) + 127) << 23).view(np.float32)


def _ordered_log(s: np.ndarray) -> np.ndarray:
    """net.c's log_ordered on finite float32 s >= 1: s = m 2^e, m in [sqrt(1/2), sqrt(2)),
    log m = 2 atanh((m - 1) / (m + 1)) by Horner in its square to the 11th power."""
    m, e = np.frexp(s)
    small = m < _SQRT_HALF
    m = np.where(small, m + m, m)
    ef = (e - small).astype(np.float32)
    f = (m - _ONE) / (m + _ONE)
    u = f * f
    q = np.full_like(f, _LOG[0])
    for c in _LOG[1:]:
        q = q * u + c
    return ef * _LN2_HI + (ef * _LN2_LO + f * q)


def ordered_log_softmax(h: np.ndarray) -> np.ndarray:
    """net.c's log-softmax of float32 logits (n, C), a new array: minus the row's max, minus
    the log of the sum, in column order, of the exps of the shifted values above -87 (the
    others count 0); a row with a NaN or an infinity all NaN."""
    bad = ~np.isfinite(h).all(axis=1)
    with np.errstate(invalid="ignore"):  # inf - inf in a bad row: NaN, as wanted
        x = h - h.max(axis=1, keepdims=True)
    keep = x > _FLOOR
    e = np.where(keep, _ordered_exp(np.where(keep, x, _FLOOR)), np.float32(0.0))
    s = np.zeros(len(x), np.float32)
    for c in range(x.shape[1]):
        s += e[:, c]
    out = x - _ordered_log(np.where(bad, _ONE, s))[:, None]
    out[bad] = np.nan
    return out


def ordered_dense(x: np.ndarray, w: np.ndarray, b: np.ndarray, relu: bool) -> np.ndarray:
    """``x @ w + b`` (float32), summed as ``coco_core/native/net.c`` sums it: per output, 0,
    plus ``x[:, k] * w[k]`` for k ascending (each product and sum rounded to float32), then
    plus the bias; then, with ``relu``, v < 0 set to 0 (a NaN stays NaN). Elementwise numpy
    operations only, so no library reorders or fuses them."""
    acc = np.zeros((len(x), w.shape[1]), np.float32)
    prod = np.empty_like(acc)
    for k in range(w.shape[0]):
        np.multiply(x[:, k, None], w[k], out=prod)
        acc += prod
    acc += b
    if relu:
        acc[acc < 0.0] = 0.0
    return acc


class NumpyMirror:
    """A trained per-obstacle net as numpy: conv layers with kernel = stride as patch matmuls,
    then the ReLU MLP, then log-softmax. Mirrors the free-flyer's ``_CocoNet`` and ``_MlpNet``
    (:mod:`coco_core.systems.free_flyer.predictors`) exactly (tests compare it with torch).
    ``engine`` (:data:`ENGINES`) picks how :meth:`patches` runs the fused CNN: ``numpy`` (the
    default) or ``fused`` (float32 only)."""

    def __init__(self, net: MirroredNet, dtype=np.float32, engine: str = "numpy"):
        import torch
        from torch import nn

        with torch.no_grad():
            conv_stack, head = net.mirror_layers()
            convs = [m for m in conv_stack if isinstance(m, nn.Conv2d)]
            for m in convs:
                if m.kernel_size != m.stride or m.padding != (0, 0) or m.kernel_size != (2, 2):
                    raise ValueError("NumpyMirror handles 2x2 stride-2 convolutions without padding only")
            # float64 on purpose: weight decay leaves float32 subnormals in the weights, and
            # float32 matmuls over subnormals run far slower; in float64 they are normal numbers.
            self.convs = [
                (
                    m.weight.permute(2, 3, 1, 0).reshape(-1, m.out_channels).double().numpy(),
                    m.bias.double().numpy(),
                )
                for m in convs
            ]
            self.linears = linear_arrays(head)
        self.n_extra = getattr(net, "n_extra", None)
        self.fused = self._fuse(dtype) if len(self.convs) and self.convs[0][0].shape[0] == 12 else None
        self.engine = check_engine(engine)
        #: the fused engine's float32 weights in one buffer, in the order net.c reads them,
        #: with its layer widths (:meth:`_pack`); None under the numpy engine
        self.packed = None
        if engine == "fused":
            if self.fused is None or np.dtype(dtype) != np.float32:
                raise ValueError(
                    "the fused engine runs float32 CNNs of 2x2 stride-2 convolutions on the rendered "
                    "patches only; use engine='numpy' for this net"
                )
            self.packed = self._pack()
        self._scratch = threading.local()  # patches' buffers, per thread

    def _fuse(self, dtype) -> list:
        """Weights for :meth:`patches`: the first layer takes (blue, query) instead of RGB, and
        the head's first layer reads the conv features in (row, column, channel) order.
        float32 weights have their subnormals flushed to zero (they would slow every matmul)."""

        def cast(a):
            a = np.asarray(a, dtype)
            a[np.abs(a) < np.finfo(dtype).tiny] = 0.0
            return a

        w1, b1 = self.convs[0]
        w1 = w1.reshape(2, 2, 3, -1)  # (dy, dx, RGB, out); RGB = (1 - blue, 1 - blue - q, 1 - q)
        blue, query = -(w1[:, :, 0] + w1[:, :, 1]).reshape(4, -1), -(w1[:, :, 1] + w1[:, :, 2]).reshape(4, -1)
        first = (cast(np.vstack([blue, query])), cast(b1 + w1.sum(axis=(0, 1, 2))))
        layers = [(cast(w), cast(b)) for w, b in self.convs[1:]]
        w0, b0 = self.linears[0]
        c = self.convs[-1][0].shape[1]
        n_conv = w0.shape[0] - (self._n_extra(w0, c) if self.n_extra is None else self.n_extra)
        side = int(round((n_conv // c) ** 0.5))
        conv_rows = w0[:n_conv].reshape(c, side, side, -1).transpose(1, 2, 0, 3).reshape(n_conv, -1)
        head = [(cast(np.vstack([conv_rows, w0[n_conv:]])), cast(b0))]
        head += [(cast(w), cast(b)) for w, b in self.linears[1:]]
        return [first, layers, head]

    def _pack(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(weights, conv channels, head widths): per conv layer W (K, C) row-major then b,
        then per head layer W, blocked by 8 outputs (each block's (K, 8) columns contiguous,
        then the last N % 8 columns), then b; all in one contiguous float32 array, read in one
        pass per forward pass (no other weight memory touched)."""

        def blocked(w):
            k, c8 = w.shape[0], w.shape[1] - w.shape[1] % 8
            return np.concatenate([w[:, :c8].reshape(k, -1, 8).transpose(1, 0, 2).ravel(), w[:, c8:].ravel()])

        first, layers, head = self.fused
        parts = [a for wb in (first, *layers) for a in wb] + [a for w, b in head for a in (blocked(w), b)]
        weights = np.concatenate([np.ascontiguousarray(a, np.float32).ravel() for a in parts])
        convs = np.array([w.shape[1] for w, _ in (first, *layers)], np.int32)
        widths = np.array([head[0][0].shape[0], *(w.shape[1] for w, _ in head)], np.int32)
        return weights, convs, widths

    def _compiled(self, name: str):
        """The fused engine's compiled function ``name`` (``net_forward`` or
        ``net_forward_scene`` of coco_core.native), found once; None: the numpy twin."""
        fns = self.__dict__.setdefault("_compiled_fns", {})
        if name not in fns:
            from coco_core import native

            fns[name] = getattr(native, name)() if self.packed is not None else None
        return fns[name]

    @staticmethod
    def _n_extra(w0: np.ndarray, c: int) -> int:
        """Rows of the head's first layer that are not conv features, for a net that does not
        say (x0 and the box: 8 or 4)."""
        for extra in (8, 4):
            side2 = (w0.shape[0] - extra) / c
            if side2 == int(side2) and int(side2**0.5) ** 2 == int(side2):
                return extra
        raise ValueError("cannot split the head's first layer into conv features and extra inputs")

    def patches(self, pixels: np.ndarray, extra: np.ndarray) -> np.ndarray:
        """Log-probabilities from the output of the free-flyer's ``render.render_patches``, by
        :attr:`engine`; the result is a new array. ``numpy``: each conv layer one GEMM over
        contiguous patches, no transposes; the layers write into buffers kept per thread and
        row count (a fresh 128 KiB array per call is an mmap and its page faults); bias and
        ReLU run in place. ``fused``: :meth:`fused_log_probs`."""
        if self.engine == "fused":
            return self.fused_log_probs(pixels, extra)
        first, layers, head = self.fused
        n = len(pixels)
        key = (pixels.shape, extra.shape)
        bufs = getattr(self._scratch, "bufs", None)
        if bufs is None or bufs[0] != key:
            bufs = self._scratch.bufs = (key, *self._buffers(pixels.shape, extra.shape[1]))
        convs, biases, feats, hidden = bufs[1:]
        x = pixels.reshape(-1, 8)
        for (w, _), out, b in zip((first, *layers), convs, biases):
            np.matmul(x.reshape(-1, w.shape[0]), w, out=out)
            flat = out.reshape(n, -1)
            flat += b  # one obstacle's biases per row: a 16-wide broadcast is a slow inner loop
            np.maximum(flat, 0.0, out=flat)
            x = out
        n_conv = x.size // n
        feats[:, :n_conv] = x.reshape(n, -1)
        feats[:, n_conv:] = extra
        h = feats
        for (w, b), out in zip(head[:-1], hidden):
            np.matmul(h, w, out=out)
            out += b
            np.maximum(out, 0.0, out=out)
            h = out
        w, b = head[-1]
        h = h @ w
        h += b
        h -= h.max(axis=1, keepdims=True)
        # exp of a shifted logit below -87 is a float32 subnormal (or 0), slower to
        # compute; such terms (< 2e-38 each, beside the max's 1) are summed as 0 instead
        e = np.maximum(h, -87.0)
        np.exp(e, out=e)
        e *= h > -87.0
        h -= np.log(e.sum(axis=1, keepdims=True))
        return h

    def fused_log_probs(self, pixels: np.ndarray, extra: np.ndarray, native: bool = True) -> np.ndarray:
        """The fused engine's log-probabilities (n, C) float32 from ``render_patches``' output:
        the compiled pass (``native``, where coco_core.native is built), else its numpy twin,
        which does the same float32 operations in the same order (:func:`ordered_dense` per
        layer, :func:`ordered_log_softmax`), so both give the same numbers bit for bit; the
        twin is far slower. A new array."""
        return self._fused(pixels, extra, native, logits=False)

    def fused_logits(self, pixels: np.ndarray, extra: np.ndarray, native: bool = True) -> np.ndarray:
        """:meth:`fused_log_probs` before the log-softmax (the logits)."""
        return self._fused(pixels, extra, native, logits=True)

    def _fused(self, pixels: np.ndarray, extra: np.ndarray, native: bool, logits: bool) -> np.ndarray:
        if self.packed is None:
            raise ValueError("the fused pass needs the fused engine: NumpyMirror(net, engine='fused')")
        pixels = np.ascontiguousarray(pixels, np.float32)
        extra = np.ascontiguousarray(extra, np.float32)
        fn = self._compiled("net_forward") if native else None
        if fn is None or pixels.ndim != 3 or pixels.shape[2] != 8:
            h = self._twin_logits(pixels, extra)
            return h if logits else ordered_log_softmax(h)
        n = len(pixels)
        weights, convs, widths = self.packed
        out = np.empty((n, int(widths[-1])), np.float32)
        if not n:
            return out
        fixed = getattr(self._scratch, "native", None)
        if fixed is None or fixed[0] != n:
            work = np.empty(n * int(widths[0] + 2 * max(widths[1:-1].tolist(), default=0)), np.float32)
            args = (len(convs), convs.ctypes.data, len(widths) - 1, widths.ctypes.data)
            fixed = self._scratch.native = (n, work, args + (weights.ctypes.data, work.ctypes.data))
        inputs = (pixels.ctypes.data, pixels.shape[1], extra.ctypes.data, extra.shape[1])
        if fn(n, *inputs, *fixed[2], out.ctypes.data, int(logits)):
            raise ValueError(
                f"the compiled fused pass does not take this net (conv channels {convs.tolist()}, "
                f"head {widths.tolist()}, {pixels.shape[1]} patches): use engine='numpy'"
            )
        return out

    def _twin_logits(self, pixels: np.ndarray, extra: np.ndarray) -> np.ndarray:
        """The numpy twin of net.c's pass: the same layers, the same float32 operations in the
        same order (patches and features laid out as there)."""
        first, layers, head = self.fused
        n = len(pixels)
        x = pixels.reshape(-1, 8)
        for w, b in (first, *layers):
            x = ordered_dense(x.reshape(-1, w.shape[0]), w, b, relu=True)
        h = np.concatenate([x.reshape(n, -1), extra], axis=1)
        for i, (w, b) in enumerate(head):
            h = ordered_dense(h, w, b, relu=i + 1 < len(head))
        return h

    def scene_patches(self, boxes: np.ndarray, extra: np.ndarray, layout: tuple) -> np.ndarray | None:
        """The fused engine's log-probabilities of the scene's boxes (n_obs, 4) float64, the
        pixels rendered inside the compiled pass (``layout``: the free-flyer's
        ``render.patch_layout``; no image written out), the same numbers as :meth:`patches` on
        ``render_patches``' output; None where the compiled pass is unavailable or does not
        take this layout (the caller renders, then calls :meth:`patches`)."""
        fn = self._compiled("net_forward_scene") if self.engine == "fused" else None
        if fn is None:
            return None
        ex, ey, order, w, h, sx, sy = layout
        n = len(boxes)
        weights, convs, widths = self.packed
        out = np.empty((n, int(widths[-1])), np.float32)
        if not n:
            return out
        fixed = getattr(self._scratch, "scene", None)
        if fixed is None or fixed[0] != (n, w, h):
            size = n * int(widths[0] + 2 * max(widths[1:-1].tolist(), default=0)) + n * (w + h) + 3 * w * h
            work = np.empty(size, np.float32)
            head = (ex.ctypes.data, w, sx, ey.ctypes.data, h, sy, order.ctypes.data, len(order) // 8)
            tail = (len(convs), convs.ctypes.data, len(widths) - 1, widths.ctypes.data)
            tail += (weights.ctypes.data, work.ctypes.data)
            fixed = self._scratch.scene = ((n, w, h), work, head, tail)
        if boxes.dtype != np.float64 or not boxes.flags.c_contiguous:
            boxes = np.ascontiguousarray(boxes, np.float64)
        if extra.dtype != np.float32 or not extra.flags.c_contiguous:
            extra = np.ascontiguousarray(extra, np.float32)
        if fn(
            n, boxes.ctypes.data, *fixed[2], extra.ctypes.data, extra.shape[1], *fixed[3], out.ctypes.data, 0
        ):
            return None  # a net or layout the compiled pass does not take: render, then patches
        return out

    def _buffers(self, shape: tuple, n_extra: int) -> tuple:
        """Scratch arrays for :meth:`patches` on pixels of ``shape``: per conv layer the output
        and its bias tiled over one obstacle's patches, the head's input, per hidden head layer."""
        first, layers, head = self.fused
        dtype = head[0][0].dtype
        size, convs, biases = int(np.prod(shape)), [], []
        for w, b in (first, *layers):
            size = size // w.shape[0]
            convs.append(np.empty((size, w.shape[1]), dtype))
            biases.append(np.tile(b, size // shape[0]))
            size *= w.shape[1]
        feats = np.empty((shape[0], head[0][0].shape[0]), dtype)
        hidden = [np.empty((shape[0], w.shape[1]), dtype) for w, _ in head[:-1]]
        return convs, biases, feats, hidden

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state.pop("_scratch", None)  # per-thread buffers: neither picklable nor worth copying
        state.pop("_compiled_fns", None)  # the compiled functions: found again on first use
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._scratch = threading.local()

    def __call__(self, *inputs: np.ndarray) -> np.ndarray:
        if self.convs:
            image, extra = inputs
            x = image.transpose(0, 2, 3, 1).astype(np.float64)  # NHWC
            for w, b in self.convs:
                n, h, wd, c = x.shape
                x = x.reshape(n, h // 2, 2, wd // 2, 2, c).transpose(0, 1, 3, 2, 4, 5)
                # one 2-D GEMM over all patches (a 4-D matmul loops over small ones)
                x = np.maximum(x.reshape(-1, 4 * c) @ w + b, 0.0).reshape(n, h // 2, wd // 2, -1)
            h = np.concatenate([x.transpose(0, 3, 1, 2).reshape(len(x), -1), extra], axis=1)
        else:
            h = inputs[0].astype(np.float64)
        h = relu_stack(h, self.linears)
        h = h - h.max(axis=1, keepdims=True)
        return h - np.log(np.exp(h).sum(axis=1, keepdims=True))
