"""The heater bridge: HeaterCommands on the bus → duties on a heater board over serial.

One process per board. It hears ``lpm/<pouch>/heater`` (the actuator's commands: every
transition plus a heartbeat every 0.5 s), maps each pouch to a channel of the board and
writes the duty as one line of the heater protocol (:mod:`.heater_protocol`). Three
layers keep a heater from staying on when something dies:

- **bus dead-man**: a channel whose pouch has sent nothing for ``deadman_s`` (2 s, as the
  twin's) is turned off by the bridge, until commands come back;
- **OFF on exit**: however :meth:`HeaterBridge.run` ends (SIGINT, SIGTERM, an exception, a
  device that does not match the config), its last line to the board is ``O`` (all off);
- **device watchdog**: the bridge sends a heartbeat every ``heartbeat_s`` whether or not
  commands arrive; the board turns every channel off by itself ``wd_ms`` after the last
  one, which covers a bridge that is SIGKILLed, hangs, or loses its USB cable.

A command is written to the port from the thread that receives it (no hop through
another queue): that is the latency path. One other thread owns the link: opening and
reopening the port, identifying the board, heartbeats, reading and checking what the
board says (its status lines put back any duty it lost, e.g. after a watchdog trip), the
dead-man and the status published on ``lpm/@heater/<name>/status`` once a second.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import select
import threading
import time
import tomllib
from collections import Counter
from pathlib import Path
from typing import Annotated

import msgspec
import zenoh

from ..bus.keys import heater_bridge_key, parse_key
from ..bus.messages import (
    HeaterBridgeStatus,
    HeaterChannel,
    HeaterCommand,
    Latency,
    MessageError,
    decode,
    encode,
)
from ..bus.session import BusOptions, open_session
from ..estimation.config import BusConfig, ConfigError
from ..ops import startup
from ..ops.logs import RateLimitedLog
from ..ops.sdnotify import Notifier
from ..ops.watchdog import Heartbeat, Watchdog
from . import heater_protocol as hp

__all__ = [
    "DeviceMismatch",
    "HeaterBridge",
    "HeaterConfig",
    "load_heater_config",
]

log = logging.getLogger(__name__)

_NAME_RE = re.compile(r"^[A-Za-z0-9_-]+$")
IDENTIFY_RESEND_S = 0.5
"""An Uno reboots when its port opens and its bootloader, not the sketch, hears the first
bytes: ``I`` is repeated until the board answers (or its boot banner comes)."""
OFF_CONFIRM_S = 0.5
"""How long the bridge waits on exit for the board to confirm all off."""
COUNTERS = (
    "commands", "malformed", "wrong_key", "unknown_pouch", "dropped", "offline", "deadman",
    "device_error", "no_reply", "no_ack", "reconnects", "open_failed", "resync",
    "device_trip", "device_reset", "line_checksum", "line_charset", "line_overlong",
    "line_fields", "line_unknown", "internal_error",
)  # fmt: skip
"""Every counter in the status, all present from the start (0 until it happens)."""


class DeviceMismatch(RuntimeError):
    """The board answered but cannot serve this config (protocol, channels, watchdog)."""


# ---- configuration ----------------------------------------------------------------------------


Positive = Annotated[float, msgspec.Meta(gt=0)]


class HeaterConfig(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """The ``[heater]`` section of a bridge's TOML (``examples/heater.toml``); flags win."""

    port: str | None = None
    """The board's serial port; prefer ``/dev/serial/by-id/…``, which survives a replug."""
    baud: int = 115200
    name: str = "heater"
    """Bridge name on the bus: ``lpm/@heater/<name>``."""
    key: str = "lpm/*/heater"
    """Heater commands to hear; with several boards, narrow it (``lpm/gripper-*/heater``)."""
    channels: dict[str, int] = {}
    """Pouch → channel of the board, e.g. ``{gripper-L = 0, gripper-R = 1}``."""
    deadman_s: Positive = 2.0
    heartbeat_s: Positive = 0.2
    reply_timeout_s: Positive = 1.0
    """The board said nothing valid for this long: it is dropped and reopened."""
    identify_timeout_s: Positive = 3.0
    reconnect_s: Positive = 1.0
    """Time between attempts to (re)open the port."""
    status_period_s: Positive = 1.0

    def check(self) -> HeaterConfig:
        """Raise :class:`ConfigError` saying what is wrong; return self when nothing is."""
        if not self.port:
            raise ConfigError("no serial port: give --port DEV or `port` in [heater]")
        if not _NAME_RE.match(self.name):
            raise ConfigError(f"invalid bridge name {self.name!r}: expected [A-Za-z0-9_-]+")
        if not self.channels:
            raise ConfigError("no channels: give --channel POUCH=CH or `channels` in [heater]")
        for pouch, ch in self.channels.items():
            if not _NAME_RE.match(pouch):
                raise ConfigError(f"invalid pouch id {pouch!r}: expected [A-Za-z0-9_-]+")
            if not 0 <= ch < 64:
                raise ConfigError(f"channel of {pouch!r} must be 0 … 63, got {ch}")
        dup = [c for c, n in Counter(self.channels.values()).items() if n > 1]
        if dup:
            raise ConfigError(f"channel {dup[0]} is given to more than one pouch")
        if self.heartbeat_s >= self.deadman_s:
            raise ConfigError("heartbeat_s must be shorter than deadman_s")
        return self


class _File(msgspec.Struct, forbid_unknown_fields=True):
    heater: HeaterConfig = msgspec.field(default_factory=HeaterConfig)
    bus: BusConfig | None = None


def load_heater_config(path: str | Path | None) -> tuple[HeaterConfig, BusConfig | None]:
    """The ``[heater]`` and optional ``[bus]`` sections of a TOML file (defaults without one)."""
    if path is None:
        return HeaterConfig(), None
    try:
        raw = tomllib.loads(Path(path).read_text())
        f = msgspec.convert(raw, _File)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not TOML: {exc}") from None
    except msgspec.ValidationError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return f.heater, f.bus


# ---- the bridge -------------------------------------------------------------------------------


class _Channel:
    __slots__ = ("device", "index", "last_heard", "last_seq", "pouch", "sent", "sent_at",
                 "tripped", "wanted")  # fmt: skip

    def __init__(self, pouch: str, index: int) -> None:
        self.pouch, self.index = pouch, index
        self.wanted = 0.0
        self.last_heard: float | None = None
        self.last_seq: int | None = None
        self.tripped = False
        self.sent: int | None = None
        """Units last written on this link (None: nothing yet on this link)."""
        self.sent_at = 0.0
        self.device: int | None = None


class _Link:
    """One open port and what we know of the board behind it."""

    def __init__(self, port, now: float) -> None:
        self.port = port
        self.fd = port.fileno()
        self.splitter = hp.LineSplitter()
        self.opened = now
        self.last_identify = -1e9
        self.last_rx = now
        self.version: hp.Version | None = None
        self.status: hp.DeviceStatus | None = None
        self.next_heartbeat = now
        self.heartbeats: dict[int, float] = {}
        self.acks: dict[int, tuple[float, int, int]] = {}
        self.broken: str | None = None

    @property
    def ready(self) -> bool:
        return self.version is not None


class HeaterBridge:
    """Drive one heater board from the bus until ``stop``; every heater OFF at the end."""

    def __init__(self, config: HeaterConfig, bus: BusOptions | None = None) -> None:
        self.config = config.check()
        self.bus = bus or BusOptions()
        self.channels = {p: _Channel(p, ch) for p, ch in config.channels.items()}
        self.counts: Counter[str] = Counter(dict.fromkeys(COUNTERS, 0))
        self.last_error: str | None = None
        self.started = time.monotonic()
        self._lock = threading.Lock()
        self._link: _Link | None = None
        self._connected_once = False
        self._closing = False
        self._seq = 0
        self._latency_ns: list[int] = []
        self._rate_log = RateLimitedLog(log)
        self._retry_at = 0.0
        self._link_beat, self._command_beat = Heartbeat("link"), Heartbeat("commands")

    # ---- lifecycle ----

    def run(self, stop: threading.Event, notifier: Notifier | None = None) -> int:
        """Serve until ``stop`` is set; raise what went wrong after turning every heater off.

        Under systemd (``Type=notify``) it says READY once it hears the bus, and pets the
        watchdog while both its loops move (:mod:`..ops.watchdog`).
        """
        cfg = self.config
        notifier = notifier or Notifier()
        watchdog = Watchdog(notifier, (self._link_beat, self._command_beat))
        with open_session(self.bus) as session:
            sub = session.declare_subscriber(cfg.key, zenoh.handlers.RingChannel(256))
            pub = session.declare_publisher(heater_bridge_key(cfg.name, "status"))
            token = session.liveliness().declare_token(heater_bridge_key(cfg.name))
            worker = threading.Thread(
                target=self._commands_loop, args=(sub,), name="heater-commands", daemon=True
            )
            worker.start()
            log.info("heater bridge %r: %s → %s", cfg.name, cfg.key, cfg.port)
            serves = f"driving {cfg.key} of {', '.join(sorted(cfg.channels))} on {cfg.port}"
            startup.ready("heater-bridge", session, f"{serves} as {cfg.name!r}")
            notifier.ready(f"heater bridge {cfg.name}: {cfg.key} → {cfg.port}")
            watchdog.start()
            try:
                self._link_loop(stop, pub)
            finally:
                notifier.stopping()
                watchdog.stop()
                self._shutdown()
                with contextlib.suppress(zenoh.ZError):
                    pub.put(encode(self.status()))
                token.undeclare()
        worker.join(2)  # closing the session ended its recv()
        log.info("heater bridge %r stopped, heaters off", cfg.name)
        return 0

    def _shutdown(self) -> None:
        """OFF: no more commands reach the board, then ``O``, confirmed if it answers."""
        with self._lock:
            self._closing = True
            for c in self.channels.values():
                c.wanted = 0.0
            link = self._link
            if link is None:
                return
            seq = self._write(link, "O")
        confirmed = False
        deadline = time.monotonic() + min(OFF_CONFIRM_S, self.config.reply_timeout_s)
        with contextlib.suppress(Exception):
            while not confirmed and time.monotonic() < deadline and link.broken is None:
                if select.select([link.fd], [], [], 0.02)[0]:
                    data = link.port.read(4096)
                    for item in link.splitter.feed(data):
                        msg = self._parse(item)
                        confirmed |= isinstance(msg, hp.DeviceStatus) and msg.seq == seq
        with self._lock:
            self._close(link)
        if confirmed:
            log.info("the board confirmed every heater off")
        else:
            wd = f"{link.version.watchdog_ms} ms" if link.version else "soon"
            log.warning("the board did not confirm all off: its watchdog turns them off %s "
                        "after the last heartbeat", wd)  # fmt: skip

    # ---- the latency path: commands in, lines out ----

    def _commands_loop(self, sub) -> None:
        beat = self._command_beat
        while True:
            beat.idle()
            try:
                sample = sub.recv()
            except zenoh.ZError:
                return
            beat.busy()
            t0 = time.perf_counter_ns()
            try:
                self._on_command(str(sample.key_expr), sample.payload.to_bytes(), t0)
            except Exception:  # a bug must not stop the heaters' bridge: count, log, go on
                with self._lock:
                    self.counts["internal_error"] += 1
                log.exception("handling a heater command failed")

    def _on_command(self, key_expr: str, payload: bytes, t0_ns: int) -> None:
        parsed = parse_key(key_expr)
        if parsed is None or parsed[1] != "heater":
            return self._reject("wrong_key", "not a heater key: %s", key_expr)
        pouch = parsed[0]
        ch = self.channels.get(pouch)
        if ch is None:
            return self._reject("unknown_pouch", "no channel for pouch %r (ignored)", pouch)
        try:
            cmd = decode(HeaterCommand, payload)
        except MessageError as exc:
            return self._reject("malformed", "%s: %s", key_expr, exc)
        if cmd.pouch != pouch:
            return self._reject("wrong_key", "command for %r on %s: rejected", cmd.pouch, key_expr)
        now = time.monotonic()
        with self._lock:
            self.counts["commands"] += 1
            if ch.last_seq is not None and cmd.seq > ch.last_seq + 1:
                self.counts["dropped"] += cmd.seq - ch.last_seq - 1
            ch.last_seq = cmd.seq
            ch.last_heard = now
            if ch.tripped:
                ch.tripped = False
                log.info("%s: heater commands again", pouch)
            if self._closing:
                return None
            ch.wanted = cmd.level
            link = self._link
            if link is None or not link.ready:
                self.counts["offline"] += 1
                return None
            if self._send_duty(link, ch):
                self._latency_ns.append(time.perf_counter_ns() - t0_ns)
        return None

    def _reject(self, reason: str, msg: str, *args) -> None:
        with self._lock:
            self.counts[reason] += 1
        self._rate_log.warning(reason, f"heater command rejected ({reason}): {msg}", *args)

    def _units(self, level: float, link: _Link) -> int:
        dmax = link.version.duty_max if link.version else hp.DUTY_MAX
        return min(dmax, max(0, round(level * dmax)))

    def _send_duty(self, link: _Link, ch: _Channel, force: bool = False) -> bool:
        """Write ``D`` if the wanted duty differs from what this link last got (lock held)."""
        units = self._units(ch.wanted, link)
        if units == ch.sent and not force:
            return False
        seq = self._write(link, "D", ch.index, units)
        ch.sent, ch.sent_at = units, time.monotonic()
        link.acks[seq] = (ch.sent_at, ch.index, units)
        return True

    def _write(self, link: _Link, kind: str, *args: int) -> int:
        """One line to the board (lock held); a failure marks the link broken. Its seq."""
        self._seq = self._seq % hp.SEQ_MAX + 1
        line = hp.frame(" ".join([kind, str(self._seq), *map(str, args)]))
        if link.broken is None:
            try:
                # os.write on pyserial's non-blocking fd: a line fits the tty buffer unless
                # the board stopped reading; pyserial's write (select, timeout) takes the rest.
                try:
                    n = os.write(link.fd, line)
                except BlockingIOError:
                    n = 0
                if n < len(line):
                    link.port.write(line[n:])
            except Exception as exc:  # SerialException, SerialTimeoutException, OSError
                link.broken = f"write failed: {exc}"
        return self._seq

    # ---- the link: open, identify, heartbeat, read, dead-man, status ----

    def _link_loop(self, stop: threading.Event, pub) -> None:
        cfg = self.config
        next_status = time.monotonic()
        while not stop.is_set():
            self._link_beat.busy()  # a polling loop: one turn is one item
            now = time.monotonic()
            if now >= next_status:
                next_status = max(next_status + cfg.status_period_s, now)
                with contextlib.suppress(zenoh.ZError):
                    pub.put(encode(self.status()))
            self._deadman(now)
            link = self._link
            if link is None:
                if now >= self._retry_at:
                    self._open(now)
                else:
                    stop.wait(min(0.05, self._retry_at - now, next_status - now))
                continue
            if link.broken is not None:
                self._drop(link, link.broken, "device_error")
                continue
            self._keep_alive(link, now)
            if self._link is not link:  # given up on: closed
                continue
            wait = min(0.05, link.next_heartbeat - now, next_status - now)
            try:
                ready = select.select([link.fd], [], [], max(0.0, wait))[0]
                data = link.port.read(4096) if ready else b""
            except Exception as exc:  # the port vanished: SerialException, OSError, EBADF
                self._drop(link, f"read failed: {exc}", "device_error")
                continue
            for item in link.splitter.feed(data):
                self._on_line(link, item)

    def _open(self, now: float) -> None:
        import serial

        cfg = self.config
        self._retry_at = now + cfg.reconnect_s
        try:
            port = serial.Serial(cfg.port, cfg.baud, timeout=0, write_timeout=0.5, exclusive=True)
            port.reset_input_buffer()
        except (serial.SerialException, OSError, ValueError) as exc:
            self.counts["open_failed"] += 1
            self.last_error = f"cannot open {cfg.port}: {exc}"
            self._rate_log.warning("open", "%s (retrying every %g s)", self.last_error,
                                   cfg.reconnect_s)  # fmt: skip
            return
        with self._lock:
            self._link = _Link(port, now)
        log.info("opened %s, identifying the board", cfg.port)

    def _keep_alive(self, link: _Link, now: float) -> None:
        cfg = self.config
        with self._lock:
            if not link.ready:
                if now - link.opened > cfg.identify_timeout_s:
                    self.counts["no_reply"] += 1
                    reason = f"no answer to identify within {cfg.identify_timeout_s:g} s"
                    return self._drop_locked(link, reason)
                if now - link.last_identify >= IDENTIFY_RESEND_S:
                    link.last_identify = now
                    self._write(link, "I")
                return None
            if now - link.last_rx > cfg.reply_timeout_s:
                self.counts["no_reply"] += 1
                return self._drop_locked(link, f"board silent for {cfg.reply_timeout_s:g} s")
            if now >= link.next_heartbeat:
                link.next_heartbeat = max(link.next_heartbeat + cfg.heartbeat_s, now)
                link.heartbeats[self._write(link, "H")] = now
            late = [s for s, (t, _, _) in link.acks.items() if now - t > cfg.reply_timeout_s]
            for s in late:
                del link.acks[s]
                self.counts["no_ack"] += 1
            for s in [s for s, t in link.heartbeats.items() if now - t > cfg.reply_timeout_s]:
                del link.heartbeats[s]
        return None

    def _deadman(self, now: float) -> None:
        with self._lock:
            for c in self.channels.values():
                heard = c.last_heard
                if c.wanted > 0 and heard is not None and now - heard > self.config.deadman_s:
                    c.wanted, c.tripped = 0.0, True
                    self.counts["deadman"] += 1
                    log.warning("%s: no heater command for %.1f s: channel %d off",
                                c.pouch, self.config.deadman_s, c.index)  # fmt: skip
                    if self._link is not None and self._link.ready:
                        self._send_duty(self._link, c)

    def _drop(self, link: _Link, reason: str, counter: str | None = None) -> None:
        with self._lock:
            if counter:
                self.counts[counter] += 1
            self._drop_locked(link, reason)

    def _drop_locked(self, link: _Link, reason: str) -> None:
        """Give up on this link: ``O`` if it can still take it, close, reopen later."""
        if link.broken is None:
            self._write(link, "O")
        self._close(link)
        self.last_error = reason
        self._retry_at = time.monotonic() + self.config.reconnect_s
        log.warning("heater board on %s: %s; heaters off, reconnecting", self.config.port, reason)

    def _close(self, link: _Link) -> None:
        with contextlib.suppress(Exception):
            link.port.close()
        if self._link is link:
            self._link = None
        for c in self.channels.values():
            c.sent = c.device = None

    # ---- what the board says ----

    def _parse(self, item: bytes | hp.LineError) -> hp.DeviceLine | None:
        """A device line, or None after counting and logging why it is not one."""
        try:
            if isinstance(item, hp.LineError):
                raise item
            return hp.parse_device_line(item)
        except hp.LineError as exc:
            reason = f"line_{exc.reason}"
            self.counts[reason] += 1
            self._rate_log.warning(reason, "bad line from the board (%s): %s", exc.reason, exc)
            return None

    def _on_line(self, link: _Link, item: bytes | hp.LineError) -> None:
        msg = self._parse(item)
        if msg is None:
            return
        now = time.monotonic()
        with self._lock:
            link.last_rx = now
            if isinstance(msg, hp.Version):
                self._on_version(link, msg)
            elif isinstance(msg, hp.DeviceStatus):
                self._on_status(link, msg)
            elif isinstance(msg, hp.Ack):
                want = link.acks.pop(msg.seq, None)
                if want is not None and (want[1], want[2]) != (msg.channel, msg.duty):
                    self.counts["device_error"] += 1
                    self.last_error = f"board applied {msg.duty} on {msg.channel}, not {want}"
            else:
                self.counts["device_error"] += 1
                link.acks.pop(msg.seq, None)
                self.last_error = f"board refused line {msg.seq}: {msg.code} " + (
                    f"({hp.ERRORS[msg.code]})"
                )
                self._rate_log.warning(f"E{msg.code}", "%s", self.last_error)

    def _on_version(self, link: _Link, v: hp.Version) -> None:
        cfg = self.config
        if link.ready and v.seq != 0:
            return  # an answer to a repeated I
        restarted = link.ready
        if restarted:
            self.counts["device_reset"] += 1
            self._rate_log.warning("reset", "the heater board restarted: driving it again")
        wrong = None
        if v.protocol != hp.PROTOCOL:
            wrong = f"the board speaks protocol {v.protocol}, this bridge {hp.PROTOCOL}"
        elif (top := max(cfg.channels.values())) >= v.channels:
            wrong = f"channel {top} is configured but the board has {v.channels} channels"
        elif cfg.heartbeat_s * 1000 > v.watchdog_ms / 2:
            wrong = (f"heartbeat_s {cfg.heartbeat_s:g} is too slow for the board's "
                     f"{v.watchdog_ms} ms watchdog (need at most half)")  # fmt: skip
        link.version = v
        if wrong:
            self._write(link, "O")
            self.last_error = wrong
            raise DeviceMismatch(f"{cfg.port}: {wrong} ({v.firmware})")
        now = time.monotonic()
        self._write(link, "O")
        link.heartbeats[self._write(link, "H")] = now
        link.next_heartbeat = now + cfg.heartbeat_s
        for c in self.channels.values():
            c.sent = None
            if c.wanted > 0:
                self._send_duty(link, c)
        if self._connected_once and not restarted:
            self.counts["reconnects"] += 1
        self._connected_once = True
        log.info("heater board ready on %s: %s, %d channels, watchdog %d ms", cfg.port,
                 v.firmware, v.channels, v.watchdog_ms)  # fmt: skip

    def _on_status(self, link: _Link, s: hp.DeviceStatus) -> None:
        prev = link.status
        link.status = s
        if s.seq == 0 and s.state == "TRIP":
            self.counts["device_trip"] += 1
            self._rate_log.warning("trip", "the board's watchdog tripped: heartbeats were late")
        for c in self.channels.values():
            c.device = s.duties[c.index] if c.index < len(s.duties) else None
        sent_at = link.heartbeats.pop(s.seq, None) if s.seq else None
        if not link.ready or sent_at is None:
            return
        for c in self.channels.values():  # put back what the board lost (a trip, a lost line)
            if c.sent_at < sent_at and c.device != self._units(c.wanted, link):
                self.counts["resync"] += 1
                self._send_duty(link, c, force=True)
        if prev is not None and s.faults & ~prev.faults:
            self._rate_log.warning("faults", "heater board faults: %s", _faults(s.faults))

    # ---- reports ----

    def status(self) -> HeaterBridgeStatus:
        with self._lock:
            link = self._link
            now = time.monotonic()
            v = link.version if link else None
            s = link.status if link and link.ready else None
            dmax = v.duty_max if v else hp.DUTY_MAX
            chans = [
                HeaterChannel(
                    pouch=c.pouch,
                    channel=c.index,
                    duty=c.wanted,
                    device_duty=None if c.device is None or s is None else c.device / dmax,
                    last_command_age_s=None if c.last_heard is None else now - c.last_heard,
                    deadman=c.tripped,
                )
                for c in self.channels.values()
            ]
            lat, self._latency_ns = self._latency_ns, []
            return HeaterBridgeStatus(
                name=self.config.name,
                t_ns=time.time_ns(),
                uptime_s=now - self.started,
                port=self.config.port or "",
                connected=bool(link and link.ready and link.broken is None),
                firmware=v.firmware if v else None,
                protocol=v.protocol if v else None,
                device_channels=v.channels if v else None,
                watchdog_ms=v.watchdog_ms if v else None,
                device_state=s.state if s else None,
                device_faults=_faults(s.faults) if s else [],
                device_trips=s.trips if s else None,
                channels=chans,
                counts=dict(self.counts),
                latency=_latency(lat),
                last_error=self.last_error,
            )


def _faults(bits: int) -> list[str]:
    return [text for bit, text in hp.FAULTS.items() if bits & bit] + (
        [f"unknown fault bits {bits & ~sum(hp.FAULTS):#04x}"] if bits & ~sum(hp.FAULTS) else []
    )


def _latency(ns: list[int]) -> Latency:
    if not ns:
        return Latency()
    us = sorted(x / 1e3 for x in ns)

    def q(p: float) -> float:
        return us[min(len(us) - 1, int(p * len(us)))]

    return Latency(n=len(us), p50_us=q(0.5), p90_us=q(0.9), p99_us=q(0.99), max_us=us[-1])
