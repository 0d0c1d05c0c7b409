"""A heater board without the board: the firmware's logic, and that logic on a pseudo-terminal.

:class:`DeviceLogic` mirrors ``examples/firmware/lpm_heater/heater_proto.c`` statement for
statement (a test feeds both the same bytes, random ones included, and compares every
byte they answer). :class:`PtyDevice` runs it behind a pseudo-terminal, so the bridge
opens a real tty with pyserial exactly as it opens the board, and a test can do to it
what happens on a bench: unplug and replug it, make it slow or silent, have it send
garbage, let its watchdog trip. ``rt-estimator heater-bridge emulate`` runs one.
"""

from __future__ import annotations

import contextlib
import heapq
import logging
import os
import select
import threading
import time
import tty
from collections.abc import Callable
from pathlib import Path

from .heater_protocol import DUTY_MAX, MAX_HOST_LINE, PROTOCOL, checksum

__all__ = ["FIRMWARE", "DeviceLogic", "PtyDevice"]

log = logging.getLogger(__name__)

FIRMWARE = "lpm-heater-1.0.0"
MAX_CHANNELS = 8
_STATES = ("IDLE", "RUN", "TRIP")
_IDLE, _RUN, _TRIP = 0, 1, 2
_MAX_TOKENS = 5


def _parse_uint(tok: bytes, hi: int) -> int | None:
    if not 1 <= len(tok) <= 5 or any(c < 0x30 or c > 0x39 for c in tok):
        return None
    v = int(tok)
    return v if v <= hi else None


def _hex_digit(c: int) -> int:
    for base, lo, hi in ((0, 0x30, 0x39), (10, 0x41, 0x46), (10, 0x61, 0x66)):
        if lo <= c <= hi:
            return base + c - lo
    return -1


class DeviceLogic:
    """The firmware's protocol core: bytes and ms in, lines out, duties held.

    ``write`` gets every line the device sends (newline included); ``on_duty`` every
    change of a channel's output, as the gate pins would see it.
    """

    def __init__(
        self,
        channels: int = 4,
        watchdog_ms: int = 1000,
        *,
        faults: int = 0,
        write: Callable[[bytes], None] | None = None,
        on_duty: Callable[[int, int], None] | None = None,
    ) -> None:
        self.write = write or (lambda line: None)
        self.on_duty = on_duty or (lambda ch, duty: None)
        self.n_channels = min(channels, MAX_CHANNELS)
        self.watchdog_ms = watchdog_ms & 0xFFFF
        self.faults = faults & 0xFF
        self.state = _IDLE
        self.last_heartbeat_ms = 0
        self.trips = 0
        self.errors = 0
        self.duties = [0] * self.n_channels
        self._buf = bytearray()
        self._overflow = False
        self._all_off()
        self._send_version(0)

    @property
    def state_name(self) -> str:
        return _STATES[self.state]

    # ---- output ----

    def _send(self, body: str) -> None:
        raw = body.encode("ascii")
        self.write(b"%s*%02X\n" % (raw, checksum(raw)))

    @staticmethod
    def _seq(seq: int) -> str:
        return "-" if seq < 0 else str(seq)

    def _send_version(self, seq: int) -> None:
        self._send(
            f"V {self._seq(seq)} {PROTOCOL} {FIRMWARE} {self.n_channels} "
            f"{self.watchdog_ms} {DUTY_MAX}"
        )

    def _send_status(self, seq: int) -> None:
        duties = "".join(f" {d}" for d in self.duties)
        self._send(
            f"S {self._seq(seq)} {_STATES[self.state]} {self.faults:02X} {self.trips} "
            f"{self.errors}{duties}"
        )

    def _send_error(self, seq: int, code: str) -> None:
        self.errors = (self.errors + 1) & 0xFFFF
        self._send(f"E {self._seq(seq)} {code}")

    # ---- the heaters ----

    def _all_off(self) -> None:
        for i in range(self.n_channels):
            self.duties[i] = 0
            self.on_duty(i, 0)

    def tick(self, now_ms: int) -> None:
        if self.state == _RUN and (now_ms - self.last_heartbeat_ms) & 0xFFFFFFFF >= (
            self.watchdog_ms
        ):
            self._all_off()
            self.state = _TRIP
            self.trips = (self.trips + 1) & 0xFFFF
            self._send_status(0)

    # ---- the parser ----

    def feed(self, data: bytes, now_ms: int) -> None:
        """Bytes received at ``now_ms`` (the firmware takes them one at a time)."""
        for byte in data:
            if byte == 0x0D:
                continue
            if byte == 0x0A:
                if self._overflow:
                    self._send_error(-1, "LONG")
                elif self._buf:
                    self._handle_line(bytes(self._buf), now_ms & 0xFFFFFFFF)
                self._buf.clear()
                self._overflow = False
                continue
            if self._overflow:
                continue
            if len(self._buf) == MAX_HOST_LINE:
                self._overflow = True
                continue
            self._buf.append(byte)

    def _handle_line(self, b: bytes, now_ms: int) -> None:
        n = len(b)
        if any(c < 0x20 or c > 0x7E for c in b):
            return self._send_error(-1, "CHAR")
        if n < 4 or b[n - 3] != 0x2A:
            return self._send_error(-1, "CRC")
        hi, lo = _hex_digit(b[n - 2]), _hex_digit(b[n - 1])
        body = n - 3
        if hi < 0 or lo < 0 or checksum(b[:body]) != (hi << 4) | lo:
            return self._send_error(-1, "CRC")
        toks = b[:body].split(b" ")
        ntok = len(toks)
        seq = -1
        if ntok >= 2 and (v := _parse_uint(toks[1], 65535)) is not None:
            seq = v
        cmd = b[0:1]
        if len(toks[0]) != 1 or cmd not in (b"I", b"H", b"D", b"O"):
            return self._send_error(seq, "CMD")
        if seq < 0 or ntok != (4 if cmd == b"D" else 2):
            return self._send_error(seq, "ARG")
        if cmd == b"I":
            return self._send_version(seq)
        if cmd == b"H":
            self.last_heartbeat_ms = now_ms
            self.state = _RUN
            return self._send_status(seq)
        if cmd == b"O":
            self._all_off()
            return self._send_status(seq)
        ch = _parse_uint(toks[2], 255)
        if ch is None:
            return self._send_error(seq, "ARG")
        if ch >= self.n_channels:
            return self._send_error(seq, "CH")
        duty = _parse_uint(toks[3], DUTY_MAX)
        if duty is None:
            return self._send_error(seq, "ARG")
        if self.state != _RUN:
            return self._send_error(seq, "WD")
        self.duties[ch] = duty
        self.on_duty(ch, duty)
        self._send(f"A {seq} {ch} {duty}")
        return None


class PtyDevice:
    """:class:`DeviceLogic` behind a pseudo-terminal, reachable at the symlink ``link``.

    Like ``socat pty,link=…``: the bridge opens ``link`` as it would open
    ``/dev/serial/by-id/…``. Faults to inject, any time:

    - :meth:`unplug` closes the pty and removes the link (the port vanishes); :meth:`plug`
      brings a new one up at the same link, with the board reset as a USB replug does;
    - ``reply_delay_s``: every line the device sends goes out that much later (slow device);
    - ``silent``: it hears and obeys but never answers (its TX line is cut);
    - :meth:`inject` sends raw bytes, e.g. garbage, to the host.

    ``received`` lists every line it got, with the wall-clock ns it arrived; ``duty_log``
    every change of a gate, with its time.
    """

    def __init__(
        self,
        link: str | os.PathLike[str],
        *,
        channels: int = 4,
        watchdog_ms: int = 1000,
        reply_delay_s: float = 0.0,
        silent: bool = False,
    ) -> None:
        self.link = Path(link)
        self.channels, self.watchdog_ms = channels, watchdog_ms
        self.reply_delay_s = reply_delay_s
        self.silent = silent
        self.received: list[tuple[int, bytes]] = []
        self.duty_log: list[tuple[int, int, int]] = []
        """(wall-clock ns, channel, duty) of every change of a gate."""
        self.boots = 0
        self.lock = threading.Lock()
        self.logic: DeviceLogic
        self._master: int | None = None
        self._slave: int | None = None
        self._outbox: list[tuple[float, int, bytes]] = []
        self._n_out = 0
        self._lines = bytearray()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = time.monotonic()

    # ---- life ----

    def __enter__(self) -> PtyDevice:
        self.plug()
        self._thread = threading.Thread(target=self._run, name="pty-device", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)
        self.unplug()

    def plug(self) -> None:
        """A fresh pty at ``link`` and a freshly booted board (all off, banner sent)."""
        with self.lock:
            master, slave = os.openpty()
            tty.setraw(slave)
            os.set_blocking(master, False)
            tmp = self.link.with_name(f".{self.link.name}.{os.getpid()}")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            tmp.symlink_to(os.ttyname(slave))
            tmp.replace(self.link)
            self._master, self._slave = master, slave
            self._outbox.clear()
            self._lines.clear()
            self.boots += 1
            self.logic = DeviceLogic(
                self.channels, self.watchdog_ms, write=self._queue, on_duty=self._gate
            )

    def unplug(self) -> None:
        """The port vanishes: pty closed, link removed. The board loses power: all off."""
        with self.lock:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()
            for fd in (self._master, self._slave):
                if fd is not None:
                    with contextlib.suppress(OSError):
                        os.close(fd)
            self._master = self._slave = None
            if hasattr(self, "logic"):
                for ch, d in enumerate(self.logic.duties):
                    if d:
                        self._gate(ch, 0)
                self.logic.duties = [0] * self.logic.n_channels

    @property
    def plugged(self) -> bool:
        return self._master is not None

    # ---- what a test looks at ----

    @property
    def duties(self) -> list[int]:
        with self.lock:
            return list(self.logic.duties)

    @property
    def state(self) -> str:
        with self.lock:
            return self.logic.state_name

    def lines(self, kind: bytes | None = None) -> list[bytes]:
        """The host lines received (their bodies), optionally only one command letter."""
        with self.lock:
            got = [line for _, line in self.received]
        return [g for g in got if kind is None or g[:1] == kind]

    def inject(self, data: bytes) -> None:
        """Raw bytes to the host, now, bypassing the protocol (garbage, a half line, …)."""
        with self.lock:
            if self._master is not None:
                os.write(self._master, data)

    # ---- the loop ----

    def _now_ms(self) -> int:
        return int((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF

    def _queue(self, line: bytes) -> None:  # called by the logic, lock held
        if self.silent:
            return
        heapq.heappush(self._outbox, (time.monotonic() + self.reply_delay_s, self._n_out, line))
        self._n_out += 1

    def _gate(self, ch: int, duty: int) -> None:  # lock held
        self.duty_log.append((time.time_ns(), ch, duty))

    def _run(self) -> None:
        while not self._stop.is_set():
            with self.lock:
                fd = self._master
                timeout = 0.005 if self.logic.state == _RUN else 0.05
                if self._outbox:
                    timeout = min(timeout, max(0.0, self._outbox[0][0] - time.monotonic()))
            if fd is None:
                self._stop.wait(0.01)
                continue
            try:
                ready, _, _ = select.select([fd], [], [], timeout)
            except (OSError, ValueError):  # unplugged under our feet
                continue
            with self.lock:
                if self._master != fd:
                    continue
                if ready:
                    try:
                        data = os.read(fd, 4096)
                    except BlockingIOError:
                        data = b""
                    except OSError:  # EIO: nobody has the tty open
                        data = b""
                    if data:
                        self._record(data)
                        self.logic.feed(data, self._now_ms())
                self.logic.tick(self._now_ms())
                self._flush()

    def _record(self, data: bytes) -> None:
        t = time.time_ns()
        self._lines += data
        while (nl := self._lines.find(b"\n")) >= 0:
            line = bytes(self._lines[:nl]).replace(b"\r", b"")
            del self._lines[: nl + 1]
            if line:
                self.received.append((t, line))

    def _flush(self) -> None:
        now = time.monotonic()
        while self._outbox and self._outbox[0][0] <= now and self._master is not None:
            _, _, line = heapq.heappop(self._outbox)
            try:
                os.write(self._master, line)
            except OSError:
                return
