"""Training: recordings read as the daemon reads them, the split, the ridge fit, the command."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from rt_estimator.bus.messages import HeaterCommand, encode
from rt_estimator.cli.main import main
from rt_estimator.core.geometry import heights, to_global
from rt_estimator.core.lowrank import RANK_TOLERANCE
from rt_estimator.core.model import load_model
from rt_estimator.core.readout import RidgeAccumulator
from rt_estimator.core.reservoir import ReservoirSpec
from rt_estimator.estimation.config import EstimatorConfig
from rt_estimator.estimation.heater import HEATER_LAG_NS
from rt_estimator.offline import segments
from rt_estimator.offline.segments import Segment, read_segments
from rt_estimator.offline.simulate import record_offline
from rt_estimator.offline.training import Candidate, Split, TooFewSegments, train
from rt_estimator.plant.capture_model import CaptureParams, marker_frame
from rt_estimator.plant.dataset import make_dataset
from rt_estimator.plant.schedule import Schedule
from rt_estimator.plant.twin import draw_pouch, simulate_offline
from rt_estimator.recording.reader import read_messages
from rt_estimator.recording.writer import RecordingWriter

T0 = 1_700_000_000_000_000_000
CYCLES = Schedule(pairs=((14, 4), (18, 5), (9, 3), (16, 4)), repeats=1, pause_s=2.0)
"""Four short heater cycles (≈ 80 s): segments to split."""
BUSY = CaptureParams(occlusion_rate_hz=0.3, swap_rate_hz=0.05)
"""A capture that occludes and swaps often, so the repairs are exercised."""
TOLD = EstimatorConfig(orientation="+1")
"""The height sign stated (the twin's winding is the paper's): heights from calibration on."""


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "twin.mcap"
    runs = record_offline(path, ["a", "b"], 90.0, seed=7, capture=BUSY, t0_ns=T0,
                          schedules={"a": CYCLES, "b": CYCLES})  # fmt: skip
    return path, runs


def decided_at(path) -> dict[str, int]:
    """Each pouch's first frame with a height: where its sign was decided (the daemon's
    reservoir restarts there, and publishes no height before)."""
    return {s.pouch: int(s.seq[0]) for s in read_segments(path, cut="none", truth=False)}


def test_segments_are_what_the_daemon_sees(recording):
    path, runs = recording
    counts = Counter()
    segs = list(read_segments(path, counts=counts))
    start = decided_at(path)
    cmds = {"a": [], "b": []}
    for _, msg, _ in read_messages(path, "lpm/*/heater"):
        cmds[msg.pouch].append(msg)
    for pouch in ("a", "b"):
        mine = [s for s in segs if s.pouch == pouch]
        # Cut at every heater cycle (then the OFF that ends the schedule), nowhere else.
        assert [s.cycle for s in mine] == [0, 1, 2, 3, None]
        assert all(s.repeat is None for s in mine)  # repeats are cut only by heating
        assert [s.index for s in mine] == list(range(5))
        seq = np.concatenate([s.seq for s in mine])
        # From the decision of the sign on (the first heating from cold, t = 0): once the
        # pouch has truly risen, soon after, and every frame from there.
        rise = runs[pouch].height_mm[start[pouch]] - runs[pouch].height_mm[23]
        assert 0.1 < rise < 1.0
        assert np.array_equal(seq, np.arange(start[pouch], len(runs[pouch].t_ns)))
        for s in mine:
            c = cmds[pouch]
            # The command in force HEATER_LAG_NS before each frame (0 before the first).
            i = np.searchsorted([m.t_ns for m in c], s.t_ns - HEATER_LAG_NS, "right")
            want = np.array([0.0, *(m.level for m in c)])[i]
            assert np.array_equal(s.heater, want)
            assert np.all(np.isfinite(s.local))  # occlusions filled
            true = runs[pouch].height_mm[s.seq]
            assert np.array_equal(s.true_height_mm, true)
            # Measured and true markers in the same local frame differ by the capture noise
            # (but where the intake locks into a wrong labelling: a swap that starts while one
            # of its markers is occluded is not undone, reported to the lead).
            off = np.abs(s.local - s.true_local).max(axis=(1, 2))
            assert np.mean(off < 1.5) > 0.9
            assert abs(np.mean((s.height_mm - true)[off < 1.5])) < 0.1
    assert counts["filled"] > 50 and counts["relabelled"] > 0
    # Without cycle cuts: one segment per pouch, as the daemon's reservoir runs.
    whole = list(read_segments(path, cut="none"))
    assert sorted((s.pouch, len(s)) for s in whole) == [(p, len(runs[p].t_ns) - start[p])
                                                        for p in "ab"]  # fmt: skip
    # With the sign stated, nothing waits for it: every frame from calibration on.
    told = list(read_segments(path, cut="none", config=TOLD))
    assert sorted((s.pouch, len(s)) for s in told) == [(p, len(runs[p].t_ns) - 23) for p in "ab"]
    for s in told:
        assert abs(np.nanmean(s.height_mm - s.true_height_mm)) < 0.2


def test_a_repeated_cycle_is_cut_at_every_heating_only_when_asked(tmp_path):
    # One pair heated three times: one segment by cycle (the repeats run on, as live), three
    # by heating (what a short recording, like the shipped sample, falls back to). The sign
    # is stated: else it is decided by the first heating's response, late in the third.
    path = tmp_path / "repeats.mcap"
    again = Schedule(pairs=((6, 3),), repeats=3, pause_s=2.0)
    record_offline(path, ["a"], 30.0, seed=3, t0_ns=T0, schedules={"a": again})
    cycles = read_segments(path, config=TOLD)
    assert [(s.cycle, s.repeat) for s in cycles] == [(0, None), (None, None)]
    segs = list(read_segments(path, cut="heating", config=TOLD))
    assert [(s.cycle, s.repeat) for s in segs] == [(0, 0), (0, 1), (0, 2), (None, None)]
    assert segs[0].seq[0] == 23
    for s in segs[1:3]:  # each starts where its heating's command is in force
        assert s.heater[0] == 1.0
    with pytest.raises(ValueError, match="cut must be one of"):
        next(read_segments(path, cut="hour"))


def test_train_falls_back_to_heatings_when_cycles_are_too_few(tmp_path, capsys):
    # 150 s of one cycle heated five times, two pouches: two segments by cycle (no
    # validation segment), ten by heating. The test segments are cut the same way.
    path = tmp_path / "short.mcap"
    five = Schedule(pairs=((20, 8),), repeats=5, pause_s=2.0)
    record_offline(path, ["a", "b"], 150.0, seed=4, t0_ns=T0, schedules={"a": five, "b": five})
    with pytest.raises(TooFewSegments):
        train([path], [Candidate(ReservoirSpec(n_units=20))], progress=False)
    out = tmp_path / "m.npz"
    assert main(["train", str(path), "-o", str(out), "--units", "20", "--horizons", "1,12",
                 "-q"]) == 0  # fmt: skip
    assert "cutting segments at every heating instead" in capsys.readouterr().err
    prov = load_model(out).provenance
    assert prov["split"]["by"] == "heating"
    roles = Counter(s["role"] for s in prov["segments"])
    assert roles["val"] and roles["test"] and roles["train"]


def write_frames(path, pouch, markers, seqs, t0=T0):
    with RecordingWriter(path) as w:
        w.write(f"lpm/{pouch}/heater", encode(HeaterCommand(pouch=pouch, seq=0, t_ns=t0, on=True,
                                                            cycle=0)), t0)  # fmt: skip
        for m, q in zip(markers, seqs, strict=True):
            t = t0 + int(q * 1e9 / 120)
            w.write(f"lpm/{pouch}/markers", encode(marker_frame(pouch, int(q), t, m)), t)


def test_a_gap_ends_a_segment_and_a_moved_pouch_is_calibrated_again(tmp_path):
    run = simulate_offline(draw_pouch(3, "g"), np.zeros(400), capture=CaptureParams(), seed=3)
    m = run.markers.copy()
    np.nan_to_num(m, copy=False, nan=0.0)
    m[np.isnan(run.markers)] = np.nan
    seqs = np.r_[0:150, 170:400]  # 20 frames missing: more than gap_frames = 12
    path = tmp_path / "gap.mcap"
    write_frames(path, "g", run.true_markers[seqs], seqs)
    # The heater is on but the pouch never inflates (it was simulated unheated): its sign
    # is stated, so its frames have heights.
    assert list(read_segments(path)) == []
    segs = list(read_segments(path, config=TOLD))
    assert [(s.seq[0], len(s)) for s in segs] == [(23, 127), (170, 230)]
    assert np.array_equal(segs[0].calibration.origin, segs[1].calibration.origin)
    moved = run.true_markers[seqs].copy()
    moved[150:] += 8.0  # after the gap, someone moved the pouch by 8 mm
    write_frames(path := tmp_path / "moved.mcap", "g", moved, seqs)
    segs = list(read_segments(path, config=TOLD))
    assert [(s.seq[0], len(s)) for s in segs] == [(23, 127), (193, 207)]
    np.testing.assert_allclose(segs[1].calibration.origin - segs[0].calibration.origin, 8.0)
    assert all(s.heater.min() == 1.0 for s in segs)


def fake_segment(index: int, pouch="p", source="x.mcap") -> Segment:
    return Segment(source, pouch, index, None, None, None, np.arange(1), np.arange(1), None, None,
                   None)  # fmt: skip


def test_the_split_deals_each_block_of_ten_by_the_seed():
    split = Split(seed=3, test=0.2, val=0.1)
    roles = [split.role(fake_segment(i)) for i in range(40)]
    for b in range(4):
        assert Counter(roles[10 * b : 10 * b + 10]) == {"train": 7, "test": 2, "val": 1}
    assert roles == [split.role(fake_segment(i)) for i in range(40)]  # every pass agrees
    assert roles != [Split(seed=4).role(fake_segment(i)) for i in range(40)]
    assert roles != [split.role(fake_segment(i, pouch="q")) for i in range(40)]
    for bad in ({"val": 0.0}, {"test": 0.5, "val": 0.5}, {"test": -0.1}):
        with pytest.raises(ValueError):
            Split(**bad)


def test_validation_errors_come_from_the_sums_alone():
    rng = np.random.default_rng(0)
    f, y = rng.normal(3, 1, (500, 7)), rng.normal(-2, 2, (500, 3))
    acc = RidgeAccumulator(7, 3)
    for a in range(0, 500, 170):
        acc.add(f[a : a + 170], y[a : a + 170])
    w = rng.normal(size=(8, 3))
    sse = np.sum(np.square(y - (f @ w[:-1] + w[-1])), axis=0)
    np.testing.assert_allclose(acc.errors(w), sse, rtol=1e-10)
    np.testing.assert_allclose(acc.target_var, np.var(y, axis=0), rtol=1e-10)


def test_train_keeps_the_best_candidate_and_each_outputs_best_beta(recording):
    path, runs = recording
    start = decided_at(path)
    cands = [Candidate(ReservoirSpec(n_units=40), scale_mm=s) for s in (1.0, 30.0)]
    betas = (0.0, 1e-4, 1.0, 1e4)
    # Whole pouches as roles: pouch a trains, b validates (and nothing is tested here).
    result = train([path], cands, horizons=(1, 30), betas=betas, progress=False,
                   role=lambda s: "train" if s.pouch == "a" else "val")  # fmt: skip
    scores = [r["score"] for r in result.search]
    model = result.model
    assert model.encoding.scale[0] == cands[int(np.argmin(scores))].scale_mm
    assert set(model.provenance["beta_per_output"]) <= set(betas)
    # Every frame with a height, from each pouch's decision on.
    assert model.provenance["frames"] == {"train": len(runs["a"].t_ns) - start["a"],
                                          "val": len(runs["b"].t_ns) - start["b"]}  # fmt: skip
    assert len(result.segments) == 10 and model.w_out.shape == (41, 30)


def test_a_reduced_rank_readout_is_scored_as_served(recording):
    path, _ = recording
    cands = [Candidate(ReservoirSpec(n_units=40), scale_mm=30.0)]
    kw = {"horizons": (1, 30), "progress": False,
          "role": lambda s: "train" if s.pouch == "a" else "val"}  # fmt: skip
    full = train([path], cands, **kw).search[0]["val_nrmse_centre_z"]
    two = train([path], cands, rank=2, **kw)
    row = two.search[0]
    assert two.model.readout_rank == row["readout_rank"] == 2
    assert row["val_nrmse_full_rank"] == full and row["val_nrmse_centre_z"] != full
    assert np.linalg.matrix_rank(two.model.w_out[:-1]) == 2
    auto = train([path], cands, rank="auto", **kw)
    got = np.array(auto.search[0]["val_nrmse_centre_z"])
    assert auto.model.readout_rank == auto.search[0]["readout_rank"]
    assert np.all(got <= (1 + RANK_TOLERANCE) * np.array(full))


def test_train_command_writes_provenance_and_held_out_metrics(recording, tmp_path, capsys):
    path, runs = recording
    with_height = sum(len(runs[p].t_ns) - q for p, q in decided_at(path).items())
    out = tmp_path / "m.npz"
    args = ["train", str(path), "-o", str(out), "--units", "30", "--horizons", "1,12", "-q",
            "--test-fraction", "0.2", "--val-fraction", "0.2", "--split-seed", "2"]  # fmt: skip
    assert main(args) == 0
    model = load_model(out)
    prov = model.provenance
    assert prov["recordings"] == [str(path)] and prov["date"]
    assert prov["split"]["seed"] == 2 and sum(prov["frames"].values()) == with_height
    assert {s["role"] for s in prov["segments"]} == {"train", "val", "test"}
    test = model.metrics["test"]
    held = sum(s["frames"] for s in prov["segments"] if s["role"] == "test")
    assert test["frames"] == held and [h["frames"] for h in test["horizons"]] == [1, 12]
    assert "persistence" in test["horizons"][0]["scores"]["measured"]
    assert not test["per_segment"]  # the plots' rows stay out of the file (a row per heating)
    assert out.stat().st_size < 1.5 * (model.w_in.nbytes + model.w_out.nbytes) + 200_000
    text = capsys.readouterr().out
    assert "centre-height NRMSE vs truth" in text and model.model_id in text
    # --units alone runs the built-in search; --rank auto (the default) applies to it too.
    scored = [r for r in prov["search"] if "score" in r]
    assert len(scored) > 1 and all("readout_rank" in r for r in scored)
    assert model.readout_rank == min(scored, key=lambda r: r["score"])["readout_rank"]


def test_training_refuses_data_without_validation_segments(recording, tmp_path):
    path, _ = recording
    with pytest.raises(ValueError, match="no val frames"):
        train([path], [Candidate(ReservoirSpec(n_units=10))], progress=False,
              role=lambda s: "train")  # fmt: skip


def test_a_paper_shaped_data_set_is_one_segment_per_experiment(tmp_path):
    path = tmp_path / "data.npy"
    info = make_dataset(path, experiments=6, frames=500, pouches=2, seed=1,
                        truth_path=tmp_path / "truth.npy")  # fmt: skip
    segs = list(read_segments(path))
    data = np.load(path, allow_pickle=False)
    kept = [e for e in range(6) if e not in info.mislabelled]
    assert [s.index for s in segs] == kept and info.mislabelled
    for s in segs:
        assert len(s) == 500 - 23 and np.all(np.isfinite(s.local))
        assert np.array_equal(s.heater, data[s.index, 23:, 15])
        truth = np.load(tmp_path / "truth.npy", allow_pickle=False)
        assert np.array_equal(s.true_height_mm, truth[s.index, 23:])
        raw = data[s.index, 23:, :15].reshape(-1, 5, 3)
        cal = s.calibration
        as_is = np.all(np.abs(to_global(s.local, cal.rot, cal.origin) - raw) < 1e-4, axis=(1, 2))
        assert 0.9 < as_is.mean() < 1  # occlusions filled, swaps undone: the rest as recorded
        np.testing.assert_allclose(s.height_mm[as_is], heights(raw[as_is]) - cal.rest_height_mm,
                                   atol=1e-4)  # fmt: skip


def test_truth_is_optional_and_long_segments_are_cut(tmp_path, monkeypatch):
    path = tmp_path / "no_truth.mcap"
    record_offline(path, ["c"], 30.0, seed=2, t0_ns=T0, truth=False,
                   schedules={"c": CYCLES})  # fmt: skip
    segs = list(read_segments(path))
    assert segs and all(s.true_local is None and s.true_height_mm is None for s in segs)
    monkeypatch.setattr(segments, "MAX_SEGMENT_S", 4.0)
    cut = list(read_segments(path))
    assert max(len(s) for s in cut) == 480 and sum(map(len, cut)) == sum(map(len, segs))


def test_a_reading_error_stops_training_and_its_reader(recording, tmp_path):
    # The recordings are read in a thread ahead of the fits: an error there (the second
    # file is not MCAP) is raised by train itself, after the first file's segments.
    import threading

    path, _ = recording
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not a recording" * 100)
    seen = []
    with pytest.raises(ValueError, match="not an MCAP file"):
        train([path, bad], [Candidate(ReservoirSpec(n_units=10))], progress=False,
              observe=lambda s, r: seen.append(s.name))  # fmt: skip
    assert seen == [s.name for s in read_segments(path)]
    assert not [t for t in threading.enumerate() if t.name == "read-ahead"]


def persistence_role(s) -> str:
    """Pouch a trains on its last, unheated stretch only; pouch b validates on two cycles."""
    if s.pouch == "a":
        return "train" if s.cycle is None else "test"
    return "val" if s.cycle in (0, 1) else "test"


def test_persistence_is_scored_on_the_candidates_validation_rows(recording):
    path, _ = recording
    cand = Candidate(ReservoirSpec(n_units=30), scale_mm=30.0)
    horizons, washout = (1, 30), 100
    result = train([path], [cand], horizons=horizons, washout=washout, progress=False,
                   role=persistence_role)  # fmt: skip
    val = [s for s in read_segments(path) if persistence_role(s) == "val"]
    # The rows the candidates are scored on: their accumulator, built here independently.
    from rt_estimator.core.readout import accumulate
    from rt_estimator.core.reservoir import Reservoir, input_weights
    from rt_estimator.offline.segments import encode_segment

    enc = cand.encoding()
    res = Reservoir(cand.spec, input_weights(cand.spec, enc.n_inputs))
    acc = accumulate(res, [encode_segment(s, enc) for s in val], horizons, washout=washout,
                     progress=False)  # fmt: skip
    assert result.model.provenance["rows"]["val"] == acc.n_rows
    centre_z = [15 * k + 3 * 2 + 2 for k in range(len(horizons))]
    info = result.model.provenance["search_info"]
    np.testing.assert_allclose(np.square(info["val_target_std_mm"]),
                               acc.target_var[centre_z] * 30.0**2, rtol=1e-9)  # fmt: skip
    # Persistence by hand: z(t + H) − z(t) of the centre's local z, over those rows.
    for k, h in enumerate(horizons):
        err, ys = [], []
        for s in val:
            z = s.local[:, 2, 2]
            stop = len(z) - max(horizons)
            err.append(z[washout + h : stop + h] - z[washout:stop])
            ys.append(z[washout + h : stop + h])
        want = np.sqrt(np.mean(np.square(np.concatenate(err)))) / np.std(np.concatenate(ys))
        assert result.persistence[k] == pytest.approx(want, rel=1e-9)
    # Trained on a pouch at rest, judged on one that heats: worse than holding the last frame,
    # and it says so, in the result and in the model's provenance.
    assert result.search[0]["score"] > np.mean(result.persistence)
    assert any("worse than persistence" in w for w in result.warnings)
    assert any("no training frame has the heater on" in w for w in result.warnings)
    assert result.model.provenance["warnings"] == result.warnings


def test_train_says_the_recording_is_short_and_how_much_to_record(recording, tmp_path, capsys):
    path, _ = recording
    out = tmp_path / "m.npz"
    assert main(["train", str(path), "-o", str(out), "--units", "20", "--variant", "esn",
                 "--horizons", "1,12", "--val-fraction", "0.2", "-q"]) == 0  # fmt: skip
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    # Per pouch: 4 heater cycles, 4 heatings of up to 18 s; the table of candidates beside
    # persistence on the same frames; the warning with what to record, and why.
    assert "data: 2 pouches" in lines[0] and "8 heater cycles, 8 heatings" in lines[0]
    for pouch in ("a", "b"):
        row = next(x.split() for x in lines if x.split()[:1] == [pouch])
        assert row[2:4] == ["4", "4"] and row[4].endswith("–18")  # the first cut at its decision
    assert any("persistence" in x and "validation" in x for x in lines)
    assert any(x.startswith("chosen: esn N=20") for x in lines)
    warning = next(x for x in captured.err.splitlines() if x.startswith("warning: short"))
    assert "8 heater cycles in all (a 4, b 4)" in warning and "record about" in warning
    assert "20 cycles per pouch" in warning and "t_on" in warning
    model = load_model(out)
    assert model.provenance["warnings"][0] == warning.removeprefix("warning: ")
    assert model.provenance["data"]["a"]["cycles"] == 4
    n = len(model.provenance["warnings"])
    assert f"{n} warning{'s' * (n > 1)} (above, and in its provenance)" in lines[-1]
    # evaluate repeats what the model file says about itself.
    assert main(["evaluate", str(out), str(path), "-q"]) == 0
    assert "was trained with a warning: short recording" in capsys.readouterr().err


def test_enough_data_gives_no_warning():
    from rt_estimator.offline.sufficiency import DataSummary, warnings

    data = DataSummary(fps=10.0)
    heater = np.r_[np.zeros(20), np.ones(50), np.zeros(20)]
    for pouch in ("a", "b"):
        for cycle in range(20):
            seg = fake_segment(cycle, pouch)
            seg.cycle, seg.heater = cycle, heater
            seg.seq = np.arange(len(heater))
            data.add(seg, "val" if cycle == 3 else "train")
    assert data.cycles() == {"a": 20, "b": 20}
    assert data.to_dict()["a"]["heating_s"] == [5.0, 5.0]
    assert warnings(data, np.array([0.2, 0.3]), np.array([0.3, 0.4]), (0.1, 1.0), False) == []
    said = warnings(data, np.array([0.2, 0.5]), np.array([0.3, 0.4]), (0.1, 1.0), False)
    assert said == ["the chosen model is worse than persistence on validation at 1 s"]


def test_choose_breaks_near_ties_by_serving_cost():
    from rt_estimator.offline.training import choose

    # The shipped case: the ESN 0.6 % ahead on validation, the hybrid ~3× cheaper.
    scores, costs = [0.1731, 0.1742, 0.1600 * 1.2], [16.6, 5.7, 1.0]
    pick, why = choose(scores, costs)
    assert pick == 1 and why["by"] == "serving cost" and why["tied"] == 2
    assert why["behind_best"] == pytest.approx(0.1742 / 0.1731 - 1)
    assert choose(scores, costs, tolerance=0.0)[0] == 0  # by validation alone
    assert choose([0.1731, 0.1742], [5.7, 5.5])[0] == 0  # 4 % cheaper is no reason
    assert choose([0.2, 0.2], [3.0, 3.0])[0] == 0  # a full tie: the earlier one


def test_train_chooses_by_cost_within_the_tolerance_and_records_both(recording):
    path, _ = recording
    cands = [
        Candidate(ReservoirSpec(variant="esn", n_units=40)),
        Candidate(ReservoirSpec(variant="leaky-physres", n_units=40), scale_mm=30.0),
    ]
    kw = {"horizons": (1, 30), "progress": False,
          "role": lambda s: "train" if s.pouch == "a" else "val"}  # fmt: skip
    wide = train([path], cands, tolerance=0.9, **kw)
    rows = wide.search
    assert all(r["cost_model_us"] > 0 and r["cost_measured_us"] > 0 for r in rows)
    assert rows[0]["cost_model_us"] > 1.1 * rows[1]["cost_model_us"]  # the ESN's gathers
    assert wide.model.spec.variant == "leaky-physres" and rows[1]["chosen"]
    info = wide.model.provenance["search_info"]
    assert info["tolerance"] == 0.9 and info["chosen"]["tied"] == 2
    best = min(range(2), key=lambda i: rows[i]["score"])
    # The choice is by the modelled cost: the same model on every run, whatever the load.
    assert train([path], cands, tolerance=0.9, **kw).model.model_id == wide.model.model_id
    strict = train([path], cands, tolerance=0.0, measure=False, **kw)
    assert strict.model.spec.variant == cands[best].spec.variant
    assert "cost_measured_us" not in strict.search[0]
    with pytest.raises(ValueError, match="tolerance"):
        train([path], cands, tolerance=-0.1, **kw)


def test_train_explains_when_every_candidate_is_above_1(recording, tmp_path, capsys):
    """A dead heater: the commands are recorded (the schedule ran), the pouches never move.
    No heating decides a sign, so nothing is known to learn from, and train says why; with
    the sign stated, every candidate is above 1 on validation, and train says why, with the
    numbers."""
    from rt_estimator.offline.simulate import _heater_inputs, _write

    path, cap = tmp_path / "dead.mcap", CaptureParams()
    cmds, heater = _heater_inputs(["a", "b"], {"a": CYCLES, "b": CYCLES}, 7, T0, 90.0, cap)
    runs = {p: simulate_offline(draw_pouch(7, p), np.zeros_like(heater[p]), capture=cap, seed=7,
                                pouch=p, t0_ns=T0)
            for p in ("a", "b")}  # fmt: skip
    assert max(np.ptp(r.height_mm) for r in runs.values()) < 1e-9  # the pouches stay at rest
    _write(path, {"source": "twin"}, cmds, runs, True)
    out = tmp_path / "m.npz"
    args = ["train", str(path), "-o", str(out), "--units", "20", "--variant", "esn",
            "--horizons", "1,12", "--val-fraction", "0.2", "-q"]  # fmt: skip
    assert main(args) == 2 and not out.exists()
    assert "no heating from rest moved a pouch (a dead or unplugged heater?" in (
        capsys.readouterr().err
    )
    config = tmp_path / "signed.toml"
    config.write_text('orientation = "+1"\n')
    assert main([*args, "--config", str(config)]) == 0
    err = capsys.readouterr().err
    line = next(x for x in err.splitlines() if "above 1" in x)
    model = load_model(out)
    best = min(r["score"] for r in model.provenance["search"] if "score" in r)
    assert best > 1
    assert f"every candidate's validation NRMSE is above 1 (best {best:.4f})" in line
    assert "the heater does not move any pouch above the capture noise" in line
    for pouch in ("a", "b"):
        d = model.provenance["data"][pouch]
        # Its height spreads no more than the capture's noise: 0.2 mm, said in mm.
        assert d["height_std_mm"] == pytest.approx(d["noise_mm"], rel=0.1)
        assert d["noise_mm"] == pytest.approx(cap.noise_mm, rel=0.2)
        assert f"{pouch} {d['height_std_mm']:.3f} mm vs noise {d['noise_mm']:.3f} mm" in line
    assert line.removeprefix("warning: ") in model.provenance["warnings"]
    # A recording where the heater does move the pouches: no such warning.
    from rt_estimator.offline.sufficiency import DataSummary

    moved = DataSummary()
    for s in read_segments(recording[0]):
        moved.add(s, "train")
    assert all(v["height_std_mm"] > 2 * v["noise_mm"] for v in moved.to_dict().values())
