"""Twin variants: each changes the mechanism it says, and records what train and evaluate read."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from rt_estimator.core.geometry import height
from rt_estimator.offline.segments import read_segments
from rt_estimator.offline.simulate import record_variant
from rt_estimator.plant.capture_model import CLEAN
from rt_estimator.plant.schedule import Schedule
from rt_estimator.plant.variants import (
    Variant,
    label_permutation,
    simulate_variant,
)
from rt_estimator.recording.reader import read_messages

T0 = 1_700_000_000_000_000_000
PULSES = Schedule(pairs=((30.0, 12.0),), repeats=3, pause_s=0.0)
HEATER = PULSES.heater(120.0)


def runs(name: str, n: int = 4, capture=CLEAN, heater=HEATER, **kw):
    v = Variant(name=name, **kw)
    return [simulate_variant(v, heater, seed=2, pouch=f"p{k}", capture=capture) for k in range(n)]


def test_a_recording_is_what_the_capture_delivered(tmp_path):
    """Markers and truth of every delivered frame (dropped frames leave gaps in the sequence),
    the heater's commands; the reader restarts at the long gaps. (Every named variant is
    recorded and read in tests/test_defaults.py.)"""
    path = tmp_path / "rough.mcap"
    run = record_variant(path, "rough", ["a"], 75.0, 4, schedules={"a": PULSES}, t0_ns=T0)["a"]
    topics = Counter(t.rsplit("/", 1)[-1] for t, _, _ in read_messages(path))
    assert topics["markers"] == topics["truth"] == run.delivered.sum() < len(run.delivered)
    assert topics["heater"] >= 2
    counts = Counter()
    segs = list(read_segments(path, cut="none", counts=counts))
    seqs = np.concatenate([s.seq for s in segs])
    assert run.delivered[seqs].all() and counts["gap"] == len(segs) - 1 > 0
    true = np.concatenate([s.true_height_mm for s in segs])
    assert np.array_equal(true, run.height_mm[seqs]) and true.min() >= 0 and true.max() > 1


def test_the_same_seed_gives_the_same_run():
    a, b = (simulate_variant("issue-16", HEATER[:3000], seed=5, pouch="x") for _ in range(2))
    assert np.array_equal(a.markers, b.markers, equal_nan=True)
    assert np.array_equal(a.t_ns, b.t_ns) and np.array_equal(a.delivered, b.delivered)
    c = simulate_variant("issue-16", HEATER[:3000], seed=6, pouch="x")
    assert not np.array_equal(a.markers, c.markers, equal_nan=True)


def test_superheat_boils_late_and_at_once():
    """The liquid passes its boiling point and keeps heating until bubbles nucleate; then the
    pouch inflates faster than the twin's ever does, and the liquid cools as it flashes."""
    twin, hot = runs("t", physics="twin"), runs("s", physics="superheat")
    for t, s in zip(twin, hot, strict=True):
        start = lambda r: np.argmax(r.height_mm > 0.3)  # noqa: E731
        assert start(s) > start(t) + 120  # later by more than a second
        rate = lambda r: np.max(np.diff(r.height_mm)) * 120  # noqa: E731  mm/s
        assert rate(s) > 1.5 * rate(t)
        i = start(s)
        assert s.liquid_c[i - 120 : i + 120].max() - s.liquid_c[i + 240] > 0.5


def test_the_film_is_hysteretic_and_returns_to_rest():
    """For one gas volume, the twin's height is one number; the film's lags behind (rising lower
    than falling), and it is flat again when the gas is gone."""

    def spread(r):  # height range at the same gas volume, rising vs falling
        up = np.r_[True, np.diff(r.vapour_ul) > 0]
        v = r.vapour_ul
        grid = np.linspace(np.percentile(v, 40), np.percentile(v, 90), 12)
        gaps = []
        for g in grid:
            near = np.abs(v - g) < 0.01 * v.max()
            if (near & up).any() and (near & ~up).any():
                gaps.append(r.height_mm[near & ~up].mean() - r.height_mm[near & up].mean())
        return np.array(gaps)

    for t, f in zip(runs("t", 2, physics="twin"), runs("f", 2, physics="film"), strict=True):
        assert np.abs(spread(t)).max() < 0.02
        assert spread(f).mean() > 0.1
        assert f.height_mm[-1] < 0.05 and f.height_mm.min() >= 0


def test_rough_capture_is_rough():
    """Heavy tails and spikes, a common-mode drift, bursts of lost frames, correlated jitter."""
    quiet = np.zeros(120 * 300)
    r = simulate_variant(Variant(name="r", capture="rough"), quiet, seed=3, pouch="p")
    t = simulate_variant(Variant(name="r"), quiet, seed=3, pouch="p")

    def errors(run):
        e = run.markers - run.true_markers
        e[~run.delivered] = np.nan
        return e

    er, et = errors(r), errors(t)
    fr, ft = er[np.isfinite(er)], et[np.isfinite(et)]
    assert np.mean(np.abs(fr) > 3.0) > 1e-4 and not np.any(np.abs(ft) > 3.0)  # 15 σ of the twin's
    d = np.nanmedian(er[r.delivered, :, 0], axis=1)  # the whole marker set moves together
    assert np.corrcoef(d[:-120], d[120:])[0, 1] > 0.5  # still correlated a second later
    lost = ~r.delivered
    assert 0.002 < lost.mean() < 0.05 and t.delivered.all()
    edges = np.diff(np.r_[0, lost.astype(int), 0])
    lengths = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
    assert lengths.max() > 12  # some bursts are longer than the estimator's gap

    def jitter(run):
        j = run.t_ns - np.round(np.arange(len(run.t_ns)) * (1e9 / 120))
        return np.corrcoef(j[:-1], j[1:])[0, 1]

    assert jitter(r) > 0.8 and abs(jitter(t)) < 0.1


def test_labels_and_poses():
    flat = simulate_variant(Variant(name="x", pose="z-up"), np.zeros(5), capture=CLEAN)
    for labels in ("mirrored", "rotated", "mirrored-rotated"):
        v = Variant(name="x", pose="z-up", labels=labels)
        m = simulate_variant(v, np.zeros(5), capture=CLEAN).true_markers[0]
        assert np.allclose(m, flat.true_markers[0][label_permutation(labels)])
    for pose, axis, sign in (("z-up", 2, 1), ("y-up", 1, 1), ("upside-down", 2, -1),
                             ("left-handed", 2, -1), ("on-side", 2, 0)):  # fmt: skip
        r = simulate_variant(Variant(name=pose, pose=pose), HEATER[: 120 * 30], capture=CLEAN)
        i = np.argmax(r.height_mm)
        inflation = r.true_markers[i, 2] - r.true_markers[0, 2]
        n = inflation / np.linalg.norm(inflation)
        assert abs(n[axis]) < 0.15 if sign == 0 else n[axis] * sign > 0.99
        # Rotations keep the corners' winding; a left-handed frame reverses it.
        winding = np.sign(height(r.true_markers[i]) - height(r.true_markers[0]))
        assert winding == (-1 if pose == "left-handed" else 1)


def test_bad_names_are_refused():
    with pytest.raises(KeyError):
        simulate_variant("no-such", HEATER[:10])
    with pytest.raises(ValueError, match="labelling"):
        label_permutation("sideways")
    with pytest.raises(ValueError, match="mcap"):
        record_variant("x.npz", "twin", ["a"], 1.0, 0)


def test_a_variant_stepped_frame_by_frame_is_the_same_run():
    """The live twin steps a variant frame by frame (capture, then heat): the numbers are
    simulate_variant's, bit for bit, bursts (frames not delivered) included."""
    from rt_estimator.plant.variants import VariantTwin

    heater = HEATER  # 126 s: the rough capture's bursts come every 30 s or so
    for name in ("issue-16", "rough"):
        whole = simulate_variant(name, heater, seed=3, pouch="q")
        twin = VariantTwin(name, seed=3, pouch="q")
        markers, delivered, height = [], [], []
        for duty in heater:
            markers.append(twin.capture_now().copy())
            delivered.append(twin.delivered)
            height.append(twin.height_mm)
            twin.heat(duty)
        assert np.array_equal(np.array(markers), whole.markers, equal_nan=True), name
        assert np.array_equal(delivered, whole.delivered) and np.array_equal(
            height, whole.height_mm
        )
    assert not whole.delivered.all()  # the rough capture drops frames


def test_a_recording_with_its_heaters_wired_wrong(tmp_path):
    """Commands recorded on their keys as sent; each pouch heated through the wiring."""
    from rt_estimator.plant.wiring import Wiring

    wiring = Wiring(swapped=(("a", "b"),), dead=("c",))
    schedules = {"a": PULSES, "b": Schedule(pairs=((5.0, 5.0),), repeats=1), "c": PULSES}
    runs = record_variant(tmp_path / "w.mcap", "twin", ["a", "b", "c"], 40.0, 1,
                          schedules=schedules, wiring=wiring, t0_ns=T0)  # fmt: skip
    assert runs["a"].heater[: 120 * 5].all() and not runs["a"].heater[120 * 6 :].any()  # b's
    assert runs["b"].heater[: 120 * 30].all()  # a's 30 s pulse
    assert not runs["c"].heater.any() and runs["c"].height_mm.max() == 0.0
    firsts = {}
    for topic, _, raw in read_messages(tmp_path / "w.mcap"):
        if topic.endswith("/heater"):
            firsts.setdefault(topic, raw)
    assert set(firsts) == {"lpm/a/heater", "lpm/b/heater", "lpm/c/heater"}
    with pytest.raises(ValueError, match="names pouch 'z'"):
        record_variant(tmp_path / "x.mcap", "twin", ["a"], 1.0, wiring=Wiring(dead=("z",)))
