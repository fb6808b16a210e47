"""``python -m coco_core solve --scenes IN.jsonl --out OUT.jsonl [--model PATH]``.

Each input line: ``{"x0": [4], "xg": [4], "obstacles": [[x_min, x_max, y_min, y_max], ...]}``
(``xg`` defaults to the config's goal), in metres and metres per second. Each output line, in
input order and written (and flushed) as soon as it is solved: ``{"status", "cost", "x", "u",
"n_solves", "n_screened", "time_s", "late"}``; a bad line gets ``{"status": "error", "error":
"line N: reason"}`` on its own output line and the others are still solved. ``-`` for
``--scenes`` or ``--out`` reads stdin or writes stdout. ``--engine fused`` runs the CNN's
forward pass on the opt-in fused engine (:mod:`coco_core.learn.numpy_engine`; its numbers
differ from the default ``numpy`` engine's in the last bits).

``--system cartpole``, ``--system grasping`` (any registered system other than the default
free-flyer; one code path, the generic online solver): input lines hold the system's
parameters by name (cart-pole ``{"x0": [4]}`` with an optional ``"xg"``; grasping ``{"w":
[12 weights >= 0]}`` with an optional ``"mu"``, fixed at 0.1); output lines ``{"status",
<the system's answer fields>, "time_s", "n_solves"}`` (cart-pole ``"cost", "x", "u", "y"``;
grasping ``"quality", "y", "a"`` and, with ``--forces``, ``"forces"``). The status is
feasible (verified), with ``--fallback scip`` optimal or infeasible when SCIP certified it,
error or time_limit with a reason otherwise; ``"late": true`` beside it marks a verified
answer that came after ``--budget-ms``.

``--system path/to/module.py:NAME``: a problem of your own, stated in cvxpy (NAME is a trained
``coco_core.CoCo``, or a cvxpy problem with ``--model`` the folder ``CoCo.save`` wrote); input
lines hold its Parameters by name, output lines ``{"status", "cost", <every Variable by
name>, "time_s", "n_solves"}``, the cost being the problem's objective at the answer.

Limits, per line (each breach is that line's error, never the batch's): at most
:data:`MAX_LINE_CHARS` characters and :data:`MAX_BOXES` boxes; every value a JSON number
(no strings, booleans or NaN) with ``|value| <= MAX_COORD``; and the scene must pass
:meth:`coco_core.systems.free_flyer.problem.Scene.check`
(start and goal on the table and within the velocity bounds, boxes overlapping the table and
within the big-M's reach).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import sys
import threading
from pathlib import Path

#: the paper-formulation CNN trained with coverage data (`make coverage`); Figures 2 and 3 use
#: models/paper/coco.pt
DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "models" / "paper-cover" / "coco.pt"

#: longest input line accepted, in characters (1,000 boxes of full-precision floats fit)
MAX_LINE_CHARS = 200_000
#: most boxes in one scene
MAX_BOXES = 1_000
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


def _number(value, where: str, bound: float = MAX_COORD) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise LineError(f"{where} must be a JSON number, got {json.dumps(value)[:40]}")
    value = float(value)
    if not math.isfinite(value) or abs(value) > bound:
        unit = " (metres)" if bound == MAX_COORD else ""
        raise LineError(f"{where} = {value} is outside the accepted range |value| <= {bound:g}{unit}")
    return value


def _vector(value, where: str, size: int, bound: float = MAX_COORD) -> list[float]:
    if not isinstance(value, list) or len(value) != size:
        got = f"a list of {len(value)}" if isinstance(value, list) else type(value).__name__
        raise LineError(f"{where} must be a list of {size} numbers, got {got}")
    return [_number(v, f"{where}[{i}]", bound) for i, v in enumerate(value)]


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


def parse_scene(line: str, config):
    """The scene of one input line; raises :class:`LineError` (a ValueError) saying what to fix."""
    from coco_core.systems.free_flyer.problem import Scene

    data = load_line(line, "; a scene needs 3 levels (object, obstacles, box)")
    unknown = set(data) - {"x0", "xg", "obstacles"}
    if unknown:
        raise LineError(f"unknown fields {sorted(unknown)}; allowed: x0, xg, obstacles")
    for key in ("x0", "obstacles"):
        if key not in data:
            raise LineError(f"missing field {key!r}")
    x0 = _vector(data["x0"], "x0", 4)
    xg = _vector(data["xg"], "xg", 4) if "xg" in data else config.goal
    boxes = data["obstacles"]
    if not isinstance(boxes, list):
        raise LineError(f"obstacles must be a list of boxes, got {type(boxes).__name__}")
    if len(boxes) > MAX_BOXES:
        raise LineError(f"{len(boxes)} boxes; at most {MAX_BOXES} per scene")
    boxes = [_vector(b, f"obstacles[{j}]", 4) for j, b in enumerate(boxes)]
    return Scene(x0, xg, boxes, config)


def _error(n: int, reason: str) -> dict:
    return {"status": "error", "error": f"line {n}: {reason}"}


def solve_line(n: int, line: str, solver, config, warmed: set) -> dict:
    """The output record of input line n; never raises (an unexpected failure is its error)."""
    try:
        if not line.strip():
            raise LineError("empty line")
        scene = parse_scene(line, config)
    except (ValueError, TypeError) as exc:
        return _error(n, str(exc))
    except (MemoryError, RecursionError, OverflowError) as exc:
        return _error(n, f"{type(exc).__name__}: {exc}")
    try:
        if scene.n_obstacles not in warmed:  # first-call costs stay out of time_s
            solver.warm_up(scene)
            warmed.add(scene.n_obstacles)
        out = solver.solve(scene).to_json()
    except Exception as exc:  # noqa: BLE001 - one line's failure is that line's error
        return _error(n, f"{type(exc).__name__}: {exc}")
    if out["status"] == "error":
        out["error"] = f"line {n}: {out.get('error') or 'the solver failed'}"
    return out


def solve_lines(lines, solver, config):
    """One output per input line, in order, yielded as each is solved (a blank line is an error
    line too, so that output line n always answers input line n)."""
    warmed: set = set()
    for n, line in enumerate(lines, 1):
        yield solve_line(n, line, solver, config, warmed)


def read_lines(f):
    """Lines of a text stream without their newline; a line over MAX_LINE_CHARS is read in
    bounded pieces and comes back truncated to MAX_LINE_CHARS + 1 characters (so it fails the
    length check without ever being held whole)."""
    while True:
        line = f.readline(MAX_LINE_CHARS + 2)
        if not line:
            return
        if not line.endswith("\n") and len(line) > MAX_LINE_CHARS:
            while True:  # skip the rest of the overlong line
                rest = f.readline(1 << 20)
                if not rest or rest.endswith("\n"):
                    break
        yield line.rstrip("\r\n")[: MAX_LINE_CHARS + 1]


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve() or (b.exists() and os.path.samefile(a, b))
    except OSError:
        return False


class _Stop(BaseException):
    """SIGTERM or SIGINT: not an Exception, so no solver's catch-all turns it into a status."""


class _Signals:
    """SIGTERM/SIGINT stop the run at once, except while a line is being written: then the
    line is finished first, so the output never ends in half a record."""

    def __init__(self):
        self.writing, self.pending = False, None

    def __enter__(self):
        main = threading.current_thread() is threading.main_thread()  # handlers only go there
        self.old = {s: signal.signal(s, self._handle) for s in (signal.SIGTERM, signal.SIGINT) if main}
        return self

    def __exit__(self, *exc):
        for s, h in self.old.items():
            signal.signal(s, h)

    def _handle(self, signum, frame):
        self.pending = signal.Signals(signum).name
        if not self.writing:
            raise _Stop(self.pending)

    def check(self):
        if self.pending:
            raise _Stop(self.pending)


def write_records(records, out, signals: _Signals, done: list[int]) -> None:
    """Write each record as one JSON line and flush it before the next is solved. A failed
    write (a full disk) is truncated away, so the file ends with the last whole line; the
    error propagates. ``done`` counts [lines written, feasible ones]."""
    for record in records:
        text = json.dumps(record) + "\n"
        signals.writing = True
        try:
            good = out.tell() if out.seekable() else None
        except OSError:
            good = None
        try:
            out.write(text)
            out.flush()
        except OSError:
            if good is not None:
                with contextlib.suppress(OSError, ValueError):
                    out.truncate(good)
            raise
        signals.writing = False
        done[0] += 1
        done[1] += record["status"] in ("feasible", "optimal")
        signals.check()


def fail(msg: str) -> int:
    """Print a usage error; the exit status 2."""
    print(f"error: {msg}", file=sys.stderr)
    return 2


def path_error(args) -> str | None:
    """What is wrong with --scenes / --out (``-``: stdin / stdout) before any solve, or None."""
    stdin, stdout = str(args.scenes) == "-", str(args.out) == "-"
    if not stdin and not args.scenes.is_file():
        return f"--scenes {args.scenes} is not a readable file (use - for stdin)"
    if not stdin and not stdout and _same_file(args.scenes, args.out):
        return f"--out {args.out} is the input file; write the results to another path"
    return None


def stream(args, solve, counted: str) -> int:
    """Open --scenes and --out, write ``solve(lines)`` record by record (:func:`write_records`)
    under SIGTERM/SIGINT handling, close both; the summary line counts ``counted`` records."""
    stdin, stdout = str(args.scenes) == "-", str(args.out) == "-"
    try:
        if stdout:
            out = sys.stdout
        else:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            out = open(args.out, "w")  # noqa: SIM115 - closed below
        src = sys.stdin if stdin else open(args.scenes, errors="replace")  # noqa: SIM115
    except OSError as exc:
        return fail(f"cannot open {exc.filename}: {exc.strerror}")
    dest = "stdout" if stdout else args.out
    done = [0, 0]  # lines written, of which feasible
    rc = 0
    try:
        with _Signals() as signals:
            write_records(solve(read_lines(src)), out, signals, done)
    except _Stop as stop:
        print(f"stopped by {stop}: the {done[0]} finished lines are in {dest}", file=sys.stderr)
        rc = 130 if str(stop) == "SIGINT" else 143
    except OSError as exc:
        print(f"error: writing {dest} failed after {done[0]} lines: {exc.strerror or exc}", file=sys.stderr)
        rc = 1
    finally:
        with contextlib.suppress(OSError):
            if not stdin:
                src.close()
            if not stdout:
                out.close()
    if rc == 0:
        print(f"{done[1]}/{done[0]} {counted} -> {dest}", file=sys.stderr)
    return rc


def run_solve(args) -> int:
    from coco_core.learn.checkpoint import load_predictor
    from coco_core.online.search import OnlineSettings
    from coco_core.systems.free_flyer.predictors import set_engine
    from coco_core.systems.free_flyer.system import online_solver

    bad = path_error(args)
    if bad:
        return fail(bad)
    if not args.model.exists():
        return fail(f"model {args.model} not found: train one with `make train` or pass --model")
    changes = {"extra_solves": args.extra_solves}
    if args.max_solves is not None:
        changes["max_solves"] = args.max_solves
    if args.budget_ms is not None:
        if not (math.isfinite(args.budget_ms) and args.budget_ms >= 0):
            return fail(f"--budget-ms must be a finite number >= 0, got {args.budget_ms}")
        changes["time_budget"] = args.budget_ms / 1e3
    try:
        settings = OnlineSettings(**changes)
        predictor = set_engine(load_predictor(args.model), args.engine)
        solver = online_solver(predictor, predictor.config, settings)
    except (ValueError, OSError, RuntimeError) as exc:
        return fail(str(exc))
    # the output is opened (created or truncated) before any solve, so a bad path fails now
    return stream(args, lambda lines: solve_lines(lines, solver, predictor.config), "scenes solved feasibly")


# ---- any registered system other than the free-flyer (``--system NAME``)

SYSTEM_MODELS = Path(__file__).resolve().parent.parent / "models"
#: each system's default predictor under models/<system>/ (coco.npz where not listed)
SYSTEM_DEFAULT_MODEL = {"cartpole": "coco_plus.npz", "grasping": "coco_randn.npz"}


def default_model(system: str) -> Path:
    return SYSTEM_MODELS / system / SYSTEM_DEFAULT_MODEL.get(system, "coco.npz")


def parse_theta(line: str, system):
    """θ of one input line for a registered system: a JSON object of the system's parameters
    (by name; a parameter the system defaults may be left out), each a list of numbers, and
    the extra fields the system's :meth:`~coco_core.systems.base.System.check_theta` checks
    itself (:meth:`~coco_core.systems.base.System.input_extras`)."""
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
            theta[p.name] = np.reshape(_vector(flat, p.name, p.size, bound), p.shape)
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


def solve_system_line(n: int, line: str, solver, fallback, warmed: list, detail: bool = False) -> dict:
    """The output record of input line n for a registered system; never raises."""
    system = solver.system
    try:
        if not line.strip():
            raise LineError("empty line")
        theta = parse_theta(line, system)
    except (ValueError, TypeError) as exc:
        return _error(n, str(exc))
    except (MemoryError, RecursionError, OverflowError) as exc:
        return _error(n, f"{type(exc).__name__}: {exc}")
    try:
        if not warmed:
            solver.warm_up(theta)
            warmed.append(True)
        a = solver.solve(theta)
        if a.status != "feasible" and fallback is not None:
            a = fallback(theta, a)
        out = system_record(system, a, solver.settings.time_budget, theta, detail)
    except Exception as exc:  # noqa: BLE001 - one line's failure is that line's error
        return _error(n, f"{type(exc).__name__}: {exc}")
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


def is_user_system(spec: str) -> bool:
    return ":" in spec or spec.endswith(".py")


def user_coco(spec: str, model: Path | None):
    """``--system path/to/module.py:NAME``: NAME in that file is a trained
    :class:`~coco_core.cvx.coco.CoCo`, a cvxpy Problem (then ``--model`` is the folder
    ``CoCo.save`` wrote), or a function of no arguments returning either."""
    import importlib.util

    path, _, name = spec.rpartition(":")
    if not path.endswith(".py") or not name.isidentifier():
        raise ValueError(f"--system takes a registered name or path/to/module.py:NAME, got {spec!r}")
    file = Path(path)
    if not file.is_file():
        raise ValueError(f"--system {spec}: {path} is not a file")
    try:
        mod_spec = importlib.util.spec_from_file_location(f"coco_user_{file.stem}", file)
        module = importlib.util.module_from_spec(mod_spec)
        mod_spec.loader.exec_module(module)
    except Exception as exc:  # noqa: BLE001 - the user's file failed: say so
        raise ValueError(f"--system {spec}: running {path} failed: {type(exc).__name__}: {exc}") from None
    if not hasattr(module, name):
        raise ValueError(f"--system {spec}: {path} defines no {name!r}")
    import cvxpy as cp

    from coco_core.cvx.coco import CoCo

    obj = getattr(module, name)
    if callable(obj) and not isinstance(obj, (CoCo, cp.Problem)):
        obj = obj()
    if isinstance(obj, cp.Problem):
        if model is None:
            raise ValueError(f"--system {spec} is a cvxpy problem: pass --model, the folder CoCo.save wrote")
        return CoCo.load(model, obj)
    if isinstance(obj, CoCo):
        if model is not None:
            return CoCo.load(model, obj.problem)
        if obj.ranker is None:
            raise ValueError(f"--system {spec} is an untrained CoCo: train it in the file or pass --model")
        return obj
    raise ValueError(f"--system {spec}: {name} is a {type(obj).__name__}, not a CoCo or a cvxpy Problem")


def run_solve_system(args) -> int:
    from coco_core.generic.predictors import load_ranker
    from coco_core.online.solver import OnlineSolver, settings_for
    from coco_core.systems import get_system

    bad = path_error(args)
    if bad:
        return fail(bad)
    if args.engine != "numpy":
        return fail(f"--engine {args.engine} is for the free-flyer's CNN: leave it out for {args.system}")
    model = args.model or (None if is_user_system(args.system) else default_model(args.system))
    changes = {}
    if args.max_solves is not None:
        changes["max_solves"] = args.max_solves
    if args.budget_ms is not None:
        if not (math.isfinite(args.budget_ms) and args.budget_ms >= 0):
            return fail(f"--budget-ms must be a finite number >= 0, got {args.budget_ms}")
        changes["time_budget"] = args.budget_ms / 1e3
    try:
        if is_user_system(args.system):
            coco = user_coco(args.system, args.model)
            system = coco.system
            solver = coco.solver(changes.get("time_budget", 0.010), changes.get("max_solves"))
        else:
            system = get_system(args.system)
            ranker = load_ranker(model)
            solver = OnlineSolver(system, ranker, settings_for(ranker, system, **changes))
    except (ValueError, OSError, RuntimeError) as exc:
        return fail(str(exc))
    fallback = scip_fallback(system) if args.fallback == "scip" else None
    warmed: list = []

    def solve(lines):
        return (
            solve_system_line(n, line, solver, fallback, warmed, args.forces)
            for n, line in enumerate(lines, 1)
        )

    return stream(args, solve, "problems solved feasibly")


def main(argv: list[str] | None = None) -> int:
    from coco_core.commands import COMMANDS, run

    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in COMMANDS:  # generate, train, evaluate: coco_core.commands
        return run(argv[0], argv[1:])
    ap = argparse.ArgumentParser(prog="python -m coco_core", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name, about in COMMANDS.items():
        sub.add_parser(name, help=f"{about} (--system NAME; see {name} --help)", add_help=False)
    s = sub.add_parser("solve", help="solve scenes with CoCo online")
    s.add_argument("--scenes", type=Path, required=True, help="JSON lines in; - for stdin")
    s.add_argument("--out", type=Path, required=True, help="JSON lines out; - for stdout")
    s.add_argument(
        "--system",
        default="free_flyer",
        help="a registered system (default: the free-flyer), or path/to/module.py:NAME "
        "(a CoCo or a cvxpy problem)",
    )
    s.add_argument("--model", type=Path, default=None, help="default: the system's committed CoCo model")
    s.add_argument(
        "--fallback",
        choices=["scip", "none"],
        default="none",
        help="other systems: when CoCo finds no verified point, solve with SCIP (late if over budget)",
    )
    s.add_argument(
        "--forces",
        action="store_true",
        help="other systems: add the bulky answer fields (grasping: the forces)",
    )
    s.add_argument("--max-solves", type=int, default=None)
    s.add_argument("--budget-ms", type=float, default=None)
    s.add_argument(
        "--extra-solves", type=int, default=0, help="after the first feasible, try more; keep the best"
    )
    s.add_argument(
        "--engine",
        choices=["numpy", "fused"],
        default="numpy",
        help="the CNN's forward pass: numpy (default; the published numbers) or the opt-in fused "
        "one (compiled; last bits differ)",
    )
    args = ap.parse_args(argv)
    if args.system != "free_flyer":
        return run_solve_system(args)
    if args.model is None:
        args.model = DEFAULT_MODEL
    return run_solve(args)


if __name__ == "__main__":
    raise SystemExit(main())
