"""A progress line on stderr for long builds (no tqdm dependency)."""
from __future__ import annotations

import sys
import time


class Progress:
    """One stderr line: '\\r' updates on a terminal, a line every few seconds otherwise."""

    def __init__(self, total: int, label: str, enabled: bool = True, stream=None):
        self.total, self.label, self.enabled = total, label, enabled
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.done = 0
        self.t0 = self._last = time.perf_counter()

    def _line(self) -> str:
        dt = max(time.perf_counter() - self.t0, 1e-9)
        rate = self.done / dt
        left = ""
        if 0 < self.done < self.total:
            left = ", about " + time.strftime("%H:%M:%S", time.gmtime((self.total - self.done)
                                                                      / rate)) + " left"
        return f"{self.label}: {self.done}/{self.total} frames ({rate:.0f} frames/s{left})"

    def update(self, n: int = 1) -> None:
        self.done += n
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self._last >= (0.2 if self.tty else 5.0):
            self._last = now
            self.stream.write(("\r" + self._line()) if self.tty else (self._line() + "\n"))
            self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write(("\r" if self.tty else "") + self._line() + "\n")
            self.stream.flush()
