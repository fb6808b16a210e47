"""The candidate contacts on the cylinder and their grasp maps G_j (6 x 3).

The construction is the authors' (StanfordASL/CoCo, ``manipulation/utils.py`` and
``manipulation/halton_sampling.py``), exactly, since every check compares qualities on it: heights
u_m = 2 linspace(0.025, 0.975, M) - 1, angles 2πk/K; point i = M k + m takes height u_m for
even k and u_{M-1-m} for odd k; its direction is perturbed by the Halton offsets of index
i + 1 in bases 2, 3, 5 (scaled by ``halton_scale``), normalised, and projected along its ray
onto the cylinder (top disk, bottom disk or side). Each contact frame has its third axis along
the inward normal; G_j = [R_j; [p_j]x R_j] maps a contact-frame force to a body wrench.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coco_core.systems.grasping.config import GraspConfig


def radical_inverse(index: int, base: int) -> float:
    """The Halton sequence value h_base(index) (index >= 1: h_2 = 0.5, 0.25, 0.75, ...)."""
    if index < 1:
        raise ValueError(f"the Halton index must be >= 1, got {index}")
    f, r, i = 1.0, 0.0, index
    while i > 0:
        f /= base
        r += f * (i % base)
        i //= base
    return r


def skew(v: np.ndarray) -> np.ndarray:
    """[v]x, the cross-product matrix."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def rotation_z_to(n: np.ndarray, authors: bool = True) -> np.ndarray:
    """The rotation taking e_z to the unit vector n (Rodrigues; the authors' formula).

    For n = -e_z the authors return diag(-1, -1, 1), which keeps e_z (see ``GraspConfig``);
    ``authors=False`` returns diag(1, -1, -1), which does take e_z to -e_z."""
    z = np.array([0.0, 0.0, 1.0])
    u = np.cross(z, n)
    s, c = np.linalg.norm(u), float(n @ z)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        return np.diag([-1.0, -1.0, 1.0]) if authors else np.diag([1.0, -1.0, -1.0])
    k = skew(u)
    return np.eye(3) + k + k @ k * (1.0 - c) / s**2


@dataclass(frozen=True, eq=False)
class Geometry:
    """points (n, 3), inward normals (n, 3), rotations R (n, 3, 3), grasp maps G (n, 6, 3),
    face (n,) in {"top", "bottom", "side"}, and V (6, n_dir), the wrench directions."""

    points: np.ndarray
    normals: np.ndarray
    R: np.ndarray
    G: np.ndarray
    face: tuple[str, ...]
    V: np.ndarray


def build_geometry(cfg: GraspConfig) -> Geometry:
    """The candidate contacts of ``cfg`` (deterministic: no random draw)."""
    M, K, h, r = cfg.n_heights, cfg.n_angles, cfg.height, cfg.radius
    heights = 2.0 * np.linspace(0.025, 0.975, M) - 1.0
    pts, nrm, rot, grasp, face = [], [], [], [], []
    for k in range(K):
        ang = 2.0 * np.pi * k / K
        for m in range(M):
            i = M * k + m
            U = heights[m] if k % 2 == 0 else heights[M - 1 - m]
            off = [cfg.halton_scale * radical_inverse(i + 1, b) for b in (2, 3, 5)]
            rho = np.sqrt(max(0.0, 1.0 - U * U))
            v = np.array([rho * np.cos(ang) + off[0], rho * np.sin(ang) + off[1], U + off[2]])
            v /= np.linalg.norm(v)
            vxy = float(np.hypot(v[0], v[1]))
            p = n = None
            if v[2] > 0:
                t = h / (2.0 * v[2])
                if t * vxy <= r:
                    p, n, f = t * v, np.array([0.0, 0.0, -1.0]), "top"
            elif v[2] < 0:
                t = -h / (2.0 * v[2])
                if t * vxy <= r:
                    p, n, f = t * v, np.array([0.0, 0.0, 1.0]), "bottom"
            if p is None:
                p, n, f = (r / vxy) * v, -np.array([v[0], v[1], 0.0]) / vxy, "side"
            R = rotation_z_to(n, authors=cfg.top_frame == "authors")
            pts.append(p)
            nrm.append(n)
            rot.append(R)
            grasp.append(np.vstack([R, skew(p) @ R]))
            face.append(f)
    V = np.hstack([np.eye(6), -np.eye(6)])[:, list(cfg.directions)]
    return Geometry(np.array(pts), np.array(nrm), np.array(rot), np.array(grasp), tuple(face), V)
