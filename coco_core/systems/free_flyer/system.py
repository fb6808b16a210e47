"""The free-flyer on the problem interface: a thin adapter over this package's modules.

It reads :class:`~.problem.Structure`/:class:`~.problem.Formulation` (the single source of the
free-flyer's constraints), samples with :func:`~.sampler.sample_scene` and verifies with
:func:`~.verify.verify`, so its numbers are those of the free-flyer's own pipeline (``make
evaluate`` etc., which do not go through this adapter). θ = (x0, xg, boxes) for a fixed number
of boxes; the per-obstacle decomposition is its :meth:`groups`. The standard form needs θ-free
matrices, so the ``"tight"`` big-M (which depends on the boxes) is refused here.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from coco_core.systems.base import Groups, Param, SocBlock, StandardForm, System, Theta, Vectors, Verdict
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.problem import Formulation, Scene, Structure
from coco_core.systems.free_flyer.sampler import SamplerConfig, sample_scene
from coco_core.systems.free_flyer.verify import verify


class FreeFlyer(System):
    name = "free_flyer"

    def __init__(
        self, config: FreeFlyerConfig | None = None, sampler: SamplerConfig | None = None, **changes
    ):
        config = (
            (config or FreeFlyerConfig()).replace(**changes) if changes else (config or FreeFlyerConfig())
        )
        if config.big_m == "tight":
            raise ValueError(
                "the free-flyer's standard form needs a numeric big_m ('tight' depends on the boxes)"
            )
        self.config, self.sampler = config, sampler or SamplerConfig()
        self.structure = s = Structure(config, config.n_obstacles)
        n_rows = len(s.row_bin)
        m = float(config.big_m)
        B_face = sp.csr_matrix((np.full(n_rows, -m), (np.arange(n_rows), s.row_bin)), shape=(n_rows, s.n_bin))
        A_in = sp.vstack([s.G, sp.csr_matrix((s.C.shape[0], s.layout.n_z))])
        B_in = sp.vstack([B_face, s.C])
        self._c_rows = np.full(s.C.shape[0], s.c_max)
        socs = tuple(SocBlock(F=c.F) for c in s.socs)
        self._form = StandardForm(
            n_z=s.layout.n_z,
            n_y=s.n_bin,
            P=s.P,
            A_eq=s.A_eq,
            A_in=A_in,
            B_in=B_in,
            lb=s.lb,
            ub=s.ub,
            socs=socs,
        )
        k = config.n_obstacles
        self._params = (Param("x0", (4,)), Param("xg", (4,)), Param("boxes", (k, 4)))

    @property
    def params(self) -> tuple[Param, ...]:
        return self._params

    @property
    def form(self) -> StandardForm:
        return self._form

    def scene(self, theta: Theta) -> Scene:
        return Scene(theta["x0"], theta["xg"], theta["boxes"], self.config)

    def vectors(self, theta: Theta) -> Vectors:
        f = Formulation(self.config, self.scene(theta), self.structure)
        return Vectors(q=f.q, b_eq=f.b_eq, b_in=np.r_[f.h, self._c_rows], soc_g=tuple(f.soc_g), c=f.c0)

    def sample(self, seed: int, index: int) -> Theta:
        sc = sample_scene(index, seed, self.config, self.sampler)
        return {"x0": sc.x0, "xg": sc.xg, "boxes": sc.boxes}

    def check_theta(self, theta: dict) -> Theta:
        theta = dict(theta)
        theta.setdefault("xg", self.config.goal)
        out = self.check_shapes(theta)
        self.scene(out)  # raises ValueError saying what to fix
        return out

    def verify(self, theta: Theta, z: np.ndarray, y: np.ndarray) -> Verdict:
        x, u = self.structure.layout.split(np.asarray(z, float))
        found = verify(self.config, self.scene(theta), x, u)
        if found:
            return Verdict(False, max(v.amount for v in found), "; ".join(map(str, found[:3])))
        return Verdict(True)

    def cost(self, theta: Theta, z: np.ndarray, y: np.ndarray) -> float:
        return Formulation(self.config, self.scene(theta), self.structure).cost(np.asarray(z, float))

    def decode(self, z: np.ndarray, y: np.ndarray) -> dict[str, np.ndarray]:
        x, u = self.structure.layout.split(np.asarray(z, float))
        c = self.config
        return {"x": x, "u": u, "y": np.rint(np.asarray(y)).astype(int).reshape(c.n_obstacles, c.n_steps, 4)}

    def groups(self) -> Groups:
        """One group per obstacle: the 4 N face binaries of box j (they share one dictionary)."""
        per = self.config.n_steps * 4
        return Groups(
            tuple(np.arange(per * j, per * (j + 1)) for j in range(self.config.n_obstacles)), kind="obstacle"
        )

    def config_dict(self) -> dict:
        return {"config": self.config.to_dict()}
