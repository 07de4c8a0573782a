"""The progress bar of a run on stderr: slots done, time elapsed and the time left."""

from __future__ import annotations

import sys
import time

__all__ = ["Progress"]


def _duration(seconds: float) -> str:
    seconds = round(seconds)
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}" if seconds >= 3600 else \
        f"{seconds // 60}:{seconds % 60:02d}"


class Progress:
    """A progress bar on stderr: slots done, time elapsed and the time left at the pace so far."""

    def __init__(self, total: int, mode: str, label: str = ""):
        self.total = total
        self.on = mode == "always" or (mode == "auto" and sys.stderr.isatty())
        self.label = f" {label}" if label else ""
        self._last = -1
        self._t0 = time.monotonic()

    def __call__(self, k: int) -> None:
        """Slot boundary ``k`` of ``total`` reached."""
        if not self.on:
            return
        pct = int(100 * k / max(self.total, 1))
        if pct != self._last:
            self._last = pct
            bar = "#" * (pct // 4)
            elapsed = time.monotonic() - self._t0
            left = f", {_duration(elapsed * (self.total - k) / k)} left" if 0 < k < self.total else ""
            sys.stderr.write(f"\revsim{self.label} [{bar:<25}] {k}/{self.total} slots, "
                             f"{_duration(elapsed)} elapsed{left}   ")
            sys.stderr.flush()
        if k >= self.total:
            sys.stderr.write("\n")
            self.on = False

    def close(self) -> None:
        """End the bar's line (a run that stops early)."""
        if self.on and self._last >= 0:
            sys.stderr.write("\n")
            sys.stderr.flush()
        self.on = False
