"""systemd's service notification protocol (``sd_notify(3)``), in the few lines it takes.

A ``Type=notify`` service tells systemd it is ready (``READY=1``), alive
(``WATCHDOG=1``), what it is doing (``STATUS=…``), that it is reloading
(``RELOADING=1`` with ``MONOTONIC_USEC``) or stopping (``STOPPING=1``): one
datagram of ``KEY=VALUE`` lines to the AF_UNIX socket in ``$NOTIFY_SOCKET``
(``@name`` is Linux's abstract namespace). Not under systemd, every call is a
no-op, so the same code runs by hand, in tests and in a unit.

Why not a library: ``sdnotify`` (PyPI) has had no release since 2017 and knows
nothing of the watchdog variables; ``systemd-python``/``cysystemd`` need
libsystemd and a compiler on the rig. The protocol is stable and this is all of it.
"""

from __future__ import annotations

import logging
import os
import socket
import time

__all__ = ["Notifier"]

log = logging.getLogger(__name__)

_ENV = ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")


class Notifier:
    """Sends notifications to one socket; every method returns whether it was delivered."""

    def __init__(self, address: str | None = None, watchdog_s: float | None = None) -> None:
        self.address = address
        self.watchdog_s = watchdog_s
        """The watchdog timeout systemd set (``WatchdogSec=``); None: no watchdog."""
        self._addr: str | bytes | None = None
        self._sock: socket.socket | None = None
        if address and address[0] in "@/":
            # Abstract namespace: a leading NUL instead of the "@".
            self._addr = b"\0" + address[1:].encode() if address[0] == "@" else address
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)  # not inherited
        elif address:
            log.warning("NOTIFY_SOCKET=%r is not a unix socket: not notifying systemd", address)

    @classmethod
    def from_env(cls, unset: bool = True) -> Notifier:
        """The notifier systemd set up for this process, or one that does nothing.

        ``unset`` removes the variables from the environment, as ``sd_notify(3)``
        advises, so a child process (the daemon's recorder) does not speak for us.
        """
        env = {k: os.environ.get(k) for k in _ENV}
        if unset:
            for k in _ENV:
                os.environ.pop(k, None)
        watchdog_s = None
        pid = env["WATCHDOG_PID"]
        if env["WATCHDOG_USEC"] and (not pid or pid == str(os.getpid())):
            try:
                usec = int(env["WATCHDOG_USEC"])
            except ValueError:
                usec = 0
            watchdog_s = usec / 1e6 if usec > 0 else None
        return cls(env["NOTIFY_SOCKET"], watchdog_s)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, **fields: object) -> bool:
        """Send ``KEY=VALUE`` lines (keys upper-cased); False if not delivered."""
        if self._sock is None:
            return False
        text = "\n".join(f"{k.upper()}={_line(v)}" for k, v in fields.items())
        try:
            self._sock.sendto(text.encode(), self._addr)
        except OSError as exc:  # systemd gone, or the socket full: never the service's problem
            log.debug("sd_notify %r failed: %s", text, exc)
            return False
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.notify(ready=1, **({"status": status} if status else {}))

    def status(self, text: str) -> bool:
        return self.notify(status=text)

    def watchdog(self) -> bool:
        return self.notify(watchdog=1)

    def reloading(self) -> bool:
        """Before a reload; send :meth:`ready` when it is done (or refused)."""
        usec = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
        return self.notify(reloading=1, monotonic_usec=usec)

    def stopping(self) -> bool:
        return self.notify(stopping=1)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _line(value: object) -> str:
    """One line: a STATUS with a newline would be read as a second, bogus, assignment."""
    return " ".join(str(value).split("\n"))
