"""Recover: rewrite a crashed MCAP file (no footer, a torn last chunk) into a valid one.

:func:`salvage` is the tolerant record stream it is built on (the reader uses it too for
files without a footer): it reads up to the torn write and skips a chunk whose CRC or
compression is broken.
"""

from __future__ import annotations

import os
import struct
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import zstandard
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, Header, McapRecord, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from .. import __version__
from ..ops.progress import Progress
from ..ops.retention import hold
from .writer import metadata_strings

__all__ = ["DAMAGE", "RecoverReport", "is_complete", "recover", "salvage"]

RECOVER_METADATA_NAME = "rt_estimator.recover"


DAMAGE = (McapError, struct.error, ValueError, zstandard.ZstdError)
"""What reading a damaged MCAP file raises: torn records, bad CRCs, broken zstd frames."""


@dataclass
class RecoverReport:
    """What could be read from a (possibly damaged) file, and where reading stopped."""

    source: Path
    output: Path | None = None
    already_valid: bool = False
    records: int = 0
    messages: int = 0
    channels: int = 0
    metadata: int = 0
    bad_chunks: int = 0
    """Chunks skipped because their CRC or compression was broken."""
    readable_bytes: int = 0
    """The source reads cleanly up to this offset."""
    size: int = 0
    stopped: str | None = None
    """Why reading stopped before the end of the file (None: it did not)."""
    start_ns: int = 0
    end_ns: int = 0
    compression: Counter[str] = field(default_factory=Counter)
    """Chunks read, by compression (``none``: uncompressed)."""

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9 if self.messages else 0.0


def salvage(stream: BinaryIO, report: RecoverReport) -> Iterator[McapRecord]:
    """The records of a possibly damaged MCAP stream, chunks opened, up to where it breaks.

    A chunk that fails its CRC or decompression is skipped and counted; a torn
    record (a crash mid-write) ends the stream. ``report`` says how far it got.
    """
    records = StreamReader(stream, emit_chunks=True).records
    while True:
        try:
            record = next(records)
        except StopIteration:
            return
        except DAMAGE as exc:
            report.stopped = _describe(exc)
            return
        report.records += 1
        report.readable_bytes = stream.tell()
        if isinstance(record, Chunk):
            report.compression[record.compression or "none"] += 1
            try:
                inner = breakup_chunk(record, validate_crc=True)
            except DAMAGE:
                report.bad_chunks += 1
                continue
            yield from inner
        else:
            yield record


def _describe(exc: Exception) -> str:
    if isinstance(exc, EndOfFile | struct.error):
        return "the file ends inside a record (a crash or a full disk mid-write)"
    return f"{type(exc).__name__}: {exc}"


def is_complete(path: str | os.PathLike[str]) -> bool:
    """Whether the file has a valid footer and summary (what ``make_reader`` needs)."""
    try:
        with open(path, "rb") as f:
            return make_reader(f).get_summary() is not None
    except DAMAGE:
        return False


def recover(
    source: str | os.PathLike[str],
    output: str | os.PathLike[str] | None = None,
    progress: Progress | None = None,
) -> RecoverReport:
    """Rewrite a crashed MCAP file into a valid one, keeping every readable record.

    Schemas, channels, messages (in file order), metadata and attachments are
    copied, plus a ``rt_estimator.recover`` metadata record saying what happened.
    Without ``output`` the source is replaced, atomically, once the rewrite is
    done, and the damaged original is kept beside it as ``<name>.crashed`` (not
    ``*.mcap``, so a glob over a rotated set does not read it twice); a source that
    is already complete is left alone. Raises ValueError if it is not MCAP at all.
    """
    source = Path(source)
    report = RecoverReport(source=source, size=source.stat().st_size)
    if output is None and is_complete(source):
        report.already_valid = True
        report.output = source
        return report
    final = Path(output) if output is not None else source
    tmp = final.with_name(final.name + ".tmp")
    try:
        with open(source, "rb") as f, open(tmp, "wb") as out:
            hold(f)  # being recovered: no retention budget deletes it meanwhile
            hold(out)
            writer = Writer(out, compression=CompressionType.ZSTD)
            _rewrite(salvage(f, report), writer, report, progress)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if output is None:
        os.replace(source, source.with_name(source.name + ".crashed"))
    os.replace(tmp, final)
    report.output = final
    return report


def _rewrite(
    records: Iterator[McapRecord], w: Writer, report: RecoverReport, progress: Progress | None
) -> None:
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    started = False
    for record in records:
        if progress is not None and progress.due():
            done = report.readable_bytes / max(report.size, 1)
            progress.show(f"{report.source.name}: {report.messages} messages", done)
        if isinstance(record, Header):
            w.start(profile=record.profile, library=record.library)
            started = True
        elif isinstance(record, Schema):
            if record.id not in schemas:  # the summary section repeats them
                schemas[record.id] = w.register_schema(record.name, record.encoding, record.data)
        elif isinstance(record, Channel):
            if record.id not in channels:
                channels[record.id] = w.register_channel(
                    record.topic,
                    record.message_encoding,
                    schemas.get(record.schema_id, 0),
                    record.metadata,
                )
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None:
                continue
            w.add_message(
                channel, record.log_time, record.data, record.publish_time, record.sequence
            )
            if report.messages == 0:
                report.start_ns = record.log_time
            report.start_ns = min(report.start_ns, record.log_time)
            report.end_ns = max(report.end_ns, record.log_time)
            report.messages += 1
        elif isinstance(record, Metadata):
            w.add_metadata(record.name, record.metadata)
            report.metadata += 1
        elif isinstance(record, Attachment):
            w.add_attachment(
                record.create_time, record.log_time, record.name, record.media_type, record.data
            )
    if not started:
        raise ValueError(f"{report.source}: not an MCAP file ({report.stopped})")
    report.channels = len(channels)
    w.add_metadata(
        RECOVER_METADATA_NAME,
        metadata_strings(
            {
                "source": report.source.name,
                "source_bytes": report.size,
                "readable_bytes": report.readable_bytes,
                "messages": report.messages,
                "bad_chunks": report.bad_chunks,
                "stopped": report.stopped or "",
                "recovered_at_ns": time.time_ns(),
                "by": f"rt_estimator {__version__}",
            }
        ),
    )
    w.finish()
