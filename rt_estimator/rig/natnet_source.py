"""Motive's NatNet stream as a :class:`~.scene.CaptureSource`: sockets, connection, clock.

Connection, as OptiTrack's samples do it:

- **unicast**: one UDP socket. It sends NAT_CONNECT to Motive's command port (1510);
  Motive answers with NAT_SERVERINFO and from then on sends the frames to the address
  the request came from, for as long as it hears a NAT_KEEPALIVE now and then (we send
  one every second). Packets from any other host are dropped (``foreign``).
- **multicast**: the same command socket for the handshake and the model; the frames
  come on a second socket bound to the data port (1511) on every address — not to the
  group address — that joined the group (239.255.42.99) on the ``local`` interface.

Nothing is decoded before the server info says which bitstream version is in use.
After it, and whenever a frame says Motive's models changed, the source asks for the
model definitions (NAT_REQUEST_MODELDEF) until they come. If no frame arrives for
``timeout_s``, it sends NAT_CONNECT again every ``retry_s``: a restarted Motive forgets
its unicast clients, and may come back with another bitstream version.

A server that answers but streams nothing is said, not only counted: when no frame has
come :data:`SILENT_S` after a server info, a warning (in the log, and as ``last_error``,
which the bridge's status carries) names what to check. For multicast that is the
interface the group was joined on (``/proc/net/igmp``) beside the address this machine
reaches Motive from: with ``local = "0.0.0.0"`` the kernel picks the interface, often
another network's (0 of 2400 frames arrived that way on a rig).

The clock (see :func:`.natnet.capture_time`): each packet's arrival is taken from the
kernel (``SO_TIMESTAMPNS``, wall clock), so time spent before this process reads it
does not count; Motive's own mid-exposure → transmit latency, in ticks of the clock
whose frequency its server info gives, is subtracted. The result, ``t_ns``, is the
capture (mid-exposure) time on this machine's wall clock, late by the network transit
only. Without the kernel timestamp, ``time.time_ns()`` right after the receive.
"""

from __future__ import annotations

import contextlib
import logging
import select
import socket
import struct
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..ops.logs import RateLimitedLog
from . import kernels
from .natnet import (
    NAT_DISCONNECT,
    NAT_FRAMEOFDATA,
    NAT_KEEPALIVE,
    NAT_MESSAGESTRING,
    NAT_MODELDEF,
    NAT_REQUEST_MODELDEF,
    NAT_RESPONSE,
    NAT_SERVERINFO,
    NAT_UNRECOGNIZED_REQUEST,
    SUPPORTED,
    LayoutCache,
    NatNetError,
    NatNetFrame,
    ServerInfo,
    capture_time,
    check_version,
    decode_frame,
    decode_header,
    decode_model_def,
    decode_server_info,
    encode_connect,
    encode_request,
)
from .rigfile import NatNetSettings
from .scene import SceneFrame, SceneModel

__all__ = [
    "SILENT_S",
    "NatNetOptions",
    "NatNetSource",
    "joined_interfaces",
    "route_address",
    "scene_frame",
]

log = logging.getLogger("rt_estimator.rig.natnet")

_SO_TIMESTAMPNS = getattr(
    socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None
)
_TIMESPEC = struct.Struct("@qq")
_ANC_SIZE = socket.CMSG_SPACE(_TIMESPEC.size)
_MAX_PACKET = 65536
_QUIET = (NAT_RESPONSE, NAT_MESSAGESTRING, NAT_UNRECOGNIZED_REQUEST)
SILENT_S = 2.0
"""A server that answered but sent no frame for this long is reported (see the module docs)."""


@dataclass(frozen=True)
class NatNetOptions:
    """Where Motive is and how it streams. :meth:`from_settings` takes a rig file's ``[natnet]``."""

    server: str = "127.0.0.1"
    local: str = "0.0.0.0"
    multicast: bool = True
    group: str = "239.255.42.99"
    command_port: int = 1510
    data_port: int = 1511
    bitstream: tuple[int, int] | None = None
    keepalive_s: float = 1.0
    retry_s: float = 1.0
    """How often NAT_CONNECT / NAT_REQUEST_MODELDEF are sent again while unanswered."""
    timeout_s: float = 2.0
    """No frame for this long: the server is lost, connect again."""
    max_latency_ms: float = 500.0
    rcvbuf: int = 4 << 20

    @classmethod
    def from_settings(
        cls, s: NatNetSettings, max_latency_ms: float = 500.0, **over: Any
    ) -> NatNetOptions:
        bitstream = None
        if s.bitstream:
            try:
                major, minor = (int(v) for v in s.bitstream.split("."))
            except ValueError:
                raise ValueError(
                    f"bitstream {s.bitstream!r}: expected MAJOR.MINOR, e.g. 3.1"
                ) from None
            bitstream = (major, minor)
        kw: dict[str, Any] = dict(
            server=s.server,
            local=s.local,
            multicast=s.transmission == "multicast",
            group=s.multicast_group,
            command_port=s.command_port,
            data_port=s.data_port,
            bitstream=bitstream,
            max_latency_ms=max_latency_ms,
        )
        kw.update({k: v for k, v in over.items() if v is not None})
        return cls(**kw)


class NatNetSource:
    """A NatNet client that yields :class:`~.scene.SceneFrame` s (see the module docs)."""

    kind = "natnet"

    def __init__(self, options: NatNetOptions = NatNetOptions()) -> None:
        self.options = options
        self.dropped: Counter[str] = Counter()
        self.last_error: str | None = None
        self.model: SceneModel | None = None
        self.model_version = 0
        self.server: ServerInfo | None = None
        self.server_infos = 0
        """NAT_SERVERINFO replies received: one per (re)connection, as connects are only sent
        while no frames arrive. Frames carry it as their ``epoch``."""
        self.packets = 0
        self.frames = 0
        self._cache = LayoutCache()
        self._buf = bytearray(_MAX_PACKET)
        self._view = memoryview(self._buf)
        self._cmd: socket.socket | None = None
        self._data: socket.socket | None = None
        self._socks: list[socket.socket] = []
        self._kernel_ts = False
        self._server_ip = ""
        self._last_frame = -1e9
        self._next_connect = 0.0
        self._next_keepalive = 0.0
        self._next_model = 0.0
        self._want_model = False
        self._warned_version: tuple[int, int] | None = None
        self._rate_log = RateLimitedLog(log)
        self._answered_at: float | None = None
        """When a server info came while no frames came: the silence is timed from here."""
        self._silence: str | None = None
        self._was_connected = False
        self._reconnecting = False

    # ---- lifecycle ---------------------------------------------------------------------------

    def open(self) -> None:
        o = self.options
        try:
            self._server_ip = socket.gethostbyname(o.server)
        except OSError as exc:
            raise ValueError(f"NatNet server {o.server!r}: {exc}") from None
        try:
            cmd = self._cmd = self._socket()
            cmd.bind((o.local, 0))
            if o.multicast:
                data = self._data = self._socket()
                data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                # The port on every address: bound to the interface's own address (as the
                # Python sample does) a socket receives no multicast on Linux.
                data.bind(("", o.data_port))
                mreq = socket.inet_aton(o.group) + socket.inet_aton(o.local)
                data.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        except OSError as exc:
            self.close()
            where = f"{o.group}:{o.data_port} on {o.local}" if o.multicast else o.local
            raise ValueError(f"NatNet sockets ({where}): {exc.strerror or exc}") from None
        self._socks = [s for s in (self._cmd, self._data) if s is not None]
        log.info(
            "NatNet %s: server %s:%d, local %s%s",
            "multicast" if o.multicast else "unicast",
            self._server_ip,
            o.command_port,
            o.local,
            f", group {o.group}:{o.data_port}" if o.multicast else "",
        )

    def _socket(self) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.options.rcvbuf)
            if _SO_TIMESTAMPNS is not None:
                try:
                    s.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                    self._kernel_ts = True
                except OSError:
                    self._kernel_ts = False
            s.setblocking(False)
        except BaseException:
            s.close()
            raise
        return s

    def close(self) -> None:
        """Say goodbye (unicast: Motive stops sending to us) and close the sockets."""
        if self.server is not None and not self.options.multicast:
            self._send(encode_request(NAT_DISCONNECT))
        for s in (self._cmd, self._data):
            if s is not None:
                with contextlib.suppress(OSError):
                    s.close()
        self._cmd = self._data = None
        self._socks = []

    def __enter__(self) -> NatNetSource:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- the protocol ------------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        return (
            self.server is not None and time.monotonic() - self._last_frame < self.options.timeout_s
        )

    def request_model(self) -> None:
        self._want_model = True

    def poll(self, timeout_s: float) -> SceneFrame | None:
        """The next frame, or None after ``timeout_s``. Never raises for what the network sends."""
        deadline = time.monotonic() + timeout_s
        while self._socks:
            now = time.monotonic()
            self._housekeeping(now)
            wait = min(deadline, self._next_due()) - now
            try:
                ready, _, _ = select.select(self._socks, [], [], max(0.0, wait))
            except (OSError, ValueError):  # closed under us
                return None
            for sock in ready:
                frame = self._receive(sock)
                if frame is not None:
                    return frame
            if time.monotonic() >= deadline:
                return None
        return None

    def _next_due(self) -> float:
        due = self._next_connect if self._lost() else float("inf")
        if self.server is not None:
            if not self.options.multicast:
                due = min(due, self._next_keepalive)
            if self._want_model:
                due = min(due, self._next_model)
        return due

    def _lost(self) -> bool:
        return self.server is None or time.monotonic() - self._last_frame > self.options.timeout_s

    def _housekeeping(self, now: float) -> None:
        o = self.options
        lost = self._lost()
        if lost and self._was_connected:
            self._was_connected, self._reconnecting = False, True
            log.info("NatNet: no frame from %s for %.1f s: connecting again",
                     self._server_ip, now - self._last_frame)  # fmt: skip
        if lost and now >= self._next_connect:
            self._send(encode_connect(bitstream=o.bitstream))
            self._next_connect = now + o.retry_s
        if self._answered_at is not None and now - self._answered_at >= SILENT_S:
            self._answered_at = None
            self._silence = self.last_error = self.silence_hint()
            log.warning("NatNet: %s", self._silence)
        if self.server is None:
            return
        if not o.multicast and now >= self._next_keepalive:
            self._send(encode_request(NAT_KEEPALIVE))
            self._next_keepalive = now + o.keepalive_s
        if self._want_model and now >= self._next_model:
            self._send(encode_request(NAT_REQUEST_MODELDEF))
            self._next_model = now + o.retry_s

    def _send(self, packet: bytes) -> None:
        if self._cmd is None:
            return
        try:
            self._cmd.sendto(packet, (self._server_ip, self.options.command_port))
        except OSError as exc:
            self._drop("send_error", f"sending to {self._server_ip}: {exc}")

    def _receive(self, sock: socket.socket) -> SceneFrame | None:
        try:
            n, anc, flags, addr = sock.recvmsg_into([self._view], _ANC_SIZE)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError as exc:  # e.g. ICMP port unreachable reported on the socket
            self._drop("socket_error", str(exc))
            return None
        rx_ns = 0
        for level, kind, data in anc:
            if (
                level == socket.SOL_SOCKET
                and kind == _SO_TIMESTAMPNS
                and len(data) >= _TIMESPEC.size
            ):
                sec, nsec = _TIMESPEC.unpack_from(data)
                rx_ns = sec * 1_000_000_000 + nsec
        if not rx_ns:
            rx_ns = time.time_ns()
        self.packets += 1
        if flags & socket.MSG_TRUNC:
            self._drop("truncated", f"a packet of more than {_MAX_PACKET} bytes")
            return None
        if not self.options.multicast and addr[0] != self._server_ip:
            self._drop("foreign", f"a packet from {addr[0]}, not the server {self._server_ip}")
            return None
        packet = bytes(self._view[:n])
        try:
            msg, _end = decode_header(packet)
            if msg == NAT_FRAMEOFDATA:
                return self._frame(packet, rx_ns)
            if msg == NAT_SERVERINFO:
                self._server_info(packet)
            elif msg == NAT_MODELDEF:
                self._model_def(packet)
            elif msg not in _QUIET:
                self._drop("unknown_message", f"message id {msg}")
        except NatNetError as exc:
            self._drop(exc.reason, f"bad packet from {addr[0]}: {exc}")
        return None

    def _drop(self, reason: str, detail: str) -> None:
        self.dropped[reason] += 1
        self.last_error = detail
        self._rate_log.warning(reason, "NatNet: %s", detail)

    def _server_info(self, packet: bytes) -> None:
        info = decode_server_info(packet)
        check_version(info.version)
        if info.version > SUPPORTED[-1] and self._warned_version != info.version:
            self._warned_version = info.version
            log.warning("NatNet %d.%d is newer than 4.1: frames decoded as 4.1", *info.version)
        if info != self.server:
            log.info(
                "NatNet server %s %s, bitstream %d.%d, clock %d Hz",
                info.app,
                ".".join(map(str, info.app_version)),
                *info.version,
                info.clock_hz,
            )
        if self._lost() and self._answered_at is None and self._silence is None:
            self._answered_at = time.monotonic()  # said once per silence, not every retry
        if self._reconnecting:
            self._reconnecting = False
            log.info("NatNet: %s answers again", self._server_ip)
        self.server = info
        self.server_infos += 1
        self._want_model = True
        self._next_model = 0.0
        self._next_keepalive = time.monotonic() + self.options.keepalive_s
        if self._lost():  # do not flood a server that answers but does not stream (yet)
            self._next_connect = time.monotonic() + max(
                self.options.retry_s, self.options.timeout_s
            )

    def _model_def(self, packet: bytes) -> None:
        if self.server is None:
            self._drop("no_server_info", "model definitions before the server info")
            return
        model = decode_model_def(packet, self.server.version)
        self._want_model = False
        if model != self.model:
            self.model = model
            self.model_version += 1
            log.info(
                "NatNet model: %d marker sets, %d rigid bodies",
                len(model.marker_sets),
                len(model.rigid_bodies),
            )

    def _frame(self, packet: bytes, rx_ns: int) -> SceneFrame | None:
        server = self.server
        if server is None:
            self._drop("no_server_info", "a frame before the server info (no bitstream version)")
            return None
        f = decode_frame(packet, server.version, self._cache)
        self._last_frame = time.monotonic()
        self.frames += 1
        if not self._was_connected:
            self._was_connected = True
            self._answered_at = None
            if self._silence is not None and self.last_error == self._silence:
                self.last_error = None  # the hint is answered: frames come
            self._silence = None
            log.info("NatNet: frames arrive from %s", self._server_ip)
        if f.models_changed and not self._want_model:
            self._want_model = True
            self._next_model = 0.0
        frame = scene_frame(f, rx_ns, server.clock_hz, int(self.options.max_latency_ms * 1e6))
        frame.epoch = self.server_infos
        return frame

    def silence_hint(self) -> str:
        """What to check when the server answers but no frame arrives (see the module docs)."""
        o = self.options
        head = f"Motive at {self._server_ip} answers but sent no frame in {SILENT_S:g} s"
        unicast = (
            f"{head}: is it streaming (Data Streaming: Broadcast Frame Data on), and does a "
            f"firewall let its frames reach this machine's port {self._local_port()}?"
        )
        if not o.multicast:
            return unicast
        joined = ", ".join(joined_interfaces(o.group)) or "an interface this machine chose"
        towards = route_address(self._server_ip, o.command_port)
        where = f'local = "{o.local}"' + (": the kernel's choice" if o.local == "0.0.0.0" else "")
        out = (f"{head} on the multicast group {o.group}:{o.data_port}, joined on "
               f"{joined} ({where})")  # fmt: skip
        if towards and towards != o.local:
            out += (f"; this machine reaches Motive from {towards}: set local = "
                    f'"{towards}" in the rig file\'s [natnet] (or --local {towards}), or '
                    "stream unicast")  # fmt: skip
        else:
            out += ("; is Motive streaming (Broadcast Frame Data), to this group and port, and "
                    "does a firewall let multicast through? Or stream unicast")  # fmt: skip
        return out

    def _local_port(self) -> int | str:
        with contextlib.suppress(OSError, AttributeError):
            return self._cmd.getsockname()[1]  # type: ignore[union-attr]
        return "?"

    def info(self) -> dict[str, Any]:
        o, s = self.options, self.server
        out: dict[str, Any] = {
            "server": f"{self._server_ip or o.server}:{o.command_port}",
            "transmission": "multicast" if o.multicast else "unicast",
            "kernel_timestamps": self._kernel_ts,
            "packets": self.packets,
            "frames": self.frames,
            "server_infos": self.server_infos,
            "model_version": self.model_version,
        }
        if o.multicast:
            out["group"] = f"{o.group}:{o.data_port}"
        if s is not None:
            out |= {
                "app": s.app,
                "app_version": ".".join(map(str, s.app_version)),
                "natnet": ".".join(map(str, s.natnet_version)),
                "clock_hz": s.clock_hz,
            }
        return out


def joined_interfaces(group: str) -> list[str]:
    """The interfaces this machine has joined the multicast ``group`` on (Linux's
    ``/proc/net/igmp``; any process's joins), or [] where that cannot be read."""
    try:
        want = f"{struct.unpack('=I', socket.inet_aton(group))[0]:08X}"
        lines = Path("/proc/net/igmp").read_text().splitlines()[1:]
    except (OSError, ValueError):
        return []
    found, device = [], ""
    for line in lines:
        if not line.startswith("\t"):  # "2\teth0      :     1      V3"
            parts = line.split()
            device = parts[1] if len(parts) > 1 else ""
        elif line.split() and line.split()[0] == want and device not in found:
            found.append(device)
    return found


def route_address(host: str, port: int) -> str | None:
    """This machine's address on the route to ``host`` (no packet is sent), or None."""
    with contextlib.suppress(OSError), socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.connect((host, port))
        return s.getsockname()[0]
    return None


def scene_frame(f: NatNetFrame, rx_ns: int, clock_hz: int, max_latency_ns: int) -> SceneFrame:
    """A decoded NatNet frame as the generic :class:`~.scene.SceneFrame`, stamped.

    Motive sends a marker-set marker it did not see as (0, 0, 0): it becomes NaN.
    """
    t_ns, stamp, latency = capture_time(rx_ns, f.mid_exposure, f.transmit, clock_hz, max_latency_ns)
    points = f.points
    kernels.zeros_to_nan(points)
    lab = f.labeled
    return SceneFrame(
        number=f.number,
        t_ns=t_ns,
        rx_ns=rx_ns,
        stamp=stamp,
        layout=f.layout,
        points=points,
        ids=lab["id"].astype(np.int64),
        id_points=lab["pos"],
        id_flags=lab["params"].astype(np.int64),
        models_changed=f.models_changed,
        latency_ns=latency,
    )
