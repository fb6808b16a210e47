"""The free-flyer MICP as data: a validated scene and the formulation derived from it.

:class:`Formulation` is the single source of truth for the constraints. The SCIP model (its
:meth:`Formulation.standard_form` and :meth:`Formulation.vectors` through
:mod:`coco_core.generic.micp`), the pinned Clarabel problem (:mod:`.pinned`) and the cvxpy
view (:func:`Formulation.to_cvxpy`) all read its arrays; none of them types a constraint again.
The verifier (:mod:`.verify`) deliberately does not use it.

Variables are stacked as ``z = [x_0..x_N (4 each), u_0..u_{N-1} (2 each), epigraphs]``; the
epigraph block exists only for the ``norm`` cost. Constraints follow Clarabel's convention
``b - A z in K``; the binaries are y[j, t, f] for box j, step t = 0..N-1 and face f, y = 1
relaxing the face. Knot-only collision (the paper's): binary (j, t, f) constrains knot t + 1,
``G z <= h + m * y``. Path-safe collision: binary (j, t, f) constrains both ends of segment t
(knots t and t + 1), the face pushed out by ``config.path_margin``; every face row r then
reads ``G_r z <= h_r + m_r * y[row_bin[r]]``. Faces: 0 left of the box (p_x <= x_min),
1 right (p_x >= x_max), 2 below (p_y <= y_min), 3 above (p_y >= y_max).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from coco_core.systems.base import ScipEncoding, SocBlock, StandardForm, Vectors
from coco_core.systems.free_flyer.config import FreeFlyerConfig

N_FACES = 4
#: face f constrains ``SIGN[f] * p[AXIS[f]] <= SIGN[f] * box[f]``
FACE_AXIS = np.array([0, 0, 1, 1])
FACE_SIGN = np.array([1.0, -1.0, 1.0, -1.0])
#: Path-safe problem: the start may lie this far (m) inside a pushed-out face of the first
#: segment (a plan's own next knot, reached up to the convex solver's accuracy).
START_TOL = 1e-6
#: How SCIP receives the free-flyer's cones and cost: squared cones, and the quadratic cost as
#: one constraint on an epigraph. Every committed dataset was labelled under this model; another
#: encoding of the same problem can change which of several optima SCIP returns.
SCIP_ENCODING = ScipEncoding(cones="squared", quadratic="constraint")


def inside_boxes(boxes: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Boolean per box: the point p lies in the box's open interior (its boundary is outside)."""
    b = boxes
    return (b[:, 0] < p[0]) & (p[0] < b[:, 1]) & (b[:, 2] < p[1]) & (p[1] < b[:, 3])


def _as_array(name: str, value, shape: tuple[int | None, ...]) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric, got {value!r}") from exc
    if arr.size == 0 and shape[0] is None and len(shape) == 2:
        arr = arr.reshape(0, shape[1])
    if arr.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, arr.shape)):
        want = "x".join("n" if s is None else str(s) for s in shape)
        raise ValueError(f"{name} must have shape ({want}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf: {arr.tolist()}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Scene:
    """Problem parameters θ: start state, goal state and boxes ``[x_min, x_max, y_min, y_max]``.

    Validated on construction. Pass ``config`` to also check the scene against the table and
    velocity bounds (the sampler and the solvers always do).
    """

    x0: np.ndarray
    xg: np.ndarray
    boxes: np.ndarray
    config: FreeFlyerConfig | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "x0", _as_array("x0", self.x0, (4,)))
        object.__setattr__(self, "xg", _as_array("xg", self.xg, (4,)))
        object.__setattr__(self, "boxes", _as_array("boxes", self.boxes, (None, 4)))
        for j, (x_lo, x_hi, y_lo, y_hi) in enumerate(self.boxes):
            if not x_lo < x_hi:
                raise ValueError(f"boxes[{j}]: x_min ({x_lo}) must be < x_max ({x_hi})")
            if not y_lo < y_hi:
                raise ValueError(f"boxes[{j}]: y_min ({y_lo}) must be < y_max ({y_hi})")
        inside = self.boxes_containing(self.x0[:2])
        if inside.size:
            raise ValueError(f"x0 position {self.x0[:2].tolist()} is inside boxes {inside.tolist()}")
        if self.config is not None:
            self.check(self.config)

    @property
    def n_obstacles(self) -> int:
        return len(self.boxes)

    def boxes_containing(self, p: np.ndarray) -> np.ndarray:
        """Indices of the boxes whose open interior holds the point p."""
        return np.flatnonzero(inside_boxes(self.boxes, p))

    def check(self, config: FreeFlyerConfig) -> None:
        """Raise if the start or the goal lies off the table or beyond the velocity bounds, or
        if a box is not one the formulation can hold.

        Boxes (metres): each must overlap the table ``[0, pos_max[0]] x [0, pos_max[1]]`` (a box
        wholly off it is rejected: it constrains nothing, and is most often a unit error), and
        with a numeric ``big_m`` M, each face must lie within M of the whole table
        (``x_min >= pos_max[0] - M``, ``x_max <= M``, likewise in y), so that a relaxed face
        row ``SIGN * p <= h + M`` holds at every point of the table. Beyond that, a fixed M
        would cut off feasible trajectories: the scene would read as infeasible. The ``"tight"``
        M is computed per box and always holds; a numeric M below the table's extent (a test
        configuration: it does not hold even for boxes on the table) is not checked.
        """
        for name, state in (("x0", self.x0), ("xg", self.xg)):
            low = state < config.x_min - 1e-12
            high = state > config.x_max + 1e-12
            if low.any() or high.any():
                idx = int(np.flatnonzero(low | high)[0])
                what = ("p_x", "p_y", "v_x", "v_y")[idx]
                raise ValueError(
                    f"{name}[{idx}] ({what} = {state[idx]}) is outside the bounds "
                    f"[{config.x_min[idx]}, {config.x_max[idx]}]"
                )
        self._check_boxes(config)

    def _check_boxes(self, config: FreeFlyerConfig) -> None:
        px, py = config.pos_max
        table = f"[0, {px}] x [0, {py}] m"
        b = self.boxes
        off = (b[:, 0] >= px) | (b[:, 1] <= 0) | (b[:, 2] >= py) | (b[:, 3] <= 0)
        if off.any():
            j = int(np.flatnonzero(off)[0])
            raise ValueError(
                f"boxes[{j}] {b[j].tolist()} lies wholly outside the table {table}: remove it "
                "(coordinates are in metres)"
            )
        if config.big_m == "tight" or float(config.big_m) < max(px, py):
            return  # tight: always holds; an M below the table's extent holds for no box anyway
        m = float(config.big_m)
        # required M per face: faces 0/2 at the table's far side, faces 1/3 at its origin
        need = np.stack([px - b[:, 0], b[:, 1], py - b[:, 2], b[:, 3]], axis=1)
        bad = need > m
        if bad.any():
            j, f = (int(v[0]) for v in np.nonzero(bad))
            name = ("x_min", "x_max", "y_min", "y_max")[f]
            raise ValueError(
                f"boxes[{j}] {b[j].tolist()}: {name} = {b[j, f]} is more than big_m = {m:g} m from "
                f"the table {table}, so the big-M constraints would not hold; clip the box to the "
                "table (coordinates are in metres)"
            )

    def with_boxes(self, boxes: np.ndarray) -> Scene:
        return Scene(self.x0, self.xg, boxes, self.config)

    def to_dict(self) -> dict:
        return {"x0": self.x0.tolist(), "xg": self.xg.tolist(), "obstacles": self.boxes.tolist()}


@dataclass(frozen=True)
class Soc:
    """One second-order cone ``F z + g in SOC``: the first row bounds the norm of the rest."""

    F: sp.csc_matrix
    g: np.ndarray


def dynamics(config: FreeFlyerConfig) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold double integrator: A (4x4), B (4x2)."""
    dt, eye = config.dt, np.eye(2)
    A = np.block([[eye, dt * eye], [np.zeros((2, 2)), eye]])
    B = np.vstack([0.5 * dt**2 * eye, dt * eye])
    return A, B


class Layout:
    """Where each block of variables sits in z, for a config."""

    def __init__(self, config: FreeFlyerConfig):
        n, k = config.n_steps, config.n_knots
        self.n_x = 4 * k
        self.n_u = 2 * n
        self.n_epi = (k + n) if config.cost == "norm" else 0
        self.n_z = self.n_x + self.n_u + self.n_epi
        self.x = np.arange(self.n_x).reshape(k, 4)
        self.u = self.n_x + np.arange(self.n_u).reshape(n, 2)
        self.s = self.n_x + self.n_u + np.arange(k) if self.n_epi else np.arange(0)
        self.w = self.n_x + self.n_u + k + np.arange(n) if self.n_epi else np.arange(0)

    def split(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return z[self.x], z[self.u]


class Structure:
    """The scene-independent part of the formulation for (config, number of boxes)."""

    def __init__(self, config: FreeFlyerConfig, n_obstacles: int):
        self.config = config
        self.n_obstacles = n_obstacles
        self.layout = lay = Layout(config)
        self._form: StandardForm | None = None
        self._fixed: dict | None = None
        n, nz = config.n_steps, lay.n_z
        A, B = dynamics(config)

        # Equalities: x_0 = x0, then x_{t+1} - A x_t - B u_t = 0.
        rows = [sp.csr_matrix((np.ones(4), (np.arange(4), lay.x[0])), shape=(4, nz))]
        for t in range(n):
            blk = sp.lil_matrix((4, nz))
            blk[:, lay.x[t + 1]] = np.eye(4)
            blk[:, lay.x[t]] = -A
            blk[:, lay.u[t]] = -B
            rows.append(blk.tocsr())
        if config.terminal == "rest":  # v_N = 0
            rows.append(sp.csr_matrix((np.ones(2), (np.arange(2), lay.x[n, 2:])), shape=(2, nz)))
        self.A_eq = sp.vstack(rows).tocsc()

        # Variable bounds: the state box on every knot; inputs and epigraphs are free.
        self.lb = np.full(nz, -np.inf)
        self.ub = np.full(nz, np.inf)
        self.lb[lay.x] = config.x_min
        self.ub[lay.x] = config.x_max

        # Big-M rows: SIGN[f] * p_axis(knot) <= h + m y[row_bin]. Knot-only: one row per binary
        # (box j, step t, face f), on knot t + 1. Path-safe: two, ordered (j, t, f, end), on
        # knots t and t + 1.
        self.n_bin = n_bin = n_obstacles * n * N_FACES
        j, t, f = np.unravel_index(np.arange(n_bin), (n_obstacles, n, N_FACES))
        if config.collision == "path":
            self.row_bin = np.repeat(np.arange(n_bin), 2)
            self.row_knot = np.repeat(t, 2) + np.tile([0, 1], n_bin)
        else:
            self.row_bin, self.row_knot = np.arange(n_bin), t + 1
        n_rows = len(self.row_bin)
        self.row_face = f[self.row_bin]
        cols = lay.x[self.row_knot, FACE_AXIS[self.row_face]]
        self.G = sp.csc_matrix((FACE_SIGN[self.row_face], (np.arange(n_rows), cols)), shape=(n_rows, nz))
        # At least one face holds per (box, step): C y <= N_FACES - 1, one row per (box, step).
        self.C = sp.csr_matrix(
            (np.ones(n_bin), (np.arange(n_bin) // N_FACES, np.arange(n_bin))),
            shape=(n_bin // N_FACES, n_bin),
        )
        self.c_max = float(N_FACES - 1)

        # Cones: ||u_t|| <= umax, and for the norm cost the epigraphs of each term.
        self.socs: list[Soc] = []
        for t in range(n):
            F = sp.csc_matrix((np.ones(2), ([1, 2], lay.u[t])), shape=(3, nz))
            self.socs.append(Soc(F, np.array([config.umax, 0.0, 0.0])))
        self.P = sp.csc_matrix((nz, nz))
        self.q = np.zeros(nz)
        if config.cost == "quadratic":
            diag = np.zeros(nz)
            diag[lay.x] = 2.0 * np.array(config.q_diag)
            diag[lay.u] = 2.0 * np.array(config.r_diag)
            self.P = sp.diags(diag).tocsc()
        else:
            qh, rh = np.sqrt(config.q_diag), np.sqrt(config.r_diag)
            for k in range(config.n_knots):
                F = sp.csc_matrix(
                    (np.r_[1.0, qh], ([0, 1, 2, 3, 4], np.r_[lay.s[k], lay.x[k]])), shape=(5, nz)
                )
                self.socs.append(Soc(F, np.zeros(5)))  # offset -Q^1/2 xg set per scene
            for t in range(n):
                F = sp.csc_matrix((np.r_[1.0, rh], ([0, 1, 2], np.r_[lay.w[t], lay.u[t]])), shape=(3, nz))
                self.socs.append(Soc(F, np.zeros(3)))
            self.q[lay.s] = 1.0
            self.q[lay.w] = 1.0

    @property
    def n_binaries(self) -> int:
        return self.n_bin

    def standard_form(self, m_rows: np.ndarray | None = None) -> StandardForm:
        """The standard form over z and y: equalities, the face rows ``G z - m y <= h`` and
        then the cardinality rows ``C y <= c_max`` as inequalities, the cones, P. The big-M
        multiplies a variable, so it belongs to the form: a numeric ``big_m`` gives one form per
        structure (cached), the ``"tight"`` one a form per scene (``m_rows``: its M per face
        row) that shares the other matrices."""
        if m_rows is None:
            if self.config.big_m == "tight":
                raise ValueError(
                    "the free-flyer's standard form needs a numeric big_m ('tight' depends on the boxes)"
                )
            if self._form is None:
                self._form = self._standard_form(np.full(len(self.row_bin), float(self.config.big_m)))
            return self._form
        return self._standard_form(m_rows)

    def _standard_form(self, m_rows: np.ndarray) -> StandardForm:
        nz, n_rows, C = self.layout.n_z, len(self.row_bin), self.C
        if self._fixed is None:  # the matrices every scene shares, in the form's format
            self._fixed = dict(
                P=sp.csr_matrix(self.P),
                A_eq=sp.csr_matrix(self.A_eq),
                A_in=sp.vstack([self.G, sp.csr_matrix((C.shape[0], nz))], format="csr"),
                lb=self.lb,
                ub=self.ub,
                socs=tuple(SocBlock(F=sp.csr_matrix(c.F)) for c in self.socs),
            )
        # B_in: -m at (face row r, its binary), then the cardinality rows C
        B_in = sp.csr_matrix(
            (
                np.r_[-np.asarray(m_rows, float), C.data],
                np.r_[self.row_bin, C.indices],
                np.r_[np.arange(n_rows), n_rows + C.indptr],
            ),
            shape=(n_rows + C.shape[0], self.n_bin),
        )
        return StandardForm(n_z=nz, n_y=self.n_bin, B_in=B_in, scip=SCIP_ENCODING, **self._fixed)

    def face_rhs(self, h: np.ndarray, m: np.ndarray, y) -> np.ndarray:
        """Right-hand side of every face row for binaries y (numbers, or a cvxpy expression)."""
        if isinstance(y, np.ndarray):
            return h + m * y[self.row_bin]
        import cvxpy as cp

        if self.config.collision == "knots":
            return h + cp.multiply(m, y)
        n_rows = len(self.row_bin)
        spread = sp.csr_matrix(
            (np.ones(n_rows), (np.arange(n_rows), self.row_bin)), shape=(n_rows, self.n_bin)
        )
        return h + cp.multiply(m, spread @ y)

    def cvxpy_model(self, b_eq, rhs, q, soc_g, c0, extra: list):
        """The cvxpy model over these arrays (or Parameters); ``rhs`` is the faces' h + M y."""
        import cvxpy as cp

        z = cp.Variable(self.layout.n_z)
        lo, hi = np.isfinite(self.lb), np.isfinite(self.ub)
        cons = [self.A_eq @ z == b_eq, z[lo] >= self.lb[lo], z[hi] <= self.ub[hi], self.G @ z <= rhs]
        cons += [cp.SOC(c.F[0] @ z + g[0], c.F[1:] @ z + g[1:]) for c, g in zip(self.socs, soc_g)]
        objective = q @ z + c0
        if self.P.nnz:
            objective = objective + 0.5 * cp.quad_form(z, self.P)
        return cp.Problem(cp.Minimize(objective), cons + extra), z


class Formulation:
    """The MICP of one scene: a :class:`Structure` plus the scene-dependent vectors."""

    def __init__(self, config: FreeFlyerConfig, scene: Scene, structure: Structure | None = None):
        if scene.config is not config and scene.config != config:
            scene.check(config)  # a scene built with this config was checked on construction
        self.config, self.scene = config, scene
        if structure is None:
            structure = Structure(config, scene.n_obstacles)
        elif structure.config != config or structure.n_obstacles != scene.n_obstacles:
            raise ValueError("structure was built for another config or number of boxes")
        self.structure = s = structure
        self.layout = s.layout
        self.b_eq = np.zeros(s.A_eq.shape[0])
        self.b_eq[:4] = scene.x0
        # Scene-dependent cost: quadratic linear term, or the norm cones' offsets.
        self.q = s.q.copy()
        self.c0 = 0.0
        self.soc_g = [c.g.copy() for c in s.socs]
        Qd = np.array(config.q_diag)
        if config.cost == "quadratic":
            self.q[s.layout.x] = -2.0 * Qd * scene.xg
            self.c0 = config.n_knots * float(scene.xg @ (Qd * scene.xg))
        else:
            for k in range(config.n_knots):
                self.soc_g[config.n_steps + k][1:] = -np.sqrt(Qd) * scene.xg
        #: per binary (box, step, face): the face's right-hand side and big-M
        self.h_bin, self.m_bin = face_offsets(config, scene.boxes)
        #: per face row (the same arrays for the knot-only problem)
        self.h, self.m = self.h_bin[s.row_bin], self.m_bin[s.row_bin]
        if config.collision == "path":  # the start is given: allow it START_TOL inside
            self.h = self.h + np.where(s.row_knot == 0, START_TOL, 0.0)

    def standard_form(self) -> StandardForm:
        """The structure's standard form (its own per scene for the ``"tight"`` big-M)."""
        s = self.structure
        return s.standard_form(None if self.config.big_m != "tight" else self.m)

    def vectors(self) -> Vectors:
        """The scene's vectors of :meth:`standard_form`: x0, the faces' h then c_max, the cost."""
        s = self.structure
        b_in = np.r_[self.h, np.full(s.C.shape[0], s.c_max)]
        return Vectors(q=self.q, b_eq=self.b_eq, b_in=b_in, soc_g=tuple(self.soc_g), c=self.c0)

    def cost(self, z: np.ndarray) -> float:
        """Objective value at z (for the norm cost, at the epigraphs' values)."""
        s = self.structure
        return float(0.5 * z @ (s.P @ z) + self.q @ z + self.c0)

    def to_cvxpy(self, y: np.ndarray | None = None):
        """A readable cvxpy model of the same problem: the MICP, or with y pinned (for tests)."""
        import cvxpy as cp

        s = self.structure
        binary = y is None
        yv = cp.Variable(s.n_binaries, boolean=True) if binary else np.asarray(y, float).ravel()
        rhs = s.face_rhs(self.h, self.m, yv)
        prob, z = s.cvxpy_model(
            self.b_eq, rhs, self.q, self.soc_g, self.c0, [s.C @ yv <= s.c_max] if binary else []
        )
        return prob, z, yv


def cvxpy_pinned(structure: Structure):
    """The pinned problem through cvxpy with Parameters (DPP: ``h + M y`` is one Parameter),
    built once; ``solve(form, y) -> (status, cost)``. For comparisons, not the hot path."""
    import cvxpy as cp

    s = structure
    b_eq, rhs, q = cp.Parameter(s.A_eq.shape[0]), cp.Parameter(s.G.shape[0]), cp.Parameter(s.layout.n_z)
    g = [cp.Parameter(c.F.shape[0]) for c in s.socs]
    prob, _ = s.cvxpy_model(b_eq, rhs, q, g, 0.0, [])

    def solve(form: Formulation, y: np.ndarray) -> tuple[str, float]:
        y = np.asarray(y, float).ravel()
        b_eq.value, q.value, rhs.value = form.b_eq, form.q, s.face_rhs(form.h, form.m, y)
        for gi, val in zip(g, form.soc_g):
            gi.value = val
        prob.solve(solver="CLARABEL")
        return prob.status, (np.nan if prob.value is None else prob.value + form.c0)

    return solve


def face_table(config: FreeFlyerConfig, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Right-hand side h and big-M m of each box's four faces, (n_obs, 4) each: the same for
    every step (the path-safe problem's faces pushed out by ``config.path_margin``).
    :func:`face_offsets` spreads them over the steps; the pinned problem reads them as they are."""
    boxes = np.asarray(boxes, float).reshape(-1, 4)
    h_face = FACE_SIGN * boxes - config.path_margin  # (n_obs, 4): x_min, -x_max, y_min, -y_max
    if config.big_m == "tight":
        # Largest SIGN*p - h over the table: faces 0, 2 at p = pos_max, faces 1, 3 at p = 0.
        p_far = np.array([config.pos_max[0], 0.0, config.pos_max[1], 0.0])
        m_face = FACE_SIGN * p_far - h_face
        m_face = np.maximum(m_face, 1e-3)
    else:
        m_face = np.full_like(h_face, float(config.big_m))
    return h_face, m_face


def face_offsets(config: FreeFlyerConfig, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Right-hand side h and big-M m of every binary's face, in (box, step, face) order (the
    path-safe problem's faces pushed out by ``config.path_margin``)."""
    h_face, m_face = face_table(config, boxes)
    reps = (1, config.n_steps, 1)
    h = np.tile(h_face[:, None, :], reps).ravel()
    m = np.tile(m_face[:, None, :], reps).ravel()
    return h, m
