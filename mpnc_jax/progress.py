"""A dependency-free progress bar for long runs (flights, benchmarks), printed to stderr."""
from __future__ import annotations

import sys
import time


class Progress:
    """``Progress(total, desc)``; call ``update(n)`` and ``close()``. Silent when ``enabled`` is False.

    On a terminal the bar redraws in place; otherwise (CI logs, pipes) it prints a
    line at most every ``min_interval`` seconds and at the end.
    """

    def __init__(self, total: int, desc: str = "", *, enabled: bool = True, stream=None, min_interval: float = 2.0):
        self.total = max(int(total), 1)
        self.desc = desc
        self.enabled = enabled
        self.stream = stream or sys.stderr
        self.n = 0
        self.t0 = time.perf_counter()
        self._last = 0.0
        self.min_interval = min_interval
        self.note = ""
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def update(self, n: int = 1, **notes) -> None:
        self.n += n
        notes = {k: v for k, v in notes.items() if v is not None}
        if notes:
            self.note = " ".join(f"{k}={v}" for k, v in notes.items())
        if not self.enabled:
            return
        now = time.perf_counter()
        if self._tty or now - self._last >= self.min_interval or self.n >= self.total:
            self._last = now
            self._draw(now)

    def _draw(self, now: float) -> None:
        frac = min(self.n / self.total, 1.0)
        width = 28
        bar = "#" * int(frac * width) + "-" * (width - int(frac * width))
        el = now - self.t0
        eta = el / frac - el if frac > 0 else float("nan")
        line = f"{self.desc} [{bar}] {self.n}/{self.total} {el:6.1f}s eta {eta:5.1f}s {self.note}"
        if self._tty:
            self.stream.write("\r" + line)
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self._tty:
            self.stream.write("\n")
            self.stream.flush()
