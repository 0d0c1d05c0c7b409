"""The estimator daemon: the :class:`Estimator` on the bus, for as long as it runs.

Three phases — start (outputs, recorder, control threads), serve (inputs, then the
liveliness token; SIGHUP reloads), stop (close the inputs, drain, final Health) — and
threads that each do one thing, none inside a Zenoh callback: **frames** (the latency
path: receive, estimate, publish), **heater**, **control** (status and reload queries),
**health**. Closing the input session is how it stops: the frames thread drains what is
queued while the output session is still open to publish those last estimates.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path

import msgspec
import numpy as np
import zenoh

from .. import __version__
from ..bus.keys import estimator_key, key
from ..bus.messages import (
    Health,
    HeaterCommand,
    Latency,
    MessageError,
    RecorderStatus,
    Status,
    decode,
    encode,
)
from ..bus.session import BusOptions, open_session
from ..core.model import ModelError, load_model
from ..estimation.config import EstimatorConfig
from ..estimation.estimator import Estimator
from ..estimation.intake import REJECTIONS, REPAIRS, Rejected
from ..ops.logs import RateLimitedLog
from ..ops.metrics import LatencyHistogram, MetricsServer
from ..ops.sdnotify import Notifier
from ..ops.summary import health_line
from ..ops.watchdog import Heartbeat, Watchdog
from .recorder import RecorderSupervisor
from .signals import handle_signals

__all__ = ["Daemon", "run_daemon"]

log = logging.getLogger("rt_estimator.daemon")


class Daemon:
    """One estimator process: serves ``config.key`` until :meth:`stop`."""

    def __init__(
        self, config: EstimatorConfig, bus: BusOptions, notifier: Notifier | None = None
    ) -> None:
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
        self._budget_ns = int(config.latency_budget_ms * 1e6)
        self._lock = threading.Lock()
        """Held while a frame is estimated, and while a reload swaps the model."""
        self._stopping = threading.Event()
        self._reload_asked = threading.Event()
        self._rate_log = RateLimitedLog(log)
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._recorder = self._recorder_for(config)
        # systemd: READY once serving, the watchdog pets only while the frames loop is alive
        self.notifier = notifier or Notifier()
        self.frames_beat = Heartbeat("frames")
        self.watchdog = Watchdog(self.notifier, (self.frames_beat,))
        self.latency_histogram = LatencyHistogram()
        self.last_health: Health | None = None

    @property
    def model_id(self) -> str:
        return self.estimator.model.model_id

    @property
    def uptime(self) -> float:
        return time.monotonic() - self.started

    def stop(self) -> None:
        self._stopping.set()

    # ---- the three phases -------------------------------------------------------------------

    def run(self) -> int:
        """Serve until SIGINT/SIGTERM (when called from the main thread) or :meth:`stop`."""
        on_signal = {signal.SIGINT: self.stop, signal.SIGTERM: self.stop,
                     signal.SIGHUP: self._reload_asked.set}  # fmt: skip
        metrics = self._serve_metrics()
        with handle_signals(on_signal), open_session(self.bus) as out:
            health = self._start(out)
            with open_session(self.bus.sibling()) as inputs:
                workers = self._subscribe(inputs)
                self.notifier.ready(f"serving {self.config.key} with model {self.model_id}")
                self.watchdog.start()
                self._serve()
                self.notifier.stopping()
                self.watchdog.stop()
            self._finish(workers, health)
        if metrics is not None:
            metrics.close()
        log.info("stopped after %.1f s: %d frames in, %d estimates out", self.uptime,
                 self.frames_in, self.estimates_out)  # fmt: skip
        return 0

    def _start(self, out: zenoh.Session) -> zenoh.Publisher:
        """Outputs first: the recorder, the queryables, Health. Returns the Health publisher."""
        self._out = out
        name = self.config.name
        if self._recorder is not None:
            self._recorder.start(out)
        fifo = zenoh.handlers.FifoChannel
        status_q = out.declare_queryable(estimator_key(name, "status"), fifo(16))
        reload_q = out.declare_queryable(estimator_key(name, "reload"), fifo(4))
        health = out.declare_publisher(estimator_key(name, "health"))
        _start_threads(
            (self._control_loop, status_q, self._answer_status),
            (self._control_loop, reload_q, self._answer_reload),
            (self._health_loop, health),
        )
        return health

    def _subscribe(self, inputs: zenoh.Session) -> list[threading.Thread]:
        """Inputs, then the liveliness token: whoever sees it knows the subscriptions are in."""
        ring = zenoh.handlers.RingChannel
        frames = inputs.declare_subscriber(self.config.key, ring(self.config.queue))
        heater = inputs.declare_subscriber("lpm/*/heater", ring(256))
        self._token = inputs.liveliness().declare_token(estimator_key(self.config.name))
        workers = _start_threads((self._frames_loop, frames), (self._heater_loop, heater))
        log.info("serving %s with model %s as %r", self.config.key, self.model_id,
                 self.config.name)  # fmt: skip
        return workers

    def _serve(self) -> None:
        while not self._stopping.wait(0.2):
            if self._reload_asked.is_set():
                self._reload_asked.clear()
                self.reload(None)

    def _finish(self, workers: list[threading.Thread], health: zenoh.Publisher) -> None:
        """The input session is closed: the frames thread drains its queue, then ends."""
        for t in workers:
            t.join(10)
        if self._recorder is not None:
            self._recorder.stop()
        self._publish_health(health)

    # ---- the latency path -------------------------------------------------------------------

    def _frames_loop(self, sub: zenoh.Subscriber) -> None:
        beat = self.frames_beat
        beat.idle()  # waiting for frames is healthy, however long
        for sample in sub:  # ends when the input session closes and the queue is empty
            beat.busy()
            self._frame(sample)
            beat.idle()

    def _frame(self, sample: zenoh.Sample) -> None:
        self.frames_in += 1
        key_expr = str(sample.key_expr)
        try:
            with self._lock:
                out = self.estimator.process(key_expr, sample.payload.to_bytes())
        except Exception:  # a bug must not take the rig down; it is counted and logged
            log.exception("estimating a frame on %s failed", key_expr)
            self.estimator.intake.counts["internal_error"] += 1
            return
        if isinstance(out, Rejected):
            self._rate_log.warning(out.reason, f"rejected frame ({out.reason}): {out.detail}")
            return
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
        if latency > self._budget_ns:
            self.late += 1

    # ---- the other threads ------------------------------------------------------------------

    def _heater_loop(self, sub: zenoh.Subscriber) -> None:
        track = self.estimator.heater
        for sample in sub:
            try:
                cmd = decode(HeaterCommand, sample.payload.to_bytes())
            except MessageError as exc:
                self._rate_log.warning("heater", str(exc))
                continue
            track.add(cmd.pouch, cmd.t_ns, cmd.level)

    def _control_loop(self, queryable: zenoh.Queryable, answer: Callable) -> None:
        for query in queryable:
            with query:  # finalised when the block ends: the asker's get() returns at once
                try:
                    query.reply(query.key_expr, answer(query))
                except Exception:
                    log.exception("answering %s failed", query.key_expr)

    def _answer_status(self, _query: zenoh.Query) -> bytes:
        return encode(self.status())

    def _answer_reload(self, query: zenoh.Query) -> bytes:
        raw = query.payload.to_bytes().decode(errors="replace").strip() if query.payload else ""
        error = self.reload(Path(raw) if raw else None)
        return msgspec.json.encode({"ok": error is None, "model_id": self.model_id, "error": error})

    def _health_loop(self, pub: zenoh.Publisher) -> None:
        period = self.config.health_period_s
        next_t = time.monotonic() + period
        while not self._stopping.wait(max(0.0, next_t - time.monotonic())):
            next_t += period
            if self._recorder is not None:
                self._recorder.poll()
            self._publish_health(pub)

    def _publish_health(self, pub: zenoh.Publisher) -> None:
        self.last_health = health = self.health()
        with contextlib.suppress(zenoh.ZError):  # the session may be closing
            pub.put(encode(health))
        if not self.watchdog.stalled:
            self.notifier.status(health_line(health))

    # ---- reports ----------------------------------------------------------------------------

    def health(self) -> Health:
        lat, self._latencies = self._latencies, []
        self.latency_histogram.add(lat)
        counts = self.estimator.intake.counts
        rec: RecorderStatus | None = self._recorder.status if self._recorder else None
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

    # ---- hot reload -------------------------------------------------------------------------

    def reload(self, path: Path | None) -> str | None:
        """Serve the model at ``path`` (default: the current file again); None or the error.

        Loading and warming happen on the calling thread, off the latency path; the
        frames thread is held only for the swap. A file that does not load is
        refused and the current model keeps serving. systemd hears RELOADING, then READY.
        """
        self.notifier.reloading()
        error = self._reload(path)
        self.notifier.ready(f"reload refused: {error}" if error else f"serving {self.model_id}")
        return error

    def _reload(self, path: Path | None) -> str | None:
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

    def _recorder_for(self, config: EstimatorConfig) -> RecorderSupervisor | None:
        rec = config.recording
        if not rec.dir:
            return None
        meta = {"estimator": config.name, "model_id": self.model_id,
                "model_path": str(self.model_path),
                "config": msgspec.json.encode(config).decode()}  # fmt: skip
        return RecorderSupervisor(rec.dir, self.bus, key=rec.key, prefix=rec.prefix,
                                  max_mb=rec.max_mb, max_minutes=rec.max_minutes,
                                  keep_gb=rec.keep_gb, keep_days=rec.keep_days,
                                  metadata=meta)  # fmt: skip

    def _serve_metrics(self) -> MetricsServer | None:
        """The Prometheus endpoint (``metrics = "127.0.0.1:PORT"``), or None."""
        if not self.config.metrics:
            return None
        from .metrics import DaemonCollector

        return MetricsServer(self.config.metrics, DaemonCollector(self))


def _start_threads(*jobs: tuple) -> list[threading.Thread]:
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
    """Entry point of ``rt-estimator run``: under systemd, it speaks to systemd."""
    return Daemon(config, bus, Notifier.from_env()).run()
