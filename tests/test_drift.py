"""The twin's drift variants (issue 26): what each named drift does to a pouch, and that a
drifting run is the plain one until a change is in force."""

from __future__ import annotations

import numpy as np
import pytest

from rt_estimator.plant.capture_model import CLEAN
from rt_estimator.plant.drift import DRIFTS, LIQUID_LOSS_FILL, Change, Drift, simulate_drifting
from rt_estimator.plant.twin import PouchParams, simulate_offline

RATE = 120
NOMINAL = PouchParams()


def pulse(on_s: float, off_s: float = 40.0) -> np.ndarray:
    return np.r_[np.ones(round(on_s * RATE)), np.zeros(round(off_s * RATE))]


def test_the_named_drifts_reach_their_ends():
    liquid, ambient, heater = (DRIFTS[k] for k in ("liquid-loss", "ambient-step", "heater-loss"))
    assert liquid.params_at(NOMINAL, 0.0) == NOMINAL
    assert liquid.params_at(NOMINAL, 3600.0).fill_ml == pytest.approx(
        NOMINAL.fill_ml * (1 + LIQUID_LOSS_FILL) / 2
    )
    assert liquid.params_at(NOMINAL, 7200.0).fill_ml == pytest.approx(
        NOMINAL.fill_ml * LIQUID_LOSS_FILL
    )
    assert ambient.params_at(NOMINAL, 599.0).room_c == NOMINAL.room_c
    assert ambient.params_at(NOMINAL, 600.0).room_c == NOMINAL.room_c + 5.0
    assert heater.params_at(NOMINAL, 1e6).heater_w == pytest.approx(0.8 * NOMINAL.heater_w)
    assert liquid.end_s == 7200.0 and ambient.end_s == 600.0


def test_a_change_of_no_float_field_is_refused():
    with pytest.raises(ValueError, match="not a float field"):
        Change(param="nonsense")
    with pytest.raises(ValueError, match="finite"):
        Change(param="room_c", add=float("nan"))


def test_before_any_change_a_drifting_run_is_the_plain_run_bit_for_bit():
    heater = pulse(20, 20)
    late = Drift(changes=(Change(param="room_c", start_s=1e6, add=5.0),))
    a = simulate_drifting(NOMINAL, heater, late, seed=3, pouch="p")
    b = simulate_offline(NOMINAL, heater, seed=3, pouch="p")
    assert np.array_equal(a.markers, b.markers, equal_nan=True)
    assert np.array_equal(a.height_mm, b.height_mm)


def test_liquid_loss_takes_30_percent_off_the_largest_inflation():
    heater = pulse(40, 10)
    full = simulate_offline(NOMINAL, heater, capture=CLEAN).height_mm.max()
    gone = Drift(changes=(Change(param="fill_ml", scale=LIQUID_LOSS_FILL),))
    low = simulate_drifting(NOMINAL, heater, gone, capture=CLEAN).height_mm.max()
    assert 0.25 < 1 - low / full < 0.35


def test_a_weaker_heater_and_a_warmer_room_change_the_inflation():
    heater = pulse(20, 10)
    base = simulate_offline(NOMINAL, heater, capture=CLEAN).height_mm.max()
    weak = simulate_drifting(NOMINAL, heater, "heater-loss", capture=CLEAN, every_s=0.5)
    assert weak.height_mm.max() <= base  # 20 s into an hour's ramp: a little weaker already
    step = Drift(changes=(Change(param="room_c", add=5.0),))
    warm = simulate_drifting(NOMINAL, heater, step, capture=CLEAN)
    assert warm.height_mm.max() > base + 0.01  # closer to boiling: more inflation
