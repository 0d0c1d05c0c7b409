"""The heating schedule, the actuator's safety, and its process on a real bus."""

import math
import signal
import threading
import time

import numpy as np
import pytest

from rt_estimator.bus.messages import HeaterCommand, decode
from rt_estimator.plant.actuator import Actuator
from rt_estimator.plant.schedule import Decision, Schedule, ScheduleSource
from rt_estimator.services.actuator import run_actuators


def drive(actuator: Actuator, until_s: float) -> list[HeaterCommand]:
    """Everything the actuator sends up to ``until_s``, polled at its due times."""
    out, t = [], 0.0
    while t <= until_s and not actuator.finished:
        out += actuator.poll(t)
        t = actuator.next_due(t)
    return out


class Always:
    """A source that always wants the heater on at ``duty`` (a stuck controller)."""

    def __init__(self, duty: float = 1.0) -> None:
        self.duty = duty

    def decide(self, t_s: float) -> Decision:
        return Decision(True, self.duty, "control")

    def next_change(self, t_s: float) -> float:
        return math.inf


# ------------------------------------------------------------ schedule


def test_random_schedule_is_the_papers():
    s = Schedule.random(0, "p1", 300)
    t_on, t_off = np.array(s.pairs).T
    assert set(t_on) <= set(range(1, 41)) and set(t_off) <= set(range(5, 16))
    assert len(set(t_on)) > 30 and len(set(t_off)) == 11
    assert s.repeats == 5 and s.pause_s == 7.5 and s.source == "schedule"
    assert s == Schedule.random(0, "p1", 300)
    assert s != Schedule.random(0, "p2", 300) != Schedule.random(1, "p1", 300)


def test_each_pair_is_repeated_then_paused():
    s = Schedule.parse("2:1, 3:2", repeats=2, pause_s=1.5)
    assert s.pairs == ((2.0, 1.0), (3.0, 2.0)) and s.source == "explicit"
    segs = [(g.start_s, g.end_s, g.on, g.cycle, g.repeat) for g in s.steps()]
    assert segs == [
        (0.0, 2.0, True, 0, 0), (2.0, 3.0, False, 0, 0),
        (3.0, 5.0, True, 0, 1), (5.0, 7.5, False, 0, 1),  # the pause lengthens the last off
        (7.5, 10.5, True, 1, 0), (10.5, 12.5, False, 1, 0),
        (12.5, 15.5, True, 1, 1), (15.5, 19.0, False, 1, 1),
    ]  # fmt: skip
    assert s.duration_s == 19.0
    h = s.heater(10)
    assert len(h) == 190 and h[:20].tolist() == [1.0] * 20 and h[20:30].tolist() == [0.0] * 10
    assert h[75] == 1.0 and h[74] == 0.0
    assert s.heater(10, 200)[190:].tolist() == [0.0] * 10  # off after the end


def test_paper_cycle_lasts_five_times_the_pair_plus_the_pause():
    assert Schedule(pairs=((10.0, 5.0),)).duration_s == 5 * 15 + 7.5


def test_schedule_text_and_files(tmp_path):
    f = tmp_path / "s.txt"
    f.write_text("# t_on:t_off\n10:5\n20:8   # long one\n")
    assert Schedule.parse(f.read_text()).pairs == ((10.0, 5.0), (20.0, 8.0))
    for bad, why in (("10-5", "bad schedule item"), ("0:5", "bad pair"), ("", "bad schedule")):
        with pytest.raises(ValueError, match=why):
            Schedule.parse(bad)
    with pytest.raises(ValueError, match="repeats"):
        Schedule(pairs=((1.0, 1.0),), repeats=0)


# ------------------------------------------------------------ actuator


def test_commands_on_every_transition_plus_heartbeats():
    a = Actuator("p", ScheduleSource(Schedule.parse("1:1.2", repeats=2, pause_s=0.5)), t0_ns=100)
    cmds = drive(a, 100.0)
    assert a.finished
    changes = [(c.t_ns, c.on, c.repeat) for c in cmds if c.reason == "transition"]
    assert changes == [
        (100, True, 0), (100 + 1_000_000_000, False, 0),
        (100 + 2_200_000_000, True, 1), (100 + 3_200_000_000, False, 1),
    ]  # fmt: skip
    beats = [c for c in cmds if c.reason == "heartbeat"]
    assert len(beats) >= 6 and all(c.cycle == 0 for c in beats)
    gaps = np.diff([c.t_ns for c in cmds]) / 1e9
    assert gaps.max() <= 0.5 + 1e-9
    assert [c.seq for c in cmds] == list(range(len(cmds)))
    assert all(c.t_on_s == 1.0 and c.t_off_s == 1.2 for c in cmds[:-1])
    assert all(c.duty == (1.0 if c.on else 0.0) for c in cmds)
    last = a.stop(5.0)
    assert last.on is False and last.reason == "stop" and last.seq == len(cmds)


def test_max_on_time_forces_a_cooldown_whatever_the_source_wants():
    a = Actuator("p", Always(), max_on_s=2.0, cooldown_s=1.0, heartbeat_s=0.5)
    cmds = drive(a, 7.0)
    changes = [(round(c.t_ns / 1e9, 6), c.on, c.reason) for c in cmds if c.reason != "heartbeat"]
    assert changes == [
        (0.0, True, "transition"), (2.0, False, "max_on_time"),
        (3.0, True, "transition"), (5.0, False, "max_on_time"), (6.0, True, "transition"),
    ]  # fmt: skip
    assert all(c.source == "control" for c in cmds)


def test_a_duty_change_is_a_transition():
    src = Always(0.3)
    a = Actuator("p", src)
    assert [c.duty for c in a.poll(0.0)] == [0.3]
    assert a.poll(0.1) == []
    src.duty = 0.6
    assert [(c.duty, c.reason) for c in a.poll(0.2)] == [(0.6, "transition")]


def test_bad_pouch_id_or_limits_are_refused():
    with pytest.raises(ValueError, match="invalid pouch id"):
        Actuator("a/b", Always())
    with pytest.raises(ValueError, match="max_on_s"):
        Actuator("a", Always(), max_on_s=0)


# ------------------------------------------------------------ on the bus


class Heard:
    """HeaterCommands received by a real subscriber (the callback only appends)."""

    def __init__(self, session, key: str = "lpm/*/heater") -> None:
        self.payloads: list[bytes] = []
        self.sub = session.declare_subscriber(
            key, lambda s: self.payloads.append(s.payload.to_bytes())
        )

    def commands(self, pouch: str | None = None) -> list[HeaterCommand]:
        cmds = [decode(HeaterCommand, p) for p in list(self.payloads)]
        return [c for c in cmds if pouch is None or c.pouch == pouch]

    def wait(self, predicate, timeout: float = 20.0) -> None:
        deadline = time.monotonic() + timeout
        while not predicate():
            assert time.monotonic() < deadline, "timed out waiting for heater commands"
            time.sleep(0.05)


def test_an_exception_in_the_source_still_leaves_the_heater_off(sessions):
    heard = Heard(sessions(listen=True))
    speaker = sessions()

    class Faulty(Always):
        def decide(self, t_s: float) -> Decision:
            if t_s > 0.3:
                raise RuntimeError("controller crashed")
            return super().decide(t_s)

        def next_change(self, t_s: float) -> float:
            return t_s + 0.1

    with pytest.raises(RuntimeError, match="controller crashed"):
        run_actuators(speaker, [Actuator("p", Faulty())], threading.Event())
    heard.wait(lambda: any(not c.on for c in heard.commands()), timeout=5)
    cmds = heard.commands()
    assert any(c.on for c in cmds)
    assert cmds[-1].on is False and cmds[-1].reason == "stop"


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_to_the_process_leaves_every_heater_off(procs, sessions, hub, sig):
    heard = Heard(sessions(listen=True))
    p = procs.start("actuate", "--pouch", "L", "--pouch", "R", "--schedule", "30:5",
                    "--connect", hub)  # fmt: skip
    heard.wait(lambda: all(any(c.on for c in heard.commands(x)) for x in ("L", "R")))
    assert procs.stop(p, sig) == 0
    heard.wait(lambda: all(not heard.commands(x)[-1].on for x in ("L", "R")), timeout=5)
    for pouch in ("L", "R"):
        last = heard.commands(pouch)[-1]
        assert last.reason == "stop" and last.duty == 0.0


def test_the_process_ends_with_off_when_its_schedule_ends(procs, sessions, hub):
    heard = Heard(sessions(listen=True))
    p = procs.start("actuate", "--pouch", "p", "--schedule", "0.6:0.4", "--repeats", "2",
                    "--pause", "0", "--connect", hub)  # fmt: skip
    assert p.wait(30) == 0
    heard.wait(lambda: heard.commands() and heard.commands()[-1].reason == "stop", timeout=5)
    cmds = heard.commands()
    assert [c.on for c in cmds if c.reason == "transition"][-2:] == [True, False]
    assert cmds[-1].on is False


def test_a_bad_schedule_is_a_clear_error(procs, hub):
    p = procs.start("actuate", "--pouch", "p", "--schedule", "ten:5", "--connect", hub)
    out, _ = p.communicate(timeout=30)
    assert p.returncode == 2 and "bad schedule item 'ten:5'" in out
