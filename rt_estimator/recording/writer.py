"""MCAP recording: every topic of the bus into self-contained, crash-tolerant files.

The MCAP topic of a message is exactly its Zenoh key expression, so a recording
replays onto the bus 1:1. Files are what Foxglove and the MCAP tools expect:
``json`` messages on channels whose ``jsonschema`` schema is the committed one
(``schemas/``), zstd chunks, and first of all a metadata record (versions,
config, model id). Three layers, each usable alone:

- :class:`RecordingWriter` — one file. It closes the open chunk at least every
  ``flush_interval_s``, so a crash loses at most about that much.
- :class:`RotatingRecorder` — ``<prefix>_<N>.mcap`` in a directory, rotated by
  size and duration, which never raises on a full or unwritable disk: it counts
  what it loses, reports it in :meth:`~RotatingRecorder.status`, and starts a new
  file when writing works again.
- :func:`record` — the ``rt-estimator record`` process: its own Zenoh session, a
  ring-buffered subscriber drained in its own loop, a RecorderStatus on
  ``lpm/@recorder/<name>/status`` once a second. :func:`start_recorder` runs it
  as a child process, which keeps MCAP's ≈ 10 µs of Python per message out of
  the estimating process (DESIGN §12, the GIL note).

:func:`recover` rewrites a crashed file (no footer, a torn last chunk) into a
valid one; :func:`salvage` is the tolerant record stream it (and the reader in
:mod:`.replay`) is built on.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import platform
import re
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from importlib import metadata as dist_metadata
from pathlib import Path
from typing import Any, BinaryIO

import msgspec
import zenoh
import zstandard
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, Header, McapRecord, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from . import __version__
from .bus import BusOptions, child_argv, message_type, open_session, recorder_key
from .messages import RecorderStatus, encode, schema_text

__all__ = [
    "DEFAULT_KEY",
    "RecorderProcess",
    "RecordingWriter",
    "RecoverReport",
    "RotatingRecorder",
    "is_complete",
    "record",
    "recover",
    "salvage",
    "start_recorder",
    "subscription_keys",
    "versions",
]

log = logging.getLogger(__name__)

DEFAULT_KEY = "lpm/**"
SERVICE_KEYS = ("lpm/@estimator/*/health", "lpm/@recorder/*/status")
"""Topics under verbatim ``@`` chunks, which Zenoh's ``*`` and ``**`` never match."""
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
METADATA_NAME = "rt_estimator"
RECOVER_METADATA_NAME = "rt_estimator.recover"
DAMAGE = (McapError, struct.error, ValueError, zstandard.ZstdError)
"""What reading a damaged MCAP file raises: torn records, bad CRCs, broken zstd frames."""

STATUS_PERIOD_S = 1.0
POLL_S = 0.005
"""How long the record loop sleeps when its queue is empty (recording is not latency-bound)."""
BATCH = 1024
"""Messages written between two housekeeping passes (flush, rotation, status) under load."""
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


def _strings(metadata: Mapping[str, Any]) -> dict[str, str]:
    """MCAP metadata is str → str: anything else is stored as its JSON."""
    return {
        str(k): v if isinstance(v, str) else msgspec.json.encode(v).decode()
        for k, v in metadata.items()
    }


class RecordingWriter:
    """One MCAP file, a channel per topic, flushed at least every ``flush_interval_s``.

    Topics with a message type (:func:`.bus.message_type`) get a ``jsonschema``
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
        self._interval_ns = int(flush_interval_s * 1e9)
        self._channels: dict[str, int] = {}
        self._schemaless: dict[str, int] = {}
        self._schemas: dict[type, int] = {}
        self._file: BinaryIO = open(self.path, "wb")  # noqa: SIM115 (closed by close/abandon)
        try:
            self._mcap = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
            self._mcap.start(library=f"rt_estimator {__version__}; {LIBRARY_IDENTIFIER}")
            self._mcap.add_metadata(METADATA_NAME, {**versions(), **_strings(metadata or {})})
            # On disk now: killed before its first chunk, the file is still one recover reads.
            self._file.flush()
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
    ) -> None:
        self.directory = Path(directory)
        self.prefix = prefix
        self.metadata = dict(metadata or {})
        self.files: list[Path] = []
        """Every file written so far, in order (abandoned ones included)."""
        self.lost = 0
        self.error: str | None = None
        self._max_bytes = max_bytes or sys.maxsize
        self._max_ns = int(max_seconds * 1e9) if max_seconds else sys.maxsize
        self._writer_args = {"flush_interval_s": flush_interval_s, "chunk_size": chunk_size}
        self._retry_ns = int(retry_s * 1e9)
        self._retry_at = 0
        self._writer: RecordingWriter | None = None
        self._done = self._unknown = self._rejected = 0
        self._logged_at = -LOG_EVERY_S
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

    def __enter__(self) -> RotatingRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def status(self) -> RecorderStatus:
        w = self._writer
        return RecorderStatus(
            ok=self.error is None,
            file=str(w.path) if w else None,
            messages=self.messages,
            lost=self.lost,
            rejected=self.rejected,
            error=self.error,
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
        if w.size >= self._max_bytes or w.flushed_ns - w.opened_ns >= self._max_ns:
            self._close_current()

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

    def _failed(self, exc: OSError, path: Path) -> None:
        self.error = f"{path}: {exc.strerror or exc}"
        self._retry_at = time.monotonic_ns() + self._retry_ns
        now = time.monotonic()
        if now - self._logged_at >= LOG_EVERY_S:
            self._logged_at = now
            log.error(
                "recording failed: %s; %d messages lost so far; retrying every %.1f s",
                self.error,
                self.lost,
                self._retry_ns / 1e9,
            )


# ---- the recorder process -------------------------------------------------------------------


def record(
    directory: str | os.PathLike[str],
    key: str = DEFAULT_KEY,
    bus: BusOptions | None = None,
    *,
    name: str = "recorder",
    prefix: str | None = None,
    max_mb: float | None = None,
    max_minutes: float | None = None,
    metadata: Mapping[str, Any] | None = None,
    parent_pid: int | None = None,
    stop: threading.Event | None = None,
    queue: int = 1 << 16,
) -> RecorderStatus:
    """Record every message on ``key`` into ``directory`` until ``stop`` is set.

    Also stops when ``parent_pid`` is no longer this process's parent, so a
    recorder started by a daemon that was killed does not run on forever. The
    queue is a RingChannel (it never stalls Zenoh): it holds ``queue`` messages,
    seconds of data at rig rates, should the disk stall. Returns the final status.
    """
    keys = subscription_keys(key)  # first: a bad key is a ValueError before anything starts
    stop = stop or threading.Event()
    prefix = prefix or time.strftime("rec-%Y%m%d-%H%M%S")
    meta = {"recorder.key": key, "recorder.name": name, **(metadata or {})}
    rec = RotatingRecorder(
        directory,
        prefix,
        meta,
        max_bytes=int(max_mb * 2**20) if max_mb else None,
        max_seconds=max_minutes * 60 if max_minutes else None,
    )
    with open_session(bus or BusOptions()) as session:
        subs = [session.declare_subscriber(k, zenoh.handlers.RingChannel(queue)) for k in keys]
        status = session.declare_publisher(recorder_key(name))
        log.info("recording %s into %s/%s_<N>.mcap", ", ".join(keys), directory, prefix)
        next_status = 0.0
        try:
            while not stop.is_set():
                n = sum(_drain(sub, rec, BATCH) for sub in subs)
                rec.tick()
                now = time.monotonic()
                if now >= next_status:
                    next_status = now + STATUS_PERIOD_S
                    status.put(encode(rec.status()))
                    if parent_pid is not None and os.getppid() != parent_pid:
                        log.warning("parent process %d is gone: stopping", parent_pid)
                        break
                if n == 0:
                    time.sleep(POLL_S)
            for sub in subs:  # what had arrived when we were told to stop
                _drain(sub, rec, queue)
        finally:
            rec.close()
            with contextlib.suppress(zenoh.ZError):
                status.put(encode(rec.status()))
    log.info(
        "recorded %d messages in %d file(s); %d lost, %d on unknown topics, %d rejected",
        rec.messages,
        len(rec.files),
        rec.lost,
        rec.unknown,
        rec.rejected,
    )
    return rec.status()


def subscription_keys(key: str) -> list[str]:
    """``key``, plus the service topics (:data:`SERVICE_KEYS`) it is meant to cover.

    ``@estimator`` and ``@recorder`` are verbatim chunks: ``lpm/**`` does not
    match ``lpm/@estimator/e1/health``. A key that would cover a service topic
    were its chunk an ordinary one (``lpm/**`` does, ``lpm/*/markers`` does not)
    subscribes to that topic as well, so ``record --key 'lpm/**'`` records
    Health and recorder status like everything else.
    """
    try:
        k = zenoh.KeyExpr(key)
    except zenoh.ZError:
        raise ValueError(f"invalid key expression {key!r}") from None
    extra = [
        s
        for s in SERVICE_KEYS
        if k.includes(zenoh.KeyExpr(s.replace("@", ""))) and not k.intersects(zenoh.KeyExpr(s))
    ]
    return [key, *extra]


def _drain(sub: zenoh.Subscriber, rec: RotatingRecorder, limit: int) -> int:
    n = 0
    while n < limit:
        sample = sub.try_recv()
        if sample is None:
            break
        rec.write(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())
        n += 1
    return n


class RecorderProcess:
    """A ``rt-estimator record`` child process, as :func:`start_recorder` returns it."""

    def __init__(self, process: subprocess.Popen, status_key: str, directory: Path) -> None:
        self.process = process
        self.status_key = status_key
        """Where it publishes its RecorderStatus, once a second."""
        self.directory = directory

    @property
    def pid(self) -> int:
        return self.process.pid

    @property
    def returncode(self) -> int | None:
        return self.process.returncode

    def poll(self) -> int | None:
        return self.process.poll()

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM, then wait: the recorder finishes its file and exits 0. SIGKILL after timeout."""
        if self.process.poll() is None:
            self.process.terminate()
        try:
            return self.process.wait(timeout)
        except subprocess.TimeoutExpired:
            log.error("recorder %d did not stop in %.0f s: killing it", self.pid, timeout)
            self.process.kill()
            return self.process.wait()


def start_recorder(
    directory: str | os.PathLike[str],
    key: str = DEFAULT_KEY,
    bus: BusOptions | None = None,
    metadata: Mapping[str, Any] | None = None,
    *,
    name: str | None = None,
    prefix: str | None = None,
    max_mb: float | None = None,
    max_minutes: float | None = None,
    **popen: Any,
) -> RecorderProcess:
    """Start ``rt-estimator record`` as a child process on the same bus as ``bus``.

    The child runs in its own process group, so a Ctrl-C meant for the parent
    does not stop it before the parent has drained (stop it with
    :meth:`RecorderProcess.stop`), and it exits by itself if the parent dies.
    ``name`` (default ``rec-<parent pid>``) makes its status key unique.
    """
    name = name or f"rec-{os.getpid()}"
    argv = [sys.executable, "-m", "rt_estimator.cli", "record", str(directory)]
    argv += [
        "--key",
        key,
        "--name",
        name,
        "--parent",
        str(os.getpid()),
        *child_argv(bus or BusOptions()),
    ]
    if prefix:
        argv += ["--prefix", prefix]
    if max_mb:
        argv += ["--max-mb", str(max_mb)]
    if max_minutes:
        argv += ["--max-minutes", str(max_minutes)]
    for k, v in _strings(metadata or {}).items():
        argv += ["--meta", f"{k}={v}"]
    popen.setdefault("start_new_session", True)
    process = subprocess.Popen(argv, **popen)
    return RecorderProcess(process, recorder_key(name), Path(directory))


# ---- recover --------------------------------------------------------------------------------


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
    source: str | os.PathLike[str], output: str | os.PathLike[str] | None = None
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
            _rewrite(salvage(f, report), Writer(out, compression=CompressionType.ZSTD), report)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if output is None:
        os.replace(source, source.with_name(source.name + ".crashed"))
    os.replace(tmp, final)
    report.output = final
    return report


def _rewrite(records: Iterator[McapRecord], w: Writer, report: RecoverReport) -> None:
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    started = False
    for record in records:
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
        _strings(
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
