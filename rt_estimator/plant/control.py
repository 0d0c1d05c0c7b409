"""Closed-loop volume control: hold a pouch at a target volume from the estimator's predictions.

The plant is slow, delayed and hysteretic, so a thermostat on the measured volume
(:class:`Thermostat`, the baseline) overshoots. :class:`Predictive` is a predictive PI
controller in the spirit of a Smith predictor: proportional on the filtered prediction
``horizon_s`` ahead, integral on the measured volume (it learns each pouch's holding
duty), a reference ramped towards a new target. Both are decision sources for the
:class:`.actuator.Actuator`, which keeps all the heater safety. ``docs/control.md``
explains the design and the numbers.
"""

from __future__ import annotations

import logging
import math
import threading
from typing import ClassVar, NamedTuple

import msgspec
import numpy as np

from ..bus.messages import ControlState, Estimate
from ..core.seeds import derive_rng
from .schedule import Decision

__all__ = [
    "CONTROLLERS",
    "ControlConfig",
    "Controller",
    "Predictive",
    "RandomDuty",
    "StepResponse",
    "Thermostat",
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
            unknown = est.volume_ul is None or any(p.volume_ul is None for p in est.predictions)
            if est.flags.warming_up or est.flags.gap or unknown:
                status, duty = "invalid", 0.0  # no volume to act on: unknown is not a number
                self.reset()
                est = _as_zero(est) if unknown else est
            elif target is None:
                status, duty = "released", 0.0
                self.reset()
            else:
                status, duty = "tracking", self._duty(target, est, t_s)
            if duty > 0 and est.predictions[0].volume_ul > self.config.cutoff_ul:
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


def _as_zero(est: Estimate) -> Estimate:
    """An estimate without volumes (its pouch's sign or rest pending), with 0 in their place
    for the ControlState's numbers (its status says they are not measurements)."""
    preds = [msgspec.structs.replace(p, height_mm=0.0, volume_ul=0.0) for p in est.predictions]
    return msgspec.structs.replace(est, height_mm=0.0, volume_ul=0.0, predictions=preds)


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
