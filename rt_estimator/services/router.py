"""``rt-estimator router`` as a service: READY once it listens, the watchdog while it runs."""

from __future__ import annotations

import threading

import zenoh

from ..bus.session import BusOptions, run_router
from ..ops import startup
from ..ops.sdnotify import Notifier
from ..ops.watchdog import Watchdog

__all__ = ["serve_router"]


def serve_router(opts: BusOptions, stop: threading.Event) -> None:
    """``run_router`` under systemd: READY once it listens, the watchdog while it runs."""
    notifier = Notifier.from_env()
    watchdog = Watchdog(notifier)  # no worker loop to watch: alive is enough for a router

    def ready(session: zenoh.Session) -> None:
        notifier.ready("routing")
        watchdog.start()
        startup.ready("router", session, "routing for clients and peers")

    try:
        run_router(opts, stop, ready)
    finally:
        notifier.stopping()
        watchdog.stop()
