"""The ``solve`` command under bad input and faults: one error line per bad line, nothing lost."""

import json

import pytest

from coco_core.__main__ import read_lines
from coco_core.generic.lines import MAX_LINE_CHARS
from coco_core.systems.base import LineCodec
from coco_core.systems.example import Example
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.lines import MAX_BOXES, solve_lines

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


# --- the command itself: streamed output, checked paths, signals, pipes


def _scene_lines(n):
    from coco_core.systems.free_flyer.sampler import sample_scene

    scenes = [sample_scene(i, 7, CFG) for i in range(n)]
    return [
        json.dumps({"x0": s.x0.tolist(), "xg": s.xg.tolist(), "obstacles": s.boxes.tolist()}) for s in scenes
    ]


def _main(*args):
    from coco_core.__main__ import DEFAULT_MODEL, main

    if not DEFAULT_MODEL.exists():
        pytest.skip("no committed paper model")
    return main(["solve", *map(str, args), "--budget-ms", "200"])


def test_same_path_and_unwritable_out_are_refused_before_any_solve(tmp_path, monkeypatch, capsys):
    from coco_core.online.solver import OnlineSolver

    calls = []
    monkeypatch.setattr(OnlineSolver, "solve", lambda self, scene: calls.append(scene))
    src = tmp_path / "in.jsonl"
    text = "\n".join(_scene_lines(2)) + "\n"
    src.write_text(text)
    assert _main("--scenes", src, "--out", src) == 2
    assert "is the input file" in capsys.readouterr().err and src.read_text() == text
    (tmp_path / "link.jsonl").symlink_to(src)
    assert _main("--scenes", src, "--out", tmp_path / "link.jsonl") == 2
    assert src.read_text() == text
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert _main("--scenes", src, "--out", blocker / "out.jsonl") == 2
    assert "cannot open" in capsys.readouterr().err
    assert _main("--scenes", src, "--out", tmp_path) == 2  # a directory
    assert calls == []


def test_stdin_to_stdout(monkeypatch, capsys):
    import io

    lines = _scene_lines(2)
    monkeypatch.setattr("sys.stdin", io.StringIO("\n".join([lines[0], "[]", lines[1]]) + "\n"))
    assert _main("--scenes", "-", "--out", "-") == 0
    out = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [o["status"] for o in out][1] == "error" and len(out) == 3
    assert out[0]["status"] in ("feasible", "no_candidate", "time_limit") and out[0]["n_solves"] >= 1


def test_engine_flag_selects_the_forward_pass(monkeypatch, capsys):
    """--engine fused solves with the fused engine (the same statuses here as the default);
    its choices are the engines'; for another system it is refused before any solve."""
    import io

    from coco_core.learn.numpy_engine import ENGINES
    from coco_core.systems.free_flyer import predictors

    chosen = []
    real = predictors.set_engine
    monkeypatch.setattr(predictors, "set_engine", lambda p, e: chosen.append(e) or real(p, e))
    lines = _scene_lines(2)
    answers = {}
    for engine in ENGINES:
        monkeypatch.setattr("sys.stdin", io.StringIO("\n".join(lines) + "\n"))
        assert _main("--scenes", "-", "--out", "-", "--engine", engine) == 0
        answers[engine] = [json.loads(x)["status"] for x in capsys.readouterr().out.splitlines()]
    assert chosen == list(ENGINES) and answers["fused"] == answers["numpy"] and len(answers["fused"]) == 2
    with pytest.raises(SystemExit):
        _main("--scenes", "-", "--out", "-", "--engine", "fast")
    assert "invalid choice: 'fast'" in capsys.readouterr().err
    from coco_core.__main__ import main

    assert main(["solve", "--scenes", "-", "--out", "-", "--system", "cartpole", "--engine", "fused"]) == 2
    assert "--engine fused is for the free-flyer's CNN" in capsys.readouterr().err


def test_full_disk_keeps_the_whole_lines_written_before(monkeypatch):
    import errno
    import io

    from coco_core.__main__ import _Signals, write_records

    class FillsUp(io.StringIO):
        def write(self, text):
            if self.tell() + len(text) > 50:
                super().write(text[:7])  # half a record, then the disk is full
                raise OSError(errno.ENOSPC, "No space left on device")
            return super().write(text)

    out, done = FillsUp(), [0, 0]
    records = iter([{"status": "feasible", "i": i} for i in range(10)])
    with pytest.raises(OSError), _Signals() as signals:
        write_records(records, out, signals, done)
    lines = out.getvalue().splitlines()
    assert done == [len(lines), len(lines)] and len(lines) >= 1
    assert [json.loads(x)["i"] for x in lines] == list(range(len(lines)))
    assert out.getvalue().endswith("\n")


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_signal_leaves_every_finished_line_on_disk(tmp_path, sig):
    import os
    import signal
    import subprocess
    import sys
    import time

    from coco_core.__main__ import DEFAULT_MODEL

    if not DEFAULT_MODEL.exists():
        pytest.skip("no committed paper model")
    src, dst = tmp_path / "in.jsonl", tmp_path / "out.jsonl"
    src.write_text("\n".join(_scene_lines(3) * 3000) + "\n")
    cmd = [sys.executable, "-m", "coco_core", "solve", "--scenes", src, "--out", dst, "--budget-ms", "200"]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and (not dst.exists() or dst.read_text().count("\n") < 3):
        time.sleep(0.1)
    proc.send_signal(getattr(signal, sig))
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == (143 if sig == "SIGTERM" else 130), err
    text = dst.read_text()
    assert text.endswith("\n") and f"the {text.count(os.linesep)} finished lines" in err
    out = [json.loads(x) for x in text.splitlines()]
    assert 3 <= len(out) < 9000


def test_numeric_strings_booleans_and_nan_are_not_numbers():
    bad = [
        {"x0": ["0.2", 0.2, 0, 0], "obstacles": []},
        {"x0": [True, 0.2, 0, 0], "obstacles": []},
        {"x0": [0.2, 0.2, 0, 0], "xg": [3, 2, False, 0], "obstacles": []},
        {"x0": [0.2, 0.2, 0, 0], "obstacles": [[1, "1.5", 1, 1.5]]},
        {"x0": [0.2, 0.2, 0, 0], "obstacles": [[1, 1.5, 1, None]]},
        {"x0": [0.2, 0.2, 0, 0], "obstacles": [1, 1.5, 1, 1.5]},
        {"x0": [0.2, 0.2, 0, 0], "obstacles": "none"},
    ]
    lines = [json.dumps(b) for b in bad] + ['{"x0": [NaN, 0.2, 0, 0], "obstacles": []}']
    out, stub = run(lines)
    assert [o["status"] for o in out] == ["error"] * len(lines) and not stub.solved
    assert all("x0[0] must be a JSON number" in o["error"] for o in out[:2])
    assert "xg[2]" in out[2]["error"] and "obstacles[0][1]" in out[3]["error"]
    assert "obstacles[0][3]" in out[4]["error"] and "obstacles[0] must be a list of 4" in out[5]["error"]
    assert "obstacles must be a list" in out[6]["error"] and "NaN is not a number" in out[7]["error"]


def test_settings_types_are_consistent():
    import numpy as np

    from coco_core.learn.train_loop import TrainSettings
    from coco_core.online.search import OnlineSettings

    s = OnlineSettings(max_solves=np.int64(4), top_k=np.int32(2), time_budget=np.float32(0.02))
    assert type(s.max_solves) is int and s.max_solves == 4 and type(s.time_budget) is float
    assert OnlineSettings(time_budget=float("inf"), pair_screen=np.bool_(False)).pair_screen is False
    for field, value in [("max_solves", True), ("top_k", 2.0), ("extra_solves", "1"), ("widen_to", -1)]:
        with pytest.raises(ValueError, match=f"{field} must be an integer"):
            OnlineSettings(**{field: value})
    with pytest.raises(ValueError, match="max_solves must be an integer >= 1, got None"):
        OnlineSettings(max_solves=None)
    for value in (None, True, float("nan"), -1.0, "0.01"):
        with pytest.raises(ValueError, match="time_budget must be a number >= 0"):
            OnlineSettings(time_budget=value)
    with pytest.raises(ValueError, match="pair_screen must be True or False"):
        OnlineSettings(pair_screen=1)
    assert TrainSettings(epochs=np.int32(3)).epochs == 3
    for field, value in [("epochs", True), ("epochs", None), ("batch_size", 0), ("lr", "1e-3"), ("lr", None)]:
        with pytest.raises(ValueError, match=field):
            TrainSettings(**{field: value})


# ---- the line codec is the system's (System.line_codec), one path for every system


def _toy_solver(system, model, changes, args):
    return {"system": system.name, "model": str(model), "changes": changes, "extra": args.extra_solves}


def _toy_answers(solver, args):
    def solve(lines):
        for n, line in enumerate(lines, 1):
            yield {"status": "feasible" if line == "ok" else "error", "n": n, "line": line, **solver}

    return solve


TOY_LINES = LineCodec(solver=_toy_solver, answers=_toy_answers, counted="toy lines answered")


class _Toy(Example):
    name = "toy_lines"

    def line_codec(self) -> str:
        return "tests.test_cli:TOY_LINES"


class _Broken(Example):
    name = "toy_broken"

    def line_codec(self) -> str:
        return "tests.test_cli:CFG"  # not a LineCodec


def test_solve_reads_and_answers_with_the_codec_the_system_declares(monkeypatch, capsys):
    import io

    import coco_core.systems as systems
    from coco_core.__main__ import SYSTEM_MODELS, line_codec, main
    from coco_core.generic.lines import THETA_LINES
    from coco_core.systems import get_system, register
    from coco_core.systems.free_flyer.lines import SCENE_LINES

    monkeypatch.setattr(systems, "_FACTORIES", dict(systems._FACTORIES))  # the toys leave with the test
    assert line_codec(get_system("example")) is THETA_LINES  # the default
    assert line_codec(get_system("free_flyer")) is SCENE_LINES
    register("toy_lines", _Toy)
    monkeypatch.setattr("sys.stdin", io.StringIO("ok\nnot a scene\n"))
    argv = ["solve", "--system", "toy_lines", "--scenes", "-", "--out", "-", "--max-solves", "3"]
    assert main([*argv, "--budget-ms", "5", "--extra-solves", "2"]) == 0
    io_ = capsys.readouterr()
    out = [json.loads(x) for x in io_.out.splitlines()]
    model = str(SYSTEM_MODELS / "toy_lines" / "coco.npz")
    common = {"system": "toy_lines", "model": model, "changes": {"max_solves": 3, "time_budget": 0.005}}
    assert out == [
        {"status": "feasible", "n": 1, "line": "ok", **common, "extra": 2},
        {"status": "error", "n": 2, "line": "not a scene", **common, "extra": 2},
    ]
    assert io_.err == "1/2 toy lines answered -> stdout\n"
    register("toy_broken", _Broken)
    with pytest.raises(TypeError, match="not a LineCodec"):
        main(["solve", "--system", "toy_broken", "--scenes", "-", "--out", "-"])
