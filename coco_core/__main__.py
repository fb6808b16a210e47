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
:data:`~coco_core.generic.lines.MAX_LINE_CHARS` characters and
:data:`~coco_core.systems.free_flyer.lines.MAX_BOXES` boxes; every value a JSON number (no
strings, booleans or NaN) with ``|value| <= MAX_COORD``; and the scene must pass
:meth:`coco_core.systems.free_flyer.problem.Scene.check`
(start and goal on the table and within the velocity bounds, boxes overlapping the table and
within the big-M's reach).

Which lines a system takes and what it answers is its line codec
(:meth:`coco_core.systems.base.System.line_codec`: θ lines by default,
:mod:`coco_core.generic.lines`; the free-flyer's scene lines,
:mod:`coco_core.systems.free_flyer.lines`); this module reads, writes and stops the same way
for every system.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import math
import os
import signal
import sys
import threading
from pathlib import Path

from coco_core.generic.lines import MAX_LINE_CHARS
from coco_core.systems.base import LineCodec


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


SYSTEM_MODELS = Path(__file__).resolve().parent.parent / "models"
#: each registered system's default model, under models/ (<system>/coco.npz where not listed)
SYSTEM_DEFAULT_MODEL = {
    "free_flyer": "paper-cover/coco.pt",  # the paper-formulation CNN with coverage data (`make coverage`)
    "cartpole": "cartpole/coco_plus.npz",
    "grasping": "grasping/coco_randn.npz",
}


def default_model(system: str) -> Path:
    return SYSTEM_MODELS / SYSTEM_DEFAULT_MODEL.get(system, f"{system}/coco.npz")


#: the free-flyer's default model; Figures 2 and 3 use models/paper/coco.pt
DEFAULT_MODEL = default_model("free_flyer")


def line_codec(system) -> LineCodec:
    """The :class:`~coco_core.systems.base.LineCodec` the system's
    :meth:`~coco_core.systems.base.System.line_codec` names."""
    spec = system.line_codec()
    module, _, attr = spec.partition(":")
    codec = getattr(importlib.import_module(module), attr, None)
    if not isinstance(codec, LineCodec):
        raise TypeError(f"{system.name}.line_codec() names {spec}, which is not a LineCodec")
    return codec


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


def run_solve(args) -> int:
    """``solve``: the system (registered, or the user's file and its CoCo), its line codec, the
    stream; every system takes this one path."""
    from coco_core.systems import get_system

    bad = path_error(args)
    if bad:
        return fail(bad)
    changes = {}
    if args.max_solves is not None:
        changes["max_solves"] = args.max_solves
    if args.budget_ms is not None:
        if not (math.isfinite(args.budget_ms) and args.budget_ms >= 0):
            return fail(f"--budget-ms must be a finite number >= 0, got {args.budget_ms}")
        changes["time_budget"] = args.budget_ms / 1e3
    try:
        if is_user_system(args.system):
            if args.engine != "numpy":
                raise ValueError(
                    f"--engine {args.engine} is for the free-flyer's CNN: leave it out for {args.system}"
                )
            coco = user_coco(args.system, args.model)
            codec = line_codec(coco.system)
            solver = coco.solver(changes.get("time_budget", 0.010), changes.get("max_solves"))
        else:
            system = get_system(args.system)
            codec = line_codec(system)
            solver = codec.solver(system, args.model or default_model(args.system), changes, args)
    except (ValueError, OSError, RuntimeError) as exc:
        return fail(str(exc))
    # the output is opened (created or truncated) before any solve, so a bad path fails now
    return stream(args, codec.answers(solver, args), codec.counted)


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
    return run_solve(ap.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
