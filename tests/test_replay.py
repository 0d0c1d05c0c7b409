"""Reading recordings back, and replaying them over real Zenoh with a real process."""

from __future__ import annotations

import logging
import signal
import subprocess
import sys
import time
from collections import Counter

import msgspec
import pytest
import zenoh

from rt_estimator.bus.messages import HeaterCommand, MarkerFrame, encode
from rt_estimator.recording.reader import read_messages, read_raw, summary
from rt_estimator.recording.writer import RecordingWriter, RotatingRecorder
from tests.harness import drain
from tests.test_recorder import estimate, frame

T0 = 1_800_000_000_000_000_000


def heater(seq: int, on: bool) -> bytes:
    return encode(HeaterCommand(pouch="p1", seq=seq, t_ns=T0 + seq, on=on))


def test_read_messages_in_log_time_order_across_files_with_filters(tmp_path):
    with RotatingRecorder(tmp_path, "r", max_bytes=4_000, flush_interval_s=0) as rec:
        for i in range(200):
            rec.write("lpm/p1/markers", frame(i), T0 + 2 * i * 1_000_000)
            rec.write("lpm/p2/markers", frame(i, "p2"), T0 + (2 * i + 1) * 1_000_000)
            if i % 20 == 0:
                rec.write("lpm/p1/estimate", estimate(i), T0 + 2 * i * 1_000_000 + 1)
    assert len(rec.files) > 2
    # a second, interleaved recording (another recorder on the same rig)
    with RecordingWriter(tmp_path / "other.mcap") as w:
        for i in range(50):
            w.write("lpm/p3/markers", frame(i, "p3"), T0 + i * 7_000_000 + 5)
        w.write("lpm/p3/markers", b'{"pouch": "p3"}', T0 + 1)  # JSON, but not a MarkerFrame
        w.write("lab/notes", b'{"note": "no message type"}', T0 + 2)

    skipped: Counter[str] = Counter()
    got = list(read_messages(tmp_path, skipped=skipped))
    times = [t for _, _, t in got]
    assert times == sorted(times) and len(got) == 400 + 10 + 50
    assert skipped == {"invalid": 1, "unknown_topic": 1}
    assert all(isinstance(m, MarkerFrame) for topic, m, _ in got if topic.endswith("markers"))

    p1 = [m.seq for _, m, _ in read_messages(rec.files, "lpm/p1/markers")]
    assert p1 == list(range(200))
    both = {topic for topic, _, _ in read_messages(tmp_path, ["lpm/p2/*", "lpm/*/estimate"])}
    assert both == {"lpm/p2/markers", "lpm/p1/estimate"}


def test_crashed_file_reads_up_to_the_break_with_a_warning(tmp_path, caplog):
    path = tmp_path / "c.mcap"
    with RecordingWriter(path) as w:
        for chunk in range(3):
            for i in range(30):
                w.write("lpm/p1/markers", frame(chunk * 30 + i), T0 + chunk * 30 + i)
            w.flush()
    path.write_bytes(path.read_bytes()[:-400])  # no footer, no summary
    with caplog.at_level(logging.WARNING):
        seqs = [m.seq for _, m, _ in read_messages(path)]
    assert seqs == list(range(90))
    assert "recover" in caplog.text
    s = summary(path)
    assert not s.complete and s.messages == 90 and s.topics == {"lpm/p1/markers": 90}


def test_not_an_mcap_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"hello")
    with pytest.raises(ValueError, match="not an MCAP file"):
        list(read_raw(bad))


def replay_file(path, n: int = 60, spacing_ms: int = 20) -> list[tuple[str, bytes]]:
    """Markers every ``spacing_ms``, a heater command now and then, and estimates.

    Returns the inputs (markers, heater), in the order a default replay publishes them.
    """
    inputs = []
    with RecordingWriter(path) as w:
        for i in range(n):
            t = T0 + i * spacing_ms * 1_000_000
            m = frame(i)
            w.write("lpm/p1/markers", m, t)
            w.write("lpm/p1/estimate", estimate(i), t)
            inputs.append(("lpm/p1/markers", m))
            if i % 15 == 0:
                h = heater(i, i % 30 == 0)
                w.write("lpm/p1/heater", h, t + 1)
                inputs.append(("lpm/p1/heater", h))
    return inputs


def receive_replay(procs, sub, *args: str) -> tuple[list[tuple[str, bytes]], float, str]:
    """Run ``rt-estimator replay ARGS``; what the subscriber got, its time span, the output."""
    p = procs.start("replay", *args)
    got, stamps = [], []
    quiet_since = None
    while quiet_since is None or time.monotonic() - quiet_since < 0.5:
        sample = sub.try_recv()
        if sample is not None:
            got.append((str(sample.key_expr), sample.payload.to_bytes()))
            stamps.append(time.perf_counter())
            quiet_since = None if p.poll() is None else time.monotonic()
            continue
        if p.poll() is not None and quiet_since is None:
            quiet_since = time.monotonic()  # exited: collect what is still in flight
        time.sleep(0.001)
    out = p.stdout.read()
    assert p.returncode == 0, out
    return got, (stamps[-1] - stamps[0]) if stamps else 0.0, out


@pytest.mark.slow
def test_replay_publishes_the_recorded_inputs_in_order_with_their_spacing(
    tmp_path, sessions, hub, procs
):
    path = tmp_path / "rec.mcap"
    inputs = replay_file(path)  # 60 frames 20 ms apart: 1.18 s
    bus_s = sessions(listen=True)
    sub = bus_s.declare_subscriber("lpm/**", zenoh.handlers.RingChannel(10_000))

    got, span, out = receive_replay(procs, sub, str(path), "--connect", hub)
    # The same messages, in order (estimates are not inputs), their stamps moved by one offset
    # so that the first is now: a live estimator checks them against its own clock.
    assert [k for k, _ in got] == [k for k, _ in inputs]
    sent = [msgspec.json.decode(p) for _, p in got]
    recorded = [msgspec.json.decode(p) for _, p in inputs]
    shifts = {a["t_ns"] - b["t_ns"] for a, b in zip(sent, recorded, strict=True)}
    assert len(shifts) == 1 and abs(shifts.pop() - (time.time_ns() - T0)) < 60e9  # T0: logged
    assert [{**a, "t_ns": 0} for a in sent] == [{**b, "t_ns": 0} for b in recorded]
    assert 0.8 < span < 3.0, span  # spacing respected (loosely: this is not a timing test)
    assert "replayed 64 messages on 2 topics" in out

    got, _, _ = receive_replay(procs, sub, str(path), "--keep-time", "--connect", hub)
    assert got == inputs  # as recorded, byte for byte

    got, fast, _ = receive_replay(procs, sub, str(path), "--max", "--all", "--keep-time",
                                  "--connect", hub)  # fmt: skip
    assert [x for x in got if not x[0].endswith("estimate")] == inputs
    assert sum(t.endswith("estimate") for t, _ in got) == 60
    assert fast < span / 2, (fast, span)


@pytest.mark.slow
def test_replay_stops_cleanly_on_sigint(tmp_path, sessions, hub, procs):
    path = tmp_path / "long.mcap"
    with RecordingWriter(path) as w:
        w.write("lpm/p1/markers", frame(0), T0)
        w.write("lpm/p1/markers", frame(1), T0 + 600 * 10**9)  # ten minutes later
    bus_s = sessions(listen=True)
    sub = bus_s.declare_subscriber("lpm/**", zenoh.handlers.RingChannel(16))
    p = procs.start("replay", str(path), "--connect", hub)
    deadline = time.monotonic() + 30
    while sub.try_recv() is None:
        assert time.monotonic() < deadline and p.poll() is None
        time.sleep(0.01)
    t = time.monotonic()
    assert procs.stop(p, signal.SIGINT) == 0
    assert time.monotonic() - t < 3
    assert "replayed 1 messages" in p.stdout.read()


def test_bad_key_expressions_are_clear_errors(tmp_path):
    path = tmp_path / "r.mcap"
    replay_file(path, n=3)
    for args, code in (
        (["replay", str(path), "--key", "/bad"], 2),
        (["record", str(tmp_path), "--key", "a//b"], 2),
    ):
        out = subprocess.run(
            [sys.executable, "-m", "rt_estimator", *args], capture_output=True, text=True
        )
        assert out.returncode == code and "invalid key expression" in out.stderr


def test_passes_and_start_offset_continue_the_sequence_from_the_offset(tmp_path, sessions, hub):
    import io

    from rt_estimator.bus.session import BusOptions
    from rt_estimator.ops.progress import Progress
    from rt_estimator.recording.replay import replay

    path = tmp_path / "rec.mcap"
    replay_file(path)  # 60 frames 20 ms apart from T0, heater commands at frames 0, 15, 30, 45
    bus_s = sessions(listen=True)
    sub = bus_s.declare_subscriber("lpm/**", zenoh.handlers.RingChannel(10_000))
    lines = io.StringIO()
    report = replay(path, BusOptions(connect=(hub,)), speed=None, passes=2, start_offset_s=0.5,
                    progress=Progress("replay", lines, every_s=0))  # fmt: skip
    got = [(str(s.key_expr), msgspec.json.decode(s.payload.to_bytes())) for s in drain(sub)]
    # From 0.5 s on: frames 25-59 and the heater at 30 and 45, twice; the second pass's
    # sequence numbers continue the first's, its stamps come after them.
    frames = [m for k, m in got if k.endswith("markers")]
    heater = [m for k, m in got if k.endswith("heater")]
    assert [f["seq"] for f in frames] == list(range(25, 60)) + list(range(60, 95))
    assert [h["seq"] for h in heater] == [30, 45, 46, 61]
    assert [f["t_ns"] for f in frames] == sorted(f["t_ns"] for f in frames)
    assert report.messages == len(got) == 74 and report.passes == 2
    shown = lines.getvalue().splitlines()
    assert shown and all(line.startswith("replay: ") and "messages" in line for line in shown)
    assert "pass 2 of 2" in shown[-1] and " of 0.7 s" in shown[-1]

    with pytest.raises(ValueError, match="past the end of the recording"):
        replay(path, BusOptions(connect=(hub,)), speed=None, start_offset_s=5.0)


@pytest.mark.slow
def test_loop_replays_until_interrupted(tmp_path, sessions, hub, procs):
    path = tmp_path / "rec.mcap"
    replay_file(path, n=30)  # 0.58 s a pass
    bus_s = sessions(listen=True)
    sub = bus_s.declare_subscriber("lpm/*/markers", zenoh.handlers.RingChannel(10_000))
    p = procs.start("replay", str(path), "--loop", "--start-offset", "0.2", "--connect", hub)
    got: list[dict] = []
    deadline = time.monotonic() + 30
    while len(got) < 3 * 20 + 5:  # into a fourth pass
        assert time.monotonic() < deadline and p.poll() is None, p.stdout.read()
        s = sub.try_recv()
        if s is None:
            time.sleep(0.01)
            continue
        got.append(msgspec.json.decode(s.payload.to_bytes()))
    assert procs.stop(p, signal.SIGINT) == 0
    out = p.stdout.read()
    assert "replayed" in out and "passes)" in out
    seqs = [m["seq"] for m in got]
    assert seqs == list(range(10, 10 + len(seqs)))  # frames 10-29, then on without a break


def test_progress_redraws_on_a_terminal_and_prints_lines_elsewhere():
    import io

    from rt_estimator.ops.progress import Progress, duration

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    log, tty = io.StringIO(), Tty()
    quiet = Progress("x", log)
    assert not quiet.due() and quiet.every_s == 5.0  # a log: a line every 5 s, not now
    for stream in (log, tty):
        p = Progress("x", stream, every_s=0)
        assert p.due()
        p.show("1 of 4", 0.25)
        p.show("2 of 4")
        p.close()
    assert log.getvalue().splitlines()[0].startswith("x: 1 of 4, 25 %, ETA ")
    assert log.getvalue().splitlines()[1] == "x: 2 of 4" and "\r" not in log.getvalue()
    assert tty.getvalue().startswith("\r\033[Kx: 1 of 4") and tty.getvalue().endswith("\r\033[K")
    assert (duration(61), duration(3725)) == ("1:01", "1:02:05")
