"""The verifier as first written (before issue 16 made it faster): per-check loops, no early
exit. The tests hold :mod:`coco_core.systems.free_flyer.verify` to exactly these results."""

from __future__ import annotations

import numpy as np

from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.problem import Scene
from coco_core.systems.free_flyer.verify import TOL, Violation


def verify(config: FreeFlyerConfig, scene: Scene, x, u, tol: float = TOL) -> list[Violation]:
    """All violations of (x, u) against θ; an empty list means feasible within ``tol``."""
    n = config.n_steps
    x, u = np.asarray(x, float), np.asarray(u, float)
    if x.shape != (n + 1, 4) or u.shape != (n, 2):
        return [Violation("shape", (x.shape, u.shape), float("inf"))]
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
        return [Violation("shape", ("non-finite",), float("inf"))]
    h = config.dt
    # Each check is an array of "how far beyond the limit"; > tol is a violation.
    initial = np.max(np.abs(x[0] - scene.x0), keepdims=True)  # (1,)
    p_next = x[:-1, :2] + h * x[:-1, 2:] + 0.5 * h * h * u
    v_next = x[:-1, 2:] + h * u
    dynamics = np.max(np.abs(np.hstack([p_next, v_next]) - x[1:]), axis=1)  # (n,)
    lo = np.array([0.0, 0.0, -config.vel_max, -config.vel_max])
    hi = np.array([config.pos_max[0], config.pos_max[1], config.vel_max, config.vel_max])
    bounds = np.maximum(lo - x, x - hi)  # (n + 1, 4)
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
    p, b = np.asarray(p, float)[..., None, :], np.asarray(boxes, float).reshape(-1, 4)
    return np.stack(
        [p[..., 0] - b[:, 0], b[:, 1] - p[..., 0], p[..., 1] - b[:, 2], b[:, 3] - p[..., 1]], axis=-1
    )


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
