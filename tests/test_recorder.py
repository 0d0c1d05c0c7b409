"""Recording to MCAP: the writer, rotation, disk failures, the record process, kill -9 + recover.

Real files read back with the ``mcap`` package and with an independent reader
(``@mcap/core`` on Node), real Zenoh sessions on loopback, real processes.
"""

from __future__ import annotations

import io
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader

from rt_estimator.bus.keys import recorder_key
from rt_estimator.bus.messages import (
    Estimate,
    MarkerFrame,
    Prediction,
    RecorderStatus,
    decode,
    encode,
    schema_text,
)
from rt_estimator.bus.session import BusOptions
from rt_estimator.cli.main import main
from rt_estimator.recording.reader import read_messages
from rt_estimator.recording.recover import RecoverReport, is_complete, recover, salvage
from rt_estimator.recording.writer import RecordingWriter, RotatingRecorder
from rt_estimator.services.recorder import start_recorder

from .harness import fill

ROOT = Path(__file__).resolve().parent.parent
NODE_READER = ROOT / "tests" / "mcap_reader"


def frame(seq: int, pouch: str = "p1") -> bytes:
    return encode(
        MarkerFrame(
            pouch=pouch,
            seq=seq,
            t_ns=time.time_ns(),
            markers=[(10.0 + seq % 7, -4.5, 101.25), (1.0, 2.0, 3.0), None, (0, 0, 0), (5, 6, 7)],
        )
    )


def estimate(seq: int, pouch: str = "p1") -> bytes:
    pred = Prediction(
        horizon_frames=30,
        horizon_s=0.25,
        markers=[(1.0, 2.0, 3.0)] * 5,
        height_mm=1.5,
        volume_ul=2.0,
    )
    return encode(
        Estimate(
            pouch=pouch,
            seq=seq,
            t_ns=seq,
            publish_ns=seq + 1,
            model_id="m1",
            height_mm=1.0,
            volume_ul=1.5,
            predictions=[pred],
        )
    )


def count_in(data: bytes) -> int:
    """Messages readable from raw bytes, as a crash would leave them on disk."""
    from mcap.records import Message

    report = RecoverReport(source=Path("snapshot"))
    return sum(isinstance(r, Message) for r in salvage(io.BytesIO(data), report))


# ---- the writer ---------------------------------------------------------------------------


def test_writer_channels_schemas_and_metadata(tmp_path):
    path = tmp_path / "a.mcap"
    with RecordingWriter(path, metadata={"source": "test", "config": {"n": 3}}) as w:
        for i in range(20):
            w.write("lpm/p1/markers", frame(i), 1_000 + i)
            w.write("lpm/p1/estimate", estimate(i), 1_000 + i, publish_time_ns=2_000 + i)
        w.write("lab/notes", b'{"text": "unknown topic, JSON"}', 1_100)
        w.write("lpm/p1/markers", b"\x00 not json", 1_101)
        w.write("lab/garbage", b"{truncated", 1_102)
    assert (w.messages, w.unknown, w.rejected) == (41, 1, 2)

    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(channels) == {"lpm/p1/markers", "lpm/p1/estimate", "lab/notes"}
        assert {c.message_encoding for c in channels.values()} == {"json"}
        assert channels["lab/notes"].schema_id == 0
        for topic, kind in (("lpm/p1/markers", "MarkerFrame"), ("lpm/p1/estimate", "Estimate")):
            schema = summary.schemas[channels[topic].schema_id]
            assert (schema.name, schema.encoding) == (kind, "jsonschema")
            committed = (ROOT / "schemas" / f"{kind}.json").read_text()
            assert schema.data.decode() == committed
            assert json.loads(schema.data)["type"] == "object"  # Foxglove needs an object root
        assert summary.statistics.channel_message_counts[channels["lpm/p1/markers"].id] == 20
        (meta,) = list(reader.iter_metadata())
        assert meta.name == "rt_estimator"
        assert {"rt_estimator", "python", "eclipse-zenoh", "mcap"} <= set(meta.metadata)
        assert meta.metadata["source"] == "test" and json.loads(meta.metadata["config"]) == {"n": 3}
        times = [
            (m.log_time, m.publish_time) for _, c, m in reader.iter_messages() if "est" in c.topic
        ]
        assert times[0] == (1_000, 2_000)


def test_flush_bounds_what_a_crash_loses(tmp_path):
    path = tmp_path / "f.mcap"
    w = RecordingWriter(path, flush_interval_s=0.05)
    for i in range(10):
        w.write("lpm/p1/markers", frame(i), i)
    assert count_in(path.read_bytes()) == 0  # all in the open chunk
    time.sleep(0.06)
    w.write("lpm/p1/markers", frame(10), 10)  # due: this write closes the chunk
    for i in range(11, 16):
        w.write("lpm/p1/markers", frame(i), i)
    assert count_in(path.read_bytes()) == 11 == w.flushed
    time.sleep(0.06)
    w.maybe_flush()  # what an idle recorder does: quiet data reaches the disk on time too
    assert count_in(path.read_bytes()) == 16
    w.close()
    assert is_complete(path)


# ---- rotation -------------------------------------------------------------------------------


def test_rotation_by_size_makes_self_contained_files(tmp_path):
    n = 600
    with RotatingRecorder(
        tmp_path, "r", {"model_id": "m1"}, max_bytes=8_000, flush_interval_s=0
    ) as rec:
        for i in range(n):
            rec.write("lpm/p1/markers", frame(i), 1_000_000 + i)
    files = sorted(tmp_path.glob("r_*.mcap"), key=lambda p: int(p.stem.split("_")[1]))
    assert len(files) >= 3 and files == rec.files
    assert [p.name for p in files] == [f"r_{i}.mcap" for i in range(len(files))]
    total = 0
    for p in files:
        with open(p, "rb") as f:
            reader = make_reader(f)
            s = reader.get_summary()  # each one complete, with its own schema, channel, metadata
            json_channels = [c for c in s.channels.values() if c.message_encoding == "json"]
            assert len(json_channels) == 1 and json_channels[0].schema_id in s.schemas
            assert [m.metadata["model_id"] for m in reader.iter_metadata()] == ["m1"]
            counts = s.statistics.channel_message_counts
            total += counts[json_channels[0].id]  # the rest are the Foxglove 3D channels
    assert total == n == rec.messages and rec.lost == 0
    seqs = [m.seq for _, m, _ in read_messages(tmp_path)]
    assert seqs == list(range(n))

    with RotatingRecorder(tmp_path, "r", flush_interval_s=0) as again:  # never overwrites
        again.write("lpm/p1/markers", frame(0), 1)
    assert again.files == [tmp_path / f"r_{len(files)}.mcap"]


def test_rotation_by_duration(tmp_path):
    with RotatingRecorder(tmp_path, "d", max_seconds=0.05, flush_interval_s=0) as rec:
        for i in range(40):
            rec.write("lpm/p1/markers", frame(i), i)
            time.sleep(0.005)
    assert len(rec.files) >= 3
    assert all(is_complete(p) for p in rec.files)
    assert sum(1 for _ in read_messages(rec.files)) == 40


# ---- disk failures ----------------------------------------------------------------------------


def test_unwritable_directory_counts_losses_and_resumes(tmp_path):
    blocker = tmp_path / "blocker"
    blocker.write_text("a file where the recording's parent directory should be")
    rec = RotatingRecorder(blocker / "rec", "u", retry_s=0.05, flush_interval_s=0)
    for i in range(10):
        rec.write("lpm/p1/markers", frame(i), i)
    st = rec.status()
    assert not st.ok and st.file is None and st.lost == 10 and st.messages == 0
    assert "Not a directory" in st.error

    blocker.unlink()
    blocker.mkdir()  # writing works again
    time.sleep(0.06)
    for i in range(10, 20):
        rec.write("lpm/p1/markers", frame(i), i)
    st = rec.status()
    assert st.ok and st.error is None and st.file and (st.messages, st.lost) == (10, 10)
    rec.close()
    assert [m.seq for _, m, _ in read_messages(blocker / "rec")] == list(range(10, 20))


def test_disk_full_counts_every_loss_and_resumes(tiny_disk):
    rec = RotatingRecorder(tiny_disk / "rec", "full", retry_s=0.05, flush_interval_s=0)
    sent = 0

    def send(n: int) -> None:
        nonlocal sent
        for _ in range(n):
            rec.write("lpm/p1/markers", frame(sent), sent)
            sent += 1

    send(50)
    assert rec.status().ok
    filler = fill(tiny_disk)
    send(50)
    st = rec.status()
    assert not st.ok and "No space left" in st.error and st.lost > 0
    time.sleep(0.06)
    send(20)  # retries fail too, and leave no empty broken files behind
    assert len(list((tiny_disk / "rec").glob("*.mcap"))) == 1

    filler.unlink()  # space returns
    time.sleep(0.06)
    send(50)
    st = rec.status()
    assert st.ok and st.error is None and st.file.endswith("full_1.mcap")
    rec.close()
    assert rec.messages + rec.lost == sent  # every message is on disk or counted lost

    first, second = (tiny_disk / "rec" / f"full_{i}.mcap" for i in (0, 1))
    assert not is_complete(first) and is_complete(second)
    assert recover(first).messages >= 50  # what was on disk before it filled up
    # Everything counted as written reads back. A chunk that reached the disk whole just
    # before a later write of the same flush failed is counted lost yet salvaged: at most
    # the lost ones come back on top.
    on_disk = sum(1 for _ in read_messages(tiny_disk / "rec"))
    assert rec.messages <= on_disk <= rec.messages + rec.lost


# ---- recover --------------------------------------------------------------------------------


def chunked_recording(path: Path, chunks: int = 6, per_chunk: int = 40) -> None:
    with RecordingWriter(path, {"run": "r1"}) as w:
        for c in range(chunks):
            for i in range(per_chunk):
                seq = c * per_chunk + i
                w.write("lpm/p1/markers", frame(seq), 1_000 + seq)
            w.flush()


def test_recover_truncated_files_keeps_every_whole_chunk(tmp_path):
    src = tmp_path / "whole.mcap"
    chunked_recording(src)
    data = src.read_bytes()
    previous = -1
    for cut in range(200, len(data), max(1, len(data) // 23)):
        crashed = tmp_path / f"cut_{cut}.mcap"
        crashed.write_bytes(data[:cut])
        out = tmp_path / f"fixed_{cut}.mcap"
        report = recover(crashed, out)
        assert report.stopped and report.readable_bytes <= cut
        with open(out, "rb") as f:
            reader = make_reader(f)
            seqs = [decode(MarkerFrame, m.data).seq for _, _, m in reader.iter_messages()]
            names = [m.name for m in reader.iter_metadata()]
        assert seqs == list(range(len(seqs))) and len(seqs) == report.messages
        assert len(seqs) % 40 == 0 and len(seqs) >= previous  # whole chunks, more as cut grows
        assert names[-1] == "rt_estimator.recover"
        assert names[0] == "rt_estimator" or not seqs  # the first metadata record was kept
        previous = len(seqs)
    assert previous >= 200


def test_recover_skips_a_corrupt_chunk_and_keeps_the_rest(tmp_path):
    src = tmp_path / "bitrot.mcap"
    chunked_recording(src)
    with open(src, "rb") as f:
        third = make_reader(f).get_summary().chunk_indexes[2]
    data = bytearray(src.read_bytes())
    data[third.chunk_start_offset + third.chunk_length // 2] ^= 0xFF  # in its compressed data
    src.write_bytes(bytes(data[:-100]))  # and no footer
    out = tmp_path / "out.mcap"
    report = recover(src, out)
    assert report.bad_chunks == 1 and report.messages == 200
    seqs = [m.seq for _, m, _ in read_messages(out)]
    assert seqs == [*range(80), *range(120, 240)]


def test_recover_in_place_keeps_the_original_and_leaves_good_files(tmp_path):
    good = tmp_path / "good.mcap"
    chunked_recording(good, chunks=2)
    before = good.read_bytes()
    assert recover(good).already_valid and good.read_bytes() == before

    crashed = tmp_path / "rec_3.mcap"
    crashed.write_bytes(before[:-300])
    report = recover(crashed)
    assert report.output == crashed and is_complete(crashed)
    assert (tmp_path / "rec_3.mcap.crashed").read_bytes() == before[:-300]
    assert not list(tmp_path.glob("*.tmp"))

    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an MCAP file at all")
    with pytest.raises(ValueError, match="not an MCAP file"):
        recover(junk)
    assert junk.read_bytes() == b"this is not an MCAP file at all"


def test_cli_info_and_recover(tmp_path, capsys):
    path = tmp_path / "c.mcap"
    chunked_recording(path, chunks=3)
    path.write_bytes(path.read_bytes()[:-200])
    assert main(["info", str(path)]) == 0
    assert "NO FOOTER" in capsys.readouterr().out
    assert main(["recover", str(path)]) == 0
    assert "recovered 120 messages" in capsys.readouterr().out
    assert main(["info", "--json", str(tmp_path)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["complete"] and info["topics"] == {"lpm/p1/markers": 120}
    assert main(["recover", str(tmp_path / "missing.mcap")]) == 1


# ---- the independent reader -----------------------------------------------------------------


def test_node_reader_sees_what_python_wrote(tmp_path):
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed")
    if not (NODE_READER / "node_modules" / "@mcap" / "core").is_dir():
        pytest.skip("run `npm ci --prefix tests/mcap_reader` to install the Node MCAP reader")
    with RotatingRecorder(tmp_path, "n", {"model_id": "m1"}, max_bytes=30_000) as rec:
        for i in range(500):
            rec.write("lpm/p1/markers", frame(i), 10_000 + i)
            rec.write("lpm/p2/markers", frame(i, "p2"), 10_000 + i)
            if i % 5 == 0:
                rec.write("lpm/p1/estimate", estimate(i), 10_000 + i)
        rec.write("lab/notes", b'{"n": 1}', 20_000)
    for path in rec.files:
        out = subprocess.run([node, str(NODE_READER / "read.mjs"), str(path)], capture_output=True)
        assert out.returncode == 0, out.stderr.decode()
        js = json.loads(out.stdout)
        with open(path, "rb") as f:
            s = make_reader(f).get_summary()
        python = {
            s.channels[c].topic: n for c, n in s.statistics.channel_message_counts.items() if n
        }
        assert {t: v["count"] for t, v in js["topics"].items()} == python
        assert all(v["badJson"] == 0 for v in js["topics"].values())
        assert all(js["rootIsObject"].values()) and js["metadata"] == ["rt_estimator"]


# ---- the record process ---------------------------------------------------------------------


def wait_matched(pub: zenoh.Publisher, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not pub.matching_status.matching:
        assert time.monotonic() < deadline, "the recorder never subscribed"
        time.sleep(0.01)


def next_status(sub, until, timeout: float = 10.0) -> RecorderStatus | None:
    """The first status received for which ``until`` holds, or None after ``timeout``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        sample = sub.try_recv()
        if sample is None:
            time.sleep(0.01)
            continue
        st = decode(RecorderStatus, sample.payload.to_bytes())
        if until(st):
            return st
    return None


@pytest.mark.slow
def test_started_recorder_reports_status_resumes_and_finishes_on_sigterm(sessions, hub, tmp_path):
    bus_s = sessions(listen=True)
    blocker = tmp_path / "blocker"
    blocker.write_text("not a directory (yet)")
    rec = start_recorder(
        blocker / "rec",
        bus=BusOptions(connect=(hub,)),
        metadata={"model_id": "m7"},
        prefix="s",
        name="t1",
    )
    try:
        assert rec.status_key == recorder_key("t1")
        status = bus_s.declare_subscriber(rec.status_key, zenoh.handlers.RingChannel(64))
        pub = bus_s.declare_publisher("lpm/p1/markers")
        health = bus_s.declare_publisher("lpm/@estimator/e1/health")
        wait_matched(pub)
        for i in range(20):
            pub.put(frame(i))
            time.sleep(0.005)
        st = next_status(status, lambda s: s.lost >= 20)
        assert st and not st.ok and "Not a directory" in st.error and st.file is None

        blocker.unlink()
        blocker.mkdir()  # writing works again: the recorder retries once a second
        deadline = time.monotonic() + 15
        while not st.ok:
            assert time.monotonic() < deadline, "recording never resumed"
            pub.put(frame(20))
            time.sleep(0.05)
            st = next_status(status, lambda s: True, timeout=0.05) or st
        assert st.error is None and st.file.endswith("s_0.mcap") and st.lost >= 20
        for i in range(1000, 1180):
            pub.put(frame(i))
            if i % 50 == 0:
                health.put(b'{"name": "e1"}')
            time.sleep(0.004)
    finally:
        assert rec.stop() == 0
    (path,) = (blocker / "rec").glob("*.mcap")
    assert is_complete(path)
    seqs = [m.seq for _, m, _ in read_messages(path, "lpm/*/markers")]
    assert seqs[-180:] == list(range(1000, 1180))  # everything once the directory came back
    with open(path, "rb") as f:
        reader = make_reader(f)
        s = reader.get_summary()
        topics = {s.channels[c].topic: n for c, n in s.statistics.channel_message_counts.items()}
        (meta,) = [m.metadata for m in reader.iter_metadata()]
    assert topics["lpm/@estimator/e1/health"] == 4  # verbatim @ topics are recorded too
    assert topics[recorder_key("t1")] >= 1  # and the recorder's own status
    assert meta["model_id"] == "m7" and meta["recorder.key"] == "lpm/**"
    schema_ids = {c.topic: c.schema_id for c in s.channels.values()}
    assert s.schemas[schema_ids[recorder_key("t1")]].data.decode() == schema_text(RecorderStatus)


@pytest.mark.slow
def test_recorder_stops_and_finishes_its_file_when_its_parent_dies(sessions, hub, tmp_path):
    sessions(listen=True)
    script = (
        "import sys, time\n"
        "from rt_estimator.bus.session import BusOptions\n"
        "from rt_estimator.services.recorder import start_recorder\n"
        "p = start_recorder(sys.argv[1], bus=BusOptions(connect=(sys.argv[2],)), prefix='o')\n"
        "print(p.pid, flush=True)\n"
        "time.sleep(60)\n"
    )
    parent = subprocess.Popen(
        [sys.executable, "-c", script, str(tmp_path), hub], stdout=subprocess.PIPE, text=True
    )
    try:
        child = int(parent.stdout.readline())
        time.sleep(1.0)
    finally:
        parent.kill()
        parent.wait()
    deadline = time.monotonic() + 20
    while alive(child):
        assert time.monotonic() < deadline, "the orphaned recorder kept running"
        time.sleep(0.1)
    assert all(is_complete(p) for p in tmp_path.glob("o_*.mcap"))


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.slow
@pytest.mark.parametrize("run", range(5))
def test_kill9_then_recover_loses_at_most_about_a_second(run, sessions, hub, procs, tmp_path):
    """Issue 8 §2: kill -9 the recorder at a random moment; recover keeps all but ≲ 1.2 s."""
    bus_s = sessions(listen=True)
    p = procs.start("record", str(tmp_path), "--connect", hub, "--prefix", "k", "--name", "k")
    pub = bus_s.declare_publisher("lpm/p1/markers")
    wait_matched(pub)
    kill_after = random.Random(run).uniform(1.5, 3.5)
    sent_at: list[float] = []
    t0 = time.monotonic()
    while (now := time.monotonic()) - t0 < kill_after:
        pub.put(frame(len(sent_at)))
        sent_at.append(now)
        time.sleep(max(0.0, t0 + len(sent_at) / 240 - time.monotonic()))  # 240 msg/s
    os.kill(p.pid, signal.SIGKILL)
    t_kill = time.monotonic()
    p.wait(10)

    (path,) = tmp_path.glob("k_*.mcap")
    assert not is_complete(path)
    report = recover(path)
    assert is_complete(path)
    seqs = [m.seq for _, m, _ in read_messages(path, "lpm/*/markers")]
    assert seqs == list(range(len(seqs)))  # a gapless prefix of what was sent
    first_lost = sent_at[len(seqs)] if len(seqs) < len(sent_at) else t_kill
    lost_s = t_kill - first_lost
    print(f"kill -9 after {kill_after:.2f} s: kept {report.messages}, lost {lost_s:.3f} s")
    assert lost_s <= 1.2


def test_a_supervised_recorder_that_stops_cleanly_is_reported_ok(sessions, hub, tmp_path):
    """Issue 17: summary.json said ``ok: false, error: recorder exited with code 0``."""
    from rt_estimator.services.recorder import RecorderSupervisor

    bus = sessions(listen=True)
    sup = RecorderSupervisor(tmp_path / "rec", BusOptions(connect=(hub,)), prefix="sup")
    sup.start(bus)
    assert sup.status is not None and sup.status.ok
    sup.stop()
    assert sup.status.ok and sup.status.error is None, sup.status
    assert sup._process.returncode == 0
    (only,) = sorted((tmp_path / "rec").glob("sup_*.mcap"))
    assert is_complete(only)
