"""The default search on every twin variant in miniature: sign, correlation, beating persistence.

The speed and the full-size numbers are in ``bench/bench_defaults.py``; here each variant gets
a recording of two pouches on a short schedule (one to train on; two cycles of the other to
validate on, the rest of it held out), and the defaults (small reservoirs) must find a model
that follows the held-out cycles' true heights, with the right sign.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from rt_estimator.core.reservoir import leak_for
from rt_estimator.offline.evaluation import evaluate, predict
from rt_estimator.offline.search import default_candidates
from rt_estimator.offline.simulate import record_variant
from rt_estimator.offline.training import train
from rt_estimator.plant.schedule import Schedule
from rt_estimator.plant.variants import VARIANTS

T0 = 1_700_000_000_000_000_000
CYCLES = Schedule(pairs=((30, 5), (20, 5), (30, 5), (26, 5)), repeats=1, pause_s=2.0)
"""Four cycles (≈ 130 s) that inflate both pouches of every variant to over 1 mm."""
HORIZONS = (1, 30)
TRAINED = [v for v in VARIANTS if v not in ("weak", "warm-start")]
"""The variants trained on here: a weak pouch never reaches 1 mm, and one that starts warm
under these 5 s pauses never rests before a heating, so nothing of it is known (both have
their own tests in test_orientation)."""


def role(segment) -> str:
    """Pouch a trains; pouch b validates on its first two cycles and is tested on the rest."""
    if segment.pouch == "a":
        return "train"
    return "val" if segment.cycle in (0, 1) else "test"


def test_leak_follows_the_frame_rate():
    assert leak_for(1 / 120 / -math.log(1 - 0.03), 120.0) == pytest.approx(0.03)
    assert leak_for(0.3, 60.0) > leak_for(0.3, 120.0) > leak_for(0.3, 240.0)
    assert leak_for(1e-6, 120.0) == 1.0
    with pytest.raises(ValueError):
        leak_for(0.0, 120.0)


def test_the_first_round_is_one_of_each_variant():
    cands = default_candidates(120.0)
    kinds = [c.spec.variant for c in cands]
    first = kinds[: len(set(kinds))]
    assert len(set(first)) == len(first)  # what train's first pass runs whatever the budget
    assert all(c.spec.n_units == 1000 for c in cands)
    assert len(cands) == len(set(cands))
    slow = default_candidates(60.0)
    for a, b in zip(cands, slow, strict=True):
        if a.spec.variant != "physres":
            assert b.spec.leak > a.spec.leak  # the same memory in seconds at half the rate


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    d = tmp_path_factory.mktemp("variants")
    out = {}
    for name in TRAINED:
        path = d / f"{name}.mcap"
        runs = record_variant(path, name, ["a", "b"], CYCLES.duration_s, 11,
                              schedules=dict.fromkeys("ab", CYCLES), t0_ns=T0)  # fmt: skip
        out[name] = path, runs
    return out


@pytest.mark.parametrize("name", TRAINED)
def test_defaults_follow_every_variant(recordings, name):
    path, runs = recordings[name]
    held = []  # the test segments, as train reads them (one pass over the file)
    result = train([path], default_candidates(120.0, n_units=60), horizons=HORIZONS,
                   washout=60, role=role, progress=False,
                   observe=lambda seg, r: held.append(seg) if r == "test" else None)  # fmt: skip
    model = result.model
    frames = sum(s["frames"] for s in model.provenance["segments"])
    delivered = sum(r.delivered.sum() for r in runs.values())
    # all read, but the calibrations and what comes before each pouch's sign is decided by
    # its first heating from rest (nothing is known of those frames, live or offline)
    decided = sum(int(np.argmax(r.height_mm > 0.1)) for r in runs.values())
    assert 0.97 * (delivered - decided) < frames <= delivered - 2 * 23
    meas = np.concatenate([s.height_mm for s in held])
    true = np.concatenate([s.true_height_mm for s in held])
    up = true > 1.0
    assert up.sum() > 300
    assert np.mean(meas[up] > 0) > 0.97  # the sign follows the inflation
    preds, truth = [], []
    for s in held:
        _, h = predict(model, s)
        k = model.horizons.index(30)
        preds.append(h[model.washout : len(s) - 30, k])
        truth.append(s.true_height_mm[model.washout + 30 :])
    p, t = np.concatenate(preds), np.concatenate(truth)
    assert np.corrcoef(p, t)[0, 1] >= 0.9
    report = evaluate({"defaults": model}, held, progress=False)
    s = report.horizons[1].scores["truth"]
    assert s["defaults"].nrmse_height < s["persistence"].nrmse_height
