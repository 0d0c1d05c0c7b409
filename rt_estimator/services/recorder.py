"""The recorder as a process: ``rt-estimator record``, and a service's own recorder child.

:func:`record` is the process loop — its own Zenoh session, ring-buffered subscribers
drained in its own loop, a RecorderStatus on ``lpm/@recorder/<name>/status`` once a
second. :func:`start_recorder` runs it as a child process, which keeps MCAP's ≈ 10 µs of
Python per message out of the estimating process (DESIGN §12, the GIL note).
"""

from __future__ import annotations

import contextlib
import logging
import os
import subprocess
import sys
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import zenoh

from ..bus.keys import recorder_key, subscription_keys
from ..bus.messages import MessageError, RecorderStatus, decode, encode
from ..bus.session import BusOptions, child_argv, listening_on, open_session
from ..ops import startup
from ..ops.retention import Retention
from ..ops.sdnotify import Notifier
from ..ops.summary import recorder_line
from ..ops.watchdog import Heartbeat, Watchdog
from ..recording.writer import RotatingRecorder, metadata_strings

__all__ = [
    "DEFAULT_KEY",
    "Recorded",
    "RecorderProcess",
    "RecorderSupervisor",
    "foxglove_drawing",
    "record",
    "start_recorder",
]

log = logging.getLogger(__name__)

DEFAULT_KEY = "lpm/**"


STATUS_PERIOD_S = 1.0


POLL_S = 0.005
"""How long the record loop sleeps when its queue is empty (recording is not latency-bound)."""


BATCH = 1024
"""Messages written between two housekeeping passes (flush, rotation, status) under load."""


@dataclass(frozen=True)
class Recorded:
    """What a :func:`record` run left: its last status, and the files it wrote that remain."""

    status: RecorderStatus
    files: tuple[Path, ...]
    unknown: int = 0
    """Messages on topics of no known type (recorded all the same, without a schema)."""

    @property
    def bytes(self) -> int:
        return sum(f.stat().st_size for f in self.files if f.exists())

    def summary(self) -> str:
        """One line for whoever stopped the recorder: files, messages, bytes, losses."""
        st = self.status
        names = ", ".join(f.name for f in self.files) or "no file"
        losses = f"{st.lost} lost" + (f" ({st.error})" if st.lost and st.error else "")
        where = f" in {self.files[0].parent}" if self.files else ""
        return (f"record: {st.messages} messages in {len(self.files)} file(s), "
                f"{self.bytes / 2**20:.1f} MiB{where} ({names}); {losses}, {st.rejected} "
                f"rejected (not JSON), {self.unknown} on topics of no known type")  # fmt: skip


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
    keep_gb: float | None = None,
    keep_days: float | None = None,
    notifier: Notifier | None = None,
    foxglove: bool = True,
    scene_hz: float = 30.0,
) -> Recorded:
    """Record every message on ``key`` into ``directory`` until ``stop`` is set.

    Also stops when ``parent_pid`` is no longer this process's parent, so a
    recorder started by a daemon that was killed does not run on forever. The
    queue is a RingChannel (it never stalls Zenoh): it holds ``queue`` messages,
    seconds of data at rig rates, should the disk stall. Returns what it recorded.
    ``keep_gb``/``keep_days`` set a retention budget (:mod:`..ops.retention`);
    ``notifier`` speaks to systemd (ready, watchdog from the record loop, status).
    ``foxglove`` adds the 3D channels (``viz.foxglove``, at most ``scene_hz`` scenes per
    pouch and second) and this process's warnings as Foxglove log lines.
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
        retention=_retention(directory, keep_gb, keep_days),
        drawing=(drawing := foxglove_drawing(scene_hz) if foxglove else None),
    )
    package_log = logging.getLogger("rt_estimator")
    if drawing is not None:
        package_log.addHandler(drawing.logs)
    notifier = notifier or Notifier()
    beat = Heartbeat("record")
    watchdog = Watchdog(notifier, (beat,))
    with open_session(bus or BusOptions()) as session:
        subs = [session.declare_subscriber(k, zenoh.handlers.RingChannel(queue)) for k in keys]
        status = session.declare_publisher(recorder_key(name))
        # Last: whoever sees the token (`rt-estimator status`) knows the subscriptions are in.
        token = session.liveliness().declare_token(recorder_key(name, None))
        log.info("recording %s into %s/%s_<N>.mcap", ", ".join(keys), directory, prefix)
        next_status = 0.0
        ready = False
        try:
            while not stop.is_set():
                beat.busy()
                n = sum(_drain(sub, rec, BATCH) for sub in subs)
                rec.tick()
                now = time.monotonic()
                if now >= next_status:
                    next_status = now + STATUS_PERIOD_S
                    status.put(encode(rec.status()))
                    if not ready:  # subscribed, and the bus has heard from us
                        notifier.ready(recorder_line(rec.status()))
                        startup.ready("record", session, f"recording {', '.join(keys)} into "
                                      f"{directory}/{prefix}_<N>.mcap as \"{name}\"")  # fmt: skip
                        watchdog.start()
                        ready = True
                    elif not watchdog.stalled:
                        notifier.status(recorder_line(rec.status()))
                    if parent_pid is not None and os.getppid() != parent_pid:
                        log.warning("parent process %d is gone: stopping", parent_pid)
                        break
                if n == 0:
                    time.sleep(POLL_S)
            notifier.stopping()
            watchdog.stop()
            for sub in subs:  # what had arrived when we were told to stop
                _drain(sub, rec, queue)
        finally:
            watchdog.stop()
            rec.close()
            if drawing is not None:
                package_log.removeHandler(drawing.logs)
            with contextlib.suppress(zenoh.ZError):
                status.put(encode(rec.status()))
                token.undeclare()
    log.info(
        "recorded %d messages in %d file(s); %d lost, %d on unknown topics, %d rejected",
        rec.messages,
        len(rec.files),
        rec.lost,
        rec.unknown,
        rec.rejected,
    )
    return Recorded(rec.status(), tuple(rec.files), rec.unknown)


def foxglove_drawing(scene_hz: float = 30.0):
    """The Foxglove 3D drawing of a run (the recorder's, and ``simulate --offline``'s), or
    None (logged) where foxglove-sdk cannot load."""
    try:
        from ..viz.foxglove import Converter
    except ImportError as exc:
        log.warning("recording without the Foxglove 3D channels: %s", exc)
        return None
    return Converter(scene_hz=scene_hz)


def _retention(
    directory: str | os.PathLike[str], keep_gb: float | None, keep_days: float | None
) -> Retention | None:
    if not (keep_gb or keep_days):
        return None
    return Retention(
        directory,
        max_bytes=int(keep_gb * 2**30) if keep_gb else None,
        max_age_s=keep_days * 86400 if keep_days else None,
    )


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
    keep_gb: float | None = None,
    keep_days: float | None = None,
    foxglove: bool = True,
    **popen: Any,
) -> RecorderProcess:
    """Start ``rt-estimator record`` as a child process on the same bus as ``bus``.

    The child runs in its own process group, so a Ctrl-C meant for the parent
    does not stop it before the parent has drained (stop it with
    :meth:`RecorderProcess.stop`), and it exits by itself if the parent dies.
    ``name`` (default ``rec-<parent pid>``) makes its status key unique.
    """
    name = name or f"rec-{os.getpid()}"
    argv = [sys.executable, "-m", "rt_estimator", "record", str(directory)]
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
    if keep_gb:
        argv += ["--keep-gb", str(keep_gb)]
    if keep_days:
        argv += ["--keep-days", str(keep_days)]
    if not foxglove:
        argv.append("--no-3d")
    for k, v in metadata_strings(metadata or {}).items():
        argv += ["--meta", f"{k}={v}"]
    popen.setdefault("start_new_session", True)
    process = subprocess.Popen(argv, **popen)
    return RecorderProcess(process, recorder_key(name), Path(directory))


class RecorderSupervisor:
    """A service's own recorder child: started, awaited, restarted if it dies, stopped.

    Its status (the child's ``RecorderStatus``, 1 Hz on the bus) is what the service
    folds into its Health. A rig never stops recording: a child that dies (killed,
    crashed) is replaced by a new one writing the next file, and its crashed file stays
    for ``rt-estimator recover``.
    """

    def __init__(
        self,
        directory: str | os.PathLike[str],
        bus: BusOptions,
        *,
        key: str = DEFAULT_KEY,
        prefix: str | None = None,
        max_mb: float | None = None,
        max_minutes: float | None = None,
        keep_gb: float | None = None,
        keep_days: float | None = None,
        foxglove: bool = True,
        metadata: Mapping[str, Any] | None = None,
    ) -> None:
        self._args = dict(directory=directory, key=key, bus=bus, prefix=prefix, max_mb=max_mb,
                          max_minutes=max_minutes, keep_gb=keep_gb, keep_days=keep_days,
                          foxglove=foxglove, metadata=metadata)  # fmt: skip
        self.status: RecorderStatus | None = None
        """The last status the recorder reported (or why there is none)."""
        self._process: RecorderProcess | None = None
        self._sub: zenoh.Subscriber | None = None
        self._stopping = False

    def start(self, session: zenoh.Session, timeout_s: float = 15.0) -> None:
        """Start the child and wait for its first status: frames are served once recorded.

        The child dials this session's own (free) port too, so it reports even when
        nothing answers at the hub.
        """
        bus: BusOptions = self._args["bus"]
        if not bus.config_file:
            here = tuple(e for e in listening_on(session) if e not in bus.connect)
            self._args["bus"] = replace(bus, connect=(*bus.connect, *here),
                                        explicit=bus.explicit | {"connect"})  # fmt: skip
        self._process = start_recorder(**self._args)
        self._sub = session.declare_subscriber(
            self._process.status_key, zenoh.handlers.RingChannel(1)
        )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and self._process.poll() is None:
            if self._take_status():
                return
            time.sleep(0.02)
        log.error("the recorder did not report within %.0f s: serving anyway", timeout_s)

    def poll(self) -> None:
        """Take the latest status; start a new recorder if this one died."""
        self._take_status()
        p = self._process
        if p is None or p.poll() is None or self._stopping:
            return
        error = f"recorder exited with code {p.returncode}; started a new one"
        log.warning("%s", error)
        while self._sub.try_recv() is not None:  # the dead one's last word is not the new one's
            pass
        self.status = RecorderStatus(ok=False, error=error)
        self._process = start_recorder(**self._args)

    def stop(self) -> None:
        """Stop the child (it finishes its file); its final status is kept."""
        self._stopping = True
        if self._process is None:
            return
        code = self._process.stop()
        self._take_status()
        if code != 0:
            self.status = RecorderStatus(ok=False, error=f"recorder exited with code {code}")

    def _take_status(self) -> bool:
        sample = self._sub.try_recv() if self._sub is not None else None
        if sample is None:
            return False
        with contextlib.suppress(MessageError):
            self.status = decode(RecorderStatus, sample.payload.to_bytes())
        return True
