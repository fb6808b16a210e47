"""The numpy inference engine: trained torch nets copied into numpy for the online hot path.

For one problem, a few numpy matmuls beat torch's per-op dispatch several times over. Two
forms share one ReLU layer stack (:func:`relu_stack`) and one copy of torch's linear layers
(:func:`linear_arrays`), float64: :class:`Mlp`, the generic rankers' network on standardised
features, saved in their ``.npz`` files; and :class:`NumpyMirror`, the free-flyer's per-obstacle
nets (convolutions, then the MLP, then log-softmax). The copy is exact up to float rounding
(the tests compare it with torch). torch is imported only to copy a net.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from torch import nn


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


class NumpyMirror:
    """A trained per-obstacle net as numpy: conv layers with kernel = stride as patch matmuls,
    then the ReLU MLP, then log-softmax. Mirrors the free-flyer's ``_CocoNet`` and ``_MlpNet``
    (:mod:`coco_core.systems.free_flyer.predictors`) exactly (tests compare it with torch)."""

    def __init__(self, net: MirroredNet, dtype=np.float32):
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
        """Log-probabilities from the output of the free-flyer's ``render.render_patches``: each
        conv layer one GEMM over contiguous patches, no transposes. The layers write into
        buffers kept per thread and row count (a fresh 128 KiB array per call is an mmap and its
        page faults); bias and ReLU run in place. The result is a new array."""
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
