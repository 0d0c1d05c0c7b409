"""The heater line protocol (version 1): what the bridge and the heater board say over serial.

One line is printable ASCII, ``<body>*<XX>\\n``: ``XX`` is the XOR of the body's bytes in
two hex digits (NMEA's checksum), so a byte flipped on the wire or a bootloader's chatter
never reads as a duty. Fields are separated by one space; numbers are decimal. The host
numbers its lines (``seq`` 1 … 65535, then 1 again); the device echoes the number in its
reply, and uses 0 for what it says unasked (boot banner, watchdog trip).

====================  ======================================  ==============================
host → device          meaning                                 device replies
====================  ======================================  ==============================
``I <seq>``           identify                                ``V <seq> <proto> <fw> <n>
                                                               <wd_ms> <duty_max>``
``H <seq>``           heartbeat: (re)arms the watchdog        ``S <seq> <state> …``
``D <seq> <ch> <d>``  channel ``ch`` to duty ``d``/duty_max   ``A <seq> <ch> <d>`` or ``E``
``O <seq>``           every channel off                       ``S <seq> <state> …``
====================  ======================================  ==============================

``S <seq> <state> <faults> <trips> <errors> <d0> … <dn-1>``: state ``IDLE`` (no heartbeat
since boot), ``RUN`` or ``TRIP`` (the watchdog turned everything off); faults a hex bit
mask (:data:`FAULTS`); trips and errors count since boot (mod 65536); then every
channel's duty. ``E <seq|-> <code>``: a line refused, ``code`` one of :data:`ERRORS`.
The device accepts ``D`` only in ``RUN``; ``wd_ms`` after the last ``H`` it turns every
channel off by itself and says ``S 0 TRIP …``.

The device's logic is in ``examples/firmware/lpm_heater/heater_proto.c``; its mirror in
Python is :class:`rt_estimator.rig.heater_device.DeviceLogic`, and a test feeds both the
same bytes.
"""

from __future__ import annotations

from typing import NamedTuple

__all__ = [
    "DUTY_MAX",
    "ERRORS",
    "FAULTS",
    "MAX_DEVICE_LINE",
    "MAX_HOST_LINE",
    "PROTOCOL",
    "Ack",
    "DeviceError",
    "DeviceStatus",
    "LineError",
    "LineSplitter",
    "Version",
    "all_off",
    "checksum",
    "frame",
    "heartbeat",
    "identify",
    "parse_device_line",
    "set_duty",
    "unframe",
]

PROTOCOL = 1
MAX_HOST_LINE = 40
"""Longest host line the firmware takes, newline excluded (``D 65535 7 1000*XX`` is 17)."""
MAX_DEVICE_LINE = 160
"""Longest line a device may send, newline excluded (a status of 16 channels is ≈ 110)."""
DUTY_MAX = 1000
"""The firmware's duty resolution: per mille. A device reports its own in ``V``."""
SEQ_MAX = 65535
STATES = ("IDLE", "RUN", "TRIP")
ERRORS = {
    "LONG": "line longer than the device's buffer",
    "CHAR": "a byte that is not printable ASCII",
    "CRC": "missing or wrong checksum",
    "CMD": "unknown command",
    "ARG": "wrong number or form of fields, or a value out of range",
    "CH": "no such channel",
    "WD": "refused: the watchdog is not armed (send H first)",
}
FAULTS = {
    0x01: "reset by the MCU watchdog after the firmware hung",
    0x02: "reset by brown-out (the board's supply dipped)",
    0x04: "serial receive overrun (bytes lost)",
}


class LineError(ValueError):
    """A line that is not a valid protocol line; ``reason`` names the kind, for counters."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


def checksum(body: bytes) -> int:
    """XOR of the bytes."""
    x = 0
    for b in body:
        x ^= b
    return x


def frame(body: str) -> bytes:
    """``body*XX\\n`` as bytes, ready to write."""
    raw = body.encode("ascii")
    return b"%s*%02X\n" % (raw, checksum(raw))


def unframe(line: bytes) -> str:
    """The body of a framed line (without newline); :class:`LineError` if it is not one."""
    if any(b < 0x20 or b > 0x7E for b in line):
        raise LineError("charset", f"not printable ASCII: {line[:40]!r}")
    if len(line) < 4 or line[-3:-2] != b"*":
        raise LineError("checksum", f"no checksum: {line[:40]!r}")
    body, tail = line[:-3], line[-2:]
    try:
        want = int(tail, 16)
    except ValueError:
        raise LineError("checksum", f"bad checksum digits: {line[:40]!r}") from None
    if checksum(body) != want:
        raise LineError("checksum", f"checksum mismatch: {line[:40]!r}")
    return body.decode("ascii")


class LineSplitter:
    """Bytes in, complete lines out; a line over ``max_len`` becomes one ``LineError``.

    Carriage returns are dropped and empty lines skipped, so CRLF and a stray newline
    cost nothing; an overlong line is discarded up to its newline, whatever it holds.
    """

    def __init__(self, max_len: int = MAX_DEVICE_LINE) -> None:
        self.max_len = max_len
        self._buf = bytearray()
        self._overflow = False

    def feed(self, data: bytes) -> list[bytes | LineError]:
        out: list[bytes | LineError] = []
        start = 0
        while True:
            nl = data.find(b"\n", start)
            piece = data[start:] if nl < 0 else data[start:nl]
            piece = piece.replace(b"\r", b"")
            if not self._overflow:
                self._buf += piece
                if len(self._buf) > self.max_len:
                    self._overflow = True
                    self._buf.clear()
            if nl < 0:
                return out
            if self._overflow:
                out.append(LineError("overlong", f"line over {self.max_len} bytes"))
            elif self._buf:
                out.append(bytes(self._buf))
            self._buf.clear()
            self._overflow = False
            start = nl + 1


# ---- host → device --------------------------------------------------------------------------


def identify(seq: int) -> bytes:
    return frame(f"I {seq}")


def heartbeat(seq: int) -> bytes:
    return frame(f"H {seq}")


def set_duty(seq: int, channel: int, duty: int) -> bytes:
    return frame(f"D {seq} {channel} {duty}")


def all_off(seq: int) -> bytes:
    return frame(f"O {seq}")


# ---- device → host --------------------------------------------------------------------------


class Version(NamedTuple):
    """``V``: who the device is. ``seq`` 0 is the boot banner."""

    seq: int
    protocol: int
    firmware: str
    channels: int
    watchdog_ms: int
    duty_max: int


class DeviceStatus(NamedTuple):
    """``S``: the device's state and every channel's duty. ``seq`` 0: said unasked."""

    seq: int
    state: str
    faults: int
    trips: int
    errors: int
    duties: tuple[int, ...]


class Ack(NamedTuple):
    """``A``: a ``D`` applied."""

    seq: int
    channel: int
    duty: int


class DeviceError(NamedTuple):
    """``E``: a host line refused (``seq`` None when the line was too broken to say)."""

    seq: int | None
    code: str


DeviceLine = Version | DeviceStatus | Ack | DeviceError


def _uint(text: str, what: str, hi: int = SEQ_MAX) -> int:
    if not (text.isdigit() and text.isascii() and len(text) <= 5) or int(text) > hi:
        raise LineError("fields", f"bad {what} {text!r}")
    return int(text)


def parse_device_line(line: bytes) -> DeviceLine:
    """A framed device line (no newline) → its message; :class:`LineError` if it is not one."""
    fields = unframe(line).split(" ")
    kind, args = fields[0], fields[1:]
    if kind == "V" and len(args) == 6:
        seq, proto, fw, n, wd, dmax = args
        if not fw:
            raise LineError("fields", "empty firmware name")
        return Version(
            _uint(seq, "seq"),
            _uint(proto, "protocol"),
            fw,
            _uint(n, "channel count", 64),
            _uint(wd, "watchdog"),
            _uint(dmax, "duty_max"),
        )
    if kind == "S" and len(args) >= 5:
        seq, state, faults, trips, errors, *duties = args
        if state not in STATES:
            raise LineError("fields", f"bad state {state!r}")
        if not (len(faults) == 2 and all(c in "0123456789ABCDEFabcdef" for c in faults)):
            raise LineError("fields", f"bad faults {faults!r}")
        return DeviceStatus(
            _uint(seq, "seq"),
            state,
            int(faults, 16),
            _uint(trips, "trips"),
            _uint(errors, "errors"),
            tuple(_uint(d, "duty") for d in duties),
        )
    if kind == "A" and len(args) == 3:
        return Ack(_uint(args[0], "seq"), _uint(args[1], "channel", 64), _uint(args[2], "duty"))
    if kind == "E" and len(args) == 2:
        seq = None if args[0] == "-" else _uint(args[0], "seq")
        if args[1] not in ERRORS:
            raise LineError("fields", f"unknown error code {args[1]!r}")
        return DeviceError(seq, args[1])
    if kind in ("V", "S", "A", "E"):
        raise LineError("fields", f"wrong number of fields in {kind!r} line: {line[:60]!r}")
    raise LineError("unknown", f"unknown device line {line[:60]!r}")
