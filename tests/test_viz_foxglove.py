"""Foxglove 3D from our messages: checked against the official schemas, in real MCAP files.

Every Foxglove message is decoded with ``foxglove-schemas-protobuf`` (the official .proto
files compiled by protoc, read by Google's protobuf runtime: a decoder independent of the
foxglove-sdk that encoded it), and the files are read by the Node reader (@mcap/core and
protobufjs with the file's own descriptors, as Foxglove itself decodes them).
"""

from __future__ import annotations

import json
import logging
import re
import shutil
import subprocess

import msgspec
import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf import descriptor_pb2
from mcap.reader import make_reader

from rt_estimator.bus.messages import (
    ControlState,
    Estimate,
    Health,
    HeaterCommand,
    MarkerFrame,
    Prediction,
    RigFrame,
    RigPouch,
    encode,
)
from rt_estimator.core.geometry import pouch_frame
from rt_estimator.estimation.config import EstimatorConfig
from rt_estimator.estimation.estimator import Estimator
from rt_estimator.plant.capture_model import marker_frame
from rt_estimator.plant.twin import Twin, draw_pouch
from rt_estimator.recording.reader import read_messages, read_raw
from rt_estimator.recording.writer import RecordingWriter, RotatingRecorder
from rt_estimator.viz.foxglove import (
    SCHEMAS,
    Converter,
    local_frame,
    log_record,
    scene_topic,
)
from tests.harness import ROOT, make_model

OFFICIAL = {"foxglove.SceneUpdate": SceneUpdate, "foxglove.FrameTransform": FrameTransform,
            "foxglove.Log": Log}  # fmt: skip
NODE_READER = ROOT / "tests" / "mcap_reader"
LAYOUT = ROOT / "examples" / "foxglove-layout.json"
T0 = 1_800_000_000_000_000_000
DT = 8_333_333
REST = np.array([[10, 10, 0], [-10, 10, 0], [0, 0, 0.5], [10, -10, 0], [-10, -10, 0]], float)
"""A 20 mm pouch, flat, in its own frame: corners 1, 0, 3, 4 clockwise seen from +z."""


def official(schema: str, data: bytes):
    """Decode with the official types; fail on a field the schema does not have."""
    msg = OFFICIAL[schema].FromString(data)
    size = msg.ByteSize()
    msg.DiscardUnknownFields()
    assert msg.ByteSize() == size, f"{schema}: fields outside the official schema"
    return msg


def rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def posed(rng, noise: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """REST at a random pose: (markers in capture coordinates, R, origin)."""
    rot, origin = rotation(rng), rng.uniform(-500, 500, 3)
    return REST @ rot + origin + rng.normal(0, noise, REST.shape), rot, origin


def frames(pouch: str, markers: np.ndarray, n: int, seq0: int = 0, t0: int = T0) -> list[bytes]:
    return [encode(MarkerFrame(pouch=pouch, seq=seq0 + i, t_ns=t0 + (seq0 + i) * DT,
                               markers=[tuple(map(float, m)) for m in markers]))
            for i in range(n)]  # fmt: skip


def estimate(pouch: str, seq: int, markers: np.ndarray, horizons=(1, 30, 120)) -> Estimate:
    preds = []
    for h in horizons:
        m = markers.copy()
        m[2, 2] += h / 60
        p = [tuple(map(float, x)) for x in m]
        preds.append(Prediction(horizon_frames=h, horizon_s=h / 120, height_mm=h / 60,
                                volume_ul=h * 15.0, markers=p))  # fmt: skip
    return Estimate(pouch=pouch, seq=seq, t_ns=T0 + seq * DT, publish_ns=T0 + seq * DT + 10**5,
                    model_id="m1", height_mm=0.0, volume_ul=0.0, predictions=preds)  # fmt: skip


# ---- the pouch frame ------------------------------------------------------------------------


def test_local_frame_is_the_estimators_pouch_frame():
    rng = np.random.default_rng(1)
    for _ in range(50):
        m, _, _ = posed(rng, noise=0.3)
        rot, origin = local_frame(m)
        ref_rot, ref_origin = pouch_frame(m)
        np.testing.assert_allclose(rot, ref_rot, atol=1e-9)
        np.testing.assert_allclose(origin, ref_origin, atol=1e-9)
    with pytest.raises(ValueError, match="degenerate"):
        local_frame(np.zeros((5, 3)))


def test_the_transform_puts_the_pouch_frame_where_the_pouch_is():
    """Decoded with the official types, the transform maps local coordinates onto the markers."""
    rng = np.random.default_rng(2)
    m, _, _ = posed(rng)
    conv = Converter(pose_frames=24)
    outs = [o for f in frames("p1", m, 30) for o in conv.convert("lpm/p1/markers", f)]
    tfs = [official(o.schema, o.data) for o in outs if o.topic == "/foxglove/tf"]
    assert len(tfs) == 1 and tfs[0].parent_frame_id == "capture"
    tf = tfs[0]
    assert tf.child_frame_id == "pouch/p1"
    assert (tf.timestamp.seconds * 10**9 + tf.timestamp.nanos) == T0 + 23 * DT  # the 24th frame
    q = np.array([tf.rotation.w, tf.rotation.x, tf.rotation.y, tf.rotation.z])
    assert abs(np.linalg.norm(q) - 1) < 1e-12
    w, v = q[0], q[1:]
    rot, origin = pouch_frame(m)
    local = (m - origin) @ rot.T  # the estimator's local coordinates of the markers
    turned = local + 2 * np.cross(v, np.cross(v, local) + w * local)  # q · p · q*
    t = np.array([tf.translation.x, tf.translation.y, tf.translation.z])
    np.testing.assert_allclose(turned * 1e-3 + t, m * 1e-3, atol=1e-12)


def test_the_frame_is_sent_every_second_and_found_again_when_the_pouch_moves():
    rng = np.random.default_rng(3)
    m, _, _ = posed(rng)
    swapped = m.copy()
    swapped[[0, 3]] = m[[3, 0]]  # a label swap of two corners, 30 frames (0.25 s)
    moved = m + np.array([0.0, 12.0, 0.0])
    conv = Converter()
    seq, tfs = 0, []
    for markers, n in ((m, 240), (swapped, 30), (m, 120), (moved, 300)):
        for f in frames("p1", markers, n, seq0=seq):
            tfs += [official(o.schema, o.data) for o in conv.convert("lpm/p1/markers", f)
                    if o.topic == "/foxglove/tf"]  # fmt: skip
        seq += n
    ys = [round(tf.translation.y * 1e3 - m[[0, 1, 3, 4], 1].mean(), 6) for tf in tfs]
    # 24th frame, then once a second (capture time): 390 frames at 120 Hz before the move.
    assert ys[:4] == [0.0] * 4
    assert ys[-1] == 12.0 and set(ys) == {0.0, 12.0}  # the swap did not move it, the move did
    first_moved = next(i for i, y in enumerate(ys) if y == 12.0)
    t_moved = tfs[first_moved].timestamp
    t_ns = t_moved.seconds * 10**9 + t_moved.nanos
    assert T0 + (390 + 120 + 23) * DT <= t_ns <= T0 + (390 + 150 + 23) * DT  # 1 s, then 24 frames


# ---- scenes ---------------------------------------------------------------------------------


def test_measured_markers_are_spheres_with_the_outline_and_occlusions_left_out():
    m = REST + 100.0
    markers = [tuple(map(float, p)) for p in m]
    markers[4] = None
    conv = Converter(scene_hz=0)
    payload = encode(MarkerFrame(pouch="p1", seq=0, t_ns=T0, markers=markers))
    (out,) = [o for o in conv.convert("lpm/p1/markers", payload) if o.topic == scene_topic("p1")]
    (entity,) = official(out.schema, out.data).entities
    assert entity.id == "p1/measured" and entity.frame_id == "capture"
    assert entity.lifetime.seconds == 1
    got = [(s.pose.position.x, s.pose.position.y, s.pose.position.z) for s in entity.spheres]
    assert got == [tuple(c * 1e-3 for c in p) for p in markers if p is not None]
    assert {s.size.x for s in entity.spheres} == {0.003}
    (line,) = entity.lines
    assert line.type == line.LINE_LIST and line.scale_invariant
    ids = [0, 1, 2, 3]  # the points are markers 0, 1, 2, 3 (4 is occluded)
    ends = zip(line.indices[::2], line.indices[1::2], strict=True)
    pairs = {tuple(sorted((ids[a], ids[b]))) for a, b in ends}
    # the loop 1-0-3-4-1 without the edges to 4, and the spokes to the centre 2 but 4's
    assert pairs == {(0, 1), (0, 3), (1, 2), (0, 2), (2, 3)}
    assert {m.key: m.value for m in entity.metadata} == {"occluded": "4"}


def test_an_estimate_shows_each_horizon_coloured_and_the_centres_path():
    m = REST + 50.0
    conv = Converter(scene_hz=0)
    conv.convert("lpm/p1/markers", frames("p1", m, 1, seq0=7)[0])
    est = estimate("p1", 7, m)
    (out,) = conv.convert("lpm/p1/estimate", encode(est))
    entities = {e.id: e for e in official(out.schema, out.data).entities}
    names = ["p1/predicted +0.01 s (1 fr)", "p1/predicted +0.25 s (30 fr)",
             "p1/predicted +1.00 s (120 fr)"]  # fmt: skip
    assert list(entities) == [*names, "p1/path"]
    colours = [(e.spheres[0].color.r, e.spheres[0].color.g, e.spheres[0].color.b)
               for e in (entities[n] for n in names)]  # fmt: skip
    assert len(set(colours)) == 3
    assert colours[0][2] > colours[0][0] and colours[-1][0] > colours[-1][2]  # blue … red
    for name, p in zip(names, est.predictions, strict=True):
        e = entities[name]
        assert [s.pose.position.z for s in e.spheres] == [c[2] * 1e-3 for c in p.markers]
        assert {kv.key: kv.value for kv in e.metadata}["volume_ul"] == f"{p.volume_ul:.1f}"
    (path,) = entities["p1/path"].lines
    assert path.type == path.LINE_STRIP
    assert [p.z for p in path.points] == [m[2, 2] * 1e-3] + [
        p.markers[2][2] * 1e-3 for p in est.predictions
    ]
    assert [(c.r, c.g, c.b) for c in path.colors][1:] == colours
    assert [t.text for t in entities["p1/path"].texts] == ["p1 0 µL", "+1.00 s 1800 µL"]
    # A pouch whose height sign is undecided: drawn where it is, its volumes unknown, not 0.
    conv.convert("lpm/p1/markers", frames("p1", m, 1, seq0=8)[0])
    unknown = {"height_mm": None, "volume_ul": None}
    est = msgspec.structs.replace(estimate("p1", 8, m), **unknown)
    est.predictions = [msgspec.structs.replace(p, **unknown) for p in est.predictions]
    (out,) = conv.convert("lpm/p1/estimate", encode(est))
    entities = {e.id: e for e in official(out.schema, out.data).entities}
    assert [t.text for t in entities["p1/path"].texts] == ["p1 ? µL", "+1.00 s ? µL"]
    meta = {kv.key: kv.value for kv in entities[names[0]].metadata}
    assert meta["volume_ul"] == meta["height_mm"] == "unknown"


def test_scenes_follow_capture_time_at_scene_hz_and_every_kind_decodes():
    rng = np.random.default_rng(4)
    twin = Twin(draw_pouch(4, "p1"), seed=4, pouch="p1")
    conv = Converter(scene_hz=30)
    outs = []
    for i in range(240):  # 2 s at 120 Hz
        t_ns = T0 + i * DT
        f = marker_frame("p1", i, t_ns, twin.step(1.0))
        outs += conv.convert("lpm/p1/markers", encode(f))
        outs += conv.convert("lpm/p1/truth", encode(twin.truth("p1", i, t_ns, 1.0)))
        if None not in f.markers:
            outs += conv.convert("lpm/p1/estimate", encode(estimate("p1", i, np.array(f.markers))))
    rig = RigFrame(rig="r1", seq=0, t_ns=T0, pouches=[
        RigPouch(pouch=f"q{k}", markers=[tuple(map(float, p)) for p in posed(rng)[0]])
        for k in range(3)])  # fmt: skip
    outs += conv.convert("lpm/rig/r1/markers", encode(rig))
    kinds: dict[str, int] = {}
    for o in outs:
        for e in official(o.schema, o.data).entities if o.schema == "foxglove.SceneUpdate" else []:
            kind = e.id.split("/", 1)[1].split(" ")[0]
            kinds[kind] = kinds.get(kind, 0) + 1
    assert 58 <= kinds["measured"] - 3 <= 61 and 58 <= kinds["truth"] <= 61  # 30 Hz of 120 Hz
    assert 50 <= kinds["path"] <= 61 and kinds["predicted"] == 3 * kinds["path"]
    assert {o.topic for o in outs if "/q" in o.topic} == {f"/foxglove/q{k}/scene" for k in range(3)}


def test_bus_events_become_log_lines_and_bad_payloads_are_counted():
    conv = Converter()
    h = Health(name="e1", t_ns=T0, uptime_s=1.0, model_id="m1", pouches=2, frames_in=10,
               estimates_out=10, rejected={"malformed": 1})  # fmt: skip
    topic = "lpm/@estimator/e1/health"
    lines = conv.convert(topic, encode(h))
    h2 = Health(name="e1", t_ns=T0 + 10**9, uptime_s=2.0, model_id="m2", pouches=2, frames_in=20,
                estimates_out=18, rejected={"malformed": 3, "duplicate": 1}, late=4)  # fmt: skip
    lines += conv.convert(topic, encode(h2))
    lines += conv.convert(topic, encode(h2))  # nothing new: nothing said
    off = HeaterCommand(pouch="p1", seq=3, t_ns=T0, on=False, reason="deadman")
    lines += conv.convert("lpm/p1/heater", encode(off))
    for status in ("tracking", "tracking", "over_volume"):
        c = ControlState(pouch="p1", t_ns=T0, controller="predictive", status=status,
                         target_ul=900.0, reference_ul=900.0, measured_ul=1.0, predicted_ul=2.0,
                         horizon_s=1.0, error_ul=1.0, duty=0.0, heater_on=False)  # fmt: skip
        lines += conv.convert("lpm/p1/control", encode(c))
    logs = [official(o.schema, o.data) for o in lines]
    assert {o.topic for o in lines} == {"/foxglove/log"}
    said = [(Log.Level.Name(x.level), x.name, x.message) for x in logs]
    assert said == [
        ("INFO", topic, "estimator e1 up: model m1, 2 pouches"),
        ("INFO", topic, "model m1 → m2"),
        ("WARNING", topic, "3 frames rejected (duplicate 1, malformed 2)"),
        ("WARNING", topic, "4 estimates late"),
        ("WARNING", "lpm/p1/heater", "p1: heater off by the deadman safety"),
        ("WARNING", "lpm/p1/control", "p1: control tracking → over_volume"),
    ]
    assert conv.convert("lpm/p1/markers", b'{"pouch": "p1"}') == []
    assert conv.convert("lpm/p1/estimate", b"[1, 2") == []
    assert conv.rejected == {"invalid": 2}
    few = Converter(max_pouches=2)  # a flood of pouch ids stays bounded
    for k in range(3):
        few.convert(f"lpm/x{k}/markers", frames(f"x{k}", REST, 1)[0])
    assert few.rejected == {"too_many_pouches": 1}
    record = logging.LogRecord("rt_estimator.recorder", logging.ERROR, "/x/recorder.py", 42,
                               "disk %s", ("full",), None)  # fmt: skip
    log = official("foxglove.Log", log_record(record).encode())
    assert (Log.Level.Name(log.level), log.message, log.file, log.line) == (
        "ERROR", "disk full", "/x/recorder.py", 42)  # fmt: skip


def test_the_schemas_written_are_the_official_ones():
    """Each schema is a FileDescriptorSet whose message has the official fields, by number."""
    for name, schema in SCHEMAS.items():
        assert schema.encoding == "protobuf" and schema.name == name
        files = descriptor_pb2.FileDescriptorSet.FromString(schema.data).file
        ours = {f"{f.package}.{m.name}": m for f in files for m in f.message_type}
        theirs = descriptor_pb2.DescriptorProto()
        OFFICIAL[name].DESCRIPTOR.CopyToProto(theirs)
        assert {(x.name, x.number, x.type, x.label) for x in ours[name].field} == {
            (x.name, x.number, x.type, x.label) for x in theirs.field
        }


# ---- in recordings --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A rotated recording of the demo's two pouches: twin markers and truth, real estimates
    (the signs stated, as a calibration file would: no heater commands decide them here)."""
    out = tmp_path_factory.mktemp("fx")
    model = make_model(n_units=32, horizons=(1, 30, 60, 120))
    est = Estimator(model, EstimatorConfig(orientation="+1"))
    twins = {p: Twin(draw_pouch(14, p), seed=14, pouch=p) for p in ("gripper-L", "gripper-R")}
    # Small chunks: a file rotates on the bytes written, however fast (not at a flush).
    with RotatingRecorder(out, "fx", max_bytes=150_000, flush_interval_s=0.2,
                          chunk_size=16_384, drawing=Converter()) as rec:  # fmt: skip
        for i in range(600):  # 5 s at 120 Hz
            t_ns = T0 + i * DT
            for p, twin in twins.items():
                frame = encode(marker_frame(p, i, t_ns, twin.step(1.0)))
                rec.write(f"lpm/{p}/markers", frame, t_ns)
                rec.write(f"lpm/{p}/truth", encode(twin.truth(p, i, t_ns, 1.0)), t_ns)
                e = est.process(f"lpm/{p}/markers", frame)
                if isinstance(e, Estimate):
                    rec.write(f"lpm/{p}/estimate", encode(e), t_ns + 500_000)
            if i % 120 == 0:
                h = Health(name="est", t_ns=t_ns, uptime_s=i / 120, model_id=model.model_id,
                           pouches=2, frames_in=i, estimates_out=i, rejected={})  # fmt: skip
                rec.write("lpm/@estimator/est/health", encode(h), t_ns)
    assert len(rec.files) >= 2
    return rec


def channels(path) -> dict[str, tuple[str, str, int]]:
    """topic → (message encoding, schema name, messages)."""
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    counts = s.statistics.channel_message_counts
    return {c.topic: (c.message_encoding, s.schemas[c.schema_id].name if c.schema_id else "",
                      counts.get(c.id, 0)) for c in s.channels.values()}  # fmt: skip


def test_every_file_carries_the_3d_channels_beside_the_json_ones(recording):
    json_before = None
    for path in recording.files:
        ch = channels(path)
        assert ch["/foxglove/gripper-L/scene"][:2] == ("protobuf", "foxglove.SceneUpdate")
        assert ch["/foxglove/tf"][:2] == ("protobuf", "foxglove.FrameTransform")
        assert ch["lpm/gripper-L/estimate"][:2] == ("json", "Estimate")
        with open(path, "rb") as f:  # a file stands alone: it starts with the pouch frames
            first = next(m for _, c, m in make_reader(f).iter_messages() if c.topic.startswith("/"))
        if path != recording.files[0]:
            tf = official("foxglove.FrameTransform", first.data)
            assert tf.child_frame_id in ("pouch/gripper-L", "pouch/gripper-R")
        json_before = sum(n for enc, _, n in ch.values() if enc == "json") + (json_before or 0)
    # The 3D channels are not bus messages: not counted, not read back, not replayed.
    assert recording.messages == json_before
    topics = {t for t, _, _ in read_messages(recording.files)}
    assert not any(t.startswith("/") for t in topics)


def test_the_node_reader_decodes_every_3d_message_as_foxglove_does(recording):
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed")
    if not (NODE_READER / "node_modules" / "protobufjs").is_dir():
        pytest.skip("run `npm ci --prefix tests/mcap_reader` to install the Node MCAP reader")
    for path in recording.files:
        out = subprocess.run([node, str(NODE_READER / "read.mjs"), str(path)], capture_output=True)
        assert out.returncode == 0, out.stderr.decode()
        topics = json.loads(out.stdout)["topics"]
        assert {t: v["count"] for t, v in topics.items()} == {
            t: n for t, (_, _, n) in channels(path).items() if n
        }
        proto = {t: v for t, v in topics.items() if v["encoding"] == "protobuf"}
        assert proto and all(v["badProto"] == 0 for v in proto.values())
        last = proto["/foxglove/gripper-R/scene"]["last"]
        assert all(e["id"].startswith("gripper-R/") for e in last["entities"])


def test_a_recording_without_3d(tmp_path):
    with RotatingRecorder(tmp_path, "no3d") as rec:  # drawing is the recorder process's choice
        for f in frames("p1", REST, 40):
            rec.write("lpm/p1/markers", f, T0)
    assert rec.drawing is None
    assert set(channels(rec.files[0])) == {"lpm/p1/markers"}
    with RecordingWriter(tmp_path / "plain.mcap") as w:  # the low-level writer: opt-in
        w.write("lpm/p1/markers", frames("p1", REST, 1)[0], T0)
    assert set(channels(tmp_path / "plain.mcap")) == {"lpm/p1/markers"}


def test_simulate_offline_draws_what_the_recorder_draws_of_the_same_messages(tmp_path):
    """``simulate --offline``'s file carries the recorder's Foxglove channels (issue 24): the
    same topics, schemas and messages as a recorder fed the run's bus messages."""
    from rt_estimator.offline.simulate import record_offline
    from rt_estimator.services.recorder import foxglove_drawing

    args = dict(pouches=["a", "b"], duration_s=6.0, t0_ns=T0)
    record_offline(tmp_path / "drawn.mcap", **args, drawing=foxglove_drawing())
    record_offline(tmp_path / "plain.mcap", **args)
    with RotatingRecorder(tmp_path / "rec", "rec", drawing=foxglove_drawing()) as rec:
        for topic, payload, log_ns, _ in read_raw(tmp_path / "plain.mcap"):
            rec.write(topic, payload, log_ns)
    drawn, live = channels(tmp_path / "drawn.mcap"), channels(rec.files[0])
    assert drawn == live
    assert {"/foxglove/a/scene", "/foxglove/b/scene", "/foxglove/tf"} <= drawn.keys()
    assert drawn["/foxglove/a/scene"][2] > 0
    plain = channels(tmp_path / "plain.mcap")
    assert plain == {t: c for t, c in drawn.items() if not t.startswith("/")}


def test_the_record_process_writes_them_and_no_3d_turns_them_off(hub, sessions, procs, tmp_path):
    from tests.harness import Pouch, wait_for

    session = sessions(listen=True)
    recs = {}
    for flag in ("on", "off"):
        extra = ["--no-3d"] if flag == "off" else []
        recs[flag] = procs.start("record", str(tmp_path / flag), "--connect", hub, "--name", flag,
                                 *extra)  # fmt: skip
    sub = session.declare_subscriber("lpm/@recorder/*/status")
    ready: set[str] = set()

    def both() -> bool:
        ready.update(str(s.key_expr) for s in iter(sub.try_recv, None))
        return len(ready) == 2

    assert wait_for(both, 30)
    pouch = Pouch(session, "p1")
    pouch.send(60, pace_s=0.002)
    for p in recs.values():
        assert procs.stop(p) == 0
    on = channels(path_on := next((tmp_path / "on").glob("*.mcap")))
    off = channels(path_off := next((tmp_path / "off").glob("*.mcap")))
    assert on["/foxglove/p1/scene"][2] > 0 and on["/foxglove/tf"][2] >= 1
    assert not any(t.startswith("/") for t in off) and "lpm/p1/markers" in off
    # Stopped, each says what it recorded: files, messages, bytes, losses (issue 24).
    for flag, path, ch in (("on", path_on, on), ("off", path_off, off)):
        said = [x for x in recs[flag].stdout.read().splitlines() if x.startswith("record: ")]
        bus = sum(n for t, (_, _, n) in ch.items() if not t.startswith("/"))
        mib = f"{path.stat().st_size / 2**20:.1f} MiB in {path.parent} ({path.name})"
        assert said == [f"record: {bus} messages in 1 file(s), {mib}; 0 lost, 0 rejected (not "
                        "JSON), 0 on topics of no known type"], said  # fmt: skip


# ---- the layout -----------------------------------------------------------------------------

_PATH = re.compile(r"^(?P<topic>[A-Za-z0-9_-]+(?:/[A-Za-z0-9_-]*)*|\"[^\"]+\")(?P<rest>(?:\..+)?)$")
_ELEMENT = re.compile(
    r"\.(?P<name>[A-Za-z0-9_]+)(?P<slice>\[(?::|\d+)\])?(?:\{(?P<f>[a-z_]+)==(?P<v>\d+)\})?"
)


def resolve(schema: dict, path: str, messages: list[dict]) -> list[float]:
    """Walk a Foxglove message path (``.field[:]{key==N}.field``) through a JSON Schema and
    through the recorded messages; the values it selects."""
    defs = schema.get("$defs", {})

    def deref(node: dict) -> dict:
        return defs[node["$ref"].rsplit("/", 1)[1]] if "$ref" in node else node

    node, values = schema, messages
    pos = 0
    while pos < len(path):
        m = _ELEMENT.match(path, pos)
        assert m, f"cannot parse {path[pos:]!r}"
        pos = m.end()
        node = deref(node["properties"][m["name"]])
        values = [v[m["name"]] for v in values]
        if m["slice"]:
            assert node["type"] == "array", path
            node = deref(node["items"])
            values = [x for v in values for x in v]
        if m["f"]:
            assert node["properties"][m["f"]]["type"] == "integer", path
            values = [v for v in values if v[m["f"]] == int(m["v"])]
    # A number, or null where there is none (a height before its pouch's sign is decided).
    kinds = [deref(n).get("type") for n in node["anyOf"]] if "anyOf" in node else [node["type"]]
    assert "number" in kinds and set(kinds) <= {"number", "null"}, f"{path} ends on {kinds}"
    return values


def test_the_layout_resolves_against_a_real_recording(recording):
    """Every panel's topics, frames and message paths exist in what the recorder wrote."""
    layout = json.loads(LAYOUT.read_text())
    ids = set(layout["configById"])
    tree, stack = [], [layout["layout"]]
    while stack:
        node = stack.pop()
        if isinstance(node, str):
            tree.append(node)
        else:
            stack += [node["first"], node["second"]]
    assert sorted(tree) == sorted(ids)  # every panel is placed, and only those

    path = recording.files[-1]
    ch = channels(path)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = {c.topic: json.loads(summary.schemas[c.schema_id].data)
                   for c in summary.channels.values() if c.message_encoding == "json"}  # fmt: skip
        messages: dict[str, list] = {}
        frames_seen = set()
        for _, c, m in reader.iter_messages():
            if c.message_encoding == "json":
                messages.setdefault(c.topic, []).append(json.loads(m.data))
            elif c.topic == "/foxglove/tf":
                frames_seen.add(official("foxglove.FrameTransform", m.data).child_frame_id)

    kinds = {k.split("!")[0] for k in ids}
    assert kinds == {"3D", "Plot", "RosOut"}
    for key, cfg in layout["configById"].items():
        if key.startswith("3D!"):
            assert cfg["followTf"] in frames_seen
            assert cfg["topics"] and all(ch[t][1] == "foxglove.SceneUpdate" for t in cfg["topics"])
            assert cfg["cameraState"]["near"] < 0.01  # a 20 mm pouch is not clipped
        elif key.startswith("RosOut!"):
            assert ch[cfg["topicToRender"]][1] == "foxglove.Log"
        else:
            for s in cfg["paths"]:
                m = _PATH.match(s["value"])
                topic = m["topic"].strip('"')
                values = resolve(schemas[topic], m["rest"], messages[topic])
                assert values and all(isinstance(v, float) for v in values), s["value"]
    plotted = {s["value"] for cfg in layout["configById"].values() for s in cfg.get("paths", [])}
    for pouch in ("gripper-L", "gripper-R"):
        for h in (1, 30, 60, 120):  # every horizon of the demo's model, height and volume
            for field in ("volume_ul", "height_mm"):
                assert (
                    f"lpm/{pouch}/estimate.predictions[:]{{horizon_frames=={h}}}.{field}" in plotted
                )
