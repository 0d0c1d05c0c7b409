"""The pouch twin offline: what makes the actuator hard, the capture model, data sets, files."""

import itertools
import json
import subprocess
import sys

import msgspec
import numpy as np
import pytest

from rt_estimator.bus.messages import CENTRE, CORNERS, HeaterCommand, MarkerFrame, Truth
from rt_estimator.core.geometry import heights, pouch_frame, to_local, volume
from rt_estimator.offline.simulate import record_offline
from rt_estimator.plant.capture_model import CLEAN, CaptureParams, marker_frame
from rt_estimator.plant.dataset import (
    PAPER_DROPPED,
    DatasetInfo,
    make_dataset,
    mislabelled_experiments,
)
from rt_estimator.plant.schedule import Schedule
from rt_estimator.plant.twin import (
    RANGES,
    PouchParams,
    Twin,
    draw_pouch,
    load_runs,
    save_runs,
    simulate_offline,
)

RATE = 120
NOMINAL = PouchParams()


def pulse(on_s: float, off_s: float = 40.0) -> np.ndarray:
    return np.r_[np.ones(round(on_s * RATE)), np.zeros(round(off_s * RATE))]


def clean(heater: np.ndarray, params: PouchParams = NOMINAL):
    return simulate_offline(params, heater, capture=CLEAN)


# ------------------------------------------------------------ behaviour


@pytest.mark.parametrize("on_s", [1, 2, 3])
def test_a_very_short_pulse_gives_no_inflation(on_s):
    r = clean(pulse(on_s))
    assert r.height_mm.max() < 0.01
    assert r.plate_c.max() > NOMINAL.room_c + 5  # the heater did heat


def test_inflation_starts_seconds_after_the_heater():
    r = clean(pulse(30))
    onset_s = np.argmax(r.height_mm > 0.05) / RATE
    assert 5.0 < onset_s < 15.0
    assert r.height_mm[: 3 * RATE].max() == 0.0


def test_long_heating_saturates():
    peak = {s: clean(pulse(s)).height_mm.max() for s in (10, 20, 30, 40)}
    assert peak[20] - peak[10] > 0.5  # mid-length pulses still inflate a lot more …
    assert peak[40] - peak[30] < 0.05 * peak[40]  # … long ones hardly at all
    assert peak[40] < NOMINAL.h_max_mm


def test_deflation_is_not_a_mirror_of_inflation():
    r = clean(pulse(20))
    h, off = r.height_mm, 20 * RATE
    top = int(h.argmax())
    assert top > off  # the hot plate keeps evaporating after the heater goes off
    half = h[top] / 2
    up, down = int(np.argmax(h > half)), top + int(np.argmax(h[top:] < half))
    # At the same height the liquid is much cooler on the way down: a hysteresis loop.
    assert r.liquid_c[up] - r.liquid_c[down] > 3.0
    rise = np.argmax(h > 0.9 * h[top]) - np.argmax(h > 0.1 * h[top])
    fall = np.argmax(h[top:] < 0.1 * h[top]) - np.argmax(h[top:] < 0.9 * h[top])
    assert abs(rise - fall) > 0.2 * max(rise, fall)


def test_the_same_t_on_inflates_differently_after_other_cycles():
    r = simulate_offline(NOMINAL, Schedule(pairs=((15.0, 5.0),)), capture=CLEAN)
    period = 20 * RATE
    peaks = [r.height_mm[i * period : (i + 1) * period].max() for i in range(5)]
    assert all(b > a for a, b in itertools.pairwise(peaks))
    assert peaks[-1] > 1.5 * peaks[0]
    # and a longer rest in between gives yet another answer
    slow = clean(Schedule(pairs=((15.0, 15.0),)).heater(RATE))
    assert slow.height_mm[30 * RATE : 60 * RATE].max() < 0.9 * peaks[1]


def test_after_long_cooling_the_pouch_is_back_at_rest():
    r = clean(pulse(40, off_s=90))
    assert r.height_mm.max() > 2.0
    assert r.height_mm[-1] == 0.0  # the film is slack again: exactly flat
    assert abs(r.plate_c[-1] - NOMINAL.room_c) < 1.0
    rest = clean(np.zeros(10))
    np.testing.assert_allclose(r.true_markers[-1], rest.true_markers[0], atol=1e-12)


def test_heights_stay_within_a_few_mm_for_every_pouch():
    for i in range(12):
        p = draw_pouch(7, f"p{i}")
        r = clean(pulse(45, off_s=15), p)
        assert r.height_mm.min() >= 0.0
        assert 1.0 < r.height_mm.max() < p.h_max_mm <= 3.5


def test_pouches_vary_within_the_stated_ranges():
    pouches = [draw_pouch(0, f"p{i}") for i in range(50)]
    for name, (lo, hi) in RANGES.items():
        values = [getattr(p, name) for p in pouches]
        assert lo <= min(values) < max(values) <= hi, name
    assert draw_pouch(0, "a") == draw_pouch(0, "a") != draw_pouch(1, "a")


def test_deterministic_under_a_seed():
    heater = pulse(12, 8)
    a = simulate_offline(draw_pouch(3, "p"), heater, seed=3, pouch="p")
    b = simulate_offline(draw_pouch(3, "p"), heater, seed=3, pouch="p")
    c = simulate_offline(draw_pouch(3, "p"), heater, seed=4, pouch="p")
    for field in ("markers", "t_ns", "height_mm"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert not np.array_equal(a.markers, c.markers, equal_nan=True)
    np.testing.assert_array_equal(a.height_mm, c.height_mm)  # same pouch, other capture noise


def test_true_height_is_what_the_geometry_measures_on_the_true_markers():
    p = draw_pouch(5, "posed")
    r = clean(pulse(30), p)
    assert abs(np.linalg.det(np.reshape(p.rotation, (3, 3))) - 1) < 1e-9
    np.testing.assert_allclose(heights(r.true_markers, p.rest_mm), r.height_mm, atol=1e-9)
    np.testing.assert_allclose(volume(r.height_mm, p.geometry), r.volume_ul, rtol=1e-12)


def test_centre_rises_and_corners_are_drawn_in_in_the_pouch_frame():
    p = draw_pouch(5, "posed")
    r = clean(pulse(30), p)
    rot, origin = pouch_frame(r.true_markers[0])
    local = to_local(r.true_markers, rot, origin)
    top = int(r.height_mm.argmax())
    lift = local[top, CENTRE, 2] - local[0, CENTRE, 2]
    assert lift == pytest.approx(r.height_mm[top], abs=1e-9)
    corners = list(CORNERS)
    spread = np.linalg.norm(local[:, corners, :2], axis=2).mean(axis=1)
    drawn = spread[0] - spread[top]
    assert 0.1 < drawn < 1.0  # slightly inward: a fraction of a mm
    np.testing.assert_allclose(local[:, corners, 2], 0.0, atol=1e-9)  # corners stay in plane


# ------------------------------------------------------------ capture model


def test_a_clean_capture_is_the_truth_on_the_nominal_clock():
    r = simulate_offline(NOMINAL, pulse(5, 5), capture=CLEAN, t0_ns=1000)
    np.testing.assert_array_equal(r.markers, r.true_markers)
    expected = 1000 + np.round(np.arange(len(r.t_ns)) * 1e9 / RATE).astype(np.int64)
    np.testing.assert_array_equal(r.t_ns, expected)


def test_noise_and_jitter_have_the_stated_size():
    cap = CaptureParams(noise_mm=0.2, jitter_ms=0.25, occlusion_rate_hz=0.0, swap_rate_hz=0.0)
    r = simulate_offline(NOMINAL, np.zeros(6000), capture=cap)
    err = r.markers - r.true_markers
    assert err.std() == pytest.approx(0.2, rel=0.03)
    assert abs(err.mean()) < 0.01
    jitter = r.t_ns - np.round(np.arange(6000) * 1e9 / RATE)
    assert jitter.std() == pytest.approx(0.25e6, rel=0.05)
    assert np.abs(jitter).max() <= 1e9 / RATE / 4  # never reorders frames


def test_occlusions_are_short_gaps_that_become_null():
    cap = CaptureParams(noise_mm=0.0, occlusion_rate_hz=1.0, occlusion_frames=(2, 6),
                        swap_rate_hz=0.0)  # fmt: skip
    r = simulate_offline(NOMINAL, np.zeros(12000), capture=cap)
    gone = np.isnan(r.markers[:, :, 0])
    assert np.array_equal(gone, np.isnan(r.markers).any(axis=2))  # a marker is lost whole
    for m in range(5):
        edges = np.flatnonzero(np.diff(np.r_[0, gone[:, m].astype(int), 0]))
        lengths = edges[1::2] - edges[::2]
        assert len(lengths) > 30 and lengths.min() >= 2 and lengths.max() <= 12  # ≤ 2 merged
    i = int(np.flatnonzero(gone.any(axis=1))[0])
    frame = marker_frame("p", i, 0, r.markers[i])
    assert [m is None for m in frame.markers] == gone[i].tolist()
    assert msgspec.json.decode(msgspec.json.encode(frame), type=MarkerFrame) == frame


def test_label_swaps_exchange_two_corners_for_a_few_frames():
    cap = CaptureParams(noise_mm=0.0, occlusion_rate_hz=0.0, swap_rate_hz=0.5, swap_frames=(3, 8))
    r = simulate_offline(NOMINAL, np.zeros(12000), capture=cap)
    moved = np.any(r.markers != r.true_markers, axis=2)
    assert not moved[:, CENTRE].any()
    swapped = moved.any(axis=1)
    assert moved[swapped].sum(axis=1).tolist() == [2] * int(swapped.sum())
    for i in np.flatnonzero(swapped)[:20]:
        a, b = np.flatnonzero(moved[i])
        np.testing.assert_array_equal(r.markers[i, a], r.true_markers[i, b])
    edges = np.flatnonzero(np.diff(np.r_[0, swapped.astype(int), 0]))
    lengths = edges[1::2] - edges[::2]
    assert len(lengths) > 20 and lengths.min() >= 3 and lengths.max() <= 16


def test_stepping_live_gives_exactly_the_offline_run():
    p, heater = draw_pouch(1, "p"), pulse(3, 2)
    live = Twin(p, CaptureParams(occlusion_rate_hz=0.5, swap_rate_hz=0.5), seed=1, pouch="p")
    frames, hts = [], []
    for d in heater:
        frames.append(live.step(d).copy())
        hts.append(live.height_mm)
    offline = simulate_offline(
        p, heater, capture=CaptureParams(occlusion_rate_hz=0.5, swap_rate_hz=0.5), seed=1,
        pouch="p",
    )  # fmt: skip
    np.testing.assert_array_equal(np.array(frames), offline.markers)
    np.testing.assert_array_equal(np.array(hts), offline.height_mm)
    truth = live.truth("p", 7, 123, 1.0)
    assert isinstance(truth, Truth) and truth.height_mm == hts[-1]


def test_bad_parameters_are_refused_clearly():
    with pytest.raises(ValueError, match="slack"):
        PouchParams(air_ul=50.0, slack_ul=40.0)
    with pytest.raises(ValueError, match="orthonormal"):
        PouchParams(rotation=(2.0, 0, 0, 0, 1, 0, 0, 0, 1))
    with pytest.raises(ValueError, match="noise_mm"):
        CaptureParams(noise_mm=-1)
    with pytest.raises(ValueError, match="heater"):
        simulate_offline(NOMINAL, np.array([0.0, 2.0]))
    with pytest.raises(ValueError, match=r"\.mcap recording or a \.npz"):
        record_offline("run.txt", ["p"], 1.0)


# ------------------------------------------------------------ data set and files


def test_paper_shaped_data_set_small(tmp_path):
    out, hts = tmp_path / "data.npy", tmp_path / "heights.npy"
    info = make_dataset(out, experiments=8, frames=3000, seed=2, pouches=3, truth_path=hts)
    data = np.load(out, allow_pickle=False)
    assert data.shape == (8, 3000, 16) and data.dtype == np.float32
    assert set(np.unique(data[..., 15])) <= {0.0, 1.0}
    assert not np.isnan(data[..., 15]).any()
    side = msgspec.json.decode((tmp_path / "data.json").read_bytes(), type=DatasetInfo)
    assert side == info and side.shape == (8, 3000, 16) and len(side.t_on_s) == 8
    assert len(set(zip(side.t_on_s, side.t_off_s, strict=True))) == 8  # distinct pairs
    assert side.pouch == sorted(side.pouch) and set(side.pouch) == {0, 1, 2}
    for e in range(8):
        t_on, t_off = side.t_on_s[e], side.t_off_s[e]
        assert side.duration_s[e] == 5 * (t_on + t_off) + 7.5
        on_fraction = data[e, :, 15].mean()
        assert on_fraction == pytest.approx(5 * t_on / side.duration_s[e], abs=0.01)
    h = np.load(hts, allow_pickle=False)
    assert h.shape == (8, 3000) and h.min() >= 0 and h.max() < 3.5
    assert side.mislabelled and all(0 <= e < 8 for e in side.mislabelled)
    again = tmp_path / "again.npy"
    make_dataset(again, experiments=8, frames=3000, seed=2, pouches=3)
    np.testing.assert_array_equal(np.load(again, allow_pickle=False), data)


def test_a_paper_sized_data_set_mislabels_exactly_the_experiments_the_paper_drops():
    rng = np.random.default_rng(0)
    assert mislabelled_experiments(416, rng) == list(PAPER_DROPPED)
    other = mislabelled_experiments(100, rng)
    assert len(other) == 4 and other == sorted(set(other)) and max(other) < 100


def test_dataset_command(tmp_path):
    out = tmp_path / "d.npy"
    cmd = [sys.executable, "-m", "rt_estimator", "dataset", "-o", str(out),
           "--experiments", "3", "--frames", "200", "--pouches", "1", "--clean"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    data = np.load(out, allow_pickle=False)
    assert data.shape == (3, 200, 16)
    mislabelled = json.loads((tmp_path / "d.json").read_text())["mislabelled"]
    assert np.isfinite(np.delete(data, mislabelled, axis=0)).all()  # clean: no occlusions


def test_runs_round_trip_through_npz(tmp_path):
    r = simulate_offline(NOMINAL, pulse(2, 1), t0_ns=5)
    save_runs(tmp_path / "r.npz", {"a": r, "b-2": r})
    back = load_runs(tmp_path / "r.npz")
    assert list(back) == ["a", "b-2"]
    np.testing.assert_array_equal(back["b-2"].markers, r.markers)
    np.testing.assert_array_equal(back["a"].t_ns, r.t_ns)


def test_offline_recording_in_the_message_format(tmp_path):
    from rt_estimator.recording.reader import read_messages

    path = tmp_path / "run.mcap"
    t0 = 1_700_000_000_000_000_000
    sched = {"p1": Schedule.parse("3:2", repeats=2, pause_s=1.0)}
    runs = record_offline(path, ["p1", "p2"], 15.0, seed=4, schedules=sched, t0_ns=t0)
    msgs = list(read_messages(path))
    topics = [t for t, _, _ in msgs]
    for p in ("p1", "p2"):
        assert topics.count(f"lpm/{p}/markers") == topics.count(f"lpm/{p}/truth") == 15 * RATE
    log_times = [t for _, _, t in msgs]
    assert log_times == sorted(log_times)
    assert all(m.t_ns == t for _, m, t in msgs)  # log time = capture time
    heat = [m for t, m, _ in msgs if t == "lpm/p1/heater"]
    assert all(isinstance(m, HeaterCommand) for m in heat)
    assert [m.on for m in heat if m.reason == "transition"] == [True, False, True, False]
    assert heat[-1].on is False and heat[-1].reason == "stop"
    assert len([m for m in heat if m.reason == "heartbeat"]) >= 15
    frames = [m for t, m, _ in msgs if t == "lpm/p1/markers"]
    assert [f.seq for f in frames] == list(range(15 * RATE))
    nan3 = (np.nan,) * 3
    got = np.array([[m if m is not None else nan3 for m in f.markers] for f in frames])
    np.testing.assert_array_equal(got, runs["p1"].markers)
    truth = [m for t, m, _ in msgs if t == "lpm/p1/truth"]
    np.testing.assert_array_equal([m.height_mm for m in truth], runs["p1"].height_mm)
    assert [m.heater for m in truth][: 3 * RATE] == [1.0] * (3 * RATE)
    assert [m.heater for m in truth][3 * RATE : 5 * RATE] == [0.0] * (2 * RATE)


def test_simulate_offline_then_plot_commands(tmp_path):
    run = [sys.executable, "-m", "rt_estimator"]
    out, png = tmp_path / "run.mcap", tmp_path / "run.png"
    done = subprocess.run([*run, "simulate", "--offline", "--duration", "20", "--pouch", "g-L",
                           "--schedule", "8:4", "-o", str(out), "--start-ns", "10"],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert done.returncode == 0, done.stderr
    done = subprocess.run([*run, "plot", str(out), "-o", str(png)],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    # The recorder's Foxglove 3D channels too (issue 24), and --no-3d leaves them out.
    from rt_estimator.cli.main import main

    plain = tmp_path / "plain.mcap"
    assert main(["simulate", "--offline", "--duration", "5", "--pouch", "g-L", "-o", str(plain),
                 "--start-ns", "10", "--no-3d"]) == 0  # fmt: skip
    topics = {t: n for t, n in _topics(out).items() if t.startswith("/")}
    assert topics["/foxglove/g-L/scene"] > 0 and topics["/foxglove/tf"] > 0
    assert not any(t.startswith("/") for t in _topics(plain))


def _topics(path) -> dict[str, int]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    counts = s.statistics.channel_message_counts
    return {c.topic: counts.get(c.id, 0) for c in s.channels.values()}


def test_plot_a_twin_run_file(tmp_path):
    from rt_estimator.viz.plots import load_trace, plot_run

    record_offline(tmp_path / "run.npz", ["a", "b"], 12.0, t0_ns=0)
    assert load_trace(tmp_path / "run.npz", "b").pouch == "b"
    png = plot_run(tmp_path / "run.npz", tmp_path / "run.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="no pouch 'zz'"):
        plot_run(tmp_path / "run.npz", tmp_path / "x.png", "zz")
    with pytest.raises(ValueError, match=r"expected a \.mcap"):
        plot_run(tmp_path / "run.txt", tmp_path / "x.png")
