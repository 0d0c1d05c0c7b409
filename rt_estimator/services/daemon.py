"""The estimator daemon: :class:`.estimator.Estimator` on the bus, for as long as it runs.

Threads, each doing one thing, none of them inside a Zenoh callback:

- **frames** — receives marker frames, estimates, publishes. The latency path:
  nothing else runs here.
- **heater** — receives heater commands into the :class:`.estimator.HeaterTrack`.
- **control** — answers the ``status`` and ``reload`` queryables.
- **health** — publishes Health once per period.
- the **main** thread — waits for signals (SIGINT/SIGTERM stop, SIGHUP reloads).

Inputs and outputs use two Zenoh sessions. Closing the input session is how the
daemon stops: the frames thread's ``recv()`` drains what is queued, then ends,
while the output session is still open to publish those last estimates.

Recording runs in a child process (``rt-estimator record``): MCAP writing is
≈ 10 µs of Python per message, and in this process it would contend for the
GIL with the frames thread. The recorder reports its status on the bus and the
daemon folds it into Health.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import zenoh

from . import __version__
from .bus import BusOptions, estimator_key, key, open_session
from .config import EstimatorConfig
from .estimator import Estimator
from .intake import REJECTIONS, REPAIRS, Rejected
from .messages import (
    Health,
    HeaterCommand,
    Latency,
    MessageError,
    RecorderStatus,
    Status,
    decode,
    encode,
)
from .model import ModelError, load_model

__all__ = ["Daemon", "run_daemon"]

log = logging.getLogger("rt_estimator.daemon")


class _RateLimitedLog:
    """Log each kind of trouble at most once per ``period`` seconds, with how often it happened."""

    def __init__(self, period: float = 10.0) -> None:
        self.period = period
        self._last: dict[str, float] = {}
        self._since: dict[str, int] = {}

    def warning(self, kind: str, msg: str) -> None:
        now = time.monotonic()
        self._since[kind] = self._since.get(kind, 0) + 1
        if now - self._last.get(kind, -1e9) >= self.period:
            n = self._since.pop(kind)
            self._last[kind] = now
            log.warning("%s%s", msg, f" (×{n} in the last {self.period:.0f} s)" if n > 1 else "")


class Daemon:
    """One estimator process: serves ``config.key`` until :meth:`stop`."""

    def __init__(self, config: EstimatorConfig, bus: BusOptions) -> None:
        if not config.model:
            raise ValueError("no model: pass --model FILE or set `model` in the config")
        try:
            zenoh.KeyExpr(config.key)
        except zenoh.ZError as exc:
            raise ValueError(
                f"invalid key expression {config.key!r} ({exc}); inside a chunk, "
                "write $* (lpm/gripper-$*/markers), not *"
            ) from None
        self.config = config
        self.bus = bus
        self.model_path = Path(config.model)
        self.estimator = Estimator(load_model(self.model_path), config)
        self.estimator.warm()  # before anything subscribes: the first frame is not the slow one
        self.started = time.monotonic()
        self.frames_in = 0
        self.estimates_out = 0
        self.late = 0
        self.reloads = 0
        self.last_reload_error: str | None = None
        self._latencies: list[float] = []
        self._lock = threading.Lock()
        """Held while a frame is estimated, and while a reload swaps the model."""
        self._stopping = threading.Event()
        self._reload_asked = threading.Event()
        self._recorder = None
        self._recorder_status: RecorderStatus | None = None
        self._rate_log = _RateLimitedLog()
        self._publishers: dict[str, zenoh.Publisher] = {}

    # ---- lifecycle -------------------------------------------------------------------------

    def run(self) -> int:
        """Serve until SIGINT/SIGTERM (when called from the main thread) or :meth:`stop`."""
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, lambda *_: self.stop())
            signal.signal(signal.SIGTERM, lambda *_: self.stop())
            signal.signal(signal.SIGHUP, lambda *_: self._reload_asked.set())
        name = self.config.name
        with open_session(self.bus) as out_s:
            self._out = out_s
            self._start_recorder()
            fifo = zenoh.handlers.FifoChannel
            status_q = out_s.declare_queryable(estimator_key(name, "status"), fifo(16))
            reload_q = out_s.declare_queryable(estimator_key(name, "reload"), fifo(4))
            health_pub = out_s.declare_publisher(estimator_key(name, "health"))
            rec_sub = None
            if self._recorder is not None:
                ring = zenoh.handlers.RingChannel(1)
                rec_sub = out_s.declare_subscriber(self._recorder.status_key, ring)
                self._await_recorder(rec_sub)
            _start(
                (self._control_loop, status_q, self._answer_status),
                (self._control_loop, reload_q, self._answer_reload),
                (self._health_loop, health_pub, rec_sub),
            )
            with open_session(self.bus.sibling()) as in_s:
                ring = zenoh.handlers.RingChannel
                frames = in_s.declare_subscriber(self.config.key, ring(self.config.queue))
                heater = in_s.declare_subscriber("lpm/*/heater", ring(256))
                # Last, on the input session: whoever sees it knows the subscriptions are in place.
                token = in_s.liveliness().declare_token(estimator_key(name))  # noqa: F841
                workers = _start((self._frames_loop, frames), (self._heater_loop, heater))
                log.info("serving %s with model %s as %r", self.config.key, self.model_id, name)
                while not self._stopping.wait(0.2):
                    if self._reload_asked.is_set():
                        self._reload_asked.clear()
                        self.reload(None)
            # The input session is closed: the frames thread drains its queue, then ends.
            for t in workers:
                t.join(10)
            self._stop_recorder()
            self._publish_health(health_pub)
        log.info(
            "stopped after %.1f s: %d frames in, %d estimates out",
            self.uptime,
            self.frames_in,
            self.estimates_out,
        )
        return 0

    @property
    def model_id(self) -> str:
        return self.estimator.model.model_id

    def stop(self) -> None:
        self._stopping.set()

    @property
    def uptime(self) -> float:
        return time.monotonic() - self.started

    # ---- the latency path ------------------------------------------------------------------

    def _frames_loop(self, sub: zenoh.Subscriber) -> None:
        est = self.estimator
        budget_ns = int(self.config.latency_budget_ms * 1e6)
        while True:
            try:
                sample = sub.recv()
            except zenoh.ZError:
                return  # the input session closed and the queue is empty
            self.frames_in += 1
            key_expr = str(sample.key_expr)
            try:
                with self._lock:
                    out = est.process(key_expr, sample.payload.to_bytes())
            except Exception:  # a bug must not take the rig down; it is counted and logged
                log.exception("estimating a frame on %s failed", key_expr)
                est.intake.counts["internal_error"] += 1
                continue
            if isinstance(out, Rejected):
                self._rate_log.warning(out.reason, f"rejected frame ({out.reason}): {out.detail}")
                continue
            pub = self._publishers.get(out.pouch)
            if pub is None:
                pub = self._publishers[out.pouch] = self._out.declare_publisher(
                    key(out.pouch, "estimate")
                )
            out.publish_ns = time.time_ns()
            pub.put(encode(out))
            self.estimates_out += 1
            latency = out.publish_ns - out.t_ns
            self._latencies.append(latency)
            if latency > budget_ns:
                self.late += 1

    # ---- the other threads -----------------------------------------------------------------

    def _heater_loop(self, sub: zenoh.Subscriber) -> None:
        track = self.estimator.heater
        while True:
            try:
                sample = sub.recv()
            except zenoh.ZError:
                return
            try:
                cmd = decode(HeaterCommand, sample.payload.to_bytes())
            except MessageError as exc:
                self._rate_log.warning("heater", str(exc))
                continue
            track.add(cmd.pouch, cmd.t_ns, cmd.level)

    def _control_loop(self, queryable: zenoh.Queryable, answer) -> None:
        while True:
            try:
                query = queryable.recv()
            except zenoh.ZError:
                return
            try:
                query.reply(query.key_expr, answer(query))
            except Exception:
                log.exception("answering %s failed", query.key_expr)

    def _answer_status(self, _query: zenoh.Query) -> bytes:
        return encode(self.status())

    def _answer_reload(self, query: zenoh.Query) -> bytes:
        raw = query.payload.to_bytes().decode(errors="replace").strip() if query.payload else ""
        error = self.reload(Path(raw) if raw else None)
        model_id = self.model_id
        return msgspec.json.encode({"ok": error is None, "model_id": model_id, "error": error})

    def _health_loop(self, pub: zenoh.Publisher, rec_sub) -> None:
        period = self.config.health_period_s
        next_t = time.monotonic() + period
        while not self._stopping.wait(max(0.0, next_t - time.monotonic())):
            next_t += period
            if rec_sub is not None:
                sample = rec_sub.try_recv()
                if sample is not None:
                    with contextlib.suppress(MessageError):
                        self._recorder_status = decode(RecorderStatus, sample.payload.to_bytes())
            self._publish_health(pub)
            self._restart_dead_recorder(rec_sub)

    def _publish_health(self, pub: zenoh.Publisher) -> None:
        with contextlib.suppress(zenoh.ZError):  # the session may be closing
            pub.put(encode(self.health()))

    # ---- reports ---------------------------------------------------------------------------

    def health(self) -> Health:
        lat, self._latencies = self._latencies, []
        counts = self.estimator.intake.counts
        if self._recorder is not None and self._recorder.poll() is not None:
            rec = RecorderStatus(
                ok=False, error=f"recorder exited with code {self._recorder.returncode}"
            )
        else:
            rec = self._recorder_status
        return Health(
            name=self.config.name,
            t_ns=time.time_ns(),
            uptime_s=self.uptime,
            model_id=self.model_id,
            pouches=len(self.estimator.pouches),
            frames_in=self.frames_in,
            estimates_out=self.estimates_out,
            rejected={r: counts[r] for r in (*REJECTIONS, "internal_error") if counts[r]},
            repaired={r: counts[r] for r in REPAIRS if counts[r]},
            missing=counts["missing"],
            late=self.late,
            latency=_latency(lat),
            recording=rec,
        )

    def status(self) -> Status:
        counts = self.estimator.intake.counts
        model = self.estimator.model
        return Status(
            name=self.config.name,
            version=__version__,
            t_ns=time.time_ns(),
            uptime_s=self.uptime,
            key=self.config.key,
            model_id=model.model_id,
            model_path=str(self.model_path),
            variant=model.spec.variant,
            horizons=list(model.horizons),
            pouches=self.estimator.pouches,
            frames_in=self.frames_in,
            estimates_out=self.estimates_out,
            rejected={r: counts[r] for r in REJECTIONS if counts[r]},
            reloads=self.reloads,
            last_reload_error=self.last_reload_error,
        )

    # ---- hot reload ------------------------------------------------------------------------

    def reload(self, path: Path | None) -> str | None:
        """Serve the model at ``path`` (default: the current file again); None or the error.

        Loading and warming happen on the calling thread, off the latency path; the
        frames thread is held only for the swap. A file that does not load is
        refused and the current model keeps serving.
        """
        path = path or self.model_path
        try:
            model = load_model(path)
            stream = self.estimator.prepare(model)
        except (ModelError, OSError, ValueError) as exc:
            self.last_reload_error = f"{path}: {exc}"
            log.error("reload refused, still serving %s: %s", self.model_id, exc)
            return self.last_reload_error
        with self._lock:
            self.estimator.use(model, stream)
        self.model_path = path
        self.reloads += 1
        self.last_reload_error = None
        log.info("now serving model %s from %s; every pouch restarts", model.model_id, path)
        return None

    # ---- recording -------------------------------------------------------------------------

    def _start_recorder(self) -> None:
        rec = self.config.recording
        if not rec.dir:
            return
        from .recorder import start_recorder

        self._recorder = start_recorder(
            Path(rec.dir),
            key=rec.key,
            bus=self.bus,
            prefix=rec.prefix,
            max_mb=rec.max_mb,
            max_minutes=rec.max_minutes,
            metadata={
                "estimator": self.config.name,
                "model_id": self.model_id,
                "model_path": str(self.model_path),
                "config": msgspec.json.encode(self.config).decode(),
            },
        )

    def _await_recorder(self, rec_sub: zenoh.Subscriber, timeout_s: float = 15.0) -> None:
        """Wait for the recorder's first status: frames are served only once they are recorded."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and self._recorder.poll() is None:
            sample = rec_sub.try_recv()
            if sample is not None:
                self._recorder_status = decode(RecorderStatus, sample.payload.to_bytes())
                return
            time.sleep(0.02)
        log.error("the recorder did not report within %.0f s: serving anyway", timeout_s)

    def _restart_dead_recorder(self, rec_sub: zenoh.Subscriber) -> None:
        """Start a new recorder if ours died (killed, crashed): a rig never stops recording.

        Its crashed file stays in the directory for ``rt-estimator recover``; the new one
        writes the next file and reports on the same status key.
        """
        rec = self._recorder
        if rec is None or rec.poll() is None or self._stopping.is_set():
            return
        error = f"recorder exited with code {rec.returncode}; started a new one"
        self._rate_log.warning("recorder", error)
        while rec_sub.try_recv() is not None:  # the dead one's last word is not the new one's
            pass
        self._recorder_status = RecorderStatus(ok=False, error=error)
        self._start_recorder()

    def _stop_recorder(self) -> None:
        if self._recorder is not None:
            self._recorder.stop()


def _start(*jobs: tuple) -> list[threading.Thread]:
    """One daemon thread per ``(function, *args)``, started."""
    threads = [
        threading.Thread(target=f, args=args, name=f.__name__, daemon=True) for f, *args in jobs
    ]
    for t in threads:
        t.start()
    return threads


def _latency(ns: list[float]) -> Latency:
    if not ns:
        return Latency()
    us = np.asarray(ns, dtype=np.float64) / 1e3
    p50, p90, p99 = np.percentile(us, [50, 90, 99])
    return Latency(
        n=len(us), p50_us=float(p50), p90_us=float(p90), p99_us=float(p99), max_us=float(us.max())
    )


def run_daemon(config: EstimatorConfig, bus: BusOptions) -> int:
    """Entry point of ``rt-estimator run``."""
    return Daemon(config, bus).run()
