"""Start-up lines: what a process listens on, connects to and serves, and when it is ready.

One line on stderr per process, whatever the log level (a newcomer runs without ``-v``),
and one warning if nothing answers at the endpoints it dials: Zenoh keeps dialling in
silence, so without it a typo in ``--connect`` looks like a process that works.
"""

from __future__ import annotations

import logging
import sys
import threading

import zenoh

from ..bus.session import bus_name, connect_endpoints, listening_on, warn_if_unreachable
from .logs import JsonFormatter

__all__ = ["announce", "bus_line", "ready"]

UNREACHABLE_AFTER_S = 3.0


def announce(command: str, text: str) -> None:
    """``rt-estimator <command>: <text>`` on stderr; a JSON object when the logs are JSON."""
    line = f"rt-estimator {command}: {text}"
    for handler in logging.getLogger().handlers:
        if isinstance(handler.formatter, JsonFormatter):  # --log-format json: one kind of line
            record = logging.LogRecord("rt_estimator.startup", logging.INFO, __file__, 0, line,
                                       None, None)  # fmt: skip
            line = handler.formatter.format(record)
            break
    print(line, file=sys.stderr, flush=True)


def bus_line(session: zenoh.Session) -> str:
    """``bus NAME, listening on …, connecting to …`` of a session of
    :func:`bus.session.open_session`: which bus first, since two can share a hub."""
    listen = ", ".join(listening_on(session)) or "nothing"
    connect = ", ".join(connect_endpoints(session)) or "nothing"
    bus = f"bus {name}" if (name := bus_name(session)) else "every bus"
    return f"{bus}, listening on {listen}, connecting to {connect}"


def ready(command: str, session: zenoh.Session, serves: str) -> threading.Timer | None:
    """Say the process is ready, and warn later if none of its connect endpoints answers."""
    announce(command, f"{bus_line(session)}; {serves}; ready")
    return warn_if_unreachable(
        session, lambda text: announce(command, f"warning: {text}"), UNREACHABLE_AFTER_S
    )
