"""Commissioning offline: the arithmetic, and the protocol on variant twins stepped as fast as
the CPU allows (the same protocol and actuators as on the bus: tests/test_commission_live.py)."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from rt_estimator.core.geometry import pouch_frame
from rt_estimator.estimation.calibration import load_calibration, save_calibration
from rt_estimator.offline.commission import (
    CommissionOptions,
    commission_twins,
    is_still,
    level_threshold,
    lifts,
    reaction,
    robust_sigma,
    running_median,
    step_sigma,
)
from rt_estimator.plant.capture_model import CLEAN, CaptureParams
from rt_estimator.plant.variants import Variant, simulate_variant
from rt_estimator.plant.wiring import Wiring

QUICK = CommissionOptions(listen_s=3.0, reach=False)
"""No reach pulse: a test of the mapping and the sign needs only the short pulses."""


def true_sign(variant, seed: int, pouch: str) -> int:
    """Which way the centre moves along the corner winding's normal as the pouch inflates,
    from the variant's noise-free markers: the truth commissioning must find."""
    heater = np.r_[np.ones(120 * 30), np.zeros(120 * 5)]
    run = simulate_variant(variant, heater, seed=seed, pouch=pouch, capture=CLEAN)
    normal = pouch_frame(run.true_markers[0])[0][2]
    d = lifts(run.true_markers, normal)
    return int(np.sign(d[np.argmax(run.height_mm)] - d[0]))


# ---------------------------------------------------------------- arithmetic


def test_the_noise_floor_is_robust_and_the_step_sigma_ignores_a_trend():
    rng = np.random.default_rng(0)
    noise = rng.normal(0, 0.2, 20000)
    spikes = noise.copy()
    spikes[::50] += 15.0  # one outlier in 50: a reflection
    assert robust_sigma(spikes) == pytest.approx(0.2, rel=0.05)
    ramp = noise + np.linspace(0, 30, noise.size)  # deflating by 30 mm: MAD sees it, steps do not
    assert robust_sigma(ramp) > 5 and step_sigma(ramp) == pytest.approx(0.2, rel=0.05)
    assert math.isnan(robust_sigma(np.full(5, np.nan)))
    assert level_threshold(0.2, 100, 5, 0.03) == pytest.approx(5 * 1.2533 * 0.2 / 10, rel=1e-3)
    assert level_threshold(0.0, 100, 5, 0.03) == 0.03  # a clean capture: the floor
    assert level_threshold(math.nan, 100, 5, 0.03) == math.inf


def test_still_is_no_drift_beyond_the_noise_and_needs_a_full_window():
    rng = np.random.default_rng(1)
    t = np.arange(0, 10, 1 / 120)
    rest = rng.normal(0, 0.22, t.size)
    assert is_still(t, rest, 10.0, 3.0, 0.22, 4.0, 0.03)
    falling = rest - 0.3 * t  # deflating at 0.3 mm/s
    assert not is_still(t, falling, 10.0, 3.0, 0.22, 4.0, 0.03)
    assert not is_still(t, rest, 2.0, 3.0, 0.22, 4.0, 0.03)  # 2 s of frames, 3 s asked
    holes = rest.copy()
    holes[t > 8] = np.nan  # the last third occluded
    assert not is_still(t, holes, 10.0, 3.0, 0.22, 4.0, 0.03)


def test_the_reaction_is_the_secant_from_20_to_80_percent_of_the_peak():
    t = np.arange(0, 30, 0.01)
    h = np.clip((t - 10) * 0.25, 0, 2.0)  # dead time 10 s, 0.25 mm/s, saturates at 2 mm
    peak, rate = reaction(t, h)
    assert peak == pytest.approx(2.0) and rate == pytest.approx(0.25, rel=0.01)
    assert reaction(t, np.zeros_like(t)) is None
    x = np.array([0, 0, 5.0, 0, 0, np.nan, 1, 1, 1])
    assert np.allclose(running_median(x, 3), [0, 0, 0, 0, 0, 0.5, 1, 1, 1])  # NaN ignored


def test_options_keep_every_pulse_under_the_actuators_max_on_time():
    o = CommissionOptions().within(20.0)
    assert o.pulse_max_s < 20.0 and o.reach_max_s < 20.0
    with pytest.raises(ValueError, match="listen_s"):
        CommissionOptions(listen_s=0)


# ---------------------------------------------------------------- the protocol on twins


@pytest.fixture(scope="module")
def rig():
    """A rig of four with A and B's heaters swapped, C's dead, and G never captured."""
    wiring = Wiring(swapped=(("A", "B"),), dead=("C",))
    return commission_twins(["A", "B", "C", "D"], "twin", wiring=wiring, missing=["G"], seed=1)


def test_swapped_dead_and_missing_are_named_and_the_rest_is_ok(rig):
    r = rig.reports
    assert {p: (x.verdict, x.heater) for p, x in r.items()} == {
        "A": ("swapped_heater", "B"),
        "B": ("swapped_heater", "A"),
        "C": ("dead_heater", None),
        "D": ("ok", "D"),
        "G": ("no_frames", None),
    }
    assert "lpm/A/heater" in r["B"].fix and "swap" in r["B"].fix
    assert "Peltier" in r["C"].fix and "capture bridge" in r["G"].fix
    assert not [p for p in r["G"].notes if "pulsed" not in p]
    assert [pl.key for pl in rig.pulses] == ["A", "B", "C", "D"]  # G is not heated unseen


def test_what_it_measures_of_an_ok_pouch_matches_the_twin(rig):
    d = rig.reports["D"]
    truth = simulate_variant("twin", np.zeros(10), seed=1, pouch="D", capture=CLEAN)
    assert d.orientation == 1 == true_sign("twin", 1, "D")
    assert d.rest_height_mm == pytest.approx(truth.params.rest_mm, abs=0.06)
    assert d.capture_hz == pytest.approx(120.0, rel=0.01)
    # lift = centre − corners' mean: σ = 0.2 mm · √(1 + 1/4) per frame
    assert d.noise_mm == pytest.approx(0.2 * math.sqrt(1.25), rel=0.15)
    assert 0 <= d.occluded_fraction < 0.05
    assert 7.0 < d.delay_s < 20.0  # the twin: nothing for ≈ 9 s of heating from rest
    assert 0.05 < d.gain_mm_per_s < 0.5
    assert 2.0 < d.max_height_mm <= truth.params.h_max_mm  # the reach pulse nears saturation
    assert d.max_volume_ul == pytest.approx(d.max_height_mm * 921.8, rel=1e-3)
    assert rig.done and not any(rig.duty(k) for k in rig.keys)


def test_its_calibration_file_keeps_only_what_was_decided(rig, tmp_path):
    cal = rig.calibration("bench")
    assert sorted(cal.pouches) == ["A", "B", "D"]  # C (dead) and G (unseen): no sign
    assert cal.pouches["A"].heater == "B" and cal.pouches["D"].heater is None
    assert cal.pouches["A"].verdict == "swapped_heater" and cal.pouches["D"].verdict == "ok"
    assert cal.pouches["D"].decided_by == "commission"
    path = tmp_path / "bench.json"
    save_calibration(path, cal)
    back = load_calibration(path, "bench")
    assert msgspec.to_builtins(back.pouches) == msgspec.to_builtins(cal.pouches)
    # Commissioning again over an old file: its other pouches kept, the failed one forgotten.
    old = msgspec.structs.replace(cal, pouches={**cal.pouches, "C": cal.pouches["D"],
                                                "Z": cal.pouches["D"]})  # fmt: skip
    again = rig.calibration("bench", old)
    assert sorted(again.pouches) == ["A", "B", "D", "Z"]


@pytest.mark.parametrize(
    "variant",
    ["mirrored", "rotated", "y-up", "upside-down", "on-side", "left-handed", "issue-16"],
)
def test_the_sign_is_the_variants_truth_for_every_labelling_and_pose(variant):
    proto = commission_twins(["a", "b"], variant, seed=3, options=QUICK)
    for p in ("a", "b"):
        rep = proto.reports[p]
        assert rep.verdict == "ok", (p, rep.verdict, rep.notes)
        assert rep.orientation == true_sign(variant, 3, p), p
        assert rep.calibration.calibration().rest_height_mm == pytest.approx(
            rep.rest_height_mm)  # fmt: skip


def test_a_flat_pouch_centre_coplanar_at_rest_gets_its_sign_from_heating():
    flat = Variant(name="flat-rest", pose="z-up", rest_mm=(0.0, 0.0))
    proto = commission_twins(["a"], flat, seed=4, options=QUICK)
    rep = proto.reports["a"]
    assert rep.verdict == "ok" and rep.orientation == true_sign(flat, 4, "a")
    assert abs(rep.rest_height_mm) < 0.05


def test_a_warm_pouch_gets_its_rest_after_it_has_cooled():
    """A pouch heated for 30 s just before (inflated by ≈ 2 mm, still deflating): the rest is
    taken once it is still, not from its first frames, and the report says it waited."""
    proto = commission_twins(["w", "c"], "twin", seed=1, preheat_s={"w": 30.0}, options=QUICK)
    w = proto.reports["w"]
    truth = simulate_variant("twin", np.zeros(10), seed=1, pouch="w", capture=CLEAN).params
    assert w.verdict == "ok" and w.orientation == 1
    assert w.waited_s > 3.0 and any("warm" in n for n in w.notes)
    assert w.rest_height_mm == pytest.approx(truth.rest_mm, abs=0.06)
    first = proto.tracks["w"]
    early = np.nanmedian(first.lift[:120])  # its first second: 1–3 mm above the rest
    assert early - np.nanmedian(first.lift[first.window(*proto.still["w"][0])]) > 0.5
    assert proto.reports["c"].waited_s < 1.0  # the cold one did not wait


def test_an_unplugged_heater_is_told_from_a_dead_one_and_nothing_moving_is_no_response():
    wiring = Wiring(unplugged=("b",), dead=("c",))
    short = CommissionOptions(listen_s=3.0, reach=False, pulse_max_s=25.0)
    proto = commission_twins(["a", "b", "c"], "twin", wiring=wiring, seed=2, options=short)
    assert {p: r.verdict for p, r in proto.reports.items()} == {
        "a": "ok", "b": "unplugged_heater", "c": "dead_heater"}  # fmt: skip
    assert "--channel b=N" in proto.reports["b"].fix
    dead = commission_twins(["a", "b"], "twin", wiring=Wiring(dead=("a", "b")), seed=2,
                            options=short)  # fmt: skip
    assert {r.verdict for r in dead.reports.values()} == {"no_response"}
    assert not dead.calibration("r").pouches


def test_noisy_and_occluded_captures_are_verdicts():
    noisy = commission_twins(["n"], "twin", seed=5, options=QUICK,
                             capture=CaptureParams(noise_mm=0.8))  # fmt: skip
    rep = noisy.reports["n"]
    assert rep.verdict == "noisy" and rep.noise_mm > 0.5 and rep.orientation == 1
    assert rep.calibration is not None  # the sign is still known: kept, with its verdict
    hidden = commission_twins(["o"], "twin", seed=5, options=QUICK,
                              capture=CaptureParams(occlusion_rate_hz=1.5))  # fmt: skip
    rep = hidden.reports["o"]
    assert rep.verdict == "occluded" and rep.occluded_fraction > 0.2


def test_no_frames_at_all_ends_after_the_wait_with_a_verdict_each():
    proto = commission_twins([], "twin", missing=["x", "y"],
                             options=CommissionOptions(wait_s=2.0))  # fmt: skip
    assert {p: r.verdict for p, r in proto.reports.items()} == {"x": "no_frames",
                                                                 "y": "no_frames"}  # fmt: skip
    assert not proto.pulses
