"""The user's own constraints and objective evaluated at a point, fast: cvxpy's expression
trees walked once into a flat plan, then evaluated with each atom's own ``numeric`` (the
functions cvxpy's ``value`` and ``violation()`` call), without cvxpy's per-node bookkeeping.

Nothing here reads the extracted standard form: a mistake in the matrices cannot pass the
check. Constraints whose residual is not a plain function of one expression (second-order
and other cones) are left to cvxpy's own ``violation()``.
"""

from __future__ import annotations

import numpy as np


class Plan:
    """A post-order list of steps that evaluates a set of expressions sharing one slot table."""

    def __init__(self):
        self.slots: list = []  # values; constants filled at build time
        self.steps: list[tuple] = []  # (out_slot, atom, arg_slots)
        self.leaves: list[tuple[int, str, str]] = []  # (slot, "var"|"param", name)
        self._slot_of: dict[int, int] = {}
        self._compiled: list | None = None  # the steps flattened for run (after fuse)

    def add(self, expr) -> int:
        """The slot that will hold ``expr``'s value (built once per distinct node)."""
        from cvxpy.expressions.constants.parameter import Parameter
        from cvxpy.expressions.leaf import Leaf
        from cvxpy.expressions.variable import Variable

        key = id(expr)
        if key in self._slot_of:
            return self._slot_of[key]
        if isinstance(expr, Variable):
            slot = self._new(None)
            self.leaves.append((slot, "var", expr.name()))
        elif isinstance(expr, Parameter):
            slot = self._new(None)
            self.leaves.append((slot, "param", expr.name()))
        elif isinstance(expr, Leaf) or not (expr.variables() or expr.parameters()):
            slot = self._new(expr.value)  # a constant subtree: evaluated once, here
        else:
            args = [self.add(a) for a in expr.args]
            slot = self._new(None)
            self.steps.append((slot, _numeric(expr), args))
        self._slot_of[key] = slot
        return slot

    def fuse(self, keep: set[int]) -> None:
        """``a + (-b)`` -> ``a - b`` where the negation feeds nothing else (the same numbers:
        numpy's subtraction is the addition of the negation); ``keep``: slots read outside the
        plan's steps."""
        import operator

        uses: dict[int, int] = {}
        for _, _, args in self.steps:
            for a in args:
                uses[a] = uses.get(a, 0) + 1
        neg_of = {slot: args[0] for slot, (fn, _), args in self.steps if fn is operator.neg}
        dropped, steps = set(), []
        for slot, (fn, n), args in self.steps:
            if (
                fn is operator.add
                and n == 2
                and args[1] in neg_of
                and uses.get(args[1]) == 1
                and args[1] not in keep
            ):
                dropped.add(args[1])
                steps.append((slot, (operator.sub, 2), [args[0], neg_of[args[1]]]))
            else:
                steps.append((slot, (fn, n), args))
        self.steps = [st for st in steps if st[0] not in dropped]
        self._compiled = None

    def _new(self, value) -> int:
        self.slots.append(value)
        return len(self.slots) - 1

    def run(self, variables: dict[str, np.ndarray], params: dict[str, np.ndarray]) -> list:
        vals = list(self.slots)
        for slot, kind, name in self.leaves:
            vals[slot] = variables[name] if kind == "var" else params[name]
        if self._compiled is None:
            self._compiled = [
                (slot, fn, n, args[0] if args else 0, args[1] if n == 2 else 0, args)
                for slot, (fn, n), args in self.steps
            ]
        for slot, fn, n, a0, a1, args in self._compiled:
            if n == 2:
                vals[slot] = fn(vals[a0], vals[a1])
            elif n == 1:
                vals[slot] = fn(vals[a0])
            else:
                vals[slot] = fn([vals[a] for a in args])
        return vals


def _numeric(atom) -> tuple:
    """(function, arity) computing ``atom.numeric``: for the atoms that make up most of a model
    (sums, negation, products, indexing, abs, sum of squares) the numpy operation their
    ``numeric`` applies, called directly on dense values; ``atom.numeric`` on the list of
    values for every other atom (arity 0)."""
    import operator

    import scipy.sparse as sp
    from cvxpy.atoms.affine.add_expr import AddExpression
    from cvxpy.atoms.affine.binary_operators import MulExpression, multiply
    from cvxpy.atoms.affine.index import index
    from cvxpy.atoms.affine.unary_operators import NegExpression
    from cvxpy.atoms.elementwise.abs import abs as cp_abs
    from cvxpy.atoms.quad_over_lin import quad_over_lin

    kind = type(atom)
    consts = [a.value for a in atom.args if not (a.variables() or a.parameters())]
    sparse = any(sp.issparse(v) for v in consts)
    if kind is AddExpression and len(atom.args) == 2 and not sparse:
        return operator.add, 2
    if kind is NegExpression:
        return operator.neg, 1
    if kind is index:
        key = atom._orig_key
        return (lambda v: v[key]), 1
    if kind is multiply and not sparse:
        return np.multiply, 2
    if kind is MulExpression and not sparse:
        scalar = atom.args[0].shape == () or atom.args[1].shape == ()
        return (operator.mul if scalar else operator.matmul), 2
    if kind is cp_abs and not sparse and not atom.args[0].is_complex():
        return np.absolute, 1
    if kind is quad_over_lin and not sparse and not atom.args[0].is_complex() and atom.axis is None:
        return (lambda x, y: np.square(x).sum() / np.asarray(y).item()), 2
    return atom.numeric, 0


class Evaluator:
    """``violations(variables, params)``: the largest violation of every constraint of
    ``problem`` (cvxpy's definitions: |lhs - rhs| for equalities, max(lhs - rhs, 0) for
    inequalities); ``objective(...)``: the objective's value."""

    def __init__(self, problem):
        from cvxpy.constraints.nonpos import Inequality, NonNeg, NonPos
        from cvxpy.constraints.zero import Equality, Zero

        self.problem = problem
        self.plan = Plan()
        self.kinds: list[tuple[str, int | None]] = []  # per constraint: (residual kind, slot)
        for con in problem.constraints:
            if isinstance(con, (Equality, Zero)):
                self.kinds.append(("abs", self.plan.add(con.expr)))
            elif isinstance(con, (Inequality, NonPos)):
                self.kinds.append(("pos", self.plan.add(con.expr)))
            elif isinstance(con, NonNeg):
                self.kinds.append(("neg", self.plan.add(con.expr)))
            else:
                self.kinds.append(("cvxpy", None))
        self.objective_slot = self.plan.add(problem.objective.expr)
        self._by_kind = {k: [slot for kind, slot in self.kinds if kind == k] for k in ("abs", "pos", "neg")}
        self.plan.fuse({slot for _, slot in self.kinds if slot is not None} | {self.objective_slot})

    def run(self, variables, params) -> list:
        return self.plan.run(variables, params)

    def violations(self, vals) -> np.ndarray:
        """Per constraint, its largest violation (cvxpy's ``violation()`` for the cones; the
        Variables and Parameters must hold the point for those)."""
        out = [0.0] * len(self.kinds)
        for i, (kind, slot) in enumerate(self.kinds):
            if kind == "cvxpy":
                v = np.asarray(self.problem.constraints[i].violation(), float)
                out[i] = float(v.max()) if v.size else 0.0
                continue
            r = vals[slot]
            if not isinstance(r, np.ndarray) or r.dtype != float:
                r = np.asarray(r, float)
            if not r.size:
                continue
            if kind == "abs":
                out[i] = max(float(r.max()), -float(r.min()))
            elif kind == "pos":
                out[i] = max(float(r.max()), 0.0)
            else:
                out[i] = max(-float(r.min()), 0.0)
        return np.array(out)

    def worst(self, vals) -> float:
        """The largest violation over all constraints (one reduction per residual kind; the
        per-constraint :meth:`violations` say which, when it matters)."""
        out = 0.0
        for kind, slots in self._by_kind.items():
            if not slots:
                continue
            parts = [vals[i] for i in slots]
            r = np.concatenate([v.ravel() if isinstance(v, np.ndarray) else np.ravel(v) for v in parts])
            if not r.size:
                continue
            if kind == "abs":
                m = max(float(r.max()), -float(r.min()))
            elif kind == "pos":
                m = float(r.max())
            else:
                m = -float(r.min())
            if not np.isfinite(m):
                return float("inf")
            out = max(out, m)
        if self.needs_cvxpy_values:
            v = self.violations(vals)
            out = max(out, float(v.max()) if v.size else 0.0)
        return out

    def objective(self, vals) -> float:
        return float(np.asarray(vals[self.objective_slot], float).sum())

    @property
    def needs_cvxpy_values(self) -> bool:
        """Whether some constraint is left to cvxpy (its Variables must then hold the point)."""
        return any(k == "cvxpy" for k, _ in self.kinds)
