"""``python -m coco_core solve --scenes IN.jsonl --out OUT.jsonl [--model PATH]``.

Each input line: ``{"x0": [4], "xg": [4], "obstacles": [[x_min, x_max, y_min, y_max], ...]}``
with any number of boxes (``xg`` defaults to the config's goal). Each output line, in input
order: ``{"status", "cost", "x", "u", "n_solves", "n_screened", "time_s"}``; a bad line gets
``{"status": "error", "error": ...}`` on its own output line and the others are still solved.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "models" / "paper" / "coco.pt"


def parse_scene(line: str, config):
    from coco_core.problem import Scene

    data = json.loads(line)
    if not isinstance(data, dict):
        raise ValueError("each line must be a JSON object")
    unknown = set(data) - {"x0", "xg", "obstacles"}
    if unknown:
        raise ValueError(f"unknown fields {sorted(unknown)}")
    for key in ("x0", "obstacles"):
        if key not in data:
            raise ValueError(f"missing field {key!r}")
    return Scene(data["x0"], data.get("xg", config.goal), data["obstacles"], config)


def solve_lines(lines, solver, config) -> list[dict]:
    """One output per input line, in order (a blank line is an error line too, so that output
    line n always answers input line n)."""
    out, warmed = [], set()
    for n, line in enumerate(lines, 1):
        try:
            if not line.strip():
                raise ValueError("empty line")
            scene = parse_scene(line, config)
        except (ValueError, TypeError) as exc:  # JSONDecodeError is a ValueError
            out.append({"status": "error", "error": f"line {n}: {exc}"})
            continue
        if scene.n_obstacles not in warmed:  # first-call costs stay out of time_s
            solver.warm_up(scene)
            warmed.add(scene.n_obstacles)
        out.append(solver.solve(scene).to_json())
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m coco_core", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("solve", help="solve scenes with CoCo online")
    s.add_argument("--scenes", type=Path, required=True)
    s.add_argument("--out", type=Path, required=True)
    s.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    s.add_argument("--max-solves", type=int, default=None)
    s.add_argument("--budget-ms", type=float, default=None)
    s.add_argument(
        "--extra-solves", type=int, default=0, help="after the first feasible, try more; keep the best"
    )
    args = ap.parse_args(argv)

    from coco_core.models import load_predictor
    from coco_core.online import OnlineSettings, OnlineSolver

    if not args.model.exists():
        print(f"model {args.model} not found: train one with `make train` or pass --model", file=sys.stderr)
        return 2
    predictor = load_predictor(args.model)
    changes = {"extra_solves": args.extra_solves}
    if args.max_solves is not None:
        changes["max_solves"] = args.max_solves
    if args.budget_ms is not None:
        changes["time_budget"] = args.budget_ms / 1e3
    try:
        settings = OnlineSettings(**changes)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    solver = OnlineSolver(predictor, predictor.config, settings)
    results = solve_lines(args.scenes.read_text().splitlines(), solver, predictor.config)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "w") as f:
        for r in results:
            f.write(json.dumps(r) + "\n")
    n_ok = sum(r["status"] == "optimal" for r in results)
    print(f"{n_ok}/{len(results)} scenes solved feasibly -> {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
