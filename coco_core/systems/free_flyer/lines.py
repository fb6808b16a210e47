"""The free-flyer's lines for ``python -m coco_core solve`` (:data:`SCENE_LINES`, its
:meth:`~coco_core.systems.free_flyer.system.FreeFlyer.line_codec`): scenes with any number of
boxes in, trajectories out.

Each input line: ``{"x0": [4], "xg": [4], "obstacles": [[x_min, x_max, y_min, y_max], ...]}``
(``xg`` defaults to the config's goal), in metres and metres per second, at most
:data:`MAX_BOXES` boxes, and the scene must pass :meth:`~.problem.Scene.check`. Each output
line: :meth:`coco_core.online.solver.OnlineResult.to_json`. The model is a CNN checkpoint
(``.pt``); its config is the solver's.
"""

from __future__ import annotations

from coco_core.generic.lines import LineError, error_record, load_line, parse_line, vector
from coco_core.systems.base import LineCodec

#: most boxes in one scene
MAX_BOXES = 1_000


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
    x0 = vector(data["x0"], "x0", 4)
    xg = vector(data["xg"], "xg", 4) if "xg" in data else config.goal
    boxes = data["obstacles"]
    if not isinstance(boxes, list):
        raise LineError(f"obstacles must be a list of boxes, got {type(boxes).__name__}")
    if len(boxes) > MAX_BOXES:
        raise LineError(f"{len(boxes)} boxes; at most {MAX_BOXES} per scene")
    boxes = [vector(b, f"obstacles[{j}]", 4) for j, b in enumerate(boxes)]
    return Scene(x0, xg, boxes, config)


def solve_line(n: int, line: str, solver, config, warmed: set) -> dict:
    """The output record of input line n; never raises (an unexpected failure is its error)."""
    scene, bad = parse_line(n, line, lambda text: parse_scene(text, config))
    if bad is not None:
        return bad
    try:
        if scene.n_obstacles not in warmed:  # first-call costs stay out of time_s
            solver.warm_up(scene)
            warmed.add(scene.n_obstacles)
        out = solver.solve(scene).to_json()
    except Exception as exc:  # noqa: BLE001 - one line's failure is that line's error
        return error_record(n, f"{type(exc).__name__}: {exc}")
    if out["status"] == "error":
        out["error"] = f"line {n}: {out.get('error') or 'the solver failed'}"
    return out


def solve_lines(lines, solver, config):
    """One output per input line, in order, yielded as each is solved (a blank line is an error
    line too, so that output line n always answers input line n)."""
    warmed: set = set()
    for n, line in enumerate(lines, 1):
        yield solve_line(n, line, solver, config, warmed)


def _solver(system, model, changes: dict, args):
    """The checkpoint's CNN on scenes of the checkpoint's config (``--extra-solves`` too)."""
    from coco_core.learn.checkpoint import load_predictor
    from coco_core.online.search import OnlineSettings
    from coco_core.systems.free_flyer.predictors import set_engine
    from coco_core.systems.free_flyer.system import online_solver

    if not model.exists():
        raise ValueError(f"model {model} not found: train one with `make train` or pass --model")
    settings = OnlineSettings(**changes, extra_solves=args.extra_solves)
    predictor = set_engine(load_predictor(model), args.engine)
    return online_solver(predictor, predictor.config, settings)


def _answers(solver, args):
    return lambda lines: solve_lines(lines, solver, solver.system.config)


#: scene lines
SCENE_LINES = LineCodec(solver=_solver, answers=_answers, counted="scenes solved feasibly")
