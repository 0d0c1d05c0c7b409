"""The systemd watchdog, petted only while the loops that do the work are moving.

A process can be alive and useless: its frames thread deadlocked, the rest
running. So the pet (``WATCHDOG=1``) is not sent by whoever has time, but on
the word of each worker loop. A loop marks a :class:`Heartbeat`:

- ``idle()`` just before it blocks waiting for input (an empty queue): waiting
  is healthy however long it lasts, so a quiet rig is never restarted;
- ``busy()`` as soon as it has work (or, in a polling loop, once per turn).

The :class:`Watchdog` thread pets every ``WatchdogSec/2`` unless some loop has
been busy on one item for longer than ``stall_s`` (default ``WatchdogSec/2``):
then it stops petting, says why in the log and in ``STATUS=``, and systemd
restarts the service within ``WatchdogSec``. A slow item (tens of ms) never
comes near that; a hung one always does.
"""

from __future__ import annotations

import logging
import threading
import time

from .sdnotify import Notifier

__all__ = ["Heartbeat", "Watchdog"]

log = logging.getLogger(__name__)


class Heartbeat:
    """Where one worker loop is: waiting for input, or busy since a monotonic time.

    Two attribute writes per item, no lock: cheap enough for the latency path.
    """

    __slots__ = ("busy_since", "name")

    def __init__(self, name: str) -> None:
        self.name = name
        self.busy_since: float | None = time.monotonic()
        """None while waiting for input; a loop is busy until it first waits."""

    def idle(self) -> None:
        self.busy_since = None

    def busy(self) -> None:
        self.busy_since = time.monotonic()

    def stuck_for(self, now: float) -> float:
        since = self.busy_since
        return 0.0 if since is None else now - since


class Watchdog:
    """Pets systemd's watchdog while every heartbeat is idle or recently busy."""

    def __init__(
        self,
        notifier: Notifier,
        beats: tuple[Heartbeat, ...] = (),
        *,
        stall_s: float | None = None,
    ) -> None:
        self.notifier = notifier
        self.beats = beats
        timeout = notifier.watchdog_s
        self.interval_s = timeout / 2 if timeout else None
        self.stall_s = stall_s or (timeout / 2 if timeout else None)
        self.stalled: str | None = None
        """Why the pets stopped (None: they go on)."""
        self.pets = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> Watchdog:
        """Start petting, if systemd asked for a watchdog (else nothing happens)."""
        if self.interval_s and self.notifier.enabled and self._thread is None:
            self._thread = threading.Thread(target=self._loop, name="watchdog", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)

    def check(self, now: float | None = None) -> str | None:
        """Why not to pet now, or None when every loop is moving."""
        now = time.monotonic() if now is None else now
        for beat in self.beats:
            stuck = beat.stuck_for(now)
            if stuck > self.stall_s:
                return f"{beat.name} loop stuck on one item for {stuck:.1f} s"
        return None

    def _loop(self) -> None:
        while not self._stop.wait(self.interval_s):
            why = self.check()
            if why is None:
                if self.stalled is not None:
                    log.warning("watchdog: %s moves again; petting again", self.stalled)
                self.stalled = None
                self.notifier.watchdog()
                self.pets += 1
            elif self.stalled is None:
                self.stalled = why
                log.error("watchdog: %s: no longer petting, systemd will restart us", why)
                self.notifier.status(f"stalled: {why}")
