"""A NatNet server on loopback: Motive's side of the protocol, for tests and benchmarks.

The encoders build packets from the protocol description (the same field order as
OptiTrack's ``PacketClient.cpp``: see :mod:`.natnet`), for bitstream versions 3.0, 3.1,
4.0 and 4.1. :class:`NatNetServer` answers NAT_CONNECT with NAT_SERVERINFO and
NAT_REQUEST_MODELDEF with NAT_MODELDEF on its command port, remembers unicast clients
(the address their NAT_CONNECT came from, as Motive does) and sends them frames from
its data port, or sends frames to a multicast group. It can be stopped and started
again on the same ports, which is what a Motive restart looks like to a client.

:func:`pouch_scene` makes a scene of pouches as Motive would stream it (Y up, metres,
one marker set per pouch, markers in an order that is not the paper's), with the rig
file that maps it back.
"""

from __future__ import annotations

import contextlib
import socket
import struct
import threading
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .natnet import (
    LABELED_DTYPE,
    NAT_CONNECT,
    NAT_DISCONNECT,
    NAT_FRAMEOFDATA,
    NAT_KEEPALIVE,
    NAT_MODELDEF,
    NAT_REQUEST,
    NAT_REQUEST_MODELDEF,
    NAT_RESPONSE,
    NAT_SERVERINFO,
    NAT_UNRECOGNIZED_REQUEST,
    decode_header,
)

__all__ = [
    "CLOCK_HZ",
    "MOTIVE_ORDER",
    "NatNetServer",
    "PouchScene",
    "encode_frame",
    "encode_model_def",
    "encode_server_info",
    "labeled_markers",
    "pouch_scene",
    "server_ticks",
]

CLOCK_HZ = 10_000_000
"""The emulated server clock: 10 MHz, like Windows' QueryPerformanceCounter on most PCs."""
MOTIVE_ORDER = (2, 0, 1, 4, 3)
"""Motive's marker j of each emulated marker set is the paper's marker ``MOTIVE_ORDER[j]``."""

_HDR = struct.Struct("<HH")


def server_ticks() -> int:
    """The emulated server clock now (ticks of :data:`CLOCK_HZ`)."""
    return time.perf_counter_ns() // (1_000_000_000 // CLOCK_HZ)


def _packet(msg: int, body: bytes) -> bytes:
    if len(body) > 0xFFFF:
        raise ValueError(f"{len(body)} bytes do not fit in one NatNet packet")
    return _HDR.pack(msg, len(body)) + body


def _cstr(s: str) -> bytes:
    return s.encode() + b"\0"


def _section(count: int, body: bytes, sized: bool) -> bytes:
    return struct.pack("<i", count) + (struct.pack("<i", len(body)) if sized else b"") + body


def encode_server_info(
    natnet: Sequence[int] = (4, 1, 0, 0),
    *,
    app: str = "Motive",
    app_version: Sequence[int] = (3, 1, 0, 0),
    clock_hz: int = CLOCK_HZ,
    data_port: int = 1511,
    multicast: bool = False,
    group: str = "239.255.42.99",
    extended: bool = True,
) -> bytes:
    """NAT_SERVERINFO; ``extended=False`` leaves out the clock and connection (NatNet < 3)."""
    body = _cstr(app).ljust(256, b"\0")[:256] + bytes(app_version) + bytes(natnet)
    if extended:
        body += struct.pack("<QHB", clock_hz, data_port, multicast) + socket.inet_aton(group)
    return _packet(NAT_SERVERINFO, body)


def _rigid_body_desc(name: str, rb_id: int, marker_names: Sequence[str], major: int) -> bytes:
    n = len(marker_names)
    out = _cstr(name) + struct.pack("<ii3f", rb_id, -1, 0.0, 0.0, 0.0)
    out += struct.pack("<i", n) + struct.pack(f"<{3 * n}f", *([0.01] * 3 * n))
    out += struct.pack(f"<{n}i", *range(n))
    if major >= 4:
        out += b"".join(_cstr(m) for m in marker_names)
    return out


def encode_model_def(
    version: tuple[int, int],
    marker_sets: dict[str, Sequence[str]],
    rigid_bodies: Sequence[tuple[str, int, Sequence[str]]] = (),
    *,
    force_plates: int = 0,
    cameras: Sequence[str] = (),
    unknown_type: int | None = None,
) -> bytes:
    """NAT_MODELDEF with marker sets (name → marker names), rigid bodies, plates and cameras.

    ``unknown_type`` adds a description of a type no decoder knows (4.1 allows skipping it).
    """
    major, sized = version[0], version >= (4, 1)
    items: list[tuple[int, bytes]] = []
    for name, names in marker_sets.items():
        body = _cstr(name) + struct.pack("<i", len(names)) + b"".join(_cstr(m) for m in names)
        items.append((0, body))
    for name, rb_id, names in rigid_bodies:
        items.append((1, _rigid_body_desc(name, rb_id, names, major)))
    for k in range(force_plates):
        body = struct.pack("<i", k + 1) + _cstr(f"FP{k}") + struct.pack("<2f", 0.6, 0.4)
        body += struct.pack("<3f", 0, 0, 0) + struct.pack("<144f", *np.eye(12).ravel())
        body += struct.pack("<12f", *range(12)) + struct.pack("<iii", 1, 0, 2)
        body += _cstr("Fx") + _cstr("Fy")
        items.append((3, body))
    for name in cameras:
        items.append((5, _cstr(name) + struct.pack("<7f", 1, 2, 3, 0, 0, 0, 1)))
    if unknown_type is not None:
        items.append((unknown_type, b"\x01\x02\x03\x04\x05"))
    out = struct.pack("<i", len(items))
    for kind, body in items:
        out += struct.pack("<i", kind) + (struct.pack("<i", len(body)) if sized else b"") + body
    return _packet(NAT_MODELDEF, out)


def labeled_markers(
    ids: Sequence[int], positions: np.ndarray, params: Sequence[int] = ()
) -> np.ndarray:
    """A labelled-marker block (:data:`~.natnet.LABELED_DTYPE`); ``params`` bit 0 = occluded."""
    out = np.zeros(len(ids), LABELED_DTYPE)
    out["id"] = ids
    out["pos"] = np.asarray(positions, np.float32).reshape(-1, 3)
    out["size"] = 0.003
    if len(params):
        out["params"] = params
    return out


def encode_frame(
    version: tuple[int, int],
    number: int,
    marker_sets: Sequence[tuple[str, np.ndarray]] = (),
    labeled: np.ndarray | None = None,
    *,
    rigid_bodies: Sequence[tuple[int, Sequence[float]]] = (),
    skeletons: Sequence[tuple[int, int]] = (),
    force_plates: Sequence[tuple[int, Sequence[Sequence[float]]]] = (),
    devices: Sequence[tuple[int, Sequence[Sequence[float]]]] = (),
    unlabeled: np.ndarray | None = None,
    timestamp: float = 0.0,
    mid_exposure: int = 0,
    data_received: int = 0,
    transmit: int = 0,
    precision: tuple[int, int] = (0, 0),
    params: int = 0,
    end_tag: bool = True,
) -> bytes:
    """NAT_FRAMEOFDATA.

    ``rigid_bodies``: (id, position) pairs; ``skeletons``: (id, number of bones);
    ``force_plates`` / ``devices``: (id, channels of samples). The frame ends with the
    4-byte end-of-data tag unless ``end_tag`` is False.
    """
    major, sized = version[0], version >= (4, 1)
    if major not in (3, 4):
        raise ValueError(f"cannot encode NatNet {version}")
    body = struct.pack("<i", number)
    sets = b"".join(
        _cstr(name) + struct.pack("<i", len(m)) + np.asarray(m, "<f4").tobytes()
        for name, m in marker_sets
    )
    body += _section(len(marker_sets), sets, sized)
    other = np.zeros((0, 3), "<f4") if unlabeled is None else np.asarray(unlabeled, "<f4")
    body += _section(len(other), other.tobytes(), sized)
    rbs = b"".join(
        struct.pack("<i3f4ffh", rb_id, *pos, 0.0, 0.0, 0.0, 1.0, 0.0001, 1)
        for rb_id, pos in rigid_bodies
    )
    body += _section(len(rigid_bodies), rbs, sized)
    sk = b"".join(
        struct.pack("<ii", sk_id, n)
        + b"".join(struct.pack("<i3f4ffh", k, 0, 0, 0, 0, 0, 0, 1, 0, 1) for k in range(n))
        for sk_id, n in skeletons
    )
    body += _section(len(skeletons), sk, sized)
    if sized:
        body += _section(0, b"", sized)  # assets
    lab = np.zeros(0, LABELED_DTYPE) if labeled is None else labeled
    body += _section(len(lab), lab.astype(LABELED_DTYPE).tobytes(), sized)
    for group in (force_plates, devices):
        data = b"".join(
            struct.pack("<ii", g_id, len(channels))
            + b"".join(struct.pack(f"<i{len(c)}f", len(c), *c) for c in channels)
            for g_id, channels in group
        )
        body += _section(len(group), data, sized)
    body += struct.pack("<IIdQQQ", 0, 0, timestamp, mid_exposure, data_received, transmit)
    if sized:
        body += struct.pack("<II", *precision)
    body += struct.pack("<H", params)
    if end_tag:
        body += bytes(4)
    return _packet(NAT_FRAMEOFDATA, body)


# ---- a scene of pouches -------------------------------------------------------------------------


@dataclass
class PouchScene:
    """N pouches as Motive streams them: one marker set each, Y up, metres."""

    names: list[str]
    """Marker set names (``pouch-000`` …), also the pouch ids of :meth:`rig_toml`."""
    positions: np.ndarray
    """(N, 5, 3) float32 in Motive's order and axes, metres."""
    version: tuple[int, int] = (4, 1)
    marker_names: dict[str, tuple[str, ...]] = field(default_factory=dict)

    def marker_sets(self, positions: np.ndarray | None = None) -> list[tuple[str, np.ndarray]]:
        pos = self.positions if positions is None else positions
        return list(zip(self.names, pos, strict=True))

    def model_def(self, **kw) -> bytes:
        return encode_model_def(self.version, self.marker_names, **kw)

    def frame(self, number: int, positions: np.ndarray | None = None, **kw) -> bytes:
        """A frame stamped now: mid-exposure 2 ms before transmit, as Motive's pipeline would."""
        now = server_ticks()
        kw.setdefault("mid_exposure", now - 2 * CLOCK_HZ // 1000)
        kw.setdefault("data_received", now - CLOCK_HZ // 1000)
        kw.setdefault("transmit", now)
        kw.setdefault("timestamp", number / 120)
        return encode_frame(self.version, number, self.marker_sets(positions), **kw)

    def rig_toml(self, rig: str = "bench", publish: str = "both", by_name: bool = False) -> str:
        """The rig file that maps this scene back to the paper's order."""
        inverse = [MOTIVE_ORDER.index(k) for k in range(5)]
        lines = [f'rig = "{rig}"', f'publish = "{publish}"', 'up_axis = "y"', ""]
        for name in self.names:
            if by_name:
                refs = ", ".join(f'"{self.marker_names[name][j]}"' for j in inverse)
            else:
                refs = ", ".join(str(j) for j in inverse)
            lines += ["[[pouch]]", f'id = "{name}"', f'marker_set = "{name}"']
            lines.append(f"markers = [{refs}]")
        return "\n".join(lines) + "\n"


def pouch_scene(
    n: int, version: tuple[int, int] = (4, 1), *, height_mm: float = 1.0, seed: int = 0
) -> PouchScene:
    """``n`` pouches on a 40 mm grid, the centre marker ``height_mm`` above the corners.

    In the project's frame (Z up, mm) a pouch's markers are the twin's layout:
    0 (+10, +10), 1 (−10, +10), 3 (+10, −10), 4 (−10, −10), centre 2 raised; Motive
    (Y up) sees (x, y, z) = (X, Z, −Y) / 1000.
    """
    rng = np.random.default_rng(seed)
    paper = np.array([(10, 10, 0), (-10, 10, 0), (0, 0, height_mm), (10, -10, 0), (-10, -10, 0)])
    side = int(np.ceil(np.sqrt(n)))
    out = np.empty((n, 5, 3), np.float32)
    names = [f"pouch-{i:03d}" for i in range(n)]
    for i in range(n):
        centre = np.array([40.0 * (i % side), 40.0 * (i // side), 100.0])
        pts = paper + centre + rng.normal(0, 0.05, paper.shape)
        motive = np.c_[pts[:, 0], pts[:, 2], -pts[:, 1]] / 1000.0
        out[i] = motive[list(MOTIVE_ORDER)]
    marker_names = {nm: tuple(f"{nm}_{j + 1}" for j in range(5)) for nm in names}
    return PouchScene(names, out, version, marker_names)


# ---- the server --------------------------------------------------------------------------------


class NatNetServer:
    """Motive's side of NatNet on ``host``: command port, data port, unicast or multicast.

    Ports 0 pick free ones (kept across :meth:`stop`/:meth:`start`). Use it as a context
    manager; :meth:`send` streams a frame to every registered client (unicast) or to the
    group (multicast).
    """

    def __init__(
        self,
        version: tuple[int, int] = (4, 1),
        *,
        host: str = "127.0.0.1",
        command_port: int = 0,
        data_port: int = 0,
        multicast: str | None = None,
        model_def: bytes | None = None,
        server_info: bytes | None = None,
    ) -> None:
        self.version = version
        self.host = host
        self.command_port = command_port
        self.data_port = data_port
        self.multicast = multicast
        self.model_def = model_def or encode_model_def(version, {})
        self._server_info = server_info
        self.clients: dict[tuple[str, int], float] = {}
        self.requests: Counter[int] = Counter()
        self._lock = threading.Lock()
        self._cmd: socket.socket | None = None
        self._data: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def server_info(self) -> bytes:
        return self._server_info or encode_server_info(
            (*self.version, 0, 0),
            data_port=self.data_port,
            multicast=self.multicast is not None,
            group=self.multicast or "239.255.42.99",
        )

    def __enter__(self) -> NatNetServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        """Open the sockets (the same ports as before a :meth:`stop`) and serve commands."""
        cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            for s in (cmd, data):
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 22)
            cmd.bind((self.host, self.command_port))
            cmd.settimeout(0.05)
            self.command_port = cmd.getsockname()[1]
            if self.multicast:
                # Clients bind the data port; we send to it from anywhere.
                data.bind((self.host, 0))
                if not self.data_port:
                    self.data_port = _free_udp_port(self.host)
                iface = socket.inet_aton(self.host)
                data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, iface)
                data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
                data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
            else:
                data.bind((self.host, self.data_port))
                self.data_port = data.getsockname()[1]
        except BaseException:
            cmd.close()
            data.close()
            raise
        self._cmd, self._data = cmd, data
        with self._lock:
            self.clients.clear()  # a restarted Motive knows no one
            self.requests.clear()
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="natnet-server", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)
            self._thread = None
        for s in (self._cmd, self._data):
            if s is not None:
                s.close()
        self._cmd = self._data = None

    def send(self, packet: bytes) -> int:
        """Send a packet on the data channel; returns how many datagrams went out."""
        data = self._data
        if data is None:
            return 0
        if self.multicast:
            data.sendto(packet, (self.multicast, self.data_port))
            return 1
        with self._lock:
            clients = list(self.clients)
        for addr in clients:
            with contextlib.suppress(OSError):
                data.sendto(packet, addr)
        return len(clients)

    def wait_for_client(self, timeout: float = 10.0) -> bool:
        """Has a client connected (NAT_CONNECT) since the last :meth:`start`?"""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if self.requests[NAT_CONNECT] and (self.multicast or self.clients):
                    return True
            time.sleep(0.01)
        return False

    def _serve(self) -> None:
        cmd = self._cmd
        assert cmd is not None
        while not self._stop.is_set():
            try:
                packet, addr = cmd.recvfrom(65536)
            except (TimeoutError, OSError):
                continue
            try:
                msg, _end = decode_header(packet)
            except ValueError:
                continue
            with self._lock:
                self.requests[msg] += 1
                if msg in (NAT_CONNECT, NAT_KEEPALIVE) and not self.multicast:
                    self.clients[addr] = time.monotonic()
                elif msg == NAT_DISCONNECT:
                    self.clients.pop(addr, None)
            if msg in (NAT_KEEPALIVE, NAT_DISCONNECT):
                continue
            if msg == NAT_CONNECT:
                reply = self.server_info
            elif msg == NAT_REQUEST_MODELDEF:
                reply = self.model_def
            elif msg == NAT_REQUEST:
                reply = _packet(NAT_RESPONSE, struct.pack("<i", 0))
            else:
                reply = _packet(NAT_UNRECOGNIZED_REQUEST, b"")
            with contextlib.suppress(OSError):
                cmd.sendto(reply, addr)


def _free_udp_port(host: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]
