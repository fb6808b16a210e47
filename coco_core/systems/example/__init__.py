"""A minimal system to copy when bringing your own MICP: a sparse projection.

Given a target θ = p in [-1, 1]^n, choose at most ``k`` coordinates to switch on (y_i = 1,
paying ``price`` each) and a point z in the ball ||z|| <= ``radius`` that is zero on the
switched-off coordinates, minimising 1/2 ||z - p||^2 + price * sum(y):

    min 1/2 z'z - p'z + 1/2 p'p + price 1'y
    s.t. -M y_i <= z_i <= M y_i,  1'y <= k,  (radius, z) in SOC,  y in {0, 1}^n.

It exercises every part of the standard form (a binaries-only row, big-M rows, a cone) in
a problem small enough to solve by hand: for a fixed y the optimum is p restricted to the
switched-on coordinates, scaled into the ball, which is what the tests compare against.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import scipy.sparse as sp

from coco_core.systems import register
from coco_core.systems.base import Param, SocBlock, StandardForm, System, Theta, Vectors, Verdict, rng_for


@dataclass(frozen=True)
class ExampleConfig:
    n: int = 4
    k: int = 2
    price: float = 0.05
    radius: float = 1.2

    def __post_init__(self) -> None:
        if not (1 <= self.k <= self.n):
            raise ValueError(f"k must be in 1..n = {self.n}, got {self.k}")
        if self.radius <= 0 or self.price < 0:
            raise ValueError(f"radius must be > 0 and price >= 0, got {self.radius}, {self.price}")


class Example(System):
    name = "example"

    def __init__(self, **config):
        self.config = c = ExampleConfig(**config)
        n, big_m = c.n, c.radius  # |z_i| <= ||z|| <= radius: the tightest M
        eye = sp.identity(n, format="csr")
        A_in = sp.vstack([eye, -eye, sp.csr_matrix((1, n))])
        B_in = sp.vstack([-big_m * eye, -big_m * eye, sp.csr_matrix(np.ones((1, n)))])
        cone = SocBlock(F=sp.vstack([sp.csr_matrix((1, n)), eye]))
        self._b_in = np.r_[np.zeros(2 * n), c.k]
        self._form = StandardForm(
            n_z=n, n_y=n, P=eye, A_in=A_in, B_in=B_in, socs=(cone,), r=np.full(n, c.price)
        )

    @property
    def params(self) -> tuple[Param, ...]:
        return (Param("p", (self.config.n,)),)

    @property
    def form(self) -> StandardForm:
        return self._form

    def vectors(self, theta: Theta) -> Vectors:
        p = np.asarray(theta["p"], float)
        g = np.r_[self.config.radius, np.zeros(self.config.n)]
        return Vectors(q=-p, b_eq=np.zeros(0), b_in=self._b_in, soc_g=(g,), c=0.5 * float(p @ p))

    def sample(self, seed: int, index: int) -> Theta:
        return {"p": rng_for(seed, index).uniform(-1, 1, self.config.n)}

    def check_theta(self, theta: dict) -> Theta:
        out = self.check_shapes(theta)
        if np.any(np.abs(out["p"]) > 1):
            raise ValueError(f"p must lie in [-1, 1]^{self.config.n}, got {out['p'].tolist()}")
        return out

    def verify(self, theta: Theta, z: np.ndarray, y: np.ndarray, tol: float = 1e-6) -> Verdict:
        c = self.config
        z, y = np.asarray(z, float), np.asarray(y, float)
        if z.shape != (c.n,) or y.shape != (c.n,) or np.any((y != 0) & (y != 1)):
            return Verdict(False, np.inf, "shape or non-binary y")
        off = np.abs(z[y < 0.5]).max(initial=0.0)
        ball = np.linalg.norm(z) - c.radius
        count = y.sum() - c.k
        worst = max(off, ball, count)
        if worst > tol:
            return Verdict(False, worst, f"off-coordinate {off:.3g}, ball {ball:.3g}, count {count:g}")
        return Verdict(True, max(worst, 0.0))

    def cost(self, theta: Theta, z: np.ndarray, y: np.ndarray) -> float:
        return float(0.5 * np.sum((np.asarray(z) - theta["p"]) ** 2) + self.config.price * np.sum(y))

    def decode(self, z: np.ndarray, y: np.ndarray) -> dict[str, np.ndarray]:
        return {"z": np.asarray(z, float), "y": np.rint(np.asarray(y)).astype(int)}

    def config_dict(self) -> dict:
        return asdict(self.config)


register("example", Example)
