"""Replay: recorded messages back onto the bus, like ``ros2 bag play``.

Each message on its own topic with its recorded spacing scaled by 1/speed, or as fast
as possible. By default only the inputs of an estimator (markers, heater, truth,
target), so a live estimator fed by a replay answers with its own estimates.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

import msgspec
import zenoh

from ..bus.session import BusOptions, open_session
from .reader import Paths, read_raw, recording_files, summary, topic_filter

__all__ = ["INPUT_KEYS", "ReplayReport", "replay"]

log = logging.getLogger(__name__)

INPUT_KEYS = ("lpm/*/markers", "lpm/rig/*/markers", "lpm/*/heater", "lpm/*/truth", "lpm/*/target")
"""What ``replay`` publishes by default: what a live estimator (and an evaluator) consumes."""


@dataclass
class ReplayReport:
    messages: int = 0
    topics: Counter[str] = field(default_factory=Counter)
    duration_s: float = 0.0
    matched: bool = False
    """A subscriber was listening when the replay started."""


def replay(
    paths: Paths,
    bus: BusOptions | None = None,
    keys: Sequence[str] | None = INPUT_KEYS,
    speed: float | None = 1.0,
    stop: threading.Event | None = None,
    wait_s: float = 2.0,
    retime: bool = True,
) -> ReplayReport:
    """Publish the recorded messages on ``keys`` (None: all) onto the bus, on their own topics.

    ``speed`` scales time (2.0 is twice as fast); None publishes as fast as
    possible. Publishers block rather than drop when the network is congested.
    Before the first message it waits up to ``wait_s`` for a matching subscriber,
    so the beginning of the recording is not published into the void. Stops
    between two messages when ``stop`` is set.

    ``retime`` moves every message's ``t_ns`` (and ``publish_ns``) by one offset, so the
    first is stamped now: a live estimator checks frames against its own clock, and the
    intervals (what the estimates depend on) stay exactly as recorded. Faster than real
    time, timestamps run ahead of the clock: an estimator then needs a larger ``future_s``.
    """
    if speed is not None and not speed > 0:
        raise ValueError(f"speed must be > 0, got {speed}")
    stop = stop or threading.Event()
    files = recording_files(paths)
    match = topic_filter(keys)
    topics = sorted({t for p in files for t in summary(p).topics if match(t)})
    report = ReplayReport()
    with open_session(bus or BusOptions()) as session:
        pubs: dict[str, zenoh.Publisher] = {}
        for topic in topics:
            try:
                pubs[topic] = session.declare_publisher(
                    topic, congestion_control=zenoh.CongestionControl.BLOCK
                )
            except zenoh.ZError:
                log.warning("%r is not a Zenoh key expression: not replayed", topic)
        report.matched = _wait_for_subscriber(list(pubs.values()), wait_s, stop)
        if pubs and not report.matched:
            log.warning("no subscriber after %.1f s: replaying anyway", wait_s)
        log.info("replaying %d topic(s) from %d file(s)", len(pubs), len(files))
        start = time.perf_counter()
        t0: int | None = None
        shift: int | None = None
        for topic, payload, log_time_ns, _ in read_raw(files, list(pubs)):
            if retime:
                if shift is None:
                    shift = time.time_ns() - log_time_ns
                payload = _shifted(payload, shift)
            if speed is not None:
                if t0 is None:
                    t0, start = log_time_ns, time.perf_counter()
                if not _sleep_until(start + (log_time_ns - t0) / 1e9 / speed, stop):
                    break
            elif stop.is_set():
                break
            pubs[topic].put(payload)
            report.messages += 1
            report.topics[topic] += 1
        report.duration_s = time.perf_counter() - start
    return report


def _shifted(payload: bytes, shift_ns: int) -> bytes:
    """``payload`` with its ``t_ns`` and ``publish_ns`` moved by ``shift_ns`` (else as is)."""
    try:
        doc = msgspec.json.decode(payload)
    except (msgspec.DecodeError, RecursionError):
        return payload
    if not isinstance(doc, dict):
        return payload
    for name in ("t_ns", "publish_ns"):
        v = doc.get(name)
        if isinstance(v, int) and not isinstance(v, bool):
            doc[name] = max(0, v + shift_ns)
    return msgspec.json.encode(doc)


def _wait_for_subscriber(pubs: list[zenoh.Publisher], wait_s: float, stop: threading.Event) -> bool:
    deadline = time.monotonic() + wait_s
    while not stop.is_set():
        if any(p.matching_status.matching for p in pubs):
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.02)
    return False


def _sleep_until(t: float, stop: threading.Event) -> bool:
    """Sleep until ``perf_counter() >= t`` in short slices; False if stopped first.

    Slices, not ``stop.wait``: the event is set from a signal handler, which must
    never find the main thread inside the event's own lock.
    """
    while not stop.is_set():
        left = t - time.perf_counter()
        if left <= 0:
            return True
        time.sleep(min(left, 0.05))
    return False
