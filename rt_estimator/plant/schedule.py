"""Heating schedules (paper §IV-C, DESIGN §8) and the decision sources an actuator follows.

A :class:`Schedule` is the paper's thermal cycling: pairs (t_on, t_off), each repeated
5 times, then 7.5 s off. ``Schedule.random`` draws the pairs from a seed and the pouch
id, so the live actuator and the offline twin drive a pouch alike. Any object with
``decide(t_s)`` and ``next_change(t_s)`` is a :class:`DecisionSource` (a schedule, a
volume controller). Time is seconds since the start of the run, live or simulated.

The paper's schedule only switches between off and full power, so a model trained on it
has never seen the partial duties a controller holds (DESIGN §16). The *excitations*
(:data:`EXCITATIONS`: :class:`RandomDuty`, :class:`Prbs`, :class:`DutyChirp`) are
schedules for a control model's training data, within the paper's safety limits: no
heating longer than its longest pulse (40 s) without an off stretch. Every decision
names its schedule (``HeaterCommand.schedule``) and numbers its cycle, so training cuts
segments at cycle boundaries and records which schedules it learnt from.
"""

from __future__ import annotations

import bisect
import math
import re
from typing import ClassVar, Literal, NamedTuple, Protocol

import msgspec
import numpy as np

from ..core.seeds import derive_rng

__all__ = [
    "EPS_S",
    "EXCITATIONS",
    "MAX_HEATING_S",
    "SCHEDULE_NAMES",
    "Decision",
    "DecisionSource",
    "DutyChirp",
    "Excitation",
    "Prbs",
    "RandomDuty",
    "Schedule",
    "ScheduleSource",
    "ScheduleStep",
    "excitation",
]

PAPER_T_ON_S = (1, 40)


PAPER_T_OFF_S = (5, 15)


PAPER_REPEATS = 5


PAPER_PAUSE_S = 7.5


MAX_HEATING_S = float(PAPER_T_ON_S[1])
"""The longest continuous heating an excitation asks for: the paper schedule's longest pulse
(the actuator's own limit, 45 s for schedules, then never trips)."""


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
    source: Literal["schedule", "explicit", "control", "manual", "excitation"] = "explicit"
    cycle: int | None = None
    repeat: int | None = None
    t_on_s: float | None = None
    t_off_s: float | None = None
    schedule: str | None = None
    """The named schedule that decided it (``paper``, ``random-duty``, …; None: none)."""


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
        name = "paper" if self.schedule.source == "schedule" else None
        return Decision(s.on, 1.0 if s.on else 0.0, self.schedule.source, s.cycle, s.repeat,
                        s.t_on_s, s.t_off_s, name)  # fmt: skip

    def next_change(self, t_s: float) -> float:
        i = bisect.bisect_right(self._ends, t_s + EPS_S)
        return self._ends[i] if i < len(self._ends) else math.inf


class Excitation:
    """Duty levels held for stretches, decided up front from a seed: a control model's
    training input. Subclasses fill ``_ends`` (end of each stretch, s) and ``_duty``;
    every ``cycle_every`` stretches start a new cycle (training's segment boundaries)."""

    name: ClassVar[str]

    def __init__(self, ends: np.ndarray, duty: np.ndarray, cycle_every: int) -> None:
        ends, duty = _limit_heating(np.asarray(ends, float), np.round(np.asarray(duty, float), 2))
        self._ends, self._duty, self._cycle_every = ends, duty, cycle_every

    @property
    def duration_s(self) -> float:
        return float(self._ends[-1])

    def _index(self, t_s: float) -> int:
        return int(np.searchsorted(self._ends, t_s + EPS_S, side="right"))

    def decide(self, t_s: float) -> Decision | None:
        i = self._index(t_s)
        if i >= len(self._ends):
            return None
        d = float(self._duty[i])
        return Decision(d > 0, d, "excitation", cycle=i // self._cycle_every, schedule=self.name)

    def next_change(self, t_s: float) -> float:
        i = self._index(t_s)
        return float(self._ends[i]) if i < len(self._ends) else math.inf

    def heater(self, rate_hz: float, n_frames: int) -> np.ndarray:
        """Heater duty at the frame times i / rate_hz; off after the end."""
        i = np.searchsorted(self._ends, np.arange(n_frames) / rate_hz, side="right")
        return np.append(self._duty, 0.0)[i]


def _limit_heating(ends: np.ndarray, duty: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cut every run of heating longer than :data:`MAX_HEATING_S` with an off stretch of the
    paper's shortest cooling (5 s); the stretches after it start that much later."""
    lengths = np.diff(ends, prepend=0.0).tolist()
    out_len, out_d, heated = [], [], 0.0
    for length, d in zip(lengths, duty.tolist(), strict=True):
        if d == 0:
            heated = 0.0
        while d > 0 and heated + length > MAX_HEATING_S:
            part = MAX_HEATING_S - heated
            if part > 0:
                out_len.append(part)
                out_d.append(d)
            out_len.append(float(PAPER_T_OFF_S[0]))
            out_d.append(0.0)
            length, heated = length - part, 0.0
        heated += length if d > 0 else 0.0
        out_len.append(length)
        out_d.append(d)
    return np.cumsum(out_len), np.array(out_d)


class RandomDuty(Excitation):
    """Random duty levels held for random times (seeded), the inputs a controller gives.

    A quarter of the stretches off, a sixth at full power, the rest uniform in ``levels``
    (where the twin's pouches hold a volume), each held ``hold_s``.
    """

    name = "random-duty"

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
        ends = np.cumsum(rng.uniform(*hold_s, n))
        kind = rng.uniform(size=n)
        level = rng.uniform(*levels, n)
        super().__init__(ends, np.where(kind < 0.25, 0.0, np.where(kind < 0.4, 1.0, level)),
                         cycle_every)  # fmt: skip


class Prbs(Excitation):
    """A pseudo-random binary sequence between ``low`` and ``high`` duty, bits of ``bit_s``.

    The classic identification input: flat spectrum up to 1 / bit_s, two levels only.
    Bits of 3 s cover the twin's 5–9 s delay and its 10–60 s thermal time constants.
    """

    name = "prbs"

    def __init__(
        self,
        seed: int,
        pouch: str = "",
        *,
        bit_s: float = 3.0,
        low: float = 0.0,
        high: float = 1.0,
        n: int = 4000,
        cycle_every: int = 16,
    ) -> None:
        if not 0 <= low < high <= 1:
            raise ValueError(f"need 0 <= low < high <= 1, got {low}, {high}")
        bits = derive_rng(seed, "prbs", pouch).integers(0, 2, n)
        super().__init__(bit_s * np.arange(1, n + 1), np.where(bits == 1, high, low), cycle_every)


class DutyChirp(Excitation):
    """Duty ``mid ± amp`` on a sine whose period sweeps from ``periods_s[0]`` to ``[1]``
    (log-spaced), repeated; the duty changes every ``step_s``, one cycle per sweep."""

    name = "chirp"

    def __init__(
        self,
        seed: int = 0,
        pouch: str = "",
        *,
        periods_s: tuple[float, float] = (90.0, 6.0),
        sweep_s: float = 300.0,
        mid: float = 0.6,
        amp: float = 0.4,
        step_s: float = 0.5,
        sweeps: int = 40,
    ) -> None:
        if not (mid - amp >= 0 and mid + amp <= 1 and sweep_s > 0 and step_s > 0):
            raise ValueError("need 0 <= mid - amp, mid + amp <= 1, sweep_s > 0, step_s > 0")
        t = np.arange(0.0, sweep_s, step_s)
        f = 1.0 / np.geomspace(*periods_s, len(t))
        phase = 2 * np.pi * np.cumsum(f) * step_s
        phase += derive_rng(seed, "chirp", pouch).uniform(0, 2 * np.pi)
        one = mid + amp * np.sin(phase)
        per = len(t)
        super().__init__(step_s * np.arange(1, per * sweeps + 1), np.tile(one, sweeps), per)


EXCITATIONS: dict[str, type[Excitation]] = {c.name: c for c in (RandomDuty, Prbs, DutyChirp)}
"""The excitations a control model is trained on, by the name ``--schedule`` takes."""

SCHEDULE_NAMES = ("paper", *EXCITATIONS)
"""What ``actuate --schedule`` / ``simulate --schedule`` take by name."""


def excitation(name: str, seed: int, pouch: str = "") -> Excitation:
    """The named excitation for one pouch (ValueError for an unknown name)."""
    try:
        return EXCITATIONS[name](seed, pouch)
    except KeyError:
        raise ValueError(f"unknown excitation {name!r}; one of {', '.join(EXCITATIONS)}") from None
