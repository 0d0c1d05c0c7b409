"""``evaluate --truth FILE``: scoring against an independent truth, aligned by timestamp.

The truth files here are written from the twin's own truth in the shipped sample (the
``lpm/<pouch>/truth`` its recorder kept), so the scores must be the twin-truth scores.
"""

from __future__ import annotations

import json
import re
from collections import Counter

import numpy as np
import pytest

from rt_estimator.cli.main import main
from rt_estimator.core.geometry import volume_per_mm
from rt_estimator.core.model import load_model
from rt_estimator.offline.evaluation import NOISE_FLOOR, PERSISTENCE
from rt_estimator.offline.truth import TruthError, align, load_truth
from rt_estimator.recording.reader import read_messages

from .harness import ROOT

SAMPLE = ROOT / "recordings" / "sample.mcap"
MODEL = ROOT / "recordings" / "model.npz"


@pytest.fixture(scope="module")
def twin_truth():
    """The sample's twin truth: per row t_ns, pouch, height_mm, volume_ul."""
    rows = [(m.t_ns, m.pouch, m.height_mm, m.volume_ul)
            for _, m, _ in read_messages(SAMPLE, "lpm/*/truth")]  # fmt: skip
    assert len(rows) > 30_000
    return rows


def write_csv(path, rows, columns=("t_ns", "pouch", "height_mm")):
    index = {"t_ns": 0, "pouch": 1, "height_mm": 2, "volume_ul": 3}
    lines = ["# written from the twin's truth", ",".join(columns)]
    lines += [",".join(repr(r[index[c]]) if isinstance(r[index[c]], float) else str(r[index[c]])
                       for c in columns) for r in rows]  # fmt: skip
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def twin_report(tmp_path_factory):
    """evaluate's report against the twin's truth, as recorded (no --truth)."""
    out = tmp_path_factory.mktemp("eval") / "twin.json"
    assert main(["evaluate", str(MODEL), str(SAMPLE), "--json", str(out), "-q"]) == 0
    return json.loads(out.read_text())


def evaluate_with(tmp_path, truth, *extra):
    out = tmp_path / "e.json"
    code = main(["evaluate", str(MODEL), str(SAMPLE), "--truth", str(truth), "--json", str(out),
                 "-q", *extra])  # fmt: skip
    assert code == 0
    return json.loads(out.read_text())


def aligned(out: str) -> float:
    """The share of frames evaluate says it aligned with the truth, %."""
    return float(re.search(r"\(([\d.]+)%\) aligned", out).group(1))


def heights(report, ref):
    """(horizon, predictor) → centre-height NRMSE against ``ref``."""
    return {(h["frames"], name): s["nrmse_height"]
            for h in report["horizons"] for name, s in h["scores"][ref].items()}  # fmt: skip


def test_a_csv_of_the_twins_truth_scores_as_the_twins_truth(tmp_path, twin_truth, twin_report,
                                                            capsys):  # fmt: skip
    report = evaluate_with(tmp_path, write_csv(tmp_path / "truth.csv", twin_truth))
    out = capsys.readouterr().out
    assert "truth: " in out and "(100.0%) aligned" in out
    # Every frame has its row, on its own t_ns: the same frames, the same heights, so the
    # same scores against the truth and the measured heights, every predictor and the floor.
    for ref in ("truth", "measured"):
        want, got = heights(twin_report, ref), heights(report, ref)
        assert set(got) == set(want)
        assert {n for _, n in got} >= {PERSISTENCE, NOISE_FLOOR}
        for k in want:
            assert got[k] == pytest.approx(want[k], rel=1e-12), (ref, k)
    for a, b in zip(report["horizons"], twin_report["horizons"], strict=True):
        assert a["scored"] == b["scored"]
        assert a["skill"] == pytest.approx(b["skill"], rel=1e-12)
        va, vb = (h["scores"]["truth"]["persistence"]["volume_ape"] for h in (a, b))
        assert va == pytest.approx(vb, rel=1e-12)
    assert "vs truth" in out and "skill vs measured" in out


def test_volumes_and_a_slower_sensor_interpolated(tmp_path, twin_truth, twin_report, capsys):
    geometry = load_model(MODEL).geometry
    # The twin's volume is Eq. 7 of its height: through the model's geometry, the same truth
    # but for the recorded height's rounding to 1 µm (and the volume's to 1 nL).
    rows = twin_truth
    per_mm = volume_per_mm(geometry)
    assert max(abs(r[3] / per_mm - r[2]) for r in rows) < 6e-4
    report = evaluate_with(tmp_path, write_csv(tmp_path / "v.csv", rows,
                                               ("t_ns", "pouch", "volume_ul")))  # fmt: skip
    want = heights(twin_report, "truth")
    for k, v in heights(report, "truth").items():
        assert v == pytest.approx(want[k], rel=1e-4), k
    capsys.readouterr()
    # A sensor at 12 Hz (every tenth row): the frames between take the linear
    # interpolation of the rows either side; the pouch moves slowly against 83 ms, so the
    # scores are within 2 % of the full-rate truth's.
    seen = Counter()
    slow = []
    for r in rows:
        seen[r[1]] += 1
        if seen[r[1]] % 10 == 1:
            slow.append(r)
    report = evaluate_with(tmp_path, write_csv(tmp_path / "slow.csv", slow))
    assert aligned(capsys.readouterr().out) > 99.5  # all but the frames after the last row
    for k, v in heights(report, "truth").items():
        assert v == pytest.approx(want[k], rel=0.02), k
    # With --truth-gap below the rows' spacing only the frames on a row keep their truth.
    report = evaluate_with(tmp_path, tmp_path / "slow.csv", "--truth-gap", "50")
    assert 9.0 < aligned(capsys.readouterr().out) < 11.0
    assert report["horizons"][0]["scored"]["truth"] < 0.11 * twin_report["horizons"][0][
        "scored"]["truth"]  # fmt: skip


def test_npz_and_missing_values(tmp_path, twin_truth, twin_report, capsys):
    t = np.array([r[0] for r in twin_truth], dtype=np.int64)
    pouch = np.array([r[1] for r in twin_truth], dtype=str)
    h = np.array([r[2] for r in twin_truth])
    np.savez(tmp_path / "t.npz", t_ns=t, pouch=pouch, height_mm=h)
    report = evaluate_with(tmp_path, tmp_path / "t.npz")
    want = heights(twin_report, "truth")
    for k, v in heights(report, "truth").items():
        assert v == pytest.approx(want[k], rel=1e-12)
    capsys.readouterr()
    # A logger that writes None (or nothing) where it has no value: those rows are missing,
    # said so, and scored around; no crash.
    rows = [(r[0], r[1], None if i % 7 == 3 else r[2], r[3]) for i, r in enumerate(twin_truth)]
    path = write_csv(tmp_path / "gaps.csv", rows)
    text = path.read_text().replace(",None\n", ",\n", 100)
    path.write_text(text)
    truth = load_truth(path)
    assert truth.missing == sum(r[2] is None for r in rows)
    report = evaluate_with(tmp_path, path, "--truth-gap", "5")
    out = capsys.readouterr().out
    assert f"({truth.missing} without a value, left out)" in out
    for k, v in heights(report, "truth").items():
        assert v == pytest.approx(want[k], rel=0.05), k
    assert report["horizons"][0]["scored"]["truth"] < twin_report["horizons"][0]["scored"]["truth"]


def test_align_interpolates_between_rows_and_keeps_rows_exact():
    t = np.array([0, 100, 200, 1000, 1100, 1200], dtype=np.int64)
    h = np.array([0.0, 1.0, 3.0, 5.0, np.nan, 7.0])
    at = np.array([-10, -2, 0, 50, 100, 150, 201, 500, 998, 1050, 1150, 1200, 1203, 1300])
    got = align(t, h, at, max_gap_ns=150, edge_ns=4)
    want = [np.nan, 0.0, 0.0, 0.5, 1.0, 2.0, 3.0, np.nan, 5.0, np.nan, np.nan, 7.0, 7.0, np.nan]
    np.testing.assert_array_equal(got, want)
    assert np.isnan(align(t[:0], h[:0], at, 150, 4)).all()


@pytest.mark.parametrize(
    ("text", "says"),
    [
        ("t_ns,pouch\n1,a\n", "missing column height_mm or volume_ul"),
        ("t_ns,height_mm\n1,0.5\n", "missing column pouch"),
        ("t_ns,pouch,height_mm\n", "no rows"),
        ("t_ns,pouch,height_mm\n2,a,0.1\n1,a,0.2\n", "line 3: t_ns 1 of pouch 'a' goes back"),
        ("t_ns,pouch,height_mm\n2,a,0.1\n2,a,0.2\n", "repeats"),
        ("t_ns,pouch,height_mm\n1.5e9,a,0.1\n", "line 2: t_ns '1.5e9' must be an integer"),
        ("t_ns,pouch,height_mm\n1,a,high\n", "line 2: height_mm 'high' is not a number"),
        ("t_ns,pouch,height_mm\n1,a,0.1,9\n", "line 2 has 4 fields"),
        ("t_ns,pouch,height_mm\n1,a,\n2,a,None\n", "no row has a value"),
        ("t_ns,pouch,height_mm\n1,a,inf\n", "infinite"),
    ],
)
def test_a_bad_truth_file_is_one_clear_line(tmp_path, text, says):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(TruthError, match=says):
        load_truth(path)


def test_bad_truth_through_the_command(tmp_path, twin_truth, capsys):
    assert main(["evaluate", str(MODEL), str(SAMPLE), "--truth", str(tmp_path / "no.csv"),
                 "-q"]) == 2  # fmt: skip
    assert "no.csv: no such truth file" in capsys.readouterr().err
    # A pouch the recordings never show, and a truth on another clock.
    rows = [*twin_truth[:10], (twin_truth[0][0], "nobody", 0.1, 1.0)]
    assert main(["evaluate", str(MODEL), str(SAMPLE), "--truth",
                 str(write_csv(tmp_path / "x.csv", rows)), "-q"]) == 2  # fmt: skip
    assert "pouch 'nobody' is not in the recordings" in capsys.readouterr().err
    late = [(t + 10**12, p, h, v) for t, p, h, v in twin_truth[:1000]]
    assert main(["evaluate", str(MODEL), str(SAMPLE), "--truth",
                 str(write_csv(tmp_path / "late.csv", late)), "-q"]) == 1  # fmt: skip
    assert "t_ns must be on the capture's clock" in capsys.readouterr().err
    (tmp_path / "t.txt").write_text("t_ns,pouch,height_mm\n")
    assert main(["evaluate", str(MODEL), str(SAMPLE), "--truth", str(tmp_path / "t.txt"),
                 "-q"]) == 2  # fmt: skip
    assert "a truth file is .csv, .npy or .npz" in capsys.readouterr().err
