"""Commissioning on a real bus, against the live twin wired wrong: real processes, real time.

Only what needs the bus is here (the protocol's findings on every variant are offline, in
tests/test_commission.py): the mapping of a swapped pair, the heaters OFF on every exit
path, a pouch that never shows up, and the live twin's variants and wiring.
"""

from __future__ import annotations

import signal
import threading
import time

import numpy as np
import pytest
import zenoh

from rt_estimator.bus.messages import HeaterCommand, RigFrame, Truth, decode, encode
from rt_estimator.estimation.calibration import load_calibration
from rt_estimator.estimation.config import EstimatorConfig
from rt_estimator.offline.commission import Commissioning, CommissionOptions
from rt_estimator.services.commission import run_commission

from .harness import drain, estimates, start_daemon, status_of, wait_alive, wait_for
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


def test_the_file_it_writes_is_the_one_run_reads_and_serves_signs_from_the_first_frame(
    procs, sessions, hub, model_file
):
    """On the mirrored twin (the winding the prior gets wrong) with A's and B's heaters
    swapped and C's dead: commissioning names all three and writes the file where ``run
    --name est`` looks; ``run`` started on it serves A and B signed, rightly, from their
    first frame, and C (no sign learnt) not at all."""
    bus = sessions(listen=True)
    heaters = Heaters(bus)
    pouches = [a for p in "ABC" for a in ("--pouch", p)]
    procs.start("simulate", *pouches, "--variant", "mirrored", "--truth", "--swap-heaters",
                "A,B", "--dead-heater", "C", "--connect", hub)  # fmt: skip
    c = procs.start("commission", *pouches, "--pouch", "ghost", "--name", "est",
                    "--no-reach", "--watch", "2", "--wait", "30", "--pulse-max", "20",
                    "--connect", hub)  # fmt: skip
    text, _ = c.communicate(timeout=240)
    assert c.returncode == 1, text  # verdicts need fixing
    rows = {r[0]: r for r in map(str.split, text.splitlines())
            if r and r[0] in ("A", "B", "C", "ghost")}  # fmt: skip
    assert rows["A"][1:4] == ["swapped_heater", "B", "-1"]
    assert rows["B"][1:4] == ["swapped_heater", "A", "-1"]
    assert rows["C"][1] == "dead_heater" and rows["ghost"][1] == "no_frames"
    assert "A: swapped_heater: it moves with lpm/B/heater" in text
    assert "`rt-estimator run --name est` reads it" in text
    assert "rt-estimator actuate --pouch A --pouch B --pouch C --pouch ghost --pairs 40" in text
    path = EstimatorConfig(name="est").calibration_path()  # where `run --name est` looks
    cal = load_calibration(path, "est")
    assert cal.written_by == "commission"
    assert {p: (e.heater, e.orientation, e.verdict) for p, e in cal.pouches.items()} \
        == {"A": ("B", -1, "swapped_heater"), "B": ("A", -1, "swapped_heater")}  # fmt: skip
    last = heaters.last()
    assert sorted(last) == ["A", "B", "C", "ghost"] and not any(x.on for x in last.values())

    # `run` on that file (no --calibration: the default place for its name), then a heating
    got = bus.declare_subscriber("lpm/*/estimate", zenoh.handlers.FifoChannel(50_000))
    seen: list[Truth] = []
    bus.declare_subscriber(
        "lpm/*/truth", lambda s: seen.append(decode(Truth, s.payload.to_bytes()))
    )
    d = start_daemon(procs, hub, model_file)
    assert wait_alive(bus, timeout=60), d.poll() is not None and d.stdout.read()
    assert wait_for(lambda: status_of(bus).calibration.sources.get("file") == 2, 20)
    act = procs.start("actuate", "--pouch", "A", "--pouch", "B", "--schedule", "30:30",
                      "--connect", hub)  # fmt: skip

    def peak(p: str) -> float:
        return max((t.height_mm for t in list(seen) if t.pouch == p), default=0.0)

    assert wait_for(lambda: peak("A") > 0.8 and peak("B") > 0.8, 45), (peak("A"), peak("B"))
    procs.stop(act)
    assert procs.stop(d, signal.SIGTERM) == 0
    served = estimates(drain(got))
    first = {p: next(e for e in served if e.pouch == p) for p in "ABC"}
    for p in "AB":  # signed from the very first frame, never pending
        assert first[p].height_mm is not None and first[p].volume_ul is not None
        mine = [e for e in served if e.pouch == p]
        assert not any(e.flags.orientation_pending or e.flags.rest_pending for e in mine)
        true = {t.t_ns: t.height_mm for t in seen if t.pouch == p}
        pairs = np.array([(true[e.t_ns], e.height_mm) for e in mine if e.t_ns in true])
        assert len(pairs) > 500
        means = pairs[: len(pairs) // 60 * 60].reshape(-1, 60, 2).mean(axis=1)  # 0.5 s each
        assert means[:, 0].max() > 0.6 and np.corrcoef(means.T)[0, 1] > 0.95
        lifted = means[means[:, 0] > 0.4]  # inflated: the estimate is on the same side
        assert len(lifted) and np.all(lifted[:, 1] > 0.2), "a wrong sign while inflated"
    assert all(e.height_mm is None and e.flags.orientation_pending
               for e in served if e.pouch == "C")  # fmt: skip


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
