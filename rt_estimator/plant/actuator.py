"""The actuator: one pouch's heater, following a decision source within the safety limits.

Whatever the source (a schedule, a controller), the actuator alone owns the safety: a
command on every transition and a heartbeat every ``heartbeat_s`` (a rig or twin that
stops hearing them turns its heater off by itself), at most ``max_on_s`` of continuous
heating then ``cooldown_s`` off, and a final OFF (:meth:`Actuator.stop`). It does no
I/O: :mod:`..services.actuator` publishes its commands, the offline twin replays them.
"""

from __future__ import annotations

import logging
import math

from ..bus.keys import key
from ..bus.messages import HeaterCommand
from .schedule import EPS_S, Decision, DecisionSource

__all__ = ["MAX_ON_S", "Actuator"]

log = logging.getLogger(__name__)

MAX_ON_S = {"schedule": 45.0, "control": 300.0}
"""Default maximum continuous heating: holding a volume needs heat all along (a controller
also cuts the heater above its volume cut-off); a schedule's pulses are at most 40 s."""

_OFF = Decision(False, 0.0)


class Actuator:
    """One pouch's heater: follows a decision source within the safety limits."""

    def __init__(
        self,
        pouch: str,
        source: DecisionSource,
        *,
        max_on_s: float = 45.0,
        heartbeat_s: float = 0.5,
        cooldown_s: float = 5.0,
        t0_ns: int = 0,
    ) -> None:
        if not (max_on_s > 0 and heartbeat_s > 0 and cooldown_s >= 0):
            raise ValueError("need max_on_s > 0, heartbeat_s > 0 and cooldown_s >= 0")
        self.key = key(pouch, "heater")
        self.pouch = pouch
        self.source = source
        self.max_on_s, self.heartbeat_s, self.cooldown_s = max_on_s, heartbeat_s, cooldown_s
        self.t0_ns = t0_ns
        self.finished = False
        self.last: HeaterCommand | None = None
        self._seq = 0
        self._sent_s = -math.inf
        self._on_since: float | None = None
        self._hold_until = -math.inf

    def poll(self, t_s: float) -> list[HeaterCommand]:
        """The commands due at ``t_s``: a transition, a heartbeat, or nothing."""
        want = self.source.decide(t_s)
        if want is None:
            self.finished, want = True, _OFF
        on, reason = want.on and want.duty > 0, "transition"
        if on and self._on_since is not None and t_s - self._on_since >= self.max_on_s - EPS_S:
            self._hold_until = t_s + self.cooldown_s
            log.warning("%s: heater on for %.1f s, forcing it off", self.pouch, self.max_on_s)
        if on and t_s < self._hold_until - EPS_S:
            on, reason = False, "max_on_time"
        last_on = self.last is not None and self.last.on
        if self.last is None or on != last_on or (on and want.duty != self.last.duty):
            self._on_since = t_s if on else None
            return [self._command(t_s, on, want, reason)]
        if t_s - self._sent_s >= self.heartbeat_s - EPS_S:
            return [self._command(t_s, on, want, "heartbeat")]
        return []

    def next_due(self, t_s: float) -> float:
        """When :meth:`poll` may next have something to send."""
        due = min(self.source.next_change(t_s), self._sent_s + self.heartbeat_s)
        if self._on_since is not None:
            due = min(due, self._on_since + self.max_on_s)
        if self._hold_until > t_s:
            due = min(due, self._hold_until)
        return due

    def stop(self, t_s: float) -> HeaterCommand:
        """The final OFF command."""
        self._on_since = None
        return self._command(t_s, False, _OFF, "stop")

    def _command(self, t_s: float, on: bool, d: Decision, reason: str) -> HeaterCommand:
        cmd = HeaterCommand(
            pouch=self.pouch,
            seq=self._seq,
            t_ns=self.t0_ns + round(t_s * 1e9),
            on=on,
            duty=d.duty if on else 0.0,
            reason=reason,
            source=d.source,
            cycle=d.cycle,
            repeat=d.repeat,
            t_on_s=d.t_on_s,
            t_off_s=d.t_off_s,
            schedule=d.schedule,
        )
        self._seq += 1
        self._sent_s = t_s
        self.last = cmd
        return cmd
