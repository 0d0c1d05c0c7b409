"""Frame hygiene and calibration: what arrives on ``lpm/<pouch>/markers``, made clean, or a reason.

A capture system misbehaves in known ways (malformed, duplicated, reordered or
missing frames, occlusions, swapped corner labels, a restarted source): each has one
defined answer, counted by reason (the table is in ``docs/intake.md``). Each pouch is
also calibrated here — its local frame, rest pose and rest height, from its first
``pose_frames`` frames, taken again when a restart finds its corners moved — so the
live estimator and the offline reader share one definition of both. Nothing here
does I/O.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from itertools import chain

import numba as nb
import numpy as np

from ..bus.keys import NAME_RE
from ..bus.messages import CORNERS, MarkerFrame, MessageError, decode
from ..core.geometry import Calibration, calibrate, height, to_global

__all__ = [
    "REJECTIONS",
    "REPAIRS",
    "Accepted",
    "Intake",
    "IntakeOptions",
    "Rejected",
    "repair_markers",
]

REJECTIONS = (
    "malformed",
    "bad_key",
    "unknown_pouch",
    "capacity",
    "duplicate",
    "out_of_order",
    "occluded_start",
    "degenerate",
)
"""Reasons a frame gets no estimate."""
REPAIRS = ("filled", "relabelled", "gap", "restart", "clock_jump")
"""Things put right on frames that still get an estimate."""

_CORNERS = np.array(CORNERS)
_NAN3 = (math.nan, math.nan, math.nan)


@dataclass(frozen=True)
class IntakeOptions:
    gap_frames: int = 12
    """More missing frames than this in a row (0.1 s at 120 Hz) restart the pouch's state."""
    restart_after_s: float = 1.0
    """A sequence number that goes back, on a frame this much newer, means the source restarted."""
    clock_jump_s: float = 1.0
    """A timestamp this far from what the sequence implies is counted as a clock jump."""
    fps: float = 120.0
    max_pouches: int = 1024
    allow: frozenset[str] = frozenset()
    """Pouches to serve; empty means any valid id (up to ``max_pouches``)."""
    swap_margin_mm: float = 1.0
    """A relabelling must explain the frame better than the labels by this much (summed)."""
    pose_frames: int = 24
    """Frames averaged to calibrate a pouch (local frame, rest pose) when it first appears."""
    moved_mm: float = 3.0
    """After a restart, corners this far from their calibrated places mean: calibrate again."""
    rest_height_mm: Mapping[str, float] = field(default_factory=dict)
    """Per-pouch rest height of the centre marker, instead of the calibrated one."""


@dataclass(slots=True)
class Accepted:
    """A clean frame, ready to step the reservoir."""

    pouch: str
    frame: MarkerFrame
    markers: np.ndarray
    """(5, 3) float64 capture coordinates, occlusions filled and labels repaired."""
    reset: bool
    """The pouch's reservoir must start again on this frame: its first frame, a new
    calibration, a gap or a source restart."""
    calibration: Calibration
    """The pouch's calibration as of this frame (provisional until ``settled``)."""
    settled: bool
    """The calibration has its ``pose_frames``: estimates before that are warming up."""
    gap: bool
    filled: list[int]
    relabelled: bool
    height_mm: float
    """Measured centre height above the corner plane (rest value not yet subtracted)."""


@dataclass(slots=True)
class Rejected:
    reason: str
    detail: str
    pouch: str | None = None


@dataclass(slots=True)
class _Track:
    seq: int
    t_ns: int
    last: np.ndarray
    pose: _Pose


class _Pose:
    """One pouch's calibration: the mean of its first frames, taken again if it was moved."""

    def __init__(self, options: IntakeOptions, pouch: str) -> None:
        self.options, self.pouch = options, pouch
        self.calibration: Calibration | None = None
        self._sum, self._n = np.zeros((5, 3)), 0

    @property
    def settled(self) -> bool:
        return self._n >= self.options.pose_frames

    def observe(self, markers: np.ndarray, restart: bool) -> bool:
        """Take one clean frame; True if the reservoir must start again on it."""
        reset = restart
        if self.calibration is None or (restart and self._moved(markers)):
            self._sum[:], self._n = 0.0, 0
        if not self.settled:
            self._sum += markers
            self._n += 1
            if self._n == 1 or self.settled:
                cal = calibrate(self._sum / self._n)
                rest = self.options.rest_height_mm.get(self.pouch)
                self.calibration = cal if rest is None else cal._replace(rest_height_mm=rest)
                reset = True
        return reset

    def _moved(self, markers: np.ndarray) -> bool:
        """Have the corners left their calibrated places (by more than the corners' play)?"""
        cal = self.calibration
        rest = to_global(cal.rest_local, cal.rot, cal.origin)
        corners = list(CORNERS)
        return bool(np.max(np.abs(markers[corners] - rest[corners])) > self.options.moved_mm)


@dataclass
class Intake:
    """Judges frames pouch by pouch; counts every decision by reason."""

    options: IntakeOptions = field(default_factory=IntakeOptions)
    counts: Counter = field(default_factory=Counter)
    _tracks: dict[str, _Track] = field(default_factory=dict)

    @property
    def pouches(self) -> list[str]:
        return list(self._tracks)

    def forget(self) -> None:
        """Drop every pouch's history (after a model reload, say): next frames restart."""
        self._tracks.clear()

    def judge(self, key_expr: str, payload: bytes) -> Accepted | Rejected:
        """Decode, validate and repair one frame that arrived on ``key_expr``."""
        try:
            frame = decode(MarkerFrame, payload)
        except MessageError as exc:
            return self._reject("malformed", str(exc))
        parts = key_expr.split("/")
        if len(parts) != 3 or parts[1] != frame.pouch or not NAME_RE.match(parts[1]):
            return self._reject("bad_key", f"frame of {frame.pouch!r} on {key_expr!r}", frame.pouch)
        return self._judge_frame(frame)

    def _judge_frame(self, f: MarkerFrame) -> Accepted | Rejected:
        opts = self.options
        track = self._tracks.get(f.pouch)
        if track is None:
            if opts.allow and f.pouch not in opts.allow:
                return self._reject("unknown_pouch", f"{f.pouch!r} is not served here", f.pouch)
            if len(self._tracks) >= opts.max_pouches:
                return self._reject("capacity", f"already {opts.max_pouches} pouches", f.pouch)

        restart = gap = False
        if track is None:
            restart = True
        else:
            step = f.seq - track.seq
            dt_s = (f.t_ns - track.t_ns) * 1e-9
            if step == 0:
                return self._reject("duplicate", f"seq {f.seq} again", f.pouch)
            if step < 0:
                if dt_s < opts.restart_after_s:
                    return self._reject("out_of_order", f"seq {f.seq} after {track.seq}", f.pouch)
                restart = True
                self.counts["restart"] += 1
            elif step > 1:
                self.counts["missing"] += step - 1
                if step - 1 > opts.gap_frames:
                    restart = gap = True
                    self.counts["gap"] += 1
            if not restart and abs(dt_s - step / opts.fps) > opts.clock_jump_s:
                self.counts["clock_jump"] += 1

        occluded = None in f.markers
        if track is None and occluded:
            missing = [i for i, p in enumerate(f.markers) if p is None]
            return self._reject("occluded_start", f"markers {missing} occluded", f.pouch)
        rows = [p if p is not None else _NAN3 for p in f.markers] if occluded else f.markers
        m = np.fromiter(chain.from_iterable(rows), np.float64, 15).reshape(5, 3)  # 2× np.array
        last = m if track is None else track.last
        filled_bits, relabelled, h = _clean(m, last, opts.swap_margin_mm, track is not None)
        filled = [i for i in range(5) if filled_bits >> i & 1] if filled_bits else []
        if filled:
            self.counts["filled"] += 1
        if relabelled:
            self.counts["relabelled"] += 1
        if not math.isfinite(h):
            return self._reject("degenerate", "corners span no plane", f.pouch)

        if track is None:
            track = self._tracks[f.pouch] = _Track(f.seq, f.t_ns, m, _Pose(opts, f.pouch))
        else:
            track.seq, track.t_ns, track.last = f.seq, f.t_ns, m
        reset = track.pose.observe(m, restart)
        self.counts["accepted"] += 1
        pose = track.pose
        return Accepted(f.pouch, f, m, reset, pose.calibration, pose.settled, gap, filled,
                        relabelled, h)  # fmt: skip

    def _reject(self, reason: str, detail: str, pouch: str | None = None) -> Rejected:
        self.counts[reason] += 1
        return Rejected(reason, detail, pouch)


@nb.njit(cache=True)
def _clean(m: np.ndarray, last: np.ndarray, margin: float, repair: bool) -> tuple[int, bool, float]:
    """:func:`repair_markers` (unless ``repair`` is False: a first frame), then the height.

    One kernel call per frame: the call, not the arithmetic, is what costs here.
    """
    filled, relabelled = repair_markers(m, last, margin) if repair else (0, False)
    return filled, relabelled, height(m, 0.0)


@nb.njit(cache=True)
def repair_markers(m: np.ndarray, last: np.ndarray, margin: float) -> tuple[int, bool]:
    """Fill occluded markers from ``last`` and undo one swap of two corner labels, in place.

    A swap is undone only when it explains the frame better than the labels do by
    more than ``margin`` mm (summed over the two corners). Returns the filled
    markers as bits and whether labels were swapped back.
    """
    filled = 0
    for i in range(5):
        if np.isnan(m[i, 0]) or np.isnan(m[i, 1]) or np.isnan(m[i, 2]):
            m[i, :] = last[i, :]
            filled |= 1 << i
    d = np.empty((4, 4))
    for i in range(4):
        for j in range(4):
            a, b = _CORNERS[i], _CORNERS[j]
            d[i, j] = math.sqrt(
                (m[a, 0] - last[b, 0]) ** 2
                + (m[a, 1] - last[b, 1]) ** 2
                + (m[a, 2] - last[b, 2]) ** 2
            )
    best_i = best_j = -1
    best_gain = margin
    for i in range(4):
        for j in range(i + 1, 4):
            gain = d[i, i] + d[j, j] - d[i, j] - d[j, i]
            if gain > best_gain:
                best_i, best_j, best_gain = i, j, gain
    if best_i < 0:
        return filled, False
    a, b = _CORNERS[best_i], _CORNERS[best_j]
    for k in range(3):
        m[a, k], m[b, k] = m[b, k], m[a, k]
    return filled, True
