"""``rt-estimator view``: a real view process on a real bus, read by a real WebSocket client.

The client speaks the Foxglove WebSocket protocol itself: serverInfo, advertise, subscribe,
then binary messageData frames (opcode 1, subscription id u32, receive time u64, payload),
decoded with the official protobuf types and our own message decoder.

The subprotocol: foxglove-sdk's server (0.30) accepts only ``foxglove.sdk.v1``, the same
messages as ``foxglove.websocket.v1`` under a new name. Foxglove offers both; a client that
offers only the old name (an old Foxglove Studio, Lichtblick before its 2025-12 release) is
refused with HTTP 400. The tests offer both, as Foxglove does, and pin the refusal.
"""

from __future__ import annotations

import base64
import json
import queue
import re
import signal
import struct
import threading
import time

import zenoh
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from rt_estimator.bus.messages import Estimate, Health, MarkerFrame, Prediction, decode, encode
from rt_estimator.plant.capture_model import marker_frame
from tests.harness import Pouch

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def line_from(proc, timeout: float = 30.0) -> str:
    """The next line the process prints, or fail after ``timeout``."""
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: lines.put(proc.stdout.readline()), daemon=True).start()
    try:
        return lines.get(timeout=timeout)
    except queue.Empty:
        raise AssertionError("the view printed nothing") from None


def estimate_of(frame: MarkerFrame) -> Estimate:
    """An Estimate answering ``frame``: the same shape, the centre 1 and 2 mm higher."""
    preds = []
    for h, dz in ((30, 1.0), (120, 2.0)):
        m = [list(p) for p in frame.markers]
        m[2][2] += dz
        preds.append(Prediction(horizon_frames=h, horizon_s=h / 120, markers=[tuple(p) for p in m],
                                height_mm=dz, volume_ul=dz * 920.0))  # fmt: skip
    return Estimate(pouch=frame.pouch, seq=frame.seq, t_ns=frame.t_ns, publish_ns=time.time_ns(),
                    model_id="test", height_mm=0.0, volume_ul=0.0, predictions=preds)  # fmt: skip


class Publisher:
    """Marker frames and estimates of a twin pouch at ≈ 200 Hz, a Health, and one bad payload."""

    def __init__(self, session) -> None:
        self.pouch = Pouch(session, "p1", seed=3)
        self.est = session.declare_publisher("lpm/p1/estimate")
        self.health = session.declare_publisher("lpm/@estimator/e1/health")
        self.frames: dict[int, MarkerFrame] = {}
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        deadline = time.monotonic() + 60
        bad = True
        p = self.pouch
        while not self.stop.is_set() and time.monotonic() < deadline:
            frame = marker_frame(p.pouch, p.seq, time.time_ns(), p.twin.step(0.0))
            self.frames[frame.t_ns] = frame  # before it is sent: the view may be quick
            p.pub.put(encode(frame))
            p.seq += 1
            time.sleep(0.005)
            if None not in frame.markers:
                self.est.put(encode(estimate_of(frame)))
            if frame.seq % 50 == 0:
                n, t_ns = frame.seq, time.time_ns()
                h = Health(name="e1", t_ns=t_ns, uptime_s=n / 120, model_id="m", pouches=1,
                           frames_in=n, estimates_out=n, rejected={})  # fmt: skip
                self.health.put(encode(h))
            if bad:
                self.est.put(b"\xff not json")
                bad = False

    def __enter__(self) -> Publisher:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join(5)


def test_view_serves_json_and_3d_topics_to_a_websocket_client(hub, sessions, procs):
    session = sessions(listen=True)
    view = procs.start("view", "--connect", hub, "--port", "0")
    line = line_from(view)
    m = re.search(r"ws://127\.0\.0\.1:(\d+)", line)
    assert m, line
    url = f"ws://127.0.0.1:{m.group(1)}"
    try:
        connect(url, subprotocols=SUBPROTOCOLS[1:], open_timeout=10).close()
        raise AssertionError("the old subprotocol name alone was accepted: update the docs")
    except InvalidStatus as exc:
        assert exc.response.status_code == 400
    with Publisher(session) as pub, connect(url, subprotocols=SUBPROTOCOLS, open_timeout=10) as ws:
        assert ws.subprotocol == "foxglove.sdk.v1"
        info = json.loads(ws.recv(timeout=10))
        assert info["op"] == "serverInfo" and info["name"].startswith("rt_estimator")

        wanted = {"lpm/p1/markers", "lpm/p1/estimate", "lpm/@estimator/e1/health",
                  "/foxglove/p1/scene", "/foxglove/tf"}  # fmt: skip
        channels: dict[str, dict] = {}
        deadline = time.monotonic() + 30
        while not wanted <= channels.keys():
            assert time.monotonic() < deadline, f"advertised only {sorted(channels)}"
            msg = ws.recv(timeout=30)
            if isinstance(msg, str) and json.loads(msg)["op"] == "advertise":
                channels.update({c["topic"]: c for c in json.loads(msg)["channels"]})

        markers, health = channels["lpm/p1/markers"], channels["lpm/@estimator/e1/health"]
        assert (markers["encoding"], markers["schemaName"], markers["schemaEncoding"]) == (
            "json", "MarkerFrame", "jsonschema")  # fmt: skip
        assert json.loads(markers["schema"])["type"] == "object"
        assert health["schemaName"] == "Health"  # the @ service topics are served too
        scene = channels["/foxglove/p1/scene"]
        assert (scene["encoding"], scene["schemaName"]) == ("protobuf", "foxglove.SceneUpdate")
        files = FileDescriptorSet.FromString(base64.b64decode(scene["schema"])).file
        assert any(f.package == "foxglove" and f.name.endswith("SceneUpdate.proto") for f in files)

        subs = {1: "/foxglove/p1/scene", 2: "lpm/p1/estimate", 3: "/foxglove/tf"}

        def subscribe(ids):
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": i, "channelId": channels[subs[i]]["id"]} for i in ids]}))  # fmt: skip

        subscribe(subs)

        seen: dict[str, set[str]] = {"scene": set(), "estimate": set(), "tf": set()}

        deadline = time.monotonic() + 30
        while not (
            {"p1/measured", "p1/path", "p1/predicted +1.00 s (120 fr)"} <= seen["scene"]
            and seen["estimate"]
            and seen["tf"]
        ):
            assert time.monotonic() < deadline, f"got only {seen}"
            msg = ws.recv(timeout=30)
            if isinstance(msg, str):
                # foxglove-sdk 0.30 may advertise a new channel a moment before it accepts
                # subscriptions to it ("Unknown channel ID"): a client asks again.
                status = json.loads(msg)
                if status["op"] == "status" and "Unknown channel" in status["message"]:
                    unknown = int(status["message"].rsplit(" ", 1)[1])
                    subscribe([i for i, t in subs.items() if channels[t]["id"] == unknown])
                continue
            opcode, sub, receive_ns = struct.unpack_from("<BIQ", msg)
            payload = msg[13:]
            assert opcode == 1 and sub in subs and receive_ns > 0

            if sub == 1:
                update = SceneUpdate.FromString(payload)
                for entity in update.entities:
                    seen["scene"].add(entity.id)
                    if entity.id == "p1/measured":  # the spheres sit at the published markers
                        t_ns = entity.timestamp.seconds * 10**9 + entity.timestamp.nanos
                        sent = [p for p in pub.frames[t_ns].markers if p is not None]
                        got = [(s.pose.position.x, s.pose.position.y, s.pose.position.z)
                               for s in entity.spheres]  # fmt: skip
                        assert got == [tuple(c * 1e-3 for c in p) for p in sent]
            elif sub == 2:
                seen["estimate"].add(decode(Estimate, payload).model_id)
            else:
                tf = FrameTransform.FromString(payload)
                seen["tf"].add(tf.child_frame_id)
                assert tf.parent_frame_id == "capture"
        assert seen["tf"] == {"pouch/p1"} and seen["estimate"] == {"test"}
    assert procs.stop(view, signal.SIGINT) == 0
    out = view.stdout.read()
    m = re.search(r"served (\d+) messages on (\d+) topics \((\d+) not JSON", out)
    assert m and int(m.group(1)) > 0 and int(m.group(3)) == 1, out


def test_view_refuses_a_port_in_use_plainly(hub, procs):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        view = procs.start("view", "--connect", hub, "--port", str(port))
        assert view.wait(30) == 2
        out = view.stdout.read()
    assert "error: cannot serve on 127.0.0.1" in out and "Traceback" not in out


def test_view_without_3d_serves_only_the_bus_topics(hub, sessions, procs):
    session = sessions(listen=True)
    view = procs.start("view", "--connect", hub, "--port", "0", "--no-3d")
    port = re.search(r":(\d+)$", line_from(view).strip()).group(1)
    pub = session.declare_publisher(
        "lpm/p1/markers", congestion_control=zenoh.CongestionControl.BLOCK
    )
    with connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=10) as ws:
        topics: set[str] = set()
        pouch = Pouch(session, "p1")
        deadline = time.monotonic() + 20
        while "lpm/p1/markers" not in topics:
            assert time.monotonic() < deadline
            pouch.send(5)
            try:
                msg = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            if isinstance(msg, str) and json.loads(msg)["op"] == "advertise":
                topics |= {c["topic"] for c in json.loads(msg)["channels"]}
        pouch.send(30)
        time.sleep(0.3)
        while True:  # whatever else was advertised meanwhile
            try:
                msg = ws.recv(timeout=0.3)
            except TimeoutError:
                break
            if isinstance(msg, str) and json.loads(msg)["op"] == "advertise":
                topics |= {c["topic"] for c in json.loads(msg)["channels"]}
    del pub
    assert topics == {"lpm/p1/markers"}
