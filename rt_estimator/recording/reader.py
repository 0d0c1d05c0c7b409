"""Reading recordings back: the one reader for training, evaluation, replay and ``info``.

Files, directories or a rotated set, in log-time order across files, filtered by key
expression. A message that does not decode is skipped and counted, never fatal; a
crashed file (no footer) is read up to where it breaks, with a warning.
"""

from __future__ import annotations

import heapq
import logging
import os
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import NamedTuple

import msgspec
import zenoh
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk

from ..bus.keys import message_type
from ..bus.messages import MessageError, decode
from .recover import DAMAGE, RecoverReport, salvage

__all__ = [
    "RawMessage",
    "RecordingSummary",
    "TopicSummary",
    "read_messages",
    "read_raw",
    "recording_files",
    "summary",
    "topic_filter",
]

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
"""The first bytes of every MCAP file."""

Paths = str | os.PathLike[str] | Iterable[str | os.PathLike[str]]


Topics = str | Iterable[str] | None


class RawMessage(NamedTuple):
    topic: str
    payload: bytes
    log_time_ns: int
    publish_time_ns: int


def recording_files(paths: Paths, recursive: bool = False) -> list[Path]:
    """``paths`` as a list of files; a directory stands for the ``*.mcap`` files in it
    (and, ``recursive``, in every directory below it)."""
    items = [paths] if isinstance(paths, str | os.PathLike) else list(paths)
    files: list[Path] = []
    for item in map(Path, items):
        if item.is_dir():
            files.extend(sorted(item.rglob("*.mcap") if recursive else item.glob("*.mcap")))
        else:
            files.append(item)
    return files


def topic_filter(topics: Topics) -> Callable[[str], bool]:
    """A predicate on topic names: True when a topic intersects one of the key expressions."""
    if topics is None:
        return _is_key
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


def _is_key(topic: str) -> bool:
    """Foxglove's channels (``/foxglove/…``) were never on the bus: not messages to read."""
    try:
        zenoh.KeyExpr(topic)
    except zenoh.ZError:
        return False
    return True


def read_raw(
    paths: Paths, topics: Topics = None, start_ns: int | None = None
) -> Iterator[RawMessage]:
    """Every recorded message on ``topics`` (key expressions), in log-time order across files;
    from log time ``start_ns`` on (the chunk indexes skip what comes before)."""
    match = topic_filter(topics)
    per_file = [_file_messages(p, match, start_ns) for p in recording_files(paths)]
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


def _file_messages(
    path: Path, match: Callable[[str], bool], start_ns: int | None = None
) -> Iterator[RawMessage]:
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
            for m in _salvaged_messages(f, path, match):
                if start_ns is None or m.log_time_ns >= start_ns:
                    yield m
            return
        topics = [c.topic for c in info.channels.values() if match(c.topic)]
        if not topics:
            return
        if not info.chunk_indexes:
            for _, channel, m in reader.iter_messages(topics=topics, starting_at=start_ns):
                yield RawMessage(channel.topic, m.data, m.log_time, m.publish_time)
            return
        yield from _chunked_messages(f, info, set(topics), start_ns)


def _chunked_messages(f, info, topics: set[str], start_ns: int | None) -> Iterator[RawMessage]:
    """The messages on ``topics``, in the order of mcap's ``iter_messages``: by log time, then
    by place in the file (chunk, then record), from the chunk index.

    mcap merges the chunks with a heap of Python objects whose comparisons were a third of
    the reading; here the heap holds tuples, compared in C. A chunk opens when the
    smallest message waiting is no earlier than the chunk's first (by time, then offset),
    as in mcap, so the order is the same and only overlapping chunks are held at once.
    """
    names = {cid: c.topic for cid, c in info.channels.items() if c.topic in topics}
    chunks = sorted(
        (c for c in info.chunk_indexes
         if (start_ns is None or c.message_end_time >= start_ns)
         and (not c.message_index_offsets or any(i in names for i in c.message_index_offsets))),
        key=lambda c: (c.message_start_time, c.chunk_start_offset),
    )  # fmt: skip
    waiting: list[tuple[int, int, int, RawMessage]] = []
    for c in chunks:
        first = (c.message_start_time, c.chunk_start_offset)
        while waiting and waiting[0][:2] < first:
            yield heapq.heappop(waiting)[3]
        f.seek(c.chunk_start_offset + 1 + 8)
        chunk = Chunk.read(ReadDataStream(f))
        for i, record in enumerate(breakup_chunk(chunk, validate_crc=False)):
            if not isinstance(record, Message):
                continue
            topic = names.get(record.channel_id)
            if topic is None or (start_ns is not None and record.log_time < start_ns):
                continue
            m = RawMessage(topic, record.data, record.log_time, record.publish_time)
            heapq.heappush(waiting, (record.log_time, c.chunk_start_offset, i, m))
    while waiting:
        yield heapq.heappop(waiting)[3]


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


class TopicSummary(msgspec.Struct, kw_only=True):
    """One topic of a file: how many messages, of which schema, in which encoding."""

    messages: int = 0
    schema: str | None = None
    """The schema's name (our message type, or a Foxglove one); None: no schema."""
    schema_encoding: str | None = None
    message_encoding: str = ""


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
    size_bytes: int = 0
    channels: dict[str, TopicSummary] = {}
    """Per topic: messages, schema and encodings."""
    compression: dict[str, int] = {}
    """Chunks by compression (``zstd``, ``lz4``; ``none``: uncompressed)."""
    stopped: str | None = None
    """A crashed file: why it cannot be read further."""

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9 if self.messages else 0.0


def summary(path: str | os.PathLike[str]) -> RecordingSummary:
    """Counts per topic and time span: from the summary section, or by reading a crashed file.

    A complete file is described by its summary section alone (statistics, schemas,
    channels, chunk indexes), without reading one message.
    """
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
        if head != MAGIC:
            why = "it is empty" if not head else "it does not start with MCAP's magic bytes"
            raise ValueError(f"{path}: not an MCAP file ({why})")
        f.seek(0)
        try:
            reader = make_reader(f)
            info = reader.get_summary()
            stats = info.statistics if info is not None else None
        except DAMAGE:
            stats = None
        if stats is not None:
            channels: dict[str, TopicSummary] = {}
            for channel_id, channel in info.channels.items():
                t = _topic(channels, channel, info.schemas.get(channel.schema_id))
                t.messages += stats.channel_message_counts.get(channel_id, 0)
            compression = Counter(c.compression or "none" for c in info.chunk_indexes)
            return RecordingSummary(
                path=str(path),
                complete=True,
                messages=stats.message_count,
                topics={k: t.messages for k, t in channels.items()},
                start_ns=stats.message_start_time,
                end_ns=stats.message_end_time,
                metadata={m.name: dict(m.metadata) for m in reader.iter_metadata()},
                size_bytes=path.stat().st_size,
                channels=channels,
                compression=dict(compression),
            )
        f.seek(0)
        return _count(f, path)


def _topic(channels: dict[str, TopicSummary], channel: Channel, schema: Schema | None):
    """The topic's entry (a topic on two channels counts once, with the first's schema)."""
    if channel.topic not in channels:
        channels[channel.topic] = TopicSummary(
            schema=schema.name if schema is not None else None,
            schema_encoding=schema.encoding if schema is not None else None,
            message_encoding=channel.message_encoding,
        )
    return channels[channel.topic]


def _count(f, path: Path) -> RecordingSummary:
    report = RecoverReport(source=path)
    schemas: dict[int, Schema] = {}
    by_id: dict[int, TopicSummary] = {}
    channels: dict[str, TopicSummary] = {}
    unknown = TopicSummary()
    metadata: dict[str, dict[str, str]] = {}
    start = end = None
    for record in salvage(f, report):
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            by_id[record.id] = _topic(channels, record, schemas.get(record.schema_id))
        elif isinstance(record, Message):
            by_id.get(record.channel_id, unknown).messages += 1
            start = record.log_time if start is None else min(start, record.log_time)
            end = record.log_time if end is None else max(end, record.log_time)
        elif isinstance(record, Metadata):
            metadata[record.name] = dict(record.metadata)
    if not report.records:
        raise ValueError(f"{path}: not an MCAP file ({report.stopped})")
    if unknown.messages:
        channels["?"] = unknown
    return RecordingSummary(
        path=str(path),
        complete=False,
        messages=sum(t.messages for t in channels.values()),
        topics={k: t.messages for k, t in channels.items()},
        start_ns=start or 0,
        end_ns=end or 0,
        metadata=metadata,
        size_bytes=path.stat().st_size,
        channels=channels,
        compression=dict(report.compression),
        stopped=report.stopped or "no footer (still being written, or the writer died)",
    )
