"""The estimator daemon: the :class:`Estimator` on the bus, for as long as it runs.

Three phases — start (outputs, recorder, control threads), serve (inputs, then the
liveliness token; SIGHUP reloads), stop (close the inputs, drain, final Health) — and
threads that each do one thing, none inside a Zenoh callback: **frames** and **rigs** (the
latency path: receive, take the heater commands waiting, estimate, publish), **newcomers**
(the ticks of rigs serving no settled pouch yet, a flood's among them, off that path), **control**
(status and reload queries), **health**. Closing the input session is how it stops: the
frames thread drains what is queued while the output session is still open to publish
those last estimates.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import math
import signal
import threading
import time
from collections import Counter, OrderedDict, deque
from collections.abc import Callable
from pathlib import Path

import msgspec
import numpy as np
import zenoh

from .. import __version__
from ..bus.keys import estimator_key, key, parse_key, parse_rig_key, rig_key
from ..bus.messages import (
    CalibrationState,
    Estimate,
    Health,
    HeaterCommand,
    Latency,
    MessageError,
    RecorderStatus,
    Status,
    decode,
    encode,
)
from ..bus.rigframe import rig_rows
from ..bus.session import BusOptions, bus_name, open_session
from ..core.model import ModelError, load_model
from ..estimation.calibration import (
    CalibrationError,
    RigCalibration,
    load_calibration,
    save_calibration,
)
from ..estimation.config import EstimatorConfig
from ..estimation.estimator import Estimator
from ..estimation.intake import REJECTIONS, REPAIRS, Rejected
from ..ops import startup
from ..ops.logs import RateLimitedLog
from ..ops.metrics import LatencyHistogram, MetricsServer
from ..ops.sdnotify import Notifier
from ..ops.stages import NullClock, StageClock
from ..ops.summary import health_line
from ..ops.watchdog import Heartbeat, Watchdog
from .learning import Learning, adapted_dir, latest_adapted
from .recorder import RecorderSupervisor
from .reload import find_model, public_error, reload_dirs
from .signals import handle_signals

__all__ = ["DRAIN", "Daemon", "NameTaken", "run_daemon"]

DRAIN = 256
"""Per-pouch frames estimated together at most: what had arrived by the wake-up."""

log = logging.getLogger("rt_estimator.daemon")


class Daemon:
    """One estimator process: serves ``config.key`` until :meth:`stop`."""

    stage_clock: StageClock | NullClock = NullClock()
    """Where each rig tick's time goes (a benchmark sets a :class:`StageClock`)."""

    def __init__(
        self,
        config: EstimatorConfig,
        bus: BusOptions,
        notifier: Notifier | None = None,
        *,
        take_over: bool = False,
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
        self.bus_name = bus.name
        self.model_path = Path(config.model)
        self.calibration_path = config.calibration_path()
        self.calibration_error: str | None = None
        self._calibration = self._read_calibration()
        self.calibration_written_ns = 0
        base = load_model(self.model_path)
        served, self.adapted_path = base, None
        if config.adapt.enabled:
            directory = adapted_dir(config.adapt, self.model_path)
            latest = latest_adapted(directory, base)
            if latest is not None:  # a restart goes on from the last adopted readout
                served, self.adapted_path = latest
                log.info("adapt: serving %s, adapted from %s", latest[1].name, base.model_id)
        self.estimator = Estimator(served, config, self._calibration)
        self.started = time.monotonic()
        self.frames_in = 0
        self.estimates_out = 0
        self.late = 0
        self.reloads = 0
        self.last_reload_error: str | None = None
        self._latencies: list[int] = []
        """Capture → publish of each answer since the last Health, ns."""
        self._receive_latencies: list[int] = []
        """Receive → publish, likewise: what ``late`` holds against the budget."""
        self._budget_ns = int(config.latency_budget_ms * 1e6)
        self._rig_publishers: OrderedDict[str, zenoh.Publisher] = OrderedDict()
        """Bounded as the intake's rig table is: a new rig name on every tick declares no
        more than that many publishers."""
        self._heater_sub: zenoh.Subscriber | None = None
        self._estimate_pouches = frozenset(config.estimate_pouches)
        self.heater_refused: Counter = Counter()
        self.take_over = take_over
        self._lock = threading.Lock()
        """Held while a frame is estimated, and while a reload swaps the model."""
        self.learning: Learning | None = None
        """Learning while serving (``run --adapt``), or None."""
        if config.adapt.enabled:
            self.learning = Learning(self.estimator, config.adapt, directory, self._lock, base)
        self._stopping = threading.Event()
        self._reload_asked = threading.Event()
        self._rate_log = RateLimitedLog(log)
        self._publishers: OrderedDict[str, zenoh.Publisher] = OrderedDict()
        self._recorder = self._recorder_for(config)
        # systemd: READY once serving, the watchdog pets only while the frames loop is alive
        self.notifier = notifier or Notifier()
        self.frames_beat = Heartbeat("frames")
        self.rigs_beat = Heartbeat("rigs")
        self.newcomers_beat = Heartbeat("newcomers")
        beats = (self.frames_beat, self.rigs_beat, self.newcomers_beat)
        self.watchdog = Watchdog(self.notifier, beats)
        # As many as the rig frames' ring holds: a start-up stall that ring rides out, so does this.
        self._newcomers = NewcomerTicks(self._no_room, max(16, config.queue // 16))
        self._slack = Slack()
        self.latency_histogram = LatencyHistogram()
        self.receive_latency_histogram = LatencyHistogram()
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
            self.bus_name = bus_name(out)
            # The bus first, so a bad one fails at once; the warm-up (minutes on a cold Numba
            # cache) before anything subscribes, so the first frame is not the slow one.
            self.estimator.warm()
            # Start-up's objects (modules, kernels, the model) out of the cyclic collector's
            # scans: a collection then takes ≤ 0.2 ms, not up to 9 ms (measured, 200 pouches).
            gc.freeze()
            self._claim_name(out)
            health = self._start(out)
            if self.learning is not None:
                self.learning.start()
            with open_session(self.bus.sibling()) as inputs:
                workers = self._subscribe(inputs)
                self.notifier.ready(f"serving {self.config.key} with model {self.model_id}")
                self._announce(out)
                self.watchdog.start()
                self._serve()
                self.notifier.stopping()
                self.watchdog.stop()
            self._finish(workers, health)
        # Joined once their session is closed (their loops end with it): a thread still in
        # Zenoh's receive when the interpreter exits is torn down inside Rust code, an abort.
        for t in self._queries:
            t.join(10)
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
        takeover_q = out.declare_queryable(estimator_key(name, "takeover"), fifo(4))
        health = out.declare_publisher(estimator_key(name, "health"))
        self._queries = _start_threads(
            (self._control_loop, status_q, self._answer_status),
            (self._control_loop, reload_q, self._answer_reload),
            (self._control_loop, takeover_q, self._answer_takeover),
        )
        self._health_thread = _start_threads((self._health_loop, health))[0]
        return health

    def _claim_name(self, out: zenoh.Session) -> None:
        """One estimator per name on a bus: refuse a name that is taken, or take it over."""
        name, key_ = self.config.name, estimator_key(self.config.name)
        deadline = time.monotonic() + 2.0  # a fresh session needs a moment to meet the bus
        while time.monotonic() < deadline and not _connected(out):
            time.sleep(0.05)
        if not _alive(out, key_):
            return
        if not self.take_over:
            raise NameTaken(
                f"an estimator named {name!r} already serves on this bus: choose another "
                "--name, or --take-over to stop it and serve in its place"
            )
        log.warning("taking over %r from the estimator that serves under that name", name)
        for _ in out.get(estimator_key(name, "takeover"), timeout=5.0):
            pass
        deadline = time.monotonic() + 15.0
        while _alive(out, key_):
            if time.monotonic() > deadline:
                raise NameTaken(f"the estimator named {name!r} did not stop within 15 s")
            time.sleep(0.1)

    def _subscribe(self, inputs: zenoh.Session) -> list[threading.Thread]:
        """Inputs, then the liveliness token: whoever sees it knows the subscriptions are in."""
        ring = zenoh.handlers.RingChannel
        c = self.config
        # Heater commands are taken by whichever thread estimates next (and by Health), under
        # the estimator's lock: a command that arrived before a frame is in force for it, which
        # a thread of their own, lagging under load, did not guarantee (replay = offline).
        self._heater_sub = inputs.declare_subscriber("lpm/*/heater", ring(4096))
        jobs: list[tuple] = []
        if c.key:
            jobs.append((self._frames_loop, inputs.declare_subscriber(c.key, ring(c.queue))))
        if c.rig_key:
            # A queued sample pins its receive buffer whatever its size; 1/16 of the queue (256
            # rig frames, 1 s of 2 rigs) rides out stalls that 64 did not (bench_capacity).
            rigs = inputs.declare_subscriber(c.rig_key, ring(self._newcomers.size))
            jobs += [(self._rigs_loop, rigs), (self._newcomers_loop,)]
        self._token = inputs.liveliness().declare_token(estimator_key(c.name))
        workers = _start_threads(*jobs)
        keys = " and ".join(k for k in (c.key, c.rig_key) if k)
        log.info("serving %s with model %s as %r", keys, self.model_id, c.name)
        return workers

    def _announce(self, out: zenoh.Session) -> None:
        """The start-up line (stderr, any log level), and a warning if no one answers."""
        c = self.config
        keys = " and ".join(k for k in (c.key, c.rig_key) if k)
        serves = f'serving {keys} as "{c.name}" with model {self.model_id}'
        if c.recording.dir:
            serves += f", recording {c.recording.key} into {c.recording.dir}"
        if c.metrics:
            serves += f", metrics on http://{c.metrics}/metrics"
        startup.ready("run", out, serves)

    def _serve(self) -> None:
        while not self._stopping.wait(0.2):
            if self._reload_asked.is_set():
                self._reload_asked.clear()
                self.reload(None)

    def _finish(self, workers: list[threading.Thread], health: zenoh.Publisher) -> None:
        """The input session is closed: the frames thread drains its queue, then ends."""
        for t in workers:
            t.join(10)
        if self.learning is not None:
            self.learning.stop()
        self._health_thread.join(10)  # it ends with the stop; the last Health is this one
        if self._recorder is not None:
            self._recorder.stop()
        self._publish_health(health)
        self._keep_calibration()

    # ---- the latency path -------------------------------------------------------------------

    def _frames_loop(self, sub: zenoh.Subscriber) -> None:
        """Per-pouch frames: each wake-up takes what is waiting too, and estimates it as one
        batch (a lone pouch is a batch of one: it waits for nothing)."""
        beat = self.frames_beat
        beat.idle()  # waiting for frames is healthy, however long
        for sample in sub:  # ends when the input session closes and the queue is empty
            beat.busy()
            received = time.time_ns()
            samples = [sample]
            while len(samples) < DRAIN and (more := sub.try_recv()) is not None:
                samples.append(more)
            self._guarded(self._frames, samples, received)
            beat.idle()

    def _rigs_loop(self, sub: zenoh.Subscriber) -> None:
        """Rig frames: a rig's tick is one batch. The ticks of a rig that serves no settled
        pouch yet (one starting, or a flood of new ids) go to the newcomers thread, so that
        reading them never holds up a served rig's tick."""
        beat, waiting, slack = self.rigs_beat, self._newcomers, self._slack
        settled = self.estimator.intake.serves_settled
        beat.idle()
        try:
            for sample in sub:
                beat.busy()
                received, key_expr = time.time_ns(), str(sample.key_expr)
                if not waiting.take(key_expr, sample, received, settled):
                    slack.busy()
                    self._guarded(self._rig, key_expr, sample, received)
                    slack.done()
                beat.idle()
        finally:
            waiting.close()

    def _newcomers_loop(self) -> None:
        """Ticks of rigs that serve no settled pouch yet, in arrival order, each in the slack
        after a served rig's tick (:class:`Slack`)."""
        beat, slack = self.newcomers_beat, self._slack
        beat.idle()
        for key_expr, sample, received in self._newcomers:
            beat.busy()
            slack.wait()
            self._guarded(self._rig, key_expr, sample, received, True)
            beat.idle()

    def _no_room(self, key_expr: str) -> None:
        """A newcomer rig's tick that waited too long: refused unread."""
        why = f"a tick refused unread (no settled pouch yet, {self._newcomers.size} ticks waiting)"
        with self._lock:
            r = self.estimator.intake.refuse("admission_rate", f"{key_expr!r}: {why}")
        self.frames_in += 1
        self._refused(r)

    def _guarded(self, work: Callable, *args) -> None:
        try:
            work(*args)
        except Exception:  # a bug must not take the rig down; it is counted and logged
            log.exception("estimating frames failed")
            self.estimator.intake.count("internal_error")

    def _frames(self, samples: list, received_ns: int) -> None:
        intake = self.estimator.intake
        frames = []
        for sample in samples:
            f = intake.decode_frame(str(sample.key_expr), sample.payload.to_bytes())
            if isinstance(f, Rejected):
                self._refused(f)
            else:
                frames.append(f)
        self.frames_in += len(samples)
        if not frames:
            return
        with self._lock:
            self._take_heater_commands()
            batches = self.estimator.process_frames(frames, time.time_ns())
        for stepped in batches:
            for r in stepped.batch.first_refusals():
                self._refused(r)
            self._publish_estimates(self.estimator.estimates(stepped), received_ns)

    def _rig(
        self, key_expr: str, sample: zenoh.Sample, received_ns: int, newcomer: bool = False
    ) -> None:
        began = time.thread_time()
        try:
            self._serve_rig(key_expr, sample, received_ns, newcomer)
        finally:  # what the tick cost, from a rig's CPU share while it serves no settled pouch
            with self._lock:
                self.estimator.intake.charge_rig(key_expr, time.thread_time() - began)

    def _serve_rig(
        self, key_expr: str, sample: zenoh.Sample, received_ns: int, newcomer: bool = False
    ) -> None:
        est = self.estimator
        clock = NullClock() if newcomer else self.stage_clock
        clock.start()
        payload = rows = None
        if newcomer:  # its first rows scanned outside the lock (and the GIL): served rigs go on
            with self._lock:
                now = time.time_ns()
                shed = est.intake.sheds(key_expr, now)
                limit = None if shed else est.intake.rows_to_read(key_expr, now)
            if shed:
                self.frames_in += 1
                self._refused(shed)
                return
            payload = sample.payload.to_bytes()
            rows = None if limit is None else rig_rows(payload, limit)
            self._slack.wait()  # a served tick came in meanwhile: it goes first
        with self._lock:
            self._take_heater_commands()
            now = time.time_ns()
            batch = est.intake.judge_rig(key_expr, payload or sample.payload.to_bytes(), now, rows)
            clock.lap()
            st = None if isinstance(batch, Rejected) else est.step(batch)
        if st is None:
            self.frames_in += 1
            self._refused(batch)
            return
        clock.lap()
        self.frames_in += len(batch.pouches) + batch.left_out
        for r in batch.first_refusals():  # one of each reason: the log is rate-limited anyway
            self._refused(r)
        rig = parse_rig_key(key_expr)[0]
        small = len(batch.pouches) + batch.left_out <= self.config.small_rig_pouches
        msg = est.rig_estimate(rig, st, markers=small)
        pub = self._rig_publisher(rig)
        wanted = []
        if small or self._estimate_pouches:
            wanted = est.estimates(st)
            if not small:
                wanted = [e for e in wanted if e.pouch in self._estimate_pouches]
        clock.lap()
        # Everything encoded first, then the puts back to back: a put wakes Zenoh's transmit
        # thread, which must not then wait for this thread's CPU (2 cores), and a put right
        # after another costs a fraction of the first (BENCHMARKS.md, the latency breakdown).
        msg.publish_ns = now = time.time_ns()
        out = [(pub, encode(msg))]
        for e in wanted:
            e.publish_ns = now
            out.append((self._publisher(e.pouch), encode(e)))
        clock.lap()
        for p, payload in out:
            p.put(payload)
        clock.done(msg.seq, msg.t_ns)
        self._count_latency(now - msg.t_ns, now - received_ns, len(st))

    def _rig_publisher(self, rig: str) -> zenoh.Publisher:
        pubs = self._rig_publishers
        pub = pubs.get(rig)
        if pub is None:
            while len(pubs) >= self.estimator.intake.options.max_rigs:
                with contextlib.suppress(zenoh.ZError):
                    pubs.popitem(last=False)[1].undeclare()
            pub = pubs[rig] = self._out.declare_publisher(rig_key(rig, "estimate"))
        else:
            pubs.move_to_end(rig)
        return pub

    def _publisher(self, pouch: str) -> zenoh.Publisher:
        """The pouch's estimate publisher: one per pouch served, the least recently used
        undeclared beyond ``max_pouches`` (a flood of ids once kept one for every id)."""
        pubs = self._publishers
        pub = pubs.get(pouch)
        if pub is None:
            while len(pubs) >= self.config.max_pouches:
                with contextlib.suppress(zenoh.ZError):
                    pubs.popitem(last=False)[1].undeclare()
            pub = pubs[pouch] = self._out.declare_publisher(key(pouch, "estimate"))
        else:
            with contextlib.suppress(KeyError):  # the other frames thread may just drop it
                pubs.move_to_end(pouch)
        return pub

    def _publish_estimates(self, estimates: list[Estimate], received_ns: int) -> None:
        for out in estimates:
            pub = self._publisher(out.pouch)
            out.publish_ns = now = time.time_ns()
            pub.put(encode(out))
            self._count_latency(now - out.t_ns, now - received_ns, 1)

    def _count_latency(self, capture_ns: int, receive_ns: int, estimates: int) -> None:
        """One answer's two latencies: capture → publish (the rig and us), receive → publish
        (us: what ``late`` holds against the budget)."""
        self.estimates_out += estimates
        self._latencies.append(capture_ns)
        self._receive_latencies.append(receive_ns)
        if receive_ns > self._budget_ns:
            self.late += estimates

    def _refused(self, r: Rejected) -> None:
        self._rate_log.warning(r.reason, f"rejected frame ({r.reason}): {r.detail}")

    # ---- the other threads ------------------------------------------------------------------

    def _take_heater_commands(self) -> None:
        """Heater commands waiting, into the heater track (the lock held): the pouch is the
        key's, and must be served."""
        sub = self._heater_sub
        if sub is None:
            return
        track, allow = self.estimator.heater, frozenset(self.config.pouches)
        try:
            while (sample := sub.try_recv()) is not None:
                key_expr = str(sample.key_expr)
                try:
                    cmd = decode(HeaterCommand, sample.payload.to_bytes())
                except MessageError as exc:
                    self._heater_refused("malformed", str(exc))
                    continue
                if parse_key(key_expr) != (cmd.pouch, "heater"):
                    self._heater_refused("bad_key", f"command for {cmd.pouch!r} on {key_expr!r}")
                    continue
                if allow and cmd.pouch not in allow:
                    self._heater_refused("unknown_pouch", f"{cmd.pouch!r} is not served here")
                    continue
                track.add(cmd.pouch, cmd.t_ns, cmd.level, heartbeat=cmd.reason == "heartbeat")
        except zenoh.ZError:  # the input session closed
            self._heater_sub = None

    def _heater_refused(self, reason: str, detail: str) -> None:
        self.heater_refused[reason] += 1
        self._rate_log.warning(f"heater-{reason}", f"refused heater command ({reason}): {detail}")

    def _control_loop(self, queryable: zenoh.Queryable, answer: Callable) -> None:
        for query in queryable:
            with query:  # finalised when the block ends: the asker's get() returns at once
                try:
                    query.reply(query.key_expr, answer(query))
                except Exception:
                    log.exception("answering %s failed", query.key_expr)

    def _answer_status(self, _query: zenoh.Query) -> bytes:
        return encode(self.status())

    def _answer_takeover(self, _query: zenoh.Query) -> bytes:
        log.warning("another estimator takes over the name %r: stopping", self.config.name)
        self.stop()
        return msgspec.json.encode({"ok": True, "stopping": self.config.name})

    def _answer_reload(self, query: zenoh.Query) -> bytes:
        """A reload asked on the bus: a model id or file name from the reload directories.

        Never a path: whoever can reach the bus must not choose what this process reads,
        nor learn from the answer which files exist elsewhere. Zenoh queries carry no
        authenticated identity (``source_info`` is what the asker claims, and absent by
        default), so ``by`` is null: who may ask is the routers' access control's job.
        """
        asked = query.payload.to_bytes().decode(errors="replace").strip() if query.payload else ""
        found = find_model(asked, reload_dirs(self.config)) if asked else Path(self.config.model)
        error = found if isinstance(found, str) else self.reload(found)
        if isinstance(found, str):
            self.last_reload_error = error
            log.warning("reload refused: %s", error)
        return msgspec.json.encode({"ok": error is None, "model_id": self.model_id,
                                    "file": self.model_path.name, "by": None,
                                    "error": error})  # fmt: skip

    def _health_loop(self, pub: zenoh.Publisher) -> None:
        period = self.config.health_period_s
        next_t = time.monotonic() + period
        while not self._stopping.wait(max(0.0, next_t - time.monotonic())):
            next_t += period
            if self._recorder is not None:
                self._recorder.poll()
            with self._lock:  # commands heard while no frames come are counted too
                self._take_heater_commands()
            self._publish_health(pub)

    # ---- the calibration file ---------------------------------------------------------------

    def _read_calibration(self) -> RigCalibration | None:
        """The rig's calibration file, or None (missing, unusable: every pouch is learnt)."""
        path = self.calibration_path
        if path is None:
            return None
        if not path.exists():
            log.info("no calibration file at %s: learning every pouch (it is kept there)", path)
            return None
        try:
            cal = load_calibration(path, self.config.name)
        except CalibrationError as exc:
            self.calibration_error = str(exc)
            log.warning("%s: learning every pouch afresh (the file is kept as %s.rejected)", exc,
                        path.name)  # fmt: skip
            return None
        log.info("calibration of %d pouches from %s", len(cal.pouches), path)
        return cal

    def _keep_calibration(self) -> None:
        """Write what was learnt into the calibration file when it changed (health thread, and
        at the stop): the file's other pouches are kept; a file that could not be read at
        start is kept aside as ``<name>.rejected`` first."""
        path, intake = self.calibration_path, self.estimator.intake
        with self._lock:
            notices = _drain(intake.notices)
            learnt = intake.learnt() if path is not None and intake.dirty else None
        for what, pouch, detail in notices:
            level = logging.INFO if what in ("decided", "rest") else logging.WARNING
            log.log(level, "%s: %s", pouch, detail)
        if learnt is None:
            return
        base = self._calibration
        pouches = {**(base.pouches if base else {}), **learnt}
        if not pouches:
            return
        cal = RigCalibration(name=self.config.name, written_by="run", pouches=pouches)
        try:
            if self.calibration_error and path.exists() and base is None:
                path.replace(path.with_name(path.name + ".rejected"))
            save_calibration(path, cal)
        except OSError as exc:
            self.calibration_error = f"{path}: cannot write: {exc.strerror}"
            self._rate_log.warning("calibration-write", self.calibration_error)
            return
        self._calibration = cal
        self.calibration_error = None
        self.calibration_written_ns = time.time_ns()

    def calibration_state(self) -> CalibrationState:
        intake = self.estimator.intake
        return CalibrationState(
            file=self.calibration_path.name if self.calibration_path else None,
            pouches=len(self._calibration.pouches) if self._calibration else 0,
            error=self.calibration_error, written_ns=self.calibration_written_ns,
            pending=intake.pending_pouches(), sources=dict(intake.sources()),
        )  # fmt: skip

    def _publish_health(self, pub: zenoh.Publisher) -> None:
        self._keep_calibration()
        self.last_health = health = self.health()
        with contextlib.suppress(zenoh.ZError):  # the session may be closing
            pub.put(encode(health))
        if not self.watchdog.stalled:
            self.notifier.status(health_line(health))

    # ---- reports ----------------------------------------------------------------------------

    def health(self) -> Health:
        lat, self._latencies = self._latencies, []
        rec_lat, self._receive_latencies = self._receive_latencies, []
        self.latency_histogram.add(lat)
        self.receive_latency_histogram.add(rec_lat)
        counts = self.estimator.intake.counts
        rec: RecorderStatus | None = self._recorder.status if self._recorder else None
        stream = self.estimator._stream  # its running check of the served precision
        check = stream.check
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
            heater_refused={r: n for r, n in self.heater_refused.items() if n},
            heater_evicted=self.estimator.heater.evicted,
            evicted=counts["evicted"],
            expired=counts["expired"],
            missing=counts["missing"],
            late=self.late,
            latency=_latency(lat),
            receive_latency=_latency(rec_lat),
            calibration={
                **{k: counts[k] for k in _CALIBRATION_COUNTS if counts[k]},
                "pending": len(self.estimator.intake.pending_pouches()),
            },
            recording=rec,
            precision=stream.precision,
            precision_checks=check.checks if check else 0,
            precision_worst_mm=check.worst_mm if check else 0.0,
            precision_fallbacks=check.fallbacks if check else 0,
            adapt=self.learning.state() if self.learning is not None else None,
        )

    def status(self) -> Status:
        counts = self.estimator.intake.counts
        last = self.last_health
        model = self.estimator.model
        return Status(
            name=self.config.name,
            version=__version__,
            t_ns=time.time_ns(),
            uptime_s=self.uptime,
            key=self.config.key,
            model_id=model.model_id,
            model_path=self.model_path.name,
            variant=model.spec.variant,
            horizons=list(model.horizons),
            pouches=self.estimator.pouches,
            frames_in=self.frames_in,
            estimates_out=self.estimates_out,
            rejected={r: counts[r] for r in REJECTIONS if counts[r]},
            reloads=self.reloads,
            last_reload_error=self.last_reload_error,
            calibration=self.calibration_state(),
            late=self.late,
            latency=last.latency if last else Latency(),
            receive_latency=last.receive_latency if last else Latency(),
            bus=self.bus_name,
            adapt=self.learning.state() if self.learning is not None else None,
        )

    # ---- hot reload -------------------------------------------------------------------------

    def reload(self, path: Path | None) -> str | None:
        """Serve the model at ``path`` (default: the configured ``model`` file); None or the error.

        Loading and warming happen on the calling thread, off the latency path; the
        frames thread is held only for the swap. A file that does not load is
        refused and the current model keeps serving. systemd hears RELOADING, then READY.
        """
        self.notifier.reloading()
        error = self._reload(path)
        self.notifier.ready(f"reload refused: {error}" if error else f"serving {self.model_id}")
        return error

    def _reload(self, path: Path | None) -> str | None:
        path = path or Path(self.config.model)
        try:
            model = load_model(path)
            stream = self.estimator.prepare(model)
        except (ModelError, OSError, ValueError) as exc:
            self.last_reload_error = public_error(exc, path)  # answered on the bus
            log.error("reload refused, still serving %s: %s", self.model_id, exc)
            return self.last_reload_error
        except Exception as exc:  # out of memory, or a bug: refused and said, never unanswered
            self.last_reload_error = public_error(exc, path)
            log.exception("reload refused, still serving %s", self.model_id)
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
                                  foxglove=rec.foxglove,
                                  metadata=meta)  # fmt: skip

    def _serve_metrics(self) -> MetricsServer | None:
        """The Prometheus endpoint (``metrics = "127.0.0.1:PORT"``), or None."""
        if not self.config.metrics:
            return None
        from .metrics import DaemonCollector

        return MetricsServer(self.config.metrics, DaemonCollector(self))


_CALIBRATION_COUNTS = ("decided", "contradicted", "rest_low", "rest_recalibrated", "unfit")


def _drain(q) -> list:
    out = []
    while q:
        out.append(q.popleft())
    return out


class Slack:
    """The time just after the rigs thread serves a tick, given to the newcomers thread: a
    flood's tick read then is done before the next served one comes in (a rig ticks every
    8.3 ms, and is served in about 1). Read while a served tick comes in, the two share the
    cores and the interpreter: bench_flood measured the served p99 ≈ 2× the quiet one's."""

    def __init__(self, window_s: float = 0.003, lately_s: float = 0.05, most_s: float = 0.01):
        self.window_s, self.lately_s, self.most_s = window_s, lately_s, most_s
        self._ready = threading.Condition()
        self._busy = False
        self._done = 0
        self._at = -math.inf

    def busy(self) -> None:
        """The rigs thread serves a tick."""
        with self._ready:
            self._busy = True

    def done(self) -> None:
        """It served it."""
        with self._ready:
            self._busy, self._at = False, time.monotonic()
            self._done += 1
            self._ready.notify_all()

    def wait(self) -> None:
        """Return in the slack: at once within ``window_s`` of a served tick's end, or when
        none was served for ``lately_s``; else when the next is served (``most_s`` at most)."""
        with self._ready:
            if not self._busy:
                since = time.monotonic() - self._at
                if since < self.window_s or since > self.lately_s:
                    return
            done = self._done
            self._ready.wait_for(lambda: self._done != done, self.most_s)


class NewcomerTicks:
    """Rig ticks waiting for the newcomers thread, oldest first, at most ``size`` of them
    (past that the oldest is refused, ``admission_rate``). A rig with a tick waiting here
    has its next ones queued behind it, settled or not: a rig's ticks are served in order."""

    def __init__(self, refuse: Callable[[str], None], size: int) -> None:
        self.size = size
        self._refuse = refuse
        self._ticks: deque[tuple[str, zenoh.Sample, int]] = deque()
        self._waiting: Counter[str] = Counter()
        self._ready = threading.Condition()
        self._closed = False

    def take(
        self, key_expr: str, sample: zenoh.Sample, received_ns: int,
        settled: Callable[[str], bool],
    ) -> bool:  # fmt: skip
        """Queue the tick unless its rig serves a settled pouch and has none waiting here:
        False, the caller serves it."""
        oldest = None
        with self._ready:
            if not self._waiting[key_expr] and settled(key_expr):
                return False
            if len(self._ticks) >= self.size:
                oldest = self._ticks.popleft()[0]
                self._forget(oldest)
            self._ticks.append((key_expr, sample, received_ns))
            self._waiting[key_expr] += 1
            self._ready.notify()
        if oldest is not None:
            self._refuse(oldest)
        return True

    def close(self) -> None:
        """No more ticks: the iterator ends once those waiting are taken."""
        with self._ready:
            self._closed = True
            self._ready.notify_all()

    def __iter__(self):
        while True:
            with self._ready:
                while not self._ticks and not self._closed:
                    self._ready.wait()
                if not self._ticks:
                    return
                tick = self._ticks.popleft()
            yield tick
            with self._ready:  # served: the rig's next tick may be the rigs thread's again
                self._forget(tick[0])

    def _forget(self, key_expr: str) -> None:
        self._waiting[key_expr] -= 1
        if not self._waiting[key_expr]:
            del self._waiting[key_expr]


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


def run_daemon(config: EstimatorConfig, bus: BusOptions, *, take_over: bool = False) -> int:
    """Entry point of ``rt-estimator run``: under systemd, it speaks to systemd."""
    return Daemon(config, bus, Notifier.from_env(), take_over=take_over).run()


class NameTaken(ValueError):
    """Another estimator serves under this name (``rt-estimator run`` says so, exit 2)."""


def _connected(session: zenoh.Session) -> bool:
    info = session.info
    return bool(list(info.peers_zid()) or list(info.routers_zid()))


def _alive(session: zenoh.Session, token: str) -> bool:
    return any(r.ok is not None for r in session.liveliness().get(token, timeout=1.0))
