"""The per-frame path without the bus: calibration, warm-up, restarts, heater lookups."""

from collections import Counter

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rt_estimator.bus.messages import Estimate, HeaterCommand, encode
from rt_estimator.core.geometry import volume_per_mm
from rt_estimator.estimation.config import EstimatorConfig
from rt_estimator.estimation.estimator import Estimator
from rt_estimator.estimation.heater import HEATER_LAG_NS, HeaterTrack
from rt_estimator.estimation.intake import Rejected
from rt_estimator.plant.capture_model import CLEAN, marker_frame
from rt_estimator.plant.twin import Twin, draw_pouch

from .harness import make_model
from .streams import faulty_stream, flipping_stream

T0 = 1_700_000_000_000_000_000
DT = 1_000_000_000 // 120


def twin_frames(n: int, pouch: str = "p1", seed: int = 1, duty: float = 0.0, capture=CLEAN):
    twin = Twin(draw_pouch(seed, pouch), capture, seed=seed, pouch=pouch)
    for i in range(n):
        m = twin.step(duty).copy()
        yield i, m, twin.height_mm


def payload(pouch, seq, markers, t_ns=None) -> bytes:
    return encode(marker_frame(pouch, seq, T0 + seq * DT if t_ns is None else t_ns, markers))


KNOWN = EstimatorConfig(orientation="+1")
"""The twin's paper labelling, stated: these tests are not about learning the sign."""


@pytest.fixture(scope="module")
def model():
    return make_model(n_units=64, horizons=(1, 30))


def test_one_estimate_per_frame_with_calibrated_height(model):
    est = Estimator(model, EstimatorConfig(pose_frames=24, orientation="+1"))
    outs = [est.process("lpm/p1/markers", payload("p1", i, m)) for i, m, _ in twin_frames(200)]
    assert all(isinstance(o, Estimate) for o in outs)
    assert [o.seq for o in outs] == list(range(200))
    # a pouch at rest, clean capture: the measured height is 0 after calibration
    assert abs(outs[-1].height_mm) < 1e-9
    assert outs[-1].volume_ul == pytest.approx(outs[-1].height_mm * volume_per_mm())
    assert [p.horizon_frames for p in outs[-1].predictions] == [1, 30]
    assert outs[-1].predictions[1].horizon_s == pytest.approx(0.25)
    # warming up through calibration (the 24th frame restarts the state) and the washout
    warm = [o.flags.warming_up for o in outs]
    assert all(warm[: 23 + 30]) and not any(warm[23 + 30 :])


def test_pouch_pose_does_not_change_the_estimates(model):
    """Two pouches with identical physics and capture at different poses get the same heights.

    (With a noisy capture: PhysRes's min-max rescales whatever varies, so on an exactly
    still, noise-free pouch it would amplify rounding differences of 1e-16.)
    """
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q if np.linalg.det(q) > 0 else -q
    est = Estimator(model, KNOWN)
    for i, m, _ in twin_frames(150, duty=1.0, capture=None):
        a = est.process("lpm/a/markers", payload("a", i, m))
        b = est.process("lpm/b/markers", payload("b", i, m @ q.T + [500.0, -200.0, 40.0]))
        assert a.height_mm == pytest.approx(b.height_mm, abs=1e-9)
        for pa, pb in zip(a.predictions, b.predictions, strict=True):
            assert pa.height_mm == pytest.approx(pb.height_mm, abs=1e-6)


def test_a_gap_restarts_the_state_but_keeps_the_calibration(model):
    est = Estimator(model, KNOWN)
    frames = list(twin_frames(300))
    for i, m, _ in frames[:100]:
        est.process("lpm/p1/markers", payload("p1", i, m))
    after = est.process("lpm/p1/markers", payload("p1", 200, frames[200][1]))
    assert after.flags.gap and after.flags.warming_up
    assert abs(after.height_mm) < 1e-9  # same rest height: calibration kept
    outs = [est.process("lpm/p1/markers", payload("p1", i, m)) for i, m, _ in frames[201:]]
    assert not outs[-1].flags.warming_up  # washout only (30), no new calibration (24 + 30)
    assert outs[30].flags.warming_up is False


def test_a_moved_pouch_is_calibrated_again(model):
    est = Estimator(model, KNOWN)
    frames = list(twin_frames(200))
    for i, m, _ in frames[:60]:
        est.process("lpm/p1/markers", payload("p1", i, m))
    moved = [(i, m + np.array([30.0, 0.0, 0.0])) for i, m, _ in frames[100:]]
    outs = [est.process("lpm/p1/markers", payload("p1", i, m)) for i, m in moved]
    assert outs[0].flags.gap
    assert all(o.flags.warming_up for o in outs[: 23 + 30])
    assert abs(outs[-1].height_mm) < 1e-9


def test_rejected_frames_get_no_estimate_and_change_nothing(model):
    est = Estimator(model, KNOWN)
    frames = list(twin_frames(80))
    for i, m, _ in frames[:60]:
        est.process("lpm/p1/markers", payload("p1", i, m))
    ref = Estimator(model, KNOWN)
    for i, m, _ in frames[:60]:
        ref.process("lpm/p1/markers", payload("p1", i, m))
    for bad in (b"{", payload("p1", 59, frames[59][1]), payload("p1", 10, frames[10][1])):
        assert isinstance(est.process("lpm/p1/markers", bad), Rejected)
    a = est.process("lpm/p1/markers", payload("p1", 60, frames[60][1]))
    b = ref.process("lpm/p1/markers", payload("p1", 60, frames[60][1]))
    assert msgspec.structs.replace(a, publish_ns=0) == msgspec.structs.replace(b, publish_ns=0)


def test_heater_lookup_is_lagged_the_same_live_and_offline():
    track = HeaterTrack()
    cmds = [(1_000_000_000, 1.0), (3_000_000_000, 0.0), (3_500_000_000, 0.5)]
    for t, d in cmds:
        track.add("p", t, d)
    frames = np.array([0, 1_000_000_000, 1_000_000_000 + HEATER_LAG_NS, 3_400_000_000, 4e9])
    live = [track.at("p", int(t)) for t in frames]
    assert live == [0.0, 0.0, 1.0, 0.0, 0.5]
    assert [track.command_at("p", int(t)) for t in frames][-1] == (3_500_000_000, 0.5, None)
    assert track.at("unknown", 10**18) == 0.0


def test_the_heater_reaches_the_model_input(model):
    heated = Estimator(model, KNOWN)
    cold = Estimator(model, KNOWN)
    heated.heater.add("p1", 0, 1.0)
    for i, m, _ in twin_frames(60):
        a = heated.process("lpm/p1/markers", payload("p1", i, m))
        b = cold.process("lpm/p1/markers", payload("p1", i, m))
    assert a.predictions[0].height_mm != b.predictions[0].height_mm


def test_the_first_heater_command_compiles_nothing(model):
    """The intake's kernel sees the heater states as one array type with commands or
    without: a writable array once compiled it a second time on the frames thread when the
    first command came, a 1.5–2 s stall on a fresh machine (the demo's p99 was 1.1–1.6 s)."""
    from inspect import signature

    from rt_estimator.estimation import intake

    arg = list(signature(intake._judge.py_func).parameters).index("heater")
    est = Estimator(model, KNOWN)
    est.warm()
    for i, m, _ in twin_frames(40):
        if i == 20:
            est.heater.add("p1", 0, 1.0)
        assert not isinstance(est.process("lpm/p1/markers", payload("p1", i, m)), Rejected)
    assert {sig[arg].mutable for sig in intake._judge.signatures} == {False}


coords = st.one_of(st.floats(-50, 50), st.floats(), st.sampled_from([1e7, -1e7, 0.0]))
row = st.one_of(st.none(), st.lists(coords, min_size=3, max_size=3))


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.integers(0, 40),
            st.integers(-(10**12), 10**12),
            st.lists(row, min_size=5, max_size=5),
        ),
        max_size=40,
    )
)
def test_decode_and_step_never_crash(model, frames):
    """Whatever arrives (valid or not), each frame is answered or rejected; states stay finite."""
    est = Estimator(model, KNOWN)
    rest = next(twin_frames(1))[1].tolist()
    for seq, dt, markers in frames:
        ms = [None if r is None else [rest[k][j] + v for j, v in enumerate(r)] for k, r in
              enumerate(markers)]  # fmt: skip
        data = msgspec.json.encode({"pouch": "p1", "seq": seq, "t_ns": T0 + dt, "markers": ms})
        out = est.process("lpm/p1/markers", data)
        assert isinstance(out, Estimate | Rejected)
        if isinstance(out, Estimate):
            assert np.isfinite(out.height_mm)
            assert all(np.isfinite(p.height_mm) for p in out.predictions)


def test_warm_compiles_every_kernel_of_the_frame_path_and_changes_nothing(tmp_path):
    """In a fresh interpreter, ``warm`` leaves nothing for the first real frame to compile."""
    import subprocess
    import sys

    from rt_estimator.core.model import save_model

    save_model(tmp_path / "m.npz", make_model(heater=True))
    script = """
import sys
from rt_estimator.core import geometry, streaming
from rt_estimator.core.model import load_model
from rt_estimator.estimation import intake
from rt_estimator.estimation.config import EstimatorConfig
from rt_estimator.estimation.estimator import Estimator
from rt_estimator.estimation import estimator
kernels = {"intake._judge": intake._judge, "geometry.height": geometry.height,
           "streaming._update_many": streaming._update_many,
           "estimator._settle": estimator._settle}
est = Estimator(load_model(sys.argv[1]), EstimatorConfig(pouches=["only-this-one"]))
before = {k: len(f.signatures) for k, f in kernels.items()}
est.warm()
after = {k: len(f.signatures) for k, f in kernels.items()}
counted = sum(est.intake.counts.values())
print(before["intake._judge"], min(after.values()), len(est.pouches), counted)
"""
    out = subprocess.run([sys.executable, "-c", script, str(tmp_path / "m.npz")],
                         capture_output=True, text=True, check=True)  # fmt: skip
    before_clean, compiled_min, pouches, counted = map(int, out.stdout.split())
    assert before_clean == 0  # the intake kernel is not compiled by loading the model
    assert compiled_min >= 1  # after warm, every kernel of the path has its signature
    assert pouches == 0 and counted == 0  # scratch state only: the estimator is untouched


def test_the_heater_track_is_bounded_whatever_the_flood_of_pouch_ids():
    track = HeaterTrack(max_pouches=100)
    track.add("real", 1_000, 1.0)
    for i in range(10_000):
        track.add(f"junk-{i}", 2_000 + i, 1.0)
        if i % 50 == 0:
            track.add("real", 2_000 + i, 1.0)  # commanded now and then: stays
    assert len(track) == 100 and track.evicted == 10_000 - 99
    assert track.at("real", 10**12) == 1.0
    assert track.at("junk-0", 10**12) == 0.0  # forgotten: no command known


def _drained(est: Estimator, items, sizes) -> tuple[list[bytes], Counter]:
    """The daemon's way: frames decoded, then drained batches through ``process_frames``."""
    out, pending = [], []

    def flush() -> None:
        frames = [f for f in (est.intake.decode_frame(k, p) for k, p, _ in pending)
                  if not isinstance(f, Rejected)]  # fmt: skip
        for stepped in est.process_frames(frames, pending[-1][2]) if frames else []:
            out.extend(encode(e) for e in est.estimates(stepped))
        pending.clear()

    for item in items:
        if item[0].endswith("/heater"):
            flush()
            cmd = msgspec.json.decode(item[1], type=HeaterCommand)
            est.heater.add(cmd.pouch, cmd.t_ns, cmd.level)
            continue
        pending.append(item)
        if len(pending) >= next(sizes):
            flush()
    flush()
    return out, est.intake.counts


@pytest.mark.parametrize("stream", ["faulty", "flipping"])
def test_frames_drained_together_get_the_estimates_they_get_one_by_one(model, stream):
    """However drains split a faulty stream — a pouch twice in one drain, its calibration, a
    gap or a restart on the second frame — or pouches whose height sign their inflation
    decides (watched, flipped, restarted), each estimate is the one its frame gets alone,
    byte for byte, and every frame is counted the same."""
    items = faulty_stream(pouches=3, frames=450) if stream == "faulty" else flipping_stream()
    one = Estimator(model)
    alone = []
    for key, data, now in items:
        if key.endswith("/heater"):
            cmd = msgspec.json.decode(data, type=HeaterCommand)
            one.heater.add(cmd.pouch, cmd.t_ns, cmd.level)
        elif isinstance(out := one.process(key, data, now), Estimate):
            alone.append(encode(out))
    rng = np.random.default_rng(0)
    together, counts = _drained(Estimator(model), items, iter(lambda: int(rng.integers(1, 9)), 0))
    assert together == alone
    assert counts == one.intake.counts
    seen = {"faulty": {"filled", "relabelled", "gap", "restart", "duplicate", "inconsistent"},
            "flipping": {"reoriented", "gap", "filled"}}  # fmt: skip
    assert seen[stream] <= set(counts)
