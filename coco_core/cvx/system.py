"""A compiled cvxpy problem as a :class:`~coco_core.systems.base.System`.

θ is the problem's Parameters by name. The standard form and the θ maps come from
:func:`coco_core.cvx.compile.compile_problem`; the verifier does not read them: it puts the
point into the user's own Variables and evaluates every constraint's residual as cvxpy's ``violation()`` defines it,
with cvxpy's own atoms (:mod:`coco_core.cvx.evaluate`), and for each Variable's attributes
the distance to its projection: a mistake in the extracted matrices cannot pass the check.
The cost is the user's objective expression at the point.
"""

from __future__ import annotations

import hashlib

import numpy as np

from coco_core.cvx.compile import VIOLATION_TOL, Compiled, compile_problem
from coco_core.cvx.evaluate import Evaluator
from coco_core.systems.base import Param, StandardForm, System, Theta, Vectors, Verdict


class CvxpySystem(System):
    """``CvxpySystem(problem)``: compiles ``problem`` once. ``features`` are θ flattened and
    standardised by ``feature_shift`` / ``feature_scale`` (set from the training θ)."""

    name = "cvxpy"

    def __init__(self, problem, compiled: Compiled | None = None, tol: float = VIOLATION_TOL):
        if not (np.isfinite(tol) and tol > 0):
            raise ValueError(f"tol must be a positive number, got {tol!r}")
        self.problem = problem
        self.compiled = c = compile_problem(problem) if compiled is None else compiled
        self.tol = float(tol)
        self._params = tuple(Param(n, s, bound=1e12) for n, s in zip(c.params.names, c.params.shapes))
        by_name = {p.name(): p for p in problem.parameters()}
        self._cp_params = [by_name[n] for n in c.params.names]
        self._cp_vars = {v.name(): v for v in problem.variables()}
        # Variables whose attributes restrict their values (binaries are checked as 0/1)
        self._projected = {
            n for n, v in self._cp_vars.items() if any(on for k, on in v.attributes.items() if k != "boolean")
        }
        self.evaluator = Evaluator(problem)
        self._last_key, self._last = None, None
        self.feature_shift = np.zeros(c.params.size)
        self.feature_scale = np.ones(c.params.size)

    def __getstate__(self) -> dict:
        # the evaluator's plan holds closures: rebuilt from the problem in the new process
        return {k: v for k, v in self.__dict__.items() if k not in ("evaluator", "_last", "_last_key")}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.evaluator = Evaluator(self.problem)
        self._last_key, self._last = None, None

    # ---- interface
    @property
    def params(self) -> tuple[Param, ...]:
        return self._params

    @property
    def form(self) -> StandardForm:
        return self.compiled.form

    def config_dict(self) -> dict:
        return {"problem_sha256": self.compiled.sha256}

    def flat(self, theta: Theta) -> np.ndarray:
        """θ as one vector (each Parameter raveled in C order, in :attr:`params` order)."""
        return np.concatenate([np.asarray(theta[p.name], float).ravel() for p in self._params])

    def vectors(self, theta: Theta) -> Vectors:
        c, th = self.compiled, self.flat(theta)
        return Vectors(
            q=c.q(th),
            b_eq=c.b_eq(th),
            b_in=c.b_in(th),
            soc_g=tuple(g(th) for g in c.soc_g),
            c=float(c.c(th)[0]),
        )

    def sample(self, seed: int, index: int) -> Theta:
        raise ValueError("a cvxpy problem has no sampler of its own: pass θ values to CoCo.train")

    def check_theta(self, theta: dict) -> Theta:
        """θ of the declared shapes, each value one its Parameter's attributes accept."""
        out = self.check_shapes(theta)
        for p, cp_p in zip(self._params, self._cp_params):
            if not any(cp_p.attributes.values()):
                continue  # no attribute restricts its values
            v = out[p.name]
            proj = np.asarray(cp_p.project(v), float)
            if np.any(np.abs(proj - v) > 1e-12 * np.maximum(1.0, np.abs(v))):
                raise ValueError(f"{p.name} = {v.tolist()} breaks the Parameter's attributes {cp_p.attributes}")
        return out

    def features(self, theta: Theta) -> np.ndarray:
        return (self.flat(theta) - self.feature_shift) / self.feature_scale

    def decode(self, z: np.ndarray, y: np.ndarray) -> dict[str, np.ndarray]:
        x = self.compiled.x_of(z, y)
        return {name: x[cols].reshape(shape) for name, (shape, cols) in self.compiled.variables.items()}

    def _point(self, theta: Theta, z: np.ndarray, y: np.ndarray):
        """The plan's values at (θ, z, y), each Variable with attributes (nonneg, bounds, ...)
        projected onto them, and the largest distance to a projection with the variable it
        belongs to. Cached for the last point (the verifier and the cost ask for the same)."""
        key = (self.flat(theta).tobytes(), np.asarray(z, float).tobytes(), np.asarray(y, float).tobytes())
        if key == self._last_key:
            return self._last
        worst, where = 0.0, ""
        variables = self.decode(z, y)
        for name in self._projected:
            value = variables[name]
            proj = np.asarray(self._cp_vars[name].project(value), float)
            gap = float(np.max(np.abs(proj - value))) if value.size else 0.0
            if gap > worst:
                worst, where = gap, f"variable {name!r}'s attributes"
            variables[name] = proj
        params = {p.name: np.asarray(theta[p.name], float).reshape(p.shape) for p in self._params}
        if self.evaluator.needs_cvxpy_values:
            self.store_point(variables, params)
        vals = self.evaluator.run(variables, params)
        self._last_key, self._last = key, (vals, variables, worst, where)
        return self._last

    def store_point(self, variables: dict, params: dict) -> None:
        """Leave the point in the problem's Parameters and Variables (``x.value``); values were
        checked (θ by :meth:`check_theta`, Variables projected), so cvxpy does not recheck."""
        for p in self._cp_params:
            p.save_value(params[p.name()])
        for name, value in variables.items():
            self._cp_vars[name].save_value(value)

    def verify(self, theta: Theta, z: np.ndarray, y: np.ndarray) -> Verdict:
        y = np.asarray(y, float)
        if y.size and np.any((y != 0) & (y != 1)):
            return Verdict(False, float(np.max(np.minimum(np.abs(y), np.abs(y - 1)))), "a binary is not 0 or 1")
        if not np.all(np.isfinite(z)):
            return Verdict(False, float("inf"), "the point has NaN or inf entries")
        vals, _, gap, where = self._point(theta, z, y)
        worst = max(gap, self.evaluator.worst(vals))
        if worst <= self.tol:
            return Verdict(True, worst)
        viol = self.evaluator.violations(vals)  # which constraint: only for a failed point
        viol = np.where(np.isfinite(viol), viol, np.inf)
        if viol.size and viol.max() > gap:
            i = int(np.argmax(viol))
            where = f"constraint {i} ({_short(self.problem.constraints[i])})"
        return Verdict(False, worst, f"{where} violated by {worst:.3g} (tolerance {self.tol:g})")

    def cost(self, theta: Theta, z: np.ndarray, y: np.ndarray) -> float:
        """The objective's value at (z, y), from the user's expression."""
        return self.evaluator.objective(self._point(theta, z, y)[0])

    def answer_fields(self, theta: Theta, z: np.ndarray, y: np.ndarray, cost: float, detail: bool) -> dict:
        """The objective (cvxpy's value) and every Variable by name."""
        value = self.cost(theta, z, y)
        return {"cost": value, **{k: np.asarray(v).tolist() for k, v in self.decode(z, y).items()}}


class ListedSystem(CvxpySystem):
    """The same problem whose sampler walks a fixed list of θ (``sample(seed, i)`` is θ_i):
    what the dataset store needs to label the θ a user passes to ``train``."""

    def __init__(self, base: CvxpySystem, thetas: list[Theta]):
        self.__dict__.update(base.__dict__)
        self.thetas = list(thetas)
        h = hashlib.sha256()
        for t in self.thetas:
            h.update(self.flat(t).tobytes())
        self.thetas_sha256 = h.hexdigest()

    def config_dict(self) -> dict:
        return {**super().config_dict(), "thetas_sha256": self.thetas_sha256, "n_thetas": len(self.thetas)}

    def sample(self, seed: int, index: int) -> Theta:
        if not 0 <= index < len(self.thetas):
            raise ValueError(f"θ index {index} is outside the {len(self.thetas)} θ given to train")
        return self.thetas[index]


def _short(con) -> str:
    text = str(con)
    return text if len(text) <= 80 else text[:77] + "..."
