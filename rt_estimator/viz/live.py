"""The live view: the bus, served to Foxglove over its WebSocket protocol (``rt-estimator view``).

Every topic on the bus is a channel with its committed JSON Schema, as in a recording,
and beside them the same Foxglove 3D channels the recorder writes (:mod:`.foxglove`),
so one layout (``examples/foxglove-layout.json``) serves a recording and the live rig.

It is its own process with its own Zenoh session: the estimator never waits for it.
The subscribers are RingChannels (a slow view drops its oldest samples, it never stalls
Zenoh), drained and converted in this process's main loop, never in a Zenoh callback.
A scene is built only while a client is subscribed to its topic; the pouch frames are
kept up to date either way and re-sent once a second, so a client that connects late
has them within a second. ``foxglove-sdk``'s server sends each client what it
subscribed to and drops the oldest messages for a client that cannot keep up.
"""

from __future__ import annotations

import ipaddress
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import foxglove
import msgspec
import zenoh

from .. import __version__
from ..bus.keys import message_type, subscription_keys
from ..bus.messages import schema_text
from ..bus.session import BusOptions, open_session
from .foxglove import ENCODING, LOG_TOPIC, SCHEMAS, Converter

__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "ViewStats", "serve"]

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
POLL_S = 0.002
BATCH = 1024
_JSON = msgspec.json.Decoder(msgspec.Raw)


@dataclass
class ViewStats:
    """What the view did, since it started."""

    received: int = 0
    forwarded: int = 0
    """Messages logged to a channel (clients get those they subscribed to)."""
    rejected: int = 0
    """Payloads that were not JSON: they would not display."""
    channels: int = 0
    topics: set[str] = field(default_factory=set)


def serve(
    bus: BusOptions | None = None,
    *,
    key: str = "lpm/**",
    host: str = DEFAULT_HOST,
    port: int = DEFAULT_PORT,
    scene_hz: float = 30.0,
    foxglove_3d: bool = True,
    stop: threading.Event | None = None,
    on_ready: Callable[[int], None] | None = None,
    queue: int = 1 << 16,
) -> ViewStats:
    """Serve ``key`` (plus the service topics it covers) live to Foxglove until ``stop`` is set.

    ``on_ready(port)`` is called once the server listens (``port=0`` picks a free one).
    A host or port that cannot be served raises OSError, before anything subscribes.
    """
    keys = subscription_keys(key)
    stop = stop or threading.Event()
    if not _loopback(host):
        log.warning("serving on %s: anyone who can reach it can read the whole bus", host)
    context = foxglove.Context()
    try:
        server = foxglove.start_server(
            name=f"rt_estimator {__version__}", host=host, port=port, context=context
        )
    except RuntimeError as exc:  # the SDK's FoxgloveError: a port in use, a bad host
        raise OSError(f"cannot serve on {host}:{port}: {exc}") from None
    view = _View(context, Converter(scene_hz=scene_hz) if foxglove_3d else None)
    package_log = logging.getLogger(__name__.partition(".")[0])
    if view.converter is not None:
        package_log.addHandler(view.converter.logs)
    try:
        with open_session(bus or BusOptions()) as session:
            subs = [session.declare_subscriber(k, zenoh.handlers.RingChannel(queue)) for k in keys]
            log.info("serving %s on ws://%s:%d", ", ".join(keys), host, server.port)
            if on_ready is not None:
                on_ready(server.port)
            while not stop.is_set():
                if sum(view.drain(sub, BATCH) for sub in subs) == 0:
                    time.sleep(POLL_S)
    finally:
        if view.converter is not None:
            package_log.removeHandler(view.converter.logs)
        server.stop()
    view.stats.channels = len(view.channels)
    return view.stats


def _loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a name: it may be reachable from elsewhere
        return False


class _View:
    """The channels of one server, and the converter that feeds the 3D ones."""

    def __init__(self, context: foxglove.Context, converter: Converter | None) -> None:
        self.context = context
        self.converter = converter
        self.channels: dict[str, foxglove.Channel] = {}
        self.stats = ViewStats()

    def drain(self, sub: zenoh.Subscriber, limit: int) -> int:
        n = 0
        while n < limit:
            sample = sub.try_recv()
            if sample is None:
                break
            self.on_message(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())
            n += 1
        if self.converter is not None and self.converter.logs.pending:
            self._flush_logs()
        return n

    def on_message(self, topic: str, payload: bytes, now_ns: int) -> None:
        self.stats.received += 1
        try:
            _JSON.decode(payload)
        except (msgspec.DecodeError, RecursionError):
            self.stats.rejected += 1
            return
        channel = self.channels.get(topic) or self._json_channel(topic)
        channel.log(payload, log_time=now_ns)
        self.stats.forwarded += 1
        if self.converter is None:
            return
        for out in self.converter.convert(topic, payload, self._wanted):
            self._channel_3d(out.topic, out.schema).log(out.data, log_time=now_ns)
            self.stats.forwarded += 1

    def _wanted(self, topic: str) -> bool:
        """Is a client subscribed to this scene? (A new one is advertised now, for next time.)"""
        return self._channel_3d(topic, "foxglove.SceneUpdate").has_sinks()

    def _flush_logs(self) -> None:
        pending = self.converter.logs.pending
        channel = self._channel_3d(LOG_TOPIC, "foxglove.Log")
        while pending:
            channel.log(pending.popleft().data, log_time=time.time_ns())

    def _json_channel(self, topic: str) -> foxglove.Channel:
        kind = message_type(topic)
        schema = (
            foxglove.Schema(
                name=kind.__name__, encoding="jsonschema", data=schema_text(kind).encode()
            )
            if kind is not None
            else None
        )
        self.stats.topics.add(topic)
        channel = foxglove.Channel(
            topic, schema=schema, message_encoding="json", context=self.context
        )
        self.channels[topic] = channel
        return channel

    def _channel_3d(self, topic: str, schema: str) -> foxglove.Channel:
        channel = self.channels.get(topic)
        if channel is None:
            self.stats.topics.add(topic)
            channel = foxglove.Channel(
                topic, schema=SCHEMAS[schema], message_encoding=ENCODING, context=self.context
            )
            self.channels[topic] = channel
        return channel
