"""The ``solve`` command under bad input and faults: one error line per bad line, nothing lost."""

import json

import pytest

from coco_core.__main__ import MAX_BOXES, MAX_LINE_CHARS, read_lines, solve_lines
from coco_core.config import FreeFlyerConfig

CFG = FreeFlyerConfig()
GOOD = {"x0": [0.2, 0.2, 0.0, 0.0], "obstacles": [[1.0, 1.5, 1.0, 1.5]]}


class Stub:
    """Stands in for OnlineSolver: records what it was asked to solve."""

    def __init__(self):
        self.solved = []

    def warm_up(self, scene):
        pass

    def solve(self, scene):
        self.solved.append(scene)
        return type("R", (), {"to_json": lambda _: {"status": "feasible", "n": scene.n_obstacles}})()


def run(lines):
    stub = Stub()
    return list(solve_lines(lines, stub, CFG)), stub


def test_hostile_lines_are_each_their_own_error():
    good = json.dumps(GOOD)
    deep = "[" * 1200 + "]" * 1200
    big_int = json.dumps({"x0": [0.2, 0.2, 0, 0], "obstacles": []}).replace("0.2,", "1" * 401 + ",", 1)
    many = json.dumps({"x0": [0.2, 0.2, 0, 0], "obstacles": [[1, 1.5, 1, 1.5]] * (MAX_BOXES + 1)})
    huge = '{"x0": [0.2, 0.2, 0, 0], "obstacles": [' + "[1, 1.5, 1, 1.5], " * 1_300_000 + "[1, 1.5, 1, 1.5]]}"
    nested_obj = '{"x0": ' + '{"a": ' * 1200 + "1" + "}" * 1201
    out, stub = run([good, deep, big_int, many, huge, nested_obj, good])
    assert [o["status"] for o in out] == ["feasible"] + ["error"] * 5 + ["feasible"]
    assert "nested too deeply" in out[1]["error"] and out[1]["error"].startswith("line 2: ")
    assert "digits" in out[2]["error"]
    assert f"at most {MAX_BOXES}" in out[3]["error"]
    assert f"longer than {MAX_LINE_CHARS}" in out[4]["error"]
    assert "nested too deeply" in out[5]["error"]
    assert len(stub.solved) == 2


def test_exactly_max_boxes_is_accepted():
    line = json.dumps({"x0": [0.2, 0.2, 0, 0], "obstacles": [[1, 1.5, 1, 1.5]] * MAX_BOXES})
    assert len(line) <= MAX_LINE_CHARS
    out, _ = run([line])
    assert out == [{"status": "feasible", "n": MAX_BOXES}]


def test_overlong_lines_are_read_in_bounded_pieces(tmp_path):
    path = tmp_path / "in.jsonl"
    path.write_text("a" * (3 * MAX_LINE_CHARS) + "\nshort\n" + "b" * (MAX_LINE_CHARS + 5))
    with open(path) as f:
        lines = list(read_lines(f))
    assert [len(x) for x in lines] == [MAX_LINE_CHARS + 1, 5, MAX_LINE_CHARS + 1]
    assert lines[1] == "short"
