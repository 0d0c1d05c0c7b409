"""Commissioning on a real bus, against the live twin wired wrong: real processes, real time.

Only what needs the bus is here (the protocol's findings on every variant are offline, in
tests/test_commission.py): the mapping of a swapped pair, the heaters OFF on every exit
path, a pouch that never shows up, and the live twin's variants and wiring.
"""

from __future__ import annotations

import json
import signal
import threading
import time

import pytest

from rt_estimator.bus.messages import HeaterCommand, RigFrame, Truth, decode, encode
from rt_estimator.offline.commission import Commissioning, CommissionOptions
from rt_estimator.services.commission import run_commission

from .harness import wait_for
from .test_cli import cli, one_error_line


class Heaters:
    """Every heater command on the bus, in arrival order."""

    def __init__(self, session) -> None:
        self.got: list[HeaterCommand] = []
        self.sub = session.declare_subscriber("lpm/*/heater", self._on)

    def _on(self, sample) -> None:
        self.got.append(decode(HeaterCommand, sample.payload.to_bytes()))

    def last(self) -> dict[str, HeaterCommand]:
        out = {}
        for c in list(self.got):
            out[c.pouch] = c
        return out

    def on(self) -> bool:
        return any(c.on for c in list(self.got))


def twin(procs, hub, *pouches, extra=()):
    args = [a for p in pouches for a in ("--pouch", p)]
    return procs.start("simulate", *args, "--rig", "bench", "--connect", hub, *extra)


def test_a_swapped_pair_is_named_a_missing_pouch_gets_a_verdict_and_the_file_says_so(
    procs, sessions, hub, tmp_path
):
    heaters = Heaters(sessions(listen=True))
    twin(procs, hub, "A", "B", extra=["--swap-heaters", "A,B"])
    out = tmp_path / "cal" / "bench.json"
    c = procs.start("commission", "--pouch", "A", "--pouch", "B", "--pouch", "ghost",
                    "--no-reach", "--watch", "2", "--wait", "30", "-o", str(out),
                    "--connect", hub)  # fmt: skip
    text, _ = c.communicate(timeout=240)
    assert c.returncode == 1, text  # a verdict needs fixing
    rows = {r[0]: r for r in map(str.split, text.splitlines()) if r and r[0] in ("A", "B", "ghost")}
    assert rows["A"][1:3] == ["swapped_heater", "B"] and rows["B"][1:3] == ["swapped_heater", "A"]
    assert rows["ghost"][1] == "no_frames"
    assert "A: swapped_heater: it moves with lpm/B/heater" in text
    cal = json.loads(out.read_text())
    assert cal["name"] == "bench" and cal["written_by"] == "commission"
    assert {p: (e["heater"], e["orientation"], e["verdict"]) for p, e in cal["pouches"].items()} \
        == {"A": ("B", 1, "swapped_heater"), "B": ("A", 1, "swapped_heater")}  # fmt: skip
    assert "rt-estimator actuate --pouch A --pouch B --pouch ghost --pairs 40" in text
    last = heaters.last()
    assert sorted(last) == ["A", "B", "ghost"] and not any(x.on for x in last.values())
    assert all(x.reason == "stop" for x in last.values())


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_mid_pulse_leaves_every_heater_off_and_writes_nothing(
    procs, sessions, hub, tmp_path, sig
):
    heaters = Heaters(sessions(listen=True))
    twin(procs, hub, "A", "B")
    out = tmp_path / "cal.json"
    c = procs.start("commission", "--pouch", "A", "--pouch", "B", "--watch", "1", "--wait", "30",
                    "-o", str(out), "--connect", hub)  # fmt: skip
    assert wait_for(heaters.on, 60), "no heater was ever pulsed"
    time.sleep(0.3)
    assert procs.stop(c, sig) == 128 + sig
    text = c.stdout.read()
    assert f"stopped by {sig.name}" in text and "every heater commanded OFF" in text
    time.sleep(0.3)
    last = heaters.last()
    assert sorted(last) == ["A", "B"] and not any(x.on for x in last.values()), last
    assert not out.exists()


def test_an_error_mid_pulse_leaves_every_heater_off(procs, sessions, hub):
    """Commissioning every pouch seen on the bus (none named): A is found, pulsed, and a bug
    in the middle of the pulse still ends with A's heater commanded off."""
    bus = sessions(listen=True)
    heaters = Heaters(bus)
    twin(procs, hub, "A")

    class Broken(Commissioning):
        def step(self, now: float) -> None:
            super().step(now)
            if self.phase == "pulse" and now - self.pulses[-1].on_at > 0.5:
                raise RuntimeError("a bug in the middle of a pulse")

    proto = Broken(None, CommissionOptions(listen_s=1.0, wait_s=30.0))
    with pytest.raises(RuntimeError, match="a bug"):
        run_commission(sessions(), proto, threading.Event())
    time.sleep(0.3)
    assert proto.present == ["A"] and heaters.on()
    assert not heaters.last()["A"].on and heaters.last()["A"].reason == "stop"


def test_nothing_on_the_bus_is_a_verdict_per_pouch_not_a_hang(sessions, hub, tmp_path):
    sessions(listen=True)
    out = cli("commission", "--pouch", "ghost", "--pouch", "other", "--wait", "1", "--connect",
              hub, "--record", str(tmp_path / "rec"), timeout=60)  # fmt: skip
    assert out.returncode == 1, out.stderr
    assert "ghost  no_frames" in out.stdout and "nothing learnt" in out.stdout
    assert "not recording: fix the failures" in out.stdout and not (tmp_path / "rec").exists()
    seen = cli("commission", "--wait", "1", "--connect", hub, timeout=60)  # pouches from the bus
    assert seen.returncode == 1 and "no pouch seen on the bus" in seen.stderr


def test_the_live_twin_runs_a_variant_with_its_heaters_wired_wrong(procs, sessions, hub):
    """B's heater follows A's key, A's follows B's key, which nothing hears."""
    bus = sessions(listen=True)
    got: dict[str, list] = {"frames": [], "A": [], "B": []}
    bus.declare_subscriber(
        "lpm/rig/bench/markers",
        lambda s: got["frames"].append(decode(RigFrame, s.payload.to_bytes())),
    )
    for p in "AB":
        bus.declare_subscriber(f"lpm/{p}/truth", lambda s, p=p: got[p].append(
            decode(Truth, s.payload.to_bytes())))  # fmt: skip
    twin(procs, hub, "A", "B", extra=["--variant", "mirrored", "--truth", "--swap-heaters",
                                      "A,B", "--unplugged-heater", "B"])  # fmt: skip
    assert wait_for(lambda: got["A"] and got["B"], 60), "the twin never published"
    to_a, to_b = bus.declare_publisher("lpm/A/heater"), bus.declare_publisher("lpm/B/heater")
    assert wait_for(lambda: to_a.matching_status.matching, 5)  # the twin hears A's key
    time.sleep(1.0)
    assert not to_b.matching_status.matching  # … and nothing hears B's
    for seq in range(8):
        to_a.put(encode(HeaterCommand(pouch="A", seq=seq, t_ns=time.time_ns(), on=True)))
        to_b.put(encode(HeaterCommand(pouch="B", seq=seq, t_ns=time.time_ns(), on=True)))
        time.sleep(0.25)
    assert got["B"][-1].heater == 1.0 and got["A"][-1].heater == 0.0
    assert [p.pouch for p in got["frames"][-1].pouches] == ["A", "B"]


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["commission", "--rig", "nope.toml"], "--rig: no such file"),
        (["commission", "--pouch", "a", "--max-on", "0.5"], "--max-on 0.5"),
        (["commission", "--pouch", "a", "-o", "FILE/cal.json"], "cannot write"),
        (["commission", "--pouch", "a", "--watch", "0"], "--watch: must be > 0"),
        (["simulate", "--pouch", "A", "--swap-heaters", "A"], "expected two pouch ids"),
        (["simulate", "--pouch", "A", "--swap-heaters", "A,A"], "with itself"),
        (["simulate", "--pouch", "A", "--dead-heater", "C"], "names pouch 'C'"),
        (["simulate", "--pouch", "A", "--variant", "nope"], "unknown variant 'nope'"),
    ],
)
def test_bad_input_is_one_error_line(tmp_path, args, needle):
    (tmp_path / "FILE").write_text("a file, not a directory")
    args = [a.replace("FILE", str(tmp_path / "FILE")) for a in args]
    assert needle in one_error_line(cli(*args))
