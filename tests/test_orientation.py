"""The height sign follows the inflation and the rest is the coolest state: every labelling,
axis convention and pose, a flat, a weak and a warm pouch, restarts, live and offline; and
nothing signed is published before it is known."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import msgspec
import numpy as np
import pytest

from rt_estimator.bus.messages import (
    Estimate,
    HeaterCommand,
    RigEstimate,
    RigFrame,
    RigPouch,
    decode,
    encode,
)
from rt_estimator.core import orientation as ori
from rt_estimator.core.geometry import calibrate, height, pouch_frame
from rt_estimator.core.model import load_model
from rt_estimator.core.orientation import OrientationOptions, flip
from rt_estimator.estimation.calibration import PouchCalibration, RigCalibration
from rt_estimator.estimation.config import EstimatorConfig
from rt_estimator.estimation.estimator import Estimator
from rt_estimator.estimation.heater import HeaterTrack
from rt_estimator.offline.segments import read_segments
from rt_estimator.offline.simulate import record_variant
from rt_estimator.plant.capture_model import CLEAN, CaptureParams, marker_frame
from rt_estimator.plant.schedule import Schedule
from rt_estimator.plant.variants import (
    LABELS,
    POSES,
    Variant,
    label_permutation,
    simulate_variant,
)
from rt_estimator.recording.reader import read_raw

from .conftest import make_model

T0 = 1_700_000_000_000_000_000
DT = 1_000_000_000 // 120
PULSES = Schedule(pairs=((22.0, 8.0),), repeats=2, pause_s=2.0)
"""Two 22 s pulses: the pouch inflates to 1.5–2.5 mm from about 9 s on, twice (60 s)."""
BUSY = CaptureParams(occlusion_rate_hz=0.3, swap_rate_hz=0.05)
SHIPPED = Path(__file__).resolve().parent.parent / "recordings" / "model.npz"


@pytest.fixture(scope="module")
def tiny():
    return make_model(n_units=16, horizons=(1, 30))


def live(model, run, config=None, pouch="p", *, start=0, calibration=None, heartbeat_s=1.0,
         est=None):  # fmt: skip
    """The frames of a simulated run from ``start`` through the estimator (``est``, or a new
    one), its heater commands first: every transition, and a heartbeat every ``heartbeat_s``
    (an estimator started in the middle of a run first hears a heartbeat)."""
    est = est or Estimator(model, config or EstimatorConfig(), calibration)
    out, on, last = [], None, -1e9
    for i in np.flatnonzero(run.delivered[start:]) + start:
        t = T0 + int(i) * DT
        level = float(run.heater[i])
        if level != on or (i / 120 - last) >= heartbeat_s:
            beat = level == on or (on is None and start > 0)
            est.heater.add(pouch, t - 30_000_000, level, heartbeat=beat)
            on, last = level, i / 120
        e = est.process(f"lpm/{pouch}/markers", encode(marker_frame(pouch, int(i), t,
                                                                    run.markers[i])))  # fmt: skip
        if isinstance(e, Estimate):
            out.append((int(i), e))
    return out


def known(pairs):
    """The estimates that carry a height (the sign and the rest decided)."""
    return [(i, e) for i, e in pairs if e.height_mm is not None]


def check_sign(pairs, run, corr: float = 0.9) -> None:
    """Measured heights positive where the pouch is inflated, and following the truth; none
    published while the sign or the rest is pending."""
    for _, e in pairs:
        unknown = e.flags.orientation_pending or e.flags.rest_pending
        assert (e.height_mm is None) == unknown and (e.volume_ul is None) == unknown
        assert all((p.height_mm is None) == unknown for p in e.predictions)
    pairs = known(pairs)
    seq = np.array([i for i, _ in pairs])
    h = np.array([e.height_mm for _, e in pairs])
    v = np.array([e.volume_ul for _, e in pairs])
    true = run.height_mm[seq]
    up = true > 1.0
    assert up.sum() > 500, "the schedule must inflate the pouch"
    assert np.mean(h[up] > 0) > 0.99 and np.mean(v[up] > 0) > 0.99
    assert np.corrcoef(h, true)[0, 1] >= corr


def variant(labels="paper", pose="random", name=None, **kw) -> Variant:
    return Variant(name=name or f"{labels}-{pose}", labels=labels, pose=pose, **kw)


def run_of(v: Variant, seed: int = 3, capture=BUSY, schedule=PULSES, lead_s: float = 0.0):
    heat = np.concatenate([np.zeros(round(lead_s * 120)), schedule.heater(120.0)])
    return simulate_variant(v, heat, seed=seed, pouch="p", capture=capture)


def decided_at(pairs) -> int | None:
    k = next((j for j, (_, e) in enumerate(pairs) if not e.flags.orientation_pending), None)
    return None if k is None else pairs[k][0]


# --- the pieces --------------------------------------------------------------------------


def test_labellings_are_the_symmetries_of_the_square():
    """Rotated labels keep the winding; mirrored ones reverse it (and only those do)."""
    run = simulate_variant(Variant(name="x", pose="z-up"), np.zeros(10), capture=CLEAN)
    paper = run.true_markers[0]
    for labels in LABELS:
        perm = label_permutation(labels)
        assert sorted(perm) == list(range(5)) and perm[2] == 2
        m = paper[perm]
        sign = np.sign(height(m))
        assert sign == (-1 if "mirrored" in labels else 1) * np.sign(height(paper))


def test_orientation_minus_one_flips_local_z_only():
    m = run_of(variant("mirrored", "y-up"), capture=None).markers[:24]
    plus, minus = calibrate(m), calibrate(m, -1)
    assert np.allclose(minus.rot[:2], plus.rot[:2]) and np.allclose(minus.rot[2], -plus.rot[2])
    assert np.linalg.det(minus.rot) == pytest.approx(-1.0)
    assert minus.rest_height_mm == pytest.approx(-plus.rest_height_mm)
    f = flip(plus)
    for a, b in zip(f, minus, strict=True):
        assert np.allclose(a, b)
    assert np.allclose(pouch_frame(m, -1)[0], minus.rot)
    with pytest.raises(ValueError, match="orientation"):
        pouch_frame(m, 0)


REST = np.zeros((5, 3))
REST[[1, 0, 3, 4], :2] = [(-10, 10), (10, 10), (10, -10), (-10, -10)]


def watch(lifts, heater, *, start_heard=True, seed=0):
    """Step one watch over centre lifts (mm, one per frame) and heater levels; its reports."""
    opts = OrientationOptions(fps=120.0)
    rng = np.random.default_rng(seed)
    st, blk, ring = np.zeros(ori.WATCH), np.zeros(ori.BLOCK_MAX), np.zeros((ori.RING, 2))
    track = HeaterTrack()
    ori.watch_start(st, np.array([0.0, 0.0, 1.0]), REST + rng.normal(0, 0.2, (24, 5, 3)), 0,
                    start_heard, opts)  # fmt: skip
    reports, on = [], None
    for k, (d, level) in enumerate(zip(lifts, heater, strict=True)):
        t = T0 + k * DT
        if start_heard and level != on:
            track.add("p", t - 30_000_000, level)
            on = level
        f = REST + rng.normal(0, 0.2, (5, 3))
        f[2, 2] += d
        states = track.states(["p"], np.array([t]))[:, 0]
        ev = ori.watch_step(f, states[0], states[1], states[2], t * 1e-9, st, blk, ring,
                            opts.vector())  # fmt: skip
        if ev:
            reports.append((k, ev))
    return reports, st


def test_a_heating_from_rest_decides_and_spikes_or_no_heating_never_do():
    n = 120 * 30
    heat = np.zeros(n)
    heat[120 * 10 :] = 1.0  # on after 10 s at rest
    lifts = np.zeros(n)
    lifts[120 * 16 :] = -np.linspace(0.0, 2.0, n - 120 * 16)  # it answers after 6 s, downwards
    spiky = lifts.copy()
    spiky[np.arange(n) % 20 < 3] += 20.0  # 20 mm outliers, 3 frames in every 20
    reports, st = watch(spiky, heat)
    assert len(reports) == 1 and reports[0][1] & ori.DOWN
    k = reports[0][0]
    assert 120 * 16 < k < 120 * 19  # within 3 s of the response beginning
    assert ori.side(st) == -1
    # the same motion without any heating: the heater is heard, so no departure decides
    assert watch(lifts, np.zeros(n))[0] == []
    # without heater commands at all, the departure from rest is the witness
    reports, _ = watch(lifts, np.zeros(n), start_heard=False)
    assert [ev & (ori.DOWN | ori.BY_DEPARTURE) for _, ev in reports] == [
        ori.DOWN | ori.BY_DEPARTURE
    ]


def test_a_heating_that_does_not_start_from_rest_decides_nothing():
    """The heater turns on while the pouch still sinks (the tail of a heating before the
    estimator started), and again after too short a time off: neither starts from rest."""
    n = 120 * 30
    heat = np.zeros(n)
    heat[120 * 2 : 120 * 6] = 1.0  # on at 2 s (the first command, "off", was heard at 0 s)
    heat[120 * 9 :] = 1.0  # on again after only 3 s off
    lifts = -np.minimum(0.1 * np.arange(n) / 120, 1.0)  # sinking from the first frame on
    reports, _ = watch(lifts, heat)
    assert not any(ev & ori.DECIDED for _, ev in reports)


def test_the_heater_track_says_how_long_it_was_off():
    tr = HeaterTrack()
    assert np.isnan(tr.states(["p"], np.array([T0]))).all()
    tr.add("p", T0, 0.0)  # an actuator starts: off
    tr.add("p", T0 + 5 * 10**9, 1.0)
    tr.add("p", T0 + 9 * 10**9, 0.0)
    tr.add("p", T0 + 19 * 10**9, 0.5)
    lvl, phase, quiet = tr.states(["p"] * 4, T0 + np.array([3, 6, 12, 20]) * 10**9)
    assert list(lvl) == [0.0, 1.0, 0.0, 0.5]
    assert phase == pytest.approx([3 - 0.02, 1 - 0.02, 3 - 0.02, 1 - 0.02])
    assert np.isinf(quiet[1]) and quiet[3] == pytest.approx(10.0)  # cold as it was found
    beat = HeaterTrack()
    beat.add("p", T0, 1.0, heartbeat=True)  # first heard in the middle of a heating
    assert np.isnan(beat.states(["p"], np.array([T0 + 10**9]))[2, 0])


# --- every labelling, axis convention and pose, live ------------------------------------

CASES = [(lab, "random") for lab in LABELS] + [
    (lab, pose) for pose in POSES if pose != "random" for lab in ("paper", "mirrored")
]


@pytest.mark.parametrize(("labels", "pose"), CASES)
def test_heights_are_positive_on_inflation(tiny, labels, pose):
    run = run_of(variant(labels, pose))
    pairs = live(tiny, run)
    check_sign(pairs, run)
    first = decided_at(pairs)
    true_01 = int(np.argmax(run.height_mm > 0.1))
    assert first is not None and first - true_01 < 3 * 120  # the first heating decides
    assert not any(e.flags.orientation_pending for i, e in pairs if i >= first)


@pytest.mark.parametrize("name", ["flat", "weak"])
def test_a_flat_or_weak_pouch_is_decided_by_its_first_heating(tiny, name):
    """Coplanar at rest (the rest height says nothing), mirror-labelled, or inflating only
    0.15–0.3 mm: the response to heating decides, during the first heating."""
    run = run_of(Variant(name=name, labels="mirrored", rest_mm=(0.0, 0.0),
                         h_max_mm=(0.15, 0.3) if name == "weak" else None), lead_s=3.0)  # fmt: skip
    pairs = live(tiny, run)
    first = decided_at(pairs)
    assert first is not None and first < 120 * (3 + 22)
    ks = known(pairs)
    h = np.array([e.height_mm for _, e in ks])
    true = run.height_mm[[i for i, _ in ks]]
    second = len(h) // 120 * 120  # 1 s means: a 0.2 mm pouch under 0.2 mm of noise
    means = [a[:second].reshape(-1, 120).mean(axis=1) for a in (h, true)]
    assert np.corrcoef(*means)[0, 1] > 0.9


def test_rough_capture_and_no_inflation_never_decide(tiny):
    """Heavy tails, outlier spikes, drift and dropped bursts on a pouch at rest: still pending,
    with and without heater commands."""
    v = Variant(name="rough-rest", capture="rough", rest_mm=(0.0, 0.0))
    for seed in range(2):
        run = simulate_variant(v, np.zeros(120 * 40), seed=seed, pouch="p")
        assert all(e.flags.orientation_pending and e.height_mm is None
                   for _, e in live(tiny, run))  # fmt: skip
        est = Estimator(tiny, EstimatorConfig())
        for i in np.flatnonzero(run.delivered):
            e = est.process("lpm/p/markers", encode(marker_frame("p", int(i), T0 + int(i) * DT,
                                                                 run.markers[i])))  # fmt: skip
            assert not isinstance(e, Estimate) or e.flags.orientation_pending


def test_rough_capture_mirrored_inflates_positive(tiny):
    run = run_of(Variant(name="rough-mirrored", capture="rough", labels="mirrored"), capture=None)
    check_sign(live(tiny, run), run, corr=0.8)  # 3–20 mm spikes go into the measured height


def test_config_override_wins_over_the_motion(tiny):
    run = run_of(variant("mirrored", "z-up"))
    est = Estimator(tiny, EstimatorConfig(orientation_by_pouch={"p": "+1"}))
    pairs = live(tiny, run, est=est)
    assert not any(e.flags.orientation_pending for _, e in pairs)  # told: nothing to learn
    # the configured sign stands; the heating says it is wrong, and while the pouch sits
    # "below its rest" (inflated, read the wrong way) no height is published
    assert any(kind == "contradicted" for kind, _, _ in est.intake.notices)
    ks = [(i, e) for i, e in known(pairs) if run.height_mm[i] > 0.5]
    assert all(e.height_mm < 0 for _, e in ks)
    with pytest.raises(msgspec.ValidationError):
        msgspec.convert({"orientation": "up"}, EstimatorConfig)


# --- a warm start, a restart, a calibration file -----------------------------------------


def test_a_pouch_that_starts_warm_never_reads_negative_and_gets_its_rest_when_cooled(tiny):
    """Heated for 30 s before the estimator's first frame: its first frames are no rest. Its
    sign unknown, nothing is published until the heating from rest, whose reference becomes
    the rest; its sign known (the config), it is flagged rest_pending (no height) while it
    sinks below its first frames, and calibrated again once cooled. Either way no sustained
    negative height is ever published, and the rest reads zero."""
    v = Variant(name="warm-start", warm_s=30.0)
    heat = np.concatenate([np.zeros(120 * 25), PULSES.heater(120.0), np.zeros(120 * 20)])
    run = simulate_variant(v, heat, seed=3, pouch="p", capture=BUSY)
    assert run.height_mm[0] > 1.0  # it starts inflated
    blind = Estimator(tiny, EstimatorConfig())
    told = Estimator(tiny, EstimatorConfig(orientation_by_pouch={"p": "+1"}))
    for est in (blind, told):
        pairs = live(tiny, run, est=est)
        ks = known(pairs)
        h = np.array([e.height_mm for _, e in ks])
        seq = np.array([i for i, _ in ks])
        # no sustained negative height: a sinking pouch is caught within about a second
        second = np.convolve(h, np.full(120, 1 / 120), mode="valid")
        three = np.convolve(h, np.full(360, 1 / 360), mode="valid")
        assert second.min() > -0.3 and three.min() > -0.15
        late = seq > 120 * 40
        assert np.corrcoef(h[late], run.height_mm[seq[late]])[0, 1] > 0.9
        assert np.abs(np.median(h[late & (run.height_mm[seq] == 0)])) < 0.1  # rest is rest
        assert any(kind == "rest" for kind, _, _ in est.intake.notices)
    assert any(e.flags.rest_pending for _, e in pairs)  # told the sign: it saw it sink


def pouch_file(run, start: int, sign: int) -> RigCalibration:
    """A calibration file made from a run's first frames (what commissioning would write)."""
    rest = np.nanmean(run.markers[start : start + 24], axis=0)
    entry = PouchCalibration(orientation=sign, decided_by="commission", noise_mm=0.22,
                             rest_markers=[tuple(map(float, r)) for r in rest])  # fmt: skip
    return RigCalibration(name="estimator", pouches={"p": entry})


@pytest.mark.parametrize("labels", ["paper", "mirrored"])
def test_a_restart_in_the_middle_of_a_run(tiny, labels):
    """Restarted while the pouch is inflated: with a calibration file every estimate from the
    first frame has the right sign; without one, nothing signed until a heating from rest
    decides (none of it wrong)."""
    v = variant(labels, "z-up")
    schedule = Schedule(pairs=((22.0, 18.0),), repeats=3, pause_s=0.0)  # 18 s off: it rests
    run = run_of(v, schedule=schedule, lead_s=3.0)
    start = 120 * (3 + 18)  # 18 s into the first pulse: inflated
    assert run.height_mm[start] > 1.0
    sign = -1 if labels == "mirrored" else 1
    with_file = live(tiny, run, start=start, calibration=pouch_file(run, 0, sign))
    assert not any(e.flags.orientation_pending or e.flags.rest_pending for _, e in with_file)
    seq = np.array([i for i, _ in with_file])
    h = np.array([e.height_mm for _, e in with_file])
    assert np.corrcoef(h, run.height_mm[seq])[0, 1] > 0.95
    blind = live(tiny, run, start=start)
    assert decided_at(blind) is not None  # by a later heating from rest
    check_sign(blind, run)


def test_a_calibration_that_no_longer_fits_is_learnt_again(tiny):
    run = run_of(variant("mirrored", "z-up"), lead_s=3.0)
    cal = pouch_file(run, 0, -1)
    moved = msgspec.structs.replace(
        cal.pouches["p"],
        rest_markers=[(x + 5.0, y, z) for x, y, z in cal.pouches["p"].rest_markers],
    )
    est = Estimator(tiny, EstimatorConfig(), RigCalibration(name="estimator", pouches={"p": moved}))
    for i in range(120):
        est.process("lpm/p/markers", encode(marker_frame("p", i, T0 + i * DT, run.markers[i])))
    assert est.intake.counts["unfit"] == 1
    assert ("unfit", "p") in [n[:2] for n in est.intake.notices]
    assert est.intake.source("p") == "file"  # the sign is kept: a move does not relabel


def test_a_contradicting_heating_makes_the_sign_pending_again(tiny):
    """A file with the wrong sign (a re-labelled pouch): the first heating from rest moves it
    the other way, its heights are withdrawn, and the next heating from rest decides right."""
    run = run_of(variant("paper", "z-up"), lead_s=9.0,
                 schedule=Schedule(pairs=((22.0, 14.0),), repeats=3, pause_s=0.0))  # fmt: skip
    pairs = live(tiny, run, calibration=pouch_file(run, 0, -1))
    pending = [e.flags.orientation_pending for _, e in pairs]
    assert not pending[0] and any(pending)
    after = [(i, e) for i, e in pairs if i > 120 * 50]
    check_sign(after, run)


def test_heater_wiring_from_the_calibration_file(tiny):
    """The file says pouch p moves with the heater commands on q's key (swapped wiring): p's
    heater input and its sign's evidence come from q's commands."""
    run = run_of(variant("mirrored", "z-up"), lead_s=3.0)
    entry = msgspec.structs.replace(pouch_file(run, 0, -1).pouches["p"], heater="q")
    est = Estimator(tiny, EstimatorConfig(),
                    RigCalibration(name="estimator", pouches={"p": entry}))  # fmt: skip
    assert est.intake.options.heater_of == {"p": "q"}
    on = None
    for i in range(120 * 15):
        t = T0 + i * DT
        if run.heater[i] != on:
            on = float(run.heater[i])
            est.heater.add("q", t - 30_000_000, on)
        frame = encode(marker_frame("p", i, t, run.markers[i]))
        batch = est.intake.judge_one("lpm/p/markers", frame)
        assert batch.heater[0] == run.heater[i]  # q's command is p's heater


# --- rig frames, and a model trained on paper labels -------------------------------------


def test_a_rig_estimate_carries_null_for_pending_pouches(tiny):
    run = run_of(variant("mirrored", "z-up"))
    est = Estimator(tiny, EstimatorConfig())
    est.heater.add("p", T0 - 30_000_000, 1.0)
    seen = []
    for i in range(200):
        rig = RigFrame(
            rig="r",
            seq=i,
            t_ns=T0 + i * DT,
            pouches=[RigPouch(pouch="p", markers=marker_frame("p", i, 0, run.markers[i]).markers)],
        )
        st = est.process_rig("lpm/rig/r/markers", encode(rig))
        seen.append(decode(RigEstimate, encode(est.rig_estimate("r", st, markers=False))))
    last = seen[-1]
    assert last.orientation_pending == [0] and last.height_mm == [None]
    assert last.predicted_volume_ul == [[None, None]]


@pytest.mark.skipif(not SHIPPED.exists(), reason="no shipped model")
def test_a_model_trained_on_paper_labels_serves_a_mirrored_pouch():
    """The local frame (z = inflation, x and y from the labels) is the same for both labellings,
    so the shipped model predicts a mirrored pouch as it does a paper-labelled one; with the
    sign forced to the winding ("+1"), it would see the pouch inside out."""
    model = load_model(SHIPPED)
    paper = run_of(variant("paper", "y-up"), capture=CaptureParams())
    perm = label_permutation("mirrored")  # the very same frames, labelled the other way round
    mirrored = dataclasses.replace(paper, markers=paper.markers[:, perm])
    k = model.horizons.index(30)

    def predicted(run, config=None):
        pairs = [(i, e) for i, e in known(live(model, run, config)) if not e.flags.warming_up]
        seq = np.array([i for i, _ in pairs])
        p = np.array([e.predictions[k].height_mm for _, e in pairs])
        ok = seq + 30 < len(run.height_mm)
        return seq[ok], p[ok]

    (sp, p), (sm, m) = predicted(paper), predicted(mirrored)
    common = np.intersect1d(sp, sm)
    p, m = p[np.isin(sp, common)], m[np.isin(sm, common)]
    true = paper.height_mm[common + 30]
    assert np.corrcoef(p, true)[0, 1] > 0.95 and np.corrcoef(m, true)[0, 1] > 0.95
    # The two differ only where the capture noise sits on other physical markers.
    assert np.sqrt(np.mean(np.square(p - m))) < 0.1 < np.std(true)
    # Forced inside out, an inflated pouch reads below its rest: nothing is published of it.
    sf, _ = predicted(mirrored, EstimatorConfig(orientation="+1"))
    inflated = common[paper.height_mm[common] > 1.0]
    assert len(inflated) > 500 and np.isin(inflated, sf).mean() < 0.05


# --- offline: the reader decides on the same frames as the estimator ---------------------


def test_the_reader_and_the_estimator_agree(tmp_path, tiny):
    path = tmp_path / "m.mcap"
    v = variant("mirrored", "upside-down", rest_mm=(0.0, 0.0))  # the flip happens here
    record_variant(path, v, ["p"], 60.0, 3, schedules={"p": PULSES}, capture=BUSY, t0_ns=T0)
    segs = list(read_segments(path, cut="none"))
    assert len(segs) == 1  # from the decision on (before it, nothing is known)
    offline = {int(q): h for s in segs for q, h in zip(s.seq, s.height_mm, strict=True)}
    est = Estimator(tiny, EstimatorConfig())  # fed the recording's own messages, in order
    online = {}
    for topic, payload, _, _ in read_raw(path, None):
        if topic.endswith("/heater"):
            c = decode(HeaterCommand, payload)
            est.heater.add(c.pouch, c.t_ns, c.level, heartbeat=c.reason == "heartbeat")
        elif topic.endswith("/markers"):
            e = est.process(topic, payload)
            if isinstance(e, Estimate) and e.height_mm is not None:
                online[e.seq] = e.height_mm
    assert sorted(offline) == sorted(online)
    assert np.allclose([offline[q] for q in online], list(online.values()), atol=1e-9)
    true = np.concatenate([s.true_height_mm for s in segs])
    meas = np.concatenate([s.height_mm for s in segs])
    assert np.corrcoef(meas, true)[0, 1] > 0.9 and np.mean(meas[true > 1] > 0) > 0.99
