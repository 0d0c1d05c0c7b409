"""The live twin on a real bus: 120 Hz frames, heater commands, the dead-man."""

import signal
import time

import numpy as np

from rt_estimator.bus.messages import MarkerFrame, RigFrame, Truth, decode


class Listen:
    """Frames and truths received by a real subscriber, with their arrival times."""

    def __init__(self, session) -> None:
        self.got: list[tuple[float, str, bytes]] = []
        self.subs = [
            session.declare_subscriber(k, self._on)
            for k in ("lpm/*/markers", "lpm/rig/*/markers", "lpm/*/truth")
        ]

    def _on(self, sample) -> None:
        self.got.append((time.monotonic(), str(sample.key_expr), sample.payload.to_bytes()))

    def messages(self, key: str, kind, since: float = 0.0) -> list:
        return [(t, decode(kind, p)) for t, k, p in list(self.got) if k == key and t >= since]

    def wait(self, predicate, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not predicate():
            assert time.monotonic() < deadline, f"timed out waiting for {what}"
            time.sleep(0.05)


def test_twin_publishes_at_120_hz_follows_the_heater_and_trips_its_dead_man(procs, sessions, hub):
    hub_session = sessions(listen=True)
    bus = Listen(hub_session)
    twin = procs.start("simulate", "--pouch", "gripper-L", "--pouch", "gripper-R", "--truth",
                       "--seed", "3", "--rig", "gripper", "--connect", hub)  # fmt: skip
    left, right = "lpm/gripper-L/truth", "lpm/gripper-R/truth"
    bus.wait(lambda: bus.messages(left, Truth) and bus.messages(right, Truth), 30, "the twin")

    # A steady 120 Hz, and garbage on the heater key changes nothing.
    hub_session.put("lpm/gripper-L/heater", b"not a command")
    start = time.monotonic()
    time.sleep(2.0)
    frames = [f for _, f in bus.messages("lpm/rig/gripper/markers", RigFrame, since=start)]
    assert 200 <= len(frames) <= 280  # one rig frame a tick, both pouches in it
    assert all([p.pouch for p in f.pouches] == ["gripper-L", "gripper-R"] for f in frames)
    seqs = [f.seq for f in frames]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    period_ms = np.median(np.diff([f.t_ns for f in frames])) / 1e6
    assert abs(period_ms - 1000 / 120) < 0.5
    assert not bus.messages("lpm/gripper-L/markers", MarkerFrame)
    assert all(t.heater == 0.0 for _, t in bus.messages(left, Truth))

    # The actuator's commands heat the left pouch only.
    act = procs.start("actuate", "--pouch", "gripper-L", "--schedule", "40:5", "--connect", hub)
    bus.wait(lambda: any(t.heater == 1.0 for _, t in bus.messages(left, Truth)), 30, "heating")
    on_at = next(t for t, m in bus.messages(left, Truth) if m.heater == 1.0)
    time.sleep(2.0)
    plate = [m.plate_c for _, m in bus.messages(left, Truth, since=on_at)]
    assert plate[-1] > plate[0] + 5.0
    assert all(m.heater == 0.0 for _, m in bus.messages(right, Truth))

    # Kill the actuator: no OFF is ever sent, the twin's dead-man turns the heater off.
    act.send_signal(signal.SIGKILL)
    act.wait(10)
    killed = time.monotonic()
    bus.wait(lambda: any(m.heater == 0.0 for _, m in bus.messages(left, Truth, since=killed)),
             10, "the dead-man")  # fmt: skip
    off_at = next(t for t, m in bus.messages(left, Truth, since=killed) if m.heater == 0.0)
    assert 1.5 < off_at - killed < 4.0  # default dead-man: 2 s after the last heartbeat

    assert procs.stop(twin, signal.SIGTERM) == 0
    out = twin.stdout.read()
    assert "no heater command for 2.0 s" in out and "rejected heater command" in out


def test_per_pouch_publishes_a_marker_frame_per_pouch(procs, sessions, hub):
    bus = Listen(sessions(listen=True))
    twin = procs.start("simulate", "--pouch", "p1", "--pouch", "p2", "--per-pouch", "--connect",
                       hub)  # fmt: skip
    bus.wait(lambda: bus.messages("lpm/p1/markers", MarkerFrame)
             and bus.messages("lpm/p2/markers", MarkerFrame), 30, "per-pouch frames")  # fmt: skip
    assert not bus.messages("lpm/rig/twin/markers", RigFrame)
    assert procs.stop(twin) == 0
