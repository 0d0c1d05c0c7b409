"""Heating schedules (paper §IV-C, DESIGN §8) and the decision sources an actuator follows.

A :class:`Schedule` is the paper's thermal cycling: pairs (t_on, t_off), each repeated
5 times, then 7.5 s off. ``Schedule.random`` draws the pairs from a seed and the pouch
id, so the live actuator and the offline twin drive a pouch alike. Any object with
``decide(t_s)`` and ``next_change(t_s)`` is a :class:`DecisionSource` (a schedule, a
volume controller). Time is seconds since the start of the run, live or simulated.
"""

from __future__ import annotations

import bisect
import math
import re
from typing import Literal, NamedTuple, Protocol

import msgspec
import numpy as np

from ..core.seeds import derive_rng

__all__ = [
    "EPS_S",
    "Decision",
    "DecisionSource",
    "Schedule",
    "ScheduleSource",
    "ScheduleStep",
]

PAPER_T_ON_S = (1, 40)


PAPER_T_OFF_S = (5, 15)


PAPER_REPEATS = 5


PAPER_PAUSE_S = 7.5


EPS_S = 1e-6
"""Tolerance on due times, so a poll at exactly a computed due time counts as due."""


class ScheduleStep(NamedTuple):
    """One stretch of constant heater state within a schedule."""

    start_s: float
    end_s: float
    on: bool
    cycle: int
    repeat: int
    t_on_s: float
    t_off_s: float


class Schedule(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """Pairs of (heating, cooling) seconds, each repeated, then a pause (paper §IV-C)."""

    pairs: tuple[tuple[float, float], ...]
    repeats: int = PAPER_REPEATS
    pause_s: float = PAPER_PAUSE_S
    source: Literal["schedule", "explicit"] = "explicit"
    """``schedule`` for the paper's random cycling, ``explicit`` for a given one."""

    def __post_init__(self) -> None:
        if not self.pairs:
            raise ValueError("a schedule needs at least one (t_on, t_off) pair")
        for t_on, t_off in self.pairs:
            if not (0 < t_on < math.inf and 0 <= t_off < math.inf):
                raise ValueError(f"bad pair {t_on}:{t_off}: need t_on > 0 and t_off >= 0 seconds")
        if self.repeats < 1:
            raise ValueError(f"repeats must be >= 1, got {self.repeats}")
        if not 0 <= self.pause_s < math.inf:
            raise ValueError(f"pause must be >= 0 s, got {self.pause_s}")

    @classmethod
    def random(
        cls,
        seed: int,
        pouch: str = "",
        n_pairs: int = 1000,
        *,
        repeats: int = PAPER_REPEATS,
        pause_s: float = PAPER_PAUSE_S,
    ) -> Schedule:
        """The paper's random cycling for one pouch: integer t_on ∈ [1, 40], t_off ∈ [5, 15] s."""
        rng = derive_rng(seed, "schedule", pouch)
        t_on = rng.integers(PAPER_T_ON_S[0], PAPER_T_ON_S[1] + 1, n_pairs)
        t_off = rng.integers(PAPER_T_OFF_S[0], PAPER_T_OFF_S[1] + 1, n_pairs)
        pairs = tuple((float(a), float(b)) for a, b in zip(t_on, t_off, strict=True))
        return cls(pairs=pairs, repeats=repeats, pause_s=pause_s, source="schedule")

    @classmethod
    def parse(cls, text: str, **kw) -> Schedule:
        """``"10:5, 20:8"`` (or one pair per line; ``#`` starts a comment) → a schedule."""
        body = re.sub(r"#[^\n]*", "", text)
        pairs = []
        for item in re.split(r"[,\s]+", body.strip()):
            m = re.fullmatch(r"([0-9.]+):([0-9.]+)", item)
            if m is None:
                raise ValueError(f"bad schedule item {item!r}: expected T_ON:T_OFF in seconds")
            pairs.append((float(m.group(1)), float(m.group(2))))
        return cls(pairs=tuple(pairs), **kw)

    @property
    def duration_s(self) -> float:
        return self.steps()[-1].end_s

    def steps(self) -> list[ScheduleStep]:
        """Every on and off stretch in order; the pause lengthens each pair's last off."""
        out, t = [], 0.0
        for cycle, (t_on, t_off) in enumerate(self.pairs):
            for r in range(self.repeats):
                off = t_off + (self.pause_s if r == self.repeats - 1 else 0.0)
                out.append(ScheduleStep(t, t + t_on, True, cycle, r, t_on, t_off))
                out.append(ScheduleStep(t + t_on, t + t_on + off, False, cycle, r, t_on, t_off))
                t += t_on + off
        return out

    def heater(self, rate_hz: float, n_frames: int | None = None) -> np.ndarray:
        """Heater duty (0 or 1) at the frame times i / rate_hz; off after the end."""
        segs = self.steps()
        if n_frames is None:
            n_frames = round(segs[-1].end_s * rate_hz)
        ends = np.array([s.end_s for s in segs])
        ons = np.array([s.on for s in segs] + [False], dtype=np.float64)
        return ons[np.searchsorted(ends, np.arange(n_frames) / rate_hz, side="right")]


class Decision(NamedTuple):
    """What a source wants the heater to do now, and why."""

    on: bool
    duty: float = 1.0
    source: Literal["schedule", "explicit", "control", "manual"] = "explicit"
    cycle: int | None = None
    repeat: int | None = None
    t_on_s: float | None = None
    t_off_s: float | None = None


class DecisionSource(Protocol):
    """Where heater decisions come from: a schedule, a controller, …"""

    def decide(self, t_s: float) -> Decision | None:
        """The wanted state at ``t_s``; None when the source has finished."""
        ...

    def next_change(self, t_s: float) -> float:
        """The earliest time after ``t_s`` at which the decision may change."""
        ...


class ScheduleSource:
    """A :class:`Schedule` as a decision source."""

    def __init__(self, schedule: Schedule) -> None:
        self.schedule = schedule
        self._segments = schedule.steps()
        self._ends = [s.end_s for s in self._segments]

    def decide(self, t_s: float) -> Decision | None:
        i = bisect.bisect_right(self._ends, t_s + EPS_S)
        if i == len(self._segments):
            return None
        s = self._segments[i]
        return Decision(s.on, 1.0 if s.on else 0.0, self.schedule.source, s.cycle, s.repeat,
                        s.t_on_s, s.t_off_s)  # fmt: skip

    def next_change(self, t_s: float) -> float:
        i = bisect.bisect_right(self._ends, t_s + EPS_S)
        return self._ends[i] if i < len(self._ends) else math.inf
