"""Configuration of the cart-pole with soft walls: one frozen dataclass, the authors' values
(their repository, StanfordASL/CoCo: ``cartpole/cartpole.py``, ``cartpole/config/default.p``)
as defaults."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from coco_core import checks


@dataclass(frozen=True)
class CartPoleConfig(checks.Plain):
    """State x = [cart position, pole angle, cart velocity, angular velocity]; input
    u = [cart force, left-wall force, right-wall force]. Linearised about the upright pole,
    forward Euler with step ``dt``; walls at ``±wall_distance`` from the track's centre, a
    spring ``stiffness`` and a damper ``damping`` that only push (soft contact).

    ``x_max`` bounds |x| at every knot, ``uc_max`` the cart force. The cost is
    sum_k (x_k - xg)' (q I) (x_k - xg) over all knots plus sum_k r u_c,k^2 (wall forces are
    free). ``goal`` is xg when θ does not give one; ``sample_goal`` draws xg too (uniform
    over ``goal_scale`` times the state box).
    """

    n_steps: int = 10
    dt: float = 0.05
    cart_mass: float = 1.0
    pole_mass: float = 1.0
    pole_length: float = 1.0
    gravity: float = 10.0
    stiffness: float = 100.0
    damping: float = 30.0
    wall_distance: float = 0.5
    x_max: tuple[float, float, float, float] = (0.5, math.pi / 8, 2.0, 1.0)
    uc_max: float = 2.0
    q: float = 10.0
    r: float = 1.0
    goal: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    sample_goal: bool = False
    goal_scale: float = 0.5

    def __post_init__(self) -> None:
        put = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 - frozen dataclass
        put("n_steps", checks.integer("n_steps", self.n_steps, 1))
        for name in ("dt", "cart_mass", "pole_mass", "pole_length", "gravity", "uc_max", "q"):
            v = checks.number(name, getattr(self, name), 0.0)
            if v <= 0:
                raise ValueError(f"{name} must be > 0, got {v}")
            put(name, v)
        for name in ("stiffness", "damping", "wall_distance", "r", "goal_scale"):
            put(name, checks.number(name, getattr(self, name), 0.0))
        put("sample_goal", checks.flag("sample_goal", self.sample_goal))
        for name in ("x_max", "goal"):
            v = tuple(float(checks.number(f"{name}[{i}]", e)) for i, e in enumerate(getattr(self, name)))
            if len(v) != 4:
                raise ValueError(f"{name} must have 4 entries (x, θ, v, ω), got {len(v)}")
            put(name, v)
        if min(self.x_max) <= 0:
            raise ValueError(f"x_max entries must be > 0, got {self.x_max}")
        if np.any(np.abs(self.goal) > np.array(self.x_max)):
            raise ValueError(f"goal {self.goal} lies outside the state box ±{self.x_max}")

    @property
    def n_knots(self) -> int:
        return self.n_steps + 1

    @property
    def box(self) -> np.ndarray:
        return np.array(self.x_max)

    def continuous(self) -> tuple[np.ndarray, np.ndarray]:
        """The linearised continuous-time model (A 4x4, B 4x3): cart acceleration and pole
        angular acceleration from the pole angle, the cart force and the wall forces (the
        left wall pushes the pole's tip to the right: -1 on θ'')."""
        mc, mp, ell, g = self.cart_mass, self.pole_mass, self.pole_length, self.gravity
        A = np.zeros((4, 4))
        A[0, 2] = A[1, 3] = 1.0
        A[2, 1] = g * mp / mc
        A[3, 1] = g * (mc + mp) / (ell * mc)
        B = np.zeros((4, 3))
        B[2, 0] = 1.0 / mc
        B[3, 0] = 1.0 / (ell * mc)
        B[3, 1], B[3, 2] = -1.0 / (ell * mp), 1.0 / (ell * mp)
        return A, B

    def big_m(self) -> dict[str, tuple[float, float]]:
        """The tightest bounds of penetration δ, its rate δ̇ and the spring-damper force
        κδ + νδ̇ over the state box (the same for both walls by symmetry)."""
        xm, thm, vm, wm = self.x_max
        ell, d = self.pole_length, self.wall_distance
        delta = (-xm - ell * thm - d, xm + ell * thm - d)
        ddelta = (-vm - ell * wm, vm + ell * wm)
        k, nu = self.stiffness, self.damping
        force = (k * delta[0] + nu * ddelta[0], k * delta[1] + nu * ddelta[1])
        return {"delta": delta, "ddelta": ddelta, "force": force}
