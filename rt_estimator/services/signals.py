"""Signal handling for long-running commands: context managers that restore what they replaced."""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator, Mapping

__all__ = ["handle_signals", "stop_on_signals"]


@contextlib.contextmanager
def handle_signals(handlers: Mapping[int, Callable[[], object]]) -> Iterator[None]:
    """Call ``handlers[sig]()`` on each signal while in the block (main thread only).

    Elsewhere (a daemon run from a test's thread, say) nothing is installed: Python
    delivers signals to the main thread alone.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {sig: signal.signal(sig, lambda *_, f=f: f()) for sig, f in handlers.items()}
    try:
        yield
    finally:
        for sig, previous in old.items():
            signal.signal(sig, previous)


@contextlib.contextmanager
def stop_on_signals(
    signals: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM),
) -> Iterator[threading.Event]:
    """An event set by SIGINT or SIGTERM while in the block, for commands that run until told."""
    stop = threading.Event()
    with handle_signals(dict.fromkeys(signals, stop.set)):
        yield stop
