"""Closed-loop volume control: hold a pouch at a target volume from the estimator's predictions.

The plant is slow, delayed and hysteretic, so a thermostat on the measured volume
(:class:`Thermostat`, the baseline) overshoots. :class:`Predictive` is a predictive PI
controller in the spirit of a Smith predictor: proportional on the filtered prediction
``horizon_s`` ahead, integral on the measured volume (it learns each pouch's holding
duty), a reference ramped towards a new target. :class:`MPC` re-plans every period over
a few candidate duty plans, each rolled forward on a copy of the pouch's reservoir state
(:class:`.planner.Planner`), and takes the first step of the plan whose predicted volumes
follow the reference best. All are decision sources for the :class:`.actuator.Actuator`,
which keeps all the heater safety. ``docs/control.md`` explains the design and the numbers.

A controller never acts on a volume it does not know (DESIGN §16): while an estimate's
volume is null, or its orientation or rest is pending, the heater is off (status
``undecided``), but for a bounded exploratory pulse: a heating from rest is what decides a
sign, so without one an uncommissioned pouch would never be heated and never decided.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import ClassVar, NamedTuple

import msgspec
import numpy as np

from ..bus.messages import ControlState, Estimate
from .planner import Planner, constant_plans
from .schedule import Decision

__all__ = [
    "CONTROLLERS",
    "MPC",
    "ControlConfig",
    "Controller",
    "Predictive",
    "StepResponse",
    "Thermostat",
    "step_response",
]

log = logging.getLogger(__name__)

_OFF = Decision(False, 0.0, "control")

TWIN_MAX_UL = 2500.0
"""The largest volume of the smallest twin pouch (saturation at 2.7 mm ≈ 2490 µL): the limits'
basis when no calibration gives the pouch's own (``ControlConfig.tuned``)."""


EXPLORE_DELAY_S = 12.0
"""The response delay assumed without a calibration: the twin's, as commissioning measures it
(heater on at full duty to a height rise beyond the noise: 11.5–12.5 s,
``bench/results/commission.json``)."""


class ControlConfig(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """How a controller behaves. :meth:`tuned` derives the limits and gains from what
    commissioning measured of the pouch; the plain defaults are the twin's."""

    min_ul: float = 100.0
    """Smallest target: below it the capture noise (≈ 180 µL per frame) swamps the volume."""
    max_ul: float = 0.88 * TWIN_MAX_UL
    """Largest target: :data:`MAX_FRACTION` of the largest volume, where the film's tension
    has not yet flattened the response to heat."""
    cutoff_ul: float = 1.04 * TWIN_MAX_UL
    """Heater off whenever the current volume (the shortest horizon's estimate) is above this."""
    timeout_s: float = 0.9
    """Heater off when no valid estimate has arrived for this long (0.9 s: off within 1 s of
    the last estimate, the frame period and the actuator's poll included; 1.0 measured
    1.008 s)."""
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
    approach_s: float = 0.0
    """And no faster than the distance left over this time (0: off)."""
    # thermostat
    band_ul: float = 0.0
    """Thermostat hysteresis: on below target − band/2, off above target + band/2."""
    # mpc
    plan_step_s: float = 0.5
    """Length of one step of a candidate plan."""
    plan_steps: int = 4
    """Steps per plan: the plans look plan_steps × plan_step_s (+ the model's horizons) ahead."""
    duties: tuple[float, ...] = (0.0, 0.2, 0.4, 0.55, 0.7, 0.85, 1.0)
    """The candidate duties: each held over the plan, and each for one step then off."""
    move_penalty: float = 0.05
    """Cost of a duty change of 1 against a tracking error of the whole target."""
    overshoot_weight: float = 3.0
    """A predicted volume above the reference costs this many times one below it."""
    integral_s: float = 8.0
    """The reference is shifted by the integral of the measured error over this time."""
    # unknown volume, no response
    explore_duty: float = 1.0
    """Duty of the exploratory pulse while the pouch's sign is undecided (0: heater off; never
    while its rest is pending: heat would keep a warm pouch from cooling to its rest)."""
    explore_s: float = EXPLORE_DELAY_S + 2.0
    """Length of that pulse (the response delay + 2 s: the centre then moves beyond the
    noise); at most one per ``explore_every_s``."""
    explore_every_s: float = 30.0
    explore_max: int = 4
    """Pulses per target at most: a pouch still undecided after them (a dead or unplugged
    heater) is left alone until a new target."""
    stall_s: float = 30.0
    """Heated (mean duty ≥ 0.5) this long without the measured volume rising by ``stall_ul``
    while below the target: the pouch does not respond, heater off until a new target."""
    stall_ul: float = 150.0

    def __post_init__(self) -> None:
        if not 0 <= self.min_ul <= self.max_ul <= self.cutoff_ul:
            raise ValueError(
                f"need 0 <= min_ul <= max_ul <= cutoff_ul, got {self.min_ul:g}, "
                f"{self.max_ul:g}, {self.cutoff_ul:g}"
            )
        positive = ("timeout_s", "period_s", "filter_s", "span_ul", "plan_step_s",
                    "integral_s", "explore_every_s", "stall_s")  # fmt: skip
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not (0 <= self.hold_duty <= 1 and self.ramp_ul_s >= 0 and self.band_ul >= 0):
            raise ValueError("need 0 <= hold_duty <= 1, ramp_ul_s >= 0 and band_ul >= 0")
        if not (self.plan_steps >= 1 and self.duties and all(0 <= d <= 1 for d in self.duties)):
            raise ValueError("need plan_steps >= 1 and candidate duties in [0, 1]")
        if not (0 <= self.explore_duty <= 1 and self.explore_s >= 0 and self.stall_ul >= 0):
            raise ValueError("need 0 <= explore_duty <= 1, explore_s >= 0 and stall_ul >= 0")
        if not (self.explore_max >= 0 and self.explore_s < self.explore_every_s):
            raise ValueError("need explore_max >= 0 and explore_s < explore_every_s")

    @classmethod
    def tuned(
        cls,
        max_volume_ul: float | None = None,
        *,
        delay_s: float | None = None,
        gain_ul_per_s: float | None = None,
        **overrides: object,
    ) -> ControlConfig:
        """The configuration for a pouch whose commissioning measured its largest volume
        within the safety limits, its response delay and its rise rate at full duty
        (None: not measured, the twin's values); ``overrides`` win over all of it.

        - largest target ``max_ul`` = :data:`MAX_FRACTION` × the largest volume, cut-off
          :data:`CUTOFF_FRACTION` × it: never asked beyond what the pouch was seen to reach;
        - the reference ramps at :data:`RAMP_FRACTION` of the full-duty rise rate, the
          proportional band is what full duty adds over :data:`SPAN_S` s, and near the
          target the reference slows to the distance left over the delay (``approach_s``);
        - the exploratory pulse for an undecided pouch is the delay + 2 s at full duty
          (enough for the centre to move beyond the noise), then off at least as long (a
          sign may be decided on the way back), a stall is 3 × the delay + 15 s without a
          rise.
        """
        kw: dict[str, object] = {}
        base = cls()  # the twin's defaults (a Struct's class attributes are its slots)
        if max_volume_ul is not None:
            if not max_volume_ul > 0:
                raise ValueError(f"the largest volume must be > 0 µL, got {max_volume_ul:g}")
            kw.update(max_ul=MAX_FRACTION * max_volume_ul,
                      cutoff_ul=CUTOFF_FRACTION * max_volume_ul,
                      stall_ul=max(100.0, 0.06 * max_volume_ul))  # fmt: skip
        if gain_ul_per_s is not None and gain_ul_per_s > 0:
            kw.update(ramp_ul_s=RAMP_FRACTION * gain_ul_per_s, span_ul=SPAN_S * gain_ul_per_s)
        if delay_s is not None:
            kw.update(explore_duty=1.0, explore_s=delay_s + 2.0, stall_s=3 * delay_s + 15.0,
                      approach_s=APPROACH_DELAYS * delay_s,
                      explore_every_s=max(base.explore_every_s, 2 * (delay_s + 2.0)))  # fmt: skip
        kw.update(overrides)
        if "max_ul" in overrides and "cutoff_ul" not in overrides:
            kw["cutoff_ul"] = max(float(kw.get("cutoff_ul", base.cutoff_ul)), float(kw["max_ul"]))
        return cls(**kw)


STALL_CHUNK_S = 0.25
"""The stall watch's resolution (its 2 s means are means of these chunks' estimates)."""
MAX_FRACTION = 0.88
"""Largest target, as a fraction of the largest volume commissioning reached."""
CUTOFF_FRACTION = 1.04
"""Heater cut-off, as a fraction of the largest volume commissioning reached."""
RAMP_FRACTION = 0.25
"""The reference ramps at this fraction of the full-duty rise rate."""
APPROACH_DELAYS = 1.0
"""``approach_s`` in response delays. Measured (bench_control --quick models, predictive,
steps to 45/60/30 %): held-out film overshoot 18/55/37 % without, 11/16/23 % at 5 s,
10/10/9 % at the delay (9.6 s); twin 23/53/24 %, 18/27/11 % at 5 s, 17/18/7 % at 10 s, and
13/102/11 % at 20 s."""
SPAN_S = 8.0
"""The predictive controller's proportional band: the volume full duty adds in this time."""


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
        self.undecided = 0
        """Estimates refused so far because the pouch's volume was not known."""
        self.explored = 0
        """Exploratory pulses started so far (at most ``explore_max`` per target)."""
        self._lock = threading.Lock()
        self._decision = _OFF
        self._valid_s = -math.inf
        self._timed_out = False
        self._explore_from = -math.inf
        self._explore_budget = self.config.explore_max
        self._stalled = False
        self._heat: deque[tuple[float, float, float, int]] = deque()
        """Chunks of ``STALL_CHUNK_S``: (start, mean duty, mean volume, estimates)."""
        self._chunk = [0.0, 0.0, 0.0, 0]
        if target_ul is not None:
            self.set_target(target_ul)

    def check_target(self, volume_ul: float | None) -> None:
        """Raise ValueError, saying why, for a target the pouch cannot reach."""
        c = self.config
        if volume_ul is not None and not c.min_ul <= volume_ul <= c.max_ul:
            raise ValueError(
                f"{self.pouch}: target {volume_ul:g} µL is outside the reachable range "
                f"{c.min_ul:g}–{c.max_ul:g} µL (the capture noise below; above, "
                f"{MAX_FRACTION:.0%} of the largest volume commissioning reached: see "
                "--max-volume and docs/control.md)"
            )

    def set_target(self, volume_ul: float | None) -> None:
        """Steer to ``volume_ul`` µL from now on; None releases (heater off)."""
        self.check_target(volume_ul)
        with self._lock:
            self.target_ul = volume_ul
            self._stalled = False
            self._explore_budget = self.config.explore_max
            self._clear_heat()

    def refused(self, t_ns: int, note: str) -> ControlState:
        """The state to publish when a target was refused: as before, with the reason."""
        with self._lock:
            base = self.state or self._state(t_ns, None, None, 0.0, 0.0, "released")
            return msgspec.structs.replace(base, t_ns=t_ns, status="refused", note=note)

    def observe(self, est: Estimate, t_s: float) -> ControlState:
        """Take one estimate (arrived at ``t_s``); the decision and state it leads to."""
        with self._lock:
            target = self.target_ul
            f = est.flags
            known = not (
                est.volume_ul is None
                or f.orientation_pending
                or f.rest_pending
                or any(p.volume_ul is None for p in est.predictions)
            )
            note = None
            if f.warming_up or f.gap:
                status, duty = "invalid", 0.0
                self._forget()
            elif not known:
                self.undecided += 1
                # A pulse can decide a sign; it would only keep a warm pouch from its rest.
                explore = f.orientation_pending and not f.rest_pending
                status, duty = "undecided", self._explore(target, t_s) if explore else 0.0
                note = (
                    "orientation pending"
                    if f.orientation_pending
                    else ("rest pending" if f.rest_pending else "volume unknown")
                )
                if duty > 0:
                    note += f": exploratory pulse {self.explored}"
                elif explore and target is not None and self._explore_budget == 0:
                    note += (f": no sign after {self.explored} exploratory pulses (a dead heater? "
                             "`rt-estimator commission`)")  # fmt: skip
                self._forget()
            elif target is None:
                status, duty = "released", 0.0
                self._forget()
            elif self._stalled:
                status, duty = "no_response", 0.0
            else:
                status, duty = "tracking", self._duty(target, est, t_s)
                if self._stall(duty, est.volume_ul, target, t_s):
                    log.warning("%s: heated %.0f s without the volume rising: heater off until "
                                "a new target", self.pouch, self.config.stall_s)  # fmt: skip
                    status, duty = "no_response", 0.0
            now = est.predictions[0].volume_ul if est.predictions else est.volume_ul
            if known and now is not None and now > self.config.cutoff_ul and duty > 0:
                status, duty = "over_volume", 0.0
            if status != "invalid":
                self._valid_s = t_s
                if self._timed_out:
                    log.info("%s: estimates again", self.pouch)
                    self._timed_out = False
            self._decision = Decision(duty > 0, duty, "control") if duty > 0 else _OFF
            predicted, horizon_s = self._prediction(est) if known else (None, 0.0)
            measured = est.volume_ul if known else None
            self.state = self._state(est.t_ns, measured, predicted, horizon_s, duty, status,
                                     note=note)  # fmt: skip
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
                self._forget()
            return _OFF

    def next_change(self, t_s: float) -> float:
        return t_s + self.config.period_s

    @property
    def timed_out(self) -> bool:
        """No valid estimate for ``timeout_s``: the heater is off."""
        return self._timed_out

    # ---- safety of the unknown -------------------------------------------------------------

    def _explore(self, target: float | None, t_s: float) -> float:
        """The bounded exploratory pulse for an undecided pouch: ``explore_duty`` for
        ``explore_s`` at most once per ``explore_every_s``, at most ``explore_max`` times per
        target (0 without one, released, or spent)."""
        c = self.config
        if target is None or not (c.explore_s > 0 and c.explore_duty > 0):
            return 0.0
        if t_s - self._explore_from >= c.explore_every_s and self._explore_budget > 0:
            self._explore_from = t_s
            self._explore_budget -= 1
            self.explored += 1
            log.info("%s: sign undecided: exploratory pulse %d (%.0f %% for %.1f s)",
                     self.pouch, self.explored, 100 * c.explore_duty, c.explore_s)  # fmt: skip
            if self._explore_budget == 0:
                log.warning("%s: last exploratory pulse; heater off after it until a new "
                            "target if the sign stays undecided", self.pouch)  # fmt: skip
        return c.explore_duty if t_s - self._explore_from < c.explore_s else 0.0

    def _forget(self) -> None:
        """Not tracking (flagged, undecided, released, timed out): forget the transient state
        and the heating history, so a stall is never judged across a stop."""
        self._clear_heat()
        self.reset()

    def _clear_heat(self) -> None:
        self._heat.clear()
        self._chunk = [0.0, 0.0, 0.0, 0]

    def _stall(self, duty: float, volume: float, target: float, t_s: float) -> bool:
        """Latch ``no_response`` once the pouch was heated ``stall_s`` without rising.

        Estimates are summed in chunks of :data:`STALL_CHUNK_S` and judged once per chunk:
        a window of every frame (3,600 at 120 Hz) rebuilt per estimate cost more than the
        rest of the controller."""
        c, h, k = self.config, self._heat, self._chunk
        if k[3] == 0:
            k[0] = t_s
        k[1] += duty
        k[2] += volume
        k[3] += 1
        if t_s - k[0] < STALL_CHUNK_S:
            return self._stalled
        h.append((k[0], k[1] / k[3], k[2] / k[3], k[3]))
        self._chunk = [0.0, 0.0, 0.0, 0]
        while h and h[0][0] < t_s - c.stall_s:
            h.popleft()
        if t_s - h[0][0] < 0.95 * c.stall_s:
            return False
        t, d, v, n = (np.array(x) for x in zip(*h, strict=True))
        # the highest 2 s mean of the window, not its last: a pouch that rose and fell back
        # (duty cut on a prediction above target) did respond
        bins = ((t - t[0]) // 2.0).astype(np.int64)
        means = np.bincount(bins, v * n) / np.maximum(np.bincount(bins, n), 1)
        # far below the target all along (not a dip of a held pouch: that is noise or load)
        early, top = float(means[0]), float(np.max(means))
        far_below = target - top > max(2 * c.stall_ul, 0.2 * target)
        rose = float(np.max(means[1:])) - early >= c.stall_ul if len(means) > 1 else False
        self._stalled = float(np.average(d, weights=n)) >= 0.5 and not rose and far_below
        return self._stalled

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

    def _extra(self) -> dict:
        """Fields a controller adds to its ControlState (the MPC's plan)."""
        return {}

    def _state(self, t_ns, measured, predicted, horizon_s, duty, status, note=None) -> ControlState:
        target = self.target_ul
        known = target is not None and predicted is not None
        off = None
        if duty <= 0:
            off = "at_target" if status == "tracking" else status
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
            error_ul=target - predicted if known else 0.0,
            duty=duty,
            heater_on=duty > 0,
            note=note,
            off_reason=off,
            undecided_count=self.undecided,
            explore_count=self.explored,
            **(self._extra() if status == "tracking" else {}),
        )


def _ramp(ref: float, target: float, dt: float, c: ControlConfig) -> float:
    """The reference ``dt`` later: towards the target at ``ramp_ul_s``, and with
    ``approach_s``, no faster than the remaining distance over ``approach_s`` (a delayed
    plant still rising after its heat is cut arrives without a run past the target; at
    least a tenth of the ramp rate, so the target is reached)."""
    if not c.ramp_ul_s:
        return target
    rate = c.ramp_ul_s
    if c.approach_s:
        rate = min(rate, max(abs(target - ref) / c.approach_s, 0.1 * rate))
    step = rate * dt
    return float(np.clip(target, ref - step, ref + step))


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
        self._ref = _ramp(self._ref, target, dt, c)
        raw = self.hold + (self._ref - self._ahead) / c.span_ul
        measured = self._measured_sum / self._measured_n
        self._measured_sum, self._measured_n = 0.0, 0
        if self._ref == target and 0 < raw < 1:  # no windup on a ramp or against a limit
            self.hold = min(
                1.0, max(0.0, self.hold + c.integral_per_ul_s * (target - measured) * dt)
            )
        self._duty_now = round(min(1.0, max(0.0, raw)), 2)
        return self._duty_now


class MPC(Controller):
    """Model-predictive control over a few candidate duty plans (see the module docstring).

    Every ``period_s`` it asks ``state()`` (bound with :meth:`bind`; the estimator's copy of
    this pouch's reservoir state) and rolls each plan forward (:class:`.planner.Planner`);
    the cost of a plan is its predicted volumes' squared distance from the reference at
    the times they are predicted for (above it ``overshoot_weight`` times more), plus
    ``move_penalty`` per duty change. The reference ramps to the target as the
    predictive controller's does, and is shifted by the integral of the measured error
    (over ``integral_s``): the model's bias on a plant it was not trained on is taken
    out by what is measured, not by what is predicted.
    """

    name = "mpc"

    def __init__(self, *args, planner: Planner | None = None, **kw) -> None:
        super().__init__(*args, **kw)
        self.planner = planner
        self._source: Callable[[], object | None] | None = None
        self.plan_s = 0.0
        """Seconds spent planning, in all (the cost of the MPC)."""
        self.plans = 0
        self.reset()

    def bind(self, state: Callable[[], object | None], planner: Planner | None = None) -> None:
        """Where the pouch's reservoir state comes from: a callable giving an
        :class:`..estimation.estimator.PouchState`-like object (ring, t, pose, rest_local,
        rest_height_mm, dv_dh), or None while there is none."""
        self._source = state
        if planner is not None:
            self.planner = planner

    @staticmethod
    def planner_for(model, config: ControlConfig) -> Planner:
        """The planner of ``config``'s candidate plans on ``model``."""
        frames = max(1, round(config.plan_step_s * model.fps))
        return Planner(model, constant_plans(config.duties, config.plan_steps), frames)

    def reset(self) -> None:
        self._ref: float | None = None
        self._tick_s = -math.inf
        self._integral = 0.0
        self._measured_sum, self._measured_n = 0.0, 0
        self._duty_now = 0.0
        self._plan: list[float] = []
        self._plan_volume: list[float] = []
        self._predicted: float | None = None

    def _reference(self) -> float | None:
        return self._ref

    def _prediction(self, est: Estimate) -> tuple[float, float]:
        if self._predicted is None:
            return est.predictions[-1].volume_ul, est.predictions[-1].horizon_s
        return self._predicted, self.config.plan_step_s

    def _extra(self) -> dict:
        if not self._plan or self.planner is None:
            return {}
        return {"plan": self._plan, "plan_step_s": self.planner.step_s,
                "plan_volume_ul": self._plan_volume,
                "plan_horizons_s": [round(float(a), 4)
                                    for a in self.planner.ahead_s[:, -1]]}  # fmt: skip

    def _duty(self, target: float, est: Estimate, t_s: float) -> float:
        c = self.config
        self._measured_sum += est.volume_ul
        self._measured_n += 1
        first = self._ref is None
        if first:
            self._ref = max(0.0, est.volume_ul) if c.ramp_ul_s else target
            self._tick_s = t_s
        dt = t_s - self._tick_s
        if dt < c.period_s and not first:
            return self._duty_now
        self._tick_s = t_s
        self._ref = _ramp(self._ref, target, dt, c)
        measured = self._measured_sum / self._measured_n
        self._measured_sum, self._measured_n = 0.0, 0
        if self._ref == target and abs(target - measured) < 0.25 * target:
            self._integral += (target - measured) * dt / c.integral_s
            self._integral = float(np.clip(self._integral, -0.3 * target, 0.3 * target))
        st = self._source() if self._source is not None else None
        if st is None or self.planner is None:
            self._plan, self._predicted = [], None
            self._duty_now = 0.0
            return 0.0
        started = time.perf_counter()
        pose = st.pose
        markers = np.asarray(est.predictions[0].markers, dtype=np.float64)
        local = (markers - pose[3]) @ pose[:3].T
        u = self.planner.encode(local, st.rest_local, self._duty_now)
        vol = self.planner.predict(st.ring, st.t, u, st.rest_local, st.rest_height_mm, st.dv_dh)
        ahead = self.planner.ahead_s
        # the reference at each predicted time: on its ramp towards the target
        r = c.ramp_ul_s
        ref = target + 0 * ahead
        if r:
            ref = np.clip(target, self._ref - r * ahead, self._ref + r * ahead)
        err = (vol - (ref + self._integral)[None]) / max(target, 1.0)
        err = np.where(err > 0, np.sqrt(c.overshoot_weight) * err, err)
        cost = np.mean(err * err, axis=(1, 2))
        plans = self.planner.plans
        moves = np.diff(np.concatenate([np.full((len(plans), 1), self._duty_now), plans], 1), 1)
        cost += c.move_penalty * np.mean(moves * moves, axis=1)
        best = int(np.argmin(cost))
        self._plan = [float(d) for d in plans[best]]
        self._plan_volume = [round(float(v), 1) for v in vol[best, :, -1]]
        self._predicted = float(vol[best, 0, 0])
        self._duty_now = round(float(plans[best, 0]), 2)
        self.plan_s += time.perf_counter() - started
        self.plans += 1
        return self._duty_now


CONTROLLERS: dict[str, type[Controller]] = {
    "predictive": Predictive, "thermostat": Thermostat, "mpc": MPC,
}  # fmt: skip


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
