"""Commissioning on the bus: the frames in, each heater key driven through an actuator.

The protocol is :class:`..offline.commission.Commissioning` (no I/O); this feeds it every
frame seen on ``lpm/rig/*/markers`` and ``lpm/*/markers`` (or one rig's), tells it who hears
each heater key, and carries out what it wants on each key through an
:class:`..plant.actuator.Actuator`, so the safety limits (maximum on-time, heartbeats) are
the actuator's. However the run ends — done, ``stop`` set (a signal), an error — every key
it drove gets a last OFF command before this returns or raises.

Who hears a key: a heater bridge's status (``lpm/@heater/*/status``) lists the pouches it
has a channel for; without one, Zenoh's matching status of the key's publisher says whether
anything at all subscribes (the twin subscribes to each heater key it follows). Nothing
subscribing means unplugged; something subscribing may be an estimator or a recorder, so it
proves nothing.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time

import numpy as np
import zenoh

from ..bus.keys import rig_key
from ..bus.messages import HeaterBridgeStatus, MarkerFrame, MessageError, RigFrame, decode, encode
from ..offline.commission import Commissioning
from ..plant.actuator import Actuator

__all__ = ["CommissionRun", "run_commission"]

log = logging.getLogger(__name__)


class CommissionRun:
    """What :func:`run_commission` saw besides the protocol's findings."""

    def __init__(self) -> None:
        self.rigs: set[str] = set()
        """Rig names of the RigFrames that arrived."""
        self.heater_bridges: set[str] = set()
        self.rejected = 0
        """Frames that did not decode."""


def _frames(payload: bytes, key_expr: str) -> list[tuple[str, int, list]]:
    """(pouch, t_ns, markers) of one sample on a markers key."""
    if key_expr.startswith("lpm/rig/"):
        f = decode(RigFrame, payload)
        return [(p.pouch, f.t_ns, p.markers) for p in f.pouches]
    m = decode(MarkerFrame, payload)
    return [(m.pouch, m.t_ns, m.markers)]


def _array(markers: list) -> np.ndarray:
    return np.array([(np.nan,) * 3 if m is None else m for m in markers], dtype=np.float64)


def run_commission(
    session: zenoh.Session,
    proto: Commissioning,
    stop: threading.Event,
    *,
    rig: str | None = None,
    max_on_s: float = 45.0,
    heartbeat_s: float = 0.5,
    cooldown_s: float = 5.0,
    period_s: float = 0.02,
) -> CommissionRun:
    """Run ``proto`` on the bus until it is done or ``stop`` is set.

    ``rig``: take only that rig's frames (``lpm/rig/<rig>/markers``) besides the per-pouch
    ones. The actuators' limits: ``max_on_s``, ``heartbeat_s``, ``cooldown_s``.
    """
    run = CommissionRun()
    t0_ns = time.time_ns()

    def clock() -> float:
        return (time.time_ns() - t0_ns) * 1e-9

    frames = [
        session.declare_subscriber(rig_key(rig) if rig else "lpm/rig/*/markers",
                                   zenoh.handlers.RingChannel(4096)),
        session.declare_subscriber("lpm/*/markers", zenoh.handlers.RingChannel(4096)),
    ]  # fmt: skip
    status = session.declare_subscriber("lpm/@heater/*/status", zenoh.handlers.RingChannel(64))
    channels: set[str] = set()
    drive: dict[str, tuple[Actuator, zenoh.Publisher, float]] = {}

    def driver(k: str) -> tuple[Actuator, zenoh.Publisher, float]:
        if k not in drive:
            a = Actuator(k, proto.source(k), max_on_s=max_on_s, heartbeat_s=heartbeat_s,
                         cooldown_s=cooldown_s, t0_ns=t0_ns)  # fmt: skip
            drive[k] = (a, session.declare_publisher(a.key), time.monotonic())
        return drive[k]

    def heard(k: str) -> bool | None:
        take_status()
        if run.heater_bridges:
            return k in channels
        _, pub, declared = driver(k)
        while not pub.matching_status.matching and time.monotonic() < declared + 1.0:
            time.sleep(0.02)  # a publisher declared just now learns of subscribers in a moment
        return None if pub.matching_status.matching else False

    def take_status() -> None:
        while (sample := status.try_recv()) is not None:
            try:
                st = decode(HeaterBridgeStatus, sample.payload.to_bytes())
            except MessageError:
                continue
            run.heater_bridges.add(st.name)
            channels.update(ch.pouch for ch in st.channels)

    proto.hears = heard
    for k in proto.keys:
        driver(k)
    message = None
    last: dict[str, int] = {}
    try:
        while not stop.is_set() and not proto.done:
            for sub in frames:
                while (sample := sub.try_recv()) is not None:
                    try:
                        got = _frames(sample.payload.to_bytes(), str(sample.key_expr))
                    except MessageError:
                        run.rejected += 1
                        continue
                    if str(sample.key_expr).startswith("lpm/rig/"):
                        run.rigs.add(str(sample.key_expr).split("/")[2])
                    for pouch, t_ns, markers in got:
                        if t_ns <= last.get(pouch, -1):
                            continue  # a rig published as rig frames and per pouch too
                        last[pouch] = t_ns
                        proto.observe(pouch, (t_ns - t0_ns) * 1e-9, _array(markers))
            take_status()
            now = clock()
            proto.step(now)
            if proto.message != message:
                message = proto.message
                log.info("commission: %s", message)
            for k in proto.keys:
                a, pub, _ = driver(k)
                for cmd in a.poll(now):
                    pub.put(encode(cmd))
            stop.wait(period_s)
    finally:
        proto.abort()
        failed = None
        for a, pub, _ in drive.values():
            try:
                pub.put(encode(a.stop(clock())))
            except Exception as exc:  # the others must still get theirs
                failed = failed or exc
        for _, pub, _ in drive.values():
            with contextlib.suppress(Exception):
                pub.undeclare()
        for sub in (*frames, status):
            with contextlib.suppress(Exception):
                sub.undeclare()
        if failed is not None:
            raise failed
    return run
