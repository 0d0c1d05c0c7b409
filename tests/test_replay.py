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
