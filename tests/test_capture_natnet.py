"""The NatNet bridge live: an emulated Motive on loopback UDP, a real bridge, real Zenoh.

One scenario per bitstream version walks through what a rig does to a bridge: normal
frames, occlusions, a lost packet, reordered and duplicated packets, malformed packets,
a relabelled marker, a model change mid-stream and a Motive restart. The bridge must
survive each, publish what it should, and count what it dropped by reason in its
status. Then multicast on loopback (skipped where the sandbox cannot join a group), and
the ``rt-estimator capture natnet`` command as a real process.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import struct
import threading
import time

import msgspec
import numpy as np
import pytest
import zenoh

from rt_estimator.bus.keys import bridge_key
from rt_estimator.bus.messages import BridgeStatus, MarkerFrame, RigFrame, decode
from rt_estimator.bus.session import BusOptions
from rt_estimator.rig.bridge import run_bridge
from rt_estimator.rig.natnet import NAT_KEEPALIVE, NAT_REQUEST_MODELDEF
from rt_estimator.rig.natnet_emulator import (
    MOTIVE_ORDER,
    NatNetServer,
    encode_frame,
    encode_model_def,
    labeled_markers,
    pouch_scene,
    server_ticks,
)
from rt_estimator.rig.natnet_source import (
    SILENT_S,
    NatNetOptions,
    NatNetSource,
    joined_interfaces,
)
from rt_estimator.rig.rigfile import parse_rig

from .harness import wait_for
from .test_rig_bridge import paper_mm

RB_IDS = [(7 << 16) | (j + 1) for j in range(5)]
PC_IDS = [1001, 1002, 1003, 1004, 1005]


class Scene:
    """Five pouches: three marker sets, rigid body 7, five point-cloud markers; a late one."""

    def __init__(self, version):
        self.version = version
        self.s = pouch_scene(5, version, height_mm=1.0)
        self.names = self.s.names
        self.want = paper_mm(self.s.positions)
        sets = {n: self.s.marker_names[n] for n in self.names[:3]}
        body = ("body", 7, [f"b{j}" for j in range(5)])
        self.model = encode_model_def(version, sets, [body])
        self.model_late = encode_model_def(
            version, {**sets, "late-set": [f"late-set_{j + 1}" for j in range(5)]}, [body]
        )

    def rig(self, rig="t", publish="both"):
        inverse = [MOTIVE_ORDER.index(k) for k in range(5)]
        late = [f'"late-set_{j + 1}"' for j in inverse]
        text = self.s.rig_toml(rig=rig, publish=publish, by_name=True).split("[[pouch]]")
        text = "[[pouch]]".join(text[:4])  # the first three marker sets
        text += f'[[pouch]]\nid = "{self.names[3]}"\nrigid_body = "body"\nmarkers = {inverse}\n'
        text += f'[[pouch]]\nid = "{self.names[4]}"\nlabeled = {PC_IDS}\n'
        text += f'[[pouch]]\nid = "late"\nmarker_set = "late-set"\nmarkers = [{", ".join(late)}]\n'
        return parse_rig(text), text

    def packet(self, n, pos=None, *, occluded_rb=(), drop_pc=(), moved_pc=None, stray=0, **kw):
        pos = self.s.positions if pos is None else pos
        ids = RB_IDS + PC_IDS
        pts = np.concatenate([pos[3], pos[4][np.argsort(MOTIVE_ORDER)]])
        flags = [1 if j in occluded_rb else 0 for j in range(5)] + [0] * 5
        if moved_pc is not None:  # a label that moved: pc marker k now sits on another pouch
            k, where = moved_pc
            pts[5 + k] = where
        keep = [i for i in range(10) if i < 5 or PC_IDS[i - 5] not in drop_pc]
        ids, pts, flags = [ids[i] for i in keep], pts[keep], [flags[i] for i in keep]
        if stray:
            ids, pts = (
                [*ids, *range(5000, 5000 + stray)],
                np.concatenate([pts, np.ones((stray, 3))]),
            )
            flags = [*flags, *[0x10] * stray]
        sets = self.s.marker_sets(pos)[:3] + list(kw.pop("extra", ()))
        now = server_ticks()
        kw.setdefault("mid_exposure", now - 20_000)
        kw.setdefault("transmit", now)
        return encode_frame(self.version, n, sets, labeled_markers(ids, pts, flags), **kw)


@contextlib.contextmanager
def bridge_thread(source, rig, hub, name="t"):
    stop = threading.Event()
    result: dict = {}

    def target():
        bus = BusOptions(connect=(hub,))
        result["status"] = run_bridge(source, rig, bus, name=name, stop=stop, status_period_s=0.2)

    t = threading.Thread(target=target, name="bridge", daemon=True)
    t.start()
    try:
        yield result
    finally:
        stop.set()
        t.join(15)
        assert not t.is_alive(), "the bridge did not stop"


class Listener:
    """What a consumer of the bridge sees: rig frames, one pouch's frames, status."""

    def __init__(self, session, rig="t", pouch="pouch-000", name="t"):
        ring = zenoh.handlers.RingChannel
        self.session = session
        self.rig = session.declare_subscriber(f"lpm/rig/{rig}/markers", ring(10000))
        self.pouch = session.declare_subscriber(f"lpm/{pouch}/markers", ring(10000))
        self.status_sub = session.declare_subscriber(bridge_key(name, "status"), ring(1000))
        self.name = name
        self.frames: list[RigFrame] = []
        self.pouch_frames: list[MarkerFrame] = []
        self.statuses: list[BridgeStatus] = []

    def alive(self) -> bool:
        return any(r.ok is not None for r in self.session.liveliness().get(bridge_key(self.name)))

    def poll(self):
        while (s := self.rig.try_recv()) is not None:
            self.frames.append(decode(RigFrame, s.payload.to_bytes()))
        while (s := self.pouch.try_recv()) is not None:
            self.pouch_frames.append(decode(MarkerFrame, s.payload.to_bytes()))
        while (s := self.status_sub.try_recv()) is not None:
            self.statuses.append(msgspec.json.decode(s.payload.to_bytes(), type=BridgeStatus))

    def rig_frames(self, n: int, timeout: float = 5.0) -> list[RigFrame]:
        """Wait until ``n`` more rig frames arrived; return them."""
        start = len(self.frames)

        def enough():
            self.poll()
            return len(self.frames) - start >= n

        assert wait_for(enough, timeout, 0.005), f"{len(self.frames) - start} of {n} rig frames"
        return self.frames[start:]

    def status(self, predicate=lambda s: True, timeout: float = 5.0) -> BridgeStatus:
        def fresh():
            self.poll()
            return next((s for s in reversed(self.statuses) if predicate(s)), None)

        found = wait_for(fresh, timeout, 0.05)
        assert found is not None, f"no status matched; last: {self.statuses[-1:]}"
        return found


def unicast_source(server: NatNetServer) -> NatNetSource:
    return NatNetSource(
        NatNetOptions(
            server="127.0.0.1",
            local="127.0.0.1",
            multicast=False,
            command_port=server.command_port,
            keepalive_s=0.2,
            retry_s=0.1,
            timeout_s=0.4,
        )
    )


def markers(frame: RigFrame, pouch: str):
    return next(p.markers for p in frame.pouches if p.pouch == pouch)


@pytest.mark.parametrize("version", [(3, 1), (4, 0), (4, 1)])
def test_bridge_survives_a_rig(version, hub, sessions, caplog):
    caplog.set_level(logging.INFO, logger="rt_estimator.rig")  # what -v shows
    sc = Scene(version)
    rig, _ = sc.rig()
    names = sc.names
    listener = Listener(sessions(listen=True))
    with NatNetServer(version, model_def=sc.model) as server:
        source = unicast_source(server)
        with bridge_thread(source, rig, hub) as result:
            assert wait_for(listener.alive, 10), "no liveliness token"
            assert wait_for(lambda: source.model is not None, 5), "no model definitions"
            assert server.wait_for_client(1)

            # Normal frames: every pouch, the paper's order, mm, Z up; seq = tick.
            for n in range(5):
                server.send(sc.packet(n))
            got = listener.rig_frames(5)
            assert [f.seq for f in got] == [0, 1, 2, 3, 4]
            assert [p.pouch for p in got[-1].pouches] == names
            have = np.array([p.markers for p in got[-1].pouches])
            np.testing.assert_allclose(have, sc.want, atol=2e-4)
            assert got[-1].t_ns <= time.time_ns()
            wait_for(lambda: (listener.poll(), len(listener.pouch_frames) >= 5)[1], 5)
            assert [m.seq for m in listener.pouch_frames[:5]] == [0, 1, 2, 3, 4]

            # Occlusions: a marker-set marker at 0, 0, 0; a rigid-body member flagged
            # occluded; a point-cloud marker missing. Each is null, nothing else is.
            pos = sc.s.positions.copy()
            pos[0, 0] = 0.0
            server.send(sc.packet(5, pos, occluded_rb=(0,), drop_pc=(1003,)))
            (f,) = listener.rig_frames(1)
            nulls = {(p.pouch, k) for p in f.pouches for k, m in enumerate(p.markers) if m is None}
            assert nulls == {
                (names[0], MOTIVE_ORDER[0]),
                (names[3], MOTIVE_ORDER[0]),
                (names[4], 2),
            }

            # A lost packet: a hole in seq. Reordered and duplicated packets: dropped.
            server.send(sc.packet(7))
            server.send(sc.packet(9))
            server.send(sc.packet(8))
            server.send(sc.packet(9))
            server.send(sc.packet(10))
            assert [f.seq for f in listener.rig_frames(3)] == [7, 9, 10]

            # Malformed packets: counted, and the next frame is fine.
            good = sc.packet(11)
            half = good[4 : len(good) // 2]
            server.send(struct.pack("<HH", 7, len(half)) + half)
            server.send(b"\x07\x00\xff\xff garbage")
            server.send(struct.pack("<HH", 42, 3) + b"abc")
            server.send(good)
            assert [f.seq for f in listener.rig_frames(1)] == [11]

            # Relabelling: point-cloud marker 1 (paper 1 of pouch 4) is now a marker of
            # pouch 0; and a stray unlabelled marker appears.
            server.send(sc.packet(12, moved_pc=(1, sc.s.positions[0, 2]), stray=1))
            (f,) = listener.rig_frames(1)
            assert markers(f, names[4])[1] is None
            assert all(m is not None for m in markers(f, names[0]))

            # A model change mid-stream: a new marker set appears, Motive says models changed.
            assert "late" not in {p.pouch for p in f.pouches}
            server.model_def = sc.model_late
            late_pos = sc.s.positions[0] + np.float32(0.2)
            for n in range(13, 40):
                server.send(
                    sc.packet(n, extra=[("late-set", late_pos)], params=0x02 if n == 13 else 0)
                )
                time.sleep(0.01)
                listener.poll()
                if listener.frames and "late" in {p.pouch for p in listener.frames[-1].pouches}:
                    break
            assert "late" in {p.pouch for p in listener.frames[-1].pouches}, "model change missed"
            np.testing.assert_allclose(
                markers(listener.frames[-1], "late"), paper_mm(late_pos[None])[0], atol=2e-4
            )
            last_seq = listener.frames[-1].seq

            # Motive restarts: it forgets its clients and numbers frames from the start.
            server.stop()
            time.sleep(0.2)
            server.start()
            assert server.wait_for_client(5), "the bridge did not connect again"
            start = len(listener.frames)
            for n in range(3, 200):  # Motive streams on; the first may beat its server info
                server.send(sc.packet(n, extra=[("late-set", late_pos)]))
                time.sleep(0.005)
                listener.poll()
                if len(listener.frames) - start >= 3:
                    break
            again = listener.frames[start:]
            assert len(again) >= 3, "no frames after the restart"
            assert again[0].seq > last_seq and [f.seq - again[0].seq for f in again[:3]] == [
                0,
                1,
                2,
            ]

            st = listener.status(lambda s: s.restarts >= 1 and s.frames_out >= len(listener.frames))
            assert st.connected and st.source == "natnet" and st.rig == "t"
            assert st.server["natnet"].startswith(f"{version[0]}.{version[1]}")
            assert st.server["transmission"] == "unicast" and st.server["server_infos"] >= 2
            assert st.dropped["out_of_order"] == 1 and st.dropped["duplicate"] == 1
            assert st.dropped["truncated"] >= 1 and st.dropped["unknown_message"] == 1
            assert sum(st.dropped.values()) >= 5
            assert st.markers["occluded"] >= 3 and st.markers["mislabelled"] == 1
            assert st.markers["unknown"] == 1
            # Holes in what was published: frame 6 (lost) and 8 (came after 9, dropped).
            assert st.missing_frames == 2 and st.restarts == 1 and st.model_changes >= 2
            assert st.stamps["mid_exposure"] == st.frames_out
            assert st.resolved == st.pouches == 6 and not st.unresolved
            # The restarted server has forgotten its counts; the next keep-alive is 0.2 s away.
            assert wait_for(
                lambda: (
                    server.requests[NAT_KEEPALIVE] >= 1
                    and server.requests[NAT_REQUEST_MODELDEF] >= 1
                ),
                5,
            ), f"no keep-alive or model request since the restart: {server.requests}"
        final = result["status"]
        assert final.frames_out >= st.frames_out and final.restarts == 1
    # -v says the reconnection and the restart, each once.
    said = [r.getMessage() for r in caplog.records]
    for text in ("connecting again", "answers again", "the source restarted"):
        assert sum(text in m for m in said) == 1, (text, said)
    assert not wait_for(listener.alive, 0.5), "the liveliness token outlived the bridge"
    assert not server.clients, "the bridge said goodbye (NAT_DISCONNECT)"


def test_multicast_on_loopback(hub, sessions):
    sc = Scene((4, 1))
    rig, _ = sc.rig(publish="rig")
    listener = Listener(sessions(listen=True))
    group = "239.255.42.99"
    with NatNetServer((4, 1), model_def=sc.model, multicast=group) as server:
        source = NatNetSource(
            NatNetOptions(
                server="127.0.0.1",
                local="127.0.0.1",
                multicast=True,
                group=group,
                command_port=server.command_port,
                data_port=server.data_port,
                retry_s=0.1,
                timeout_s=0.5,
            )
        )
        try:
            source.open()
        except ValueError as exc:
            pytest.skip(f"cannot join a multicast group on loopback here: {exc}")
        source.close()
        with bridge_thread(source, rig, hub):
            assert wait_for(listener.alive, 10)
            assert wait_for(lambda: source.model is not None, 5)
            for n in range(100, 110):
                server.send(sc.packet(n))
                time.sleep(0.002)
            got = listener.rig_frames(10)
            assert [f.seq for f in got] == list(range(10))
            np.testing.assert_allclose(
                np.array([p.markers for p in got[-1].pouches]), sc.want, atol=2e-4
            )
            st = listener.status(lambda s: s.frames_out >= 10)
            assert st.server["transmission"] == "multicast" and st.server["group"].startswith(group)


def test_a_multicast_server_that_answers_but_streams_nothing_is_said(hub, sessions, caplog):
    """Motive answers, but no frame reaches the group as joined: a warning naming the group,
    the interface it was joined on and the ``local`` setting, in the status's last_error,
    gone once frames come (issue 24: 0 of 2400 frames, and the status said nothing)."""
    sc = Scene((4, 1))
    rig, _ = sc.rig(publish="rig")
    listener = Listener(sessions(listen=True))
    group = "239.255.42.99"
    with NatNetServer((4, 1), model_def=sc.model, multicast=group) as server:
        source = NatNetSource(
            NatNetOptions(server="127.0.0.1", local="127.0.0.1", multicast=True, group=group,
                          command_port=server.command_port, data_port=server.data_port,
                          retry_s=0.1, timeout_s=0.5)
        )  # fmt: skip
        try:
            source.open()
        except ValueError as exc:
            pytest.skip(f"cannot join a multicast group on loopback here: {exc}")
        joined = joined_interfaces(group)
        source.close()
        with bridge_thread(source, rig, hub):
            assert wait_for(listener.alive, 10) and server.wait_for_client(5)
            st = listener.status(lambda s: s.last_error is not None, timeout=SILENT_S + 5)
            where = f"{group}:{server.data_port}, joined on {', '.join(joined) or 'an interface'}"
            assert f"answers but sent no frame in {SILENT_S:g} s on the multicast group" in (
                st.last_error
            )
            assert where in st.last_error and 'local = "127.0.0.1"' in st.last_error
            assert not st.connected and st.frames_in == 0 and not st.dropped
            assert any(st.last_error in r.getMessage() for r in caplog.records)
            for n in range(50):  # Motive starts streaming
                server.send(sc.packet(n))
                time.sleep(0.01)
            st = listener.status(lambda s: s.frames_out > 0 and s.connected)
            assert st.last_error is None


def test_the_silence_hint_with_the_default_local_says_which_address_reaches_motive():
    """``local = "0.0.0.0"`` leaves the interface to the kernel: the hint says the address
    that reaches Motive, to put in the rig file (here loopback's)."""
    hint = NatNetSource(NatNetOptions(server="127.0.0.1")).silence_hint()
    assert 'local = "0.0.0.0": the kernel\'s choice' in hint
    assert 'reaches Motive from 127.0.0.1: set local = "127.0.0.1"' in hint
    assert "--local 127.0.0.1" in hint
    unicast = NatNetSource(NatNetOptions(server="127.0.0.1", multicast=False)).silence_hint()
    assert "Broadcast Frame Data" in unicast and "multicast" not in unicast


def test_frames_before_server_info_are_counted_not_decoded(hub, sessions):
    """A bridge that never got the server info cannot know the bitstream: it must not guess."""
    sc = Scene((4, 1))
    rig, _ = sc.rig(publish="rig")
    listener = Listener(sessions(listen=True))
    with NatNetServer((4, 1), model_def=sc.model, server_info=b"\x01\x00\x02\x00xx") as server:
        source = unicast_source(server)
        with bridge_thread(source, rig, hub):
            assert wait_for(listener.alive, 10) and server.wait_for_client(5)
            for n in range(5):
                server.send(sc.packet(n))
            st = listener.status(lambda s: s.dropped.get("no_server_info", 0) >= 5)
            assert st.frames_in == 0 and not st.connected and st.dropped["truncated"] >= 1


def test_capture_command(tmp_path, hub, sessions, procs):
    sc = Scene((3, 0))
    _, text = sc.rig(rig="cli", publish="pouches")
    path = tmp_path / "rig.toml"
    path.write_text(text)
    listener = Listener(sessions(listen=True), rig="cli", name="cli")
    with NatNetServer((3, 0), model_def=sc.model) as server:
        p = procs.start(
            "capture", "natnet", "--rig", str(path), "--server", "127.0.0.1", "--local",
            "127.0.0.1", "--unicast", "--command-port", str(server.command_port),
            "--timeout", "0.5", "--name", "cli", "--connect", hub,
        )  # fmt: skip
        assert wait_for(listener.alive, 30), p.stdout.read() if p.poll() is not None else "no token"
        assert server.wait_for_client(10)
        deadline = time.monotonic() + 10
        n = 0
        while time.monotonic() < deadline and len(listener.pouch_frames) < 5:
            server.send(sc.packet(n))
            n += 1
            time.sleep(0.02)
            listener.poll()
        assert len(listener.pouch_frames) >= 5
        first = listener.pouch_frames[0]
        np.testing.assert_allclose(first.markers, sc.want[0], atol=2e-4)
        assert not listener.frames, "publish = pouches: no rig frames"
        st = listener.status(lambda s: s.pouch_frames_out > 0)
        assert st.name == "cli" and st.server["natnet"].startswith("3.0")
        assert procs.stop(p, signal.SIGINT) == 0
        out = p.stdout.read()
        assert "capture:" in out and "Traceback" not in out


def test_capture_command_bad_rig_file(tmp_path, procs):
    bad = tmp_path / "rig.toml"
    bad.write_text('[[pouch]]\nid = "a"\nmarker_set = "x"\nmarkers = [0, 1]\n')
    p = procs.start("capture", "natnet", "--rig", str(bad))
    assert p.wait(30) == 2
    out = p.stdout.read()
    assert "error:" in out and "markers needs 5 entries" in out and "Traceback" not in out


def test_capture_command_unusable_interface(tmp_path, hub, procs):
    """An interface this machine does not have: a clear error, exit 2, no traceback."""
    path = tmp_path / "rig.toml"
    path.write_text(Scene((4, 1)).rig()[1])
    p = procs.start(
        "capture", "natnet", "--rig", str(path), "--multicast", "--local", "192.0.2.123",
        "--data-port", "0", "--connect", hub,
    )  # fmt: skip
    assert p.wait(30) == 2
    out = p.stdout.read()
    assert "error: NatNet sockets" in out and "Traceback" not in out
