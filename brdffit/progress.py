"""Progress of the library's long loops: a bar on a terminal, a few whole lines in a log.

A tqdm bar redraws itself with carriage returns several times a second.  On a
terminal that is one line that moves; written to a file (stderr redirected, a
CI job, a batch system's log) it is hundreds of updates in one unreadable
line.  :class:`Progress` draws tqdm's bar where stderr is a terminal (or a
notebook's output), and elsewhere writes a line each time the count passes
another tenth of its total and one at the end, saying how it ended: at most
ten lines, each complete::

    fitting ggx: 40% (400/1,000 sets, 12.3 s)
    mcmc: ended at 3,000 of at most 20,000 steps (5.2 s): the chain is 52 autocorrelation times long
"""

from __future__ import annotations

import sys
import time
from typing import Iterable, Iterator, TextIO, TypeVar

T = TypeVar("T")

#: lines in a log: one each time the count passes another 1/TENTHS of the total
TENTHS = 10


def interactive(stream: TextIO | None = None) -> bool:
    """Whether ``stream`` (default: stderr) shows a bar as a bar: a terminal, or a Jupyter kernel's output."""
    stream = sys.stderr if stream is None else stream
    try:
        if stream.isatty():
            return True
    except (AttributeError, ValueError):  # no isatty, or a closed file
        return False
    return type(stream).__module__.split(".")[0] == "ipykernel"


class Progress:
    """Progress through ``total`` units of work (``unit``: set, file, step), named ``desc``.

    ``enabled`` False shows nothing; ``tty`` draws tqdm's bar (True) or writes lines (False), by default
    :func:`interactive`'s choice for ``stream`` (default: stderr at the time of writing).  :meth:`close` ends
    it, with the reason where the work ended before its total (a total that is a maximum).  As a context
    manager it is closed at the end; an exception closes it without a final line (the error says the rest).
    """

    def __init__(self, total: int, desc: str, unit: str = "item", enabled: bool = True, tty: bool | None = None,
                 stream: TextIO | None = None):
        self.total, self.desc, self.unit, self.n = int(total), desc, unit, 0
        self.enabled, self.stream, self.closed = bool(enabled), stream, False
        self._shown = 0  # tenths of the total written as lines
        self._t0 = time.perf_counter()
        self._bar = None
        if self.enabled and (interactive(stream) if tty is None else tty):
            from tqdm.auto import tqdm

            self._bar = tqdm(total=self.total, desc=desc, unit=unit, file=stream)

    def update(self, n: int = 1) -> None:
        self.n += n
        if self._bar is not None:
            self._bar.update(n)
        elif self.enabled and 0 < self.n < self.total and TENTHS * self.n // self.total > self._shown:
            self._shown = TENTHS * self.n // self.total
            self._write(f"{100 * self.n // self.total}% ({self._count()}, {self._seconds()})")

    def close(self, reason: str | None = None) -> None:
        """The end: a bar is left as it stands (with ``reason`` beside it); a log gets its final line."""
        if self.closed:
            return
        self.closed = True
        if self._bar is not None:
            if reason:
                self._bar.set_postfix_str(reason, refresh=False)
            self._bar.close()
        elif self.enabled:
            if self.n < self.total:
                line = f"ended at {self.n:,} of at most {self.total:,} {self._units()} ({self._seconds()})"
            else:
                line = f"done ({self._count()}, {self._seconds()})"
            self._write(line + (f": {reason}" if reason else ""))

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, kind, value, tb) -> bool:
        if kind is None:
            self.close()
        else:
            if self._bar is not None:
                self._bar.close()
            self.closed = True
        return False

    def _units(self) -> str:
        return self.unit if self.total == 1 else self.unit + "s"

    def _count(self) -> str:
        return f"{self.n:,}/{self.total:,} {self._units()}"

    def _seconds(self) -> str:
        return f"{time.perf_counter() - self._t0:.1f} s"

    def _write(self, text: str) -> None:
        print(f"{self.desc}: {text}", file=sys.stderr if self.stream is None else self.stream, flush=True)


def track(items: Iterable[T], desc: str, unit: str = "item", enabled: bool = True, total: int | None = None,
          tty: bool | None = None, stream: TextIO | None = None) -> Iterator[T]:
    """``items`` one by one, counted by a :class:`Progress` (``total``: default ``len(items)``)."""
    with Progress(len(items) if total is None else total, desc, unit, enabled, tty, stream) as bar:
        for item in items:
            yield item
            bar.update()


__all__ = ["Progress", "TENTHS", "interactive", "track"]
