"""The estimator daemon as a real process on a real Zenoh bus (loopback, free ports)."""

import contextlib
import os
import signal
import time

import msgspec
import zenoh

from rt_estimator.bus.messages import Estimate, Health, Status, decode
from rt_estimator.bus.session import BUS_ENV
from rt_estimator.core.model import save_model
from rt_estimator.recording.reader import read_messages, summary
from rt_estimator.recording.recover import is_complete

from .harness import (
    Pouch,
    drain,
    estimates,
    make_model,
    query_one,
    start_daemon,
    status_of,
    wait_alive,
    wait_for,
)


def test_serves_one_estimate_per_frame_and_reports_health(sessions, hub, procs, model_file):
    bus = sessions(listen=True)
    est_sub = bus.declare_subscriber("lpm/*/estimate", zenoh.handlers.FifoChannel(10_000))
    health_sub = bus.declare_subscriber("lpm/@estimator/est/health", zenoh.handlers.RingChannel(8))
    d = start_daemon(procs, hub, model_file)
    assert wait_alive(bus), d.stdout.read() if d.poll() is not None else "daemon not alive"
    a, b = Pouch(bus, "p1", 1), Pouch(bus, "p2", 2)
    for _ in range(10):
        a.send(20)
        b.send(20)
    got = estimates(drain(est_sub))
    by = {p: [e.seq for e in got if e.pouch == p] for p in ("p1", "p2")}
    assert by == {"p1": list(range(200)), "p2": list(range(200))}
    e = got[-1]
    assert len(e.predictions) == 2 and e.model_id
    assert all(len(p.markers) == 5 for p in e.predictions)

    def latest_health():
        samples = drain(health_sub, 0.1)
        h = decode(Health, samples[-1].payload.to_bytes()) if samples else None
        return h if h and h.frames_in == 400 else None

    h = wait_for(latest_health, 5)
    assert h is not None and h.name == "est" and h.pouches == 2
    assert h.latency.p50_us > 0
    assert h.estimates_out == 400 and not h.rejected

    status = decode(Status, query_one(bus, "lpm/@estimator/est/status"))
    assert sorted(status.pouches) == ["p1", "p2"] and status.horizons == [1, 30]
    assert status.model_path == model_file.name  # no path of this machine on the bus
    assert status.bus == os.environ[BUS_ENV]  # the suite's own bus (conftest)
    assert procs.stop(d, signal.SIGTERM) == 0


def test_garbage_is_counted_and_valid_pouches_keep_getting_estimates(
    sessions, hub, procs, model_file
):
    bus = sessions(listen=True)
    est_sub = bus.declare_subscriber("lpm/*/estimate", zenoh.handlers.FifoChannel(10_000))
    d = start_daemon(procs, hub, model_file)
    assert wait_alive(bus)
    good = Pouch(bus, "p1")
    good.send(50)
    ok = good.twin.markers.tolist()
    frame = {"pouch": "p1", "seq": 999, "t_ns": 1}
    garbage = [
        ("lpm/p1/markers", b"\x00\x01garbage"),
        ("lpm/p1/markers", b'{"pouch": "p1", "seq": "x"}'),
        ("lpm/p1/markers", b"[" * 10_000),
        ("lpm/p1/markers", msgspec.json.encode({**frame, "markers": [[1e999, 0, 0]] * 5})),
        ("lpm/p1/markers", msgspec.json.encode({**frame, "markers": [[0.0] * 3] * 5000})),
        ("lpm/p1/markers", msgspec.json.encode({**frame, "pouch": "zz", "markers": ok})),
        ("lpm/x y/markers", msgspec.json.encode({**frame, "markers": ok})),
    ]
    for key_expr, payload in garbage * 20:
        with contextlib.suppress(zenoh.ZError):  # an invalid key never leaves the publisher
            bus.put(key_expr, payload, congestion_control=zenoh.CongestionControl.BLOCK)
    good.send(50)
    seqs = [e.seq for e in estimates(drain(est_sub)) if e.pouch == "p1"]
    assert seqs == list(range(100))
    status = decode(Status, query_one(bus, "lpm/@estimator/est/status"))
    assert status.rejected == {"malformed": 100, "bad_key": 40}
    assert d.poll() is None
    assert procs.stop(d) == 0


def test_hot_reload_swaps_the_model_and_refuses_a_bad_file(sessions, hub, procs, tmp_path):
    bus = sessions(listen=True)
    path = tmp_path / "model.npz"
    save_model(path, make_model(seed=1))
    d = start_daemon(procs, hub, path)
    assert wait_alive(bus)
    # Declared now: a subscriber declared just before the frames may miss the first estimate
    # (its declaration reaches the daemon after that frame did).
    est_sub = bus.declare_subscriber("lpm/*/estimate", zenoh.handlers.FifoChannel(1000))
    first = decode(Status, query_one(bus, "lpm/@estimator/est/status")).model_id

    save_model(path, make_model(seed=2))
    d.send_signal(signal.SIGHUP)

    def reloaded():
        s = decode(Status, query_one(bus, "lpm/@estimator/est/status"))
        return s if s.reloads == 1 else None

    s = wait_for(reloaded, 10)
    assert s is not None and s.model_id != first

    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    reply = msgspec.json.decode(query_one(bus, "lpm/@estimator/est/reload", b"bad.npz"))
    assert reply["ok"] is False and "bad.npz" in reply["error"]
    assert reply["model_id"] == s.model_id

    drain(est_sub, 0.1)
    Pouch(bus).send(30)
    got = estimates(drain(est_sub))
    assert len(got) == 30 and {e.model_id for e in got} == {s.model_id}

    save_model(path, make_model(seed=3))
    reply = msgspec.json.decode(query_one(bus, "lpm/@estimator/est/reload", b""))
    assert reply["ok"] is True and reply["model_id"] not in (first, s.model_id)
    assert procs.stop(d) == 0


def test_records_everything_and_finishes_the_file_on_sigterm(sessions, hub, procs, model_file,
                                                             tmp_path):  # fmt: skip
    bus = sessions(listen=True)
    rec = tmp_path / "rec"
    d = start_daemon(procs, hub, model_file, "--record", str(rec), "--record-no-3d")
    assert wait_alive(bus)
    status_sub = bus.declare_subscriber("lpm/@recorder/*/status", zenoh.handlers.RingChannel(4))
    assert wait_for(lambda: status_sub.try_recv(), 10)  # the recorder child is up
    bus.declare_subscriber("lpm/*/estimate", zenoh.handlers.RingChannel(1))
    Pouch(bus).send(240)
    time.sleep(1.5)  # at least one health report
    assert procs.stop(d, signal.SIGTERM) == 0
    files = sorted(rec.glob("*.mcap"))
    assert len(files) == 1 and is_complete(files[0])
    topics = summary(files[0]).topics
    assert topics["lpm/p1/markers"] == 240 and topics["lpm/p1/estimate"] == 240
    assert topics["lpm/@estimator/est/health"] >= 1
    assert not any(t.startswith("/foxglove") for t in topics), "--record-no-3d"


def test_scale_out_through_a_router_each_pouch_served_once(sessions, procs, tmp_path):
    from .harness import free_port

    router = f"tcp/127.0.0.1:{free_port()}"
    r = procs.start("router", "--listen", router)
    assert wait_for(lambda: "listening" in r.stdout.readline(), 10)
    m1, m2 = tmp_path / "a.npz", tmp_path / "b.npz"
    save_model(m1, make_model(seed=1))
    save_model(m2, make_model(seed=2))
    client = ("--mode", "client", "--connect", router)
    procs.start("run", "--model", str(m1), "--name", "left", "--key", "lpm/L-$*/markers", *client)
    procs.start("run", "--model", str(m2), "--name", "right", "--key", "lpm/R-$*/markers", *client)
    sim = procs.start("simulate", "--pouch", "L-1", "--pouch", "L-2", "--pouch", "R-1",
                      "--pouch", "R-2", "--per-pouch", *client)  # fmt: skip

    from rt_estimator.bus.session import BusOptions, open_session

    with open_session(BusOptions(mode="client", connect=(router,))) as s:
        sub = s.declare_subscriber("lpm/*/estimate", zenoh.handlers.RingChannel(20_000))
        seen: dict[str, set[str]] = {}

        def all_four():
            while (sample := sub.try_recv()) is not None:
                e = decode(Estimate, sample.payload.to_bytes())
                seen.setdefault(e.pouch, set()).add(e.model_id)
            return len(seen) == 4

        assert wait_for(all_four, 60, 0.1), seen
        time.sleep(1.0)
        all_four()
        ids = {p: ids for p, ids in seen.items()}
        left, right = make_model(seed=1).model_id, make_model(seed=2).model_id
        assert ids == {"L-1": {left}, "L-2": {left}, "R-1": {right}, "R-2": {right}}
        for name, want in (("left", ["L-1", "L-2"]), ("right", ["R-1", "R-2"])):
            st = decode(Status, query_one(s, f"lpm/@estimator/{name}/status"))
            assert sorted(st.pouches) == want
    assert procs.stop(sim) == 0


def test_twin_actuator_estimator_and_recording_together(sessions, hub, procs, model_file, tmp_path):
    """About 20 s of the whole system; every frame after warm-up gets its estimate."""
    bus = sessions(listen=True)
    rec = tmp_path / "rec"
    d = start_daemon(procs, hub, model_file, "--record", str(rec))
    assert wait_alive(bus)
    frames = bus.declare_subscriber("lpm/rig/twin/markers", zenoh.handlers.FifoChannel(20_000))
    ests = bus.declare_subscriber("lpm/*/estimate", zenoh.handlers.FifoChannel(20_000))
    sim = procs.start("simulate", "--pouch", "g-L", "--pouch", "g-R", "--connect", hub)
    act = procs.start("actuate", "--pouch", "g-L", "--pouch", "g-R", "--schedule", "3:2",
                      "--connect", hub)  # fmt: skip
    time.sleep(20)
    for p in (act, sim):
        assert procs.stop(p) == 0
    time.sleep(0.5)
    assert procs.stop(d, signal.SIGTERM) == 0
    seen = {}
    for s in drain(frames):  # the twin publishes one rig frame per tick, both pouches in it
        f = msgspec.json.decode(s.payload.to_bytes())
        for pouch in f["pouches"]:
            seen.setdefault(pouch["pouch"], []).append(f["seq"])
    answered = {}
    for e in estimates(drain(ests)):
        answered.setdefault(e.pouch, []).append(e.seq)
    assert set(seen) == {"g-L", "g-R"}
    late_frames = {}
    for pouch, seqs in seen.items():
        assert len(seqs) > 20 * 120 * 0.8
        # after warm-up (the first second), every frame got exactly one estimate
        late_frames[pouch] = [s for s in seqs if s >= 120]
        assert [s for s in answered[pouch] if s >= 120] == late_frames[pouch]
    files = sorted(rec.glob("*.mcap"))
    assert files and all(is_complete(f) for f in files)
    assert {"/foxglove/g-L/scene", "/foxglove/tf"} <= summary(files[0]).topics.keys()  # 3D: default
    recorded: dict[str, list[int]] = {}
    for topic, msg, _ in read_messages(files):
        if topic.endswith(("/markers", "/estimate", "/heater")):
            recorded.setdefault(topic, []).append(msg.seq)
    assert "lpm/g-L/markers" not in recorded  # the twin is one rig
    ticks = [s for s in recorded["lpm/rig/twin/markers"] if s >= 120]
    assert recorded["lpm/rig/twin/estimate"][-len(ticks) :] == ticks  # one RigEstimate a tick
    for pouch in ("g-L", "g-R"):
        # Peers discover each other as they start: after the first second, nothing is missing.
        assert ticks == late_frames[pouch]
        assert [s for s in recorded[f"lpm/{pouch}/estimate"] if s >= 120] == late_frames[pouch]
        assert recorded[f"lpm/{pouch}/heater"]


def _rig_ticks(bus, rig: str, pouches: list[str], ticks: int, seq0: int = 0) -> None:
    """Publish ``ticks`` RigFrames of twin pouches, paced like a (fast) capture system."""
    from rt_estimator.bus.keys import rig_key
    from rt_estimator.bus.messages import RigFrame, RigPouch, encode
    from rt_estimator.plant.twin import Twin, draw_pouch

    twins = {p: Twin(draw_pouch(i + 1, p), seed=i + 1, pouch=p) for i, p in enumerate(pouches)}
    pub = bus.declare_publisher(rig_key(rig), congestion_control=zenoh.CongestionControl.BLOCK)
    for seq in range(seq0, seq0 + ticks):
        rows = [RigPouch(pouch=p, markers=tw.step(0.0).tolist()) for p, tw in twins.items()]
        pub.put(encode(RigFrame(rig=rig, seq=seq, t_ns=time.time_ns(), pouches=rows)))
        time.sleep(0.002)


def test_a_large_rig_costs_one_put_a_tick_and_per_pouch_estimates_only_where_named(
    sessions, hub, procs, model_file, tmp_path
):
    from rt_estimator.bus.messages import RigEstimate

    cfg = tmp_path / "est.toml"
    cfg.write_text('small_rig_pouches = 2\nestimate_pouches = ["r-0"]\n')
    bus = sessions(listen=True)
    rig_sub = bus.declare_subscriber("lpm/rig/big/estimate", zenoh.handlers.FifoChannel(1000))
    est_sub = bus.declare_subscriber("lpm/*/estimate", zenoh.handlers.FifoChannel(1000))
    d = start_daemon(procs, hub, model_file, "--config", str(cfg))
    assert wait_alive(bus)
    pouches = ["r-0", "r-1", "r-2"]
    _rig_ticks(bus, "big", pouches, 50)
    rig = [decode(RigEstimate, s.payload.to_bytes()) for s in drain(rig_sub, 1.0)]
    assert [r.seq for r in rig] == list(range(50))
    assert all(r.pouches == pouches and len(r.predicted_height_mm) == 3 for r in rig)
    assert all(r.predicted_markers is None for r in rig)  # a large rig: heights and volumes
    per_pouch = estimates(drain(est_sub))
    assert {e.pouch for e in per_pouch} == {"r-0"}  # named in estimate_pouches
    assert [e.seq for e in per_pouch] == list(range(50))
    # An empty tick stamped at the epoch's start gets the frames' rule: refused (stale), no
    # answer, and nothing of it in the latencies (it once read 1.8e15 µs).
    from rt_estimator.bus.keys import rig_key
    from rt_estimator.bus.messages import RigFrame, encode

    bus.put(rig_key("big"), encode(RigFrame(rig="big", seq=50, t_ns=1, pouches=[])))
    bus.put(rig_key("big"), encode(RigFrame(rig="big", seq=51, t_ns=time.time_ns(), pouches=[])))
    answers = [decode(RigEstimate, s.payload.to_bytes()) for s in drain(rig_sub, 1.0)]
    assert [(r.seq, r.pouches) for r in answers] == [(51, [])]  # its own seq, not 0
    assert answers[0].t_ns > 1

    def measured() -> Status | None:
        s = status_of(bus)
        return s if s.latency.n and s.rejected.get("stale") else None

    status = wait_for(measured, 5)
    assert status is not None, status_of(bus)
    assert 0 < status.receive_latency.p50_us <= status.latency.p50_us < 1e6
    assert status.latency.max_us < 1e7 and status.late <= status.estimates_out
    # A new rig name on every empty tick (it once took the daemon off the air): the rig
    # table and its publishers stay bounded, status is answered, the big rig still served.
    for k in range(3000):
        bus.put(rig_key(f"n{k}"), encode(RigFrame(rig=f"n{k}", seq=k, t_ns=time.time_ns(),
                                                  pouches=[])))  # fmt: skip
    assert status_of(bus).frames_in >= 0  # answered during the flood's tail
    _rig_ticks(bus, "big", pouches, 5, seq0=60)
    got = wait_for(lambda: [decode(RigEstimate, s.payload.to_bytes()) for s in drain(rig_sub)], 5)
    assert [r.seq for r in got] == list(range(60, 65))
    assert status_of(bus).rejected.get("bad_key", 0) == 0
    assert procs.stop(d, signal.SIGTERM) == 0


def test_a_second_estimator_of_the_same_name_is_refused_unless_it_takes_over(
    sessions, hub, procs, model_file
):
    bus = sessions(listen=True)
    first = start_daemon(procs, hub, model_file)
    assert wait_alive(bus)
    second = start_daemon(procs, hub, model_file)
    assert second.wait(120) == 2
    assert "already serves" in second.stdout.read()
    assert first.poll() is None, "the first one must go on serving"
    third = start_daemon(procs, hub, model_file, "--take-over")
    assert first.wait(60) == 0, "taken over: the first one stops cleanly"
    assert wait_alive(bus)
    a = Pouch(bus, "p1", 1)
    sub = bus.declare_subscriber("lpm/p1/estimate", zenoh.handlers.FifoChannel(1000))

    def answered() -> bool:  # the routes to the new estimator are in place
        a.send(1)
        return bool(drain(sub, 0.1))

    assert wait_for(answered, 30)
    drain(sub)
    a.send(20)
    seqs = [e.seq for e in estimates(drain(sub))]
    assert seqs == list(range(a.seq - 20, a.seq))  # one estimator answers, once per frame
    assert procs.stop(third, signal.SIGTERM) == 0


def test_a_query_with_zenohs_default_timeout_ends_with_its_answer(sessions, hub, procs, model_file):
    """A reply must finalise its query: a plain get() ends when the answer is in."""
    bus = sessions(listen=True)
    d = start_daemon(procs, hub, model_file)
    assert wait_alive(bus)
    for key in ("lpm/@estimator/est/status", "lpm/@estimator/est/reload"):
        t0 = time.monotonic()
        replies = list(bus.get(key, timeout=60.0))  # ends when the queryable finalises
        assert len(replies) == 1 and replies[0].ok is not None, key
        assert time.monotonic() - t0 < 30.0, f"{key}: the query waited for its timeout"
    assert procs.stop(d, signal.SIGTERM) == 0


def test_heater_commands_take_the_key_s_pouch_and_the_rest_is_counted(
    sessions, hub, procs, model_file
):
    from rt_estimator.bus.messages import HeaterCommand, encode

    bus = sessions(listen=True)
    health = bus.declare_subscriber("lpm/@estimator/est/health", zenoh.handlers.RingChannel(4))
    d = start_daemon(procs, hub, model_file)
    assert wait_alive(bus)
    on = HeaterCommand(pouch="p2", seq=0, t_ns=time.time_ns(), on=True)
    bus.put("lpm/p1/heater", encode(on))  # p2's command on p1's key: p1's heater stays off
    bus.put("lpm/p1/heater", b"{not json")

    def refused():
        h = [decode(Health, s.payload.to_bytes()) for s in drain(health, 0.2)]
        return h and h[-1].heater_refused.get("bad_key") and h[-1].heater_refused.get("malformed")

    assert wait_for(refused, 10), "both refusals are counted in Health"
    assert procs.stop(d, signal.SIGTERM) == 0


def test_newcomer_ticks_keep_each_rigs_order_and_refuse_the_oldest_when_full():
    """The ticks of rigs serving no settled pouch wait for their own thread; a rig with a
    tick waiting has its next ones queued behind it, settled or not, and past ``size``
    the oldest is refused (counted by the daemon), never a newer one."""
    import threading

    from rt_estimator.services.daemon import NewcomerTicks

    refused: list[str] = []
    settled = {"lpm/rig/a/markers"}
    q = NewcomerTicks(refused.append, size=3)
    is_settled = settled.__contains__
    assert not q.take("lpm/rig/a/markers", "a0", 0, is_settled)  # settled, none waiting
    assert q.take("lpm/rig/j/markers", "j0", 1, is_settled)
    settled.add("lpm/rig/j/markers")  # settled while its tick j0 waits: j1 queues behind it
    assert q.take("lpm/rig/j/markers", "j1", 2, is_settled)
    assert q.take("lpm/rig/n/markers", "n0", 3, is_settled)
    assert q.take("lpm/rig/n/markers", "n1", 4, is_settled)  # full: j0, the oldest, refused
    assert refused == ["lpm/rig/j/markers"]
    taken, queued = [], []
    done = threading.Event()

    def serve():
        for _key, sample, received in q:
            taken.append((sample, received))
            if sample in ("n0", "n1"):  # j1 served: j's ticks are the rigs thread's again
                queued.append(q.take("lpm/rig/j/markers", "j2", 5, is_settled))
        done.set()

    q.close()  # the iterator still yields those waiting, then ends
    threading.Thread(target=serve, daemon=True).start()
    assert done.wait(5)
    assert taken == [("j1", 2), ("n0", 3), ("n1", 4)]
    assert queued == [False, False]


def test_newcomer_work_waits_for_the_slack_after_a_served_tick():
    """The newcomers thread reads a flood's tick right after a served rig's tick, never
    while one is being served; with no served rig lately it never waits."""
    import threading

    from rt_estimator.services.daemon import Slack

    slack = Slack(window_s=0.003, lately_s=60.0, most_s=60.0)
    slack.wait()  # nothing served yet: at once
    slack.busy()
    waited = threading.Event()

    def newcomer():
        slack.wait()
        waited.set()

    t = threading.Thread(target=newcomer, daemon=True)
    t.start()
    assert not waited.wait(0.2)  # a served tick is being served: the newcomer waits
    slack.done()
    assert waited.wait(5)  # and goes on once it is served
    t.join(5)
    after = Slack(window_s=60.0, lately_s=120.0, most_s=60.0)
    after.busy()
    after.done()
    after.wait()  # within the window after a served tick: at once
