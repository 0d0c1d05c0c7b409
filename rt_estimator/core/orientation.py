"""Which way is up: a pouch's height sign from how it inflates, not from how it is labelled.

The corner winding that orients :func:`.geometry.height` is a labelling convention: the
mirror-image labelling or a left-handed capture frame turns every height negative. So the
sign is learnt per pouch, once, from the centre marker's first sustained departure from
rest along the winding normal (a pouch is at rest while it is calibrated), with a prior
and an explicit override. The rules and the reasons: docs/intake.md, "Which way is up".
Arithmetic on arrays handed in only: the estimator and the offline reader call the same
object frame by frame, so they decide on the same frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numba as nb
import numpy as np

from ..bus.messages import CENTRE, CORNERS
from .geometry import Calibration, pouch_frame

__all__ = ["MODES", "STATE", "Orientation", "OrientationOptions", "decide_step", "flip", "lift"]

Mode = Literal["auto", "+1", "-1"]
MODES: tuple[str, ...] = ("auto", "+1", "-1")
_C = np.array(CORNERS, dtype=np.int64)


@dataclass(frozen=True)
class OrientationOptions:
    """Thresholds of the decision (defaults: 120 Hz capture, ≈ 0.2 mm noise, mm heights)."""

    k_sigma: float = 3.0
    """The threshold in robust standard deviations of d at rest."""
    min_mm: float = 0.2
    """… and never below this (a clean capture has σ = 0)."""
    hold_s: float = 0.2
    """How long d must stay beyond the threshold, on one side."""
    fps: float = 120.0
    prior_k: float = 4.0
    """The rest height is a prior when it is this many standard errors from zero …"""
    prior_min_mm: float = 0.1
    """… and at least this large."""

    def __post_init__(self) -> None:
        if not (self.k_sigma >= 0 and self.min_mm > 0 and self.hold_s >= 0 and self.fps > 0
                and self.prior_k >= 0 and self.prior_min_mm > 0):  # fmt: skip
            raise ValueError("orientation thresholds must be ≥ 0 (min_mm, fps > 0)")

    @property
    def hold_frames(self) -> int:
        return max(1, math.ceil(self.hold_s * self.fps - 1e-9))


@nb.njit(cache=True)
def lift(markers: np.ndarray, normal: np.ndarray) -> float:
    """(centre − mean of the corners) · normal, for one (5, 3) frame: d without d_rest."""
    s = 0.0
    for j in range(3):
        mean = 0.0
        for k in _C:
            mean += markers[k, j]
        s += (markers[CENTRE, j] - 0.25 * mean) * normal[j]
    return s


STATE = 9
"""Floats of one decision's state (:attr:`Orientation.state`): d_rest, threshold, hold,
side, count, frames watched, the winding's normal (3)."""


@nb.njit(cache=True)
def decide_step(markers: np.ndarray, state: np.ndarray) -> int:
    """One frame of the decision, on :attr:`Orientation.state` (so a kernel over many
    pouches steps it too). Returns the side decided (±1) on the frame the count reaches
    ``hold``, else 0."""
    state[5] += 1.0
    d = lift(markers, state[6:9]) - state[0]
    side = 1.0 if d > state[1] else -1.0 if d < -state[1] else 0.0
    if side == 0.0 or side != state[3]:
        state[3], state[4] = side, 1.0 if side != 0.0 else 0.0
    else:
        state[4] += 1.0
    return int(side) if state[4] >= state[2] else 0


def flip(cal: Calibration) -> Calibration:
    """The same calibration with local z the other way (what orientation −1 gives)."""
    rot = cal.rot.copy()
    rot[2] = -rot[2]
    rest = cal.rest_local.copy()
    rest[:, 2] = -rest[:, 2]
    return Calibration(rot, cal.origin.copy(), rest, -cal.rest_height_mm)


class Orientation:
    """One pouch's height sign s, relative to its corner winding, learnt as it inflates.

    :meth:`settle` with the calibration's rest frames (capture coordinates, occlusions
    filled) returns the s to calibrate with; then :meth:`update` with every later frame
    returns True on the one frame where s changes (flip the calibration, restart the
    reservoir). Multiply heights measured by the winding (:func:`.geometry.height`) by
    :attr:`sign`.
    """

    def __init__(self, mode: Mode = "auto", options: OrientationOptions | None = None,
                 state: np.ndarray | None = None) -> None:  # fmt: skip
        if mode not in MODES:
            raise ValueError(f"orientation must be one of {', '.join(MODES)}, got {mode!r}")
        self.mode = mode
        self.options = options or OrientationOptions()
        self.sign = -1 if mode == "-1" else 1
        self.source = "config" if mode != "auto" else "winding"
        """Where :attr:`sign` comes from: config, motion (decided), rest or winding (priors)."""
        self.decided_at: int | None = None
        """Frames seen after calibration when the motion decided (None: not yet)."""
        self.state = np.zeros(STATE) if state is None else state
        """The decision's numbers (:data:`STATE`; ``state``: a row of a caller's array)."""
        self.state[:] = (0.0, self.options.min_mm, self.options.hold_frames, 0, 0, 0, 0, 0, 0)
        self.watching = False
        """Frames are being watched: settled in auto mode, not decided yet (the hot path)."""

    @classmethod
    def decided_as(cls, sign: int, options: OrientationOptions | None = None) -> Orientation:
        """A sign learnt before (the pouch was forgotten, or the model reloaded): kept."""
        o = cls("+1" if sign > 0 else "-1", options)
        o.source = "motion"
        return o

    @property
    def decided(self) -> bool:
        """The sign is settled (by the config or by an inflation): no more changes."""
        return self.source in ("config", "motion")

    @property
    def pending(self) -> bool:
        """The sign still rests on a prior: what the ``orientation_pending`` flag says."""
        return not self.decided

    @property
    def threshold_mm(self) -> float:
        return float(self.state[1])

    def settle(self, rest_frames: np.ndarray) -> int:
        """The calibration is taken from ``rest_frames`` (k, 5, 3): set the threshold and
        the prior; returns the sign."""
        if self.decided:
            return self.sign
        frames = np.asarray(rest_frames, dtype=np.float64).reshape(-1, 5, 3)
        if not len(frames):
            raise ValueError("settle() needs the calibration's rest frames")
        rot, _ = pouch_frame(frames)
        normal = np.ascontiguousarray(rot[2])
        d = np.array([lift(f, normal) for f in frames])
        d_rest = float(np.mean(d))
        o = self.options
        sigma = 1.4826 * float(np.median(np.abs(d - np.median(d))))
        self.state[:6] = (d_rest, max(o.k_sigma * sigma, o.min_mm), o.hold_frames, 0.0, 0.0, 0.0)
        self.state[6:] = normal
        clear = max(o.prior_k * sigma / math.sqrt(len(d)), o.prior_min_mm)
        if abs(d_rest) >= clear:
            self.sign, self.source = (1 if d_rest > 0 else -1), "rest"
        else:
            self.sign, self.source = 1, "winding"
        self.watching = True
        return self.sign

    def update(self, markers: np.ndarray) -> bool:
        """One frame after the calibration; True if the sign just changed."""
        if not self.watching:
            return False
        side = decide_step(markers, self.state)
        return self.conclude(side) if side else False

    def conclude(self, side: int) -> bool:
        """The motion decided ``side`` (:func:`decide_step` said so, here or in a caller's
        kernel): the sign is settled; True if it changed."""
        changed = side != self.sign
        self.sign, self.source, self.decided_at = side, "motion", int(self.state[5])
        self.watching = False
        return changed
