"""The problem interface: what a system declares so that generic code can run CoCo on it.

A system is one parametric mixed-integer convex program (MIQP or MISOCP) in a standard form

    minimise    1/2 z'P z + q(θ)'z + r'y + c(θ)
    subject to  A_eq z + B_eq y  = b_eq(θ)
                A_in z + B_in y <= b_in(θ)
                lb <= z <= ub
                F_i z + H_i y + g_i(θ) in SOC,   i = 1..n_soc
                y in {0, 1}^n_y

where a second-order cone block ``v in SOC`` means ``v[0] >= ||v[1:]||``. Everything that
multiplies a variable (P, A_eq, B_eq, A_in, B_in, F_i, H_i, lb, ub, r) is fixed by the
system's configuration; θ enters only the vectors q, c, b_eq, b_in and g_i. That is what lets
the pinned convex problem (y fixed) be built once and updated in place per θ
(:mod:`coco_core.generic.pinned`), and SCIP read the same arrays (:mod:`coco_core.generic.micp`):
no constraint is typed twice.

The system also declares its parameters θ by name and shape, how θ is sampled (seeded and
index-deterministic: problem i depends only on (seed, i)), an independent verifier (it must
not read the standard form: it re-derives the physics or logic from the system's own model,
so that a mistake in the matrices cannot also pass the check), the network's features, the
named view of a solution (``decode``) and, optionally, a decomposition of the binaries into
groups (None: one global classifier over whole assignments).

Subclass :class:`System` (an ABC: every abstract method must be given) and register a factory
with :func:`coco_core.systems.register`. Generic code calls only the methods listed here; it
never probes a system for optional capabilities.
"""

from __future__ import annotations

import abc
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

#: a value of θ: parameter name -> array of the declared shape
Theta = dict[str, np.ndarray]


@dataclass(frozen=True)
class Param:
    """One named parameter of θ and its shape (``()`` for a scalar). ``bound``: the largest
    |value| an input line may give it (None: the CLI's default, in metres)."""

    name: str
    shape: tuple[int, ...]
    bound: float | None = None

    @property
    def size(self) -> int:
        return int(np.prod(self.shape, dtype=int))


@dataclass(frozen=True, eq=False)
class SocBlock:
    """One cone ``F z + H y + g(θ) in SOC`` (rows m; the first row bounds the norm of the
    rest). ``H`` is None when the cone involves no binary."""

    F: sp.csr_matrix
    H: sp.csr_matrix | None = None

    @property
    def dim(self) -> int:
        return self.F.shape[0]


def _csr(name: str, m, shape: tuple[int, int]) -> sp.csr_matrix:
    if m is None:
        m = sp.csr_matrix((shape[0], shape[1]))
    elif not (type(m) is sp.csr_matrix and m.dtype == np.float64):  # one already so is kept as given
        m = sp.csr_matrix(m, dtype=float)
    if m.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {m.shape}")
    if m.nnz and not np.all(np.isfinite(m.data)):
        raise ValueError(f"{name} has NaN or inf entries")
    return m


@dataclass(frozen=True)
class ScipEncoding:
    """How :mod:`coco_core.generic.micp` writes a standard form's nonlinear parts for SCIP.

    ``cones``: ``"sqrt"`` writes ``head >= 0`` and then ``||tail|| <= head`` as SCIP's sqrt
    expression; ``"squared"`` writes ``||tail||^2 <= head^2`` and then ``head >= 0``, or
    ``||tail||^2 <= g_0^2`` for a head without variables (a convex quadratic). ``quadratic``:
    ``"auto"`` writes a diagonal P as one epigraph per square term and any other P as one
    quadratic constraint on an epigraph variable; ``"constraint"`` always the latter. The
    defaults are the generic systems'; a system whose datasets were labelled under another
    encoding keeps it, since a different model can change which optimum SCIP returns.
    """

    cones: str = "sqrt"
    quadratic: str = "auto"

    def __post_init__(self) -> None:
        if self.cones not in ("sqrt", "squared"):
            raise ValueError(f"cones must be 'sqrt' or 'squared', got {self.cones!r}")
        if self.quadratic not in ("auto", "constraint"):
            raise ValueError(f"quadratic must be 'auto' or 'constraint', got {self.quadratic!r}")


@dataclass(frozen=True, eq=False)
class StandardForm:
    """The θ-independent matrices of the standard form (see the module docstring).

    ``n_z`` continuous variables, ``n_y`` binaries. Matrices left None are empty (no rows of
    that kind, or no binary coefficients). ``in_names`` optionally labels the inequality rows
    (for reports of tight constraints). Validated on construction: shapes must agree and P
    must be symmetric positive semidefinite on its nonzero pattern (symmetry is checked;
    definiteness is the system's promise and SCIP's convexity check catches a breach).
    ``scip``: how SCIP receives the cones and the quadratic cost (:class:`ScipEncoding`).
    """

    n_z: int
    n_y: int
    P: sp.csr_matrix | None = None
    A_eq: sp.csr_matrix | None = None
    B_eq: sp.csr_matrix | None = None
    A_in: sp.csr_matrix | None = None
    B_in: sp.csr_matrix | None = None
    lb: np.ndarray | None = None
    ub: np.ndarray | None = None
    socs: tuple[SocBlock, ...] = ()
    r: np.ndarray | None = None
    in_names: tuple[str, ...] | None = None
    scip: ScipEncoding = ScipEncoding()

    def __post_init__(self) -> None:
        nz, ny = int(self.n_z), int(self.n_y)
        if nz < 0 or ny < 0:
            raise ValueError(f"n_z and n_y must be >= 0, got {nz}, {ny}")
        n_eq = 0 if self.A_eq is None else self.A_eq.shape[0]
        if self.A_eq is None and self.B_eq is not None:
            n_eq = self.B_eq.shape[0]
        n_in = 0 if self.A_in is None else self.A_in.shape[0]
        if self.A_in is None and self.B_in is not None:
            n_in = self.B_in.shape[0]
        put = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 - frozen dataclass
        P = _csr("P", self.P, (nz, nz))
        if P.nnz and abs(P - P.T).max() > 1e-12 * max(1.0, abs(P).max()):
            raise ValueError("P must be symmetric (the cost is 1/2 z'P z)")
        put("P", P)
        put("A_eq", _csr("A_eq", self.A_eq, (n_eq, nz)))
        put("B_eq", _csr("B_eq", self.B_eq, (n_eq, ny)))
        put("A_in", _csr("A_in", self.A_in, (n_in, nz)))
        put("B_in", _csr("B_in", self.B_in, (n_in, ny)))
        for name, default in (("lb", -np.inf), ("ub", np.inf)):
            v = getattr(self, name)
            v = np.full(nz, default) if v is None else np.array(v, dtype=float).reshape(-1)
            if v.shape != (nz,):
                raise ValueError(f"{name} must have {nz} entries, got {v.shape}")
            v.setflags(write=False)
            put(name, v)
        if np.any(self.lb > self.ub):
            i = int(np.flatnonzero(self.lb > self.ub)[0])
            raise ValueError(f"lb[{i}] = {self.lb[i]} exceeds ub[{i}] = {self.ub[i]}")
        r = np.zeros(ny) if self.r is None else np.array(self.r, dtype=float).reshape(-1)
        if r.shape != (ny,):
            raise ValueError(f"r must have {ny} entries, got {r.shape}")
        put("r", r)
        socs = []
        for i, c in enumerate(self.socs):
            F = _csr(f"socs[{i}].F", c.F, (c.F.shape[0], nz))
            if F.shape[0] < 1:
                raise ValueError(f"socs[{i}] needs at least one row")
            H = None if c.H is None else _csr(f"socs[{i}].H", c.H, (F.shape[0], ny))
            socs.append(SocBlock(F, H))
        put("socs", tuple(socs))
        if self.in_names is not None and len(self.in_names) != n_in:
            raise ValueError(f"in_names has {len(self.in_names)} labels for {n_in} inequality rows")
        if not isinstance(self.scip, ScipEncoding):
            raise TypeError(f"scip must be a ScipEncoding, got {type(self.scip).__name__}")

    @property
    def n_eq(self) -> int:
        return self.A_eq.shape[0]

    @property
    def n_in(self) -> int:
        return self.A_in.shape[0]

    @property
    def soc_dims(self) -> tuple[int, ...]:
        return tuple(c.dim for c in self.socs)


@dataclass(frozen=True, eq=False)
class Vectors:
    """The θ-dependent vectors of one problem: q (n_z), c (scalar), b_eq, b_in and one offset
    g_i per cone (``soc_g``, in the order of :attr:`StandardForm.socs`)."""

    q: np.ndarray
    b_eq: np.ndarray
    b_in: np.ndarray
    soc_g: tuple[np.ndarray, ...] = ()
    c: float = 0.0

    def check(self, form: StandardForm) -> Vectors:
        """Raise if a vector's length does not match the form or holds NaN/inf."""
        want = {"q": form.n_z, "b_eq": form.n_eq, "b_in": form.n_in}
        for name, n in want.items():
            v = getattr(self, name)
            if np.shape(v) != (n,):
                raise ValueError(f"vectors.{name} must have {n} entries, got shape {np.shape(v)}")
            if not np.all(np.isfinite(v)):
                raise ValueError(f"vectors.{name} contains NaN or inf")
        if len(self.soc_g) != len(form.socs):
            raise ValueError(f"vectors.soc_g has {len(self.soc_g)} offsets for {len(form.socs)} cones")
        for i, (g, d) in enumerate(zip(self.soc_g, form.soc_dims)):
            if np.shape(g) != (d,) or not np.all(np.isfinite(g)):
                raise ValueError(f"vectors.soc_g[{i}] must be {d} finite numbers, got shape {np.shape(g)}")
        if not np.isfinite(self.c):
            raise ValueError("vectors.c is not finite")
        return self


@dataclass(frozen=True)
class Verdict:
    """An independent verifier's answer: ``ok``, the largest violation found (in the units of
    the system's model) and, when not ok, what failed."""

    ok: bool
    max_violation: float = 0.0
    reason: str = ""


@dataclass(frozen=True)
class Groups:
    """A decomposition of the binaries: ``index[g]`` are the positions in y of group g. Groups
    of one ``kind`` share a strategy dictionary and a network head (the free-flyer's
    obstacles); the groups must partition 0..n_y-1."""

    index: tuple[np.ndarray, ...]
    kind: str = "group"
    names: tuple[str, ...] = field(default=())

    def check(self, n_y: int) -> Groups:
        allidx = np.concatenate([np.asarray(g, int) for g in self.index]) if self.index else np.zeros(0, int)
        if np.sort(allidx).tolist() != list(range(n_y)):
            raise ValueError(f"groups must partition the {n_y} binaries exactly once each")
        return self


@dataclass(frozen=True)
class Command:
    """One implementation of ``python -m coco_core generate|train|evaluate``:
    ``add_arguments(group)`` adds its own arguments to the command's parser (beside the shared
    ones :mod:`coco_core.commands` adds: ``--system`` and the folders), ``run(system, args)``
    runs it and returns the exit status (a ValueError is a usage error: its message says what
    to fix). ``about``: what it is, one line, for ``--help``."""

    add_arguments: Callable
    run: Callable
    about: str

    def __post_init__(self) -> None:
        if not (callable(self.add_arguments) and callable(self.run) and self.about):
            raise ValueError("a Command needs callable add_arguments and run and a non-empty about")


@dataclass(frozen=True)
class LineCodec:
    """How ``python -m coco_core solve`` serves one system's lines (the system's
    :meth:`System.line_codec`). ``solver(system, model, changes, args)``: the online solver,
    from the model file (``--model`` or the system's default) with ``changes`` (the fields of
    :class:`coco_core.online.search.OnlineSettings` that ``--max-solves`` and ``--budget-ms``
    set) and the command's ``args``; a ValueError, OSError or RuntimeError says what to fix.
    ``answers(solver, args)``: ``solve(lines)``, one output record per input line, in order
    and as each is solved, never raising (a bad line's record is its error). ``counted``: what
    the summary line counts."""

    solver: Callable
    answers: Callable
    counted: str

    def __post_init__(self) -> None:
        if not (callable(self.solver) and callable(self.answers) and self.counted):
            raise ValueError("a LineCodec needs callable solver and answers and a non-empty counted")


class System(abc.ABC):
    """One parametric MICP. Subclasses set :attr:`name` and implement the abstract methods;
    ``form`` must be built once (in ``__init__``) and never change afterwards."""

    #: registry name (``get_system(name)``)
    name: str = ""

    @property
    @abc.abstractmethod
    def params(self) -> tuple[Param, ...]:
        """θ's parameters, by name and shape, in the order features and datasets use."""

    @property
    @abc.abstractmethod
    def form(self) -> StandardForm:
        """The θ-independent matrices (the same object on every call)."""

    @abc.abstractmethod
    def vectors(self, theta: Theta) -> Vectors:
        """q(θ), c(θ), b_eq(θ), b_in(θ), g_i(θ) for a checked θ."""

    @abc.abstractmethod
    def sample(self, seed: int, index: int) -> Theta:
        """Problem ``index`` of the stream ``seed``: depends only on (seed, index)."""

    @abc.abstractmethod
    def check_theta(self, theta: dict) -> Theta:
        """θ as float arrays of the declared shapes; raise ValueError saying what to fix (a
        missing or misshapen parameter, a value outside what the formulation holds)."""

    @abc.abstractmethod
    def verify(self, theta: Theta, z: np.ndarray, y: np.ndarray) -> Verdict:
        """Check a solution against the system's own model, not the standard form."""

    @abc.abstractmethod
    def decode(self, z: np.ndarray, y: np.ndarray) -> dict[str, np.ndarray]:
        """The named arrays of a solution (for the free-flyer and the cart-pole: x, u, y)."""

    @abc.abstractmethod
    def cost(self, theta: Theta, z: np.ndarray, y: np.ndarray) -> float:
        """The objective at (z, y), from the system's own model (the verifier's yardstick)."""

    def features(self, theta: Theta) -> np.ndarray:
        """Predictor inputs: θ flattened in :attr:`params` order (override to scale)."""
        return np.concatenate([np.asarray(theta[p.name], float).ravel() for p in self.params])

    def screen(self, theta: Theta, y: np.ndarray) -> str | None:
        """A necessary condition on a candidate y before its pinned solve: a reason when y
        cannot be feasible for θ, else None. It must never reject a feasible y (the default
        rejects nothing)."""
        return None

    def certify_infeasible(self, theta: Theta, y: np.ndarray) -> str | None:
        """A proof that y's pinned problem has no point the verifier could accept: a reason, or
        None (the default proves nothing). Unlike :meth:`screen`, what it rejects stands for
        the pinned solve it replaces: the pinned problem answers "infeasible" without Clarabel
        and the online solver counts the candidate as solved, so the search (``best_of``,
        ``round_after``) and its answer are those of the solves themselves."""
        return None

    def groups(self) -> Groups | None:
        """A decomposition of the binaries, or None for a global classifier."""
        return None

    def rounding(self, theta: Theta, z: np.ndarray) -> np.ndarray | None:
        """An assignment y for the continuous part ``z`` of a relaxed solution (0 <= y <= 1),
        from the system's own logic: for the cart-pole, the contact modes that a simulation of
        z's cart forces under the true contact law passes through. The online solver tries it
        (``OnlineSettings.round_relaxation``) once ``round_after`` ranked candidates failed, or
        all of them. None (the default): no rounding, no extra candidate."""
        return None

    def online_defaults(self) -> dict:
        """The system's own defaults for :class:`coco_core.online.search.OnlineSettings` (for
        example the authors' ``max_solves`` for its benchmark); {}: the common defaults."""
        return {}

    def config_dict(self) -> dict:
        """The configuration a dataset or checkpoint records (rebuilds the system)."""
        return {}

    # ---- the online solver's hooks (coco_core.online.solver): the defaults serve the standard form
    def check_ranker(self, ranker) -> None:
        """Raise ValueError when ``ranker`` was trained for another system or configuration."""
        meta_system = ranker.meta.get("system")
        if meta_system is not None and meta_system != self.name:
            raise ValueError(f"the predictor was trained for {meta_system!r}, not {self.name!r}")
        if ranker.meta.get("config") not in (None, json.loads(json.dumps(self.config_dict()))):
            raise ValueError("the predictor was trained for another configuration of the system; retrain it")

    def online_problem(self, theta):
        """What the other online hooks take for one problem (θ; the free-flyer: a scene)."""
        return theta

    def ranker_inputs(self, problem):
        """What the ranker reads for one problem (the default: :meth:`features`)."""
        return self.features(problem)

    def problem_size(self, problem):
        """The key of the pinned solver a problem needs (None: one for every problem)."""
        return None

    def pinned_solver(self, size=None):
        """The pinned convex problem's solver for problems of ``size``: ``load(problem)`` and
        the ``solve`` :meth:`candidate_attempt` calls (by default ``solve(y) ->
        coco_core.generic.pinned.PinnedResult``, z in the standard form's layout). None (the
        default): the generic problem of the standard form. A system whose pinned problem
        reduces (grasping: unselected contacts carry no force) returns its reduced solver."""
        return None

    def group_screen(self, pinned):
        """The screen of single-group strategies and of pairs of them for the problem loaded in
        ``pinned`` (a :class:`coco_core.online.candidates.GroupScreen`), or None. With one, the
        online solver enumerates a shared-dictionary group ranker itself, screened and
        clash-free first, the screen reading :meth:`group_data` (one entry per group)."""
        return None

    def group_data(self, problem):
        """The per-group data the group screen reads (the free-flyer's boxes)."""
        return None

    def candidate_attempt(self, pinned, problem):
        """``attempt(y, checked)``, trying one candidate of the loaded problem: the fields of
        :class:`coco_core.online.search.Tried` as a plain tuple (the hot path); ``checked``: y
        passed the group screen. The default: :meth:`screen`, ``pinned.solve(y)``, :meth:`verify`."""
        screen, solve, verify, clock = self.screen, pinned.solve, self.verify, time.perf_counter
        nan = float("nan")

        def attempt(y, checked: bool) -> tuple:
            if screen(problem, y) is not None:
                return True, False, nan, None, "", True, 0.0, 0.0, 0.0
            ts = clock()
            r = solve(y)
            tm = clock()
            decided = r.status in ("optimal", "infeasible")
            if r.status != "optimal":
                return False, False, nan, None, r.status, decided, tm - ts, 0.0, r.solve_time
            ok = verify(problem, r.z, y).ok
            tv = clock() - tm
            return False, ok, r.cost, r.z, "" if ok else "verifier", decided, tm - ts, tv, r.solve_time

        return attempt

    def proves_infeasible(self, pinned) -> str | None:
        """Once every candidate failed: the reason no strategy at all holds for the problem
        loaded in ``pinned`` (a proof about the MICP), or None (the default proves nothing)."""
        return None

    def answer_point(self, point, y) -> dict:
        """The :class:`coco_core.online.solver.OnlineResult` fields of a verified point (what
        :meth:`candidate_attempt` returned) and its y (the default: ``z``, ``y`` as int8)."""
        return {"z": point, "y": np.asarray(y, np.int8)}

    def input_extras(self) -> tuple[str, ...]:
        """Fields an input line may carry beyond :attr:`params`, passed to :meth:`check_theta`
        as given (which checks them); none by default."""
        return ()

    def answer_fields(self, theta: Theta, z: np.ndarray, y: np.ndarray, cost: float, detail: bool) -> dict:
        """The fields of a verified point on an output line: the cost and the arrays of
        :meth:`decode` (the default). ``detail`` asks for the bulky ones a system leaves out
        otherwise (the CLI's ``--forces``)."""
        return {"cost": cost, **{k: np.asarray(v).tolist() for k, v in self.decode(z, y).items()}}

    # ---- the command line's hooks (coco_core.commands)
    def command(self, name: str) -> str | None:
        """The system's own ``python -m coco_core <name>`` (generate, train or evaluate), as
        ``"module:ATTR"`` naming a :class:`Command`, or None (the default): the generic one, on
        the θ-row dataset (:mod:`coco_core.generic.dataset`), the rankers
        (:mod:`coco_core.generic.predictors`) and their evaluation
        (:mod:`coco_core.generic.evaluate`). Named rather than imported: a system's pipeline
        imports the system, so the system must not import it."""
        return None

    def line_codec(self) -> str:
        """How ``python -m coco_core solve`` reads and answers this system's lines, as
        ``"module:ATTR"`` naming a :class:`LineCodec`; the default: θ lines, the parameters by
        name (:data:`coco_core.generic.lines.THETA_LINES`). Named rather than imported, as
        :meth:`command`: a codec builds the system's online solver, which imports the system."""
        return "coco_core.generic.lines:THETA_LINES"

    # ---- helpers every system gets
    @property
    def n_features(self) -> int:
        return int(sum(p.size for p in self.params))

    def check_shapes(self, theta: dict, allowed_extra: tuple[str, ...] = ()) -> Theta:
        """θ as read-only float arrays of the declared shapes; raises ValueError otherwise.
        A convenience for :meth:`check_theta`."""
        names = {p.name for p in self.params}
        unknown = set(theta) - names - set(allowed_extra)
        if unknown:
            raise ValueError(f"unknown parameters {sorted(unknown)}; {self.name} takes {sorted(names)}")
        out = {}
        for p in self.params:
            if p.name not in theta:
                raise ValueError(f"missing parameter {p.name!r} (shape {p.shape})")
            try:
                v = np.array(theta[p.name], dtype=float)
            except (TypeError, ValueError):
                raise ValueError(f"{p.name} must be numeric, got {theta[p.name]!r}") from None
            if v.shape != p.shape:
                raise ValueError(f"{p.name} must have shape {p.shape}, got {v.shape}")
            if not np.all(np.isfinite(v)):
                raise ValueError(f"{p.name} contains NaN or inf")
            v.setflags(write=False)
            out[p.name] = v
        return out


def rng_for(seed: int, index: int) -> np.random.Generator:
    """The generator of problem ``index`` in stream ``seed`` (index-deterministic sampling)."""
    if int(seed) < 0 or int(index) < 0:
        raise ValueError(f"seed and index must be >= 0, got {seed}, {index}")
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))
