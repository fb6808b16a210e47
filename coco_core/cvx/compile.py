"""A cvxpy problem compiled once into the standard form of :mod:`coco_core.systems.base`.

cvxpy's own reductions (``Dcp2Cone`` with the quadratic objective kept, ``CvxAttr2Constr``,
``ConeMatrixStuffing``) turn the problem into ``minimise 1/2 x'Px + q(θ)'x + d(θ) s.t.
A x + b(θ) in K``, K a product of zero, nonnegative and second-order cones. Everything that
multiplies a variable must be fixed: θ may enter only q, d and b. The maps θ -> q, d, b are
affine (that is what DPP means) and are read off once, at θ = 0 and at each unit vector, so
solving needs numpy alone. The columns of x split into the continuous z and the binaries y;
rows with one continuous entry, no binary and a fixed right-hand side become bounds.

Whatever the standard form cannot take is a ValueError that names the constraint or term.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from coco_core.systems.base import SocBlock, StandardForm

#: the largest violation (cvxpy's ``violation()``, in the problem's own units) of any
#: constraint at a point the front door calls feasible
VIOLATION_TOL = 1e-5


@dataclass(frozen=True)
class ParamMap:
    """θ as one flat vector: each Parameter's value raveled in C order, in ``names`` order."""

    names: tuple[str, ...]
    shapes: tuple[tuple[int, ...], ...]

    @property
    def sizes(self) -> tuple[int, ...]:
        return tuple(int(np.prod(s, dtype=int)) for s in self.shapes)

    @property
    def size(self) -> int:
        return int(sum(self.sizes))


@dataclass(frozen=True, eq=False)
class Affine:
    """``v(θ) = v0 + M @ θ`` (M sparse, None when v is fixed)."""

    v0: np.ndarray
    M: sp.csr_matrix | None

    def __call__(self, th: np.ndarray) -> np.ndarray:
        return self.v0.copy() if self.M is None else self.v0 + self.M @ th


@dataclass(frozen=True, eq=False)
class Compiled:
    """The standard form of a cvxpy problem and the maps around it."""

    form: StandardForm
    params: ParamMap
    q: Affine  # cost on z
    c: Quadratic  # the constant
    b_eq: Affine
    b_in: Affine
    soc_g: tuple[Affine, ...]
    z_cols: np.ndarray  # columns of cvxpy's x that are z, in z order
    y_cols: np.ndarray  # columns of cvxpy's x that are y, in y order
    n_x: int
    #: per user Variable (by name): its shape and the x column of each entry (C order)
    variables: dict[str, tuple[tuple[int, ...], np.ndarray]]
    sha256: str  # of the standard form and the maps: a model names the problem it was trained for

    def x_of(self, z: np.ndarray, y: np.ndarray) -> np.ndarray:
        x = np.empty(self.n_x)
        x[self.z_cols] = z
        x[self.y_cols] = y
        return x


def _reductions(problem):
    import cvxpy as cp
    from cvxpy.reductions.chain import Chain
    from cvxpy.reductions.cvx_attr2constr import CvxAttr2Constr
    from cvxpy.reductions.dcp2cone.cone_matrix_stuffing import ConeMatrixStuffing
    from cvxpy.reductions.dcp2cone.dcp2cone import Dcp2Cone
    from cvxpy.reductions.flip_objective import FlipObjective

    steps = [] if isinstance(problem.objective, cp.Minimize) else [FlipObjective()]
    steps += [Dcp2Cone(quad_obj=True), CvxAttr2Constr(reduce_bounds=True), ConeMatrixStuffing(quad_obj=True)]
    return Chain(problem, steps)


def _label(c) -> str:
    text = str(c)
    return text if len(text) <= 120 else text[:117] + "..."


def _unique(leaves, kind: str) -> None:
    """θ and the answer are keyed by name: two leaves may not share one."""
    seen: dict[str, object] = {}
    for leaf in leaves:
        if seen.setdefault(leaf.name(), leaf) is not leaf:
            raise ValueError(f"two {kind}s are named {leaf.name()!r}: {kind} names must be unique")


def check_problem(problem) -> None:
    """Raise ValueError naming what the standard form cannot take (before compiling)."""
    import cvxpy as cp

    if not isinstance(problem, cp.Problem):
        raise ValueError(f"CoCo takes a cvxpy.Problem, got {type(problem).__name__}")
    for p in problem.parameters():
        if getattr(p, "_name", None) in (None, f"param{p.id}"):  # cvxpy names unnamed ones param<id>
            raise ValueError(
                f"a Parameter of shape {p.shape} has no name: give every Parameter a unique name, "
                "e.g. cp.Parameter(4, name='x0') (θ values are passed by name)"
            )
    _unique(problem.parameters(), "Parameter")
    _unique(problem.variables(), "Variable")
    if not problem.parameters():
        raise ValueError(
            "the problem has no Parameter: CoCo learns a map from parameter values to strategies"
        )
    for v in problem.variables():
        if v.attributes.get("integer"):
            raise ValueError(
                f"variable {v.name()!r} is integer: the standard form takes binaries only "
                "(boolean=True); write a bounded integer as a sum of weighted binaries"
            )
        for attr in ("PSD", "NSD", "symmetric", "diag", "hermitian", "complex", "imag", "sparsity"):
            if v.attributes.get(attr):
                raise ValueError(
                    f"variable {v.name()!r} has attribute {attr}, which the front door does not take"
                )
    if not any(v.attributes.get("boolean") for v in problem.variables()):
        raise ValueError("the problem has no boolean Variable: it is convex, solve it with cvxpy directly")
    if not problem.objective.is_dcp():
        raise ValueError(f"the objective {_label(problem.objective)} is not convex (DCP)")
    for c in problem.constraints:
        if not c.is_dcp():
            raise ValueError(f"constraint {_label(c)} is not convex (DCP)")
    if not problem.objective.is_dcp(dpp=True):
        raise ValueError(
            f"the objective {_label(problem.objective)} is not DPP: parameters must enter affinely"
        )
    for c in problem.constraints:
        if not c.is_dcp(dpp=True):
            raise ValueError(f"constraint {_label(c)} is not DPP: parameters must enter affinely")


def _set_params(params: list, th: np.ndarray, pmap: ParamMap) -> None:
    k = 0
    for p, shape, n in zip(params, pmap.shapes, pmap.sizes):
        p.value = th[k : k + n].reshape(shape)
        k += n


def _evaluate(pp, params, pmap: ParamMap, th: np.ndarray):
    _set_params(params, th, pmap)
    P, q, d, A, b = pp.apply_parameters(quad_obj=True, keep_zeros=True)
    return sp.csc_matrix(P), np.asarray(q, float), float(d), sp.csc_matrix(A), np.asarray(b, float)


def _probe(params, pmap: ParamMap):
    """Unit θ values that each Parameter's attributes accept (a nonneg parameter takes +1; a
    nonpos one -1): the probes of the affine maps."""
    signs = []
    for p in params:
        neg = bool(p.attributes.get("nonpos") or p.attributes.get("neg"))
        signs.append(-1.0 if neg else 1.0)
    return signs


def _sparse_diff(a, b) -> sp.csr_matrix:
    d = sp.csr_matrix(a - b)
    d.eliminate_zeros()
    return d


def _culprit(problem, param) -> str:
    """The constraint (or the objective) in which ``param`` multiplies a variable."""
    import cvxpy as cp

    for c in problem.constraints:
        if param in c.parameters():
            sub = cp.Problem(cp.Minimize(0), [c])
            if _multiplies(sub, param):
                return f"constraint {_label(c)}"
    return f"the objective {_label(problem.objective)}"


def _multiplies(problem, param) -> bool:
    """Whether ``param`` changes a matrix entry of ``problem``'s conic form."""
    pp, _ = _reductions(problem).apply(problem)
    params = problem.parameters()
    saved = {p: p.value for p in params}
    try:
        for p in params:
            p.value = np.zeros(p.shape)
        A0 = sp.csc_matrix(pp.apply_parameters(quad_obj=True, keep_zeros=True)[3])
        param.value = np.full(param.shape, -1.0 if param.attributes.get("nonpos") else 1.0)
        A1 = sp.csc_matrix(pp.apply_parameters(quad_obj=True, keep_zeros=True)[3])
        return _sparse_diff(A1, A0).nnz > 0
    finally:
        for p, v in saved.items():
            p.value = v


def compile_problem(problem) -> Compiled:
    """The standard form of ``problem`` (see the module docstring); raises ValueError naming
    what it cannot take. Parameter values already set on the problem are restored."""
    check_problem(problem)
    params = sorted(problem.parameters(), key=lambda p: p.name())
    pmap = ParamMap(tuple(p.name() for p in params), tuple(tuple(p.shape) for p in params))
    saved = [p.value for p in params]
    try:
        return _compile(problem, params, pmap)
    finally:
        for p, v in zip(params, saved):
            p.value = v


def _compile(problem, params, pmap: ParamMap) -> Compiled:
    from cvxpy.constraints import SOC, NonNeg, Zero

    chain = _reductions(problem)
    try:
        pp, inverse = chain.apply(problem)
    except Exception as exc:  # noqa: BLE001 - cvxpy's reason, as a ValueError
        raise ValueError(f"cvxpy could not reduce the problem to conic form: {exc}") from None
    n_th, n_x = pmap.size, pp.x.size

    # ---- the affine maps, probed at θ = 0 and each unit vector
    th0 = np.zeros(n_th)
    P0, q0, d0, A0, b0 = _evaluate(pp, params, pmap, th0)
    signs = _probe(params, pmap)
    Q, D, B = [], [], []
    k = 0
    for i, (p, n) in enumerate(zip(params, pmap.sizes)):
        for _ in range(n):
            e = th0.copy()
            e[k] = signs[i]
            P1, q1, d1, A1, b1 = _evaluate(pp, params, pmap, e)
            if _sparse_diff(A1, A0).nnz or _sparse_diff(P1, P0).nnz:
                raise ValueError(
                    f"parameter {p.name()!r} multiplies a variable in {_culprit(problem, p)}: "
                    "parameters may enter only right-hand sides, linear costs and constants"
                )
            Q.append((q1 - q0) * signs[i])
            D.append((d1 - d0) * signs[i])
            B.append((b1 - b0) * signs[i])
            k += 1
    conic = _Conic(
        P=P0.toarray(),
        q0=q0,
        Q=np.stack(Q, axis=1) if Q else np.zeros((n_x, 0)),
        d0=d0,
        D=np.array(D, float),
        H=np.zeros((n_th, n_th)),
        A=A0.toarray(),
        b0=b0,
        B=np.stack(B, axis=1) if B else np.zeros((len(b0), 0)),
        kind=np.empty(len(b0), object),
    )

    # ---- rows by cone
    socs, row = [], 0
    for con in pp.constraints:
        size = int(con.size)
        if isinstance(con, (Zero, NonNeg)):
            conic.kind[row : row + size] = "zero" if isinstance(con, Zero) else "nonneg"
        elif isinstance(con, SOC):
            conic.kind[row : row + size] = "soc"
            socs.extend(_soc_rows(con, row))
        else:
            raise ValueError(
                f"the problem needs a cone of type {type(con).__name__} (from a PSD, exponential or "
                "power atom): the standard form takes linear, quadratic and second-order-cone constraints"
            )
        row += size
    if row != len(b0):
        raise ValueError(f"internal: {row} cone rows for {len(b0)} matrix rows")

    # ---- each user variable's entries in x: its own columns, or those of the variable that
    # CvxAttr2Constr put in its place (same shape, same values, its attributes as rows)
    from cvxpy.reductions.cvx_attr2constr import CvxAttr2Constr

    boolean = np.zeros(n_x, bool)
    for (i,) in pp.x.boolean_idx:
        boolean[int(i)] = True
    id2new: dict = {}
    for reduction, data in zip(chain.reductions, inverse):
        if isinstance(reduction, CvxAttr2Constr) and data:
            id2new = data[0]
    variables = {}
    for v in problem.variables():
        new = id2new.get(v.id, v)
        if new.id not in pp.var_id_to_col or tuple(new.shape) != tuple(v.shape):
            raise ValueError(f"variable {v.name()!r}: cvxpy's reductions do not map it to columns")
        cols = pp.var_id_to_col[new.id] + np.arange(v.size)  # x is column-major per variable
        cols = cols.reshape(v.shape, order="F") if v.shape else cols.reshape(())
        variables[v.name()] = (tuple(v.shape), np.asarray(cols, int).ravel())

    # ---- presolve: cvxpy's auxiliary columns that the standard form does not need
    user = np.zeros(n_x, bool)
    for _, cols in variables.values():
        user[cols] = True
    alive_cols = _presolve(conic, protected=user | boolean, boolean=boolean)
    alive_rows = np.flatnonzero(conic.alive_rows)
    remap = np.full(len(conic.b0), -1)
    remap[alive_rows] = np.arange(len(alive_rows))
    socs = [remap[rs] for rs in socs]
    P, A = conic.P, conic.A[alive_rows]
    b0, Bm, kind = conic.b0[alive_rows], conic.B[alive_rows], conic.kind[alive_rows]
    q0, Qm = conic.q0, conic.Q

    # ---- columns: binaries and continuous
    y_cols = np.flatnonzero(boolean)
    z_cols = np.array([c for c in alive_cols if not boolean[c]], int)
    if np.any(P[np.ix_(y_cols, z_cols)]):
        raise ValueError("the objective multiplies a binary by a continuous variable (a nonconvex term)")
    Pyy = P[np.ix_(y_cols, y_cols)]
    if np.any(Pyy - np.diag(np.diag(Pyy))):
        raise ValueError(
            "the objective multiplies two binaries (y_i y_j): write the product with a new binary"
        )
    if np.any(Qm[y_cols]):
        j = int(np.flatnonzero(np.any(Qm[y_cols] != 0, axis=0))[0])
        raise ValueError(
            f"the cost of a binary depends on parameter {_param_of(pmap, j)!r}: the standard form "
            "needs fixed binary costs (move the term onto a continuous copy z = y)"
        )
    r = q0[y_cols] + 0.5 * np.diag(Pyy)  # y_i^2 = y_i for binaries
    eq = np.flatnonzero(kind == "zero")
    ineq = np.flatnonzero(kind == "nonneg")

    # inequality rows that are simple bounds: one continuous entry, no binary, fixed rhs
    lb, ub = np.full(len(z_cols), -np.inf), np.full(len(z_cols), np.inf)
    zpos = np.full(n_x, -1)
    zpos[z_cols] = np.arange(len(z_cols))
    keep = []
    for i in ineq:
        cols = np.flatnonzero(A[i])
        if len(cols) == 1 and not boolean[cols[0]] and not np.any(Bm[i]):
            j, a = zpos[cols[0]], A[i, cols[0]]
            bound = -b0[i] / a  # a x + b >= 0
            if a > 0:
                lb[j] = max(lb[j], bound)
            else:
                ub[j] = min(ub[j], bound)
        else:
            keep.append(i)
    ineq = np.array(keep, int)
    if np.any(lb > ub + 1e-9 * np.maximum(1.0, np.abs(lb))):
        j = int(np.flatnonzero(lb > ub)[0])
        raise ValueError(
            f"the bounds of a variable contradict each other ({lb[j]} > {ub[j]}): no θ is feasible"
        )
    ub = np.maximum(ub, lb)

    def part(rows, cols, sign=1.0):
        return sp.csr_matrix(sign * A[np.ix_(rows, cols)]) if len(rows) else None

    form = StandardForm(
        n_z=len(z_cols),
        n_y=len(y_cols),
        P=sp.csr_matrix(P[np.ix_(z_cols, z_cols)]),
        A_eq=part(eq, z_cols),
        B_eq=part(eq, y_cols),
        A_in=part(ineq, z_cols, -1.0),
        B_in=part(ineq, y_cols, -1.0),
        lb=lb,
        ub=ub,
        socs=tuple(SocBlock(part(rs, z_cols), part(rs, y_cols) if len(y_cols) else None) for rs in socs),
        r=r,
    )
    form_eq = form.n_eq

    def affine(v0, M, sign=1.0):
        M = sp.csr_matrix(sign * np.asarray(M, float).reshape(len(v0), n_th))
        M.eliminate_zeros()
        return Affine(np.asarray(sign * v0, float), M if M.nnz else None)

    maps = Compiled(
        form=form,
        params=pmap,
        q=affine(q0[z_cols], Qm[z_cols]),
        c=Quadratic(float(conic.d0), conic.D.copy(), conic.H.copy()),
        b_eq=affine(b0[eq], Bm[eq], -1.0) if form_eq else Affine(np.zeros(0), None),  # A x + b = 0
        b_in=affine(b0[ineq], Bm[ineq]) if len(ineq) else Affine(np.zeros(0), None),  # -A x <= b
        soc_g=tuple(affine(b0[rs], Bm[rs]) for rs in socs),
        z_cols=z_cols,
        y_cols=y_cols,
        n_x=n_x,
        variables=variables,
        sha256="",
    )
    object.__setattr__(maps, "sha256", _digest(maps))
    return maps


@dataclass(frozen=True, eq=False)
class Quadratic:
    """``c(θ) = c0 + g'θ + 1/2 θ'Hθ``: the objective's constant once auxiliary columns are
    substituted out (a substituted column's offset may carry θ into a squared term)."""

    c0: float
    g: np.ndarray
    H: np.ndarray

    def __call__(self, th: np.ndarray) -> np.ndarray:
        v = self.c0 + self.g @ th
        if self.H.any():
            v = v + 0.5 * th @ self.H @ th
        return np.array([v])


@dataclass(eq=False)
class _Conic:
    """cvxpy's conic form in x's full column space, dense: 1/2 x'Px + (q0 + Qθ)'x + d(θ),
    rows A x + b0 + Bθ in the cone ``kind``; d(θ) = d0 + D'θ + 1/2 θ'Hθ."""

    P: np.ndarray
    q0: np.ndarray
    Q: np.ndarray
    d0: float
    D: np.ndarray
    H: np.ndarray
    A: np.ndarray
    b0: np.ndarray
    B: np.ndarray
    kind: np.ndarray
    alive_rows: np.ndarray | None = None


#: presolve only forms this small (rows x columns); a larger one is kept as cvxpy made it
PRESOLVE_MAX_ENTRIES = 4_000_000


def _presolve(c: _Conic, protected: np.ndarray, boolean: np.ndarray) -> np.ndarray:
    """Remove cvxpy's auxiliary columns (neither a user's variable nor a binary) where that
    is exact: a column defined by one equality row and in no other row is substituted out of
    the objective (sum_squares(x - θ) -> a quadratic in x); a column without cost that sits in
    inequality rows only is eliminated by Fourier-Motzkin when that adds no rows (|x| <= u ->
    -u <= x <= u). Returns the columns left, in order; ``c.alive_rows`` marks the rows left."""
    m, n = c.A.shape
    c.alive_rows = np.ones(m, bool)
    alive = np.ones(n, bool)
    if m * n > PRESOLVE_MAX_ENTRIES:
        return np.flatnonzero(alive)
    changed = True
    while changed:
        changed = False
        for t in np.flatnonzero(alive & ~protected):
            rows = np.flatnonzero(c.alive_rows & (c.A[:, t] != 0))
            kinds = set(c.kind[rows])
            costly = c.q0[t] != 0 or np.any(c.Q[t]) or np.any(c.P[:, t])
            if len(rows) == 1 and kinds == {"zero"} and not np.any(c.A[rows[0]] * boolean):
                _substitute(c, t, rows[0])
            elif kinds <= {"nonneg"} and not costly:
                if not _eliminate(c, t, rows):
                    continue
            elif not len(rows) and not costly:
                pass  # a column in nothing: dropped
            else:
                continue
            alive[t] = False
            changed = True
    return np.flatnonzero(alive)


def _substitute(c: _Conic, t: int, r: int) -> None:
    """x_t = w'x + s0 + S'θ from row r (a x_t + rest + b = 0), put into the objective."""
    a = c.A[r, t]
    w = -c.A[r] / a
    w[t] = 0.0
    s0, S = -c.b0[r] / a, -c.B[r] / a
    Pt, Ptt, qt0, Qt = c.P[:, t].copy(), c.P[t, t], c.q0[t], c.Q[t].copy()
    Pt[t] = 0.0
    # x = T x' + e_t s with T = I - e_t e_t' + e_t w': P' = T'PT, q' = T'(q + P e_t s)
    Pw = np.outer(Pt, w)
    P = c.P.copy()
    P[:, t] = 0.0
    P[t, :] = 0.0
    P += Pw + Pw.T + Ptt * np.outer(w, w)
    c.P = P
    c.q0 = c.q0 + qt0 * w + s0 * (Pt + Ptt * w)
    c.q0[t] = 0.0
    c.Q = c.Q + np.outer(w, Qt) + np.outer(Pt + Ptt * w, S)
    c.Q[t] = 0.0
    # constant: d + q_t(θ) s(θ) + 1/2 P_tt s(θ)^2
    c.d0 = c.d0 + qt0 * s0 + 0.5 * Ptt * s0 * s0
    c.D = c.D + qt0 * S + s0 * Qt + Ptt * s0 * S
    c.H = c.H + np.outer(Qt, S) + np.outer(S, Qt) + Ptt * np.outer(S, S)
    c.alive_rows[r] = False
    c.A[:, t] = 0.0


def _eliminate(c: _Conic, t: int, rows: np.ndarray) -> bool:
    """Fourier-Motzkin on column t over its inequality rows (a x + b >= 0), if that adds no
    rows; False when it would."""
    lo = rows[c.A[rows, t] > 0]  # x_t >= ...
    hi = rows[c.A[rows, t] < 0]  # x_t <= ...
    if len(lo) * len(hi) > len(lo) + len(hi):
        return False
    new = []
    for i in lo:
        for j in hi:
            wi, wj = 1.0 / c.A[i, t], -1.0 / c.A[j, t]
            new.append((wi * c.A[i] + wj * c.A[j], wi * c.b0[i] + wj * c.b0[j], wi * c.B[i] + wj * c.B[j]))
    c.alive_rows[rows] = False
    if new:
        A = np.array([a for a, _, _ in new])
        A[:, t] = 0.0
        c.A = np.vstack([c.A, A])
        c.b0 = np.concatenate([c.b0, [b for _, b, _ in new]])
        c.B = np.vstack([c.B, np.array([B for _, _, B in new]).reshape(len(new), -1)])
        c.kind = np.concatenate([c.kind, np.array(["nonneg"] * len(new), object)])
        c.alive_rows = np.concatenate([c.alive_rows, np.ones(len(new), bool)])
    c.A[:, t] = 0.0
    return True


def _param_of(pmap: ParamMap, j: int) -> str:
    k = 0
    for name, n in zip(pmap.names, pmap.sizes):
        if j < k + n:
            return name
        k += n
    return "?"


def _soc_rows(con, first: int) -> list[np.ndarray]:
    """The matrix rows of each cone in an SOC(t, X) constraint: cvxpy stacks t's entries, then
    X's column-major; cone i is t_i with X's column i (axis 0) or row i (axis 1)."""
    t_size = int(np.prod(con.args[0].shape, dtype=int)) if con.args[0].shape else 1
    X_shape = con.args[1].shape
    if len(X_shape) <= 1:  # one cone: t scalar, X a vector
        n = int(np.prod(X_shape, dtype=int)) if X_shape else 1
        return [first + np.arange(1 + n)]
    m, k = X_shape
    cones = []
    for i in range(t_size):
        # axis 0: X is (n, k) and cone i holds column i; axis 1: X is (k, n), cone i row i
        xs = first + t_size + (i * m + np.arange(m) if con.axis == 0 else i + np.arange(k) * m)
        cones.append(np.concatenate([[first + i], xs]))
    return cones


def _digest(c: Compiled) -> str:
    h = hashlib.sha256()
    f = c.form

    def put(a) -> None:
        if a is None:
            h.update(b"-")
        elif sp.issparse(a):
            a = sp.csr_matrix(a)
            for part in (a.indptr, a.indices, a.data, np.array(a.shape)):
                h.update(np.ascontiguousarray(part).tobytes())
        else:
            h.update(np.ascontiguousarray(np.asarray(a, float)).tobytes())

    for a in (f.P, f.A_eq, f.B_eq, f.A_in, f.B_in, f.lb, f.ub, f.r, c.z_cols, c.y_cols):
        put(a)
    for s in f.socs:
        put(s.F), put(s.H)
    for m in (c.q, c.b_eq, c.b_in, *c.soc_g):
        put(m.v0), put(m.M)
    put(np.array([c.c.c0])), put(c.c.g), put(c.c.H)
    h.update(
        repr((c.params.names, c.params.shapes, sorted((k, v[0]) for k, v in c.variables.items()))).encode()
    )
    return h.hexdigest()
