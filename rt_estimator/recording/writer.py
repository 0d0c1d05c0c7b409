"""MCAP writing: every topic of the bus into self-contained, crash-tolerant files.

The MCAP topic of a message is its Zenoh key, so a recording replays onto the bus 1:1.
Files are what Foxglove and the MCAP tools expect: ``json`` messages on ``jsonschema``
channels (the committed schemas), zstd chunks, a metadata record first.
:class:`RecordingWriter` is one file, flushed at least every second so a crash loses at
most about that; :class:`RotatingRecorder` is a directory of rotated files that never
raises on a full or unwritable disk. ``docs/recording.md`` has the whole story.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import platform
import re
import sys
import time
from collections.abc import Mapping
from importlib import metadata as dist_metadata
from pathlib import Path
from typing import Any, BinaryIO, Protocol

import msgspec
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from .. import __version__
from ..bus.keys import message_type
from ..bus.messages import RecorderStatus, schema_text
from ..ops.logs import RateLimitedLog
from ..ops.retention import Retention, hold

__all__ = ["Drawing", "RecordingWriter", "RotatingRecorder", "metadata_strings", "versions"]

log = logging.getLogger(__name__)

MESSAGE_ENCODING = "json"


SCHEMA_ENCODING = "jsonschema"


METADATA_NAME = "rt_estimator"


LOG_EVERY_S = 10.0


_JSON = msgspec.json.Decoder(msgspec.Raw)
"""Checks that a payload is JSON without building it."""


@functools.cache
def versions() -> dict[str, str]:
    """Versions of everything that shapes a recording, for its metadata record."""
    out = {"rt_estimator": __version__, "python": platform.python_version()}
    for dist in ("eclipse-zenoh", "mcap", "msgspec", "numpy", "numba"):
        with contextlib.suppress(dist_metadata.PackageNotFoundError):
            out[dist] = dist_metadata.version(dist)
    return out


def metadata_strings(metadata: Mapping[str, Any]) -> dict[str, str]:
    """MCAP metadata is str → str: anything else is stored as its JSON."""
    return {
        str(k): v if isinstance(v, str) else msgspec.json.encode(v).decode()
        for k, v in metadata.items()
    }


class Drawing(Protocol):
    """More channels drawn from the recorded messages (the Foxglove 3D ones: ``viz.foxglove``).

    ``attach`` registers its channels on a new file's MCAP writer and returns what writes
    them: ``write(topic, payload, log_time_ns)`` is called for every recorded message.
    """

    def attach(self, mcap: Writer) -> Any: ...


class RecordingWriter:
    """One MCAP file, a channel per topic, flushed at least every ``flush_interval_s``.

    Topics with a message type (:func:`..bus.keys.message_type`) get a ``jsonschema``
    channel; topics outside the contract are still kept, on schemaless ``json``
    channels (their messages counted in ``unknown``). Payloads are checked to be
    JSON (≈ 0.3–0.8 µs, a few % of the MCAP cost), so every channel's encoding is
    true and Foxglove can open every message; one that is not is counted in
    ``rejected`` and not written. Validating against the schema is the reader's
    job: it skips and counts what does not decode.

    Use it as a context manager: :meth:`close` writes the summary and footer. One
    thread owns a writer. OSError propagates (see :class:`RotatingRecorder`).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        metadata: Mapping[str, Any] | None = None,
        *,
        flush_interval_s: float = 1.0,
        chunk_size: int = 1 << 20,
        drawing: Drawing | None = None,
    ) -> None:
        self.path = Path(path)
        self.messages = 0
        """Messages accepted into the file."""
        self.flushed = 0
        """Messages on disk as of the last flush: what a crash keeps."""
        self.unknown = 0
        self.rejected = 0
        self.size = 0
        """Bytes on disk as of the last flush."""
        self.written = 0
        """Bytes handed to the file (whole chunks), flushed or not: what rotation goes by, so
        a file rotates at the same message however fast they come."""
        self._interval_ns = int(flush_interval_s * 1e9)
        self._channels: dict[str, int] = {}
        self._schemaless: dict[str, int] = {}
        self._schemas: dict[type, int] = {}
        self._file: BinaryIO = open(self.path, "wb")  # noqa: SIM115 (closed by close/abandon)
        hold(self._file)  # "open, not to be deleted" to the retention of any recorder
        try:
            self._mcap = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
            self._mcap.start(library=f"rt_estimator {__version__}; {LIBRARY_IDENTIFIER}")
            self._mcap.add_metadata(
                METADATA_NAME, {**versions(), **metadata_strings(metadata or {})}
            )
            # On disk now: killed before its first chunk, the file is still one recover reads.
            self._file.flush()
            self._drawn = drawing.attach(self._mcap) if drawing is not None else None
        except BaseException:
            with contextlib.suppress(OSError):  # closing flushes again, and fails again
                self._file.close()
            self.path.unlink(missing_ok=True)  # a full disk: no empty file left behind
            raise
        self.opened_ns = self.flushed_ns = time.monotonic_ns()
        self._flush_at = self.opened_ns + self._interval_ns

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def write(
        self, topic: str, payload: bytes, log_time_ns: int, publish_time_ns: int | None = None
    ) -> None:
        """Append one message; ``publish_time_ns`` defaults to ``log_time_ns``."""
        try:
            _JSON.decode(payload)
        except (msgspec.DecodeError, RecursionError):  # RecursionError: nested too deeply
            self.rejected += 1
            return
        channel = self._channels.get(topic) or self._new_channel(topic)
        self.messages += 1  # before add_message: if it raises, this message is among the lost
        self._mcap.add_message(
            channel,
            log_time_ns,
            payload,
            log_time_ns if publish_time_ns is None else publish_time_ns,
        )
        if self._drawn is not None:
            self._drawn.write(topic, payload, log_time_ns)
        self.written = self._file.tell()  # the chunks written so far, flushed or not
        now = time.monotonic_ns()
        if now >= self._flush_at:
            self.flush(now)

    def maybe_flush(self) -> None:
        """Flush if the interval has passed; call it when idle, so quiet data reaches the disk."""
        now = time.monotonic_ns()
        if now >= self._flush_at and self.messages != self.flushed:
            self.flush(now)

    def flush(self, now_ns: int | None = None) -> None:
        """Close the open chunk and hand everything to the OS (no fsync)."""
        self._mcap.flush()
        self.size = self._file.tell()
        self.flushed = self.messages
        self.flushed_ns = now_ns or time.monotonic_ns()
        self._flush_at = self.flushed_ns + self._interval_ns

    def close(self) -> None:
        """Finish the file: last chunk, summary, footer. Idempotent."""
        if self._file.closed:
            return
        try:
            self._mcap.finish()
            self._file.flush()
            self.size = self._file.tell()
        finally:
            self._file.close()
        self.flushed = self.messages

    def abandon(self) -> None:
        """Close the file without finishing it, after a failed write.

        What reached the disk stays readable, and :func:`recover` makes it a valid file.
        """
        with contextlib.suppress(OSError):
            self._file.close()

    def _new_channel(self, topic: str) -> int:
        """The channel of a new topic; every message on an unknown topic comes here too."""
        kind = message_type(topic)
        if kind is None:
            self.unknown += 1
            channel = self._schemaless.get(topic)
            if channel is None:
                channel = self._mcap.register_channel(topic, MESSAGE_ENCODING, 0)
                self._schemaless[topic] = channel
            return channel
        schema = self._schemas.get(kind)
        if schema is None:
            text = schema_text(kind).encode()
            schema = self._schemas[kind] = self._mcap.register_schema(
                kind.__name__, SCHEMA_ENCODING, text
            )
        channel = self._mcap.register_channel(topic, MESSAGE_ENCODING, schema)
        self._channels[topic] = channel
        return channel


class RotatingRecorder:
    """``<prefix>_<N>.mcap`` files in ``directory``, rotated by size and duration.

    Each file is self-contained (its own schemas, channels and metadata record).
    N continues after the highest already in the directory: nothing is overwritten.
    The limits are checked at each flush, so a file may run up to a second past them.

    It never raises OSError. A failed write (disk full, directory gone or
    unwritable) abandons the current file — kept for :func:`recover`, or deleted
    if nothing in it had reached the disk — counts the messages that did not make
    it in ``lost``, reports the error in :meth:`status` and the log (at most once
    per 10 s), and tries a new file every ``retry_s`` until writing works again.
    """

    def __init__(
        self,
        directory: str | os.PathLike[str],
        prefix: str = "rec",
        metadata: Mapping[str, Any] | None = None,
        *,
        max_bytes: int | None = None,
        max_seconds: float | None = None,
        flush_interval_s: float = 1.0,
        retry_s: float = 1.0,
        chunk_size: int = 1 << 20,
        retention: Retention | None = None,
        drawing: Drawing | None = None,
    ) -> None:
        self.directory = Path(directory)
        self.prefix = prefix
        self.retention = retention
        """Deletes the oldest closed files to keep the directory within a budget."""
        self._retain_at = 0
        self.metadata = dict(metadata or {})
        self.files: list[Path] = []
        """Every file written so far, in order (abandoned ones included)."""
        self.lost = 0
        self.error: str | None = None
        self._max_bytes = max_bytes or sys.maxsize
        self._max_ns = int(max_seconds * 1e9) if max_seconds else sys.maxsize
        self.drawing = drawing
        """Drawn into every file (one for the whole run, so the pouch frames carry over)."""
        self._writer_args = {"flush_interval_s": flush_interval_s, "chunk_size": chunk_size,
                             "drawing": drawing}  # fmt: skip
        self._retry_ns = int(retry_s * 1e9)
        self._retry_at = 0
        self._writer: RecordingWriter | None = None
        self._done = self._unknown = self._rejected = 0
        self._rate_log = RateLimitedLog(log, LOG_EVERY_S)
        self._name_re = re.compile(rf"^{re.escape(prefix)}_(\d+)\.mcap$")

    @property
    def messages(self) -> int:
        """Messages safely in files (flushed)."""
        return self._done + (self._writer.flushed if self._writer else 0)

    @property
    def unknown(self) -> int:
        return self._unknown + (self._writer.unknown if self._writer else 0)

    @property
    def rejected(self) -> int:
        return self._rejected + (self._writer.rejected if self._writer else 0)

    def write(
        self, topic: str, payload: bytes, log_time_ns: int, publish_time_ns: int | None = None
    ) -> None:
        w = self._writer or self._open()
        if w is None:
            self.lost += 1
            return
        try:
            w.write(topic, payload, log_time_ns, publish_time_ns)
        except OSError as exc:
            self._close_current(exc)
            return
        self._after_write(w)

    def tick(self) -> None:
        """Housekeeping when idle: flush a quiet file on time, rotate it when it is due."""
        w = self._writer
        if w is None:
            self._retain()
            return
        try:
            w.maybe_flush()
        except OSError as exc:
            self._close_current(exc)
            return
        self._after_write(w)

    def close(self) -> None:
        if self._writer is not None:
            self._close_current()
            if self.retention is not None:
                self.retention.enforce()  # the footer made the last file bigger

    def __enter__(self) -> RotatingRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def status(self) -> RecorderStatus:
        w = self._writer
        r = self.retention
        return RecorderStatus(
            ok=self.error is None,
            file=str(w.path) if w else None,
            messages=self.messages,
            lost=self.lost,
            rejected=self.rejected,
            error=self.error,
            deleted_files=r.deleted_files if r else 0,
            deleted_bytes=r.deleted_bytes if r else 0,
            kept_bytes=r.kept_bytes if r else 0,
        )

    def _open(self) -> RecordingWriter | None:
        now = time.monotonic_ns()
        if now < self._retry_at:
            return None
        path = self.directory
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            path = self.directory / f"{self.prefix}_{self._next_index()}.mcap"
            w = RecordingWriter(path, self.metadata, **self._writer_args)
        except OSError as exc:
            self._failed(exc, path)
            return None
        self._writer = w
        self.files.append(path)
        log.info("recording into %s", path)
        return w

    def _after_write(self, w: RecordingWriter) -> None:
        if self.error is not None and w.flushed:  # a file that reached the disk: it works again
            log.warning("recording resumed into %s (%d messages lost so far)", w.path, self.lost)
            self.error = None
        if max(w.size, w.written) >= self._max_bytes or w.flushed_ns - w.opened_ns >= self._max_ns:
            self._close_current()
        self._retain()

    def _retain(self) -> None:
        """Apply the retention budget, at most every ``retention.check_s``."""
        r = self.retention
        if r is None or (now := time.monotonic_ns()) < self._retain_at:
            return
        self._retain_at = now + int(r.check_s * 1e9)
        r.enforce(self._writer.path if self._writer else None)

    def _next_index(self) -> int:
        taken = [
            int(m.group(1)) for p in self.directory.iterdir() if (m := self._name_re.match(p.name))
        ]
        return max(taken, default=-1) + 1

    def _close_current(self, exc: OSError | None = None) -> None:
        """Finish the current file if possible; else abandon it and count the loss."""
        w, self._writer = self._writer, None
        assert w is not None
        if exc is None:
            try:
                w.close()
            except OSError as e:
                exc = e
        if exc is not None:
            w.abandon()
            self.lost += w.messages - w.flushed
            if w.flushed == 0:  # nothing of value in it: do not leave a broken file behind
                with contextlib.suppress(OSError):
                    w.path.unlink()
                    self.files.remove(w.path)
            self._failed(exc, w.path)
        self._done += w.flushed
        self._unknown += w.unknown
        self._rejected += w.rejected
        if self.retention is not None:
            self.retention.changed()
            self._retain_at = 0  # a file just closed: count it at once

    def _failed(self, exc: OSError, path: Path) -> None:
        self.error = f"{path}: {exc.strerror or exc}"
        self._retry_at = time.monotonic_ns() + self._retry_ns
        self._rate_log.error(
            "failed",
            f"recording failed: {self.error}; {self.lost} messages lost so far; "
            f"retrying every {self._retry_ns / 1e9:.1f} s",
        )
