"""The firmware's own C code: byte for byte the Python emulator, and the bridge against it.

``examples/firmware/lpm_heater/heater_proto.c`` is built for this machine (as a library for
ctypes, and as ``heater_host``, the core behind a pty) and fed the same bytes as
:class:`DeviceLogic`: what they answer and what they do to the gates must be identical.
The board itself cannot be flashed here; ``make avr`` at least proves the sketch builds
for an ATmega328P and fits, when avr-gcc and Debian's arduino-core-avr are installed.
"""

from __future__ import annotations

import ctypes
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rt_estimator.rig import heater_protocol as hp
from rt_estimator.rig.heater_device import DeviceLogic

from .harness import ROOT, wait_for

FIRMWARE = ROOT / "examples" / "firmware"


def _make(build: Path, *targets: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["make", "-s", "-C", str(FIRMWARE), f"BUILD={build}", *targets],
        capture_output=True,
        text=True,
    )


@pytest.fixture(scope="session")
def built(tmp_path_factory) -> Path:
    if not (shutil.which("make") and (shutil.which("cc") or shutil.which("gcc"))):
        pytest.skip("no C compiler")
    build = tmp_path_factory.mktemp("firmware")
    out = _make(build, "host", "lib")
    assert out.returncode == 0, out.stderr  # -Wall -Wextra -Werror: a warning fails it
    return build


WRITE = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.POINTER(ctypes.c_char), ctypes.c_uint8)
DUTY = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_uint8, ctypes.c_uint16)


class CBoard:
    """heater_proto.c through ctypes: the same interface as the Python side below."""

    def __init__(self, lib, channels: int, watchdog_ms: int) -> None:
        self.lib = lib
        self.out: list[bytes] = []
        self.gates: list[tuple[int, int]] = []
        self._w = WRITE(lambda ctx, p, n: self.out.append(ctypes.string_at(p, n)))
        self._d = DUTY(lambda ctx, ch, d: self.gates.append((ch, d)))
        self.state = ctypes.create_string_buffer(lib.hp_sizeof())
        lib.hp_init(self.state, channels, watchdog_ms, 0, self._w, self._d, None)

    def feed(self, data: bytes, now_ms: int) -> None:
        for b in data:
            self.lib.hp_feed(self.state, b, now_ms & 0xFFFFFFFF)

    def tick(self, now_ms: int) -> None:
        self.lib.hp_tick(self.state, now_ms & 0xFFFFFFFF)


class PyBoard:
    def __init__(self, channels: int, watchdog_ms: int) -> None:
        self.out: list[bytes] = []
        self.gates: list[tuple[int, int]] = []
        self.dev = DeviceLogic(
            channels,
            watchdog_ms,
            write=self.out.append,
            on_duty=lambda c, d: self.gates.append((c, d)),
        )

    def feed(self, data: bytes, now_ms: int) -> None:
        self.dev.feed(data, now_ms)

    def tick(self, now_ms: int) -> None:
        self.dev.tick(now_ms)


@pytest.fixture(scope="session")
def lib(built):
    so = ctypes.CDLL(str(built / "libheater_proto.so"))
    so.hp_sizeof.restype = ctypes.c_size_t
    so.hp_init.argtypes = [ctypes.c_void_p, ctypes.c_uint8, ctypes.c_uint16, ctypes.c_uint8,
                           WRITE, DUTY, ctypes.c_void_p]  # fmt: skip
    so.hp_feed.argtypes = [ctypes.c_void_p, ctypes.c_uint8, ctypes.c_uint32]
    so.hp_tick.argtypes = [ctypes.c_void_p, ctypes.c_uint32]
    return so


def run_both(lib, steps, channels=3, watchdog_ms=200):
    """Play ``steps`` ((t_ms, bytes) and (t_ms, None) = tick) on both; their outputs."""
    c, p = CBoard(lib, channels, watchdog_ms), PyBoard(channels, watchdog_ms)
    for t, data in steps:
        for board in (c, p):
            if data is None:
                board.tick(t)
            else:
                board.feed(data, t)
    return c, p


SCRIPT = [
    (0, hp.identify(1)),
    (1, hp.set_duty(2, 0, 500)),  # refused: no heartbeat yet
    (2, hp.heartbeat(3)),
    (3, hp.set_duty(4, 0, 500)),
    (4, hp.set_duty(5, 2, 1000)),
    (5, b"garbage\r\n" + b"y" * 80 + b"\n\n"),
    (6, hp.frame("D 6 3 10") + hp.frame("D 7 0 1001") + hp.frame("Q 8") + b"H 9*00\n"),
    (150, None),
    (202, None),  # the watchdog trips
    (203, hp.set_duty(10, 1, 1)),
    (204, hp.heartbeat(11) + hp.set_duty(12, 1, 999)),
    (300, hp.all_off(13)),
    (310, hp.frame("D 14 0 5")[:-1]),  # a line cut short, then other bytes: never taken
    (311, b"0\n"),
    (4_294_967_290, hp.heartbeat(15)),  # near the wrap of millis()
    (4_294_967_295, hp.set_duty(16, 0, 42)),
    (100, None),  # 106 ms later, across the wrap: not yet
    (200, None),  # tripped
]


def test_the_c_core_answers_the_script_exactly_as_the_emulator(lib):
    c, p = run_both(lib, SCRIPT)
    assert c.out == p.out and c.gates == p.gates
    assert [hp.unframe(line[:-1]) for line in p.out] == [
        "V 0 1 lpm-heater-1.0.0 3 200 1000",  # the boot banner
        "V 1 1 lpm-heater-1.0.0 3 200 1000",
        "E 2 WD",
        "S 3 RUN 00 0 1 0 0 0",
        "A 4 0 500",
        "A 5 2 1000",
        "E - CRC",  # garbage
        "E - LONG",
        "E 6 CH",
        "E 7 ARG",
        "E 8 CMD",
        "E - CRC",  # H 9 with a wrong checksum: the watchdog is not fed
        "S 0 TRIP 00 1 7 0 0 0",
        "E 10 WD",
        "S 11 RUN 00 1 8 0 0 0",
        "A 12 1 999",
        "S 13 RUN 00 1 8 0 0 0",
        "E - CRC",  # the torn line
        "S 15 RUN 00 1 9 0 0 0",
        "A 16 0 42",
        "S 0 TRIP 00 2 9 0 0 0",  # 206 ms after H 15, across the wrap
    ]
    on = [(ch, d) for ch, d in p.gates if d]
    assert on == [(0, 500), (2, 1000), (1, 999), (0, 42)]
    assert p.gates[-3:] == [(0, 0), (1, 0), (2, 0)]


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.integers(0, 400),
            st.one_of(
                st.none(),
                st.binary(max_size=60),
                st.sampled_from([hp.heartbeat(7), hp.all_off(8), hp.identify(9)]),
                st.builds(
                    hp.set_duty,
                    st.integers(0, 70000),
                    st.integers(0, 5),
                    st.integers(0, 1100),
                ),
            ),
        ),
        max_size=40,
    ),
    st.integers(1, 8),
    st.integers(1, 500),
)
def test_the_c_core_and_the_emulator_agree_on_anything(lib, steps, channels, watchdog_ms):
    t, timed = 0, []
    for dt, data in steps:
        t += dt
        timed.append((t, data))
    c, p = run_both(lib, timed, channels, watchdog_ms)
    assert c.out == p.out
    assert c.gates == p.gates


def test_the_bridge_drives_the_c_firmware_and_its_watchdog_catches_a_sigkill(
    built, procs, sessions, hub, tmp_path
):
    from .test_heater_bridge import Bus, Keep, bridge_process

    pytest.importorskip("serial")
    link = tmp_path / "cboard"
    dev = subprocess.Popen(
        [str(built / "heater_host"), "--link", str(link), "--watchdog-ms", "300"],
        stdout=subprocess.PIPE,
        text=True,
    )
    gates: list[str] = []
    try:
        for line in dev.stdout:  # the boot: every gate low, then ready
            if line.startswith("ready"):
                break
        bus = Bus(sessions(listen=True))
        assert wait_for(link.exists, 10)
        p = bridge_process(procs, hub, link)
        bus.wait(lambda s: s.connected and s.firmware == "lpm-heater-1.0.0", timeout=30)
        with Keep(bus, "L", 0.5):
            bus.wait(lambda s: s.channels[0].device_duty == 0.5)
            p.kill()
            p.wait(10)
            time.sleep(0.8)  # > 300 ms watchdog
    finally:
        dev.terminate()
        out, _ = dev.communicate(timeout=10)
        gates = [line.split()[1:] for line in out.splitlines() if " duty " in line]
    assert ["duty", "0", "500"] in gates
    assert gates[-4:] == [["duty", str(ch), "0"] for ch in range(4)]  # the watchdog: all off
    assert not link.exists()


def test_the_sketch_builds_for_an_uno_and_fits(tmp_path):
    core = Path("/usr/share/arduino/hardware/arduino/avr/cores/arduino")
    if not (shutil.which("avr-gcc") and core.is_dir()):
        pytest.skip(
            "no avr-gcc or arduino-core-avr (apt-get install gcc-avr avr-libc arduino-core-avr)"
        )
    out = _make(tmp_path, "avr")
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "lpm_heater.hex").stat().st_size > 0
    size = subprocess.run(
        ["avr-size", str(tmp_path / "lpm_heater.elf")], capture_output=True, text=True
    )
    text, data, bss = (int(x) for x in size.stdout.splitlines()[1].split()[:3])
    assert text + data <= 32256, "does not fit an Uno's flash (32 KiB less the bootloader)"
    assert data + bss <= 1536, "leaves less than 512 bytes of the Uno's 2 KiB RAM for the stack"
    print(f"ATmega328P: flash {text + data} B, RAM {data + bss} B", file=sys.stderr)
