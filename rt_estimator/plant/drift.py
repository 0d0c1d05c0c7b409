"""Plants that change while they run: a time-varying schedule of a pouch's parameters.

A real pouch does not stay the pouch a model was trained on: its liquid permeates out over
hours, the room warms, a Peltier ages. A :class:`Drift` is a list of :class:`Change`\\ s,
each taking one :class:`.twin.PouchParams` field from its value to a new one (a step, or a
linear ramp) from a given time on; :meth:`Drift.params_at` is the pouch at any time, and
:func:`simulate_drifting` runs the twin through a heater series while its parameters follow
the schedule (re-set every ``every_s`` seconds of simulated time, as fast as the CPU
allows). The same schedule drives a live twin or a closed-loop run as a disturbance
(:meth:`.twin.Twin.set_params` between frames).

The named drifts (:data:`DRIFTS`), as issue 26 asks: ``liquid-loss`` (the largest inflation
decays 30 % over 2 h), ``ambient-step`` (the room 5 °C warmer from 10 min on),
``heater-loss`` (the heater loses 20 % of its power over an hour).
"""

from __future__ import annotations

import msgspec
import numpy as np

from .capture_model import CaptureParams
from .twin import PouchParams, Run, Twin

__all__ = ["DRIFTS", "LIQUID_LOSS_FILL", "Change", "Drift", "simulate_drifting"]

_FLOAT_FIELDS = frozenset(
    name for name, kind in PouchParams.__annotations__.items() if kind in ("float", float)
)


class Change(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """One parameter going from its value to ``value · scale + add``: a step at ``start_s``
    (``ramp_s`` 0), or linearly over ``ramp_s`` seconds from ``start_s`` on."""

    param: str
    """A float field of :class:`.twin.PouchParams` (``room_c``, ``heater_w``, ``fill_ml`` …)."""
    start_s: float = 0.0
    ramp_s: float = 0.0
    scale: float = 1.0
    add: float = 0.0

    def __post_init__(self) -> None:
        if self.param not in _FLOAT_FIELDS:
            raise ValueError(
                f"param {self.param!r}: not a float field of PouchParams "
                f"(one of {', '.join(sorted(_FLOAT_FIELDS))})"
            )
        if not (self.start_s >= 0 and self.ramp_s >= 0 and np.isfinite(self.start_s + self.ramp_s)):
            raise ValueError("start_s and ramp_s must be finite and ≥ 0")
        if not (np.isfinite(self.scale) and np.isfinite(self.add)):
            raise ValueError("scale and add must be finite")

    def fraction(self, t_s: float) -> float:
        """How much of the change is in force at ``t_s`` (0 before, 1 once done)."""
        if t_s < self.start_s:
            return 0.0
        if self.ramp_s == 0:
            return 1.0
        return min(1.0, (t_s - self.start_s) / self.ramp_s)


class Drift(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """A schedule of parameter changes (applied in order: two changes of one field compose)."""

    name: str = "custom"
    about: str = ""
    changes: tuple[Change, ...] = ()

    def params_at(self, base: PouchParams, t_s: float) -> PouchParams:
        """The pouch ``t_s`` seconds into the run."""
        values = {}
        for c in self.changes:
            v = values.get(c.param, getattr(base, c.param))
            target = v * c.scale + c.add
            values[c.param] = v + c.fraction(t_s) * (target - v)
        return msgspec.structs.replace(base, **values) if values else base

    @property
    def end_s(self) -> float:
        """When the last change is complete (0: no change)."""
        return max((c.start_s + c.ramp_s for c in self.changes), default=0.0)


LIQUID_LOSS_FILL = 0.55
"""The fill left after the ``liquid-loss`` drift: the largest inflation then drops by 30 %
(measured on 10 min of the paper's schedule: 31 % on the nominal pouch, 31 % and 28 % on two
drawn ones; 16 % on a third, whose film limits it before its liquid does)."""


DRIFTS: dict[str, Drift] = {
    d.name: d
    for d in (
        Drift(name="liquid-loss",
              about="the liquid permeates out: the largest inflation decays 30 % over 2 h",
              changes=(Change(param="fill_ml", ramp_s=7200.0, scale=LIQUID_LOSS_FILL),)),
        Drift(name="ambient-step", about="the room is 5 °C warmer from 10 min on",
              changes=(Change(param="room_c", start_s=600.0, add=5.0),)),
        Drift(name="heater-loss", about="the heater loses 20 % of its power over an hour",
              changes=(Change(param="heater_w", ramp_s=3600.0, scale=0.8),)),
    )
}  # fmt: skip
"""The named drifts (issue 26)."""


def simulate_drifting(
    params: PouchParams,
    heater: np.ndarray,
    drift: Drift | str,
    *,
    capture: CaptureParams | None = None,
    seed: int = 0,
    pouch: str = "",
    t0_ns: int = 0,
    every_s: float = 1.0,
) -> Run:
    """One pouch from rest through a heater series (one duty per frame) while ``drift`` runs.

    The parameters are set anew every ``every_s`` of simulated time (a ramp of an hour moves
    by < 0.03 % a step); with no change in force this is :func:`.twin.simulate_offline`, bit
    for bit.
    """
    d = DRIFTS[drift] if isinstance(drift, str) else drift
    twin = Twin(params, capture, seed=seed, pouch=pouch)
    heater = np.ascontiguousarray(heater, dtype=np.float64)
    step = max(1, round(every_s * twin.capture.rate_hz))
    parts: list[Run] = []
    current = params
    for a in range(0, len(heater), step):
        now = d.params_at(params, a / twin.capture.rate_hz)
        if now != current:
            twin.set_params(now)
            current = now
        parts.append(twin.run(heater[a : a + step], t0_ns))
    if not parts:
        return twin.run(heater, t0_ns)
    return Run(*(np.concatenate([getattr(r, f) for r in parts]) for f in Run.__dataclass_fields__))
