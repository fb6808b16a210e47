"""An independent feasibility checker for free-flyer trajectories.

It re-derives everything from the scene and the config's constants, with its own arithmetic,
and shares no matrices with :mod:`.problem`: a bug in the formulation cannot hide
itself here. Every solution coco counts as feasible passes :func:`verify`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.problem import Scene

#: Absolute tolerance in SI units (m, m/s, m/s^2). Interior-point solvers stop at ~1e-7-1e-6
#: relative accuracy; 1e-5 m is a hundredth of a millimetre, far below any physical margin.
TOL = 1e-5


@dataclass(frozen=True)
class Violation:
    kind: str  # "shape", "initial", "dynamics", "bounds", "input", "collision", "path", "terminal"
    index: tuple  # knot / step (and box) where it happens
    amount: float  # how far beyond the tolerance-free limit

    def __str__(self) -> str:
        return f"{self.kind} at {self.index}: {self.amount:.3g}"


#: face f of a box: ``_SIGN[f] * (p[_AXIS[f]] - box[f])`` is how far p lies inside it
_SIGN = np.array([1.0, -1.0, 1.0, -1.0])
_AXIS = np.array([0, 0, 1, 1])


def verify(config: FreeFlyerConfig, scene: Scene, x, u, tol: float = TOL) -> list[Violation]:
    """All violations of (x, u) against θ; an empty list means feasible within ``tol``.

    Every check's amounts are computed as whole arrays; a feasible trajectory (the usual case)
    returns after one comparison per check, and only a violated one is listed entry by entry."""
    n = config.n_steps
    x, u = np.asarray(x, float), np.asarray(u, float)
    if x.shape != (n + 1, 4) or u.shape != (n, 2):
        return [Violation("shape", (x.shape, u.shape), float("inf"))]
    if not (np.isfinite(x).all() and np.isfinite(u).all()):
        return [Violation("shape", ("non-finite",), float("inf"))]
    h = config.dt
    # Each check is an array of "how far beyond the limit"; > tol is a violation.
    initial = np.abs(x[0] - scene.x0).max(keepdims=True)  # (1,)
    x_prev = x[:-1]
    miss = np.empty((n, 4))  # the dynamics' prediction of knot t + 1, minus knot t + 1
    np.add(x_prev[:, :2] + h * x_prev[:, 2:], 0.5 * h * h * u, out=miss[:, :2])
    np.add(x_prev[:, 2:], h * u, out=miss[:, 2:])
    miss -= x[1:]
    dynamics = np.abs(miss, out=miss).max(axis=1)  # (n,)
    v, (px, py) = config.vel_max, config.pos_max
    limits = np.array([[0.0, 0.0, -v, -v], [px, py, v, v]])
    bounds = np.maximum(limits[0] - x, x - limits[1])  # (n + 1, 4)
    inputs = np.hypot(u[:, 0], u[:, 1]) - config.umax  # (n,)
    # A knot is clear of a box when it lies beyond at least one of its four faces: the depth
    # inside the box is the smallest of its four distances to the faces.
    depth = face_distances(x[1:, :2], scene.boxes).min(axis=-1)  # (n, n_obs)

    checks = [
        ("initial", initial, 0),
        ("dynamics", dynamics, 0),
        ("bounds", bounds, 0),
        ("input", inputs, 0),
        ("collision", depth, 1),  # row t is knot t + 1
    ]
    if getattr(config, "collision", "knots") == "path":
        checks.append(("path", path_depth(x, u, h, scene.boxes), 0))  # (segment, box)
    if getattr(config, "terminal", "free") == "rest":
        checks.append(("terminal", np.abs(x[-1:, 2:]).max(axis=1), n))
    if all(amount.max(initial=-np.inf) <= tol for _, amount, _ in checks):
        return []
    out: list[Violation] = []
    for kind, amount, offset in checks:
        for idx in zip(*np.nonzero(amount > tol)):
            where = (int(idx[0]) + offset, *(int(i) for i in idx[1:]))
            out.append(Violation(kind, where, float(amount[idx])))
    return out


def face_distances(p, boxes) -> np.ndarray:
    """(..., n_boxes, 4): how far each point of ``p`` (..., 2) lies inside each face of each box
    (x - x_min, x_max - x, y - y_min, y_max - y); the smallest of the four is the depth inside
    the box (negative: outside)."""
    p, b = np.asarray(p, float), np.asarray(boxes, float).reshape(-1, 4)
    # sign * (p - b) is b - p exactly where the sign is -1 (rounding is symmetric)
    return _SIGN * (p[..., None, _AXIS] - b)


_PAIRS = np.array([(i, j) for i in range(4) for j in range(i + 1, 4)])  # the 6 pairs of faces


def path_depth(x, u, dt: float, boxes) -> np.ndarray:
    """(n_steps, n_boxes): how deep the continuous path of each step gets inside each box
    (negative: the whole step stays outside). Exact wherever the step's bounding box reaches
    the box, and otherwise an upper bound that is still negative (minus the gap between them).

    Along a step of the zero-order hold every distance to a face is a quadratic in time, so the
    maximum of their minimum lies at an end, at a quadratic's vertex, or where two of them
    cross; all those times are tried. The bounding box of a step is its knots' hull widened by
    |u_axis| dt^2 / 8, the largest gap between the parabola and its chord.
    """
    x, u = np.asarray(x, float), np.asarray(u, float)
    b = np.asarray(boxes, float).reshape(-1, 4)
    m = len(b)
    p, v = x[:-1, :2], x[:-1, 2:]
    bulge = np.abs(u) * dt * dt / 8
    lo = np.minimum(p, x[1:, :2]) - bulge  # (n, 2)
    hi = np.maximum(p, x[1:, :2]) + bulge
    gap = np.maximum(b[None, :, 0::2] - hi[:, None], lo[:, None] - b[None, :, 1::2]).max(axis=2)  # (n, m)
    out = -gap
    near = np.flatnonzero(gap.ravel() <= 0)
    if not near.size:
        return out
    t, j = np.divmod(near, m)
    sign = np.array([1.0, -1.0, 1.0, -1.0])
    axis = np.array([0, 0, 1, 1])
    # distance to face f along the step: c + lin s + quad s^2 for s in [0, dt]: (k, 4)
    c = sign * (p[t][:, axis] - b[j])
    lin = sign * v[t][:, axis]
    quad = 0.5 * sign * u[t][:, axis]
    qa = quad[:, _PAIRS[:, 0]] - quad[:, _PAIRS[:, 1]]  # (k, 6): where two faces' distances cross
    qb = lin[:, _PAIRS[:, 0]] - lin[:, _PAIRS[:, 1]]
    qc = c[:, _PAIRS[:, 0]] - c[:, _PAIRS[:, 1]]
    with np.errstate(divide="ignore", invalid="ignore"):
        disc = np.sqrt(qb * qb - 4.0 * qa * qc)
        lone = -qc / qb
        both = (-qb[..., None] + np.array([1.0, -1.0]) * disc[..., None]) / (2.0 * qa[..., None])  # (k, 6, 2)
        roots = np.where((qa != 0)[..., None], both, lone[..., None])
        vertex = -lin[:, 0::2] / (2.0 * quad[:, 0::2])  # (k, 2): one per axis
    k = len(near)
    s = np.concatenate([np.zeros((k, 1)), np.full((k, 1), dt), vertex, roots.reshape(k, -1)], axis=1)
    s = np.where(np.isfinite(s), np.clip(s, 0.0, dt), 0.0)[:, None, :]  # (k, 1, T)
    dist = c[..., None] + lin[..., None] * s + quad[..., None] * s * s  # (k, 4, T)
    out[t, j] = dist.min(axis=1).max(axis=1)
    return out


def trajectory_cost(config: FreeFlyerConfig, scene: Scene, x, u) -> float:
    """The objective recomputed from (x, u), independent of any solver's epigraphs."""
    q, r = np.array(config.q_diag), np.array(config.r_diag)
    dx = np.asarray(x) - scene.xg
    u = np.asarray(u)
    if config.cost == "quadratic":
        return float(np.sum(dx * dx * q) + np.sum(u * u * r))
    return float(np.sum(np.sqrt(np.sum(dx * dx * q, axis=1))) + np.sum(np.sqrt(np.sum(u * u * r, axis=1))))
