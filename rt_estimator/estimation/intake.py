"""Frame hygiene: turn whatever arrives on ``lpm/<pouch>/markers`` into clean frames, or a reason.

A capture system misbehaves in known ways, and each has one defined answer:

| what arrives | answer | reason counted |
|---|---|---|
| not JSON, wrong shape/type, NaN/inf, coordinate beyond ±1e6 mm | rejected | ``malformed`` |
| key and payload disagree on the pouch, or an invalid key | rejected | ``bad_key`` |
| a pouch not in the allow-list, or beyond capacity | rejected | ``unknown_pouch`` / ``capacity`` |
| the same sequence number again | dropped | ``duplicate`` |
| an older sequence number | dropped | ``out_of_order`` |
| a first frame with occluded markers (nothing to fill from) | rejected | ``occluded_start`` |
| corners that span no plane | rejected | ``degenerate`` |
| frames missing, more than ``gap_frames`` in a row | accepted; state restarts | ``gap`` (flag) |
| seq going back on a much newer frame (source restarted) | accepted; state restarts | ``restart`` |
| occluded markers | filled from their last good value | ``filled`` (flag) |
| two corner labels swapped | put back in order | ``relabelled`` (flag) |
| a timestamp that goes back or leaps ahead | accepted (order is by sequence) | ``clock_jump`` |

Ordering and gaps are judged by the sequence number, which the capture side
controls, never by the clock, which can jump. Nothing here does I/O: the daemon
owns the bus and the logging; this module owns the decisions, so they can be
tested frame by frame.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from itertools import chain

import numba as nb
import numpy as np

from .bus import POUCH_RE
from .geometry import height
from .messages import CORNERS, MarkerFrame, MessageError, decode

__all__ = ["REJECTIONS", "REPAIRS", "Accepted", "Intake", "IntakeOptions", "Rejected"]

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


@dataclass(slots=True)
class Accepted:
    """A clean frame, ready to step the reservoir."""

    pouch: str
    frame: MarkerFrame
    markers: np.ndarray
    """(5, 3) float64 capture coordinates, occlusions filled and labels repaired."""
    restart: bool
    """The pouch's state must start again (first frame, gap or source restart)."""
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
        if len(parts) != 3 or parts[1] != frame.pouch or not POUCH_RE.match(parts[1]):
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
            self._tracks[f.pouch] = _Track(f.seq, f.t_ns, m)
        else:
            track.seq, track.t_ns, track.last = f.seq, f.t_ns, m
        self.counts["accepted"] += 1
        return Accepted(f.pouch, f, m, restart, gap, filled, relabelled, h)

    def _reject(self, reason: str, detail: str, pouch: str | None = None) -> Rejected:
        self.counts[reason] += 1
        return Rejected(reason, detail, pouch)


@nb.njit(cache=True)
def _clean(m: np.ndarray, last: np.ndarray, margin: float, repair: bool) -> tuple[int, bool, float]:
    """:func:`_repair` (unless ``repair`` is False: a first frame), then the centre height.

    One kernel call per frame: the call, not the arithmetic, is what costs here.
    """
    filled, relabelled = _repair(m, last, margin) if repair else (0, False)
    return filled, relabelled, height(m, 0.0)


@nb.njit(cache=True)
def _repair(m: np.ndarray, last: np.ndarray, margin: float) -> tuple[int, bool]:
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
