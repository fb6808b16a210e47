"""The grasping MI-SOCP on the problem interface (:class:`coco_core.systems.base.System`).

z = [a (d), f (n, d, 3)] with f[j, i] the contact-frame force at contact j for wrench
direction i (components t0, t1, normal); y (n) picks contacts. Standard form (minimise):
q = [-w, 0]; A_eq: sum_j G_j f[j, i] - a_i V[:, i] = 0; A_in/B_in: f_n - F_max y_j <= 0 and
sum y <= K; lb: a >= 0, f_n >= 0; one cone (mu f_n, f_t0, f_t1) per (contact, direction).
θ = w enters q only. The verifier re-derives everything from the geometry
(:func:`coco_core.systems.grasping.model.verify`), never from these matrices.

The pinned problem reduces: contacts outside the selected set carry no force, so
:class:`ReducedPinned` solves the SOCP over the selected contacts' forces alone (one
:class:`~coco_core.systems.grasping.model.PinnedGrasp` per set size, rewired in place) and
answers in this standard form's z; :meth:`GraspingSystem.pinned_solver` hands it to the
generic online solver.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

import coco_core.systems.grasping.model as model
from coco_core.generic.pinned import PinnedResult
from coco_core.systems.base import Param, SocBlock, StandardForm, System, Theta, Vectors, Verdict, rng_for
from coco_core.systems.grasping.config import GraspConfig
from coco_core.systems.grasping.geometry import build_geometry

#: largest accepted weight on an input line (w is normalised by nothing; huge values only
#: risk overflow)
MAX_WEIGHT = 1e6

#: the authors' two distributions of w: softmax(rand(d)) (their Python) and
#: softmax(10 randn(d)) (their Julia, behind the 2020 numbers)
W_DISTS = ("rand", "randn")


def sample_w(dist: str, d: int, seed: int, index: int) -> np.ndarray:
    """w of problem ``index`` in stream ``seed``: depends only on (dist, seed, index)."""
    rng = rng_for(seed, index)
    if dist == "rand":
        x = rng.random(d)
    elif dist == "randn":
        x = 10.0 * rng.standard_normal(d)
    else:
        raise ValueError(f"w_dist must be one of {W_DISTS}, got {dist!r}")
    e = np.exp(x - x.max())
    return e / e.sum()


class ReducedPinned:
    """The pinned solve over the selected contacts only: ``load(theta)`` then ``solve(y)``,
    as :class:`coco_core.generic.pinned.PinnedProblem` does on the full standard form (same
    optimum, far fewer variables). y = 0 is the no-grasp answer (a = 0, no force, no solve);
    more than K contacts are infeasible without a solve."""

    def __init__(self, system: GraspingSystem):
        self.system, self.cfg = system, system.cfg
        self._by_size: dict[int, model.PinnedGrasp] = {}
        self.w: np.ndarray | None = None

    def load(self, theta: Theta) -> None:
        self.w = np.asarray(theta["w"], dtype=float)

    def solve(self, y: np.ndarray) -> PinnedResult:
        if self.w is None:
            raise RuntimeError("load(theta) before solve(y)")
        t0 = time.perf_counter()
        contacts = tuple(np.flatnonzero(y).tolist())
        if len(contacts) > self.cfg.max_contacts:
            return PinnedResult(
                "infeasible", info={"screened": f"more than {self.cfg.max_contacts} contacts"}
            )
        if not contacts:
            g = model.no_grasp(self.cfg)
        else:
            p = self._by_size.get(len(contacts))
            if p is None:
                p = self._by_size[len(contacts)] = model.PinnedGrasp(self.cfg, contacts, self.system.geom)
            elif p.contacts != contacts:
                p.set_contacts(contacts)
            g = p.solve(self.w)
            if g.status != model.OPTIMAL:
                return PinnedResult("error", solve_time=time.perf_counter() - t0, info=g.info)
        z = self.system.encode(g.a, g.forces)
        return PinnedResult("optimal", -g.quality, z, time.perf_counter() - t0)


class GraspingSystem(System):
    """Choose at most K of n contacts on a cylinder to maximise w'a (see the module docs)."""

    name = "grasping"

    def online_defaults(self) -> dict:
        """The authors' rule for this benchmark: their top 10 candidates."""
        return {"max_solves": 10}

    def __init__(self, config: GraspConfig | dict | None = None, w_dist: str = "randn"):
        cfg = config if isinstance(config, GraspConfig) else GraspConfig.from_dict(config or {})
        if w_dist not in W_DISTS:
            raise ValueError(f"w_dist must be one of {W_DISTS}, got {w_dist!r}")
        self.cfg, self.w_dist = cfg, w_dist
        self.geom = build_geometry(cfg)
        self._form = self._build_form()

    # ---- layout
    def f_index(self, j: int, i: int, c: int) -> int:
        return self.cfg.n_dir + (j * self.cfg.n_dir + i) * 3 + c

    def _build_form(self) -> StandardForm:
        cfg, g = self.cfg, self.geom
        n, d = cfg.n_points, cfg.n_dir
        nz = d + 3 * n * d
        eq = sp.lil_matrix((6 * d, nz))
        for i in range(d):
            for r in range(6):
                eq[6 * i + r, i] = -g.V[r, i]
                for j in range(n):
                    for c in range(3):
                        if g.G[j, r, c] != 0.0:
                            eq[6 * i + r, self.f_index(j, i, c)] = g.G[j, r, c]
        A_in = sp.lil_matrix((n * d + 1, nz))
        B_in = sp.lil_matrix((n * d + 1, n))
        names = []
        for j in range(n):
            for i in range(d):
                A_in[j * d + i, self.f_index(j, i, 2)] = 1.0
                B_in[j * d + i, j] = -cfg.f_max
                names.append(f"fn[{j},{i}]<=Fmax*y[{j}]")
        B_in[n * d, :] = 1.0
        names.append(f"sum(y)<={cfg.max_contacts}")
        lb = np.full(nz, -np.inf)
        lb[:d] = 0.0
        lb[[self.f_index(j, i, 2) for j in range(n) for i in range(d)]] = 0.0
        socs = []
        for j in range(n):
            for i in range(d):
                F = sp.csr_matrix(
                    (
                        [cfg.mu, 1.0, 1.0],
                        ([0, 1, 2], [self.f_index(j, i, 2), self.f_index(j, i, 0), self.f_index(j, i, 1)]),
                    ),
                    shape=(3, nz),
                )
                socs.append(SocBlock(F))
        return StandardForm(
            n_z=nz,
            n_y=n,
            A_eq=eq.tocsr(),
            A_in=A_in.tocsr(),
            B_in=B_in.tocsr(),
            lb=lb,
            socs=tuple(socs),
            in_names=tuple(names),
        )

    # ---- the interface
    @property
    def params(self) -> tuple[Param, ...]:
        return (Param("w", (self.cfg.n_dir,), bound=MAX_WEIGHT),)

    @property
    def form(self) -> StandardForm:
        return self._form

    def vectors(self, theta: Theta) -> Vectors:
        f = self._form
        q = np.zeros(f.n_z)
        q[: self.cfg.n_dir] = -np.asarray(theta["w"], float)
        b_in = np.zeros(f.n_in)
        b_in[-1] = self.cfg.max_contacts
        return Vectors(q=q, b_eq=np.zeros(f.n_eq), b_in=b_in, soc_g=tuple(np.zeros(3) for _ in f.socs))

    def sample(self, seed: int, index: int) -> Theta:
        return {"w": sample_w(self.w_dist, self.cfg.n_dir, seed, index)}

    def check_theta(self, theta: dict) -> Theta:
        if "mu" in theta:
            mu = theta["mu"]
            if (
                not isinstance(mu, (int, float))
                or isinstance(mu, bool)
                or abs(float(mu) - self.cfg.mu) > 1e-12
            ):
                raise ValueError(
                    f"mu is fixed at {self.cfg.mu} (the model was trained for it), got {mu!r}; omit it"
                )
        out = self.check_shapes(theta, allowed_extra=("mu",))
        if np.any(out["w"] < 0):
            raise ValueError("w must be non-negative (one quality weight >= 0 per wrench direction)")
        return out

    def decode(self, z: np.ndarray, y: np.ndarray) -> dict[str, np.ndarray]:
        d, n = self.cfg.n_dir, self.cfg.n_points
        z = np.asarray(z, float)
        return {"y": np.asarray(y, float), "a": z[:d], "forces": z[d:].reshape(n, d, 3)}

    def encode(self, a: np.ndarray, forces: np.ndarray) -> np.ndarray:
        return np.concatenate([np.asarray(a, float), np.asarray(forces, float).ravel()])

    def verify(self, theta: Theta, z: np.ndarray, y: np.ndarray) -> Verdict:
        s = self.decode(z, y)
        chk = model.verify(self.cfg, theta["w"], s["y"], s["a"], s["forces"], geom=self.geom)
        return Verdict(chk.ok, max(chk.max_wrench_residual, chk.max_cone_violation), "; ".join(chk.reasons))

    def cost(self, theta: Theta, z: np.ndarray, y: np.ndarray) -> float:
        """-w'a (the standard form minimises; the grasp quality is its negative)."""
        return -float(np.asarray(theta["w"], float) @ np.asarray(z, float)[: self.cfg.n_dir])

    def features(self, theta: Theta) -> np.ndarray:
        """w and log(w)/10 (softmax(10 randn) weights span many orders of magnitude)."""
        w = np.asarray(theta["w"], float)
        return np.concatenate([w, np.log(np.maximum(w, 1e-30)) / 10.0])

    def config_dict(self) -> dict:
        return {"config": self.cfg.to_dict(), "w_dist": self.w_dist}

    def pinned_solver(self, size=None) -> ReducedPinned:
        return ReducedPinned(self)

    def command(self, name: str) -> str:
        """Its own commands: the reach table's labels, its recipe's predictors, its benchmark."""
        return f"coco_core.systems.grasping.pipeline:{name.upper()}"

    def input_extras(self) -> tuple[str, ...]:
        return ("mu",)

    def answer_fields(self, theta: Theta, z: np.ndarray, y: np.ndarray, cost: float, detail: bool) -> dict:
        """quality = w'a (the cost's negative), y, a; the contact forces ([n][d][3], contact
        frame: t0, t1, normal) with ``detail``."""
        s = self.decode(z, y)
        out = {"quality": -cost, "y": [int(v) for v in s["y"]], "a": s["a"].tolist()}
        if detail:
            out["forces"] = s["forces"].tolist()
        return out
