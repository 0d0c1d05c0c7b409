"""Rig frames decoded into columns (bus/rigframe.py): the same answer as msgspec, pouch by pouch."""

import math
import struct

import msgspec
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rt_estimator.bus.messages import MessageError, RigFrame, decode
from rt_estimator.bus.rigframe import decode_rig, decode_rig_reference

from .scenarios import fuzz, rig_payloads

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
        return
    cols = decode_rig(payload)
    assert same(cols, ref)
    if not cols.bad.any():  # a valid frame: what decode(RigFrame) says, too
        whole = decode(RigFrame, payload)
        assert [p.pouch for p in whole.pouches] == cols.pouches
