"""A minimal progress bar on stderr, shown only when stderr is a terminal (or forced)."""

from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, enabled: bool):
        self.enabled = enabled
        self._label, self._total, self._done, self._t0 = "", 0, 0, 0.0

    @classmethod
    def disabled(cls) -> "Progress":
        return cls(False)

    @classmethod
    def from_setting(cls, setting: str) -> "Progress":
        return cls(setting == "on" or (setting == "auto" and sys.stderr.isatty()))

    def start(self, label: str, total: int) -> None:
        self._label, self._total, self._done, self._t0 = label, total, 0, time.perf_counter()
        self._draw()

    def advance(self, n: int = 1) -> None:
        self._done += n
        self._draw()

    def finish(self) -> None:
        if self.enabled and self._total:
            sys.stderr.write("\n")
            sys.stderr.flush()

    def _draw(self) -> None:
        if not self.enabled or not self._total:
            return
        frac = self._done / self._total
        bar = "#" * int(30 * frac)
        elapsed = time.perf_counter() - self._t0
        sys.stderr.write(f"\r{self._label:<10} [{bar:<30}] {self._done}/{self._total} {elapsed:5.1f}s")
        sys.stderr.flush()
