"""The bridge frame by frame: rig file → the paper's order, mm, Z up; sequence; what is counted.

No sockets here: packets from the emulator's encoder go through the real decoder and
the real scene conversion, then :class:`Bridge`; the outputs must decode as the
project's messages. (The network, Zenoh and the process are in test_capture_natnet.py.)
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rt_estimator.bus.keys import bridge_key
from rt_estimator.bus.messages import MarkerFrame, RigFrame, decode
from rt_estimator.core.geometry import height
from rt_estimator.rig import kernels
from rt_estimator.rig.bridge import Bridge, RigMapper, Sequencer
from rt_estimator.rig.natnet import LayoutCache, decode_frame, decode_model_def
from rt_estimator.rig.natnet_emulator import (
    CLOCK_HZ,
    MOTIVE_ORDER,
    encode_frame,
    labeled_markers,
    pouch_scene,
)
from rt_estimator.rig.natnet_source import scene_frame
from rt_estimator.rig.rigfile import RigError, load_rig, parse_rig
from rt_estimator.rig.scene import SceneModel

ROOT = Path(__file__).resolve().parent.parent
T0 = 1_800_000_000_000_000_000
PERIOD = 8_333_333


def paper_mm(motive: np.ndarray) -> np.ndarray:
    """Motive's (N, 5, 3) Y-up metres in Motive's order → the paper's order, Z-up mm."""
    out = np.empty_like(motive, dtype=np.float64)
    out[:, list(MOTIVE_ORDER)] = motive
    return np.stack([out[..., 0], -out[..., 2], out[..., 1]], axis=-1) * 1000.0


class Feed:
    """Packets → scene frames, as the live source makes them (one layout cache, a clock)."""

    def __init__(self, version=(4, 1)):
        self.version = version
        self.cache = LayoutCache()

    def __call__(self, packet: bytes, k: int = 0):
        f = decode_frame(packet, self.version, self.cache)
        return scene_frame(f, T0 + k * PERIOD, CLOCK_HZ, 500_000_000)


def rig_frame(out) -> RigFrame:
    return decode(RigFrame, out.rig)


def test_example_rig_file_loads():
    rig = load_rig(ROOT / "examples" / "rig.toml")
    assert rig.rig == "bench" and [p.id for p in rig.pouch] == ["gripper-L", "gripper-R"]
    assert rig.natnet.transmission == "multicast" and rig.up_axis == "y"


def test_rig_file_errors_name_the_place(tmp_path):
    with pytest.raises(RigError, match="cannot read"):
        load_rig(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text('[[pouch]]\nid = "a"\nmarker_set = "x"\nmarkers = [0, 1, 2]\n')
    with pytest.raises(RigError, match=r"bad\.toml.*markers needs 5 entries"):
        load_rig(bad)
    with pytest.raises(RigError, match="unknown field `colour`"):
        parse_rig('[[pouch]]\nid = "a"\nmarker_set = "x"\ncolour = 1\n')
    with pytest.raises(RigError, match="exactly one of"):
        parse_rig('[[pouch]]\nid = "a"\nmarker_set = "x"\nrigid_body = "y"\n')
    with pytest.raises(RigError, match="listed twice"):
        parse_rig('[[pouch]]\nid = "a"\nmarker_set = "x"\n[[pouch]]\nid = "a"\nmarker_set = "y"\n')


def test_rig_file_mistakes_that_parse_are_warnings_naming_the_thing():
    said: list[str] = []
    rig = parse_rig(
        '[natnet]\ntransmission = "unicast"\nmulticast_group = "239.1.1.1"\n'
        '[[pouch]]\nid = "a"\nmarker_set = "left"\n'
        '[[pouch]]\nid = "b"\nmarker_set = "left"\n'  # a block copied, its id changed only
        '[[pouch]]\nid = "c"\nmarker_set = "wide"\nmarkers = [0, 1, 2, 3, 4]\n'
        '[[pouch]]\nid = "d"\nmarker_set = "wide"\nmarkers = [5, 6, 7, 8, 9]\n'  # fine
        '[[pouch]]\nid = "e"\nlabeled = [11, 12, 13, 14, 15]\nmarkers = [4, 3, 2, 1, 0]\n',
        "r.toml",
        said.append,
    )
    assert [p.id for p in rig.pouch] == ["a", "b", "c", "d", "e"]
    assert said == [
        'r.toml: [natnet] multicast_group does not apply with transmission = "unicast": ignored',
        "r.toml: pouch 'e': `markers` does not apply with `labeled` (its five ids are already "
        "in the paper's order): ignored",
        "r.toml: pouches 'a' and 'b' both take position 0, position 1, position 2, position 3, "
        "position 4 of marker set 'left': two pouches on one asset must take different markers",
    ]
    said.clear()
    load_rig(ROOT / "examples" / "rig.toml", said.append)
    assert said == [], "the example says nothing"


def test_rig_file_errors_name_the_id_and_the_position():
    with pytest.raises(
        RigError, match=r"labelled marker id 13 is given to two pouches, 'a' and 'b'"
    ):
        parse_rig('[[pouch]]\nid = "a"\nlabeled = [11, 12, 13, 14, 15]\n'
                  '[[pouch]]\nid = "b"\nlabeled = [21, 22, 13, 24, 25]\n')  # fmt: skip
    with pytest.raises(RigError, match=r"pouch 'a': labeled names 12 twice"):
        parse_rig('[[pouch]]\nid = "a"\nlabeled = [11, 12, 13, 14, 12]\n')
    with pytest.raises(RigError, match=r"pouch 'a': markers names 'x' twice"):
        parse_rig('[[pouch]]\nid = "a"\nmarker_set = "s"\nmarkers = ["x", "y", "x", 1, 2]\n')
    scene = pouch_scene(1)
    text = scene.rig_toml().replace("markers = [1, 2, 0, 4, 3]", "markers = [1, 2, 0, 4, 7]")
    bridge = Bridge(parse_rig(text))
    bridge.handle(Feed()(scene.frame(1)))
    why = bridge.mapper.unresolved[scene.names[0]]
    assert why == (f"marker set {scene.names[0]!r} has no marker at position 7: it has 5 "
                   "markers, positions 0-4")  # fmt: skip


def test_identified_markers_never_seen_for_5_s_are_said_once_naming_pouch_and_id():
    pc = [1001, 1002, 1003, 1004, 1005]
    typo = [1001, 1002, 1003, 1004, 1050]  # 1005 typed as 1050
    text = (f'[[pouch]]\nid = "pc"\nlabeled = {typo}\n'
            '[[pouch]]\nid = "rb"\nrigid_body_id = 7\nmarkers = [0, 1, 2, 3, 5]\n')  # fmt: skip
    rb = [(7 << 16) | (j + 1) for j in range(5)]  # the body streams members 1-5; 6 is asked
    lab = labeled_markers(pc + rb, np.ones((10, 3)), [0] * 10)
    bridge, feed = Bridge(parse_rig(text)), Feed()
    per_s = round(1e9 / PERIOD)
    for k in range(5 * per_s):  # 4.99 s of frames: not yet
        bridge.handle(feed(encode_frame((4, 1), k, [], lab), k))
    assert bridge.warnings == []
    for k in range(5 * per_s, 7 * per_s):
        bridge.handle(feed(encode_frame((4, 1), k, [], lab), k))
    assert bridge.warnings == [
        "pouch 'pc': labelled id 1050 (its paper marker 4) not seen in 5 s of frames: a typo in "
        "the rig file, or Motive does not stream it (is it labelled, and are labelled markers "
        "streamed?)",
        "pouch 'rb': rigid body 7's marker 5 (labelled id 458758) not seen in 5 s of frames: a "
        "typo in the rig file, or Motive does not stream it (is it labelled, and are labelled "
        "markers streamed?)",
    ]


@pytest.mark.parametrize("by_name", [False, True])
def test_marker_sets_to_paper_order_mm_z_up(by_name):
    scene = pouch_scene(3, height_mm=1.5)
    model = decode_model_def(scene.model_def(), (4, 1))
    bridge = Bridge(parse_rig(scene.rig_toml(by_name=by_name)))
    out = bridge.handle(Feed()(scene.frame(10)), model, 1)
    rf = rig_frame(out)
    assert rf.rig == "bench" and rf.seq == 0 and [p.pouch for p in rf.pouches] == scene.names
    got = np.array([p.markers for p in rf.pouches])
    np.testing.assert_allclose(got, paper_mm(scene.positions), atol=2e-4)
    # Inflation is up: the centre sits 1.5 mm (± the scene's 0.05 mm jitter) above the corners.
    for m in got:
        assert height(m, 0.0) == pytest.approx(1.5, abs=0.3)
    assert not bridge.markers and not bridge.dropped
    # Per-pouch frames carry the same markers and the tick's seq and time.
    mf = [decode(MarkerFrame, payload) for _, payload in out.pouches]
    assert [m.pouch for m in mf] == scene.names
    assert all(m.seq == rf.seq and m.t_ns == rf.t_ns for m in mf)
    np.testing.assert_array_equal(np.array([m.markers for m in mf]), got)


def test_capture_time_is_mid_exposure():
    scene = pouch_scene(1)
    packet = scene.frame(1, mid_exposure=1_000, transmit=1_000 + 3 * CLOCK_HZ // 1000)
    out = Bridge(parse_rig(scene.rig_toml())).handle(Feed()(packet))
    assert out.t_ns == T0 - 3_000_000
    assert rig_frame(out).t_ns == T0 - 3_000_000


def test_up_axis_z_passes_through():
    scene = pouch_scene(1)
    z_up = paper_mm(scene.positions)[:, list(MOTIVE_ORDER)] / 1000.0  # Motive set to Z up
    text = scene.rig_toml().replace('up_axis = "y"', 'up_axis = "z"')
    out = Bridge(parse_rig(text)).handle(Feed()(scene.frame(1, z_up.astype(np.float32))))
    got = np.array(rig_frame(out).pouches[0].markers)
    np.testing.assert_allclose(got, paper_mm(scene.positions)[0], atol=2e-4)


def test_rigid_body_and_labelled_ids():
    scene = pouch_scene(3)
    motive = scene.positions
    paper_idx = list(MOTIVE_ORDER)
    # Pouch 1 as rigid body 7 (members 1..5 in Motive's order), pouch 2 as five point-cloud ids.
    rb_ids = [(7 << 16) | (j + 1) for j in range(5)]
    pc_ids = [1001, 1002, 1003, 1004, 1005]
    ids = rb_ids + pc_ids + [2000]  # and one stray marker nobody owns
    pos = np.concatenate([motive[1], motive[2][np.argsort(paper_idx)], [[9, 9, 9]]])
    lab = labeled_markers(ids, pos, [0] * 10 + [0x10])
    packet = encode_frame((4, 1), 1, scene.marker_sets()[:1], lab)
    inverse = [MOTIVE_ORDER.index(k) for k in range(5)]
    text = (
        f'rig = "r"\n[[pouch]]\nid = "ms"\nmarker_set = "{scene.names[0]}"\nmarkers = {inverse}\n'
        f'[[pouch]]\nid = "rb"\nrigid_body = "body"\nmarkers = {inverse}\n'
        f'[[pouch]]\nid = "pc"\nlabeled = {pc_ids}\n'
    )
    model = decode_model_def(
        scene.model_def(rigid_bodies=[("body", 7, ["a", "b", "c", "d", "e"])]), (4, 1)
    )
    bridge = Bridge(parse_rig(text))
    rf = rig_frame(bridge.handle(Feed()(packet), model, 1))
    got = {p.pouch: np.array(p.markers) for p in rf.pouches}
    want = paper_mm(motive)
    for pouch, k in (("ms", 0), ("rb", 1), ("pc", 2)):
        np.testing.assert_allclose(got[pouch], want[k], atol=2e-4, err_msg=pouch)
    assert bridge.markers["unknown"] == 1, "the stray unlabelled marker, and only it"
    # By id, without a model: rigid_body_id needs none.
    text_id = text.replace('rigid_body = "body"', "rigid_body_id = 7")
    rf = rig_frame(Bridge(parse_rig(text_id)).handle(Feed()(packet)))
    np.testing.assert_allclose(np.array(rf.pouches[1].markers), want[1], atol=2e-4)


def test_occlusions_are_null_and_counted():
    scene = pouch_scene(2)
    pos = scene.positions.copy()
    pos[0, 0] = 0.0  # Motive: a marker-set marker not seen is 0, 0, 0 (Motive's #0 = centre)
    ids = [(7 << 16) | (j + 1) for j in range(5)]
    lab = labeled_markers(ids, scene.positions[1], [1, 0, 0, 0, 0])  # member 1 occluded
    packet = encode_frame((4, 1), 1, scene.marker_sets(pos)[:1], lab)
    text = scene.rig_toml().split("[[pouch]]")[0] + (
        f'[[pouch]]\nid = "a"\nmarker_set = "{scene.names[0]}"\n'
        '[[pouch]]\nid = "b"\nrigid_body_id = 7\n'
    )
    bridge = Bridge(parse_rig(text))
    rf = rig_frame(bridge.handle(Feed()(packet)))
    assert rf.pouches[0].markers[0] is None and rf.pouches[1].markers[0] is None
    assert sum(m is None for p in rf.pouches for m in p.markers) == 2
    assert bridge.markers["occluded"] == 2
    # occluded = "solved" keeps Motive's solved position of the labelled marker.
    solved = Bridge(parse_rig(text.replace('up_axis = "y"', 'up_axis = "y"\noccluded = "solved"')))
    rf = rig_frame(solved.handle(Feed()(packet)))
    assert rf.pouches[1].markers[0] is not None


def test_pouch_without_any_marker_is_left_out_and_unresolved_is_reported():
    scene = pouch_scene(2)
    pos = scene.positions.copy()
    pos[1] = 0.0  # the second pouch: nothing seen
    text = scene.rig_toml() + '[[pouch]]\nid = "late"\nmarker_set = "late-set"\n'
    bridge = Bridge(parse_rig(text))
    rf = rig_frame(bridge.handle(Feed()(scene.frame(1, pos))))
    assert [p.pouch for p in rf.pouches] == [scene.names[0]]
    assert "late" in bridge.mapper.unresolved and bridge.mapper.resolved == 2
    assert bridge.markers["occluded"] == 5, "pouch 1's five; the unmapped pouch is not occluded"
    # The set appears: the layout changes, the pouch resolves.
    sets = [*scene.marker_sets(), ("late-set", scene.positions[0])]
    rf = rig_frame(bridge.handle(Feed()(encode_frame((4, 1), 2, sets), 1)))
    assert [p.pouch for p in rf.pouches] == [*scene.names, "late"]
    assert not bridge.mapper.unresolved


def test_names_need_the_model_and_a_stale_model_is_noticed():
    scene = pouch_scene(1)
    bridge = Bridge(parse_rig(scene.rig_toml(by_name=True)))
    out = bridge.handle(Feed()(scene.frame(1)))
    assert (
        rig_frame(out).pouches == [] and "no model yet" in bridge.mapper.unresolved[scene.names[0]]
    )
    # A model whose set has 4 markers while the frames carry 5: ask the source again.
    short = SceneModel(marker_sets={scene.names[0]: scene.marker_names[scene.names[0]][:4]})
    bridge.handle(Feed()(scene.frame(2), 1), short, 5)
    assert bridge.mapper.stale_model


def test_mislabelled_and_invalid_markers():
    scene = pouch_scene(2)
    pos = scene.positions.copy()
    pos[0, 1] = pos[1, 1]  # Motive gave pouch 0's label to a marker of pouch 1 (40 mm away)
    pos[1, 2, 1] = np.inf
    bridge = Bridge(parse_rig(scene.rig_toml()))
    rf = rig_frame(bridge.handle(Feed()(scene.frame(1, pos))))
    nulls = [(i, k) for i, p in enumerate(rf.pouches) for k, m in enumerate(p.markers) if m is None]
    assert nulls == [(0, MOTIVE_ORDER[1]), (1, MOTIVE_ORDER[2])]
    assert bridge.markers["mislabelled"] == 1 and bridge.markers["invalid"] == 1
    off = Bridge(
        parse_rig(scene.rig_toml().replace('up_axis = "y"', 'up_axis = "y"\nmax_spread_mm = 0'))
    )
    rf = rig_frame(off.handle(Feed()(scene.frame(1, pos))))
    assert rf.pouches[0].markers[MOTIVE_ORDER[1]] is not None


def test_publish_modes():
    scene = pouch_scene(2)
    for mode, rig, pouches in (("rig", True, 0), ("pouches", False, 2), ("both", True, 2)):
        out = Bridge(parse_rig(scene.rig_toml(publish=mode))).handle(Feed()(scene.frame(1)))
        assert (out.rig is not None) == rig and len(out.pouches) == pouches


def test_sequencer():
    s = Sequencer()
    t = lambda k: T0 + k * PERIOD  # noqa: E731
    assert [s.next(n, t(n - 100)) for n in (100, 101, 102)] == [0, 1, 2]
    assert s.next(104, t(4)) == 4 and s.missing == 1  # a frame lost: a hole in seq
    assert s.next(104, t(4)) == "duplicate"
    assert s.next(103, t(4)) == "out_of_order"
    assert s.next(105, t(5)) == 5
    # Motive restarted 10 s later at frame 3: the sequence jumps by the time away.
    seq = s.next(3, t(5) + 10_000_000_000)
    assert s.restarts == 1 and seq == 5 + 1200
    # Far ahead of what the elapsed time explains: a restart too, not a million lost frames.
    seq2 = s.next(3 + 10**6, t(5) + 10_000_000_000 + PERIOD)
    assert s.restarts == 2 and seq2 == seq + 1 and s.missing == 1


def test_sequencer_reconnections():
    """A new connection (epoch) whose numbers go on is no restart; one that goes back is."""
    s = Sequencer()
    t = lambda k: T0 + k * PERIOD  # noqa: E731
    assert [s.next(n, t(n), epoch=1) for n in (10, 11)] == [0, 1]
    assert s.next(14, t(14), epoch=2) == 4 and s.restarts == 0 and s.missing == 2
    # Back by a few frames right away: on the same connection a straggler, on a new one a restart.
    assert s.next(12, t(15), epoch=2) == "out_of_order"
    assert s.next(12, t(15), epoch=3) == 5 and s.restarts == 1


def test_bridge_drops_duplicates_and_stragglers():
    scene = pouch_scene(1)
    bridge, feed = Bridge(parse_rig(scene.rig_toml())), Feed()
    seqs = []
    for k, n in enumerate((10, 11, 13, 12, 13, 14)):
        out = bridge.handle(feed(scene.frame(n), k))
        seqs.append(None if out is None else out.seq)
    assert seqs == [0, 1, 3, None, None, 4]
    assert bridge.dropped == Counter(out_of_order=1, duplicate=1)
    assert bridge.sequencer.missing == 1 and bridge.frames_out == 4


def test_mapper_recompiles_only_on_change():
    scene = pouch_scene(2)
    mapper, feed, counts = RigMapper(parse_rig(scene.rig_toml())), Feed(), Counter()
    mapper.map(feed(scene.frame(1)), None, 0, counts)
    layout = mapper._layout
    mapper.map(feed(scene.frame(2)), None, 0, counts)
    assert mapper._layout is layout
    mapper.map(feed(scene.frame(3)), None, 1, counts)  # a new model version: compiled again
    assert mapper._model_version == 1


def test_bridge_key():
    assert bridge_key("natnet") == "lpm/@bridge/natnet"
    assert bridge_key("natnet", "status") == "lpm/@bridge/natnet/status"
    with pytest.raises(ValueError):
        bridge_key("a/b")


@settings(max_examples=200, deadline=None)
@given(
    values=st.lists(
        st.floats(-1e6, 1e6, allow_nan=False)
        | st.sampled_from([0.0, -0.0, 5e-5, -5e-5, 1e6, -1e6]),
        min_size=30,
        max_size=30,
    ),
    holes=st.lists(st.booleans(), min_size=10, max_size=10),
)
def test_written_json_reads_back_as_rounded_floats(values, holes):
    """The kernel's JSON is what msgspec would write for np.round(x, 4): read back exactly."""
    pos = np.array(values, np.float64).reshape(2, 5, 3)
    unseen = np.array(holes).reshape(2, 5)
    present = ~unseen.all(axis=1)
    heads_list = [b'{"pouch":"a","markers":', b'{"pouch":"b-2","markers":']
    heads = np.frombuffer(b"".join(heads_list), np.uint8)
    head_at = np.cumsum([0] + [len(h) for h in heads_list])
    buf = np.empty(kernels.json_capacity(heads, 2), np.uint8)
    spans = np.zeros((2, 2), np.int64)
    n = kernels.write_markers(pos, unseen, present, heads, head_at, buf, spans)
    got = msgspec.json.decode(buf[:n].tobytes())
    want = [
        {
            "pouch": pid,
            "markers": [
                None if unseen[p, k] else np.round(pos[p, k], 4).tolist() for k in range(5)
            ],
        }
        for p, pid in enumerate(("a", "b-2"))
        if present[p]
    ]
    assert got == want
    for p in np.flatnonzero(present):
        a, b = spans[p]
        assert msgspec.json.decode(buf[a:b].tobytes()) == want[0 if p == 0 else -1]["markers"]


def test_an_unresolved_id_pouch_does_not_shift_the_others():
    scene = pouch_scene(1)
    pc_ids = [1001, 1002, 1003, 1004, 1005]
    paper = paper_mm(scene.positions)[0]
    motive_paper_order = scene.positions[0][np.argsort(MOTIVE_ORDER)]
    lab = labeled_markers(pc_ids, motive_paper_order)
    text = (
        '[[pouch]]\nid = "rb"\nrigid_body = "not-there"\n'
        f'[[pouch]]\nid = "pc"\nlabeled = {pc_ids}\n'
    )
    model = decode_model_def(scene.model_def(), (4, 1))
    bridge = Bridge(parse_rig(text))
    rf = rig_frame(bridge.handle(Feed()(encode_frame((4, 1), 1, [], lab)), model, 1))
    assert [p.pouch for p in rf.pouches] == ["pc"] and "rb" in bridge.mapper.unresolved
    np.testing.assert_allclose(np.array(rf.pouches[0].markers), paper, atol=2e-4)
    assert bridge.mapper.stale_model, "a name the model lacks: ask for the model again"
