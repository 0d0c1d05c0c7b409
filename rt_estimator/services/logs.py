"""Log lines fit for a service: each kind of trouble at most once per period, with a count."""

from __future__ import annotations

import logging
import time

__all__ = ["RateLimitedLog"]


class RateLimitedLog:
    """Log each kind of trouble at most once per ``period`` seconds, with how often it happened.

    A flood of bad frames must not become a flood of log lines (or of disk writes).
    """

    def __init__(self, logger: logging.Logger, period: float = 10.0) -> None:
        self.logger, self.period = logger, period
        self._last: dict[str, float] = {}
        self._since: dict[str, int] = {}

    def warning(self, kind: str, msg: str) -> None:
        now = time.monotonic()
        self._since[kind] = self._since.get(kind, 0) + 1
        if now - self._last.get(kind, -1e9) >= self.period:
            n = self._since.pop(kind)
            self._last[kind] = now
            many = f" (×{n} in the last {self.period:.0f} s)" if n > 1 else ""
            self.logger.warning("%s%s", msg, many)
