"""The capture bridge: any :class:`~.scene.CaptureSource` → rig frames and per-pouch frames.

Data flows one way: source (packets → scene frames) → :class:`RigMapper` (rig file →
the pouches' markers in the paper's order, in mm, Z up) → :class:`Sequencer` (frame
numbers → tick sequence numbers) → JSON → Zenoh. :class:`Bridge` holds the middle and
does no I/O, so it is tested frame by frame; :func:`run_bridge` is the process around it.

What it publishes, stamped with the tick's capture time:

- ``lpm/rig/<rig>/markers``: a :class:`~rt_estimator.messages.RigFrame` per tick,
- ``lpm/<pouch>/markers``: a :class:`~rt_estimator.messages.MarkerFrame` per pouch and tick,

``seq`` is the tick's number: consecutive capture frames differ by one, so a frame lost
on the network is a hole in every pouch's sequence (the estimator counts it), and a
restarted source continues after a jump as long as the time it was away. A pouch that
is not in a tick (its asset is not streamed, or none of its markers were seen) is left
out of it; a marker not seen is ``null``.

What it counts (never fatal): packets the source could not use, by reason; frames
dropped as ``duplicate`` or ``out_of_order``; missing frames (holes in the frame
numbers); source restarts; model changes; markers published as null by reason
(``occluded``: not seen; ``mislabelled``: far from the rest of its pouch, i.e. Motive
gave the label to another marker; ``invalid``: not finite, or beyond ±1e6 mm);
``unknown`` markers (seen, but Motive could not attribute them to any asset, and no
pouch names them). A BridgeStatus goes out every second on ``lpm/@bridge/<name>/status``,
and a liveliness token ``lpm/@bridge/<name>`` is declared while the bridge runs.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import msgspec
import numpy as np
import zenoh

from ..bus.keys import bridge_key, key, rig_key
from ..bus.messages import BridgeStatus, Latency
from ..bus.session import BusOptions, open_session
from ..ops import startup
from ..ops.logs import RateLimitedLog
from ..ops.sdnotify import Notifier
from ..ops.watchdog import Heartbeat, Watchdog
from . import kernels
from .rigfile import PouchSpec, RigConfig
from .scene import OCCLUDED, UNLABELED, CaptureSource, SceneFrame, SceneModel, SetLayout

__all__ = [
    "Bridge",
    "BridgeOutput",
    "RigMapper",
    "Sequencer",
    "run_bridge",
]

log = logging.getLogger("rt_estimator.rig.bridge")

STATUS_PERIOD_S = 1.0
POLL_S = 0.1
"""The longest the loop waits for a packet: stop, status and keep-alives are never later."""
ROUND = 4
"""Decimals of a published mm coordinate (:mod:`.kernels`): 0.1 µm, far below the capture's
noise, and half the JSON of a float32 printed in full."""


# ---- mapping -----------------------------------------------------------------------------------


class RigMapper:
    """Rig file + scene model + frame layout → where each pouch's five markers are.

    Compiled once per (layout, model) into a row (or an id) per marker slot, and reused
    while both stay the same: a frame then costs one kernel call (:func:`.kernels.finish`).
    ``map`` returns (P, 5, 3) float64 mm, NaN where a marker is not published.
    """

    def __init__(self, rig: RigConfig) -> None:
        self.rig = rig
        self.specs = rig.pouch
        self.n = len(rig.pouch)
        self._r = rig.transform()
        self._spread2 = rig.max_spread_mm**2
        self._keep_solved = rig.occluded == "solved"
        self._layout: SetLayout | None = None
        self._model_version = -1
        self.unresolved: dict[str, str] = {}
        self.stale_model = False
        """The frames and the model disagree (a marker set's size): ask the source again."""
        self._rows = np.full(5 * self.n, -1, np.int64)
        """Per marker slot, its row in the frame's points (−1: identified, or not mapped)."""
        self._id_slots = np.zeros(0, np.intp)
        self._id_want = np.zeros(0, np.int64)
        self._id_sorted = np.zeros(0, np.int64)
        self.id_seen = np.zeros(0, bool)
        """Per wanted id (as ``_id_want``): has a frame carried it since the last compile?"""
        self.compiles = 0
        self._raw = np.full((self.n * 5, 3), np.nan)
        self._resolved = np.zeros(self.n, bool)
        self._counts = np.zeros(3, np.int64)
        self.pos = np.empty((self.n, 5, 3))
        self.unseen = np.zeros((self.n, 5), bool)
        self.present = np.zeros(self.n, bool)
        kernels.warm()

    @property
    def resolved(self) -> int:
        return self.n - len(self.unresolved)

    def compile(self, layout: SetLayout, model: SceneModel | None, model_version: int) -> None:
        self._layout, self._model_version = layout, model_version
        index = {name: i for i, name in enumerate(layout.names)}
        set_slots: list[int] = []
        set_rows: list[int] = []
        id_slots: list[int] = []
        id_want: list[int] = []
        self.unresolved = {}
        self.stale_model = False
        for p, spec in enumerate(self.specs):
            try:
                if spec.marker_set is not None:
                    rows = self._set_markers(spec, index, layout, model)
                    set_slots += range(5 * p, 5 * p + 5)
                    set_rows += rows
                else:
                    ids = self._ids(spec, model)  # first: it may raise
                    id_slots += range(5 * p, 5 * p + 5)
                    id_want += ids
            except LookupError as exc:
                self.unresolved[spec.id] = str(exc.args[0])
        self._rows = np.full(5 * self.n, -1, np.int64)
        self._rows[set_slots] = set_rows
        self._id_slots = np.array(id_slots, np.intp)
        self._id_want = np.array(id_want, np.int64)
        self._id_sorted = np.unique(self._id_want)
        self.id_seen = np.zeros(len(id_want), bool)
        self.compiles += 1
        self._resolved = np.array([p.id not in self.unresolved for p in self.specs], bool)

    def _set_markers(
        self, spec: PouchSpec, index: dict[str, int], layout: SetLayout, model: SceneModel | None
    ) -> list[int]:
        name = spec.marker_set
        assert name is not None
        i = index.get(name)
        if i is None:
            raise LookupError(f"marker set {name!r} is not in the stream")
        start, count = layout.starts[i], layout.counts[i]
        names = model.marker_sets.get(name) if model is not None else None
        if names is not None and len(names) != count:
            self.stale_model = True
        rows = []
        for ref in spec.markers:
            if isinstance(ref, str):
                if names is None or ref not in names:
                    self.stale_model = model is not None  # perhaps a model older than the frames
                    if names is None:
                        raise LookupError(f"marker set {name!r}: no model yet to find {ref!r} in")
                    raise LookupError(f"marker set {name!r} has no marker {ref!r}")
                j = names.index(ref)
            else:
                j = ref
            if j >= count:
                raise LookupError(f"marker set {name!r} has no marker at position {j}: it has "
                                  f"{count} markers, positions 0-{count - 1}")  # fmt: skip
            rows.append(start + j)
        return rows

    def _ids(self, spec: PouchSpec, model: SceneModel | None) -> list[int]:
        if spec.labeled is not None:
            return list(spec.labeled)
        if spec.rigid_body is not None:
            rb = model.rigid_bodies.get(spec.rigid_body) if model is not None else None
            if rb is None:
                self.stale_model = model is not None
                raise LookupError(f"rigid body {spec.rigid_body!r} is not in the model")
            rb_id, names, n = rb.id, rb.marker_names, rb.n_markers
        else:
            rb_id = spec.rigid_body_id
            assert rb_id is not None
            known = [r for r in (model.rigid_bodies.values() if model else ()) if r.id == rb_id]
            names, n = (known[0].marker_names, known[0].n_markers) if known else ((), None)
        out = []
        for ref in spec.markers:
            if isinstance(ref, str):
                if ref not in names:
                    raise LookupError(f"rigid body {rb_id} has no marker {ref!r}")
                j = names.index(ref)
            else:
                j = ref
                if n is not None and j >= n:
                    raise LookupError(f"rigid body {rb_id} has no marker at position {j}: it has "
                                      f"{n} markers, positions 0-{n - 1}")  # fmt: skip
            # Motive's labelled-marker id of a body's member: body id (hi), member from 1 (lo)
            out.append(_int32((rb_id << 16) | (j + 1)))
        return out

    def unseen_ids(self) -> list[str]:
        """One text per identified marker no frame has carried since the last compile."""
        out = []
        for slot, want in zip(self._id_slots[~self.id_seen], self._id_want[~self.id_seen],
                              strict=True):  # fmt: skip
            spec = self.specs[slot // 5]
            if spec.labeled is not None:
                what = f"labelled id {want} (its paper marker {slot % 5})"
            else:
                body = spec.rigid_body or spec.rigid_body_id
                ref = spec.markers[slot % 5]
                what = f"rigid body {body!r}'s marker {ref!r} (labelled id {want})"
            out.append(f"pouch {spec.id!r}: {what}")
        return out

    def map(
        self, frame: SceneFrame, model: SceneModel | None, model_version: int, counts: Counter[str]
    ) -> np.ndarray:
        """The pouches' markers (P, 5, 3) mm, NaN where not published; sets ``unseen``,
        ``present``, and adds to ``counts``."""
        if frame.layout is not self._layout or model_version != self._model_version:
            self.compile(frame.layout, model, model_version)
        raw = self._raw
        if self._id_slots.size:
            raw.fill(np.nan)
        if frame.ids.size:
            self._identified(frame, raw, counts)
        c = self._counts
        points = frame.points if frame.points.size else _NO_POINTS
        kernels.finish(
            points,
            self._rows,
            raw,
            self._r,
            self._resolved,
            self._spread2,
            self.pos,
            self.unseen,
            self.present,
            c,
        )
        if c.any():
            for what, k in _COUNTS:
                if c[k]:
                    counts[what] += int(c[k])
        return self.pos

    def _identified(self, frame: SceneFrame, out: np.ndarray, counts: Counter[str]) -> None:
        ids = frame.ids
        n_unknown = kernels.count_unknown(ids, frame.id_flags, self._id_sorted, UNLABELED)
        if n_unknown:
            counts["unknown"] += n_unknown
        if not self._id_sorted.size:
            return
        order = np.argsort(ids, kind="stable")
        sorted_ids = ids[order]
        if sorted_ids.size > 1:
            dup = np.count_nonzero(sorted_ids[1:] == sorted_ids[:-1])
            if dup:
                counts["duplicate_id"] += int(dup)
        at = np.minimum(np.searchsorted(sorted_ids, self._id_want), sorted_ids.size - 1)
        hit = sorted_ids[at] == self._id_want
        self.id_seen |= hit
        rows = order[at[hit]]
        slots = self._id_slots[hit]
        if not self._keep_solved:
            seen = frame.id_flags[rows] & OCCLUDED == 0
            rows, slots = rows[seen], slots[seen]
        out[slots] = frame.id_points[rows]


_NO_POINTS = np.full((1, 3), np.nan, np.float32)
_COUNTS = (
    ("occluded", kernels.OCCLUDED),
    ("invalid", kernels.INVALID),
    ("mislabelled", kernels.MISLABELLED),
)


def _int32(v: int) -> int:
    v &= 0xFFFFFFFF
    return v - (1 << 32) if v >= 1 << 31 else v


# ---- sequencing --------------------------------------------------------------------------------


STRAGGLER_NS = 250_000_000
"""A frame older than the last one is a straggler if it comes this soon after it; later, or
from further back, the source has restarted. (UDP is not reordered by a quarter second.)"""


class Sequencer:
    """Source frame numbers → the rig's tick sequence, with duplicates and stragglers dropped.

    A frame number one past the last is the next tick; a few more is a hole (frames
    lost); the same again is a ``duplicate``; up to ``back_frames`` back, within 0.25 s,
    is ``out_of_order``. Further back, later, after a reconnection (a new ``epoch``), or
    further ahead than the time elapsed explains, the source restarted (Motive restarted,
    a take looped): the sequence goes on, ahead by the ticks the time away is worth, so
    the estimator sees the gap as one.
    """

    def __init__(self, rate_hz: float = 120.0, back_frames: int = 120) -> None:
        self.rate_hz = rate_hz
        self.back_frames = back_frames
        self.missing = 0
        self.restarts = 0
        self._number: int | None = None
        self._seq = -1
        self._t_ns = 0
        self._epoch = 0

    def next(self, number: int, t_ns: int, epoch: int = 0) -> int | str:
        """The tick's seq, or the reason to drop the frame. A new ``epoch`` is a restart."""
        if self._number is None:
            self._epoch = epoch
            return self._take(number, t_ns, self._seq + 1)
        step = number - self._number
        elapsed = max(0, t_ns - self._t_ns)
        ticks = elapsed * self.rate_hz / 1e9
        plausible = 0 < step <= 2 * ticks + self.back_frames
        if epoch == self._epoch:
            if step == 0:
                return "duplicate"
            if -self.back_frames <= step < 0 and elapsed < STRAGGLER_NS:
                return "out_of_order"  # a straggler; a restart comes later, or further back
        self._epoch = epoch
        if not plausible:
            self.restarts += 1
            return self._take(number, t_ns, self._seq + max(1, round(ticks)))
        if step > 1:
            self.missing += step - 1
        elif elapsed:  # follow the real rate (Motive may run at 100, 180, 240 Hz …)
            self.rate_hz += 0.01 * (1e9 / elapsed - self.rate_hz) if elapsed < 1e8 else 0.0
        return self._take(number, t_ns, self._seq + step)

    def _take(self, number: int, t_ns: int, seq: int) -> int:
        self._number, self._t_ns, self._seq = number, t_ns, seq
        return seq


# ---- the bridge --------------------------------------------------------------------------------


@dataclass
class BridgeOutput:
    """What one tick publishes."""

    seq: int
    t_ns: int
    rig: bytes | None
    pouches: list[tuple[str, bytes]]


@dataclass
class _Window:
    """Latencies (ns) over one status period."""

    values: list[int] = field(default_factory=list)

    def add(self, v: int) -> None:
        if len(self.values) < 100_000:
            self.values.append(v)

    def take(self) -> Latency:
        a = np.asarray(self.values, np.float64) / 1e3
        self.values = []
        if not a.size:
            return Latency()
        p50, p90, p99 = (float(v) for v in np.percentile(a, [50, 90, 99]))
        return Latency(n=int(a.size), p50_us=p50, p90_us=p90, p99_us=p99, max_us=float(a.max()))


class Bridge:
    """Scene frames in, payloads out; counts everything; does no I/O."""

    def __init__(self, rig: RigConfig) -> None:
        self.rig = rig
        self.mapper = RigMapper(rig)
        self.sequencer = Sequencer()
        self.ids = [p.id for p in rig.pouch]
        self.dropped: Counter[str] = Counter()
        self.markers: Counter[str] = Counter()
        self.stamps: Counter[str] = Counter()
        self.frames_in = 0
        self.frames_out = 0
        self.pouch_frames_out = 0
        self.model_changes = 0
        self._model_version = 0
        self.warnings: list[str] = []
        """What the stream shows the rig file got wrong, for the caller to say (and clear)."""
        self._window: tuple[int, int] | None = None
        """(mapper compile, first capture time) of the frames the unseen ids are judged on."""
        self._warned: set[str] = set()
        self._want_rig = rig.publish in ("rig", "both")
        self._want_pouches = rig.publish in ("pouches", "both")
        # The JSON around the markers, made once: only numbers change from tick to tick.
        self._rig_head = b'{"rig":' + msgspec.json.encode(rig.rig)
        self._pouch_heads = [b'{"pouch":' + msgspec.json.encode(i) for i in self.ids]
        heads = [b'{"pouch":' + msgspec.json.encode(i) + b',"markers":' for i in self.ids]
        self._heads = np.frombuffer(b"".join(heads), np.uint8)
        self._head_at = np.cumsum([0] + [len(h) for h in heads])
        self._buf = np.empty(kernels.json_capacity(self._heads, len(self.ids)), np.uint8)
        self._spans = np.zeros((len(self.ids), 2), np.int64)

    def handle(
        self, frame: SceneFrame, model: SceneModel | None = None, model_version: int = 0
    ) -> BridgeOutput | None:
        self.frames_in += 1
        if model_version != self._model_version:
            self._model_version = model_version
            self.model_changes += 1
        seq = self.sequencer.next(frame.number, frame.t_ns, frame.epoch)
        if isinstance(seq, str):
            self.dropped[seq] += 1
            return None
        self.stamps[frame.stamp] += 1
        m = self.mapper
        m.map(frame, model, model_version, self.markers)
        self._lint(frame.t_ns)
        n = kernels.write_markers(
            m.pos, m.unseen, m.present, self._heads, self._head_at, self._buf, self._spans
        )
        body = self._buf[:n].tobytes()
        stamp = b',"seq":%d,"t_ns":%d,' % (seq, frame.t_ns)
        out = BridgeOutput(seq, frame.t_ns, None, [])
        if self._want_rig:
            out.rig = b"".join((self._rig_head, stamp, b'"pouches":', body, b"}"))
        if self._want_pouches:
            spans, heads = self._spans.tolist(), self._pouch_heads
            out.pouches = [
                (self.ids[p], b"".join((heads[p], stamp, b'"markers":', body[a:b], b"}")))
                for p, (a, b) in enumerate(spans)
                if b
            ]
            self.pouch_frames_out += len(out.pouches)
        self.frames_out += 1
        return out

    def _lint(self, t_ns: int) -> None:
        """After :data:`UNSEEN_S` of frames, say each identified marker none of them carried."""
        m = self.mapper
        if self._window is None or self._window[0] != m.compiles:
            self._window = (m.compiles, t_ns)
        elif t_ns - self._window[1] >= UNSEEN_S * 1e9:
            self._window = (m.compiles, 1 << 62)  # judged: not again until the next compile
            for what in m.unseen_ids():
                if what not in self._warned:
                    self._warned.add(what)
                    self.warnings.append(
                        f"{what} not seen in {UNSEEN_S:g} s of frames: a typo in the rig file, "
                        "or Motive does not stream it (is it labelled, and are labelled markers "
                        "streamed?)"
                    )


UNSEEN_S = 5.0
"""Frames for this long without an identified marker the rig file names: said once."""


# ---- the process -------------------------------------------------------------------------------


def run_bridge(
    source: CaptureSource,
    rig: RigConfig,
    bus: BusOptions | None = None,
    *,
    name: str = "natnet",
    stop: threading.Event | None = None,
    status_period_s: float = STATUS_PERIOD_S,
    notifier: Notifier | None = None,
) -> BridgeStatus:
    """Bridge ``source`` onto the bus until ``stop`` is set; returns the final status.

    One thread does it all, packet to put, so nothing queues between them; the source's
    poll wakes at least every :data:`POLL_S` for stop, status and its own housekeeping.
    Under systemd (``Type=notify``) it says READY once the source is open and pets the
    watchdog while that loop turns.
    """
    bridge_key(name)  # a bad name is an error before anything opens
    stop = stop or threading.Event()
    bridge = Bridge(rig)
    started = time.monotonic()
    lat, server_lat = _Window(), _Window()
    rate_log = RateLimitedLog(log)
    notifier = notifier or Notifier()
    beat = Heartbeat("capture")
    watchdog = Watchdog(notifier, (beat,))

    def status() -> BridgeStatus:
        dropped = Counter(source.dropped) + bridge.dropped
        return BridgeStatus(
            name=name,
            source=source.kind,
            rig=rig.rig,
            t_ns=time.time_ns(),
            uptime_s=time.monotonic() - started,
            connected=source.connected,
            server=source.info(),
            pouches=bridge.mapper.n,
            resolved=bridge.mapper.resolved,
            frames_in=bridge.frames_in,
            frames_out=bridge.frames_out,
            pouch_frames_out=bridge.pouch_frames_out,
            dropped=dict(dropped),
            markers=dict(bridge.markers),
            missing_frames=bridge.sequencer.missing,
            restarts=bridge.sequencer.restarts,
            model_changes=bridge.model_changes,
            stamps=dict(bridge.stamps),
            latency=lat.take(),
            server_latency=server_lat.take(),
            unresolved=dict(bridge.mapper.unresolved),
            last_error=source.last_error,
        )

    with open_session(bus or BusOptions()) as session:
        rig_pub = session.declare_publisher(rig_key(rig.rig)) if bridge._want_rig else None
        pouch_pubs = (
            {p: session.declare_publisher(key(p, "markers")) for p in bridge.ids}
            if bridge._want_pouches
            else {}
        )
        status_pub = session.declare_publisher(bridge_key(name, "status"))
        token = None
        next_status = time.monotonic()
        unresolved: dict[str, str] = {}
        restarts = 0
        try:
            source.open()
            # Last: whoever sees the token knows the sockets and publishers are in place.
            token = session.liveliness().declare_token(bridge_key(name))
            log.info("bridging %s onto %s as %r", source.kind, rig_key(rig.rig), name)
            startup.ready("capture", session, f"bridging {source.kind} onto "
                          f"{rig_key(rig.rig)} as {name!r}")  # fmt: skip
            notifier.ready(f"bridging {source.kind} onto {rig_key(rig.rig)} as {name!r}")
            watchdog.start()
            while not stop.is_set():
                beat.busy()  # a polling loop: one turn is one item
                frame = source.poll(POLL_S)
                if frame is not None:
                    try:
                        out = bridge.handle(frame, source.model, source.model_version)
                    except Exception as exc:  # a bug must cost one frame, not the rig
                        bridge.dropped["internal_error"] += 1
                        rate_log.warning("internal", "frame %d not bridged: %r", frame.number, exc)
                        out = None
                    if bridge.warnings:
                        for text in bridge.warnings:
                            log.warning("rig file: %s", text)
                        bridge.warnings.clear()
                    if bridge.sequencer.restarts != restarts:
                        restarts = bridge.sequencer.restarts
                        log.info("the source restarted (frame %d after a jump); the sequence "
                                 "goes on (restart %d)", frame.number, restarts)  # fmt: skip
                    if out is not None:
                        if rig_pub is not None and out.rig is not None:
                            rig_pub.put(out.rig)
                        for pouch, payload in out.pouches:
                            pouch_pubs[pouch].put(payload)
                        lat.add(time.time_ns() - frame.rx_ns)
                        if frame.latency_ns is not None:
                            server_lat.add(frame.latency_ns)
                    if bridge.mapper.stale_model or frame.models_changed:
                        source.request_model()
                        bridge.mapper.stale_model = False
                    if bridge.mapper.unresolved != unresolved:
                        unresolved = dict(bridge.mapper.unresolved)
                        for pouch, why in unresolved.items():
                            rate_log.warning(f"map:{pouch}", "pouch %s not mapped: %s", pouch, why)
                now = time.monotonic()
                if now >= next_status:
                    next_status = now + status_period_s
                    status_pub.put(msgspec.json.encode(status()))
        finally:
            notifier.stopping()
            watchdog.stop()
            source.close()
            final = status()
            with contextlib.suppress(zenoh.ZError):
                status_pub.put(msgspec.json.encode(final))
                if token is not None:
                    token.undeclare()
    log.info(
        "stopped: %d frames in, %d ticks out; dropped %s",
        final.frames_in,
        final.frames_out,
        final.dropped or "nothing",
    )
    return final
