"""Closed-loop volume control: the controllers' rules, the offline loop, and the live loop."""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from rt_estimator.bus.keys import key
from rt_estimator.bus.messages import (
    ControlState,
    Estimate,
    Flags,
    HeaterCommand,
    Prediction,
    Truth,
    decode,
)
from rt_estimator.estimation.config import EstimatorConfig
from rt_estimator.offline.closed_loop import simulate_closed_loop
from rt_estimator.plant.control import (
    ControlConfig,
    Predictive,
    Thermostat,
    step_response,
)
from rt_estimator.services.controller import ControlTrace, grasp_sequence

from .harness import ROOT, wait_for

CONTROL_MODEL = ROOT / "recordings" / "control.npz"
needs_model = pytest.mark.skipif(
    not CONTROL_MODEL.exists(), reason="no recordings/control.npz (bench/bench_control.py model)"
)


def estimate(volume: float, ahead: float | None = None, *, t_ns: int = 1, **flags) -> Estimate:
    """An estimate of pouch "p": ``volume`` now and ``ahead`` (default: the same) in 3 s."""
    preds = [
        Prediction(
            horizon_frames=h,
            horizon_s=h / 120,
            markers=[(0.0, 0.0, 0.0)] * 5,
            height_mm=0.0,
            volume_ul=v,
        )
        for h, v in ((1, volume), (360, volume if ahead is None else ahead))
    ]
    return Estimate(
        pouch="p",
        seq=0,
        t_ns=t_ns,
        publish_ns=t_ns,
        model_id="m",
        height_mm=0.0,
        volume_ul=volume,
        predictions=preds,
        flags=Flags(**flags),
    )


# ---- the rules every controller keeps ----------------------------------------------------------


@pytest.mark.parametrize("volume", [5000.0, 20.0, -1.0])
def test_a_target_outside_the_reachable_range_is_refused_and_the_old_one_kept(volume):
    c = Predictive("p", ControlConfig(min_ul=100, max_ul=2200), target_ul=800)
    with pytest.raises(ValueError, match=r"outside the reachable range 100–2200 µL"):
        c.set_target(volume)
    assert c.target_ul == 800
    with pytest.raises(ValueError, match="reachable range"):
        Thermostat("p", target_ul=volume)


def test_the_reachable_range_is_configurable():
    c = Thermostat("p", ControlConfig(min_ul=50, max_ul=2500))
    c.set_target(2400)
    assert c.target_ul == 2400
    with pytest.raises(ValueError, match="min_ul <= max_ul"):
        ControlConfig(min_ul=900, max_ul=800)


@pytest.mark.parametrize("kind", [Predictive, Thermostat])
def test_heater_off_while_released_invalid_late_or_over_the_cutoff(kind):
    c = kind("p", ControlConfig(timeout_s=1.0, max_ul=1500, cutoff_ul=2000), target_ul=1000)
    assert c.decide(0.0).on is False  # nothing heard yet
    state = c.observe(estimate(100.0), 0.0)
    assert state.status == "tracking" and state.heater_on and c.decide(0.1).on
    for flags in ({"warming_up": True}, {"gap": True}):
        assert c.observe(estimate(100.0, **flags), 0.2).status == "invalid"
        assert c.decide(0.2).on is False
    c.observe(estimate(100.0), 0.3)
    assert c.decide(0.3).on
    assert c.decide(1.2).on and c.decide(1.31).on is False  # the estimates stopped
    s = c.observe(estimate(2100.0, 0.0), 1.4)  # above the cut-off: off, whatever it wanted
    assert s.status == ("over_volume" if kind is Predictive else "tracking")
    assert c.decide(1.4).on is False
    c.set_target(None)
    s = c.observe(estimate(100.0), 1.5)
    assert s.status == "released" and s.target_ul is None and c.decide(1.5).on is False


def test_the_thermostat_is_bang_bang_on_the_measured_volume():
    c = Thermostat("p", ControlConfig(band_ul=100), target_ul=1000)
    duties = [
        c.observe(estimate(v, 0.0), i * 0.01).duty
        for i, v in enumerate((900, 960, 1040, 1060, 1000, 940, 960))
    ]
    assert duties == [1, 1, 1, 0, 0, 1, 1]
    assert c.state.predicted_ul == 960 and c.state.horizon_s == 0  # it ignores the prediction


def test_the_predictive_controller_acts_on_the_prediction_and_ramps_the_reference():
    cfg = ControlConfig(period_s=0.25, ramp_ul_s=100, span_ul=1000, hold_duty=0.7)
    c = Predictive("p", cfg, target_ul=1000)
    s = c.observe(estimate(0.0, 0.0), 0.0)
    assert s.reference_ul == 0.0 and s.duty == 0.7 and s.horizon_s == 3.0
    t, states = 0.0, []
    while t < 2.0:
        t += 1 / 120
        states.append(c.observe(estimate(0.0, 0.0), t))
    duties = [s.duty for s in states]
    changes = [i for i in range(1, len(duties)) if duties[i] != duties[i - 1]]
    assert np.all(np.diff(changes) >= 0.25 * 120 - 1)  # the duty changes at most every period
    assert states[-1].reference_ul == pytest.approx(200.0, abs=30)  # 100 µL/s for ≈ 2 s
    assert 0.85 <= duties[-1] <= 0.95  # hold + (reference − predicted) / span
    # The same present, but a prediction of overshoot: the heater goes off.
    for _ in range(60):
        t += 1 / 120
        s = c.observe(estimate(150.0, 1400.0), t)
    assert s.duty == 0 and s.predicted_ul > 1000 > s.measured_ul and s.error_ul < 0


# ---- measuring ---------------------------------------------------------------------------------


def test_step_response_measures_overshoot_settling_and_band():
    t = np.arange(0, 60, 0.01)
    rise = np.where(t < 10, 0.0, 1 - np.exp(-(t - 10) / 4) * np.cos(0.5 * (t - 10)))
    r = step_response(t, 1000 * rise, 10.0, 60.0, 1000.0)
    assert (
        r.overshoot_pct == pytest.approx(100 * (rise.max() - 1), rel=1e-6) and r.overshoot_pct > 10
    )
    last_out = t[(t >= 10) & (np.abs(1000 * rise - 1000) > 100)].max()
    assert r.settling_s == pytest.approx(last_out + 0.01 - 10, abs=1e-6)
    assert -1 < r.band_pct[0] <= r.band_pct[1] < 1
    down = step_response(t, 1000 - 500 * rise, 10.0, 60.0, 500.0)
    assert down.overshoot_pct == pytest.approx(r.overshoot_pct, rel=1e-6)
    never = step_response(t, np.zeros_like(t), 10.0, 60.0, 500.0)
    assert never.settling_s == np.inf and never.band_pct == (-100.0, -100.0)


# ---- the offline closed loop -------------------------------------------------------------------


@needs_model
def test_offline_the_predictive_controller_overshoots_far_less_than_the_thermostat():
    from rt_estimator.core.model import load_model
    from rt_estimator.plant.twin import draw_pouch

    model = load_model(CONTROL_MODEL)
    steps = [(3.0, 1000.0), (78.0, 500.0)]
    # Commissioned (the twin's winding is the paper's: the sign is stated), it steers.
    told = EstimatorConfig(orientation="+1")
    result = {}
    for kind in (Predictive, Thermostat):
        run = simulate_closed_loop(
            model, draw_pouch(3, "finger"), kind("finger"), steps, 150.0, seed=3, config=told
        )
        result[kind.name] = [
            step_response(run.t_s, run.true_ul, a, b, v)
            for (a, v), b in zip(steps, (78.0, 150.0), strict=True)
        ]
        assert run.states[0].status == "invalid" and run.duty[:120].max() == 0  # warming up
    for pred, thermo in zip(result["predictive"], result["thermostat"], strict=True):
        assert pred.overshoot_pct <= 0.5 * thermo.overshoot_pct, (pred, thermo)
        assert pred.band_pct[0] >= -10 and pred.band_pct[1] <= 10, pred


@needs_model
def test_offline_an_uncommissioned_pouch_is_decided_by_one_exploratory_pulse_then_tracked():
    """No calibration file, no stated sign: the volume is null until a heating from rest
    decides the sign, and only the controller's bounded pulse can give that heating."""
    from rt_estimator.core.model import load_model
    from rt_estimator.plant.twin import draw_pouch

    model = load_model(CONTROL_MODEL)
    c = Predictive("finger")  # the defaults: what `actuate` runs without a calibration
    run = simulate_closed_loop(model, draw_pouch(3, "finger"), c, [(3.0, 1000.0)], 70.0, seed=3)
    st = run.states
    t = np.array([s.t_ns for s in st]) / 1e9 - 1000.0  # capture time since the start
    first = next(i for i, s in enumerate(st) if s.status == "tracking")
    undecided = [s for s in st[:first] if s.status == "undecided"]
    assert undecided and all(s.measured_ul is None for s in undecided)
    pulsed = [s for s in undecided if s.heater_on]
    assert pulsed and all(s.duty == 1.0 and "exploratory pulse 1" in s.note for s in pulsed)
    # one pulse within its bound (explore_s of full duty) decided the sign, then it tracks
    on_s = np.sum(run.duty[: round(t[first] * 120)] > 0) / 120
    assert on_s <= c.config.explore_s + 0.1 and st[-1].explore_count == 1
    assert st[first].undecided_count > 0 and t[first] < 3.0 + c.config.explore_every_s
    assert all(s.status == "tracking" for s in st[first:]), {s.status for s in st[first:]}
    assert run.true_ul.max() < 1150  # the pulse alone stays far below the cut-off
    tail = run.true_ul[-20 * 120 :]
    assert abs(tail.mean() - 1000) < 50, tail.mean()


def test_grasp_closes_holds_then_releases(tmp_path):
    from rt_estimator.viz.plots import plot_control

    fingers = [Thermostat(p) for p in ("L", "R")]
    stop, trace = threading.Event(), {p.pouch: ControlTrace() for p in fingers}

    def feed() -> None:  # every finger answers at once: it is at its target
        t = 0.0
        while not stop.is_set():
            t += 0.01
            for c in fingers:
                v = c.target_ul if c.target_ul is not None else 0.0
                trace[c.pouch].states.append(c.observe(estimate(v, t_ns=int(1e9 + t * 1e9)), t))
            time.sleep(0.01)

    threading.Thread(target=feed, daemon=True).start()
    phases = grasp_sequence(fingers, 600.0, stop, hold_s=0.3, release_s=0.2)
    assert [p.name for p in phases] == ["close", "hold", "release"] and stop.is_set()
    assert 0.25 < (phases[1].end_ns - phases[1].start_ns) / 1e9 < 1.0
    assert all(c.target_ul is None for c in fingers)
    out = plot_control(trace, tmp_path / "grasp.png", phases=phases, title="test")
    assert out.stat().st_size > 10_000


# ---- the live loop: real processes on a loopback bus ---------------------------------------------


class Listener:
    """Heater commands, control states and the twin's truth of one pouch, as they arrive."""

    def __init__(self, session, pouch: str) -> None:
        self.heater: list[tuple[float, HeaterCommand]] = []
        self.control: list[ControlState] = []
        self.truth: list[tuple[int, float]] = []
        ring = zenoh.handlers.RingChannel
        topics = (
            ("heater", HeaterCommand, self.heater),
            ("control", ControlState, self.control),
            ("truth", Truth, self.truth),
        )
        for topic, kind, out in topics:
            sub = session.declare_subscriber(key(pouch, topic), ring(1 << 15))
            threading.Thread(target=self._collect, args=(sub, kind, out), daemon=True).start()

    @staticmethod
    def _collect(sub, kind, out) -> None:
        while True:
            try:
                msg = decode(kind, sub.recv().payload.to_bytes())
            except zenoh.ZError:
                return
            if kind is HeaterCommand:
                out.append((time.monotonic(), msg))
            elif kind is Truth:
                out.append((msg.t_ns, msg.volume_ul))
            else:
                out.append(msg)


@needs_model
def test_live_loop_holds_the_target_refuses_the_unreachable_and_survives_an_estimator_death(
    sessions, hub, procs, tmp_path
):
    pouch, target = "finger", 600.0
    bus = sessions(listen=True)
    heard = Listener(bus, pouch)
    # The pouch's sign is stated (as commissioning would have found it: the twin's winding is
    # the paper's); the controller never heats a pouch whose sign is undecided.
    config = tmp_path / "est.toml"
    config.write_text('orientation = "+1"\n')
    est_args = ("run", "--model", str(CONTROL_MODEL), "--connect", hub, "--name", "ctl",
                "--config", str(config))  # fmt: skip
    procs.start("simulate", "--pouch", pouch, "--seed", "3", "--truth", "--connect", hub)
    est = procs.start(*est_args)
    procs.start("actuate", "--pouch", pouch, "--target-volume", str(target), "--connect", hub)
    # Long: on a clean checkout the estimator's first start compiles its kernels.
    tracking = wait_for(lambda: [s for s in heard.control if s.status == "tracking"], 180)
    seen = sorted({(s.status, s.note) for s in heard.control})
    assert tracking, f"the controller never received a valid estimate; it said {seen}"
    t0 = tracking[0].t_ns

    # One step from rest (the full sequence, beside a thermostat, is in bench/bench_control.py):
    # no large overshoot, and near the target at the end. Loose bounds: the machine is shared,
    # and one live step from rest has overshot by 0–26 % here.
    wait_for(lambda: heard.truth and heard.truth[-1][0] > t0 + 48e9, 90)
    t, v = np.array(heard.truth, dtype=np.float64).T
    after = t >= t0
    assert v[after].max() < 1.4 * target, f"overshoot {v[after].max() / target - 1:.0%}"
    end = t >= t0 + 40e9
    assert np.all(np.abs(v[end] - target) < 0.2 * target), v[end]
    assert heard.control[-1].horizon_s == 3.0

    # An unreachable target is refused on the bus (here from `rt-estimator target`, which
    # prints the controller's answer), and the controller keeps the old one.
    cli = procs.start("target", "5000", "--pouch", pouch, "--connect", hub)
    out, _ = cli.communicate(timeout=30)
    assert cli.returncode == 1 and "refused" in out and "reachable range 100–2200 µL" in out
    refused = [s for s in heard.control if s.status == "refused"]
    assert refused and "reachable range" in refused[0].note and refused[0].target_ul == target
    bus.put(key(pouch, "target"), b'{"pouch": "finger", "volume_ul": "lots"}')
    assert wait_for(lambda: len([s for s in heard.control if s.status == "refused"]) == 2, 10)
    assert heard.control[-1].target_ul == target

    # The estimator dies while the heater is on: the actuator turns it off within the timeout.
    wait_for(lambda: heard.heater and heard.heater[-1][1].on, 20)
    assert procs.stop(est, signal.SIGKILL, timeout=10) != 0
    killed = time.monotonic()
    off = wait_for(lambda: [at for at, c in heard.heater if at > killed and not c.on], 10)
    assert off and off[0] - killed < 1.0 + 1.5, "heater still on after the estimator died"
    time.sleep(1.0)
    assert not heard.heater[-1][1].on  # and it stays off (heartbeats say off)

    # A new estimator: the controller waits out its warm-up, then tracks again.
    n = len(heard.control)
    procs.start(*est_args)
    back = wait_for(lambda: [s for s in heard.control[n:] if s.status == "tracking"], 60)
    seen = [(s.status, s.note) for s in heard.control[n:]]
    assert back and any(s.status == "invalid" for s in heard.control[n:]), sorted(set(seen))


def test_the_cli_refuses_an_unreachable_target(procs, hub):
    p = procs.start("actuate", "--pouch", "p", "--target-volume", "4000", "--connect", hub)
    out, _ = p.communicate(timeout=30)
    assert p.returncode == 2 and "outside the reachable range" in out


def test_grasp_needs_a_target(procs):
    p = procs.start("grasp", "-o", str(Path("unused.png")))
    out, _ = p.communicate(timeout=30)
    assert p.returncode == 2 and "--target-volume" in out
