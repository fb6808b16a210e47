"""Progress of long loops (data generation, training, evaluation, benchmarks).

On a terminal this is tqdm. In a log (stderr is not a TTY: CI, ``make ... > log``) a bar's
carriage-return updates pile up (every update of a whole dataset), so there :class:`LogProgress`
prints one plain line every ``interval`` seconds (30 by default) and one when the loop ends.
"""

from __future__ import annotations

import sys
import time

#: seconds between two lines in a non-interactive log
INTERVAL = 30.0


class LogProgress:
    """The part of tqdm's interface the package uses (iteration, ``update``, ``n``,
    ``set_postfix_str``, ``close``), writing a line per ``interval`` seconds."""

    def __init__(
        self, iterable=None, total=None, desc="", unit="it", disable=False, interval=INTERVAL, file=None
    ):
        self.iterable = iterable
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)
        self.total, self.desc, self.unit, self.disable = total, desc or "", unit, disable
        self.interval, self.file = interval, file
        self.n, self.postfix = 0, ""
        self.start = self.last = time.monotonic()
        self.closed = False

    def __iter__(self):
        try:
            for item in self.iterable:
                yield item
                self.update(1)
        finally:
            self.close()

    def update(self, n=1) -> None:
        self.n += int(n)
        now = time.monotonic()
        if now - self.last >= self.interval:
            self.last = now
            self._line()

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        self.postfix = s

    def _line(self, done: bool = False) -> None:
        if self.disable:
            return
        elapsed = time.monotonic() - self.start
        count = f"{self.n}/{self.total}" if self.total else f"{self.n}"
        share = f" ({self.n / self.total:.0%})" if self.total else ""
        rate = f", {self.n / elapsed:.1f} {self.unit}/s" if elapsed > 0 else ""
        tail = f", {self.postfix}" if self.postfix else ""
        word = "done, " if done else ""
        file = self.file or sys.stderr
        print(
            f"{self.desc}: {word}{count} {self.unit}{share} in {elapsed:.0f} s{rate}{tail}",
            file=file,
            flush=True,
        )

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._line(done=True)


def progress(iterable=None, *, total=None, desc=None, unit="it", disable=False, interval=None, **tqdm_kw):
    """tqdm when stderr is a terminal, else a :class:`LogProgress` line every ``interval`` s."""
    if sys.stderr.isatty():
        from tqdm import tqdm

        return tqdm(
            iterable, total=total, desc=desc, unit=unit, disable=disable, dynamic_ncols=True, **tqdm_kw
        )
    return LogProgress(iterable, total, desc, unit, disable, INTERVAL if interval is None else interval)
