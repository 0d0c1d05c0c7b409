"""What is on the bus: the services and their state, messages decoded, topics and their rates.

The machinery of ``rt-estimator status``, ``echo`` and ``topics`` (what ``ros2 node list``,
``ros2 topic echo`` and ``ros2 topic list -v`` / ``hz`` are to ROS 2). A service is found by
its liveliness token (declared while the process runs, gone within milliseconds when it
dies) and described by what it publishes once a second; a message is decoded by the one
decoder of its key family (:func:`..bus.keys.message_type`), and a key with no known type
is shown by its size. Everything is received on ring channels drained here, never in a
Zenoh callback.
"""

from __future__ import annotations

import fnmatch
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import msgspec
import zenoh

from ..bus.keys import message_type, subscription_keys
from ..bus.messages import (
    BridgeStatus,
    ControlState,
    Health,
    HeaterBridgeStatus,
    MessageError,
    RecorderStatus,
    decode,
)
from .summary import bridge_line, control_line, health_line, heater_line, recorder_line

__all__ = [
    "SERVICE_KINDS",
    "Decoded",
    "Service",
    "ServiceKind",
    "TopicStats",
    "decoded",
    "echo",
    "listen_topics",
    "readable",
    "survey",
    "wait_connected",
]

POLL_S = 0.01


@dataclass(frozen=True)
class ServiceKind:
    """A kind of service: its liveliness token, the state it publishes, how to say it."""

    kind: str
    token: str
    """Liveliness key expression; the name is the token's third chunk."""
    status: str
    """Key expression of its state messages; the name is chunk ``name_chunk``."""
    name_chunk: int
    type: type[msgspec.Struct]
    line: Callable[[Any], str]
    ok: Callable[[Any], bool]


SERVICE_KINDS = (
    ServiceKind("estimator", "lpm/@estimator/*", "lpm/@estimator/*/health", 2, Health,
                health_line, lambda h: h.recording is None or h.recording.ok),
    ServiceKind("recorder", "lpm/@recorder/*", "lpm/@recorder/*/status", 2, RecorderStatus,
                recorder_line, lambda s: s.ok),
    ServiceKind("bridge", "lpm/@bridge/*", "lpm/@bridge/*/status", 2, BridgeStatus,
                bridge_line, lambda s: s.connected),
    ServiceKind("heater", "lpm/@heater/*", "lpm/@heater/*/status", 2, HeaterBridgeStatus,
                heater_line, lambda s: s.connected and s.device_state != "TRIP"),
    ServiceKind("controller", "lpm/@controller/*", "lpm/*/control", 1, ControlState,
                control_line, lambda s: s.status not in ("invalid", "over_volume")),
)  # fmt: skip
"""Every service ``rt-estimator status`` knows, in the order it lists them."""


@dataclass
class Service:
    """One service as seen from the bus."""

    kind: ServiceKind
    name: str
    alive: bool = False
    """Its liveliness token is declared: the process runs."""
    status: Any = None
    """The last state it published (Health, RecorderStatus, BridgeStatus, …)."""
    error: str | None = None
    """Why its last state did not decode."""

    @property
    def state(self) -> str:
        """``ok``, ``degraded`` (it says something is wrong), ``silent`` (alive, said nothing),
        ``gone`` (it spoke, but its token is gone: stopped, or an old version)."""
        if not self.alive:
            return "gone"
        if self.status is None:
            return "silent"
        return "ok" if self.kind.ok(self.status) else "degraded"

    @property
    def line(self) -> str:
        if self.status is not None:
            return self.kind.line(self.status)
        return self.error or "no status heard"

    def to_builtins(self) -> dict[str, Any]:
        status = msgspec.to_builtins(self.status) if self.status is not None else None
        return {"kind": self.kind.kind, "name": self.name, "alive": self.alive,
                "state": self.state, "status": status, "error": self.error}  # fmt: skip


def wait_connected(session: zenoh.Session, timeout_s: float = 2.0) -> bool:
    """Wait until the session has met a peer or a router: a fresh session needs a moment."""
    deadline = time.monotonic() + timeout_s
    while True:
        info = session.info
        if list(info.peers_zid()) or list(info.routers_zid()):
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.02)


def _chunk(key_expr: str, i: int) -> str | None:
    parts = key_expr.split("/")
    return parts[i] if len(parts) > i else None


def survey(session: zenoh.Session, wait_s: float = 1.5, pattern: str = "*") -> list[Service]:
    """Every service alive on the bus (or heard from) whose name matches ``pattern``.

    Listens for up to ``wait_s`` (services publish once a second), and stops early once
    every service found has spoken and no new one has appeared for a moment. ``pattern``
    is a shell glob on the name, or on ``kind/name`` (``estimator/*``).
    """
    ring = zenoh.handlers.RingChannel
    tokens = [(k, session.liveliness().declare_subscriber(k.token, ring(1024), history=True))
              for k in SERVICE_KINDS]  # fmt: skip
    states = [(k, session.declare_subscriber(k.status, ring(1024))) for k in SERVICE_KINDS]
    found: dict[tuple[str, str], Service] = {}

    def service(kind: ServiceKind, name: str) -> Service:
        return found.setdefault((kind.kind, name), Service(kind, name))

    start = time.monotonic()
    last_new = start
    try:
        while True:
            n = len(found)
            for kind, sub in tokens:
                while (s := sub.try_recv()) is not None:
                    if (name := _chunk(str(s.key_expr), 2)) is not None:
                        service(kind, name).alive = s.kind == zenoh.SampleKind.PUT
            for kind, sub in states:
                while (s := sub.try_recv()) is not None:
                    if (name := _chunk(str(s.key_expr), kind.name_chunk)) is None:
                        continue
                    svc = service(kind, name)
                    try:
                        svc.status, svc.error = decode(kind.type, s.payload.to_bytes()), None
                    except MessageError as exc:
                        svc.error = str(exc)
            now = time.monotonic()
            if len(found) != n:
                last_new = now
            heard = all(s.status is not None or s.error for s in found.values() if s.alive)
            if now - start >= wait_s or (found and heard and now - last_new >= 0.3):
                break
            time.sleep(POLL_S)
    finally:
        for _, sub in (*tokens, *states):
            sub.undeclare()
    order = {k.kind: i for i, k in enumerate(SERVICE_KINDS)}
    return sorted(
        (s for s in found.values() if _matches(s, pattern)),
        key=lambda s: (order[s.kind.kind], s.name),
    )


def _matches(s: Service, pattern: str) -> bool:
    return fnmatch.fnmatchcase(s.name, pattern) or fnmatch.fnmatchcase(
        f"{s.kind.kind}/{s.name}", pattern
    )


# ---- messages -----------------------------------------------------------------------------


@dataclass
class Decoded:
    """One sample as ``echo`` shows it: its message, or why there is none."""

    key: str
    type: str | None
    """The message type of its key family (None: a key no type is known for)."""
    size: int
    message: msgspec.Struct | None = None
    error: str | None = None

    def to_builtins(self) -> dict[str, Any]:
        out: dict[str, Any] = {"key": self.key, "type": self.type, "bytes": self.size}
        if self.message is not None:
            out["message"] = msgspec.to_builtins(self.message)
        if self.error is not None:
            out["error"] = self.error
        return out


def decoded(key_expr: str, payload: bytes) -> Decoded:
    """``payload`` decoded (and validated) as the message its key carries; never raises."""
    kind = message_type(key_expr)
    if kind is None:
        return Decoded(key_expr, None, len(payload))
    try:
        return Decoded(key_expr, kind.__name__, len(payload), decode(kind, payload))
    except MessageError as exc:
        return Decoded(key_expr, kind.__name__, len(payload), error=str(exc))


def readable(d: Decoded) -> str:
    """One line a person reads: the key, the type, the message with floats to 6 digits."""
    if d.message is not None:
        body = msgspec.json.encode(_rounded(msgspec.to_builtins(d.message))).decode()
        return f"{d.key} {d.type} {body}"
    if d.error is not None:
        return f"{d.key} {d.type} ({d.size} bytes) {d.error}"
    return f"{d.key} ({d.size} bytes, no message type known for this key)"


def _rounded(x: Any) -> Any:
    if isinstance(x, float):
        return float(f"{x:.6g}") if math.isfinite(x) else x
    if isinstance(x, list):
        return [_rounded(v) for v in x]
    if isinstance(x, dict):
        return {k: _rounded(v) for k, v in x.items()}
    return x


def echo(
    session: zenoh.Session,
    key_expr: str,
    stop: threading.Event,
    count: int | None = None,
    timeout_s: float | None = None,
) -> Iterator[Decoded]:
    """Every sample on ``key_expr`` (and the service topics it covers), decoded, as it comes.

    Ends after ``count`` samples, after ``timeout_s`` without reaching it, or at ``stop``.
    Raises ValueError for a key that is not a key expression, before subscribing.
    """
    keys = subscription_keys(key_expr)
    subs = [session.declare_subscriber(k, zenoh.handlers.RingChannel(1 << 14)) for k in keys]
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    n = 0
    try:
        while not stop.is_set() and (count is None or n < count):
            got = False
            for sub in subs:
                while (count is None or n < count) and (s := sub.try_recv()) is not None:
                    got = True
                    n += 1
                    yield decoded(str(s.key_expr), s.payload.to_bytes())
            if deadline is not None and time.monotonic() >= deadline:
                return
            if not got:
                time.sleep(POLL_S)
    finally:
        for sub in subs:
            sub.undeclare()


# ---- topics -------------------------------------------------------------------------------


@dataclass
class TopicStats:
    """What ``topics`` saw of one key while it listened."""

    key: str
    type: str | None
    count: int = 0
    bytes: int = 0
    first_s: float = 0.0
    last_s: float = 0.0

    @property
    def hz(self) -> float | None:
        """Messages per second between the first and the last (None: fewer than two)."""
        span = self.last_s - self.first_s
        return (self.count - 1) / span if self.count > 1 and span > 0 else None

    @property
    def mean_bytes(self) -> float:
        return self.bytes / self.count if self.count else 0.0

    def to_builtins(self) -> dict[str, Any]:
        return {"key": self.key, "type": self.type, "count": self.count, "hz": self.hz,
                "mean_bytes": self.mean_bytes}  # fmt: skip


def listen_topics(
    session: zenoh.Session, key_expr: str = "lpm/**", seconds: float = 2.0,
    stop: threading.Event | None = None,
) -> list[TopicStats]:  # fmt: skip
    """Count every key heard on ``key_expr`` (and the service topics it covers) for
    ``seconds``: messages, bytes, rate. Sorted by key."""
    keys = subscription_keys(key_expr)
    subs = [session.declare_subscriber(k, zenoh.handlers.RingChannel(1 << 16)) for k in keys]
    stop = stop or threading.Event()
    seen: dict[str, TopicStats] = {}
    end = time.monotonic() + seconds
    try:
        while not stop.is_set():
            now = time.monotonic()
            for sub in subs:
                while (s := sub.try_recv()) is not None:
                    k = str(s.key_expr)
                    t = seen.get(k)
                    if t is None:
                        kind = message_type(k)
                        t = seen[k] = TopicStats(k, kind.__name__ if kind else None, first_s=now)
                    t.count += 1
                    t.bytes += len(s.payload)
                    t.last_s = now
            if now >= end:
                break
            time.sleep(POLL_S)
    finally:
        for sub in subs:
            sub.undeclare()
    return sorted(seen.values(), key=lambda t: t.key)
