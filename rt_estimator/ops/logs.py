"""Logs fit for a service: one line per event, levels, repeats rate-limited, JSON on request.

- ``text``: ``<time> <LEVEL> <logger>: <message> key=value…``, newlines escaped so
  a traceback is one event, colour only on a terminal (and never with ``NO_COLOR``).
  Under journald (``$JOURNAL_STREAM`` is our stderr) the line starts with the
  syslog priority (``<4>`` …) instead of a time: journald stamps it, and
  ``journalctl -p warning`` then filters on our levels.
- ``json``: one object per line, ``ts``, ``level``, ``logger``, ``msg`` and any
  ``extra`` fields, for log shippers (under journald too with the priority prefix,
  which journald strips: the journal's MESSAGE is the object).

Zenoh's own log lines come from Rust (tracing-subscriber, on *stdout*, coloured
unless ``NO_COLOR`` is set; eclipse-zenoh 1.10 has no bridge into Python
logging). :func:`setup_logging` sets ``NO_COLOR=1`` when stdout or stderr is
not a terminal, before any session exists, so files and the journal get plain
text. ``RUST_LOG`` still chooses Zenoh's level (default: errors only).
"""

from __future__ import annotations

import logging
import os
import sys
import time
from typing import TextIO

import msgspec

__all__ = ["FORMATS", "LEVELS", "JsonFormatter", "RateLimitedLog", "TextFormatter", "setup_logging"]

FORMATS = ("text", "json")
LEVELS = ("debug", "info", "warning", "error")
ENV_FORMAT = "RT_ESTIMATOR_LOG_FORMAT"
ENV_LEVEL = "RT_ESTIMATOR_LOG_LEVEL"
"""Set by :func:`setup_logging` so child processes (the daemon's recorder) log alike."""

_STANDARD = frozenset(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {
    "message",
    "asctime",
}
_SYSLOG = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3}
_COLOUR = {logging.WARNING: "\x1b[33m", logging.ERROR: "\x1b[31m", logging.CRITICAL: "\x1b[1;31m"}
_JSON = msgspec.json.Encoder(enc_hook=repr)


def _priority(levelno: int) -> int:
    """The syslog priority journald reads from a ``<N>`` prefix (SyslogLevelPrefix=)."""
    return _SYSLOG.get(levelno, 2 if levelno > logging.ERROR else 6)


def _extra(record: logging.LogRecord) -> dict[str, object]:
    return {k: v for k, v in vars(record).items() if k not in _STANDARD and not k.startswith("_")}


def _utc(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int(t % 1 * 1000):03d}Z"


class TextFormatter(logging.Formatter):
    """One line per record; see the module docstring."""

    def __init__(self, journal: bool = False, colour: bool = False) -> None:
        super().__init__()
        self.journal = journal
        self.colour = colour

    def format(self, record: logging.LogRecord) -> str:
        msg = record.getMessage()
        extra = " ".join(f"{k}={v}" for k, v in _extra(record).items())
        text = f"{record.name}: {msg}" + (f" {extra}" if extra else "")
        if record.exc_info:
            text += " | " + self.formatException(record.exc_info)
        text = text.replace("\r", "\\r").replace("\n", "\\n")
        level = record.levelname
        if self.colour and record.levelno in _COLOUR:
            level = f"{_COLOUR[record.levelno]}{level}\x1b[0m"
        if self.journal:
            return f"<{_priority(record.levelno)}>{text}"
        return f"{_utc(record.created)} {level} {text}"


class JsonFormatter(logging.Formatter):
    """One JSON object per record: ts, level, logger, msg, extra fields, exc."""

    def __init__(self, journal: bool = False) -> None:
        super().__init__()
        self.journal = journal

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, object] = {
            "ts": _utc(record.created),
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        out.update(_extra(record))
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        text = _JSON.encode(out).decode()
        return f"<{_priority(record.levelno)}>{text}" if self.journal else text


def _is_journal(stream: TextIO) -> bool:
    """Whether ``stream`` is the journald connection systemd gave us (``$JOURNAL_STREAM``)."""
    try:
        dev, ino = (int(x) for x in os.environ["JOURNAL_STREAM"].split(":"))
        st = os.fstat(stream.fileno())
    except (KeyError, ValueError, OSError, AttributeError):
        return False
    return (st.st_dev, st.st_ino) == (dev, ino)


def _isatty(stream: TextIO) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


def setup_logging(
    level: str | int = "warning", fmt: str = "text", stream: TextIO | None = None
) -> logging.Handler:
    """Configure the root logger for a service process; returns its handler.

    Replaces any handler already there (one process, one format). Also decides
    Zenoh's colours (``NO_COLOR``) and hands the choice to child processes.
    """
    if fmt not in FORMATS:
        raise ValueError(f"unknown log format {fmt!r}: expected one of {', '.join(FORMATS)}")
    stream = stream or sys.stderr
    if isinstance(level, str):
        if level.lower() not in LEVELS:
            raise ValueError(f"unknown log level {level!r}: expected one of {', '.join(LEVELS)}")
        level = getattr(logging, level.upper())
    plain = not (_isatty(stream) and _isatty(sys.stdout)) or fmt == "json"
    if plain:
        os.environ.setdefault("NO_COLOR", "1")  # read by Zenoh when its first session opens
    handler = logging.StreamHandler(stream)
    journal = _is_journal(stream)
    if fmt == "json":
        handler.setFormatter(JsonFormatter(journal))
    else:
        colour = not plain and not os.environ.get("NO_COLOR")
        handler.setFormatter(TextFormatter(journal=journal, colour=colour))
    root = logging.getLogger()
    for old in root.handlers[:]:
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level)
    os.environ[ENV_FORMAT] = fmt
    os.environ[ENV_LEVEL] = logging.getLevelName(level).lower()
    return handler


class RateLimitedLog:
    """Log each kind of trouble at most once per ``period`` seconds, with how often it happened.

    Bad input arrives at frame rate; the log should say so once, not 120 times a second.
    """

    def __init__(self, logger: logging.Logger, period: float = 10.0) -> None:
        self.logger = logger
        self.period = period
        self._last: dict[str, float] = {}
        self._since: dict[str, int] = {}

    def log(self, level: int, kind: str, msg: str, *args: object) -> bool:
        """Count one event of ``kind``; log it if ``kind`` was quiet for ``period``.

        ``args`` fill ``msg`` %-style, only when the line is logged.
        """
        now = time.monotonic()
        self._since[kind] = self._since.get(kind, 0) + 1
        if now - self._last.get(kind, -1e18) < self.period:
            return False
        n = self._since.pop(kind)
        self._last[kind] = now
        suffix = f" (×{n} in the last {self.period:.0f} s)" if n > 1 else ""
        text = msg % args if args else msg
        self.logger.log(level, "%s%s", text, suffix, extra={"kind": kind, "repeats": n})
        return True

    def warning(self, kind: str, msg: str, *args: object) -> bool:
        return self.log(logging.WARNING, kind, msg, *args)

    def error(self, kind: str, msg: str, *args: object) -> bool:
        return self.log(logging.ERROR, kind, msg, *args)
