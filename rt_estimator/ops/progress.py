"""One progress line for the long commands (replay, simulate --offline, dataset, recover).

On a terminal the line is redrawn in place a few times a second; anywhere else (a log,
CI, a pipe) it is a plain line every few seconds, so a log shows progress without
carriage-return garbage. Work loops ask :meth:`Progress.due` (one clock read) before
they format anything, so progress costs nothing per item.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

__all__ = ["Progress", "duration"]

TERMINAL_S = 0.25
LOG_S = 5.0


class Progress:
    """``label: <text>, <percent>, ETA <time>`` on ``stream`` (stderr), rate-limited."""

    def __init__(
        self, label: str, stream: TextIO | None = None, *, every_s: float | None = None
    ) -> None:
        self.label = label
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every_s = every_s if every_s is not None else (TERMINAL_S if self.tty else LOG_S)
        self.started = time.monotonic()
        self._next = self.started + self.every_s
        self._drawn = False

    def due(self) -> bool:
        """Whether a line is due now (then format it and :meth:`show` it)."""
        return time.monotonic() >= self._next

    @property
    def elapsed_s(self) -> float:
        return time.monotonic() - self.started

    def show(self, text: str, fraction: float | None = None) -> None:
        """Draw ``text`` now; with ``fraction`` (0–1 done) also the percentage and the ETA."""
        now = time.monotonic()
        self._next = now + self.every_s
        line = f"{self.label}: {text}"
        if fraction is not None and 0 < fraction <= 1:
            left = (now - self.started) * (1 - fraction) / fraction
            line += f", {100 * fraction:.0f} %, ETA {duration(left)}"
        if self.tty:
            self.stream.write(f"\r\033[K{line}")
            self._drawn = True
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        """End the line on a terminal (clear it), so what is printed next starts clean."""
        if self._drawn:
            self.stream.write("\r\033[K")
            self.stream.flush()
            self._drawn = False


def duration(seconds: float) -> str:
    """``1:02:03``, ``2:03``: how a person reads a time left or a span."""
    s = max(0, round(seconds))
    h, rest = divmod(s, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"
