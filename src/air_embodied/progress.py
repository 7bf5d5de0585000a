"""Progress of long work: a tqdm bar on a terminal, whole lines in a file or a pipe.

A tqdm bar redraws itself with carriage returns. Written to a log file (``run ... > log
2>&1``), the redraws pile up on one line and every message printed meanwhile is glued to
the end of a bar. Off a terminal, ``bar`` therefore writes one complete line per update
instead (``air on tall_box: 7/20 views, psnr=27.31``), after flushing what was printed, so
that messages and progress keep their order.
"""

from __future__ import annotations

import sys
import time
from typing import Any


class LineProgress:
    """The part of tqdm's interface the project uses, as one line per update on ``file``."""

    def __init__(self, total: int, desc: str, unit: str, initial: int = 0, file=None) -> None:
        self.total, self.desc, self.unit, self.n = total, desc, unit, initial
        self.file = file or sys.stderr
        self.postfix = ""
        self.t0 = time.perf_counter()

    def set_postfix(self, refresh: bool = True, **values: Any) -> None:
        self.postfix = ", ".join(f"{k}={v}" for k, v in values.items())

    def update(self, n: int = 1) -> None:
        if n <= 0:
            return
        self.n += n
        elapsed = time.perf_counter() - self.t0
        tail = f", {self.postfix}" if self.postfix else ""
        sys.stdout.flush()
        print(
            f"{self.desc}: {self.n}/{self.total} {self.unit}{'s' if self.total != 1 else ''} ({elapsed:.0f} s){tail}",
            file=self.file,
            flush=True,
        )

    def close(self) -> None:
        pass


def interactive(file=None) -> bool:
    """Whether progress goes to a terminal (a bar may redraw itself there)."""
    f = file or sys.stderr
    return bool(getattr(f, "isatty", lambda: False)())


def bar(total: int, desc: str, unit: str, initial: int = 0, disable: bool = False):
    """A progress bar of ``total`` units: tqdm on a terminal, ``LineProgress`` elsewhere;
    with ``disable``, a bar that shows nothing."""
    from tqdm import tqdm

    if disable or interactive():
        return tqdm(total=total, initial=initial, desc=desc, unit=unit, disable=disable)
    return LineProgress(total, desc, unit, initial)


def track(items, total: int, desc: str, unit: str):
    """Iterate over ``items`` showing progress (``bar``), one unit per item."""
    b = bar(total, desc, unit)
    try:
        for x in items:
            yield x
            b.update(1)
    finally:
        b.close()


def write(message: str) -> None:
    """Print a message on its own line, above a terminal's bar (tqdm.write) or between
    the lines of ``LineProgress``."""
    if interactive():
        from tqdm import tqdm

        tqdm.write(message)
    else:
        print(message, flush=True)
