"""NatNet packets: decoded as OptiTrack's C++ sample lays them out, and nothing else escapes.

Golden packets are built here field by field (struct.pack, in ``PacketClient.cpp``'s
order), independently of the emulator's encoder; the encoder is then checked against
the decoder for every version; and broken packets (every truncation, random mutations,
absurd counts) must raise :class:`NatNetError` and nothing else.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rt_estimator.rig.natnet import (
    NAT_CONNECT,
    NAT_KEEPALIVE,
    LayoutCache,
    NatNetError,
    capture_time,
    decode_frame,
    decode_header,
    decode_model_def,
    decode_server_info,
    encode_connect,
    encode_request,
)
from rt_estimator.rig.natnet_emulator import (
    encode_frame,
    encode_model_def,
    encode_server_info,
    labeled_markers,
    pouch_scene,
)

VERSIONS = [(3, 0), (3, 1), (4, 0), (4, 1)]
FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def golden(version: tuple[int, int]) -> bytes:
    """One frame, field by field as PacketClient.cpp reads it."""
    sized = version >= (4, 1)

    def section(count: int, body: bytes) -> bytes:
        return struct.pack("<i", count) + (struct.pack("<i", len(body)) if sized else b"") + body

    body = struct.pack("<i", 42)
    body += section(1, b"ms\0" + struct.pack("<i6f", 2, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6))
    body += section(1, struct.pack("<3f", 9, 9, 9))  # legacy unlabelled markers
    body += section(1, struct.pack("<i3f4ffh", 5, 1, 2, 3, 0, 0, 0, 1, 0.001, 1))
    body += section(
        1, struct.pack("<ii", 3, 1) + struct.pack("<i3f4ffh", 1, 0, 0, 0, 0, 0, 0, 1, 0, 1)
    )
    if sized:
        body += section(0, b"")  # assets
    lab = struct.pack("<i3ffhf", (5 << 16) | 1, 1.0, 2.0, 3.0, 0.003, 1, 0.0001)
    lab += struct.pack("<i3ffhf", 77, 4.0, 5.0, 6.0, 0.003, 0x10, 0.0)
    body += section(2, lab)
    body += section(1, struct.pack("<ii", 1, 1) + struct.pack("<i2f", 2, 1.5, 2.5))  # force plate
    body += section(1, struct.pack("<ii", 2, 2) + struct.pack("<i", 0) + struct.pack("<if", 1, 7))
    body += struct.pack("<IIdQQQ", 0x01020304, 0, 1.25, 1000, 1500, 2000)
    if sized:
        body += struct.pack("<II", 1234, 5678)
    body += struct.pack("<H", 0x02) + struct.pack("<i", 0)
    return struct.pack("<HH", 7, len(body)) + body


@pytest.mark.parametrize("version", VERSIONS)
def test_golden_frame(version):
    f = decode_frame(golden(version), version)
    assert f.number == 42
    assert f.layout.names == ("ms",) and f.layout.counts == (2,) and f.layout.starts == (0,)
    np.testing.assert_allclose(f.points, [[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]], rtol=1e-6)
    assert f.labeled["id"].tolist() == [(5 << 16) | 1, 77]
    np.testing.assert_allclose(f.labeled["pos"], [[1, 2, 3], [4, 5, 6]])
    assert f.labeled["params"].tolist() == [1, 0x10]
    assert (f.timestamp, f.mid_exposure, f.data_received, f.transmit) == (1.25, 1000, 1500, 2000)
    assert f.params == 0x02 and f.models_changed
    assert (f.precision_s, f.precision_frac) == ((1234, 5678) if version >= (4, 1) else (0, 0))


def test_precision_timestamp_only_from_4_1():
    """The C++ sample reads it from 4.1 on; reading it in 4.0 (as the Python sample does) fails."""
    with pytest.raises(NatNetError):
        decode_frame(golden((4, 0)), (4, 1))
    g = golden((4, 0))
    # Read as 4.0 the flags are right; the precision-timestamp reading would take them from the
    # end-of-data tag instead.
    assert decode_frame(g, (4, 0)).params == 0x02


def test_end_of_data_tag_is_optional():
    g = golden((3, 1))
    cut = g[:-4]
    cut = struct.pack("<HH", 7, len(cut) - 4) + cut[4:]
    assert decode_frame(cut, (3, 1)).params == 0x02


@pytest.mark.parametrize("version", VERSIONS)
def test_encoder_round_trip(version):
    scene = pouch_scene(4, version)
    lab = labeled_markers([65537, 65538, 3], np.arange(9).reshape(3, 3), [0, 1, 0x10])
    packet = scene.frame(
        9,
        labeled=lab,
        rigid_bodies=[(3, (1, 2, 3))],
        skeletons=[(1, 3)],
        force_plates=[(1, [[1, 2, 3], [4.0]])],
        devices=[(2, [[5.0]])],
        unlabeled=np.ones((2, 3)),
        params=0x01,
        precision=(7, 8),
    )
    f = decode_frame(packet, version)
    assert f.number == 9
    assert f.layout.names == tuple(scene.names) and f.layout.counts == (5,) * 4
    np.testing.assert_array_equal(f.points.reshape(4, 5, 3), scene.positions)
    assert f.labeled["id"].tolist() == [65537, 65538, 3]
    assert f.labeled["params"].tolist() == [0, 1, 0x10]
    assert f.params == 0x01 and not f.models_changed
    assert f.transmit - f.mid_exposure == 20_000
    assert f.precision_s == (7 if version >= (4, 1) else 0)


def test_layout_cache_reused_and_invalidated():
    scene = pouch_scene(3, (4, 1))
    cache = LayoutCache()
    a = decode_frame(scene.frame(1), (4, 1), cache)
    moved = scene.positions + np.float32(0.001)
    b = decode_frame(scene.frame(2, moved), (4, 1), cache)
    assert b.layout is a.layout, "same names and counts: the walk is skipped"
    np.testing.assert_array_equal(b.points.reshape(3, 5, 3), moved)
    # Same byte lengths, another name: the cache must miss, not misread.
    renamed = [("pouch-00X", m) for _, m in scene.marker_sets()[:1]] + scene.marker_sets()[1:]
    c = decode_frame(encode_frame((4, 1), 3, renamed), (4, 1), cache)
    assert c.layout is not a.layout and c.layout.names[0] == "pouch-00X"
    # Fewer markers in one set: a different layout too.
    fewer = [(scene.names[0], scene.positions[0][:4]), *scene.marker_sets()[1:]]
    d = decode_frame(encode_frame((4, 1), 4, fewer), (4, 1), cache)
    assert d.layout.counts == (4, 5, 5) and d.layout.starts == (0, 4, 9)
    np.testing.assert_array_equal(d.points[4:9], scene.positions[1])


@pytest.mark.parametrize("version", VERSIONS)
def test_model_def(version):
    packet = encode_model_def(
        version,
        {"gripperL": ["a", "b", "c", "d", "e"]},
        [("body", 7, ["m1", "m2", "m3"])],
        force_plates=1,
        cameras=["cam1", "cam2"],
    )
    m = decode_model_def(packet, version)
    assert m.marker_sets == {"gripperL": ("a", "b", "c", "d", "e")}
    rb = m.rigid_bodies["body"]
    assert (rb.id, rb.n_markers) == (7, 3)
    assert rb.marker_names == (("m1", "m2", "m3") if version >= (4, 0) else ())


def test_model_def_unknown_type_skipped_from_4_1_only():
    m = decode_model_def(encode_model_def((4, 1), {"s": ["x"]}, unknown_type=42), (4, 1))
    assert m.marker_sets == {"s": ("x",)}
    with pytest.raises(NatNetError) as exc:
        decode_model_def(encode_model_def((4, 0), {"s": ["x"]}, unknown_type=42), (4, 0))
    assert exc.value.reason == "unknown_dataset"


def test_server_info_with_and_without_clock():
    full = decode_server_info(encode_server_info((3, 1, 0, 0), data_port=1511, multicast=True))
    assert full.version == (3, 1) and full.clock_hz == 10_000_000
    assert full.multicast and full.multicast_group == "239.255.42.99" and full.data_port == 1511
    old = decode_server_info(encode_server_info((3, 0, 0, 0), extended=False))
    assert old.version == (3, 0) and old.clock_hz == 0 and old.multicast is None


def test_requests():
    connect = encode_connect(bitstream=(3, 1))
    msg, end = decode_header(connect)
    assert msg == NAT_CONNECT and end == len(connect) == 4 + 264 + 5 + 4
    assert connect[4 + 264 : 4 + 269] == bytes((0, 3, 1, 0, 0))  # subscribedDataOnly, version
    assert encode_request(NAT_KEEPALIVE) == struct.pack("<HH", NAT_KEEPALIVE, 0)


def test_unsupported_version():
    with pytest.raises(NatNetError) as exc:
        decode_frame(golden((3, 0)), (2, 9))
    assert exc.value.reason == "unsupported_version"


def test_capture_time():
    # 2 ms between mid-exposure and transmit on a 10 MHz clock.
    assert capture_time(10**18, 1_000, 21_000, 10_000_000, 10**9) == (
        10**18 - 2_000_000,
        "mid_exposure",
        2_000_000,
    )
    rx = 10**18
    assert capture_time(rx, 0, 0, 10_000_000, 10**9)[1:] == ("receive", None)  # no stamps
    assert capture_time(rx, 1_000, 2_000, 0, 10**9)[1] == "receive"  # no clock (NatNet < 3)
    assert capture_time(rx, 5_000, 1_000, 10_000_000, 10**9)[1] == "receive"  # backwards
    assert capture_time(rx, 1, 10**9, 10_000_000, 10**9 // 2)[1] == "receive"  # 100 s: playback


# ---- broken packets ----------------------------------------------------------------------------


def _decoders(version):
    return (
        lambda p: decode_frame(p, version, LayoutCache()),
        lambda p: decode_model_def(p, version),
        decode_server_info,
    )


def _decodes(decode, packet: bytes) -> bool:
    """True if it decodes, False if it is refused with NatNetError; anything else fails the test."""
    try:
        decode(packet)
    except NatNetError:
        return False
    return True


@pytest.mark.parametrize("version", VERSIONS)
def test_every_truncation_is_a_clean_error(version):
    scene = pouch_scene(3, version)
    lab = labeled_markers([65537, 3], np.ones((2, 3)))
    frame = scene.frame(5, labeled=lab, skeletons=[(1, 2)], force_plates=[(1, [[1.0, 2.0]])])
    model = scene.model_def(rigid_bodies=[("b", 2, ["x", "y"])], force_plates=1)
    for packet, decode, optional_tail in (
        (frame, _decoders(version)[0], 4),  # the end-of-data tag
        (model, _decoders(version)[1], 0),
    ):
        assert _decodes(decode, packet)
        for n in range(len(packet) - 4):
            relabelled = struct.pack("<HH", packet[0], n) + packet[4 : 4 + n]
            assert _decodes(decode, relabelled) == (n >= len(packet) - 4 - optional_tail), n
            assert not _decodes(decode, packet[: 4 + n]), n  # the header says more


@FUZZ
@given(data=st.data())
def test_mutated_packets_raise_only_natnet_error(data):
    version = data.draw(st.sampled_from(VERSIONS))
    scene = pouch_scene(2, version)
    lab = labeled_markers([65537, 3], np.ones((2, 3)))
    packets = [
        scene.frame(5, labeled=lab, skeletons=[(1, 2)], devices=[(1, [[1.0]])]),
        scene.model_def(rigid_bodies=[("b", 2, ["x", "y"])], force_plates=1, cameras=["c"]),
        encode_server_info((*version, 0, 0)),
    ]
    which = data.draw(st.integers(0, 2))
    packet = bytearray(packets[which])
    for _ in range(data.draw(st.integers(1, 8))):
        i = data.draw(st.integers(4, len(packet) - 1))
        packet[i] = data.draw(st.integers(0, 255))
    _decodes(_decoders(version)[which], bytes(packet))


@FUZZ
@given(payload=st.binary(max_size=600), msg=st.integers(0, 12), version=st.sampled_from(VERSIONS))
def test_garbage_raises_only_natnet_error(payload, msg, version):
    packet = struct.pack("<HH", msg, len(payload)) + payload
    for decode in _decoders(version):
        _decodes(decode, packet)


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("field_at", ["marker sets", "labeled"])
def test_absurd_counts_are_refused_before_any_loop(version, field_at):
    scene = pouch_scene(2, version)
    packet = bytearray(scene.frame(5, labeled=labeled_markers([3], np.ones((1, 3)))))
    offset = 8 if field_at == "marker sets" else _labeled_count_offset(bytes(packet), version)
    for count in (2**31 - 1, -1, 10**6):
        struct.pack_into("<i", packet, offset, count)
        with pytest.raises(NatNetError) as exc:
            decode_frame(bytes(packet), version)
        assert exc.value.reason in ("bad_count", "bad_size")


def _labeled_count_offset(packet: bytes, version) -> int:
    """Where the labelled-marker count is: the first byte that differs without the marker."""
    sets = pouch_scene(2, version).marker_sets()
    a = encode_frame(version, 5, sets, labeled_markers([3], np.ones((1, 3))))
    b = encode_frame(version, 5, sets)
    return next(k for k in range(4, len(b)) if a[k] != b[k])
