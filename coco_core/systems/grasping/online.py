"""Online solvers for grasping: CoCo and the baselines, each ending in the pinned SOCP and the
independent verifier, all timed end to end (w in, verified answer out).

An answer's status is "feasible" when the verifier passed (none of these certifies the
MI-SOCP optimum), "error" with a reason otherwise. The predictors are small MLPs run in
numpy (no torch on the hot path); :mod:`coco_core.systems.grasping.learn` trains them.
"""

from __future__ import annotations

import time

import numpy as np

from coco_core.systems.grasping import model as M
from coco_core.systems.grasping.config import GraspConfig
from coco_core.systems.grasping.geometry import build_geometry

FEASIBLE, ERROR = "feasible", "error"


def features(W: np.ndarray) -> np.ndarray:
    """w and log(w)/10 per row (the features of GraspingSystem.features, batched)."""
    W = np.atleast_2d(np.asarray(W, float))
    return np.hstack([W, np.log(np.maximum(W, 1e-30)) / 10.0])


class NumpyMLP:
    """ReLU MLP from (weights, biases) lists; inputs standardised with (mean, std)."""

    def __init__(self, weights, biases, mean, std):
        self.W = [np.asarray(w, float) for w in weights]
        self.b = [np.asarray(b, float) for b in biases]
        self.mean, self.std = np.asarray(mean, float), np.asarray(std, float)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        h = (x - self.mean) / self.std
        for k, (w, b) in enumerate(zip(self.W, self.b)):
            h = h @ w.T + b
            if k < len(self.W) - 1:
                h = np.maximum(h, 0.0)
        return h


class Pinned:
    """One pinned SOCP per set size, rewired in place to the set asked for; verifies."""

    def __init__(self, cfg: GraspConfig):
        self.cfg, self.geom = cfg, build_geometry(cfg)
        self._by_size: dict[int, M.PinnedGrasp] = {}

    def solve(self, w: np.ndarray, contacts) -> tuple[M.Grasp, M.GraspCheck | None]:
        contacts = tuple(sorted(int(j) for j in contacts))
        if not contacts:
            g = M.no_grasp(self.cfg)
        else:
            p = self._by_size.get(len(contacts))
            if p is None:
                p = self._by_size[len(contacts)] = M.PinnedGrasp(self.cfg, contacts, self.geom)
            elif p.contacts != contacts:
                p.set_contacts(contacts)
            g = p.solve(w)
            if g.status != M.OPTIMAL:
                return g, None
        return g, M.verify(self.cfg, w, g.y, g.a, g.forces, geom=self.geom)


class Method:
    """w -> (status, Grasp or None, info); ``solve`` times everything it does."""

    name = "method"

    def __init__(self, cfg: GraspConfig):
        self.cfg = cfg
        self.pinned = Pinned(cfg)

    def choose(self, w: np.ndarray) -> tuple[tuple[int, ...], dict]:
        raise NotImplementedError

    def solve(self, w) -> dict:
        t0 = time.perf_counter()
        w = M.check_w(self.cfg, w)
        contacts, info = self.choose(w)
        g, chk = self.pinned.solve(w, contacts)
        elapsed = time.perf_counter() - t0
        if chk is None:
            return {
                "status": ERROR,
                "reason": g.info.get("reason", "pinned SOCP failed"),
                "time_s": elapsed,
                **info,
            }
        if not chk.ok:
            return {
                "status": ERROR,
                "reason": "verifier: " + "; ".join(chk.reasons),
                "time_s": elapsed,
                **info,
            }
        return {
            "status": FEASIBLE,
            "grasp": g,
            "quality": chk.quality,
            "contacts": contacts,
            "time_s": elapsed,
            **info,
        }


class NoGrasp(Method):
    """y = 0: always feasible, quality 0 (why success must mean a good grasp)."""

    name = "no_grasp"

    def choose(self, w):
        return (), {}


class Exhaustive(Method):
    """max over all sets of w'a*(S) from the offline reach table (exact), one pinned solve."""

    name = "exhaustive_table"

    def __init__(self, cfg, sets: np.ndarray, reach: np.ndarray):
        super().__init__(cfg)
        self.sets, self.reach = sets, np.ascontiguousarray(reach)

    def choose(self, w):
        return tuple(self.sets[int(np.argmax(self.reach @ w))]), {}


class Coco(Method):
    """The global classifier over strategies (whole contact sets). ``top_k`` candidates by
    score; with ``rank`` they are ordered by w'a*(S) (cached per strategy, exact for the pinned
    problem) and only the best is solved; without, the top-1 is solved (the authors' one solve)."""

    def __init__(
        self,
        cfg,
        net: NumpyMLP,
        strategies: np.ndarray,
        reach: np.ndarray,
        top_k: int = 1,
        rank: bool = False,
    ):
        super().__init__(cfg)
        self.net, self.strategies, self.reach = net, strategies, reach
        self.name = f"coco_top{top_k}" + ("_ranked" if rank else "")
        self.top_k, self.rank = min(int(top_k), len(strategies)), bool(rank)  # a dictionary may be smaller

    def choose(self, w):
        s = self.net(features(w))[0]
        if self.top_k == 1:
            c = int(np.argmax(s))
        else:
            cand = np.argpartition(-s, self.top_k - 1)[: self.top_k]
            c = int(cand[np.argmax(self.reach[cand] @ w)]) if self.rank else int(cand[np.argmax(s[cand])])
        return tuple(self.strategies[c]), {"strategy": c}


class Regression(Method):
    """An MLP predicting y directly: the contacts with p > 0.5, at most K, highest first."""

    name = "regression"

    def __init__(self, cfg, net: NumpyMLP):
        super().__init__(cfg)
        self.net = net

    def choose(self, w):
        s = self.net(features(w))[0]
        order = np.argsort(-s)[: self.cfg.max_contacts]
        return tuple(int(j) for j in order if s[j] > 0.0), {}


class Knn(Method):
    """The optimal set of the nearest training problem (standardised features)."""

    name = "knn"

    def __init__(self, cfg, train_w: np.ndarray, train_sets: np.ndarray):
        super().__init__(cfg)
        X = features(train_w)
        self.mean, self.std = X.mean(0), X.std(0) + 1e-12
        self.X = (X - self.mean) / self.std
        self.sq = (self.X**2).sum(1)
        self.sets = train_sets

    def choose(self, w):
        x = (features(w)[0] - self.mean) / self.std
        i = int(np.argmin(self.sq - 2.0 * self.X @ x))
        return tuple(self.sets[i]), {}
