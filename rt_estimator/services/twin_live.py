"""The live twin: pouches on the bus in real time (``rt-estimator simulate``).

Each pouch follows its heater commands and publishes a MarkerFrame every 1/120 s (and
its Truth if asked), all pouches of a process on one clock of absolute deadlines: the
rate never drifts, and a loop that falls far behind skips ahead, as a capture system
drops frames. The dead-man: a pouch that hears no command for ``deadman_s`` turns its
heater off by itself. Any plant variant (:mod:`..plant.variants`) runs live as the twin
does, and the heaters can be wired wrong (:class:`..plant.wiring.Wiring`: swapped, dead,
unplugged), as a rig's can.
"""

from __future__ import annotations

import json
import logging
import threading
import time

import msgspec
import numpy as np
import zenoh

from ..bus.keys import key, rig_key
from ..bus.messages import HeaterCommand, MessageError, RigFrame, RigPouch, decode, encode
from ..plant.capture_model import CaptureParams, marker_frame
from ..plant.twin import PouchParams, Twin, draw_pouch
from ..plant.variants import VariantTwin
from ..plant.wiring import Wiring

__all__ = ["LiveStats", "run_live", "run_twins", "warm_up"]

log = logging.getLogger(__name__)


class _HeaterInput:
    """The heater commands one pouch hears, with the dead-man: silence → heater off."""

    def __init__(self, pouch: str, sub, deadman_s: float) -> None:
        self.pouch, self.sub, self.deadman_s = pouch, sub, deadman_s
        self.duty = 0.0
        self.heard: float | None = None
        self.tripped = False
        self.rejected = 0

    def poll(self, now: float) -> float:
        """The duty to apply now (drains the queue; never blocks)."""
        while (sample := self.sub.try_recv()) is not None:
            try:
                cmd = decode(HeaterCommand, sample.payload.to_bytes())
                if cmd.pouch != self.pouch:
                    raise MessageError(f"command for {cmd.pouch!r} on {self.pouch!r}'s key")
            except MessageError as exc:
                self.rejected += 1
                if self.rejected & (self.rejected - 1) == 0:  # 1st, 2nd, 4th, … : bounded log
                    log.warning("%s: rejected heater command #%d: %s", self.pouch, self.rejected,
                                exc)  # fmt: skip
                continue
            self.duty = cmd.level
            self.heard = now
            if self.tripped:
                log.info("%s: heater commands again", self.pouch)
                self.tripped = False
        if self.heard is None:
            return 0.0
        if now - self.heard <= self.deadman_s:
            return self.duty
        if self.duty > 0 and not self.tripped:
            log.warning("%s: no heater command for %.1f s: heater off", self.pouch,
                        self.deadman_s)  # fmt: skip
            self.tripped = True
        return 0.0


class LiveStats(msgspec.Struct):
    """How well the live loop kept its deadlines."""

    frames: int = 0
    skipped: int = 0
    late_p50_us: float = 0.0
    late_p99_us: float = 0.0
    late_max_us: float = 0.0
    published_p50_us: float = 0.0
    """Deadline → the tick's frames put (the wake-up's lateness, the capture, the encoding)."""
    published_p99_us: float = 0.0


def run_live(
    session,
    twins: dict[str, Twin | VariantTwin],
    stop: threading.Event,
    *,
    truth: bool = False,
    deadman_s: float = 2.0,
    duration_s: float | None = None,
    max_lag_s: float = 0.25,
    rig: str | None = None,
    wiring: Wiring | None = None,
) -> LiveStats:
    """Publish every twin's frames in real time until ``stop`` (or ``duration_s``).

    Frames go out on absolute deadlines start + k / rate (sleeping, not spinning, in
    between), so the rate never drifts; a loop that falls more than ``max_lag_s``
    behind (suspended, starved) skips ahead, as a capture system drops frames. With
    ``rig``, each tick is one RigFrame of every pouch on ``lpm/rig/<rig>/markers``, as a
    motion-capture system delivers it (one capture time, the first pouch's jitter);
    otherwise a MarkerFrame per pouch. A frame the capture did not deliver (a variant's
    burst) is not published. ``wiring``: which heater key heats which pouch (nothing
    subscribes to an unplugged key).
    """
    if not deadman_s > 0:
        raise ValueError(f"the dead-man timeout must be > 0 s, got {deadman_s}")
    rates = {t.capture.rate_hz for t in twins.values()}
    if len(rates) != 1:
        raise ValueError(f"all twins of one loop need the same capture rate, got {rates}")
    rate = rates.pop()
    period = 1.0 / rate
    wiring = wiring or Wiring()
    wiring.check(list(twins))
    heat = {
        p: _HeaterInput(p, session.declare_subscriber(key(p, "heater"),
                                                      zenoh.handlers.RingChannel(64)), deadman_s)
        for p in twins if wiring.heard(p)
    }  # fmt: skip
    drivers = {p: wiring.driver(p) for p in twins}

    def duties(now: float) -> dict[str, float]:
        """The duty heating each pouch now, through the wiring (every key's queue drained)."""
        by_key = {k: h.poll(now) for k, h in heat.items()}
        return {p: by_key.get(d, 0.0) if d else 0.0 for p, d in drivers.items()}

    markers = {} if rig else {p: session.declare_publisher(key(p, "markers")) for p in twins}
    rig_pub = session.declare_publisher(rig_key(rig)) if rig else None
    truths = {p: session.declare_publisher(key(p, "truth")) for p in twins} if truth else {}
    late, published = np.zeros(1 << 16), np.zeros(1 << 16)
    stats = LiveStats()
    wall0, start = time.time_ns(), time.perf_counter()
    k = 0
    while not stop.is_set() and (duration_s is None or k * period < duration_s):
        deadline = start + k * period
        wait = deadline - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        lag = time.perf_counter() - deadline
        behind = int(lag / period) if lag > max_lag_s else 0
        now = time.monotonic()
        tick_ns = wall0 + round((k + behind) * period * 1e9)
        seq = k + behind
        # The frame first (it was determined by the last tick's heating), the physics after
        # it is out: a capture system's frame is ready at its capture time, too.
        if behind:
            duty = duties(now)
            for p, twin in twins.items():
                for _ in range(behind):
                    twin.step(duty[p])
        for twin in twins.values():
            twin.capture_now()
        first = next(iter(twins.values()))
        sent = [(p, twin) for p, twin in twins.items() if twin.delivered]
        if rig_pub is None:
            for p, twin in sent:
                markers[p].put(encode(marker_frame(p, seq, tick_ns + twin.jitter_ns, twin.markers)))
        elif sent:
            pouches = [RigPouch(pouch=p, markers=marker_frame(p, 0, 0, twin.markers).markers)
                       for p, twin in sent]  # fmt: skip
            rig_pub.put(encode(RigFrame(rig=rig, seq=seq, t_ns=tick_ns + first.jitter_ns,
                                        pouches=pouches)))  # fmt: skip
        published[stats.frames % published.size] = time.perf_counter() - deadline
        duty = duties(now)
        for p, twin in twins.items():
            twin.heat(duty[p])
            if truth:
                t_ns = tick_ns + (twin if rig_pub is None else first).jitter_ns
                truths[p].put(encode(twin.truth(p, seq, t_ns, duty[p])))
        late[stats.frames % late.size] = lag
        stats.frames += 1
        stats.skipped += behind
        k += 1 + behind
    lags = late[: min(stats.frames, late.size)] * 1e6
    if lags.size:
        stats.late_p50_us, stats.late_p99_us = np.percentile(lags, [50, 99]).tolist()
        stats.late_max_us = float(lags.max())
        out = published[: lags.size] * 1e6
        stats.published_p50_us, stats.published_p99_us = np.percentile(out, [50, 99]).tolist()
    return stats


def warm_up(variant: str | None = None) -> None:
    """Load (or compile) the kernels now, so the first live frame is not the slow one."""
    twin = Twin(PouchParams(), CaptureParams()) if variant is None else VariantTwin(variant)
    twin.step(1.0)
    twin.capture_now()  # the live loop's two halves of a step
    twin.heat(1.0)


def run_twins(
    session,
    pouches: list[str],
    stop: threading.Event,
    *,
    seed: int = 0,
    capture: CaptureParams | None = None,
    truth: bool = False,
    deadman_s: float = 2.0,
    duration_s: float | None = None,
    rig: str | None = None,
    variant: str | None = None,
    wiring: Wiring | None = None,
) -> LiveStats:
    """The live twins of ``pouches`` (drawn from ``seed``) on the bus until ``stop``: as one
    rig (``rig``: a RigFrame per tick) or as separate pouches (a MarkerFrame each).
    ``variant``: a plant variant's name (:data:`..plant.variants.VARIANTS`) instead of the
    twin; ``wiring``: the heaters' wiring (default: each key heats its own pouch)."""
    if variant is None:
        twins = {p: Twin(draw_pouch(seed, p), capture, seed=seed, pouch=p) for p in pouches}
    else:
        twins = {p: VariantTwin(variant, capture, seed=seed, pouch=p) for p in pouches}
    warm_up(variant)
    log.info("publishing %s%s at %g Hz", ", ".join(twins),
             f" (variant {variant})" if variant else "",
             next(iter(twins.values())).capture.rate_hz)  # fmt: skip
    if wiring is not None and wiring.faulty:
        log.info("heater wiring: %s", json.dumps(msgspec.to_builtins(wiring)))
    stats = run_live(session, twins, stop, truth=truth, deadman_s=deadman_s,
                     duration_s=duration_s, rig=rig, wiring=wiring)  # fmt: skip
    log.info("stopped: %s", json.dumps(msgspec.to_builtins(stats)))
    return stats
