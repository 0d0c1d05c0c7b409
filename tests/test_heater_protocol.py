"""The heater line protocol: framing, parsing, and the device's logic (the firmware's mirror)."""

import pytest

from rt_estimator.rig import heater_protocol as hp
from rt_estimator.rig.heater_device import DeviceLogic


def test_the_checksum_is_nmeas():
    # A real GPS sentence: the checksum is the XOR of everything between '$' and '*'.
    body = b"GPGGA,092750.000,5321.6802,N,00630.3372,W,1,8,1.03,61.7,M,55.2,M,,"
    assert hp.checksum(body) == 0x76
    assert hp.unframe(body + b"*76") == body.decode()
    assert hp.unframe(body + b"*76".lower()) == body.decode()


def test_host_lines_are_framed():
    assert hp.set_duty(7, 1, 500) == b"D 7 1 500*%02X\n" % hp.checksum(b"D 7 1 500")
    for line in (hp.identify(1), hp.heartbeat(65535), hp.all_off(3), hp.set_duty(1, 7, 1000)):
        assert line.endswith(b"\n") and len(line) - 1 <= hp.MAX_HOST_LINE
        assert hp.unframe(line[:-1])


@pytest.mark.parametrize(
    ("line", "reason"),
    [
        (b"S 1 RUN 00 0 0 0", "checksum"),  # none
        (b"A 1 0 5*00", "checksum"),  # wrong
        (b"A 1 0 5*G1", "checksum"),  # not hex
        (b"A 1 \x00 5*00", "charset"),
        (b"A 1 \xff 5*00", "charset"),
    ],
)
def test_broken_lines_are_refused_with_a_reason(line, reason):
    with pytest.raises(hp.LineError) as exc:
        hp.unframe(line)
    assert exc.value.reason == reason


def framed(body: str) -> bytes:
    return hp.frame(body)[:-1]


def test_device_lines_parse():
    assert hp.parse_device_line(framed("V 0 1 lpm-heater-1.0.0 4 1000 1000")) == hp.Version(
        0, 1, "lpm-heater-1.0.0", 4, 1000, 1000
    )
    assert hp.parse_device_line(framed("S 9 TRIP 03 2 5 0 1000")) == hp.DeviceStatus(
        9, "TRIP", 3, 2, 5, (0, 1000)
    )
    assert hp.parse_device_line(framed("A 3 1 250")) == hp.Ack(3, 1, 250)
    assert hp.parse_device_line(framed("E - CRC")) == hp.DeviceError(None, "CRC")
    assert hp.parse_device_line(framed("E 12 WD")) == hp.DeviceError(12, "WD")


@pytest.mark.parametrize(
    ("body", "reason"),
    [
        ("X 1 2", "unknown"),
        ("hello", "unknown"),
        ("A 1 0", "fields"),
        ("A 1 0 -5", "fields"),
        ("A 99999 0 5", "fields"),
        ("S 1 HOT 00 0 0", "fields"),
        ("S 1 RUN 0 0 0", "fields"),
        ("E 1 OOPS", "fields"),
        ("V 0 1  4 1000 1000", "fields"),
    ],
)
def test_device_lines_that_do_not_parse_say_why(body, reason):
    with pytest.raises(hp.LineError) as exc:
        hp.parse_device_line(framed(body))
    assert exc.value.reason == reason


def test_the_splitter_handles_chunks_crlf_and_overlong_lines():
    s = hp.LineSplitter(max_len=10)
    assert s.feed(b"ab") == []
    assert s.feed(b"c\r\n\n\nde") == [b"abc"]
    out = s.feed(b"f\n" + b"x" * 11 + b"\nok\n")
    assert out[0] == b"def" and isinstance(out[1], hp.LineError) and out[2] == b"ok"
    assert out[1].reason == "overlong"
    # an overlong line split over many chunks is still one error, and then it recovers
    for _ in range(5):
        assert s.feed(b"y" * 7) == []
    out = s.feed(b"\nexactly10!\n")
    assert [getattr(o, "reason", o) for o in out] == ["overlong", b"exactly10!"]


# ---- the device's logic ----------------------------------------------------------------------


class Board:
    """DeviceLogic with its lines and gate changes collected."""

    def __init__(self, channels=2, watchdog_ms=100):
        self.out: list[bytes] = []
        self.gates: list[tuple[int, int]] = []
        self.dev = DeviceLogic(
            channels,
            watchdog_ms,
            write=self.out.append,
            on_duty=lambda c, d: self.gates.append((c, d)),
        )

    def say(self, line: bytes, t: int) -> list[str]:
        self.out.clear()
        self.dev.feed(line, t)
        return [hp.unframe(o[:-1]) for o in self.out]

    def tick(self, t: int) -> list[str]:
        self.out.clear()
        self.dev.tick(t)
        return [hp.unframe(o[:-1]) for o in self.out]


def test_the_device_boots_off_and_says_who_it_is():
    b = Board()
    assert [hp.unframe(o[:-1]) for o in b.out] == ["V 0 1 lpm-heater-1.0.0 2 100 1000"]
    assert b.gates == [(0, 0), (1, 0)] and b.dev.state_name == "IDLE"
    assert b.say(hp.identify(4), 0) == ["V 4 1 lpm-heater-1.0.0 2 100 1000"]


def test_a_duty_needs_a_heartbeat_first():
    b = Board()
    assert b.say(hp.set_duty(1, 0, 500), 0) == ["E 1 WD"]
    assert b.say(hp.heartbeat(2), 0) == ["S 2 RUN 00 0 1 0 0"]
    assert b.say(hp.set_duty(3, 0, 500), 1) == ["A 3 0 500"]
    assert b.dev.duties == [500, 0] and b.gates[-1] == (0, 500)
    assert b.say(hp.all_off(4), 2) == ["S 4 RUN 00 0 1 0 0"]
    assert b.dev.duties == [0, 0]


def test_the_watchdog_turns_everything_off_and_stays_off():
    b = Board(watchdog_ms=100)
    b.say(hp.heartbeat(1), 1000)
    b.say(hp.set_duty(2, 1, 1000), 1000)
    assert b.tick(1099) == [] and b.dev.duties == [0, 1000]
    assert b.say(hp.heartbeat(3), 1090)  # fed in time
    assert b.tick(1189) == []
    assert b.tick(1190) == ["S 0 TRIP 00 1 0 0 0"]
    assert b.dev.duties == [0, 0] and b.gates[-1] == (1, 0)
    assert b.tick(5000) == []  # trips once
    assert b.say(hp.set_duty(4, 1, 1000), 5000) == ["E 4 WD"]
    assert b.say(hp.heartbeat(5), 5000) == ["S 5 RUN 00 1 1 0 0"]  # re-armed, still off
    assert b.say(hp.set_duty(6, 1, 1000), 5001) == ["A 6 1 1000"]


def test_the_watchdog_survives_the_millisecond_counter_wrapping():
    b = Board(watchdog_ms=100)
    b.say(hp.heartbeat(1), 2**32 - 50)
    b.say(hp.set_duty(2, 0, 1), 2**32 - 50)
    assert b.tick(20) == [] and b.dev.duties == [1, 0]  # 70 ms later, across the wrap
    assert b.tick(50) == ["S 0 TRIP 00 1 0 0 0"]


@pytest.mark.parametrize(
    ("line", "reply"),
    [
        (b"garbage\n", "E - CRC"),
        (b"H 1*00\n", "E - CRC"),
        (b"H 1\n", "E - CRC"),
        (b"H \x01 1*00\n", "E - CHAR"),
        (b"x" * 41 + b"\n", "E - LONG"),
        (hp.frame("Z 5"), "E 5 CMD"),
        (hp.frame("HH 5"), "E 5 CMD"),
        (hp.frame(" H 5"), "E - CMD"),
        (hp.frame("H 5 6"), "E 5 ARG"),
        (hp.frame("H  5"), "E - ARG"),
        (hp.frame("H 65536"), "E - ARG"),
        (hp.frame("D 5 0"), "E 5 ARG"),
        (hp.frame("D 5 x 10"), "E 5 ARG"),
        (hp.frame("D 5 2 10"), "E 5 CH"),
        (hp.frame("D 5 0 1001"), "E 5 ARG"),
        (hp.frame("D 5 0 -1"), "E 5 ARG"),
    ],
)
def test_every_bad_line_gets_an_error_and_changes_nothing(line, reply):
    b = Board()
    b.say(hp.heartbeat(1), 0)
    b.say(hp.set_duty(2, 0, 300), 0)
    assert b.say(line, 1) == [reply]
    assert b.dev.duties == [300, 0] and b.dev.errors == 1
    assert b.say(hp.heartbeat(3), 2) == ["S 3 RUN 00 0 1 300 0"]  # and the next line is fine


def test_a_line_of_exactly_the_maximum_length_is_read():
    b = Board()
    body = "D " + "0" * (hp.MAX_HOST_LINE - 10) + "1 0 5"  # 40 bytes framed: read, then judged
    assert len(hp.frame(body)) - 1 == hp.MAX_HOST_LINE
    assert b.say(hp.frame(body), 0) == ["E - ARG"]  # a seq of more than 5 digits
    assert b.say(hp.frame(body + "0"), 0) == ["E - LONG"]
    assert b.say(hp.heartbeat(1), 0) == ["S 1 RUN 00 0 2 0 0"]
