"""``python -m coco_core solve --system grasping --scenes IN.jsonl --out OUT.jsonl``.

Each input line: ``{"w": [12 weights >= 0], "mu": 0.1}`` (``mu`` optional; it is fixed at the
config's 0.1 and any other value is that line's error). Each output line, in input order and
flushed as it is solved: ``{"status", "quality", "y": [30], "a": [12], "time_s"}``, plus
``"forces"`` ([30][12][3], contact frame: t0, t1, normal) with ``--forces``. The solver is CoCo
(the classifier's top 10 strategies ranked by their cached w'a*(S), one pinned SOCP), and every
answer passes the independent verifier before it is written.

Statuses say no more than is known: "feasible" (verified; CoCo certifies no optimum), "late"
(verified, but past ``--budget-ms``), "error" with the reason. The line handling (limits,
streaming, signals, per-line errors) is :mod:`coco_core.__main__`'s.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from coco_core.__main__ import LineError, load_line

DEFAULT_MODEL = Path(__file__).resolve().parents[3] / "models" / "grasping" / "coco_randn.npz"
#: largest accepted weight (w is normalised by nothing; huge values only risk overflow)
MAX_WEIGHT = 1e6


def parse_w(line: str, cfg) -> list[float]:
    """w of one input line; raises :class:`LineError` saying what to fix."""
    data = load_line(line, '; a line is {"w": [...], "mu": 0.1}')
    unknown = set(data) - {"w", "mu"}
    if unknown:
        raise LineError(f"unknown fields {sorted(unknown)}; allowed: w, mu")
    if "w" not in data:
        raise LineError("missing field 'w'")
    w = data["w"]
    if not isinstance(w, list) or len(w) != cfg.n_dir:
        got = f"a list of {len(w)}" if isinstance(w, list) else type(w).__name__
        raise LineError(
            f"w must be a list of {cfg.n_dir} numbers (one weight per wrench direction), got {got}"
        )
    out = []
    for i, v in enumerate(w):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise LineError(f"w[{i}] must be a JSON number, got {json.dumps(v)[:40]}")
        v = float(v)
        if not math.isfinite(v) or not 0 <= v <= MAX_WEIGHT:
            raise LineError(f"w[{i}] = {v} is outside [0, {MAX_WEIGHT:g}]; weights are non-negative")
        out.append(v)
    if "mu" in data:
        mu = data["mu"]
        if isinstance(mu, bool) or not isinstance(mu, (int, float)) or abs(float(mu) - cfg.mu) > 1e-12:
            raise LineError(
                f"mu is fixed at {cfg.mu} (the model was trained for it), got {json.dumps(mu)[:40]}"
            )
    return out


def load_solver(path: Path):
    """CoCo (top 10, ranked) from a saved classifier (``make grasping`` writes it)."""
    from coco_core.systems.grasping import learn
    from coco_core.systems.grasping.config import REFERENCE
    from coco_core.systems.grasping.online import Coco

    net, extra = learn.load(path)
    if "sets" not in extra or "reach" not in extra:
        raise ValueError(f"{path} holds no strategy dictionary (sets, reach): retrain with `make grasping`")
    return Coco(REFERENCE, net, extra["sets"].astype(int), extra["reach"], top_k=10, rank=True)


def solve_line(n: int, line: str, solver, forces: bool, budget_s: float | None) -> dict:
    """The output record of input line n; never raises."""
    try:
        if not line.strip():
            raise LineError("empty line")
        w = parse_w(line, solver.cfg)
    except (ValueError, TypeError) as exc:
        return {"status": "error", "error": f"line {n}: {exc}"}
    try:
        r = solver.solve(w)
    except Exception as exc:  # noqa: BLE001 - one line's failure is that line's error
        return {"status": "error", "error": f"line {n}: {type(exc).__name__}: {exc}"}
    if r["status"] != "feasible":
        return {
            "status": "error",
            "error": f"line {n}: {r.get('reason', 'the solver failed')}",
            "time_s": r["time_s"],
        }
    g = r["grasp"]
    late = budget_s is not None and r["time_s"] > budget_s
    out = {
        "status": "late" if late else "feasible",
        "quality": r["quality"],
        "y": [int(v) for v in g.y],
        "a": g.a.tolist(),
        "time_s": r["time_s"],
    }
    if forces:
        out["forces"] = g.forces.tolist()
    return out


def run(args) -> int:
    """The grasping branch of ``python -m coco_core solve`` (args from its parser)."""

    from coco_core import __main__ as cli

    fail = cli.fail
    bad = cli.path_error(args)
    if bad:
        return fail(bad)
    model = DEFAULT_MODEL if args.model is None else args.model
    if not model.exists():
        return fail(f"model {model} not found: train it with `make grasping` or pass --model")
    budget = None
    if args.budget_ms is not None:
        if not (math.isfinite(args.budget_ms) and args.budget_ms >= 0):
            return fail(f"--budget-ms must be a finite number >= 0, got {args.budget_ms}")
        budget = args.budget_ms / 1e3
    try:
        solver = load_solver(model)
        solver.solve([1.0 / solver.cfg.n_dir] * solver.cfg.n_dir)  # first-call setup stays out of time_s
    except (ValueError, OSError, KeyError) as exc:
        return fail(str(exc))

    def solve(lines):
        return (solve_line(n, line, solver, args.forces, budget) for n, line in enumerate(lines, 1))

    return cli.stream(args, solve, "grasps verified")
