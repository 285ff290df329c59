"""A one-line progress display for long jobs: count, rate and time left, on stderr."""

from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, label: str, total: int | None, unit: str = "frames", stream=sys.stderr):
        self.label, self.total, self.unit, self.stream = label, total, unit, stream
        self.done = 0
        self.start = time.perf_counter()
        self._last = 0.0
        self._tty = getattr(stream, "isatty", lambda: False)()
        self.note = ""

    def update(self, n: int = 1, note: str | None = None) -> None:
        """Count `n` more; `note` (e.g. dropped frames, MB written) is shown after the rate."""
        self.done += n
        if note is not None:
            self.note = note
        now = time.perf_counter()
        if now - self._last >= (0.2 if self._tty else 5.0) or self.done == self.total:
            self._last = now
            self._print(final=False)

    def _print(self, final: bool) -> None:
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
        end = "\n" if final or not self._tty else ""
        print(("\r" if self._tty else "") + text, end=end, file=self.stream, flush=True)

    def close(self) -> float:
        self._print(final=True)
        return time.perf_counter() - self.start
