"""The heater bridge against an emulated board on a real pseudo-terminal, over a real Zenoh bus.

The board (:class:`PtyDevice`) is the firmware's logic behind a pty; the bridge opens it with
pyserial as it opens a real board. Timings are shortened (heartbeat 50 ms, board watchdog
600 ms, bus dead-man 0.6 s) so the whole file runs in seconds; nothing asserts on speed.
"""

from __future__ import annotations

import signal
import threading
import time

import msgspec
import pytest

from rt_estimator.bus.keys import heater_bridge_key
from rt_estimator.bus.messages import HeaterBridgeStatus, HeaterCommand, encode
from rt_estimator.bus.session import BusOptions
from rt_estimator.cli import main
from rt_estimator.rig import heater_protocol as hp
from rt_estimator.rig.heater_bridge import (
    HeaterBridge,
    HeaterConfig,
    load_heater_config,
)
from rt_estimator.rig.heater_device import PtyDevice

from .harness import ROOT, wait_for

pytest.importorskip("serial")

FAST = {
    "deadman_s": 0.6,
    "heartbeat_s": 0.05,
    "reply_timeout_s": 1.0,
    "identify_timeout_s": 1.0,
    "reconnect_s": 0.1,
    "status_period_s": 0.1,
}
FAST_FLAGS = [f"--{k[:-2].replace('_', '-')}={v}" for k, v in FAST.items()]
WATCHDOG_MS = 600


class Bus:
    """The test's side of the bus: commands out, the bridge's status in."""

    def __init__(self, session, name: str = "heater") -> None:
        self.session = session
        self.statuses: list[HeaterBridgeStatus] = []
        dec = msgspec.json.Decoder(HeaterBridgeStatus)
        self._sub = session.declare_subscriber(
            heater_bridge_key(name, "status"),
            lambda s: self.statuses.append(dec.decode(s.payload.to_bytes())),
        )
        self._pubs: dict[str, object] = {}
        self._seq: dict[str, int] = {}

    def command(self, pouch: str, duty: float, *, key_pouch: str | None = None) -> None:
        k = key_pouch or pouch
        pub = self._pubs.get(k) or self._pubs.setdefault(
            k, self.session.declare_publisher(f"lpm/{k}/heater")
        )
        seq = self._seq.get(pouch, 0)
        self._seq[pouch] = seq + 1
        cmd = HeaterCommand(pouch=pouch, seq=seq, t_ns=time.time_ns(), on=duty > 0, duty=duty)
        pub.put(encode(cmd))

    def raw(self, key_expr: str, payload: bytes) -> None:
        self.session.put(key_expr, payload)

    @property
    def status(self) -> HeaterBridgeStatus | None:
        return self.statuses[-1] if self.statuses else None

    def wait(self, predicate, timeout: float = 10.0) -> HeaterBridgeStatus:
        got = wait_for(lambda: self.status is not None and predicate(self.status), timeout)
        assert got, f"timed out; last status: {self.status}"
        return self.status


class Keep:
    """Keep sending a pouch's command every ``period`` s, as the actuator's heartbeat does."""

    def __init__(self, bus: Bus, pouch: str, duty: float, period: float = 0.1) -> None:
        self.bus, self.pouch, self.duty, self.period = bus, pouch, duty, period
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.bus.command(self.pouch, self.duty)
            self._stop.wait(self.period)

    def __enter__(self) -> Keep:
        self._t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._t.join(2)


class Running:
    """A HeaterBridge in a thread of this process; what it raised is kept in ``error``."""

    def __init__(self, bridge: HeaterBridge) -> None:
        self.bridge = bridge
        self.stop = threading.Event()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        try:
            self.bridge.run(self.stop)
        except BaseException as exc:
            self.error = exc

    def __enter__(self) -> Running:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join(10)
        assert not self.thread.is_alive()


@pytest.fixture
def link(tmp_path):
    return tmp_path / "heater0"


@pytest.fixture
def device(link):
    with PtyDevice(link, watchdog_ms=WATCHDOG_MS) as dev:
        yield dev


@pytest.fixture
def bus(sessions):
    return Bus(sessions(listen=True))


def bridge(hub, link, cls=HeaterBridge, **kw) -> Running:
    cfg = HeaterConfig(port=str(link), channels={"L": 0, "R": 1}, **{**FAST, **kw})
    return Running(cls(cfg, BusOptions(connect=(hub,))))


def on(device: PtyDevice, ch: int, duty: int, timeout: float = 10.0) -> None:
    assert wait_for(lambda: device.duties[ch] == duty, timeout), f"channel {ch}: {device.duties}"


def bridge_process(procs, hub, link, *extra):
    return procs.start("heater-bridge", "serial", "--port", str(link), "--channel", "L=0",
                       "--channel", "R=1", "--connect", hub, *FAST_FLAGS, *extra)  # fmt: skip


# ---- commands in, duties out ------------------------------------------------------------------


def test_a_command_sets_its_channel_and_heartbeats_flow_without_commands(hub, bus, device, link):
    with bridge(hub, link):
        st = bus.wait(lambda s: s.connected)
        assert st.firmware == "lpm-heater-1.0.0" and st.device_channels == 4
        assert st.watchdog_ms == WATCHDOG_MS and st.device_state == "RUN"
        bus.command("L", 0.5)
        on(device, 0, 500)
        assert device.duties == [500, 0, 0, 0]
        bus.command("R", 1.0)
        on(device, 1, 1000)
        st = bus.wait(lambda s: s.channels[1].device_duty == 1.0)
        assert [(c.pouch, c.channel, c.duty) for c in st.channels] == [("L", 0, 0.5), ("R", 1, 1.0)]
        assert st.latency.n >= 0 and st.counts["commands"] == 2
        # no command for a while: heartbeats keep the board's watchdog fed
        n = len(device.lines(b"H"))
        time.sleep(0.4)
        assert len(device.lines(b"H")) - n >= 3
        assert device.state == "RUN" and device.logic.trips == 0
    assert device.duties == [0, 0, 0, 0] and device.lines()[-1].startswith(b"O ")


def test_bad_commands_are_counted_and_lose_nothing_else(hub, bus, device, link):
    with bridge(hub, link):
        bus.wait(lambda s: s.connected)
        bus.command("L", 0.3)
        on(device, 0, 300)
        bus.raw("lpm/L/heater", b"{not json")
        bus.raw("lpm/L/heater", b'{"pouch": "L", "seq": 1}')
        bus.command("R", 1.0, key_pouch="L")  # payload for R on L's key
        bus.command("X", 1.0)  # no channel for X
        bus.command("L", 0.7)
        on(device, 0, 700)
        st = bus.wait(lambda s: s.counts["wrong_key"] == 1 and s.counts["unknown_pouch"] == 1)
        assert st.counts["malformed"] == 2 and st.counts["commands"] == 2
        assert device.duties == [700, 0, 0, 0]  # R never came on


def test_missing_commands_are_counted_as_dropped(hub, bus, device, link):
    with bridge(hub, link):
        bus.wait(lambda s: s.connected)
        bus.command("L", 0.2)
        bus._seq["L"] += 5  # five commands lost on the way
        bus.command("L", 0.4)
        on(device, 0, 400)
        assert bus.wait(lambda s: s.counts["dropped"] == 5)


def test_the_bus_dead_man_turns_a_silent_pouch_off(hub, bus, device, link):
    with bridge(hub, link):
        bus.wait(lambda s: s.connected)
        with Keep(bus, "L", 1.0), Keep(bus, "R", 0.5):
            on(device, 0, 1000)
            on(device, 1, 500)
            time.sleep(0.3)
        with Keep(bus, "R", 0.5):  # L's actuator went quiet, R's did not
            on(device, 0, 0, timeout=5)
            st = bus.wait(lambda s: s.channels[0].deadman)
            assert st.counts["deadman"] == 1 and st.channels[0].duty == 0.0
            assert device.duties[1] == 500 and not st.channels[1].deadman
            assert device.state == "RUN"  # the bridge did it, not the board's watchdog
            bus.command("L", 1.0)
            on(device, 0, 1000)
            assert bus.wait(lambda s: not s.channels[0].deadman)


# ---- the board misbehaves ---------------------------------------------------------------------


def test_unplugging_is_reported_and_the_bridge_reconnects(hub, bus, device, link):
    with bridge(hub, link), Keep(bus, "L", 0.6):
        on(device, 0, 600)
        device.unplug()
        assert not link.exists()
        st = bus.wait(lambda s: not s.connected and s.counts["open_failed"] >= 2)
        assert st.last_error and str(link) in st.last_error
        assert st.device_state is None and st.channels[0].device_duty is None
        device.plug()  # a fresh board, all off, at the same path
        st = bus.wait(lambda s: s.connected and s.channels[0].device_duty == 0.6)
        assert st.counts["reconnects"] == 1 and device.duties[0] == 600 and device.boots == 2


def test_garbage_from_the_board_is_counted_by_reason_and_loses_nothing(hub, bus, device, link):
    with bridge(hub, link):
        bus.wait(lambda s: s.connected)
        bus.command("L", 0.1)
        on(device, 0, 100)
        for junk in (
            b"hello\n",  # no checksum
            b"S 1 RUN 00 0 0 0*00\n",  # wrong checksum
            b"\x00\xff\xfe\n",  # binary
            b"z" * 500 + b"\n",  # overlong
            b"Q 1*%02X\n" % (ord("Q") ^ ord(" ") ^ ord("1")),  # unknown line
            b"A 1*%02X\n" % (ord("A") ^ ord(" ") ^ ord("1")),  # wrong fields
        ):
            device.inject(junk)
            bus.command("L", 0.1 + len(junk) / 1000)
        bus.command("L", 0.9)
        on(device, 0, 900)
        want = {"line_checksum": 2, "line_charset": 1, "line_overlong": 1, "line_unknown": 1,
                "line_fields": 1}  # fmt: skip
        st = bus.wait(lambda s: all(s.counts[k] == n for k, n in want.items()))
        assert st.connected and st.counts["reconnects"] == 0 and st.counts["no_reply"] == 0


def test_a_slow_board_is_still_driven(hub, bus, device, link):
    device.reply_delay_s = 0.3  # every answer 300 ms late (6 heartbeats), within the 1 s timeout
    with bridge(hub, link), Keep(bus, "L", 0.25):
        on(device, 0, 250)
        st = bus.wait(lambda s: s.connected and s.channels[0].device_duty == 0.25)
        time.sleep(0.5)
        st = bus.status
        assert st.connected and st.counts["no_reply"] == 0 and st.counts["reconnects"] == 0


def test_a_silent_board_is_never_driven_and_one_that_falls_silent_is_turned_off(
    hub, bus, device, link
):
    device.silent = True
    with bridge(hub, link), Keep(bus, "L", 1.0):
        st = bus.wait(lambda s: s.counts["no_reply"] >= 1)
        assert not st.connected and "identify" in st.last_error
        assert device.duties == [0, 0, 0, 0] and device.lines(b"D") == []
        device.silent = False
        on(device, 0, 1000)
        bus.wait(lambda s: s.connected)
        device.silent = True  # its TX wire breaks: it still obeys, but says nothing
        st = bus.wait(lambda s: not s.connected and "silent" in (s.last_error or ""))
        on(device, 0, 0, timeout=2)  # the bridge's O before giving up on it
        assert st.counts["no_reply"] >= 2


def test_a_board_that_trips_or_restarts_is_driven_again(hub, bus, device, link):
    with bridge(hub, link), Keep(bus, "L", 0.8, period=0.3):
        on(device, 0, 800)
        with device.lock:  # its watchdog trips (as after a stall of the host): all off
            device.logic.tick(device.logic.last_heartbeat_ms + WATCHDOG_MS)
        assert device.logic.trips == 1
        on(device, 0, 800, timeout=5)  # the next heartbeat re-arms it, the bridge puts it back
        st = bus.wait(lambda s: s.counts["device_trip"] == 1 and s.counts["resync"] >= 1)
        assert st.device_trips == 1 and st.connected
        with device.lock:  # it restarts (a brown-out): a fresh board, banner "V 0 …"
            device.logic = type(device.logic)(
                4, WATCHDOG_MS, write=device._queue, on_duty=device._gate
            )
        on(device, 0, 800, timeout=5)
        st = bus.wait(lambda s: s.counts["device_reset"] == 1)
        assert st.connected and st.counts["reconnects"] == 0


def test_errors_the_board_reports_are_counted_and_said(hub, bus, device, link):
    with bridge(hub, link):
        bus.wait(lambda s: s.connected)
        device.inject(hp.frame("E 7 CH") + hp.frame("E - CRC"))
        st = bus.wait(lambda s: s.counts["device_error"] == 2)
        assert "CRC" in st.last_error and st.connected


# ---- every exit path leaves the heaters off ---------------------------------------------------


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_the_bridge_with_every_heater_off(procs, hub, bus, device, link, sig):
    p = bridge_process(procs, hub, link)
    bus.wait(lambda s: s.connected, timeout=30)
    with Keep(bus, "L", 1.0), Keep(bus, "R", 0.4):
        on(device, 0, 1000)
        on(device, 1, 400)
        assert procs.stop(p, sig) == 0
    assert device.duties == [0, 0, 0, 0]
    assert device.lines()[-1].startswith(b"O ")
    # the bridge's O turned them off, not the board's watchdog (which trips 600 ms later)
    t_o = [t for t, line in device.received if line.startswith(b"O ")][-1]
    for ch in (0, 1):
        before = [d for t, c, d in device.duty_log if c == ch and t < t_o]
        t_off = min(t for t, c, d in device.duty_log if c == ch and d == 0 and t >= t_o)
        assert before[-1] > 0 and t_off - t_o < 0.1e9
    assert "Traceback" not in p.stdout.read()
    assert bus.status.connected is False  # its last status says so


def test_sigkill_leaves_it_to_the_boards_watchdog(procs, hub, bus, device, link):
    p = bridge_process(procs, hub, link)
    bus.wait(lambda s: s.connected, timeout=30)
    with Keep(bus, "L", 1.0):
        on(device, 0, 1000)
        p.kill()
        p.wait(10)
        t_kill = time.time_ns()
        on(device, 0, 0, timeout=5)
    assert device.state == "TRIP" and device.logic.trips == 1
    t_off = [t for t, ch, d in device.duty_log if ch == 0 and d == 0][-1]
    assert t_off - t_kill < 5e9 and not device.lines()[-1].startswith(b"O ")


def test_an_exception_in_the_bridge_leaves_every_heater_off(hub, bus, device, link):
    class Faulty(HeaterBridge):
        def _deadman(self, now: float) -> None:
            if self.counts["commands"] >= 3:
                raise RuntimeError("a bug")
            super()._deadman(now)

    with bridge(hub, link, Faulty) as r:
        bus.wait(lambda s: s.connected)
        bus.command("L", 1.0)
        on(device, 0, 1000)
        bus.command("R", 1.0)
        on(device, 1, 1000)
        bus.command("R", 0.9)
        r.thread.join(10)
    assert isinstance(r.error, RuntimeError)
    assert device.duties == [0, 0, 0, 0] and device.lines()[-1].startswith(b"O ")


def test_losing_the_bus_turns_the_heaters_off(procs, hub, sessions, device, link):
    """The actuator is SIGKILLed: nothing says OFF on the bus, the dead-man does it."""
    session = sessions(listen=True)
    bus = Bus(session)
    heard: list[int] = []  # when the actuator's commands reached this process
    session.declare_subscriber("lpm/L/heater", lambda _: heard.append(time.time_ns()))
    with bridge(hub, link):
        bus.wait(lambda s: s.connected)
        act = procs.start("actuate", "--pouch", "L", "--schedule", "60:5", "--connect", hub)
        on(device, 0, 1000, timeout=30)
        act.kill()
        act.wait(10)
        on(device, 0, 0, timeout=10)
        t_off = [t for t, ch, d in device.duty_log if ch == 0 and d == 0][-1]
        # off once the last command was deadman_s old (a little less: it reached us later)
        assert (t_off - heard[-1]) / 1e9 > FAST["deadman_s"] - 0.1
        st = bus.wait(lambda s: s.counts["deadman"] == 1)
        assert st.channels[0].deadman and st.connected and device.logic.trips == 0


def test_a_board_that_cannot_serve_the_config_is_a_clear_error(procs, hub, bus, tmp_path):
    link = tmp_path / "small"
    with PtyDevice(link, channels=1, watchdog_ms=WATCHDOG_MS) as dev:
        p = bridge_process(procs, hub, link)
        out, _ = p.communicate(timeout=30)
        assert p.returncode == 2
        assert "channel 1 is configured but the board has 1 channels" in out
        assert out.rstrip().endswith("heaters off")
        assert "Traceback" not in out
        assert dev.duties == [0] and dev.lines(b"D") == [] and dev.lines()[-1].startswith(b"O ")


# ---- end to end and configuration -------------------------------------------------------------


def test_end_to_end_the_actuators_schedule_reaches_the_board(procs, hub, bus, device, link):
    p = bridge_process(procs, hub, link)
    bus.wait(lambda s: s.connected, timeout=30)
    # a long first pulse: its heartbeats reach the bridge even if the very first command goes
    # out before the actuator's publisher has found the bridge (a loaded machine)
    act = procs.start("actuate", "--pouch", "R", "--schedule", "2:0.5, 0.5:0.5", "--repeats", "1",
                      "--pause", "0", "--connect", hub)  # fmt: skip
    assert act.wait(30) == 0
    on(device, 1, 0)
    gate = [d for _, ch, d in device.duty_log if ch == 1]
    changes = [d for i, d in enumerate(gate) if i == 0 or d != gate[i - 1]]
    assert changes[-4:] == [1000, 0, 1000, 0], gate
    st = bus.wait(lambda s: s.counts["commands"] >= 5)
    assert st.counts["malformed"] == st.counts["wrong_key"] == 0
    assert procs.stop(p) == 0


def test_config_file_flags_and_errors(tmp_path, capsys):
    f = tmp_path / "heater.toml"
    f.write_text('[heater]\nport = "/dev/null"\nchannels = {gripper-L = 0, gripper-R = 1}\n'
                 'deadman_s = 1.5\n\n[bus]\nconnect = ["tcp/127.0.0.1:1"]\n')  # fmt: skip
    cfg, bus_cfg = load_heater_config(f)
    assert cfg.channels == {"gripper-L": 0, "gripper-R": 1} and cfg.deadman_s == 1.5
    example, _ = load_heater_config(ROOT / "examples" / "heater.toml")
    assert example.check().channels == {"gripper-L": 0, "gripper-R": 1}
    assert bus_cfg.connect == ["tcp/127.0.0.1:1"] and cfg.check() is cfg
    cases = []
    for text, why in (
        ("[heater]\nchanels = {a = 0}\n", "chanels"),
        ("[heater]\ndeadman_s = -1\n", "deadman_s"),
        ("[heater\n", "not TOML"),
        ("[heater]\nport = 'x'\nchannels = {L = 0}\nheartbeat_s = 3\n", "shorter than"),
    ):
        path = tmp_path / f"bad{len(cases)}.toml"
        path.write_text(text)
        cases.append((["--config", str(path)], why))
    cases += [
        (["--channel", "L=0"], "no serial port"),
        (["--port", "/dev/null"], "no channels"),
        (["--port", "/dev/null", "--channel", "L"], "POUCH=CH"),
        (["--port", "/dev/null", "--channel", "L=0", "--channel", "R=0"], "more than one"),
        (["--config", str(f), "--channel", "a/b=3"], "invalid pouch id"),
    ]
    for argv, why in cases:
        assert main(["heater-bridge", "serial", *argv]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and why in err, (argv, err)


def test_the_emulate_command_is_a_board_on_a_pty(procs, tmp_path):
    import serial

    link = tmp_path / "emu"
    p = procs.start("heater-bridge", "emulate", "--link", str(link), "--channels", "2")
    assert p.stdout.readline().startswith(f"emulated heater board at {link}")
    with serial.Serial(str(link), 115200, timeout=2) as port:
        port.write(hp.heartbeat(1) + hp.set_duty(2, 1, 250) + hp.identify(3))
        replies = []
        while len(replies) < 3:
            reply = hp.parse_device_line(port.readline().rstrip(b"\n"))
            if reply.seq:  # not the boot banner, if it is still in the pty
                replies.append(reply)
    assert replies == [
        hp.DeviceStatus(1, "RUN", 0, 0, 0, (0, 0)),
        hp.Ack(2, 1, 250),
        hp.Version(3, 1, "lpm-heater-1.0.0", 2, 1000, 1000),
    ]
    assert procs.stop(p) == 0 and not link.exists()
