"""Reading recordings back, and replaying them onto the bus.

- :func:`read_messages` — the one reader for training and evaluation: the
  messages of files, directories or a rotated set, in log-time order across
  files, filtered by key expression, decoded with :func:`.messages.decode`. A
  message that does not decode is skipped and counted, never fatal.
  :func:`read_raw` is the same without decoding (payloads as recorded).
- :func:`summary` — message count per topic and duration, from the file's
  summary section (cheap); ``rt-estimator info``.
- :func:`replay` — ``rt-estimator replay``: publish recorded messages on their
  topics with their original spacing scaled by 1/speed, or as fast as possible,
  like ``ros2 bag play``. By default only the *inputs* of an estimator
  (``INPUT_KEYS``: markers, heater, truth, target), so a live estimator fed by a
  replay publishes its own estimates and health without the recorded ones
  mixed in; ``keys=None`` (``--all``) replays every topic.

A crashed file (no footer) is read in file order up to where it breaks, with a
warning: ``rt-estimator recover`` makes it a valid file.
"""

from __future__ import annotations

import heapq
import logging
import os
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import msgspec
import zenoh
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata

from .bus import BusOptions, message_type, open_session
from .messages import MessageError, decode
from .recorder import DAMAGE, RecoverReport, salvage

__all__ = [
    "INPUT_KEYS",
    "RawMessage",
    "RecordingSummary",
    "ReplayReport",
    "read_messages",
    "read_raw",
    "recording_files",
    "replay",
    "summary",
]

log = logging.getLogger(__name__)

INPUT_KEYS = ("lpm/*/markers", "lpm/*/heater", "lpm/*/truth", "lpm/*/target")
"""What ``replay`` publishes by default: what a live estimator (and an evaluator) consumes."""

Paths = str | os.PathLike[str] | Iterable[str | os.PathLike[str]]
Topics = str | Iterable[str] | None


class RawMessage(NamedTuple):
    topic: str
    payload: bytes
    log_time_ns: int
    publish_time_ns: int


def recording_files(paths: Paths) -> list[Path]:
    """``paths`` as a list of files; a directory stands for the ``*.mcap`` files in it."""
    items = [paths] if isinstance(paths, str | os.PathLike) else list(paths)
    files: list[Path] = []
    for item in map(Path, items):
        files.extend(sorted(item.glob("*.mcap")) if item.is_dir() else [item])
    return files


def topic_filter(topics: Topics) -> Callable[[str], bool]:
    """A predicate on topic names: True when a topic intersects one of the key expressions."""
    if topics is None:
        return lambda topic: True
    exprs = []
    for t in [topics] if isinstance(topics, str) else topics:
        try:
            exprs.append(zenoh.KeyExpr(t))
        except zenoh.ZError:
            raise ValueError(f"invalid key expression {t!r}") from None

    def match(topic: str) -> bool:
        try:
            k = zenoh.KeyExpr(topic)
        except zenoh.ZError:  # a file from elsewhere may have topics that are not key expressions
            return False
        return any(e.intersects(k) for e in exprs)

    return match


def read_raw(paths: Paths, topics: Topics = None) -> Iterator[RawMessage]:
    """Every recorded message on ``topics`` (key expressions), in log-time order across files."""
    match = topic_filter(topics)
    per_file = [_file_messages(p, match) for p in recording_files(paths)]
    yield from heapq.merge(*per_file, key=lambda m: m.log_time_ns)


def read_messages(
    paths: Paths, topics: Topics = None, skipped: Counter[str] | None = None
) -> Iterator[tuple[str, msgspec.Struct, int]]:
    """``(topic, message, log_time_ns)`` for every message that decodes, in log-time order.

    Messages that do not are skipped and counted in ``skipped`` (pass a Counter
    to see them): ``unknown_topic`` (no message type for the topic) or ``invalid``.
    """
    skipped = Counter() if skipped is None else skipped
    kinds: dict[str, type[msgspec.Struct] | None] = {}
    for topic, payload, log_time_ns, _ in read_raw(paths, topics):
        if topic not in kinds:
            kinds[topic] = message_type(topic)
        kind = kinds[topic]
        if kind is None:
            skipped["unknown_topic"] += 1
            continue
        try:
            msg = decode(kind, payload)
        except MessageError as exc:
            if not skipped["invalid"]:
                log.warning("skipping messages that do not decode, first: %s: %s", topic, exc)
            skipped["invalid"] += 1
            continue
        yield topic, msg, log_time_ns
    if skipped:
        log.warning("skipped %s", dict(skipped))


def _file_messages(path: Path, match: Callable[[str], bool]) -> Iterator[RawMessage]:
    with open(path, "rb") as f:
        try:
            reader = make_reader(f)
        except DAMAGE as exc:
            raise ValueError(f"{path}: not an MCAP file ({exc})") from None
        try:
            info = reader.get_summary()
        except DAMAGE:
            info = None
        if info is None:
            log.warning(
                "%s has no footer (a crash?): reading it up to where it breaks; "
                "`rt-estimator recover` makes it a valid file",
                path,
            )
            f.seek(0)
            yield from _salvaged_messages(f, path, match)
            return
        topics = [c.topic for c in info.channels.values() if match(c.topic)]
        if not topics:
            return
        for _, channel, m in reader.iter_messages(topics=topics):
            yield RawMessage(channel.topic, m.data, m.log_time, m.publish_time)


def _salvaged_messages(f, path: Path, match: Callable[[str], bool]) -> Iterator[RawMessage]:
    report = RecoverReport(source=path)
    topics: dict[int, str | None] = {}
    for record in salvage(f, report):
        if isinstance(record, Channel):
            topics[record.id] = record.topic if match(record.topic) else None
        elif isinstance(record, Message):
            topic = topics.get(record.channel_id)
            if topic is not None:
                yield RawMessage(topic, record.data, record.log_time, record.publish_time)
    if report.stopped:
        log.warning("%s: read up to byte %d: %s", path, report.readable_bytes, report.stopped)


class RecordingSummary(msgspec.Struct, kw_only=True):
    """What is in one file (``rt-estimator info``)."""

    path: str
    complete: bool
    """It has its footer and summary; False for a crashed file (see ``recover``)."""
    messages: int
    topics: dict[str, int]
    start_ns: int
    end_ns: int
    metadata: dict[str, dict[str, str]]

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9 if self.messages else 0.0


def summary(path: str | os.PathLike[str]) -> RecordingSummary:
    """Counts per topic and time span: from the summary section, or by reading a crashed file."""
    path = Path(path)
    with open(path, "rb") as f:
        try:
            reader = make_reader(f)
            info = reader.get_summary()
            stats = info.statistics if info is not None else None
        except DAMAGE:
            stats = None
        if stats is not None:
            topics: Counter[str] = Counter()
            for channel_id, n in stats.channel_message_counts.items():
                topics[info.channels[channel_id].topic] += n
            return RecordingSummary(
                path=str(path),
                complete=True,
                messages=stats.message_count,
                topics=dict(topics),
                start_ns=stats.message_start_time,
                end_ns=stats.message_end_time,
                metadata={m.name: dict(m.metadata) for m in reader.iter_metadata()},
            )
        f.seek(0)
        return _count(f, path)


def _count(f, path: Path) -> RecordingSummary:
    report = RecoverReport(source=path)
    channels: dict[int, str] = {}
    topics: Counter[str] = Counter()
    metadata: dict[str, dict[str, str]] = {}
    start = end = None
    for record in salvage(f, report):
        if isinstance(record, Channel):
            channels[record.id] = record.topic
        elif isinstance(record, Message):
            topics[channels.get(record.channel_id, "?")] += 1
            start = record.log_time if start is None else min(start, record.log_time)
            end = record.log_time if end is None else max(end, record.log_time)
        elif isinstance(record, Metadata):
            metadata[record.name] = dict(record.metadata)
    if not report.records:
        raise ValueError(f"{path}: not an MCAP file ({report.stopped})")
    return RecordingSummary(
        path=str(path),
        complete=False,
        messages=sum(topics.values()),
        topics=dict(topics),
        start_ns=start or 0,
        end_ns=end or 0,
        metadata=metadata,
    )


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
) -> ReplayReport:
    """Publish the recorded messages on ``keys`` (None: all) onto the bus, on their own topics.

    ``speed`` scales time (2.0 is twice as fast); None publishes as fast as
    possible. Publishers block rather than drop when the network is congested.
    Before the first message it waits up to ``wait_s`` for a matching subscriber,
    so the beginning of the recording is not published into the void. Stops
    between two messages when ``stop`` is set.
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
        for topic, payload, log_time_ns, _ in read_raw(files, list(pubs)):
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
