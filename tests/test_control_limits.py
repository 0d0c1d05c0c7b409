"""The controller's limits from the pouch, per-pouch targets, the unknown volume, a pouch that
does not respond, and the MPC's planner against the estimator's own path."""

from __future__ import annotations

import json

import msgspec
import numpy as np
import pytest

from rt_estimator.bus.messages import ControlState, Estimate, Flags, Prediction, decode, encode
from rt_estimator.core.streaming import StreamingModel
from rt_estimator.estimation.calibration import PouchCalibration, RigCalibration, save_calibration
from rt_estimator.plant.control import MPC, ControlConfig, Predictive, Thermostat
from rt_estimator.plant.planner import Planner, constant_plans
from rt_estimator.services.controller import config_for, make_controllers, read_targets

from .harness import make_model

REST = [(10.0, 10.0, 0.0), (-10.0, 10.0, 0.0), (0.0, 0.0, 0.5), (10.0, -10.0, 0.0),
        (-10.0, -10.0, 0.0)]  # fmt: skip


def rig(**pouches: dict) -> RigCalibration:
    return RigCalibration(name="bench", written_by="hand", pouches={
        p: PouchCalibration(orientation=1, rest_markers=REST, **kw) for p, kw in pouches.items()
    })  # fmt: skip


def estimate(volume: float | None, ahead: float | None = None, **flags) -> Estimate:
    preds = [Prediction(horizon_frames=h, horizon_s=h / 120, markers=REST, height_mm=None,
                        volume_ul=v) for h, v in ((1, volume), (120, ahead or volume))]  # fmt: skip
    return Estimate(pouch="p", seq=0, t_ns=1, publish_ns=1, model_id="m", height_mm=None,
                    volume_ul=volume, predictions=preds, flags=Flags(**flags))  # fmt: skip


def test_the_limits_come_from_the_largest_volume_commissioning_reached():
    cal = rig(big={"max_volume_ul": 4500.0, "delay_s": 6.0, "gain_mm_per_s": 0.1}, small={})
    big = config_for("big", cal)
    assert big.max_ul == pytest.approx(0.88 * 4500) and big.cutoff_ul == pytest.approx(1.04 * 4500)
    assert big.explore_s == 8.0 and big.stall_s == 33.0 and big.ramp_ul_s > 0
    assert big.approach_s == 6.0 and ControlConfig().approach_s == 0  # the delay; off
    c = Predictive("big", big)
    c.set_target(0.6 * 4500)  # 60 % of a 4.5 mL pouch: refused with the twin's fixed limits
    with pytest.raises(ValueError, match="outside the reachable range"):
        Predictive("small", config_for("small", cal), 0.6 * 4500)
    # the override wins, and the cut-off follows a larger maximum
    over = config_for("big", cal, max_ul=4400.0)
    assert over.max_ul == 4400 and over.cutoff_ul >= 4400
    assert config_for("unknown", cal) == ControlConfig()  # nothing measured: the twin's
    assert config_for("unknown", cal, max_ul=2400.0).cutoff_ul == 2600  # the twin's cut-off
    assert config_for("unknown", cal, max_ul=2700.0).cutoff_ul == 2700


def test_per_pouch_targets_from_a_file_or_lines(tmp_path):
    f = tmp_path / "t.json"
    f.write_text(json.dumps({"gripper-L": 900, "gripper-R": None}))
    assert read_targets(f) == {"gripper-L": 900.0, "gripper-R": None}
    f.write_text("# fingers\ngripper-L = 900\ngripper-R=release\n")
    assert read_targets(f) == {"gripper-L": 900.0, "gripper-R": None}
    for text, why in (("gripper-L 900", "expected POUCH=UL"), ("a=lots", "not a volume"),
                      ("a b=3", "not a pouch name"), ("{", "not JSON"), ("", "no targets"),
                      ("a=-5", "not a volume")):  # fmt: skip
        f.write_text(text)
        with pytest.raises(ValueError, match=why):
            read_targets(f)
    cs = make_controllers("thermostat", {"a": 900.0, "b": 1200.0}, rig(a={"max_volume_ul": 1500}))
    assert [(c.pouch, c.target_ul, c.config.max_ul) for c in cs] == [
        ("a", 900.0, pytest.approx(1320.0)), ("b", 1200.0, 2200.0)]  # fmt: skip
    with pytest.raises(ValueError, match="a: target 1400 µL is outside"):
        make_controllers("thermostat", {"a": 1400.0}, rig(a={"max_volume_ul": 1500}))
    with pytest.raises(ValueError, match="needs --model"):
        make_controllers("mpc", {"a": 900.0})


@pytest.mark.parametrize("flags", [{"orientation_pending": True}, {"rest_pending": True}, {}])
@pytest.mark.parametrize("kind", [Predictive, Thermostat])
def test_an_undecided_pouch_gets_no_heat_and_is_counted(kind, flags):
    # without the exploratory pulse (the next test): nothing but a known volume heats
    c = kind("p", ControlConfig(explore_duty=0.0), target_ul=1000)
    for i in range(5):
        s = c.observe(estimate(None, **flags), i * 0.1)
        assert s.status == "undecided" and not s.heater_on and s.off_reason == "undecided"
        assert c.decide(i * 0.1).on is False
    assert s.undecided_count == 5 and s.measured_ul is None and s.predicted_ul is None
    assert decode(ControlState, encode(s)) == s  # nulls on the bus
    # a number beside a pending flag is not trusted either
    if flags:
        assert c.observe(estimate(100.0, **flags), 0.6).status == "undecided"
    s = c.observe(estimate(100.0), 0.7)
    assert s.status == "tracking" and s.heater_on and s.off_reason is None


def test_the_exploratory_pulse_is_bounded():
    c = Thermostat("p", ControlConfig(explore_s=2.0, explore_every_s=10.0, explore_max=3), 900)
    states = [c.observe(estimate(None, orientation_pending=True), t)
              for t in np.arange(0, 50, 0.1)]  # fmt: skip
    on = np.array([s.duty > 0 for s in states])
    assert np.sum(on[:300]) == pytest.approx(3 * 20, abs=3)  # 2 s of every 10 s
    assert not on[300:].any() and states[-1].explore_count == 3  # then spent: off
    assert "exploratory pulse 2" in states[105].note and states[105].status == "undecided"
    assert "no sign after 3 exploratory pulses" in states[-1].note
    c.set_target(1000)  # a new target: the pulses again
    assert c.observe(estimate(None, orientation_pending=True), 50.0).duty == 1.0
    assert ControlConfig().explore_duty == 1.0 and ControlConfig().explore_s == 14.0
    with pytest.raises(ValueError, match="explore_s < explore_every_s"):
        ControlConfig(explore_s=30.0)
    warm = Thermostat("p", ControlConfig(explore_duty=1.0, explore_s=2.0), 900)
    pending = {"orientation_pending": True, "rest_pending": True}
    assert all(warm.observe(estimate(None, **pending), t).duty == 0 for t in np.arange(0, 5, 0.1))
    c.set_target(None)
    assert c.observe(estimate(None, orientation_pending=True), 30.0).duty == 0  # released: none


def test_a_pouch_that_does_not_respond_is_given_up_until_a_new_target():
    c = Thermostat("p", ControlConfig(stall_s=10.0, stall_ul=100.0), target_ul=1000)
    t = 0.0
    while t < 9.0:
        assert c.observe(estimate(50.0), t).status == "tracking"
        t += 0.05
    while t < 11.0:
        s = c.observe(estimate(50.0), t)
        t += 0.05
    assert s.status == "no_response" and not s.heater_on and s.off_reason == "no_response"
    c.set_target(1000)
    assert c.observe(estimate(50.0), t).status == "tracking"
    # holding near the target is not a stall
    c = Thermostat("p", ControlConfig(stall_s=10.0, stall_ul=100.0), target_ul=1000)
    assert all(c.observe(estimate(990.0), k * 0.05).status == "tracking" for k in range(300))
    # a pouch that rose and fell back responded; and no stall is judged across a stop (an
    # estimator restart: the heating before it is forgotten)
    c = Thermostat("p", ControlConfig(stall_s=10.0, stall_ul=100.0), target_ul=1000)
    rise = [c.observe(estimate(50.0 + 400 * (5 < k * 0.05 < 7)), k * 0.05).status
            for k in range(240)]  # fmt: skip
    assert set(rise) == {"tracking"}
    c = Thermostat("p", ControlConfig(stall_s=10.0, stall_ul=100.0), target_ul=1000)
    for k in range(160):
        c.observe(estimate(50.0), k * 0.05)
    c.observe(estimate(None, rest_pending=True), 8.0)
    assert all(c.observe(estimate(50.0), 8.0 + k * 0.05).status == "tracking" for k in range(160))


def test_the_planner_rolls_the_estimators_own_path():
    """A plan's first step, rolled from a copy of the state with the markers held, gives the
    volumes the streaming model gives for the same frames and heater (to rounding)."""
    model = make_model(n_units=48, horizons=(1, 30, 60))
    stream = StreamingModel(model, 1, precision="float64")
    rest = np.array(REST)
    rng = np.random.default_rng(1)
    for _ in range(40):
        stream.update(0, rest + rng.normal(0, 0.05, (5, 3)), 0.3)
    plans = constant_plans((0.0, 0.5, 1.0), 2)
    planner = Planner(model, plans, step_frames=6)
    assert plans.shape == (5, 2) and planner.ahead_s.shape == (2, 3)
    held = rest + 0.01
    u = planner.encode(held, stream.rest_locals[0], 0.0)
    ring, t = stream.ring_of(0), int(stream.t[0])
    vol = planner.predict(ring, t, u, stream.rest_locals[0], float(stream.rest_heights[0]), 2.0)
    for c, plan in enumerate(plans):
        copy = StreamingModel(model, 1, precision="float64")
        copy.ring[0, :, :, 0], copy.t[0] = ring, t
        for s, duty in enumerate(plan):
            for _ in range(6):
                _, h = copy.update(0, held, duty)
            np.testing.assert_allclose(vol[c, s], 2.0 * h, rtol=1e-9, atol=1e-9)
    assert np.array_equal(stream.ring_of(0), ring)  # the pouch's own state untouched


def test_the_mpc_takes_the_plan_that_follows_the_reference_and_shows_it():
    model = make_model(n_units=32, horizons=(1, 30))
    cfg = ControlConfig(plan_steps=2, plan_step_s=0.1, ramp_ul_s=0.0)
    planner = MPC.planner_for(model, cfg)
    c = MPC("p", cfg, 800.0, planner=planner)
    st = None
    s = c.observe(estimate(100.0), 0.0)
    assert s.duty == 0 and s.status == "tracking" and s.plan == []  # no state bound yet
    stream = StreamingModel(model, 1, precision="float64")
    for _ in range(5):
        stream.update(0, np.array(REST), 0.0)

    class State(msgspec.Struct):
        ring: np.ndarray
        t: int
        pose: np.ndarray
        rest_local: np.ndarray
        rest_height_mm: float
        dv_dh: float

    pose = np.vstack([np.eye(3), np.zeros(3)])
    st = State(stream.ring_of(0), 5, pose, stream.rest_locals[0].copy(), 0.0, 1.0)
    c.bind(lambda: st)
    s = c.observe(estimate(100.0), 1.0)
    vol = planner.predict(st.ring, st.t, planner.encode(np.array(REST), st.rest_local, 0.0),
                          st.rest_local, 0.0, 1.0)  # fmt: skip
    err = (vol - 800.0) / 800.0
    cost = np.mean(np.where(err > 0, cfg.overshoot_weight * err**2, err**2), axis=(1, 2))
    moves = np.diff(np.c_[np.zeros(len(planner.plans)), planner.plans], axis=1)
    best = int(np.argmin(cost + cfg.move_penalty * np.mean(moves**2, axis=1)))
    assert s.plan == list(planner.plans[best]) and s.duty == round(planner.plans[best, 0], 2)
    assert len(s.plan_volume_ul) == 2 and s.plan_step_s == pytest.approx(0.1) and c.plans == 1


def test_a_calibration_file_sets_the_cli_limits(tmp_path, procs, hub):
    path = tmp_path / "cal.json"
    save_calibration(path, rig(**{"gripper-L": {"max_volume_ul": 1000.0}}))
    p = procs.start("actuate", "--target", "gripper-L=950", "--target", "gripper-R=900",
                    "--calibration", str(path), "--connect", hub)  # fmt: skip
    out, _ = p.communicate(timeout=60)
    assert p.returncode == 2 and "gripper-L: target 950 µL is outside" in out
    assert "880 µL" in out
    p = procs.start("actuate", "--target", "gripper-L", "--connect", hub)
    out, _ = p.communicate(timeout=60)
    assert p.returncode == 2 and "expected POUCH=UL" in out


def test_the_reference_slows_near_the_target_over_the_approach_time():
    from rt_estimator.plant.control import _ramp

    c = ControlConfig(ramp_ul_s=100.0, approach_s=5.0)
    assert _ramp(0.0, 1000.0, 1.0, c) == 100.0  # far: the ramp
    assert _ramp(900.0, 1000.0, 1.0, c) == 920.0  # 100 µL left over 5 s
    assert _ramp(995.0, 1000.0, 1.0, c) == 1000.0  # at least a tenth of the ramp: arrives
    assert _ramp(1000.0, 500.0, 1.0, c) == 900.0  # down alike
    assert _ramp(900.0, 1000.0, 1.0, ControlConfig(ramp_ul_s=100.0)) == 1000.0  # off
