"""Progress in logs: a line per interval when stderr is not a terminal, never per update."""

import io
import sys

from coco_core import progress as progress_mod
from coco_core.progress import LogProgress, progress


def test_log_progress_prints_per_interval_not_per_update(monkeypatch):
    clock = iter(range(0, 10_000))
    monkeypatch.setattr(progress_mod.time, "monotonic", lambda: next(clock) * 0.01)  # 10 ms per call
    buf = io.StringIO()
    bar = LogProgress(total=1500, desc="ci/train feasible", unit="prob", interval=3.0, file=buf)
    for _ in range(1500):
        bar.update(1)
    bar.set_postfix_str("loss 0.5")
    bar.close()
    bar.close()  # a second close prints nothing
    lines = buf.getvalue().splitlines()
    assert "\r" not in buf.getvalue()
    assert 3 <= len(lines) <= 7  # 15 s of updates, 3 s apart, plus the closing line
    assert lines[-1].startswith("ci/train feasible: done, 1500/1500 prob (100%)")
    assert lines[-1].endswith("loss 0.5")


def test_disabled_log_progress_is_silent_and_iterates(capsys):
    assert list(LogProgress(range(4), desc="x", disable=True, interval=0.0)) == [0, 1, 2, 3]
    assert capsys.readouterr().err == ""


def test_progress_picks_tqdm_only_on_a_terminal(monkeypatch):
    class Tty(io.StringIO):
        def isatty(self):
            return True

    monkeypatch.setattr(sys, "stderr", io.StringIO())
    assert isinstance(progress(range(2)), LogProgress)
    monkeypatch.setattr(sys, "stderr", Tty())
    assert not isinstance(progress(range(2), disable=True), LogProgress)
