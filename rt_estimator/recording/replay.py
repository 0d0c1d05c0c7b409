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
from ..ops.progress import Progress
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
    passes: int = 0
    """Passes over the recording begun (``passes`` > 1, or ``loop``)."""


def replay(
    paths: Paths,
    bus: BusOptions | None = None,
    keys: Sequence[str] | None = INPUT_KEYS,
    speed: float | None = 1.0,
    stop: threading.Event | None = None,
    wait_s: float = 2.0,
    retime: bool = True,
    *,
    passes: int | None = 1,
    start_offset_s: float = 0.0,
    progress: Progress | None = None,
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

    ``passes`` plays the recording that many times (None: until ``stop``), each pass from
    ``start_offset_s`` after the recording's first message. Retimed, each pass is stamped
    from now again and its ``seq`` numbers continue the previous pass's (per topic), so
    an estimator takes the loop as a pouch that moved, not as frames it already saw.
    """
    if speed is not None and not speed > 0:
        raise ValueError(f"speed must be > 0, got {speed}")
    if passes is not None and passes < 1:
        raise ValueError(f"passes must be >= 1, got {passes}")
    if not start_offset_s >= 0:
        raise ValueError(f"start offset must be >= 0 s, got {start_offset_s}")
    stop = stop or threading.Event()
    files = recording_files(paths)
    match = topic_filter(keys)
    summaries = [summary(p) for p in files]
    topics = sorted({t for s in summaries for t in s.topics if match(t)})
    spans = [(s.start_ns, s.end_ns) for s in summaries if s.messages]
    first = min((a for a, _ in spans), default=0)
    last = max((b for _, b in spans), default=0)
    begin = first + round(start_offset_s * 1e9)
    if spans and begin > last:
        raise ValueError(f"start offset {start_offset_s:g} s is past the end of the recording "
                         f"({(last - first) / 1e9:.1f} s long)")  # fmt: skip
    total_s = max(0.0, (last - begin) / 1e9)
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
        seq_ranges: dict[str, tuple[int, int]] = {}
        seq_steps: dict[str, int] = {}
        while pubs and (passes is None or report.passes < passes) and not stop.is_set():
            n_pass = report.passes
            report.passes += 1
            t0: int | None = None
            shift: int | None = None
            for topic, payload, log_time_ns, _ in read_raw(files, list(pubs), start_ns=begin):
                if retime:
                    if shift is None:
                        shift = time.time_ns() - log_time_ns
                    payload, seq = _restamped(payload, shift, n_pass * seq_steps.get(topic, 0))
                    if n_pass == 0 and seq is not None:
                        lo, hi = seq_ranges.get(topic, (seq, seq))
                        seq_ranges[topic] = (min(lo, seq), max(hi, seq))
                if speed is not None:
                    if t0 is None:
                        t0, pass_start = log_time_ns, time.perf_counter()
                    if not _sleep_until(pass_start + (log_time_ns - t0) / 1e9 / speed, stop):
                        break
                elif stop.is_set():
                    break
                pubs[topic].put(payload)
                report.messages += 1
                report.topics[topic] += 1
                if progress is not None and progress.due():
                    _show(progress, report, (log_time_ns - begin) / 1e9, total_s, passes, start)
            if n_pass == 0:
                seq_steps = {t: hi - lo + 1 for t, (lo, hi) in seq_ranges.items()}
        report.duration_s = time.perf_counter() - start
    return report


def _show(progress: Progress, r: ReplayReport, at_s: float, total_s: float,
          passes: int | None, start: float) -> None:  # fmt: skip
    wall = max(time.perf_counter() - start, 1e-9)
    played = (r.passes - 1) * total_s + at_s
    text = (f"{r.messages} messages ({r.messages / wall:.0f}/s), {at_s:.1f} of {total_s:.1f} s "
            f"at {played / wall:.1f}x")  # fmt: skip
    if passes != 1:
        text += f", pass {r.passes}" + (f" of {passes}" if passes else "")
    done = None
    if passes is not None and total_s > 0:
        done = min(1.0, ((r.passes - 1) + at_s / total_s) / passes)
    progress.show(text, done)


def _restamped(payload: bytes, shift_ns: int, seq_shift: int = 0) -> tuple[bytes, int | None]:
    """``payload`` with ``t_ns`` and ``publish_ns`` moved by ``shift_ns`` and ``seq`` by
    ``seq_shift`` (a payload that is not a JSON object: as is); and its recorded ``seq``."""
    try:
        doc = msgspec.json.decode(payload)
    except (msgspec.DecodeError, RecursionError):
        return payload, None
    if not isinstance(doc, dict):
        return payload, None
    for name in ("t_ns", "publish_ns"):
        v = doc.get(name)
        if isinstance(v, int) and not isinstance(v, bool):
            doc[name] = max(0, v + shift_ns)
    seq = doc.get("seq")
    if not isinstance(seq, int) or isinstance(seq, bool):
        seq = None
    elif seq_shift:
        doc["seq"] = seq + seq_shift
    return msgspec.json.encode(doc), seq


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
