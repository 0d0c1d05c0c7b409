"""The height sign follows the inflation: every labelling, axis convention and pose, live and
offline."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import msgspec
import numpy as np
import pytest

from rt_estimator.bus.messages import Estimate, encode
from rt_estimator.core.geometry import calibrate, height, pouch_frame
from rt_estimator.core.model import load_model
from rt_estimator.core.orientation import Orientation, OrientationOptions, flip, lift
from rt_estimator.estimation.config import EstimatorConfig
from rt_estimator.estimation.estimator import Estimator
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


def live(model, run, config=None, pouch="p") -> list[Estimate]:
    """Every frame of a simulated run through the estimator, its heater commands first."""
    est = Estimator(model, config or EstimatorConfig())
    out, on = [], None
    for i in np.flatnonzero(run.delivered):
        t = T0 + int(i) * DT
        if run.heater[i] != on:
            on = run.heater[i]
            est.heater.add(pouch, t - 30_000_000, float(on))
        e = est.process(f"lpm/{pouch}/markers", encode(marker_frame(pouch, int(i), t,
                                                                    run.markers[i])))  # fmt: skip
        if isinstance(e, Estimate):
            out.append((int(i), e))
    return out


def check_sign(pairs, run, corr: float = 0.9) -> None:
    """Measured heights positive where the pouch is inflated, and following the truth."""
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


def run_of(v: Variant, seed: int = 3, capture=BUSY, schedule=PULSES):
    return simulate_variant(v, schedule.heater(120.0), seed=seed, pouch="p", capture=capture)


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


def test_the_decision_needs_a_sustained_departure():
    """Spikes shorter than the hold time never decide; the first held inflation does, once."""
    opts = OrientationOptions(fps=120.0)
    rest = np.zeros((5, 3))
    rest[[1, 0, 3, 4], :2] = [(-10, 10), (10, 10), (10, -10), (-10, -10)]
    rest[2, 2] = 0.0  # no rest height: the prior is the winding
    rng = np.random.default_rng(0)
    o = Orientation("auto", opts)
    frames = rest + rng.normal(0, 0.2, (24, 5, 3))
    assert o.settle(frames) == 1 and o.source == "winding" and o.pending
    down = rest.copy()
    for k in range(200):  # a 20 mm spike of the centre, 3 frames in every 20
        f = rest + rng.normal(0, 0.2, (5, 3))
        if k % 20 < 3:
            f[2, 2] -= 20.0
        assert not o.update(f)
    assert o.pending
    down[2, 2] -= 2.0  # the centre moves against the winding, and stays: the winding is wrong
    flips = [o.update(down + rng.normal(0, 0.2, (5, 3))) for _ in range(100)]
    assert flips.count(True) == 1 and flips.index(True) == opts.hold_frames - 1
    assert o.sign == -1 and o.source == "motion" and not o.pending
    # recalibrated (the pouch was moved): the labelling has not changed
    assert o.settle(rest[None]) == -1
    assert lift(down, np.array([0.0, 0.0, 1.0])) == pytest.approx(-2.0)


def test_overrides_fix_the_sign():
    for mode, sign in (("+1", 1), ("-1", -1)):
        o = Orientation(mode)
        assert o.sign == sign and o.decided and o.settle(np.zeros((1, 5, 3))) == sign
    with pytest.raises(ValueError, match="orientation"):
        Orientation("up")


# --- every labelling, axis convention and pose, live ------------------------------------

CASES = [(lab, "random") for lab in LABELS] + [
    (lab, pose) for pose in POSES if pose != "random" for lab in ("paper", "mirrored")
]


@pytest.mark.parametrize(("labels", "pose"), CASES)
def test_heights_are_positive_on_inflation(tiny, labels, pose):
    run = run_of(variant(labels, pose))
    pairs = live(tiny, run)
    check_sign(pairs, run)
    later = [e for i, e in pairs if i > 30 * 120]  # both pulses have inflated it by then
    assert later and not any(e.flags.orientation_pending for e in later)


@pytest.mark.parametrize("labels", ["paper", "mirrored"])
def test_without_a_rest_height_the_first_inflation_decides(tiny, labels):
    """Corner markers level with the centre (on a finger's tape): no prior, the winding first;
    a mirrored pouch is flipped once, on its first inflation, and restarts."""
    v = variant(labels, "on-side", rest_mm=(0.0, 0.0))
    run = run_of(v)
    est_pairs = live(tiny, run)
    pending = [e.flags.orientation_pending for _, e in est_pairs]
    first = pending.index(False)
    assert all(pending[:first]) and not any(pending[first:])
    assert 8 * 120 < est_pairs[first][0] < 22 * 120  # during the first pulse
    after = [(i, e) for i, e in est_pairs[first:]]
    check_sign(after, run)
    assert est_pairs[first][1].flags.warming_up == (labels == "mirrored")


def test_rough_capture_and_no_inflation_never_decide(tiny):
    """Heavy tails, outlier spikes, drift and dropped bursts on a pouch at rest: still pending."""
    v = Variant(name="rough-rest", capture="rough", rest_mm=(0.0, 0.0))
    for seed in range(3):
        run = simulate_variant(v, np.zeros(120 * 40), seed=seed, pouch="p")
        pairs = live(tiny, run)
        assert all(e.flags.orientation_pending for _, e in pairs)


def test_rough_capture_mirrored_inflates_positive(tiny):
    run = run_of(Variant(name="rough-mirrored", capture="rough", labels="mirrored"), capture=None)
    check_sign(live(tiny, run), run, corr=0.8)  # 3–20 mm spikes go into the measured height


def test_config_override_wins_over_the_motion(tiny):
    run = run_of(variant("mirrored", "z-up"))
    cfg = EstimatorConfig(orientation_by_pouch={"p": "+1"})
    h = np.array([e.height_mm for _, e in live(tiny, run, cfg)])
    assert np.mean(h[run.height_mm[-len(h) :] > 1.0] < 0) > 0.99  # told it is paper-labelled
    with pytest.raises(msgspec.ValidationError):
        msgspec.convert({"orientation": "up"}, EstimatorConfig)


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
        pairs = [(i, e) for i, e in live(model, run, config) if not e.flags.warming_up]
        seq = np.array([i for i, _ in pairs])
        p = np.array([e.predictions[k].height_mm for _, e in pairs])
        ok = seq + 30 < len(run.height_mm)
        return p[ok], run.height_mm[seq[ok] + 30]

    (p, true), (m, _) = predicted(paper), predicted(mirrored)
    assert np.corrcoef(p, true)[0, 1] > 0.95 and np.corrcoef(m, true)[0, 1] > 0.95
    # The two differ only where the capture noise sits on other physical markers.
    assert np.sqrt(np.mean(np.square(p - m))) < 0.1 < np.std(true)
    forced, _ = predicted(mirrored, EstimatorConfig(orientation="+1"))
    # Inside out, the model's inputs are outside anything it was trained on: its predictions
    # stop following the pouch (how far depends on the reservoir), far from the learnt sign's.
    err = lambda a: np.sqrt(np.mean(np.square(a - true)))  # noqa: E731
    assert np.corrcoef(forced, true)[0, 1] < 0.9 and err(forced) > 3 * err(m)


# --- offline: the reader decides on the same frames as the estimator ---------------------


def test_the_reader_and_the_estimator_agree(tmp_path, tiny):
    path = tmp_path / "m.mcap"
    v = variant("mirrored", "upside-down", rest_mm=(0.0, 0.0))  # the flip happens here
    runs = record_variant(path, v, ["p"], 60.0, 3, schedules={"p": PULSES}, capture=BUSY,
                          t0_ns=T0)  # fmt: skip
    segs = list(read_segments(path, cut="none"))
    assert len(segs) == 2  # cut where the first inflation flipped the sign
    offline = {int(q): h for s in segs for q, h in zip(s.seq, s.height_mm, strict=True)}
    online = {i: e.height_mm for i, e in live(tiny, runs["p"])}
    common = sorted(set(offline) & set(online))
    assert len(common) > 0.95 * len(online)
    assert np.allclose([offline[q] for q in common], [online[q] for q in common], atol=1e-9)
    true = np.concatenate([s.true_height_mm for s in segs])
    meas = np.concatenate([s.height_mm for s in segs])
    assert np.corrcoef(meas, true)[0, 1] > 0.9 and np.mean(meas[true > 1] > 0) > 0.99
