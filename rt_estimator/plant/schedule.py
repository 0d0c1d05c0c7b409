"""The heating schedule and the actuator that publishes it (paper §IV-C, DESIGN §8).

A :class:`Schedule` is the paper's thermal cycling: pairs (t_on, t_off), each
repeated ``repeats`` = 5 times, then ``pause_s`` = 5 × 1.5 s = 7.5 s off before
the next pair. ``Schedule.random`` draws the pairs (t_on ∈ {1 … 40} s,
t_off ∈ {5 … 15} s) from a seed and the pouch id, so the live actuator and the
offline twin given the same seed drive a pouch with the same schedule.

The :class:`Actuator` turns a *decision source* into HeaterCommands. The source
says what it wants (a schedule now; a closed-loop volume controller later: any
object with ``decide(t_s)`` and ``next_change(t_s)``); the actuator alone owns the
safety, so every source gets the same:

- a command on every transition, and a heartbeat every ``heartbeat_s`` in between
  (a rig or twin that stops hearing them turns its heater off by itself);
- at most ``max_on_s`` of continuous heating, then off for ``cooldown_s``;
- OFF as the last command, whatever ends the run (end of schedule, SIGINT,
  SIGTERM, an exception): :func:`run_actuators` publishes it in ``finally``.

Time is seconds since the start of the run, so the same code runs live (wall
clock) and offline (simulated time, see ``twin.record_offline``).
"""

from __future__ import annotations

import argparse
import bisect
import logging
import math
import re
import threading
import time
import zlib
from collections.abc import Callable, Sequence
from typing import Literal, NamedTuple, Protocol

import msgspec
import numpy as np

from .bus import key
from .messages import HeaterCommand, encode

__all__ = [
    "Actuator",
    "Decision",
    "DecisionSource",
    "Schedule",
    "ScheduleSource",
    "Segment",
    "derive_rng",
    "run_actuators",
    "schedule_from_args",
]

log = logging.getLogger(__name__)

PAPER_T_ON_S = (1, 40)
PAPER_T_OFF_S = (5, 15)
PAPER_REPEATS = 5
PAPER_PAUSE_S = 7.5
_EPS_S = 1e-6
"""Tolerance on due times, so a poll at exactly a computed due time counts as due."""


def derive_rng(seed: int, *keys: str | int) -> np.random.Generator:
    """A generator for one purpose of one pouch: stable across runs, machines and processes."""
    words = [k if isinstance(k, int) else zlib.crc32(k.encode()) for k in keys]
    return np.random.default_rng(np.random.SeedSequence([seed, *words]))


class Segment(NamedTuple):
    """A stretch of constant heater state within a schedule."""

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
        return self.segments()[-1].end_s

    def segments(self) -> list[Segment]:
        """Every on and off stretch in order; the pause lengthens each pair's last off."""
        out, t = [], 0.0
        for cycle, (t_on, t_off) in enumerate(self.pairs):
            for r in range(self.repeats):
                off = t_off + (self.pause_s if r == self.repeats - 1 else 0.0)
                out.append(Segment(t, t + t_on, True, cycle, r, t_on, t_off))
                out.append(Segment(t + t_on, t + t_on + off, False, cycle, r, t_on, t_off))
                t += t_on + off
        return out

    def heater(self, rate_hz: float, n_frames: int | None = None) -> np.ndarray:
        """Heater duty (0 or 1) at the frame times i / rate_hz; off after the end."""
        segs = self.segments()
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
        self._segments = schedule.segments()
        self._ends = [s.end_s for s in self._segments]

    def decide(self, t_s: float) -> Decision | None:
        i = bisect.bisect_right(self._ends, t_s + _EPS_S)
        if i == len(self._segments):
            return None
        s = self._segments[i]
        return Decision(s.on, 1.0 if s.on else 0.0, self.schedule.source, s.cycle, s.repeat,
                        s.t_on_s, s.t_off_s)  # fmt: skip

    def next_change(self, t_s: float) -> float:
        i = bisect.bisect_right(self._ends, t_s + _EPS_S)
        return self._ends[i] if i < len(self._ends) else math.inf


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
        if on and self._on_since is not None and t_s - self._on_since >= self.max_on_s - _EPS_S:
            self._hold_until = t_s + self.cooldown_s
            log.warning("%s: heater on for %.1f s, forcing it off", self.pouch, self.max_on_s)
        if on and t_s < self._hold_until - _EPS_S:
            on, reason = False, "max_on_time"
        last_on = self.last is not None and self.last.on
        if self.last is None or on != last_on or (on and want.duty != self.last.duty):
            self._on_since = t_s if on else None
            return [self._command(t_s, on, want, reason)]
        if t_s - self._sent_s >= self.heartbeat_s - _EPS_S:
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
        )
        self._seq += 1
        self._sent_s = t_s
        self.last = cmd
        return cmd


def run_actuators(
    session,
    actuators: Sequence[Actuator],
    stop: threading.Event,
    clock: Callable[[], float] = time.monotonic,
) -> None:
    """Publish the actuators' commands live until they finish or ``stop`` is set.

    The last command of every pouch is OFF, however the loop ends.
    """
    pubs = [session.declare_publisher(a.key) for a in actuators]
    start = clock()
    try:
        while not stop.is_set():
            now = clock() - start
            for a, pub in zip(actuators, pubs, strict=True):
                for cmd in a.poll(now):
                    pub.put(encode(cmd))
            if all(a.finished for a in actuators):
                break
            due = min(a.next_due(now) for a in actuators)
            stop.wait(max(0.0, due - (clock() - start)))
    finally:
        now = clock() - start
        for a, pub in zip(actuators, pubs, strict=True):
            pub.put(encode(a.stop(now)))
        for pub in pubs:
            pub.undeclare()


def schedule_from_args(args: argparse.Namespace, pouch: str) -> Schedule:
    """The explicit schedule if one was given (same for every pouch), else the random one."""
    kw = {"repeats": args.repeats, "pause_s": args.pause}
    text = " ".join(
        [args.schedule or "", args.schedule_file.read_text() if args.schedule_file else ""]
    )
    if text.strip():
        return Schedule.parse(text, **kw)
    return Schedule.random(args.seed, pouch, args.pairs, **kw)


MAX_ON_S = {"schedule": 45.0, "control": 300.0}
"""Default maximum continuous heating: holding a volume needs heat all along (a controller
also cuts the heater above its volume cut-off); a schedule's pulses are at most 40 s."""


def main(args: argparse.Namespace, stop: threading.Event) -> int:
    """``rt-estimator actuate``: drive the pouches' heaters until the schedule ends or ``stop``.

    With ``--target-volume`` a volume controller (:mod:`.control`) is the decision source.
    """
    from .bus import open_session, options_from_args

    mode = "schedule" if getattr(args, "target_volume", None) is None else "control"
    if args.max_on is None:
        args.max_on = MAX_ON_S[mode]
    if mode == "control":
        from . import control

        return control.main(args, stop)
    t0_ns = time.time_ns()
    actuators = [
        Actuator(
            p,
            ScheduleSource(schedule_from_args(args, p)),
            max_on_s=args.max_on,
            heartbeat_s=args.heartbeat,
            cooldown_s=args.cooldown,
            t0_ns=t0_ns,
        )
        for p in args.pouch
    ]
    with open_session(options_from_args(args)) as session:
        log.info("driving %s", ", ".join(a.key for a in actuators))
        run_actuators(session, actuators, stop)
    log.info("heaters off, stopped")
    return 0
