"""NatNet, OptiTrack Motive's streaming protocol: the packets, decoded defensively.

Decoded from the description in OptiTrack's own samples (the C++ ``PacketClient.cpp``
of NatNet SDK 4.0/4.1 and the Python ``NatNetClient.py``), for bitstream versions
3.0, 3.1, 4.0 and 4.1. Where the two samples disagree we follow the C++ one:

- the 64-bit *precision timestamp* (seconds + fraction) is in frames from 4.1 on
  (the Python sample reads it from 4.0, and then reads the frame's flags from the
  wrong bytes);
- a frame ends with a 4-byte end-of-data tag after its flags (the Python sample does
  not read it; it carries nothing, so we accept a frame with or without it).

From 4.1 on every section of a frame, and every data description, carries its size in
bytes: sections we do not need (skeletons, assets, force plates, devices) are skipped
by it, and the ones we parse are checked against it.

Every read is bounds-checked, every count is checked against the bytes left before a
loop runs on it (so a bad count can neither run off the packet nor loop for long),
and whatever is wrong with a packet raises one error type, :class:`NatNetError`, with
a short ``reason`` for counting. Nothing else escapes the decoders.

The hot path is one frame per capture tick. Marker positions are never unpacked one
by one: the marker-set section is walked once, and while its layout (set names and
marker counts) stays the same the walk is replaced by one numpy comparison of the
layout's bytes (:class:`LayoutCache`); positions come out with one numpy gather and
labelled markers as one structured array over the packet.
"""

from __future__ import annotations

import socket
import struct
from dataclasses import dataclass

import numpy as np

from . import kernels
from .scene import RigidBodyModel, SceneModel, SetLayout

__all__ = [
    "LABELED_DTYPE",
    "NAT_CONNECT",
    "NAT_DISCONNECT",
    "NAT_FRAMEOFDATA",
    "NAT_KEEPALIVE",
    "NAT_MESSAGESTRING",
    "NAT_MODELDEF",
    "NAT_REQUEST",
    "NAT_REQUEST_FRAMEOFDATA",
    "NAT_REQUEST_MODELDEF",
    "NAT_RESPONSE",
    "NAT_SERVERINFO",
    "NAT_UNRECOGNIZED_REQUEST",
    "SUPPORTED",
    "LayoutCache",
    "NatNetError",
    "NatNetFrame",
    "ServerInfo",
    "capture_time",
    "check_version",
    "decode_frame",
    "decode_header",
    "decode_model_def",
    "decode_server_info",
    "encode_connect",
    "encode_request",
]

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST = 2
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_REQUEST_FRAMEOFDATA = 6
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_UNRECOGNIZED_REQUEST = 100

SUPPORTED = ((3, 0), (3, 1), (4, 0), (4, 1))
"""Bitstream versions decoded and tested. Later 4.x frames are decoded with the 4.1 layout."""

MAX_NAME = 256
"""sSender's name field; also the longest string we accept anywhere."""
SENDER_SIZE = MAX_NAME + 8
SERVER_INFO_SIZE = SENDER_SIZE + 8 + 2 + 1 + 4
"""sSender_Server (NatNet 3.0+): + clock frequency u64, data port u16, multicast u8, group."""

LABELED_DTYPE = np.dtype(
    [("id", "<i4"), ("pos", "<f4", (3,)), ("size", "<f4"), ("params", "<i2"), ("residual", "<f4")]
)
"""A labelled marker from NatNet 3.0 on: 26 bytes, packed."""
RIGID_BODY_SIZE = 38
"""id, position, orientation, mean error, params."""
_EMPTY_LABELED = np.zeros(0, LABELED_DTYPE)

_HDR = struct.Struct("<HH")
_I32 = struct.Struct("<i")
_U32 = struct.Struct("<I")
_U16 = struct.Struct("<H")
_SUFFIX = struct.Struct("<IIdQQQ")
_PRECISION = struct.Struct("<II")
_SERVER_EXT = struct.Struct("<QHB4s")


class NatNetError(ValueError):
    """A packet that is not valid NatNet (for the version in use). ``reason`` is for counting."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True)
class ServerInfo:
    """NAT_SERVERINFO: who is streaming, which bitstream, and its clock."""

    app: str
    app_version: tuple[int, int, int, int]
    natnet_version: tuple[int, int, int, int]
    clock_hz: int = 0
    """Ticks per second of the server's high-resolution clock; 0 if not sent (NatNet < 3)."""
    data_port: int | None = None
    multicast: bool | None = None
    multicast_group: str | None = None

    @property
    def version(self) -> tuple[int, int]:
        return self.natnet_version[0], self.natnet_version[1]


@dataclass(slots=True)
class NatNetFrame:
    """NAT_FRAMEOFDATA, the parts a bridge needs."""

    number: int
    layout: SetLayout
    points: np.ndarray
    """(M, 3) float32: every marker of every marker set, as ``layout`` says."""
    labeled: np.ndarray
    """Structured (:data:`LABELED_DTYPE`), a view over the packet."""
    timestamp: float
    """Seconds since Motive started (software clock)."""
    mid_exposure: int
    """Server clock ticks at the cameras' mid-exposure (0 if unknown)."""
    data_received: int
    transmit: int
    precision_s: int
    precision_frac: int
    params: int

    @property
    def models_changed(self) -> bool:
        return bool(self.params & 0x02)


class _Cursor:
    """A bounds-checked reader over ``buf[pos:end]``."""

    __slots__ = ("buf", "end", "pos")

    def __init__(self, buf: bytes, pos: int, end: int) -> None:
        self.buf, self.pos, self.end = buf, pos, end

    def need(self, n: int, what: str) -> None:
        if n < 0 or self.pos + n > self.end:
            raise NatNetError("truncated", f"{what}: {n} bytes at {self.pos}, end {self.end}")

    def i32(self, what: str) -> int:
        self.need(4, what)
        (v,) = _I32.unpack_from(self.buf, self.pos)
        self.pos += 4
        return v

    def u32(self, what: str) -> int:
        self.need(4, what)
        (v,) = _U32.unpack_from(self.buf, self.pos)
        self.pos += 4
        return v

    def skip(self, n: int, what: str) -> None:
        self.need(n, what)
        self.pos += n

    def count(self, what: str, min_item: int) -> int:
        """A count of items at least ``min_item`` bytes each: it must fit in what is left."""
        n = self.i32(f"{what} count")
        if n < 0 or n * min_item > self.end - self.pos:
            raise NatNetError("bad_count", f"{n} {what} in {self.end - self.pos} bytes")
        return n

    def size(self, what: str) -> int:
        """A 4.1+ section size: the bytes of the section after this field."""
        n = self.i32(f"{what} size")
        if n < 0 or n > self.end - self.pos:
            raise NatNetError("bad_size", f"{what}: {n} bytes declared, {self.end - self.pos} left")
        return n

    def cstr(self, what: str) -> str:
        z = self.buf.find(b"\0", self.pos, min(self.end, self.pos + MAX_NAME))
        if z < 0:
            raise NatNetError("bad_string", f"{what}: no terminating NUL at {self.pos}")
        s = self.buf[self.pos : z].decode("utf-8", "replace")
        self.pos = z + 1
        return s

    def check_section(self, start: int, size: int, what: str) -> None:
        if self.pos != start + size:
            raise NatNetError("bad_size", f"{what}: {size} bytes declared, {self.pos - start} read")


def check_version(version: tuple[int, int]) -> None:
    if version[0] not in (3, 4):
        raise NatNetError("unsupported_version", f"NatNet {version[0]}.{version[1]}, need 3.x/4.x")


def decode_header(packet: bytes) -> tuple[int, int]:
    """``(message id, end)``: the payload is ``packet[4:end]``."""
    if len(packet) < 4:
        raise NatNetError("bad_header", f"{len(packet)} bytes")
    msg, n = _HDR.unpack_from(packet)
    if 4 + n > len(packet):
        raise NatNetError("truncated", f"header says {n} bytes, {len(packet) - 4} received")
    return msg, 4 + n


# ---- server info and requests ------------------------------------------------------------------


def decode_server_info(packet: bytes) -> ServerInfo:
    msg, end = decode_header(packet)
    if msg != NAT_SERVERINFO:
        raise NatNetError("bad_header", f"message {msg} is not NAT_SERVERINFO")
    if end < 4 + SENDER_SIZE:
        raise NatNetError("truncated", f"server info of {end - 4} bytes, need {SENDER_SIZE}")
    name = packet[4 : 4 + MAX_NAME].split(b"\0", 1)[0].decode("utf-8", "replace")
    app = tuple(packet[4 + MAX_NAME : 8 + MAX_NAME])
    natnet = tuple(packet[8 + MAX_NAME : 12 + MAX_NAME])
    if end < 4 + SERVER_INFO_SIZE:
        return ServerInfo(name, app, natnet)  # type: ignore[arg-type]
    clock, port, multicast, group = _SERVER_EXT.unpack_from(packet, 4 + SENDER_SIZE)
    return ServerInfo(
        name,
        app,  # type: ignore[arg-type]
        natnet,  # type: ignore[arg-type]
        clock_hz=clock,
        data_port=port,
        multicast=bool(multicast),
        multicast_group=socket.inet_ntoa(group),
    )


def encode_request(msg: int, text: str = "") -> bytes:
    """A client request: NAT_REQUEST with a command string, or an empty one (keep-alive, …)."""
    body = text.encode() + b"\0" if text else b""
    return _HDR.pack(msg, len(body)) + body


def encode_connect(app: str = "rt-estimator", bitstream: tuple[int, int] | None = None) -> bytes:
    """NAT_CONNECT as the C++ sample sends it: an sSender, then the connection options.

    ``bitstream`` asks a NatNet 4 server (unicast) for that bitstream version; None
    takes the server's.
    """
    sender = app.encode()[: MAX_NAME - 1].ljust(MAX_NAME, b"\0") + bytes(8)
    major, minor = bitstream or (0, 0)
    options = bytes((0, major, minor, 0, 0))  # subscribedDataOnly, BitstreamVersion[4]
    body = sender + options + bytes(4)
    return _HDR.pack(NAT_CONNECT, len(body)) + body


# ---- model definitions -------------------------------------------------------------------------


def decode_model_def(packet: bytes, version: tuple[int, int]) -> SceneModel:
    """NAT_MODELDEF → marker sets and rigid bodies (other descriptions are checked, not kept)."""
    check_version(version)
    msg, end = decode_header(packet)
    if msg != NAT_MODELDEF:
        raise NatNetError("bad_header", f"message {msg} is not NAT_MODELDEF")
    major = version[0]
    sized = version >= (4, 1)
    cur = _Cursor(packet, 4, end)
    marker_sets: dict[str, tuple[str, ...]] = {}
    rigid_bodies: dict[str, RigidBodyModel] = {}
    for _ in range(cur.count("data descriptions", 8 if sized else 4)):
        kind = cur.i32("description type")
        size = cur.size("description") if sized else -1
        start = cur.pos
        if kind == 0:
            name = cur.cstr("marker set name")
            n = cur.count("marker names", 1)
            marker_sets[name] = tuple(cur.cstr("marker name") for _ in range(n))
        elif kind == 1:
            name, rb = _rigid_body_description(cur, major)
            rigid_bodies[name] = rb
        elif kind == 2:  # skeleton: its bones are rigid bodies
            cur.cstr("skeleton name")
            cur.skip(4, "skeleton id")
            for _ in range(cur.count("skeleton bones", 24)):
                _rigid_body_description(cur, major)
        elif kind == 3:  # force plate
            cur.skip(4, "force plate id")
            cur.cstr("force plate serial")
            cur.skip(4 * (2 + 3 + 144 + 12 + 2), "force plate geometry")  # 4 × 3 corners
            for _ in range(cur.count("force plate channels", 1)):
                cur.cstr("channel name")
        elif kind == 4:  # device
            cur.skip(4, "device id")
            cur.cstr("device name")
            cur.cstr("device serial")
            cur.skip(8, "device type")
            for _ in range(cur.count("device channels", 1)):
                cur.cstr("channel name")
        elif kind == 5:  # camera
            cur.cstr("camera name")
            cur.skip(28, "camera pose")
        elif kind == 6 and sized:  # asset (Motive 3.1 / NatNet 4.1)
            cur.cstr("asset name")
            cur.skip(8, "asset type and id")
            for _ in range(cur.count("asset rigid bodies", 24)):
                _rigid_body_description(cur, major)
            for _ in range(cur.count("asset markers", 23)):
                cur.cstr("asset marker name")
                cur.skip(22, "asset marker")
        elif sized:
            cur.skip(size, f"description of unknown type {kind}")
        else:
            raise NatNetError("unknown_dataset", f"data description type {kind}")
        if sized:
            cur.check_section(start, size, f"description of type {kind}")
    return SceneModel(marker_sets=marker_sets, rigid_bodies=rigid_bodies)


def _rigid_body_description(cur: _Cursor, major: int) -> tuple[str, RigidBodyModel]:
    name = cur.cstr("rigid body name")
    rb_id = cur.i32("rigid body id")
    cur.skip(4 + 12, "rigid body parent and offset")
    n = cur.count("rigid body markers", 16 + (1 if major >= 4 else 0))
    cur.skip(16 * n, "rigid body marker offsets and labels")
    names = tuple(cur.cstr("rigid body marker name") for _ in range(n)) if major >= 4 else ()
    return name, RigidBodyModel(id=rb_id, marker_names=names, n_markers=n)


# ---- frames ------------------------------------------------------------------------------------


class LayoutCache:
    """The last marker-set layout seen, and how to check a packet has the same one.

    The bytes that decide the layout (the section's count, and each set's name and
    marker count) are compared with one numpy gather; if they are the same, so is
    every offset in the section, and the walk is skipped.
    """

    __slots__ = ("end", "layout", "pos_idx", "sig_idx", "sig_val", "start", "version")

    def __init__(self) -> None:
        self.version: tuple[int, int] | None = None
        self.start = self.end = 0
        self.sig_idx = self.sig_val = self.pos_idx = np.zeros(0, np.intp)
        self.layout = SetLayout((), (), ())

    def take(
        self, u8: np.ndarray, version: tuple[int, int], start: int, limit: int
    ) -> np.ndarray | None:
        """The frame's marker positions (M, 3) if its layout is the cached one, else None."""
        if self.version != version or self.start != start or self.end > limit:
            return None
        out = np.empty((self.pos_idx.size // 12, 3), "<f4")
        if not kernels.take_points(
            u8, self.sig_idx, self.sig_val, self.pos_idx, out.view(np.uint8).reshape(-1)
        ):
            return None
        return out


def decode_frame(
    packet: bytes, version: tuple[int, int], cache: LayoutCache | None = None
) -> NatNetFrame:
    """NAT_FRAMEOFDATA for bitstream ``version``; raises :class:`NatNetError` if it is not one."""
    check_version(version)
    msg, end = decode_header(packet)
    if msg != NAT_FRAMEOFDATA:
        raise NatNetError("bad_header", f"message {msg} is not NAT_FRAMEOFDATA")
    sized = version >= (4, 1)
    cur = _Cursor(packet, 4, end)
    number = cur.i32("frame number")
    u8 = np.frombuffer(packet, np.uint8)

    layout, points = _marker_sets(cur, u8, version, cache or LayoutCache())

    # Legacy "other" (unlabelled) markers: also in the labelled list since 3.0.
    n = cur.count("unlabeled markers", 12)
    _skip_fixed(cur, n, 12, sized, "unlabeled markers")
    n = cur.count("rigid bodies", RIGID_BODY_SIZE)
    _skip_fixed(cur, n, RIGID_BODY_SIZE, sized, "rigid bodies")
    n = cur.count("skeletons", 8)
    if sized:
        cur.skip(cur.size("skeletons"), "skeletons")
    else:
        for _ in range(n):
            cur.skip(4, "skeleton id")
            cur.skip(RIGID_BODY_SIZE * cur.count("skeleton bones", RIGID_BODY_SIZE), "bones")
    if sized:  # assets (Motive 3.1 / NatNet 4.1)
        cur.count("assets", 12)
        cur.skip(cur.size("assets"), "assets")

    n = cur.count("labeled markers", LABELED_DTYPE.itemsize)
    if sized:
        size = cur.size("labeled markers")
        if size != n * LABELED_DTYPE.itemsize:
            raise NatNetError("bad_size", f"{n} labeled markers in {size} bytes")
    cur.need(n * LABELED_DTYPE.itemsize, "labeled markers")
    labeled = np.frombuffer(packet, LABELED_DTYPE, n, cur.pos) if n else _EMPTY_LABELED
    cur.pos += n * LABELED_DTYPE.itemsize

    for what in ("force plates", "devices"):
        n = cur.count(what, 8)
        if sized:
            cur.skip(cur.size(what), what)
        else:
            for _ in range(n):
                cur.skip(4, f"{what} id")
                for _ in range(cur.count(f"{what} channels", 4)):
                    cur.skip(4 * cur.count(f"{what} channel frames", 4), f"{what} channel data")

    cur.need(_SUFFIX.size, "frame suffix")
    _timecode, _sub, timestamp, mid, received, transmit = _SUFFIX.unpack_from(packet, cur.pos)
    cur.pos += _SUFFIX.size
    prec_s = prec_frac = 0
    if sized:
        cur.need(_PRECISION.size, "precision timestamp")
        prec_s, prec_frac = _PRECISION.unpack_from(packet, cur.pos)
        cur.pos += _PRECISION.size
    cur.need(2, "frame params")
    (params,) = _U16.unpack_from(packet, cur.pos)
    return NatNetFrame(
        number=number,
        layout=layout,
        points=points,
        labeled=labeled,
        timestamp=timestamp,
        mid_exposure=mid,
        data_received=received,
        transmit=transmit,
        precision_s=prec_s,
        precision_frac=prec_frac,
        params=params,
    )


def _skip_fixed(cur: _Cursor, n: int, item: int, sized: bool, what: str) -> None:
    if sized:
        size = cur.size(what)
        if size != n * item:
            raise NatNetError("bad_size", f"{n} {what} in {size} bytes")
    cur.skip(n * item, what)


def _marker_sets(
    cur: _Cursor, u8: np.ndarray, version: tuple[int, int], cache: LayoutCache
) -> tuple[SetLayout, np.ndarray]:
    start = cur.pos
    points = cache.take(u8, version, start, cur.end)
    if points is not None:
        cur.pos = cache.end
        return cache.layout, points
    sized = version >= (4, 1)
    n = cur.count("marker sets", 5)
    size = cur.size("marker sets") if sized else -1
    body = cur.pos
    sig: list[tuple[int, int]] = [(start, cur.pos)]
    names: list[str] = []
    counts: list[int] = []
    data: list[int] = []
    for _ in range(n):
        s0 = cur.pos
        names.append(cur.cstr("marker set name"))
        k = cur.count(f"markers of marker set {names[-1]!r}", 12)
        sig.append((s0, cur.pos))
        data.append(cur.pos)
        counts.append(k)
        cur.skip(12 * k, "marker positions")
    if sized:
        cur.check_section(body, size, "marker sets")
    spans = [np.arange(o, o + 12 * k) for o, k in zip(data, counts, strict=True)]
    pos_idx = np.concatenate(spans) if spans else np.zeros(0, np.intp)
    sig_idx = np.concatenate([np.arange(a, b) for a, b in sig])
    starts = np.concatenate(([0], np.cumsum(counts)[:-1])).astype(int).tolist() if counts else []
    cache.version, cache.start, cache.end = version, start, cur.pos
    cache.sig_idx = sig_idx.astype(np.intp)
    cache.sig_val = u8[cache.sig_idx].copy()
    cache.pos_idx = pos_idx.astype(np.intp)
    cache.layout = SetLayout(tuple(names), tuple(counts), tuple(starts))
    return cache.layout, u8[cache.pos_idx].view("<f4").reshape(-1, 3)


def capture_time(
    rx_ns: int, mid_exposure: int, transmit: int, clock_hz: int, max_latency_ns: int
) -> tuple[int, str, int | None]:
    """``(t_ns, stamp, latency_ns)``: when the frame's exposure happened, on our wall clock.

    Motive stamps each frame with its own high-resolution clock at the cameras'
    mid-exposure and again when it transmits the frame. Their difference is the
    server's own measure of how old the frame is when it leaves; we subtract it from
    the (kernel) receive time of the packet, so only the network transit remains
    uncounted (tens of µs on a switch). The two clocks are never compared, so they
    need no synchronisation. Without a clock frequency (NatNet < 3), timestamps, or
    with a latency that is negative or over ``max_latency_ns`` (a take played back
    from a file), the receive time stands in, and ``stamp`` says so.
    """
    if clock_hz > 0 and 0 < mid_exposure <= transmit:
        latency = (transmit - mid_exposure) * 1_000_000_000 // clock_hz
        if latency <= max_latency_ns:
            return rx_ns - latency, "mid_exposure", latency
    return rx_ns, "receive", None
