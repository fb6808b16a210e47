"""The lines of ``python -m coco_core solve``: what every codec shares (reading one line as a
JSON object within the limits, numbers in range, the error record) and the generic codec,
θ lines (:data:`THETA_LINES`, :meth:`coco_core.systems.base.System.line_codec`'s default).

A θ line holds the system's parameters by name (:attr:`~coco_core.systems.base.System.params`;
one the system defaults may be left out), each a list of numbers, and the extra fields its
:meth:`~coco_core.systems.base.System.check_theta` checks itself; its answer holds the status,
the system's answer fields (:meth:`~coco_core.systems.base.System.answer_fields`), ``time_s``
and ``n_solves``.
"""

from __future__ import annotations

import json
import math

from coco_core.systems.base import LineCodec

#: longest input line accepted, in characters (1,000 boxes of full-precision floats fit)
MAX_LINE_CHARS = 200_000
#: largest |value| of any coordinate or velocity, metres (m/s); the table is 3.66 m x 2.74 m
MAX_COORD = 1e3
#: longest integer literal accepted, in digits
MAX_INT_DIGITS = 20


class LineError(ValueError):
    """A problem with one input line; its message is the line's error."""


def _parse_int(text: str) -> float:
    if len(text.lstrip("-")) > MAX_INT_DIGITS:
        raise LineError(f"integer with {len(text)} digits; write numbers as ordinary decimals")
    return float(text)


def _reject_constant(name: str):
    raise LineError(f"{name} is not a number; give finite values")


def number(value, where: str, bound: float = MAX_COORD) -> float:
    """``value`` as a float: a JSON number (no boolean) with ``|value| <= bound``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise LineError(f"{where} must be a JSON number, got {json.dumps(value)[:40]}")
    value = float(value)
    if not math.isfinite(value) or abs(value) > bound:
        unit = " (metres)" if bound == MAX_COORD else ""
        raise LineError(f"{where} = {value} is outside the accepted range |value| <= {bound:g}{unit}")
    return value


def vector(value, where: str, size: int, bound: float = MAX_COORD) -> list[float]:
    """``value`` as ``size`` floats, each checked by :func:`number`."""
    if not isinstance(value, list) or len(value) != size:
        got = f"a list of {len(value)}" if isinstance(value, list) else type(value).__name__
        raise LineError(f"{where} must be a list of {size} numbers, got {got}")
    return [number(v, f"{where}[{i}]", bound) for i, v in enumerate(value)]


def load_line(line: str, nesting_hint: str = "") -> dict:
    """One input line as a JSON object (length, nesting, integer size and NaN/inf literals
    checked); raises :class:`LineError` saying what to fix."""
    if len(line) > MAX_LINE_CHARS:
        raise LineError(f"line is longer than {MAX_LINE_CHARS} characters")
    try:
        data = json.loads(line, parse_int=_parse_int, parse_constant=_reject_constant)
    except LineError:
        raise
    except RecursionError:
        raise LineError("JSON nested too deeply" + nesting_hint) from None
    except ValueError as exc:  # JSONDecodeError
        raise LineError(f"not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise LineError("each line must be a JSON object")
    return data


def error_record(n: int, reason: str) -> dict:
    """The output line of input line n when it has no answer."""
    return {"status": "error", "error": f"line {n}: {reason}"}


def parse_theta(line: str, system):
    """θ of one input line for a system: a JSON object of the system's parameters (by name; a
    parameter the system defaults may be left out), each a list of numbers, and the extra
    fields the system's :meth:`~coco_core.systems.base.System.check_theta` checks itself
    (:meth:`~coco_core.systems.base.System.input_extras`)."""
    data = load_line(line)
    names = [p.name for p in system.params] + list(system.input_extras())
    unknown = set(data) - set(names)
    if unknown:
        raise LineError(f"unknown fields {sorted(unknown)}; allowed: {', '.join(names)}")
    import numpy as np

    theta = {k: data[k] for k in system.input_extras() if k in data}
    for p in system.params:
        if p.name in data:
            value = data[p.name]
            flat = value if isinstance(value, list) else [value]
            if any(isinstance(v, list) for v in flat):
                raise LineError(f"{p.name} must be a flat list of {p.size} numbers")
            bound = MAX_COORD if p.bound is None else p.bound
            theta[p.name] = np.reshape(vector(flat, p.name, p.size, bound), p.shape)
    try:
        return system.check_theta(theta)
    except ValueError as exc:
        raise LineError(str(exc)) from None


def system_record(system, answer, budget: float, theta=None, detail: bool = False) -> dict:
    """The output line of one answer: status, the system's answer fields
    (:meth:`~coco_core.systems.base.System.answer_fields`), time, solves; ``"late": true``
    beside the status when a verified point came after the budget."""
    point = answer.z is not None
    late = point and answer.time_total > budget
    rec = {"status": answer.status}
    if point:
        rec.update(system.answer_fields(theta, answer.z, answer.y, answer.cost, detail))
    else:
        rec["cost"] = None
    rec.update({"time_s": answer.time_total, "n_solves": answer.n_solves})
    if late:
        rec["late"] = True
    if answer.reason or late:
        certified = " (certified optimal)" if answer.status == "optimal" else ""
        rec["reason"] = answer.reason or f"verified answer{certified} after the {budget * 1e3:g} ms budget"
    return rec


def parse_line(n: int, line: str, parse):
    """(``parse(line)``, None), or (None, line n's error record) for an empty or bad line."""
    try:
        if not line.strip():
            raise LineError("empty line")
        return parse(line), None
    except (ValueError, TypeError) as exc:
        return None, error_record(n, str(exc))
    except (MemoryError, RecursionError, OverflowError) as exc:
        return None, error_record(n, f"{type(exc).__name__}: {exc}")


def solve_system_line(n: int, line: str, solver, fallback, warmed: list, detail: bool = False) -> dict:
    """The output record of θ line n; never raises."""
    system = solver.system
    theta, bad = parse_line(n, line, lambda text: parse_theta(text, system))
    if bad is not None:
        return bad
    try:
        if not warmed:
            solver.warm_up(theta)
            warmed.append(True)
        a = solver.solve(theta)
        if a.status != "feasible" and fallback is not None:
            a = fallback(theta, a)
        out = system_record(system, a, solver.settings.time_budget, theta, detail)
    except Exception as exc:  # noqa: BLE001 - one line's failure is that line's error
        return error_record(n, f"{type(exc).__name__}: {exc}")
    if out["status"] in ("error", "no_candidate", "time_limit"):
        out["error"] = f"line {n}: {out.get('reason') or 'the solver failed'}"
        out["status"] = "error" if out["status"] == "no_candidate" else out["status"]
    return out


def scip_fallback(system):
    """After a failed CoCo attempt: SCIP on the same θ, its answer verified; says optimal
    (certified, verified), infeasible (certified) or error."""
    from coco_core.generic.dataset import GROUND_TRUTH
    from coco_core.generic.micp import solve_micp
    from coco_core.online.solver import OnlineResult

    def run(theta, first):
        import time as _time

        t0 = _time.perf_counter()
        r = solve_micp(system, theta, GROUND_TRUTH)
        total = first.time_total + (_time.perf_counter() - t0)
        why = f"CoCo: {first.reason}; then SCIP"
        if r.status == "infeasible":
            return OnlineResult(
                "infeasible", time_total=total, n_solves=first.n_solves, reason=f"{why} proved it infeasible"
            )
        if r.z is not None and system.verify(theta, r.z, r.y).ok:
            status = "optimal" if r.status == "optimal" else "feasible"
            return OnlineResult(
                status,
                r.cost,
                z=r.z,
                y=r.y,
                n_solves=first.n_solves,
                time_total=total,
                reason=f"{why} ({r.status})",
            )
        return OnlineResult(
            "error", time_total=total, n_solves=first.n_solves, reason=f"{why} failed ({r.status})"
        )

    return run


def _solver(system, model, changes: dict, args):
    from coco_core.generic.predictors import load_ranker
    from coco_core.online.solver import OnlineSolver, settings_for

    if args.engine != "numpy":
        raise ValueError(
            f"--engine {args.engine} is for the free-flyer's CNN: leave it out for {args.system}"
        )
    ranker = load_ranker(model)
    return OnlineSolver(system, ranker, settings_for(ranker, system, **changes))


def _answers(solver, args):
    fallback = scip_fallback(solver.system) if args.fallback == "scip" else None
    warmed: list = []  # one untimed solve before the first line's

    def solve(lines):
        return (
            solve_system_line(n, line, solver, fallback, warmed, args.forces)
            for n, line in enumerate(lines, 1)
        )

    return solve


#: θ lines: the ranker file the registry's system was trained with (``--fallback``, ``--forces``)
THETA_LINES = LineCodec(solver=_solver, answers=_answers, counted="problems solved feasibly")
