import math

import msgspec
import pytest

from rt_estimator.bus.messages import (
    MESSAGE_TYPES,
    Estimate,
    Flags,
    Health,
    HeaterCommand,
    Latency,
    MarkerFrame,
    MessageError,
    Prediction,
    decode,
    encode,
)

GOOD = {
    "pouch": "gripper-L",
    "seq": 7,
    "t_ns": 1_700_000_000_000_000_000,
    "markers": [[1.0, 2.0, 3.0], None, [0, 0, 0.5], [4, 5, 6], [7, 8, 9]],
}


def frame_bytes(**over) -> bytes:
    return msgspec.json.encode({**GOOD, **over})


def test_marker_frame_round_trip_keeps_occlusion():
    f = decode(MarkerFrame, frame_bytes())
    assert f.pouch == "gripper-L" and f.seq == 7
    assert f.markers[1] is None
    assert f.markers[2] == (0.0, 0.0, 0.5)
    again = decode(MarkerFrame, encode(f))
    assert again == f
    assert b"null" in encode(f)  # JSON has no NaN: occlusion is null


@pytest.mark.parametrize(
    ("payload", "where"),
    [
        (b"{not json", "malformed"),
        (b"[]", "Expected `object`"),
        (frame_bytes(markers=[[1, 2, 3]] * 4), "length >= 5"),
        (frame_bytes(markers=[[1, 2]] + [[1, 2, 3]] * 4), "$.markers[0]"),
        (frame_bytes(markers=[[1, 2, 1e999]] + [[1, 2, 3]] * 4), "$.markers[0][2]"),
        (frame_bytes(markers=[[1, 2, 2e6]] + [[1, 2, 3]] * 4), "$.markers[0][2]"),
        (frame_bytes(markers=[["x", 2, 3]] + [[1, 2, 3]] * 4), "$.markers[0][0]"),
        (frame_bytes(pouch="bad/id"), "$.pouch"),
        (frame_bytes(pouch=""), "$.pouch"),
        (frame_bytes(seq=-1), "$.seq"),
        (frame_bytes(t_ns=1.5), "$.t_ns"),
        (msgspec.json.encode({k: v for k, v in GOOD.items() if k != "seq"}), "seq"),
    ],
)
def test_bad_frames_raise_one_clear_error(payload, where):
    with pytest.raises(MessageError) as info:
        decode(MarkerFrame, payload)
    assert where in str(info.value)
    assert str(info.value).startswith("invalid MarkerFrame")


def test_nan_literal_is_rejected():
    with pytest.raises(MessageError):
        decode(MarkerFrame, frame_bytes().replace(b"0.5", b"NaN"))


def test_heater_duty_is_bounded_and_reason_checked():
    ok = HeaterCommand(pouch="p", seq=0, t_ns=1, on=True, duty=1.0)
    assert decode(HeaterCommand, encode(ok)).on is True
    bad = msgspec.json.encode({**msgspec.to_builtins(ok), "duty": 1.5})
    with pytest.raises(MessageError, match="duty"):
        decode(HeaterCommand, bad)
    bad = msgspec.json.encode({**msgspec.to_builtins(ok), "reason": "because"})
    with pytest.raises(MessageError, match="reason"):
        decode(HeaterCommand, bad)


def test_estimate_round_trip_with_numpy_lists():
    import numpy as np

    pred = np.arange(15.0).reshape(5, 3)
    est = Estimate(
        pouch="p1",
        seq=3,
        t_ns=10,
        publish_ns=11,
        model_id="m",
        height_mm=0.5,
        volume_ul=460.9,
        predictions=[
            Prediction(
                horizon_frames=30,
                horizon_s=0.25,
                markers=pred.tolist(),
                height_mm=1.0,
                volume_ul=921.8,
            )
        ],
        flags=Flags(filled=[1]),
    )
    back = decode(Estimate, encode(est))
    assert back.predictions[0].markers[4] == (12.0, 13.0, 14.0)
    assert back.flags.filled == [1] and not back.flags.gap


def test_every_type_decodes_what_it_encodes():
    h = Health(
        name="e",
        t_ns=1,
        uptime_s=1.0,
        model_id="m",
        pouches=2,
        frames_in=10,
        estimates_out=9,
        rejected={"duplicate": 1},
        repaired={"filled": 3},
        latency=Latency(n=9, p50_us=100.0),
    )
    assert decode(Health, encode(h)) == h
    assert len({t.__name__ for t in MESSAGE_TYPES}) == len(MESSAGE_TYPES)


def test_decoders_are_built_once():
    from rt_estimator.bus import messages as messages

    before = dict(messages._decoders)
    for _ in range(3):
        decode(MarkerFrame, frame_bytes())
    assert messages._decoders == before and all(messages._decoders[t] is before[t] for t in before)
    assert not math.isnan(decode(MarkerFrame, frame_bytes()).markers[0][0])


def test_sequence_numbers_and_stamps_beyond_int64_are_malformed():
    """They would overflow the intake's int64 arrays: refused at the decoder instead."""
    for field in ("seq", "t_ns"):
        frame = {"pouch": "p", "seq": 1, "t_ns": 1, "markers": [[0.0, 0.0, 0.0]] * 5}
        frame[field] = 1 << 63
        with pytest.raises(MessageError, match=field):
            decode(MarkerFrame, msgspec.json.encode(frame))
