"""Compiled pieces of the online hot path, with the numpy code as reference and fallback.

``render.c`` renders the free-flyer's query images (see
:func:`coco_core.systems.free_flyer.render.render_patches`) in one pass instead of a dozen numpy
calls; ``screen.c`` runs the position screen's single-box checks and its pairwise clash table
(:class:`coco_core.systems.free_flyer.pinned.PositionScreen`); ``search.c`` is the best-first
search over clash-free combinations (:func:`coco_core.online.candidates.
compatible_first`); ``pinned.c`` what the condensed pinned solve does before Clarabel (the
candidate's screen, the face rows' bounds) and the scene's load before them (the face table,
the free response, the screen's reach: :class:`coco_core.systems.free_flyer.pinned.
PinnedProblem`); ``cartpole.c`` the cart-pole's reach screen
(:class:`coco_core.systems.cartpole.screen.ReachScreen`) and its condensed pinned problem's
rows (:class:`coco_core.systems.cartpole.pinned.CondensedPinned`); ``net.c`` the forward pass
of the free-flyer CNN's opt-in ``fused`` engine (:class:`coco_core.learn.numpy_engine.
NumpyMirror`: the convolutions fused per patch, the weights read once from one buffer, the
scene rendered inside the pass; its numpy twin gives the same numbers). They are compiled with
the system C compiler into one library in ``_build/`` beside this file (or the user cache directory
when the package directory is read-only), by ``make env`` or on first use, named by a hash of
the sources and flags so an edited source is rebuilt. Without a compiler, or
with ``COCO_NATIVE=0``, everything runs on the numpy path (same numbers, slower): without a
compiler with one warning, under ``COCO_NATIVE=0`` silently (it was asked for).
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

SOURCES = tuple(
    Path(__file__).with_name(n)
    for n in ("render.c", "screen.c", "search.c", "pinned.c", "cartpole.c", "net.c")
)
#: no -ffast-math and no FMA contraction: the C code must round exactly as the numpy path does
FLAGS = ("-O3", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math")

_lock = threading.Lock()
_lib: ctypes.CDLL | None = None
_tried = False


def _name() -> str:
    digest = hashlib.sha256(b"".join(p.read_bytes() for p in SOURCES) + " ".join(FLAGS).encode())
    digest = digest.hexdigest()[:16]
    return f"coco-{digest}.so"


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
    """Compile the sources (if not already built) and return the library's path.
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
            cmd = [cc, *FLAGS, *map(str, SOURCES), "-o", tmp, "-lm"]
            done = subprocess.run(cmd, capture_output=True, text=True)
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
    raise RuntimeError("cannot build the native library: " + "; ".join(errors))


#: ctypes letters: p pointer, i int, q long long, d double, v void
_CTYPES = {"p": ctypes.c_void_p, "i": ctypes.c_int, "q": ctypes.c_longlong, "d": ctypes.c_double, "v": None}
#: every entry point of the library: (result, arguments), as the C sources declare them
_SIGNATURES = {
    "coco_render_patches": ("i", "pipidpidpip"),
    "coco_screen_rejects": ("i", "ippppippippippp"),
    "coco_screen_clash": ("i", "ipppdpippippiippppp"),
    "coco_search_new": ("p", "iipppqdp"),
    "coco_search_next": ("i", "pp"),
    "coco_search_free": ("v", "p"),
    "coco_pinned_prepare": ("i", "iipppiid" + "p" * 11),
    "coco_pinned_load": ("i", "ii" + "p" * 13 + "ii" + "p" * 5),
    "coco_cartpole_reach": ("i", "ipppppppdpdpdddd"),
    "coco_cartpole_condense": ("i", "ippppp"),
    "coco_cartpole_expand": ("d", "ippppp"),
    "coco_net_forward": ("i", "ipipiipippppi"),
    "coco_net_forward_scene": ("i", "ippidpidpipiipippppi"),
}


def library() -> ctypes.CDLL | None:
    """The loaded library, built on first use; None when it cannot be built (with one warning)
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
                for name, (result, args) in _SIGNATURES.items():
                    fn = getattr(lib, name)
                    fn.argtypes, fn.restype = [_CTYPES[a] for a in args], _CTYPES[result]
                _lib = lib
            except (RuntimeError, OSError, AttributeError) as exc:
                warnings.warn(
                    f"native library unavailable ({exc}); using numpy", RuntimeWarning, stacklevel=2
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


class ScreenKernel:
    """The native position screen for one dictionary's masks, as
    :meth:`~coco_core.systems.free_flyer.pinned.PositionScreen.class_masks` gives them: ``up``,
    ``low`` (2, N, C) and ``seg0`` (C, 4) booleans, with the screen's step tables ``slack``,
    ``travel`` (N, N). Per call: the reach ``lo``, ``hi`` (N, 2), the boxes as the screen sees
    them (n_obs, 4), ``breaks`` (n_obs, 4) (faces the start breaks; None: no segment-0 check)
    and the strategies (box ``rows[i]``, class ``cls[i]``). The arrays are kept."""

    def __init__(self, lib: ctypes.CDLL, up, low, seg0, slack, travel, eps: float):
        self._up, self._low, self._seg0 = (np.ascontiguousarray(a, np.bool_) for a in (up, low, seg0))
        self._slack, self._travel = (np.ascontiguousarray(a, np.float64) for a in (slack, travel))
        self.n, self.n_classes = self._up.shape[1], self._up.shape[2]
        if self.n > 32 or self._slack.shape != (self.n, self.n) or self._seg0.shape != (self.n_classes, 4):
            raise ValueError(f"native screen: at most 32 steps, (N, N) tables and (C, 4) seg0; N = {self.n}")
        self.eps = float(eps)
        self._rejects, self._clash = lib.coco_screen_rejects, lib.coco_screen_clash
        self._masks = (self._up.ctypes.data, self._low.ctypes.data, self.n_classes)

    def _args(self, lo, hi, boxes, breaks, rows, cls) -> tuple:
        keep = [np.ascontiguousarray(a, np.float64) for a in (lo, hi, boxes)]
        keep += [np.ascontiguousarray(a, np.int64) for a in (rows, cls)]
        if keep[2].shape[1:] != (4,) or keep[0].shape != (self.n, 2) or keep[1].shape != (self.n, 2):
            raise ValueError("native screen: boxes (n_obs, 4) and reach (N, 2) expected")
        if keep[3].shape != keep[4].shape or keep[3].ndim != 1:
            raise ValueError("native screen: rows and cls must be equal-length vectors")
        seg0 = brk = None
        if breaks is not None:
            keep.append(np.ascontiguousarray(breaks, np.bool_))
            if keep[5].shape != keep[2].shape:
                raise ValueError("native screen: breaks must be (n_obs, 4) like the boxes")
            seg0, brk = self._seg0.ctypes.data, keep[5].ctypes.data
        head = (self.n, keep[0].ctypes.data, keep[1].ctypes.data)
        box = (keep[2].ctypes.data, len(keep[2]), *self._masks, seg0, brk)
        return keep, head, box, (keep[3].ctypes.data, keep[4].ctypes.data)

    def rejects(self, lo, hi, boxes, breaks, rows, cls) -> np.ndarray:
        """(M,) booleans: strategy (rows[i], cls[i]) fails alone."""
        keep, head, box, strat = self._args(lo, hi, boxes, breaks, rows, cls)
        m = len(keep[3])
        fail = np.empty(m, np.bool_)
        if m and self._rejects(*head, self._slack.ctypes.data, *box, m, *strat, fail.ctypes.data):
            raise IndexError("native screen: a box or class id out of range")
        return fail

    def clash(self, lo, hi, boxes, breaks, rows, cls, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Strategies obstacle-major, k each: clash (M, M) booleans with each obstacle's own
        k x k block False, and alone (M,) (the strategy fails alone)."""
        keep, head, box, strat = self._args(lo, hi, boxes, breaks, rows, cls)
        m = len(keep[3])
        if k < 1 or m % k:
            raise ValueError(f"native screen: {m} strategies are not a multiple of k = {k}")
        clash, alone = np.empty((m, m), np.bool_), np.empty(m, np.bool_)
        work = np.empty(4 * (m + 1) * self.n)
        out = (work.ctypes.data, clash.ctypes.data, alone.ctypes.data)
        if m and self._clash(*head, self._travel.ctypes.data, self.eps, *box, m, k, *strat, *out):
            raise IndexError("native screen: a box or class id out of range")
        return clash, alone


def screen_kernel(up, low, seg0, slack, travel, eps: float) -> ScreenKernel | None:
    """A :class:`ScreenKernel`, or None when the library is unavailable (numpy then)."""
    lib = library()
    return None if lib is None else ScreenKernel(lib, up, low, seg0, slack, travel, eps)


class BestFirstSearch:
    """The compiled search of :func:`~coco_core.online.candidates.compatible_first`, an
    iterator of rank vectors (lists of ints). ``scores`` (n, k) float64 in decreasing order per
    obstacle (-inf: unusable), ``bits`` (n, k, n) int64 clash masks, ``usable`` (n,) int64
    masks, k <= 62; ``max_nodes`` expansions at most, until ``deadline`` (perf_counter).
    Scores are log-probabilities (<= 0): finite scores whose sums overflow to inf - inf would
    leave the order undefined, here and in the Python search alike."""

    def __init__(self, lib: ctypes.CDLL, scores, bits, usable, max_nodes: int, deadline: float):
        self._state = None  # set first: __del__ runs even when the checks below raise
        scores = np.ascontiguousarray(scores, np.float64)
        n, k = scores.shape
        bits = np.ascontiguousarray(bits, np.int64)
        usable = np.ascontiguousarray(usable, np.int64)
        if n < 1 or not 1 <= k <= 62 or bits.size != n * k * n or usable.shape != (n,):
            raise ValueError("native search: want scores (n, k <= 62), bits (n, k, n), usable (n,)")
        self._lib, self._ranks, self._n = lib, np.empty(n, np.int32), n
        empty = ctypes.c_int(0)
        self._state = lib.coco_search_new(
            n, k, scores.ctypes.data, bits.ctypes.data, usable.ctypes.data,
            max(0, min(int(max_nodes), 2**63 - 1)), float(deadline), ctypes.byref(empty),
        )  # fmt: skip
        if not self._state:
            raise MemoryError("native search: out of memory")
        if empty.value:
            self.close()

    def __iter__(self):
        return self

    def __next__(self) -> list:
        if not self._state:
            raise StopIteration
        got = self._lib.coco_search_next(self._state, self._ranks.ctypes.data)
        if got == 1:
            return self._ranks.tolist()
        self.close()
        if got < 0:
            raise MemoryError("native search: out of memory")
        raise StopIteration

    def close(self) -> None:
        if self._state:
            self._lib.coco_search_free(self._state)
            self._state = None

    __del__ = close


def best_first_search(scores, bits, usable, max_nodes: int, deadline: float) -> BestFirstSearch | None:
    """A :class:`BestFirstSearch`, or None when the library is unavailable (Python then)."""
    lib = library()
    return None if lib is None else BestFirstSearch(lib, scores, bits, usable, max_nodes, deadline)


def entry(name: str):
    """The compiled function ``name`` of :data:`_SIGNATURES`, called with raw pointers (the
    free-flyer's pinned problem, the cart-pole's screen and condensed solve), or None (numpy
    then)."""
    lib = library()
    return None if lib is None else getattr(lib, name)


def net_forward():
    """The compiled ``coco_net_forward`` (``net.c``: the fused engine's forward pass on
    ``render_patches``' output; called with raw pointers by
    :class:`~coco_core.learn.numpy_engine.NumpyMirror`), or None (its numpy twin then)."""
    return entry("coco_net_forward")


def net_forward_scene():
    """The compiled ``coco_net_forward_scene`` (``net.c``: the fused forward pass rendering the
    scene's pixels as it goes), or None (render, then the numpy twin)."""
    return entry("coco_net_forward_scene")


def main(argv: list[str] | None = None) -> int:
    """``python -m coco_core.native``: build the library now (``make env`` runs it)."""
    try:
        path = build(force="--force" in (argv or sys.argv[1:]))
    except RuntimeError as exc:
        print(f"coco_core.native: {exc}", file=sys.stderr)
        return 0  # not fatal: the numpy path serves, only slower
    print(f"coco_core.native: {path}")
    return 0
