"""Compiled pieces of the online hot path, with the numpy code as reference and fallback.

``render.c`` renders the free-flyer's query images (see
:func:`coco_core.systems.free_flyer.render.render_patches`) in one pass instead of a dozen numpy
calls. It is compiled with the system C compiler into ``_build/`` beside this file (or the
user cache directory when the package directory is read-only), by ``make env`` or on first use,
named by a hash of its source and flags so an edited source is rebuilt. Without a compiler, or
with ``COCO_NATIVE=0``, everything runs on the numpy path (same numbers, slower), with one warning.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import warnings
from pathlib import Path

import numpy as np

SOURCE = Path(__file__).with_name("render.c")
#: no -ffast-math and no FMA contraction: the C code must round exactly as the numpy path does
FLAGS = ("-O3", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math")

_lock = threading.Lock()
_lib: ctypes.CDLL | None = None
_tried = False


def _name() -> str:
    digest = hashlib.sha256(SOURCE.read_bytes() + " ".join(FLAGS).encode()).hexdigest()[:16]
    return f"render-{digest}.so"


def _dirs() -> list[Path]:
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "coco_core"
    return [Path(__file__).with_name("_build"), cache]


def compiler() -> str | None:
    """The C compiler to use: $CC, else cc or gcc on PATH; None when there is none."""
    for cand in (os.environ.get("CC"), "cc", "gcc"):
        if cand and shutil.which(cand):
            return cand
    return None


def build(force: bool = False) -> Path:
    """Compile ``render.c`` (if not already built) and return the library's path.
    Raises RuntimeError with the compiler's message when it cannot be built."""
    cc = compiler()
    errors = []
    for d in _dirs():
        target = d / _name()
        if target.exists() and not force:
            return target
        if cc is None:
            continue
        try:
            d.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(suffix=".so", dir=d)
            os.close(fd)
            done = subprocess.run([cc, *FLAGS, str(SOURCE), "-o", tmp], capture_output=True, text=True)
            if done.returncode:
                os.unlink(tmp)
                errors.append(f"{cc} failed: {done.stderr.strip()[:500]}")
                continue
            os.replace(tmp, target)  # atomic: a concurrent build never sees half a file
            return target
        except OSError as exc:
            errors.append(f"{d}: {exc}")
    if cc is None:
        raise RuntimeError("no C compiler found (set CC, or install gcc); the numpy path is used")
    raise RuntimeError("cannot build the native renderer: " + "; ".join(errors))


def library() -> ctypes.CDLL | None:
    """The loaded library, built on first use; None (with one warning) when it cannot be built
    or ``COCO_NATIVE=0`` is set."""
    global _lib, _tried
    if _tried:
        return _lib
    with _lock:
        if _tried:
            return _lib
        if os.environ.get("COCO_NATIVE", "1") != "0":
            try:
                lib = ctypes.CDLL(str(build()))
                fn = lib.coco_render_patches
                p, i, d = ctypes.c_void_p, ctypes.c_int, ctypes.c_double
                fn.argtypes = [p, i, p, i, d, p, i, d, p, i, p]
                fn.restype = ctypes.c_int
                _lib = lib
            except (RuntimeError, OSError, AttributeError) as exc:
                warnings.warn(
                    f"native renderer unavailable ({exc}); using numpy", RuntimeWarning, stacklevel=2
                )
        _tried = True
    return _lib


class PatchRenderer:
    """The native :func:`~coco_core.systems.free_flyer.render.render_patches` for one image
    layout: call it with boxes (n_obs, 4) for (n_obs, n_out) float32, value t of each row read
    at ``order[t]`` in the obstacle's [blue plane, coverage plane], each (h, w) row-major.
    The layout's arrays are kept (their addresses are passed on every call)."""

    def __init__(self, lib: ctypes.CDLL, edges_x: np.ndarray, edges_y: np.ndarray, order: np.ndarray):
        self._keep = tuple(
            np.ascontiguousarray(a, t)
            for a, t in ((edges_x, np.float64), (edges_y, np.float64), (order, np.int32))
        )
        ex, ey, order = self._keep
        w, h = len(ex) - 1, len(ey) - 1
        self.n_out = len(order)
        self._fn = lib.coco_render_patches
        self._args = (
            ex.ctypes.data,
            w,
            w / float(ex[-1]),
            ey.ctypes.data,
            h,
            h / float(ey[-1]),
            order.ctypes.data,
            self.n_out,
        )

    def __call__(self, boxes: np.ndarray) -> np.ndarray:
        boxes = np.ascontiguousarray(boxes, np.float64)
        n = len(boxes)
        out = np.empty((n, self.n_out), np.float32)
        if n and self._fn(boxes.ctypes.data, n, *self._args, out.ctypes.data):
            raise MemoryError("native renderer: out of memory")
        return out


def patch_renderer(edges_x: np.ndarray, edges_y: np.ndarray, order: np.ndarray) -> PatchRenderer | None:
    """A :class:`PatchRenderer`, or None when the library is unavailable (the caller falls
    back to numpy)."""
    lib = library()
    return None if lib is None else PatchRenderer(lib, edges_x, edges_y, order)


def main(argv: list[str] | None = None) -> int:
    """``python -m coco_core.native``: build the library now (``make env`` runs it)."""
    try:
        path = build(force="--force" in (argv or sys.argv[1:]))
    except RuntimeError as exc:
        print(f"coco_core.native: {exc}", file=sys.stderr)
        return 0  # not fatal: the numpy path serves, only slower
    print(f"coco_core.native: {path}")
    return 0
