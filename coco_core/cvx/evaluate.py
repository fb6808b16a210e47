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
            self.steps.append((slot, expr, args))
        self._slot_of[key] = slot
        return slot

    def _new(self, value) -> int:
        self.slots.append(value)
        return len(self.slots) - 1

    def run(self, variables: dict[str, np.ndarray], params: dict[str, np.ndarray]) -> list:
        vals = list(self.slots)
        for slot, kind, name in self.leaves:
            vals[slot] = variables[name] if kind == "var" else params[name]
        for slot, atom, args in self.steps:
            vals[slot] = atom.numeric([vals[a] for a in args])
        return vals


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

    def run(self, variables, params) -> list:
        return self.plan.run(variables, params)

    def violations(self, vals) -> np.ndarray:
        """Per constraint, its largest violation (cvxpy's ``violation()`` for the cones; the
        Variables and Parameters must hold the point for those)."""
        out = np.zeros(len(self.kinds))
        for i, (kind, slot) in enumerate(self.kinds):
            if kind == "cvxpy":
                v = self.problem.constraints[i].violation()
            else:
                r = np.asarray(vals[slot], float)
                v = np.abs(r) if kind == "abs" else np.maximum(r if kind == "pos" else -r, 0.0)
            out[i] = float(np.max(v)) if np.size(v) else 0.0
        return out

    def objective(self, vals) -> float:
        return float(np.asarray(vals[self.objective_slot], float).sum())

    @property
    def needs_cvxpy_values(self) -> bool:
        """Whether some constraint is left to cvxpy (its Variables must then hold the point)."""
        return any(k == "cvxpy" for k, _ in self.kinds)
