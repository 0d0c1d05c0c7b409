"""Closed-loop volume control: hold a pouch at a target volume from the estimator's predictions.

The plant is slow, delayed and hysteretic: from rest a pouch starts to inflate 5–9 s
after its heater comes on, keeps inflating for up to a second after it goes off, and
the Peltier plate stores enough heat to inflate it fully, so by the time the measured
volume reaches a target the heat that will overshoot it is already in the plate. A
thermostat on the measured volume (:class:`Thermostat`, the baseline) therefore
overshoots on the way up and, having let the liquid cool, undershoots on the way down.

:class:`Predictive` acts on what the estimator says the volume *will* be. It is a
predictive PI controller, in the spirit of a Smith predictor:

- the proportional term acts on the model's prediction ``horizon_s`` ahead (the longest
  horizon by default), filtered over ``filter_s`` because a single frame's prediction
  carries the capture noise;
- the integral term learns the pouch's *holding duty* (the heater power at which
  evaporation balances the losses, ≈ 0.7–0.85 on the twin, different for every pouch)
  from the *measured* volume, which is unbiased where the prediction may not be (the
  integral averages its noise away);
- the reference moves towards a new target at ``ramp_ul_s`` at most, about as fast as
  a pouch inflates without storing heat it cannot take back; this, not a higher gain,
  is what removes the overshoot (a 3 s prediction cannot see the whole 6–9 s lag);
- the duty is continuous in [0, 1] and changes every ``period_s``, so the heater input
  the model sees stays like the random duty levels it was trained on (:class:`RandomDuty`;
  a model trained only on the paper's on/off schedule predicts a large inflation every
  time the heater comes on, and a controller that follows it oscillates).

Both controllers are :class:`~rt_estimator.actuator.DecisionSource`\\ s: the
:class:`~rt_estimator.actuator.Actuator` keeps all the heater safety (heartbeat,
maximum on-time, OFF on every exit). What only a controller can know is here, in
:class:`Controller`: the heater is OFF while there is no target, while estimates are
flagged invalid (warming up, gap), when none has arrived for ``timeout_s`` (an estimator
that died or restarted), and whenever the volume is above ``cutoff_ul``. A target outside
the reachable range ``[min_ul, max_ul]`` is refused with a message saying why.

:func:`simulate_closed_loop` runs twin → estimator → controller → actuator frame by frame
without a bus, much faster than real time, with the same classes as the live system;
:func:`run_control` runs the controllers live on Zenoh (``rt-estimator actuate
--target-volume``, ``rt-estimator grasp``).
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import ClassVar, NamedTuple

import msgspec
import numpy as np
import zenoh

from .actuator import Actuator, Decision, derive_rng, run_actuators
from .bus import key
from .capture import CaptureParams, marker_frame
from .config import EstimatorConfig
from .estimator import Estimator
from .messages import ControlState, Estimate, MessageError, Target, Truth, decode, encode
from .model import Model
from .twin import PouchParams, Twin

__all__ = [
    "CONTROLLERS",
    "ClosedLoopRun",
    "ControlConfig",
    "ControlTrace",
    "Controller",
    "Phase",
    "Predictive",
    "RandomDuty",
    "StepResponse",
    "Thermostat",
    "grasp_sequence",
    "run_control",
    "simulate_closed_loop",
    "step_response",
]

log = logging.getLogger(__name__)

_OFF = Decision(False, 0.0, "control")


class ControlConfig(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """How a controller behaves. The defaults were tuned on the twin (bench/bench_control.py)."""

    min_ul: float = 100.0
    """Smallest target: below it the capture noise (≈ 180 µL per frame) swamps the volume."""
    max_ul: float = 2200.0
    """Largest target: 88 % of the smallest pouch's saturation (2.7 mm ≈ 2490 µL), where
    the film's tension has not yet flattened the response to heat."""
    cutoff_ul: float = 2600.0
    """Heater off whenever the current volume (the shortest horizon's estimate) is above this."""
    timeout_s: float = 1.0
    """Heater off when no valid estimate has arrived for this long."""
    period_s: float = 0.25
    """The duty changes at most this often."""
    # predictive
    horizon_s: float | None = None
    """Act on the prediction this far ahead (the nearest horizon; None: the longest)."""
    filter_s: float = 0.25
    span_ul: float = 1000.0
    """Proportional band: a predicted error of this many µL moves the duty by 1."""
    integral_per_ul_s: float = 5e-5
    """Integral gain: duty per µL of measured error per second."""
    hold_duty: float = 0.72
    """First guess of the holding duty, before the integral has learned the pouch's."""
    ramp_ul_s: float = 30.0
    """The reference moves at most this fast towards a new target (0: jumps)."""
    # thermostat
    band_ul: float = 0.0
    """Thermostat hysteresis: on below target − band/2, off above target + band/2."""

    def __post_init__(self) -> None:
        if not 0 <= self.min_ul <= self.max_ul <= self.cutoff_ul:
            raise ValueError("need 0 <= min_ul <= max_ul <= cutoff_ul")
        positive = ("timeout_s", "period_s", "filter_s", "span_ul")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not (0 <= self.hold_duty <= 1 and self.ramp_ul_s >= 0 and self.band_ul >= 0):
            raise ValueError("need 0 <= hold_duty <= 1, ramp_ul_s >= 0 and band_ul >= 0")


class Controller:
    """One pouch's volume controller: Estimates in, heater decisions out.

    Thread-safe: estimates (:meth:`observe`), targets (:meth:`set_target`) and the
    actuator's :meth:`decide` may come from different threads. Times are seconds on
    one clock shared with the actuator.
    """

    name: ClassVar[str]

    def __init__(
        self, pouch: str, config: ControlConfig | None = None, target_ul: float | None = None
    ) -> None:
        self.pouch = pouch
        self.config = config or ControlConfig()
        self.target_ul: float | None = None
        self.state: ControlState | None = None
        self._lock = threading.Lock()
        self._decision = _OFF
        self._valid_s = -math.inf
        self._timed_out = False
        if target_ul is not None:
            self.set_target(target_ul)

    def check_target(self, volume_ul: float | None) -> None:
        """Raise ValueError, saying why, for a target the pouch cannot reach."""
        c = self.config
        if volume_ul is not None and not c.min_ul <= volume_ul <= c.max_ul:
            raise ValueError(
                f"{self.pouch}: target {volume_ul:g} µL is outside the reachable range "
                f"{c.min_ul:g}–{c.max_ul:g} µL (the capture noise below, the film's "
                "saturation above; see ControlConfig.min_ul/max_ul)"
            )

    def set_target(self, volume_ul: float | None) -> None:
        """Steer to ``volume_ul`` µL from now on; None releases (heater off)."""
        self.check_target(volume_ul)
        with self._lock:
            self.target_ul = volume_ul

    def refused(self, t_ns: int, note: str) -> ControlState:
        """The state to publish when a target was refused: as before, with the reason."""
        with self._lock:
            base = self.state or self._state(t_ns, 0.0, 0.0, 0.0, 0.0, "released")
            return msgspec.structs.replace(base, t_ns=t_ns, status="refused", note=note)

    def observe(self, est: Estimate, t_s: float) -> ControlState:
        """Take one estimate (arrived at ``t_s``); the decision and state it leads to."""
        with self._lock:
            target = self.target_ul
            if est.flags.warming_up or est.flags.gap:
                status, duty = "invalid", 0.0
                self.reset()
            elif target is None:
                status, duty = "released", 0.0
                self.reset()
            else:
                status, duty = "tracking", self._duty(target, est, t_s)
            if est.predictions[0].volume_ul > self.config.cutoff_ul and duty > 0:
                status, duty = "over_volume", 0.0
            if status != "invalid":
                self._valid_s = t_s
                if self._timed_out:
                    log.info("%s: estimates again", self.pouch)
                    self._timed_out = False
            self._decision = Decision(duty > 0, duty, "control") if duty > 0 else _OFF
            predicted, horizon_s = self._prediction(est)
            self.state = self._state(est.t_ns, est.volume_ul, predicted, horizon_s, duty, status)
            return self.state

    def decide(self, t_s: float) -> Decision:
        with self._lock:
            if t_s - self._valid_s <= self.config.timeout_s:
                return self._decision
            if not self._timed_out and math.isfinite(self._valid_s):
                log.warning(
                    "%s: no valid estimate for %.1f s: heater off",
                    self.pouch,
                    self.config.timeout_s,
                )
                self._timed_out = True
                self.reset()
            return _OFF

    def next_change(self, t_s: float) -> float:
        return t_s + self.config.period_s

    # ---- what a controller decides ----------------------------------------------------------

    def _duty(self, target: float, est: Estimate, t_s: float) -> float:
        raise NotImplementedError

    def _prediction(self, est: Estimate) -> tuple[float, float]:
        """The volume the decision rests on, and how far ahead it is (s)."""
        return est.volume_ul, 0.0

    def _reference(self) -> float | None:
        return self.target_ul

    def reset(self) -> None:
        """Forget the transient state (estimates stopped or went invalid); keep what was learned."""

    def _state(self, t_ns, measured, predicted, horizon_s, duty, status) -> ControlState:
        target = self.target_ul
        return ControlState(
            pouch=self.pouch,
            t_ns=t_ns,
            controller=self.name,
            status=status,
            target_ul=target,
            reference_ul=self._reference() if target is not None else None,
            measured_ul=measured,
            predicted_ul=predicted,
            horizon_s=horizon_s,
            error_ul=target - predicted if target is not None else 0.0,
            duty=duty,
            heater_on=duty > 0,
        )


class Thermostat(Controller):
    """The baseline: full heat below the target, none above, on the measured volume."""

    name = "thermostat"

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self._on = False

    def _duty(self, target: float, est: Estimate, t_s: float) -> float:
        half = self.config.band_ul / 2
        if est.volume_ul < target - half:
            self._on = True
        elif est.volume_ul > target + half:
            self._on = False
        return 1.0 if self._on else 0.0


class Predictive(Controller):
    """Predictive PI on the estimator's predicted volume (see the module docstring)."""

    name = "predictive"

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self.hold = self.config.hold_duty
        """The learned holding duty (the integral term)."""
        self.reset()

    def reset(self) -> None:
        self._ahead: float | None = None
        self._ref: float | None = None  # where it steers now: a ramp towards the target
        self._last_s = -math.inf
        self._tick_s = -math.inf
        self._measured_sum, self._measured_n = 0.0, 0
        self._duty_now = 0.0

    def _horizon(self, est: Estimate) -> int:
        want = self.config.horizon_s
        if want is None:
            return len(est.predictions) - 1
        return min(
            range(len(est.predictions)), key=lambda i: abs(est.predictions[i].horizon_s - want)
        )

    def _prediction(self, est: Estimate) -> tuple[float, float]:
        p = est.predictions[self._horizon(est)]
        return (self._ahead if self._ahead is not None else p.volume_ul), p.horizon_s

    def _reference(self) -> float | None:
        return self._ref

    def _duty(self, target: float, est: Estimate, t_s: float) -> float:
        c = self.config
        ahead = est.predictions[self._horizon(est)].volume_ul
        first = self._ahead is None
        if first:
            self._ahead, self._tick_s = ahead, t_s
        else:
            self._ahead += min(1.0, (t_s - self._last_s) / c.filter_s) * (ahead - self._ahead)
        self._last_s = t_s
        self._measured_sum += est.volume_ul
        self._measured_n += 1
        if self._ref is None:
            self._ref = max(0.0, est.predictions[0].volume_ul) if c.ramp_ul_s else target
        dt = t_s - self._tick_s
        if dt < c.period_s and not first:
            return self._duty_now
        self._tick_s = t_s
        step = c.ramp_ul_s * dt if c.ramp_ul_s else math.inf
        self._ref = float(np.clip(target, self._ref - step, self._ref + step))
        raw = self.hold + (self._ref - self._ahead) / c.span_ul
        measured = self._measured_sum / self._measured_n
        self._measured_sum, self._measured_n = 0.0, 0
        if self._ref == target and 0 < raw < 1:  # no windup on a ramp or against a limit
            self.hold = min(
                1.0, max(0.0, self.hold + c.integral_per_ul_s * (target - measured) * dt)
            )
        self._duty_now = round(min(1.0, max(0.0, raw)), 2)
        return self._duty_now


CONTROLLERS: dict[str, type[Controller]] = {"predictive": Predictive, "thermostat": Thermostat}


# ---- training data for a control model ---------------------------------------------------------


class RandomDuty:
    """Random duty levels held for random times (seeded): training data for a control model.

    A controller holds a duty between 0 and 1 for seconds at a time; the paper's
    schedule only switches between 0 and 1. A model meant for control must have seen
    the inputs it will get, so its training recordings follow this source
    (``twin.record_offline(..., schedules={p: RandomDuty(seed, p)})``): a quarter of
    the stretches off, a sixth at full power, the rest uniform in ``levels`` (where the
    twin's pouches hold a volume). Every ``cycle_every`` stretches start a new
    ``cycle``, so training can split the recording into segments.
    """

    def __init__(
        self,
        seed: int,
        pouch: str = "",
        *,
        hold_s: tuple[float, float] = (2.0, 15.0),
        levels: tuple[float, float] = (0.55, 1.0),
        n: int = 4000,
        cycle_every: int = 8,
    ) -> None:
        rng = derive_rng(seed, "duty", pouch)
        self._ends = np.cumsum(rng.uniform(*hold_s, n))
        kind = rng.uniform(size=n)
        level = np.round(rng.uniform(*levels, n), 2)
        self._duty = np.where(kind < 0.25, 0.0, np.where(kind < 0.4, 1.0, level))
        self._cycle_every = cycle_every

    def _index(self, t_s: float) -> int:
        return int(np.searchsorted(self._ends, t_s + 1e-6, side="right"))

    def decide(self, t_s: float) -> Decision | None:
        i = self._index(t_s)
        if i >= len(self._ends):
            return None
        d = float(self._duty[i])
        return Decision(d > 0, d, "control", cycle=i // self._cycle_every)

    def next_change(self, t_s: float) -> float:
        i = self._index(t_s)
        return float(self._ends[i]) if i < len(self._ends) else math.inf


# ---- measuring a step response ---------------------------------------------------------------


class StepResponse(NamedTuple):
    """How the volume answered one step of the target (percentages of the step or target)."""

    target_ul: float
    overshoot_pct: float
    """Beyond the target, in % of the step (an undershoot for a step down)."""
    settling_s: float
    """From the step until the volume stays within ±``tolerance`` of the target (inf: never)."""
    band_pct: tuple[float, float]
    """Lowest and highest volume over the last ``steady_s`` of the step, in % of the target."""


def step_response(
    t_s: np.ndarray,
    volume_ul: np.ndarray,
    start_s: float,
    end_s: float,
    target_ul: float,
    *,
    tolerance: float = 0.10,
    steady_s: float = 20.0,
) -> StepResponse:
    """Overshoot, settling time and steady band of the step to ``target_ul`` at ``start_s``."""
    before = volume_ul[t_s < start_s]
    if before.size == 0:
        raise ValueError("need the volume before the step")
    v0 = float(np.mean(before[-12:]))
    m = (t_s >= start_s) & (t_s < end_s)
    t, y = t_s[m], volume_ul[m]
    if t.size == 0 or t[-1] - t[0] < steady_s:
        raise ValueError(f"the step at {start_s:g} s is shorter than steady_s = {steady_s:g} s")
    beyond = (y.max() - target_ul) if target_ul >= v0 else (target_ul - y.min())
    overshoot = 100.0 * max(0.0, beyond) / max(abs(target_ul - v0), 1e-9)
    out = np.nonzero(np.abs(y - target_ul) > tolerance * target_ul)[0]
    if out.size == 0:
        settling = 0.0
    elif out[-1] == y.size - 1:
        settling = math.inf
    else:
        settling = float(t[out[-1] + 1] - start_s)
    last = y[t >= t[-1] - steady_s]
    band = (
        100.0 * (last.min() - target_ul) / target_ul,
        100.0 * (last.max() - target_ul) / target_ul,
    )
    return StepResponse(target_ul, overshoot, settling, band)


# ---- the offline closed loop -------------------------------------------------------------------


@dataclass
class ClosedLoopRun:
    """One pouch under closed-loop control, frame by frame."""

    t_s: np.ndarray
    target_ul: np.ndarray
    """NaN while released."""
    true_ul: np.ndarray
    measured_ul: np.ndarray
    predicted_ul: np.ndarray
    """NaN before the first estimate."""
    duty: np.ndarray
    """Heater duty applied from each frame to the next (after the actuator's safety)."""
    states: list[ControlState] = field(default_factory=list, repr=False)


def simulate_closed_loop(
    model: Model,
    params: PouchParams,
    controller: Controller,
    targets: Sequence[tuple[float, float | None]],
    duration_s: float,
    *,
    capture: CaptureParams | None = None,
    seed: int = 0,
    config: EstimatorConfig | None = None,
    t0_ns: int = 1_000_000_000_000,
    actuator: dict | None = None,
) -> ClosedLoopRun:
    """Twin → estimator → controller → actuator, frame by frame, without a bus.

    ``targets`` are (time s, volume µL or None) in time order. The frames and heater
    commands carry the same timestamps a live run would (capture and command times on
    one clock, the estimator's heater lookup included), so this is the live loop minus
    the transport, and runs ≈ 100× faster than real time.
    """
    pouch = controller.pouch
    twin = Twin(params, capture, seed=seed, pouch=pouch)
    est = Estimator(model, config)
    act = Actuator(pouch, controller, t0_ns=t0_ns, **(actuator or {}))
    rate = twin.capture.rate_hz
    n = round(duration_s * rate)
    frames_key = key(pouch, "markers")
    cols = {k: np.full(n, np.nan) for k in ("target", "true", "measured", "predicted", "duty")}
    states = []
    duty, ti = 0.0, 0
    for i in range(n):
        t = i / rate
        while ti < len(targets) and targets[ti][0] <= t:
            controller.set_target(targets[ti][1])
            ti += 1
        markers = twin.step(duty)
        cols["true"][i], cols["duty"][i] = twin.volume_ul, duty
        t_ns = t0_ns + round(t * 1e9) + twin.jitter_ns
        out = est.process(frames_key, encode(marker_frame(pouch, i, t_ns, markers)))
        if isinstance(out, Estimate):
            s = controller.observe(out, t)
            states.append(s)
            cols["measured"][i], cols["predicted"][i] = s.measured_ul, s.predicted_ul
        if controller.target_ul is not None:
            cols["target"][i] = controller.target_ul
        for cmd in act.poll(t):
            duty = cmd.level
            est.heater.add(pouch, cmd.t_ns, duty)
    return ClosedLoopRun(
        np.arange(n) / rate,
        cols["target"],
        cols["true"],
        cols["measured"],
        cols["predicted"],
        cols["duty"],
        states,
    )


# ---- live ----------------------------------------------------------------------------------------


@dataclass
class ControlTrace:
    """What a live controller saw and did, for plots: its states, and the twin's truth if any."""

    states: list[ControlState] = field(default_factory=list)
    truth: list[tuple[int, float]] = field(default_factory=list)
    """(t_ns, true volume µL) from ``lpm/<pouch>/truth``."""


def _receive(sub, handle: Callable[[bytes], None]) -> None:
    """Hand every sample's payload to ``handle`` until the session closes."""
    while True:
        try:
            sample = sub.recv()
        except zenoh.ZError:
            return
        try:
            handle(sample.payload.to_bytes())
        except Exception:  # a bad message or a bug must not stop the heater's safety
            log.exception("handling a message on %s failed", sample.key_expr)


def run_control(
    session: zenoh.Session,
    controllers: Sequence[Controller],
    stop: threading.Event,
    *,
    actuator: dict | None = None,
    traces: dict[str, ControlTrace] | None = None,
) -> None:
    """Run ``controllers`` live until ``stop``: estimates and targets in, heater and state out.

    Each pouch's estimates (``lpm/<pouch>/estimate``) and targets (``lpm/<pouch>/target``)
    are received in their own threads from ring channels (never in a Zenoh callback);
    each estimate updates the controller and publishes its :class:`ControlState` on
    ``lpm/<pouch>/control``. The heaters are driven by :func:`run_actuators` with the
    controllers as decision sources, so the safety and the final OFF are the schedule
    mode's. ``traces``, if given, collects states (and truth) per pouch for a plot.
    """
    t0 = time.monotonic()

    def clock() -> float:
        return time.monotonic() - t0

    def on_estimate(c: Controller, pub, trace: ControlTrace | None) -> Callable[[bytes], None]:
        def handle(payload: bytes) -> None:
            est = decode(Estimate, payload)
            if est.pouch != c.pouch:
                raise MessageError(f"estimate of {est.pouch!r} on {c.pouch!r}'s key")
            state = c.observe(est, clock())
            pub.put(encode(state))
            if trace is not None:
                trace.states.append(state)

        return handle

    def on_target(c: Controller, pub) -> Callable[[bytes], None]:
        def handle(payload: bytes) -> None:
            try:
                target = decode(Target, payload)
                if target.pouch != c.pouch:
                    raise MessageError(f"target for {target.pouch!r} on {c.pouch!r}'s key")
                c.set_target(target.volume_ul)
            except ValueError as exc:  # MessageError is one
                log.warning("refused target: %s", exc)
                pub.put(encode(c.refused(time.time_ns(), str(exc))))
                return
            log.info(
                "%s: target %s",
                c.pouch,
                f"{target.volume_ul:g} µL" if target.volume_ul is not None else "released",
            )

        return handle

    def on_truth(trace: ControlTrace) -> Callable[[bytes], None]:
        def handle(payload: bytes) -> None:
            t = decode(Truth, payload)
            trace.truth.append((t.t_ns, t.volume_ul))

        return handle

    ring = zenoh.handlers.RingChannel
    jobs = []
    for c in controllers:
        pub = session.declare_publisher(key(c.pouch, "control"))
        trace = traces.setdefault(c.pouch, ControlTrace()) if traces is not None else None
        jobs.append(
            (
                session.declare_subscriber(key(c.pouch, "estimate"), ring(16)),
                on_estimate(c, pub, trace),
            )
        )
        jobs.append(
            (session.declare_subscriber(key(c.pouch, "target"), ring(16)), on_target(c, pub))
        )
        if trace is not None:
            jobs.append(
                (session.declare_subscriber(key(c.pouch, "truth"), ring(256)), on_truth(trace))
            )
    for sub, handle in jobs:
        threading.Thread(target=_receive, args=(sub, handle), daemon=True).start()
    actuators = [
        Actuator(c.pouch, c, t0_ns=time.time_ns(), **(actuator or {})) for c in controllers
    ]
    run_actuators(session, actuators, stop, clock)


def controllers_from_args(args: argparse.Namespace) -> list[Controller]:
    """The controllers of ``actuate --target-volume`` / ``grasp`` (ValueError: a bad target)."""
    over = {
        k: v
        for k, v in (
            ("min_ul", args.min_volume),
            ("max_ul", args.max_volume),
            ("timeout_s", args.timeout),
        )
        if v is not None
    }
    config = ControlConfig(**over)
    kind = CONTROLLERS[args.controller]
    return [kind(p, config, args.target_volume) for p in args.pouch]


def main(args: argparse.Namespace, stop: threading.Event) -> int:
    """``rt-estimator actuate --target-volume V``: hold the pouches at V µL until ``stop``."""
    from .bus import open_session, options_from_args

    controllers = controllers_from_args(args)
    with open_session(options_from_args(args)) as session:
        log.info(
            "%s control of %s to %g µL",
            args.controller,
            ", ".join(c.pouch for c in controllers),
            args.target_volume,
        )
        run_control(session, controllers, stop, actuator=_actuator_args(args))
    log.info("heaters off, stopped")
    return 0


def _actuator_args(args: argparse.Namespace) -> dict:
    return {"max_on_s": args.max_on, "heartbeat_s": args.heartbeat, "cooldown_s": args.cooldown}


# ---- the gripper ---------------------------------------------------------------------------------


class Phase(NamedTuple):
    """A stretch of a grasp: ``close``, ``hold`` or ``release``, in wall-clock ns."""

    name: str
    start_ns: int
    end_ns: int


def grasp_sequence(
    controllers: Sequence[Controller],
    target_ul: float,
    stop: threading.Event,
    *,
    hold_s: float,
    close_timeout_s: float = 90.0,
    release_s: float = 15.0,
    tolerance: float = 0.10,
) -> list[Phase]:
    """Close every finger on ``target_ul``, hold ``hold_s``, release; then set ``stop``.

    The hold starts when every finger has finished its ramp and its predicted volume is
    within ``tolerance`` of the target (or after ``close_timeout_s``, with a warning):
    the object is gripped when both fingers are there, not when the command was given.
    """
    phases: list[Phase] = []

    def closed() -> bool:
        states = [c.state for c in controllers]
        return all(
            s is not None
            and s.status == "tracking"
            and s.reference_ul == target_ul
            and abs(s.error_ul) <= tolerance * target_ul
            for s in states
        )

    try:
        for c in controllers:
            c.set_target(target_ul)
        start = time.time_ns()
        deadline = time.monotonic() + close_timeout_s
        while not closed() and time.monotonic() < deadline and not stop.wait(0.1):
            pass
        if stop.is_set():
            return phases
        if not closed():
            log.warning(
                "the fingers did not reach %g µL in %g s: holding anyway",
                target_ul,
                close_timeout_s,
            )
        phases.append(Phase("close", start, start := time.time_ns()))
        if stop.wait(hold_s):
            return phases
        phases.append(Phase("hold", start, start := time.time_ns()))
        for c in controllers:
            c.set_target(None)
        stop.wait(release_s)
        phases.append(Phase("release", start, time.time_ns()))
        return phases
    finally:
        stop.set()


def main_grasp(args: argparse.Namespace, stop: threading.Event) -> int:
    """``rt-estimator grasp``: both fingers to one volume, hold, release, plot."""
    from .bus import open_session, options_from_args
    from .plots import plot_control

    target = args.target_volume
    args.target_volume = None  # the sequence sets it, once the bus is up
    controllers = controllers_from_args(args)
    for c in controllers:
        c.check_target(target)
    traces: dict[str, ControlTrace] = {}
    phases: list[Phase] = []

    def sequence() -> None:
        phases.extend(
            grasp_sequence(
                controllers,
                target,
                stop,
                hold_s=args.hold,
                close_timeout_s=args.close_timeout,
                release_s=args.release,
            )
        )

    with open_session(options_from_args(args)) as session:
        worker = threading.Thread(target=sequence, daemon=True)
        worker.start()
        run_control(session, controllers, stop, actuator=_actuator_args(args), traces=traces)
        worker.join(5)
    if not any(t.states for t in traces.values()):
        print("error: no estimates arrived: is the estimator running?", file=sys.stderr)
        return 1
    title = f"grasp: {', '.join(traces)} to {target:g} µL, held {args.hold:g} s ({args.controller})"
    print(plot_control(traces, args.output, phases=phases, title=title))
    return 0


def main_target(args: argparse.Namespace) -> int:
    """``rt-estimator target``: send each pouch's controller a Target and say whether it took it."""
    from .bus import open_session, options_from_args

    volume = None if args.volume == "release" else float(args.volume)
    failed = 0
    with open_session(options_from_args(args)) as session:
        for p in args.pouch:
            pub = session.declare_publisher(key(p, "target"))
            answers = session.declare_subscriber(key(p, "control"), zenoh.handlers.RingChannel(64))
            deadline = time.monotonic() + args.wait
            while not pub.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.05)
            sent = time.time_ns()
            pub.put(encode(Target(pouch=p, t_ns=sent, volume_ul=volume)))
            answer = None
            while answer is None and time.monotonic() < deadline + 2.0:
                sample = answers.try_recv()
                if sample is None:
                    time.sleep(0.02)
                    continue
                state = decode(ControlState, sample.payload.to_bytes())
                if state.status == "refused" and state.t_ns >= sent:
                    answer = f"refused: {state.note}"
                elif state.target_ul == volume and state.status != "refused":
                    answer = (
                        f"{state.status}, target {volume if volume is None else f'{volume:g} µL'}"
                    )
            if answer is None or answer.startswith("refused"):
                failed += 1
            print(f"{p}: {answer or 'no controller answered'}")
    return 1 if failed else 0
