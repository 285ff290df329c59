"""Progress and notes of long jobs, sent to a reporter the caller chooses.

Library code never prints: it counts through `Progress` and says things with `note()`, and
both go to the reporter of the current context, which is silent unless a caller installs one
(`with reporting(to_stderr): ...`, as the CLI does). A context variable keeps concurrent
callers (threads, a batch driver) from seeing each other's reporter.
"""

from __future__ import annotations

import contextlib
import contextvars
import sys
import threading
import time
from typing import Callable, Iterator

# (text, final): a final line stays; a non-final one may be overwritten by the next.
Reporter = Callable[[str, bool], None]
_REPORTER: contextvars.ContextVar[Reporter | None] = contextvars.ContextVar("matlens_reporter", default=None)


def to_stderr(text: str, final: bool) -> None:
    """The CLI's reporter: one overwritten line on a terminal, one line per update elsewhere."""
    tty = sys.stderr.isatty()
    end = "\n" if final or not tty else ""
    print(("\r" if tty else "") + text, end=end, file=sys.stderr, flush=True)


@contextlib.contextmanager
def reporting(reporter: Reporter | None) -> Iterator[None]:
    token = _REPORTER.set(reporter)
    try:
        yield
    finally:
        _REPORTER.reset(token)


@contextlib.contextmanager
def side_by_side() -> Iterator[None]:
    """Concurrent jobs (the stages of one pass) share one progress line, each job's latest
    count joined, instead of overwriting each other's; final lines stay as they are."""
    parent = _REPORTER.get()
    if parent is None:
        yield
        return
    latest: dict[str, str] = {}
    lock = threading.Lock()

    def joined(text: str, final: bool) -> None:
        with lock:
            if final:
                latest.pop(text.split(":", 1)[0], None)
                parent(text, True)
            else:
                latest[text.split(":", 1)[0]] = text
                parent("  |  ".join(latest.values()), False)

    with reporting(joined):
        yield


def note(text: str) -> None:
    """A line for the user (a reused stage, a served viewer, a written file)."""
    reporter = _REPORTER.get()
    if reporter is not None:
        reporter(text, True)


class Progress:
    """Count, rate and time left of one job, reported at most every 0.2 s (5 s off a terminal)."""

    def __init__(self, label: str, total: int | None, unit: str = "frames"):
        self.label, self.total, self.unit = label, total, unit
        self.reporter = _REPORTER.get()
        self.done = 0
        self.start = time.perf_counter()
        self._last = 0.0
        self._interval = 0.2 if sys.stderr.isatty() else 5.0
        self.note = ""

    def update(self, n: int = 1, note: str | None = None) -> None:
        """Count `n` more; `note` (e.g. dropped frames, MB written) is shown after the rate."""
        self.done += n
        if note is not None:
            self.note = note
        now = time.perf_counter()
        if now - self._last >= self._interval or self.done == self.total:
            self._last = now
            self._report(final=False)

    def _report(self, final: bool) -> None:
        if self.reporter is None:
            return
        elapsed = time.perf_counter() - self.start
        rate = self.done / elapsed if elapsed > 0 else 0.0
        text = f"{self.label}: {self.done}"
        if self.total:
            left = (self.total - self.done) / rate if rate > 0 else 0.0
            text += f"/{self.total} {self.unit}  {rate:.1f}/s  " + (f"{elapsed:.1f} s" if final else f"ETA {left:.0f} s")
        else:
            text += f" {self.unit}  {rate:.1f}/s"
        if self.note:
            text += f"  {self.note}"
        self.reporter(text, final)

    def close(self) -> float:
        self._report(final=True)
        return time.perf_counter() - self.start
