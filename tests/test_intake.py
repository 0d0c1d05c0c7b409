"""Frame hygiene, decision by decision, and a property test that no input can crash it."""

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rt_estimator.estimation.intake import (
    COUNTED,
    REJECTIONS,
    Accepted,
    Intake,
    IntakeOptions,
    Rejected,
)

REST = np.array([[10, 10, 0], [-10, 10, 0], [0, 0, 0.3], [10, -10, 0], [-10, -10, 0]], float)
T0 = 1_700_000_000_000_000_000
DT = 1_000_000_000 // 120


def payload(seq, pouch="p1", markers=None, t_ns=None) -> bytes:
    m = REST if markers is None else markers
    ms = [None if row is None else list(map(float, row)) for row in m]
    return msgspec.json.encode(
        {"pouch": pouch, "seq": seq, "t_ns": T0 + seq * DT if t_ns is None else t_ns, "markers": ms}
    )


def feed(intake, seq, now=0, **kw):
    pouch = kw.get("pouch", "p1")
    return intake.judge(f"lpm/{pouch}/markers", payload(seq, **kw), now)


def test_first_frame_starts_the_pouch():
    it = Intake()
    a = feed(it, 5)
    assert isinstance(a, Accepted) and a.reset and not a.gap
    assert a.height_mm == pytest.approx(0.3)
    b = feed(it, 6)
    assert isinstance(b, Accepted) and not b.reset
    assert it.pouches == ["p1"]


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (b"\x00\xff garbage", "malformed"),
        (b'{"pouch": "p1"}', "malformed"),
        (payload(1).replace(b"0.3", b"1e999"), "malformed"),
        (payload(1).replace(b"0.3", b"NaN"), "malformed"),
        (payload(1, pouch="other"), "bad_key"),
    ],
)
def test_malformed_and_mismatched_frames_are_rejected(data, reason):
    it = Intake()
    r = it.judge("lpm/p1/markers", data)
    assert isinstance(r, Rejected) and r.reason == reason
    assert it.counts[reason] == 1 and it.counts["accepted"] == 0


def test_duplicates_and_out_of_order_are_dropped():
    it = Intake()
    for s in (1, 2, 3):
        assert isinstance(feed(it, s), Accepted)
    assert feed(it, 3).reason == "duplicate"
    assert feed(it, 2).reason == "out_of_order"
    assert isinstance(feed(it, 4), Accepted)
    assert it.counts["duplicate"] == 1 and it.counts["out_of_order"] == 1


def test_a_long_gap_restarts_and_flags_a_short_one_does_not():
    it = Intake(IntakeOptions(gap_frames=12))
    feed(it, 1)
    short = feed(it, 1 + 12 + 1)  # 12 frames missing: within tolerance
    assert isinstance(short, Accepted) and not short.gap and not short.reset
    long = feed(it, 14 + 14)  # 13 missing
    assert long.gap and long.reset
    assert it.counts["missing"] == 12 + 13 and it.counts["gap"] == 1


def test_a_source_restart_is_believed_after_three_frames_of_the_new_sequence():
    it = Intake()
    feed(it, 1000)
    later = T0 + 1000 * DT + 5_000_000_000  # the sequence starts again, 5 s later
    first, second = (feed(it, k, t_ns=later + k * DT) for k in (0, 1))
    assert first.reason == second.reason == "restart_pending"
    third = feed(it, 2, t_ns=later + 2 * DT)
    assert isinstance(third, Accepted) and third.reset and not third.gap
    assert it.counts["restart"] == 1 and it.counts["restart_pending"] == 2


def test_one_spoofed_frame_restarts_nothing_and_adds_nothing_to_missing():
    it = Intake()
    for s in range(1, 5):
        feed(it, s)
    # An older sequence number, well-formed and a second later: one frame's word only.
    assert feed(it, 0, t_ns=T0 + 4 * DT + 1_000_000_000).reason == "restart_pending"
    # A sequence number far ahead of what the clock allows.
    assert feed(it, 50_000, t_ns=T0 + 5 * DT).reason == "inconsistent"
    after = feed(it, 5, t_ns=T0 + 5 * DT + 2_000_000_000)  # the real pouch goes on
    assert isinstance(after, Accepted) and not after.reset
    assert it.counts["missing"] == 0 and it.counts["restart"] == 0


def test_timestamps_that_go_backwards_are_refused_and_a_leap_ahead_is_counted():
    it = Intake()
    feed(it, 1)
    assert feed(it, 2, t_ns=T0 - 50_000_000_000).reason == "backwards"
    a = feed(it, 3, t_ns=T0 + 50_000_000_000)  # the clock leapt ahead: frames flow, counted
    assert isinstance(a, Accepted) and not a.reset
    assert it.counts["backwards"] == 1 and it.counts["clock_jump"] == 1


def test_frames_from_the_future_or_the_past_are_refused_against_the_receivers_clock():
    it = Intake(IntakeOptions(future_s=1.0, stale_s=10.0))
    now = T0 + 10 * DT
    assert feed(it, 1, t_ns=now + 2_000_000_000, now=now).reason == "future"
    assert feed(it, 2, t_ns=12_345, now=now).reason == "stale"  # 1970
    assert isinstance(feed(it, 3, t_ns=now - 5_000_000, now=now), Accepted)
    assert isinstance(feed(it, 4, t_ns=12_345), Accepted | Rejected)  # offline: no clock check
    assert it.counts["future"] == 1 and it.counts["stale"] == 1


def test_occluded_markers_are_filled_from_the_last_good_value():
    it = Intake()
    feed(it, 1)
    m = [list(r) for r in REST + 0.05]
    m[2] = None
    m[4] = None
    a = feed(it, 2, markers=m)
    assert isinstance(a, Accepted) and a.filled == [2, 4]
    np.testing.assert_array_equal(a.markers[2], REST[2])
    np.testing.assert_array_equal(a.markers[0], REST[0] + 0.05)


def test_occlusion_on_the_first_frame_cannot_be_filled():
    m = [list(r) for r in REST]
    m[0] = None
    it = Intake()
    assert feed(it, 1, markers=m).reason == "occluded_start"
    assert it.pouches == []  # refused on its first frame: no slot kept
    assert isinstance(feed(it, 2), Accepted)


def test_a_marker_is_filled_for_a_while_then_the_frames_are_refused():
    it = Intake(IntakeOptions(fill_frames=5))
    feed(it, 1)
    blind = [None] * 5
    assert [isinstance(feed(it, s, markers=blind), Accepted) for s in range(2, 9)] == [
        True] * 5 + [False] * 2  # fmt: skip
    assert it.counts["occluded"] == 2
    assert isinstance(feed(it, 9), Accepted)  # seen again: filling may start over
    assert isinstance(feed(it, 10, markers=blind), Accepted)


@pytest.mark.parametrize(("a", "b"), [(1, 0), (0, 3), (1, 3), (4, 0)])
def test_swapped_corner_labels_are_put_back(a, b):
    it = Intake()
    feed(it, 1)
    swapped = REST.copy()
    swapped[[a, b]] = swapped[[b, a]]
    r = feed(it, 2, markers=swapped)
    assert isinstance(r, Accepted) and r.relabelled
    np.testing.assert_array_equal(r.markers, REST)


def test_a_rigid_shift_is_not_mistaken_for_a_swap():
    it = Intake()
    feed(it, 1)
    r = feed(it, 2, markers=REST + np.array([4.0, -3.0, 2.0]))
    assert not r.relabelled


def test_allow_list_and_capacity():
    it = Intake(IntakeOptions(allow=frozenset({"p1"})))
    assert feed(it, 1, pouch="p2").reason == "unknown_pouch"
    it = Intake(IntakeOptions(max_pouches=1))
    feed(it, 1)
    assert feed(it, 1, pouch="p2").reason == "capacity"


def test_junk_ids_cannot_lock_a_real_pouch_out():
    it = Intake(IntakeOptions(max_pouches=8, idle_s=2.0, expire_s=60.0))
    now = T0
    for k in range(8):  # one frame each from made-up ids fills every slot
        assert isinstance(feed(it, 1, pouch=f"junk{k}", t_ns=now, now=now), Accepted)
    assert feed(it, 1, pouch="real", t_ns=now, now=now).reason == "capacity"
    later = now + 3_000_000_000  # the junk is idle now: the real pouch gets a slot
    real = feed(it, 2, pouch="real", t_ns=later, now=later)
    assert isinstance(real, Accepted) and real.reset and "real" in it.pouches
    feed(it, 3, pouch="real", t_ns=later + 30_000_000_000, now=later + 30_000_000_000)
    much_later = later + 58_000_000_000  # the junk has been silent for 61 s: forgotten
    feed(it, 4, pouch="real", t_ns=much_later, now=much_later)
    assert it.pouches == ["real"] and it.counts["expired"] == 7 and it.counts["evicted"] == 1


def test_degenerate_corners_are_rejected():
    assert feed(Intake(), 1, markers=np.zeros((5, 3))).reason == "degenerate"


def test_every_counted_name_is_documented():
    it = Intake()
    for s in range(1, 4):
        feed(it, s)
    it.judge("lpm/p1/markers", b"x")
    assert set(it.counts) <= set(COUNTED) | {"evicted", "expired"}


coord = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-(10**20), 10**20), st.text()
)
marker = st.one_of(st.none(), st.lists(coord, min_size=0, max_size=4))
frame = st.fixed_dictionaries(
    {
        "pouch": st.one_of(st.text(max_size=8), st.sampled_from(["p1", "p2"])),
        "seq": st.one_of(st.integers(-5, 50), st.floats()),
        "t_ns": st.one_of(st.integers(-5, 2**64), st.none()),
        "markers": st.one_of(st.lists(marker, max_size=7), st.none()),
    }
)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(frame, st.binary(max_size=64)), max_size=20))
def test_no_input_crashes_and_every_frame_is_judged(items):
    it = Intake()
    for item in items:
        data = item if isinstance(item, bytes) else msgspec.json.encode(item)
        out = it.judge("lpm/p1/markers", data)
        assert isinstance(out, Accepted | Rejected)
        if isinstance(out, Accepted):
            assert np.all(np.isfinite(out.markers)) and np.isfinite(out.height_mm)
    judged = sum(it.counts[r] for r in REJECTIONS) + it.counts["accepted"]
    assert judged == len(items)
