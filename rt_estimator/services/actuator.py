"""The actuator on the bus: heater commands published live, the last one always OFF."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence

import zenoh

from ..bus.messages import encode
from ..plant.actuator import Actuator

__all__ = ["run_actuators"]

log = logging.getLogger(__name__)


def run_actuators(
    session: zenoh.Session,
    actuators: Sequence[Actuator],
    stop: threading.Event,
    clock: Callable[[], float] = time.monotonic,
) -> None:
    """Publish the actuators' commands live until they finish or ``stop`` is set.

    The last command of every pouch is OFF, however the loop ends.
    """
    pubs = [session.declare_publisher(a.key) for a in actuators]
    start = clock()
    try:
        while not stop.is_set():
            now = clock() - start
            for a, pub in zip(actuators, pubs, strict=True):
                for cmd in a.poll(now):
                    pub.put(encode(cmd))
            if all(a.finished for a in actuators):
                break
            due = min(a.next_due(now) for a in actuators)
            stop.wait(max(0.0, due - (clock() - start)))
    finally:
        now = clock() - start
        for a, pub in zip(actuators, pubs, strict=True):
            pub.put(encode(a.stop(now)))
        for pub in pubs:
            pub.undeclare()
