"""Rig frames decoded into columns (bus/rigframe.py): the same answer as msgspec, pouch by pouch."""

import contextlib
import math
import struct

import msgspec
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rt_estimator.bus import rigframe
from rt_estimator.bus.messages import MAX_RIG_POUCHES, MarkerFrame, MessageError, RigFrame, decode
from rt_estimator.bus.rigframe import decode_rig, decode_rig_reference, rig_rows
from rt_estimator.estimation.estimator import Estimator, EstimatorConfig
from rt_estimator.estimation.intake import REJECTIONS, Batch, Intake, IntakeOptions, Rejected

from .harness import T0, make_model, twin_payloads
from .scenarios import OUTCOMES, RIG_POUCH, fuzz, rig_payloads


@pytest.fixture(scope="module")
def model():
    return make_model(n_units=64, horizons=(1, 30))


GOOD = [[1.5, -2.0, 3.25], None, [0.0, 0.0, 1e-3], [-1e6, 1e6, 12.345678901234567], [7, 8, 9]]


def frame(*pouches, rig="r", seq=3, t_ns=1_700_000_000_000_000_000) -> bytes:
    return msgspec.json.encode({"rig": rig, "seq": seq, "t_ns": t_ns, "pouches": list(pouches)})


def same(a, b) -> bool:
    """Two decodings alike: fields, ids, which pouches are bad, and every float bit for bit."""
    return (
        (a.rig, a.seq, a.t_ns, a.pouches, a.ids) == (b.rig, b.seq, b.t_ns, b.pouches, b.ids)
        and np.array_equal(a.bad != 0, b.bad != 0)
        and a.markers.tobytes() == b.markers.tobytes()
    )


def test_a_pouch_left_to_msgspec_keeps_its_id_in_the_ticks_ids():
    """Found by the 10k-case fuzz: a number the scanner cannot round (a subnormal) leaves its
    pouch to msgspec, and the tick's ids (what the intake's slot cache compares) lost it."""
    odd = {"pouch": "a", "markers": [None, None, None, None, [0.0, 0.0, 5e-324]]}
    payload = frame(odd, {"pouch": "b", "markers": GOOD})
    cols, ref = decode_rig(payload), decode_rig_reference(payload)
    assert cols.ids == ref.ids == b"a\0b" and same(cols, ref)


def test_a_valid_frame_gives_msgspecs_floats_bit_for_bit():
    payload = frame(*({"pouch": f"p{i}", "markers": GOOD} for i in range(3)))
    cols, ref = decode_rig(payload), decode(RigFrame, payload)
    assert cols.pouches == ["p0", "p1", "p2"] and not cols.bad.any()
    assert (cols.rig, cols.seq, cols.t_ns) == (ref.rig, ref.seq, ref.t_ns)
    for i, p in enumerate(ref.pouches):
        for k, m in enumerate(p.markers):
            got = cols.markers[i, k]
            if m is None:
                assert np.isnan(got).all()
            else:
                assert struct.pack("3d", *got) == struct.pack("3d", *m)


@pytest.mark.parametrize(
    ("bad", "words"),
    [
        ({"pouch": "x", "markers": [[2e6, 0, 0], *GOOD[1:]]}, "1e6"),
        ({"pouch": "x", "markers": GOOD[:4]}, "5 markers"),
        ({"pouch": "not an id!", "markers": GOOD}, "pouch id"),
        ({"pouch": "x", "markers": [[1, 2], *GOOD[1:]]}, "3 numbers"),
        ({"pouch": "x"}, "missing"),
        ([1, 2, 3], "object"),
        ({"pouch": "x", "markers": [[424242.5, 0, 0], *GOOD[1:]]}, "range"),  # 1e400: msgspec's
    ],
)
def test_one_bad_pouch_is_marked_and_the_others_are_kept(bad, words):
    good = {"pouch": "ok", "markers": GOOD}
    payload = frame(good, bad, good | {"pouch": "ok2"}).replace(b"424242.5", b"1e400")
    cols = decode_rig(payload)
    assert cols.pouches[0] == "ok" and cols.pouches[2] == "ok2"
    assert list(cols.bad != 0) == [False, True, False]
    assert words in cols.detail(1)
    assert np.isnan(cols.markers[1]).all()
    assert same(cols, decode_rig_reference(payload))


def test_what_the_scanner_does_not_read_plainly_msgspec_reads():
    escaped = frame({"pouch": "p\\u0031", "markers": GOOD}).replace(b"p\\\\u0031", b"p\\u0031")
    assert decode_rig(escaped).pouches == ["p1"]  # an escaped id is still the id
    long_digits = frame({"pouch": "p", "markers": [[0.1234567890123456789012, 0, 0], *GOOD[1:]]})
    assert decode_rig(long_digits).markers[0, 0, 0] == 0.1234567890123456789012
    repeated = b'{"rig":"r","rig":"s","seq":1,"t_ns":2,"pouches":[]}'
    assert same(decode_rig(repeated), decode_rig_reference(repeated))
    for broken in (b"", b"{", b'{"rig":"r"}', b"[]", frame() + b"x", frame(rig="a b")):
        with pytest.raises(MessageError):
            decode_rig(broken)


def test_negative_zero_is_read_as_msgspec_reads_it():
    cols = decode_rig(frame({"pouch": "p", "markers": [[-0, -0.0, 0], *GOOD[1:]]}))
    assert [math.copysign(1, x) for x in cols.markers[0, 0]] == [1, -1, 1]


@fuzz
@given(payload=rig_payloads())
def test_the_columns_are_msgspecs_whatever_arrives(payload):
    """Any payload: both raise MessageError, or both give the same columns, float for float."""
    try:
        ref = decode_rig_reference(payload)
    except MessageError:
        with pytest.raises(MessageError):
            decode_rig(payload)
        OUTCOMES["rig decoder: refused"] += 1
        return
    cols = decode_rig(payload)
    assert same(cols, ref)
    OUTCOMES["rig decoder: bad pouches" if cols.bad.any() else "rig decoder: valid"] += 1
    if not cols.bad.any():  # a valid frame: what decode(RigFrame) says, too
        whole = decode(RigFrame, payload)
        assert [p.pouch for p in whole.pouches] == cols.pouches


@fuzz
@given(payload=rig_payloads(), limit=st.integers(0, 12))
def test_the_rows_read_to_decide_are_msgspecs_whatever_arrives(payload, limit):
    """:func:`rig_rows`, which reads a frame's first ``limit`` rows and skims the rest (for
    a rig serving no settled pouch yet): on a frame msgspec reads, the same envelope, the
    same rows byte for byte, their ids, and the rest counted; on any other, None, or rows
    that :func:`decode_rig` then judges strictly. Never an error."""
    rows = rig_rows(payload, limit)
    try:
        env = rigframe._envelope.decode(payload)
    except (msgspec.DecodeError, msgspec.ValidationError):
        if rows is not None:  # what it skimmed was not read; what it read is judged strictly
            with contextlib.suppress(MessageError):
                decode_rig(rows.subset(list(range(len(rows.ids)))))
        OUTCOMES["rig rows: refused frame"] += 1
        return
    if len(env.pouches) > MAX_RIG_POUCHES:
        assert rows is None
        return
    assert rows is not None and (rows.rig, rows.seq, rows.t_ns) == (env.rig, env.seq, env.t_ns)
    n = len(rows.ids)
    assert n + rows.unread == len(env.pouches) and (rows.unread == 0 or n >= limit)
    for i in range(n):
        assert bytes(rows.rows[i]) == bytes(env.pouches[i])
        assert rows.ids[i] == rigframe._id_of(env.pouches[i])
    OUTCOMES["rig rows: read"] += 1


# ---- the rig path: judged pouch by pouch (issue 24) --------------------------------------------

REST = [[10.0, 10.0, 0.0], [-10.0, 10.0, 0.0], [0.0, 0.0, 0.3], [10.0, -10.0, 0.0],
        [-10.0, -10.0, 0.0]]  # fmt: skip
DT = 1_000_000_000 // 120


def tick(seq: int, *pouches, rig: str = "r", t_ns: int | None = None) -> bytes:
    """A rig frame of pouches given as ids (at rest) or as dicts."""
    listed = [p if isinstance(p, dict) else {"pouch": p, "markers": REST} for p in pouches]
    return frame(*listed, rig=rig, seq=seq, t_ns=T0 + seq * DT if t_ns is None else t_ns)


def sound(it: Intake) -> dict[str, int]:
    """The slot accounting, checked: every slot held is held by a pouch served (it has had a
    frame accepted, so the sweep or an eviction will give it back), none is lost."""
    acc = it.slot_accounting()
    assert acc["held"] == acc["active"] == acc["sources"] == len(it.pouches), acc
    assert acc["consistent"] == 1 and acc["held"] + acc["free"] == it.options.max_pouches, acc
    assert acc["by_source"] <= it.options.source_pouches and acc["rigs"] <= it.options.max_rigs
    return acc


def test_a_pouch_listed_twice_is_refused_and_touches_no_slot():
    it = Intake(IntakeOptions(max_pouches=16, admit_burst=64))  # every row read
    degenerate = {"pouch": "flat", "markers": [[0.0, 0.0, 0.0]] * 5}  # admitted, then refused
    junk = [f"j{k}" for k in range(30)]  # more than there are slots
    for seq in range(3):
        b = it.judge_rig("lpm/rig/r/markers", tick(seq, "a", "b", "a", degenerate, *junk),
                         T0 + seq * DT)  # fmt: skip
        assert isinstance(b, Batch)
        why = [REJECTIONS[c - 1] if c else "" for c in b.code[:4].tolist()]
        assert why[:3] == ["duplicate", "", "duplicate"]
        # the flat pouch: refused by the kernel after it was given a slot (taken back), then
        # for room (the junk refused for room last tick is first in line)
        assert why[3] == ("degenerate" if seq == 0 else "capacity")
        assert b.refused()["duplicate"] == ["a", "a"]
        assert it.slot("a") is None and it.slot("flat") is None and it.slot("b") is not None
        sound(it)  # the KeyError of _release, and the 1023 slots it leaked, are gone
    assert it.counts["duplicate"] == 6 and it.counts["degenerate"] == 1
    assert len(it.pouches) == it.options.source_pouches == 15  # a sixteenth kept for others
    later = T0 + 4 * DT
    b = it.judge_rig("lpm/rig/r/markers", tick(4, "a", "b"), later)
    assert not b.code.any() or b.refused() == {"capacity": ["a"]}  # listed once: judged
    sound(it)


def test_an_empty_tick_gets_the_frames_rules():
    it = Intake(IntakeOptions(future_s=1.0, stale_s=10.0))  # the estimator's defaults
    now = T0 + 10 * DT
    old = it.judge_rig("lpm/rig/r/markers", frame(seq=1, t_ns=1), now)
    assert isinstance(old, Rejected) and old.reason == "stale" and it.counts["stale"] == 1
    ahead = it.judge_rig("lpm/rig/r/markers", frame(seq=1, t_ns=now + 10**12), now)
    assert isinstance(ahead, Rejected) and ahead.reason == "future"
    ok = it.judge_rig("lpm/rig/r/markers", frame(seq=5, t_ns=now), now)
    assert isinstance(ok, Batch) and ok.tick == (5, now) and not ok.pouches
    again = it.judge_rig("lpm/rig/r/markers", frame(seq=5, t_ns=now), now)
    assert isinstance(again, Rejected) and again.reason == "duplicate"
    back = it.judge_rig("lpm/rig/r/markers", frame(seq=6, t_ns=now - 1), now)
    assert isinstance(back, Rejected) and back.reason == "backwards"
    assert it.counts["stale"] == 1 and it.counts["future"] == 1 and it.counts["duplicate"] == 1


def test_an_empty_tick_is_answered_with_its_own_stamp_and_no_estimate(model):
    est = Estimator(model, EstimatorConfig(max_pouches=4, orientation="+1"))
    now = T0 + DT
    assert isinstance(est.process_rig("lpm/rig/r/markers", frame(seq=0, t_ns=1), now), Rejected)
    st = est.process_rig("lpm/rig/r/markers", frame(seq=1, t_ns=now), now)
    msg = est.rig_estimate("r", st, markers=True)
    assert (msg.seq, msg.t_ns, msg.pouches, msg.height_mm) == (1, now, [], [])


def test_a_new_rig_name_on_every_tick_is_bounded_and_a_real_rig_served():
    it = Intake(IntakeOptions(max_pouches=8, max_rigs=64))
    served = 0
    for k in range(20_000):
        now = T0 + k * DT
        it.judge_rig(f"lpm/rig/n{k}/markers", frame(rig=f"n{k}", seq=k, t_ns=now), now)
        if k % 100 == 0:
            b = it.judge_rig("lpm/rig/real/markers", tick(k, "p", rig="real", t_ns=now), now)
            served += isinstance(b, Batch) and len(b.accepted) == 1
    assert served == 200 and it.slot("p") is not None
    assert sound(it)["rigs"] == 64 and len(it._rig_keys) <= 4096


def test_one_bad_pouch_costs_only_its_own_frame(model):
    config = EstimatorConfig(max_pouches=8, orientation="+1")
    est, ref = Estimator(model, config), Estimator(model, config)
    bad = (
        {"pouch": "x", "markers": [[2e6, 0, 0], *REST[1:]]},
        {"pouch": "y", "markers": REST[:4]},
        {"pouch": "not an id!", "markers": REST},
    )
    for seq in range(40):
        now = T0 + seq * DT + 1000
        got = est.process_rig("lpm/rig/r/markers", tick(seq, "p1", bad[seq % 3], "p2"), now)
        want = ref.process_rig("lpm/rig/r/markers", tick(seq, "p1", "p2"), now)
        assert [e.pouch for e in est.estimates(got)] == ["p1", "p2"]
        assert plain(est.estimates(got)) == plain(ref.estimates(want))
        msg = est.rig_estimate("r", got, markers=False)
        assert msg.pouches == ["p1", "p2"]
        assert msg.refused == {}  # a pouch that is not valid is counted, its id not trusted
        (why,) = got.batch.first_refusals()
        assert why.reason == "malformed" and "rig 'r' pouch 1:" in why.detail
    assert est.intake.counts["malformed"] == 40 and est.intake.counts["accepted"] == 80


def plain(estimates) -> list:
    return [msgspec.structs.replace(e, publish_ns=0) for e in estimates]


def test_junk_floods_leave_a_served_pouch_alone_and_a_new_one_gets_in(model):
    """500 junk pouches a tick, new ids each tick, in the served rig's frame and on a rig of
    their own: the served pouch's estimates are the quiet run's, frame for frame; a pouch
    that starts during the flood is served within a gap and loses nothing after."""
    config = EstimatorConfig(max_pouches=64, orientation="+1")
    est, ref = Estimator(model, config), Estimator(model, config)
    frames = [decode(MarkerFrame, p) for p in twin_payloads("p1", 120)]
    late = [decode(MarkerFrame, p) for p in twin_payloads("p2", 120, seed=2)]
    p2_from, p2_seen = 40, []
    for seq, f in enumerate(frames):
        now = f.t_ns + 1_000_000
        real = {"pouch": "p1", "markers": f.markers}
        newcomer = [{"pouch": "p2", "markers": late[seq].markers}] if seq >= p2_from else []
        junk = [f"j{seq}-{k}" for k in range(500)] if seq >= 30 else []  # p1 served first
        est.process_rig("lpm/rig/junk/markers", tick(seq, *junk[:250], rig="junk",
                                                     t_ns=f.t_ns), now)  # fmt: skip
        got = est.process_rig(
            "lpm/rig/r/markers", tick(seq, *junk[250:], real, *newcomer, t_ns=f.t_ns), now
        )
        want = ref.process_rig("lpm/rig/r/markers", tick(seq, real, t_ns=f.t_ns), now)
        mine = est.estimates(got)
        assert plain([e for e in mine if e.pouch == "p1"]) == plain(ref.estimates(want))
        p2_seen += [e.seq for e in mine if e.pouch == "p2"]
        sound(est.intake)
    assert p2_seen and p2_seen[0] - p2_from <= config.gap_frames + 1
    assert p2_seen == list(range(p2_seen[0], len(frames)))  # none lost once in


def test_new_pouches_get_slots_at_the_admission_rate_and_a_new_rig_name_buys_none():
    """What a flood of new ids costs is bounded: a source is given slots for at most
    ``admit_burst`` new pouches at once and ``admit_rate_hz`` after (the rest refused,
    ``admission_rate``); sources serving no settled pouch share a budget of
    ``shared_admit_rate_hz`` too, so a new rig name a tick buys nothing, and their rows
    beyond it are refused unread; a served rig's own newcomer is not held up."""
    opts = IntakeOptions(max_pouches=1024, admit_burst=8, admit_rate_hz=480.0, stale_s=10.0,
                         shared_admit_rate_hz=120.0, future_s=1.0, orientation="+1")  # fmt: skip
    it, t = Intake(opts), T0

    def given(batch) -> int:
        return int(np.count_nonzero(batch.slots >= 0))

    for seq in range(30):  # rig r serves p1, settled
        assert given(it.judge_rig("lpm/rig/r/markers", tick(seq, "p1", t_ns=t), t)) == 1
        t += DT
    junk, names, p2, read = [], [], [], []
    for seq in range(30, 150):  # one second: 100 new ids a tick, and a new rig name a tick
        ids = [f"j{seq}-{k}" for k in range(100)]
        b = it.judge_rig("lpm/rig/junk/markers", tick(seq, *ids, rig="junk", t_ns=t), t)
        junk.append(given(b))
        read.append(len(b.pouches))
        assert b.left_out == 100 - len(b.pouches)  # named as far as read (its first rows)
        assert set(b.refused()["admission_rate"]) <= set(ids[len(b.pouches) :])
        name = tick(seq, f"n{seq}", rig=f"n{seq}", t_ns=t)
        names.append(given(it.judge_rig(f"lpm/rig/n{seq}/markers", name, t)))
        listed = ("p1", "p2") if seq >= 90 else ("p1",)
        b = it.judge_rig("lpm/rig/r/markers", tick(seq, *listed, t_ns=t), t)
        assert b.slots[0] >= 0  # p1 keeps its slot and its frames
        p2 += [seq] if len(listed) == 2 and b.slots[1] >= 0 else []
        t += DT
        sound(it)
    # The junk rig and the new names share one budget (neither serves a settled pouch):
    # 8 at once, then one a tick, whoever asks first; the rest of the junk is not read.
    assert junk[0] == 8 and sum(names) == 0
    assert abs(sum(junk) - (8 + 120 * (len(junk) - 1) / 120)) <= 2
    assert read == junk
    assert it.counts["admission_rate"] == 120 * 101 - sum(junk) - sum(names)
    assert p2 == list(range(90, 150))  # r's own budget: p2 is given its slot at once


def test_a_rig_serving_no_settled_pouch_over_its_cpu_share_has_its_ticks_refused_unread():
    """Whatever a flood sends, it costs at most ``newcomer_cpu`` of a core: the daemon
    charges each tick of a rig serving no settled pouch to that rig's share, in the part
    its refused rows stand for, and once it is spent the rig's ticks are refused unread
    (``admission_rate``) until it refills. The charge of one rig spends no other's own
    share, all such rigs share one more (so new names buy nothing), a rig that serves a
    settled pouch is never refused for it, and a rig given every pouch it lists spends
    nothing."""
    opts = IntakeOptions(newcomer_cpu=0.1, newcomer_cpu_burst_s=0.05, stale_s=10.0,
                         future_s=1.0, orientation="+1", admit_burst=1)  # fmt: skip
    it, t = Intake(opts), T0
    for seq in range(30):  # rig r serves p1, settled
        assert it.judge_rig("lpm/rig/r/markers", tick(seq, "p1", t_ns=t), t).slots[0] >= 0
        t += DT
    it.charge_rig("lpm/rig/r/markers", 1.0)  # a served rig is not charged
    shed = []
    for seq in range(30, 90):  # half a second of junk, each tick 20 ms, 99-100 % refused
        ids = [f"j{seq}-{k}" for k in range(100)]
        b = it.judge_rig("lpm/rig/junk/markers", tick(seq, *ids, rig="junk", t_ns=t), t)
        shed.append(isinstance(b, Rejected))
        if not shed[-1]:
            it.charge_rig("lpm/rig/junk/markers", 0.020)
        else:
            assert b.reason == "admission_rate" and "CPU share" in b.detail
        assert it.judge_rig("lpm/rig/r/markers", tick(seq, "p1", t_ns=t), t).slots[0] >= 0
        t += DT
    # The first tick of a rig never heard of, then 50 ms at once (the shared share's burst
    # too, so three ticks in all), then 0.1 s/s: a tick in 24 (20 ms / (0.1 × 8.3 ms)).
    assert shed[:3] == [False] * 3 and shed[3]
    assert 60 - sum(shed) == pytest.approx(1 + (0.05 + 59 * DT * 1e-9 * 0.1) / 0.020, abs=1.0)
    before = it.counts["admission_rate"]
    b = it.judge_rig("lpm/rig/other/markers", tick(90, "q1", rig="other", t_ns=t), t)
    assert not isinstance(b, Rejected) and b.slots[0] >= 0  # junk's spending is junk's own
    assert it.counts["admission_rate"] == before
    # New names share one CPU budget: 30 in a tick, each charged 11 ms, get 50 ms read.
    read = 0
    for n in range(30):
        key = f"lpm/rig/n{n}/markers"
        if not isinstance(it.judge_rig(key, tick(91, rig=f"n{n}", t_ns=t), t), Rejected):
            read += 1
            it.charge_rig(key, 0.011)
    assert read == 5 and it.counts["admission_rate"] == before + 25
    assert it.judge_rig("lpm/rig/r/markers", tick(91, "p1", t_ns=t), t).slots[0] >= 0
    # A rig of 8 starting whole, however dear its ticks: never refused for its CPU.
    it, t = Intake(IntakeOptions(newcomer_cpu=0.1, newcomer_cpu_burst_s=0.05, stale_s=10.0,
                                 future_s=1.0, orientation="+1")), T0  # fmt: skip
    pouches = [f"s{k}" for k in range(8)]
    for seq in range(30):
        b = it.judge_rig("lpm/rig/s/markers", tick(seq, *pouches, rig="s", t_ns=t), t)
        assert not isinstance(b, Rejected) and (b.slots >= 0).all()
        it.charge_rig("lpm/rig/s/markers", 0.5)
        t += DT
    assert it.counts["admission_rate"] == 0


POOL = [f"p{k}" for k in range(12)]
_ROW = st.one_of(
    st.sampled_from(POOL),  # at rest
    st.builds(lambda p, z: {"pouch": p, "markers": [*REST[:2], [0.0, 0.0, z], *REST[3:]]},
              st.sampled_from(POOL), st.floats(-3, 3)),  # moving
    st.builds(lambda p: {"pouch": p, "markers": [[0.0, 0.0, 0.0]] * 5}, st.sampled_from(POOL)),
    st.builds(lambda p: {"pouch": p, "markers": [None, *REST[1:]]}, st.sampled_from(POOL)),
    st.builds(lambda p: {"pouch": p, "markers": [[2e6, 0, 0], *REST[1:]]}, st.sampled_from(POOL)),
    st.just({"pouch": "bad id!", "markers": REST}),
)  # fmt: skip
_STEP = st.tuples(
    st.sampled_from(("rig", "rig", "rig", "empty", "frame", "forget")),
    st.sampled_from(("r", "s", "t")),
    st.lists(_ROW, max_size=10),
    st.integers(-2, 400),  # frames of time that pass (seconds at the top: evictions, expiry)
    st.integers(-3, 3),  # the seq's step
)


@fuzz
@given(steps=st.lists(_STEP, max_size=40))
def test_after_any_frames_the_slots_held_are_the_pouches_served(steps):
    """Whatever comes, in whatever order: a slot is held exactly when its pouch is served
    (had a frame accepted, so the sweep or an eviction gives it back), every source within
    its bound, and every pouch row judged once."""
    it = Intake(IntakeOptions(max_pouches=8, max_source_pouches=5, max_rigs=2, idle_s=0.5,
                              expire_s=2.0, future_s=1.0, stale_s=10.0))  # fmt: skip
    t, seq, rows = T0, 0, 0
    for what, rig, pouches, dt, dseq in steps:
        t += dt * (DT if dt < 100 else 10_000_000)
        seq = max(0, seq + dseq)
        before = sum(it.counts[r] for r in REJECTIONS) + it.counts["accepted"]
        if what == "frame":
            for p in pouches:
                pid = p if isinstance(p, str) else p["pouch"]
                m = REST if isinstance(p, str) else p["markers"]
                doc = {"pouch": pid, "seq": seq, "t_ns": t, "markers": m}
                it.judge(f"lpm/{pid}/markers", msgspec.json.encode(doc), t)
            n = len(pouches)
        elif what == "forget":
            it.forget()
            n = 0
        else:
            listed = pouches if what == "rig" else []
            out = it.judge_rig(f"lpm/rig/{rig}/markers", tick(seq, *listed, rig=rig, t_ns=t), t)
            n = 1 if isinstance(out, Rejected) else len(listed)
        after = sum(it.counts[r] for r in REJECTIONS) + it.counts["accepted"]
        assert after - before == n  # every row judged, and counted, once
        rows += n
        sound(it)
    OUTCOMES["rig path: rows judged"] += rows


@fuzz
@given(data=st.data())
def test_garbage_around_a_rig_changes_nothing_for_its_pouch(model, data):
    """Ticks of a rig whose pouch p1 is served, with junk inside the ticks (pouches
    duplicated, missing, extra, malformed) and garbage rig frames between them (names,
    stamps, sizes): p1's estimates are exactly those of a rig that only ever listed p1, and
    every row is judged and counted once."""
    frames = RIG_TWIN
    config = EstimatorConfig(max_pouches=8, orientation="+1")
    est, ref = Estimator(model, config), Estimator(model, config)
    i = -1
    for step in data.draw(st.lists(st.integers(1, 12), min_size=1, max_size=30), label="steps"):
        i += step  # at most a gap: p1 stays served (a longer silence may cost it its slot)
        if i >= len(frames):
            break
        f = frames[i]
        now = f.t_ns + 1_000_000
        real = {"pouch": "p1", "markers": f.markers}
        extra = [p for p in data.draw(st.lists(RIG_POUCH, max_size=6), label="extra")
                 if not (isinstance(p, dict) and p.get("pouch") == "p1")]  # fmt: skip
        at = data.draw(st.integers(0, len(extra)), label="at")
        listed = [*extra[:at], real, *extra[at:]]
        got = est.process_rig("lpm/rig/r/markers", tick(f.seq, *listed, t_ns=f.t_ns), now)
        want = ref.process_rig("lpm/rig/r/markers", tick(f.seq, real, t_ns=f.t_ns), now)
        assert not isinstance(got, Rejected), got
        mine = [e for e in est.estimates(got) if e.pouch == "p1"]
        assert plain(mine) == plain(ref.estimates(want))
        OUTCOMES["rig path: junk pouches in a tick"] += len(extra)
        for payload in data.draw(st.lists(rig_payloads(), max_size=3), label="garbage"):
            rig = data.draw(st.sampled_from(("r", "r-2", "s")), label="on")
            before = sum(est.intake.counts[r] for r in REJECTIONS) + est.intake.counts["accepted"]
            out = est.process_rig(f"lpm/rig/{rig}/markers", payload, now)
            after = sum(est.intake.counts[r] for r in REJECTIONS) + est.intake.counts["accepted"]
            n = 1 if isinstance(out, Rejected) else len(out.batch.pouches)
            assert after - before == n
            OUTCOMES[f"rig path: {out.reason if isinstance(out, Rejected) else 'judged'}"] += 1
        sound(est.intake)


RIG_TWIN = [decode(MarkerFrame, p) for p in twin_payloads("p1", 300)]
