"""Commissioning a rig: which heater moves which pouch, which way is up, where rest is.

The one physical relation every pouch obeys is that heating inflates it (DESIGN §16). So
commissioning watches every pouch with every heater off, then pulses each heater key in
turn and sees which pouch answers, and which way its centre moves. What it measures, per
pouch (docs/commissioning.md has the table and each verdict's fix):

- **capture rate** (frames per second received), **occlusions** (the fraction of frames with
  a marker missing), and the **noise floor**: the robust σ (1.4826 · MAD) of the centre's
  lift at rest, per frame. The lift is the centre minus the corners' mean along the corner
  winding's normal (:func:`..core.orientation.lift`); corner label swaps do not change it,
  nor does a common-mode drift of the whole marker set.
- **which key heats it**: pulsing key k moves pouch q when the median lift over the last
  ``window_s`` leaves its level before the pulse by more than ``k_sigma`` standard errors
  for ``hold_s``. A pouch moved by its own key is ``ok``; by another's, ``swapped_heater``;
  by none, ``dead_heater`` (others did move), ``unplugged_heater`` (and nothing hears its
  key), or ``no_response`` (no pulse moved any pouch: a bridge or supply problem).
- **the sign** (``orientation``): the side the centre moved to, relative to the winding.
- **the rest pose**: the coolest sustained state. Before the first pulse and after the
  last, commissioning waits until every pouch is *still* for ``rest_s`` (the medians of
  the window's three thirds agree to the noise), bounded by ``cool_max_s``, and for
  ``still_s`` between pulses; each still stretch is a candidate, and the rest is the one
  lowest on the inflating side (pooled with those as low within the noise). A pouch warm
  at the start (still deflating with its heater off) gets its rest after it has cooled,
  the way it deflated is a witness of its sign, and the report says so.
- **delay** (``delay_s``): from the identification pulse, the first one and from rest:
  heater on at full duty → the centre's height (a centred 0.5 s median) passes 4 standard
  errors of the noise and stays there: the dead time a controller must expect at most.
- **gain** (``gain_mm_per_s``): the rise rate at full duty, the slope of the secant between
  20 % and 80 % of the *reach* pulse's peak height (the reaction-curve slope R of
  Ziegler–Nichols, taken on two points that noise cannot move much).
- **largest height and volume** (``max_height_mm``, ``max_volume_ul``): the reach pulse heats
  every mapped pouch at once until its height stops rising (less than ``plateau_mm`` in
  ``plateau_s``), reaches ``max_height_mm`` if one is set, or ``reach_max_s`` (kept under the
  actuator's maximum on-time) passes.

:class:`Commissioning` is the protocol, a state machine with no I/O: frames go in
(:meth:`~Commissioning.observe`), time moves it on (:meth:`~Commissioning.step`), and it says
what each heater key should do (:meth:`~Commissioning.duty`); the actuator
(:class:`..plant.actuator.Actuator`) carries that out within its safety limits. The bus
service (:mod:`..services.commission`) and :func:`commission_twins` (variant twins stepped
offline, as fast as the CPU allows) drive the same object. The helpers at the top are
arithmetic on arrays.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import msgspec
import numpy as np

from ..bus.messages import CENTRE, CORNERS
from ..core.geometry import PAPER_POUCH, calibrate, pouch_frame, volume_per_mm
from ..estimation.calibration import PouchCalibration, RigCalibration
from ..plant.actuator import MAX_ON_S, Actuator
from ..plant.capture_model import CaptureParams
from ..plant.schedule import Decision
from ..plant.variants import Variant, VariantTwin
from ..plant.wiring import Wiring

__all__ = [
    "FIXES",
    "CommissionOptions",
    "Commissioning",
    "PouchReport",
    "commission_twins",
    "is_still",
    "level_threshold",
    "lifts",
    "reaction",
    "robust_sigma",
    "running_median",
    "step_sigma",
]

_MEDIAN_SE = math.sqrt(math.pi / 2)
"""Standard error of a median of n Gaussian samples: √(π/2) · σ / √n."""


@dataclass(frozen=True)
class CommissionOptions:
    """The protocol's durations and thresholds (defaults: a 120 Hz capture, mm)."""

    listen_s: float = 5.0
    """Frames watched with every heater off before anything else, from the first frame."""
    wait_s: float = 10.0
    """How long to wait for a first frame of any pouch (then every one is ``no_frames``)."""
    min_frames: int = 10
    """Fewer frames than this while listening: ``no_frames``."""
    still_s: float = 3.0
    """A pouch is still when the medians of this window's three thirds agree to the noise."""
    rest_s: float = 6.0
    """… and this long at the start and the end, where it is taken for the rest: a pouch just
    heated looks still for a second or two at its peak."""
    still_k: float = 4.0
    cool_max_s: float = 120.0
    """Longest wait for every pouch to be still: at the start, and after the reach pulse."""
    pulse_max_s: float = 40.0
    """Longest identification pulse (the paper's longest t_on): it stops at the first answer."""
    settle_min_s: float = 2.0
    settle_max_s: float = 60.0
    """After a pulse: wait for every pouch to be still and the answering ones back down."""
    reach: bool = True
    """Run the reach pulse (largest height, gain); False: both from the short pulse."""
    reach_max_s: float = MAX_ON_S["schedule"] - 0.5
    plateau_mm: float = 0.05
    plateau_s: float = 3.0
    max_height_mm: float | None = None
    """Stop the reach pulse at this height (None: at the plateau or ``reach_max_s``)."""
    window_s: float = 1.5
    k_sigma: float = 5.0
    """Detection: this many standard errors of the window's median."""
    hold_s: float = 0.5
    min_mm: float = 0.03
    """No threshold below this (a clean capture has σ = 0)."""
    step_s: float = 0.1
    """How often :meth:`Commissioning.step` needs calling (it copes with any rate)."""
    noisy_mm: float = 0.5
    """Noise σ above this: ``noisy`` (the twin's and OptiTrack's ≈ 0.22 mm)."""
    occluded_max: float = 0.2
    """More frames than this with a marker missing: ``occluded``."""

    def __post_init__(self) -> None:
        for name in ("listen_s", "wait_s", "still_s", "rest_s", "cool_max_s", "pulse_max_s",
                     "settle_max_s", "reach_max_s", "plateau_s", "window_s", "k_sigma", "still_k",
                     "min_mm", "step_s"):  # fmt: skip
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if self.max_height_mm is not None and not self.max_height_mm > 0:
            raise ValueError(f"max_height_mm must be > 0, got {self.max_height_mm!r}")

    def within(self, max_on_s: float) -> CommissionOptions:
        """These options with every pulse ending before an actuator's ``max_on_s`` would cut
        it (which would turn the heater off, then on again after its cool-down)."""
        cap = max_on_s - min(0.5, max_on_s / 10)
        return replace(self, pulse_max_s=min(self.pulse_max_s, cap),
                       reach_max_s=min(self.reach_max_s, cap))  # fmt: skip


# ---------------------------------------------------------------- arithmetic on arrays

_C = list(CORNERS)


def lifts(markers: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """(centre − corners' mean) · normal of (n, 5, 3) frames; NaN where one is missing."""
    m = np.asarray(markers, dtype=np.float64).reshape(-1, 5, 3)
    return (m[:, CENTRE] - m[:, _C].mean(axis=1)) @ np.asarray(normal, dtype=np.float64)


def robust_sigma(x: np.ndarray) -> float:
    """1.4826 · the median absolute deviation of the finite values (NaN if none)."""
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    if not x.size:
        return math.nan
    return float(1.4826 * np.median(np.abs(x - np.median(x))))


def step_sigma(x: np.ndarray) -> float:
    """The white noise σ of a series that may drift: from its frame-to-frame differences."""
    x = np.asarray(x, dtype=np.float64)
    return robust_sigma(np.diff(x[np.isfinite(x)])) / math.sqrt(2.0)


def level_threshold(sigma: float, n: int, k: float, min_mm: float) -> float:
    """``k`` standard errors of the median of ``n`` frames of noise ``sigma``, ≥ ``min_mm``."""
    if not (n > 0 and math.isfinite(sigma)):
        return math.inf
    return max(min_mm, k * _MEDIAN_SE * sigma / math.sqrt(n))


def is_still(t: np.ndarray, lift: np.ndarray, now: float, window_s: float, sigma: float,
             k: float, min_mm: float, rate_hz: float | None = None) -> bool:  # fmt: skip
    """Whether ``lift`` has not moved over [now − window_s, now]: the medians of the window's
    three thirds lie within k standard errors of their difference of each other (and each
    third holds at least a quarter of the frames the rate would give, if it is known)."""
    i0 = int(np.searchsorted(t, now - window_s))
    seg_t, seg = t[i0:], lift[i0:]
    ok = np.isfinite(seg)
    seg_t, seg = seg_t[ok], seg[ok]
    if seg.size < 9 or seg_t[0] > now - 0.9 * window_s:
        return False
    edges = np.searchsorted(seg_t, [now - window_s * 2 / 3, now - window_s / 3])
    thirds = np.split(seg, edges)
    n = min(len(x) for x in thirds)
    if n < 3 or (rate_hz and n < rate_hz * window_s / 12):
        return False
    medians = [float(np.median(x)) for x in thirds]
    return max(medians) - min(medians) <= math.sqrt(2) * level_threshold(sigma, n, k, min_mm)


def running_median(x: np.ndarray, width: int) -> np.ndarray:
    """The centred running median of ``x`` over ``width`` frames (NaN ignored; odd width)."""
    x = np.asarray(x, dtype=np.float64)
    half = max(0, width // 2)
    if x.size == 0 or half == 0:
        return x.copy()
    padded = np.pad(x, half, mode="constant", constant_values=np.nan)
    return _nanmedian(np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1), axis=1)


def _nanmedian(x: np.ndarray, axis: int | None = None) -> np.ndarray:
    """np.nanmedian, quiet about all-NaN slices (an occlusion): those are NaN, as wanted."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmedian(x, axis=axis)


def reaction(t: np.ndarray, h: np.ndarray) -> tuple[float, float] | None:
    """The rise of ``h`` (heights from the pulse's start, positive up): (peak, the slope of
    the secant from 20 % to 80 % of the peak, per second); None without a rise to measure."""
    ok = np.isfinite(h)
    t, h = t[ok], h[ok]
    if h.size < 3:
        return None
    top = int(np.argmax(h))
    peak = float(h[top])
    if not peak > 0:
        return None
    i20 = int(np.argmax(h[: top + 1] >= 0.2 * peak))
    i80 = i20 + int(np.argmax(h[i20 : top + 1] >= 0.8 * peak))
    if not t[i80] > t[i20]:
        return None
    return peak, 0.6 * peak / float(t[i80] - t[i20])


# ---------------------------------------------------------------- the protocol


class _Track:
    """One pouch's frames, in growing arrays: times, markers, lifts along the winding normal."""

    def __init__(self) -> None:
        self.n = 0
        self.t = np.empty(1024)
        self.m = np.empty((1024, 5, 3))
        self._lift = np.full(1024, np.nan)
        self._lifted = 0
        self.normal: np.ndarray | None = None
        self.sigma = math.nan
        """The noise σ of its lift, per frame (for the thresholds)."""

    def add(self, t: float, markers: np.ndarray) -> None:
        if self.n == len(self.t):
            self.t = np.resize(self.t, 2 * self.n)
            self.m = np.resize(self.m, (2 * self.n, 5, 3))
            self._lift = np.resize(self._lift, 2 * self.n)
        self.t[self.n] = t
        self.m[self.n] = markers
        self.n += 1

    @property
    def lift(self) -> np.ndarray:
        """The lifts of the frames so far (computed in batches, as they are asked for)."""
        if self.normal is not None and self._lifted < self.n:
            self._lift[self._lifted : self.n] = lifts(self.m[self._lifted : self.n], self.normal)
            self._lifted = self.n
        return self._lift

    def orient(self, until: float) -> bool:
        """Take the winding's normal from the frames so far (before ``until``) and compute
        every lift; False if a marker was never seen."""
        k = int(np.searchsorted(self.t[: self.n], until, side="right"))
        mean = _nanmedian(self.m[:k], axis=0)
        if not np.all(np.isfinite(mean)):
            return False
        try:
            rot, _ = pouch_frame(mean)
        except ValueError:
            return False
        self.normal = rot[2].copy()
        self.sigma = step_sigma(self.lift[:k])
        return True

    def window(self, t0: float, t1: float) -> slice:
        t = self.t[: self.n]
        return slice(int(np.searchsorted(t, t0)), int(np.searchsorted(t, t1, side="right")))

    def level(self, now: float, width: float) -> tuple[float, int]:
        """Median lift over [now − width, now] and how many frames it has."""
        x = self.lift[self.window(now - width, now)]
        x = x[np.isfinite(x)]
        return (float(np.median(x)), x.size) if x.size else (math.nan, 0)


@dataclass
class _Pulse:
    key: str
    on_at: float
    off_at: float | None = None
    base: dict[str, float] = field(default_factory=dict)
    answers: dict[str, tuple[int, float]] = field(default_factory=dict)
    """pouch → (side, when it was seen to move for ``hold_s``)."""
    runs: dict[str, tuple[int, float]] = field(default_factory=dict)


class PouchReport(msgspec.Struct, kw_only=True):
    """What commissioning found for one pouch."""

    pouch: str
    verdict: str
    fix: str = ""
    heater: str | None = None
    """The key (a pouch id) whose commands move it; None: none does."""
    orientation: int | None = None
    frames: int = 0
    capture_hz: float | None = None
    occluded_fraction: float | None = None
    noise_mm: float | None = None
    rest_height_mm: float | None = None
    delay_s: float | None = None
    gain_mm_per_s: float | None = None
    max_height_mm: float | None = None
    max_volume_ul: float | None = None
    waited_s: float = 0.0
    """How long it was still moving with every heater off at the start (warm)."""
    notes: list[str] = []
    calibration: PouchCalibration | None = None
    """Its entry in the calibration file (None: nothing learnt that may be kept)."""


FIXES: dict[str, str] = {
    "ok": "",
    "no_frames": "no frames of it arrived: is the capture bridge (or the twin) running, and "
    "does the rig file's entry for it match Motive's asset? (`rt-estimator status`, the "
    "bridge's `unresolved`)",
    "occluded": "a marker is missing in many frames: clear the cameras' view of the pouch, "
    "replace worn or loose markers",
    "noisy": "its markers are noisy: re-calibrate (wand) the cameras, remove reflections, "
    "check the markers are stuck down",
    "dead_heater": "its heater gives no heat although the others work: check its Peltier "
    "string, MOSFET, wiring and thermal cut-off",
    "unplugged_heater": "nothing hears lpm/{pouch}/heater: start the heater bridge or give it "
    "a channel for this pouch (`--channel {pouch}=N`)",
    "swapped_heater": "it moves with lpm/{heater}/heater: swap the two pouches' channels in "
    "the heater bridge (`--channel`) or their wires",
    "no_response": "no pouch moved when any heater was pulsed: is the heater bridge running "
    "and connected (`rt-estimator status`), the heater supply on?",
}
"""What to do about each verdict (``{pouch}``, ``{heater}`` filled in)."""


class Commissioning:
    """The commissioning protocol of one rig (see the module docstring).

    ``pouches``: the pouches to commission (None: every pouch seen while listening).
    ``heard(key)``: whether anything hears that pouch's heater key (None: cannot tell),
    asked once, when listening ends. Call :meth:`observe` with every frame, :meth:`step`
    at least every ``options.step_s`` with the same clock, and drive each key of
    :attr:`keys` with an actuator whose decision source is :meth:`source` (polled after
    every step).
    """

    def __init__(
        self,
        pouches: Sequence[str] | None = None,
        options: CommissionOptions | None = None,
        heard: Callable[[str], bool | None] | None = None,
    ) -> None:
        self.options = options or CommissionOptions()
        self.listed = list(pouches) if pouches else None
        self.tracks: dict[str, _Track] = {p: _Track() for p in self.listed or ()}
        self.hears: Callable[[str], bool | None] = heard or (lambda key: None)
        """Who hears a key (a driver that learns it only once running may replace it)."""
        self.heard: dict[str, bool | None] = {}
        self.phase = "listen"
        self.message = "listening with every heater off"
        """What it is doing now, in words (the service logs each change)."""
        self.present: list[str] = []
        """Pouches with frames and every marker seen while listening."""
        self.pulses: list[_Pulse] = []
        self.reach_pulse: dict[str, tuple[float, float | None]] = {}
        """key → (on, off) of the reach pulse."""
        self.still: dict[str, list[tuple[float, float]]] = {}
        """pouch → the still stretches seen, rest candidates."""
        self.waited: dict[str, float] = {}
        """pouch → seconds it took to be still at the start (a warm pouch cooling)."""
        self.deflates: dict[str, int] = {}
        """pouch → the side its lift moved to while it cooled at the start, if it did."""
        self.reports: dict[str, PouchReport] = {}
        self._on: dict[str, bool] = {}
        self._t0: float | None = None
        self._since = 0.0
        self._queue: list[str] = []
        self._mapped: dict[str, tuple[str, int]] = {}
        self._reach: dict[str, dict] = {}
        self._last_still = False

    # ---- what the driver asks

    @property
    def keys(self) -> list[str]:
        """The heater keys (pouch ids) to drive: commanded OFF from the start, pulsed in turn."""
        return list(self.listed) if self.listed else list(self.present)

    @property
    def done(self) -> bool:
        return self.phase == "done"

    def duty(self, key: str) -> float:
        return 1.0 if self._on.get(key) else 0.0

    def source(self, key: str) -> _KeySource:
        """``key``'s decision source (:class:`..plant.schedule.DecisionSource`) for its
        actuator: what this protocol wants now; finished once the protocol is done."""
        return _KeySource(self, key)

    # ---- what goes in

    def observe(self, pouch: str, t_s: float, markers: np.ndarray) -> None:
        """One frame of ``pouch`` at ``t_s`` (the clock of :meth:`step`): (5, 3), NaN = occluded."""
        track = self.tracks.get(pouch)
        if track is None:
            if self.listed is not None or self.phase != "listen":
                return
            track = self.tracks[pouch] = _Track()
        track.add(t_s, markers)

    def step(self, now: float) -> None:
        """Move the protocol on to ``now``."""
        o = self.options
        if self._t0 is None:
            self._t0 = self._since = now
        if self.phase == "listen":
            first = min((tr.t[0] for tr in self.tracks.values() if tr.n), default=None)
            if (first is None and now - self._since >= o.wait_s) or (
                first is not None and now - max(first, self._since) >= o.listen_s
            ):
                self._end_listen(now)
        elif self.phase == "cool":
            still = self._all_still(now)
            for p in self.present:
                if p not in self.waited and self._still(p, now):
                    soonest = max(self._since, float(self.tracks[p].t[0]) + o.rest_s)
                    self.waited[p] = max(0.0, now - soonest)
                    self._cooled(p, now)
            if still or now - self._since >= o.cool_max_s:
                self._record_still(now)
                self._next(now)
        elif self.phase == "pulse":
            pulse = self.pulses[-1]
            self._watch(pulse, now)
            if pulse.answers or now - pulse.on_at >= o.pulse_max_s:
                self._off(pulse.key)
                pulse.off_at = now
                self._enter("settle", now, f"{pulse.key}: heater off, waiting for every pouch "
                            "to be still")  # fmt: skip
        elif self.phase == "settle":
            pulse = self.pulses[-1]
            self._watch(pulse, now)
            waited = now - (pulse.off_at or now)
            if (waited >= o.settle_min_s and self._all_still(now) and self._down(pulse, now)) \
                    or waited >= o.settle_max_s:  # fmt: skip
                self._record_still(now)
                self._next(now)
        elif self.phase == "reach":
            self._watch_reach(now)
        elif self.phase == "final" and (
            (now - self._since >= o.settle_min_s and self._all_still(now))
            or now - self._since >= o.cool_max_s
        ):
            self._record_still(now)
            self._finish(now)

    def abort(self) -> None:
        """Every heater off, nothing more to do (the driver stops)."""
        self._on.clear()
        if self.phase != "done":
            self.phase, self.message = "done", "stopped"

    # ---- phases

    def _enter(self, phase: str, now: float, message: str) -> None:
        self.phase, self._since, self.message = phase, now, message

    def _off(self, key: str) -> None:
        self._on[key] = False

    def _end_listen(self, now: float) -> None:
        o = self.options
        for p, tr in self.tracks.items():
            if tr.n >= o.min_frames and tr.orient(now):
                self.present.append(p)
        if self.listed is None:
            self.present.sort()
        for k in self.keys:
            self.heard[k] = self.hears(k)
        self._queue = [p for p in self.keys if p in self.present]
        self._enter("cool", now, "waiting for every pouch to be still (cooled)")

    def _cooled(self, p: str, now: float) -> None:
        """``p`` is still now: if it moved getting there, with every heater off, it was
        cooling, and the way it moved is the way it deflates (the cooling witness)."""
        o, tr = self.options, self.tracks[p]
        start, n0 = tr.level(float(tr.t[0]) + o.window_s, o.window_s)
        end, n1 = tr.level(now, o.window_s)
        d = end - start
        if math.isfinite(d) and abs(d) > 2 * self._threshold(p, min(n0, n1)):
            self.deflates[p] = 1 if d > 0 else -1

    @property
    def _still_s(self) -> float:
        o = self.options
        return o.rest_s if self.phase in ("cool", "final") else o.still_s

    def _still(self, p: str, now: float) -> bool:
        o, tr = self.options, self.tracks[p]
        n = tr.n
        return is_still(tr.t[:n], tr.lift[:n], now, self._still_s, tr.sigma, o.still_k, o.min_mm)

    def _live(self, p: str, now: float) -> bool:
        tr = self.tracks[p]
        return tr.n > 0 and tr.t[tr.n - 1] >= now - 1.0

    def _all_still(self, now: float) -> bool:
        return all(self._still(p, now) for p in self.present if self._live(p, now))

    def _record_still(self, now: float) -> None:
        for p in self.present:
            if self._still(p, now):
                self.still.setdefault(p, []).append((now - self._still_s, now))

    def _threshold(self, p: str, n: int) -> float:
        o = self.options
        return level_threshold(self.tracks[p].sigma, n, o.k_sigma, o.min_mm)

    def _next(self, now: float) -> None:
        """Start the next identification pulse, or the reach pulse, or the last cooling."""
        o = self.options
        if self.phase == "cool":
            for p in self.present:  # the thresholds from the noise at rest, now it is still
                tr = self.tracks[p]
                w = tr.window(now - o.rest_s, now)
                at_rest = robust_sigma(tr.lift[w])
                if math.isfinite(at_rest):
                    tr.sigma = max(at_rest, step_sigma(tr.lift[w]))
        if self._queue:
            key = self._queue.pop(0)
            pulse = _Pulse(key, now)
            for p in self.present:
                pulse.base[p] = self.tracks[p].level(now, o.window_s)[0]
            self.pulses.append(pulse)
            self._on[key] = True
            self._enter("pulse", now, f"{key}: heater on (at most {o.pulse_max_s:g} s), "
                        "watching which pouch moves")  # fmt: skip
            return
        if self.phase != "reach" and o.reach and self._map():
            self._reach = {}
            for p, (key, side) in self._mapped.items():
                base = self.tracks[p].level(now, o.window_s)[0]
                self._reach[p] = {"key": key, "side": side, "base": base, "peak": 0.0,
                                  "hist": [], "done": False}  # fmt: skip
                self.reach_pulse[key] = (now, None)
                self._on[key] = True
            self._enter("reach", now, f"reach: heating {', '.join(sorted(self.reach_pulse))} "
                        f"until the heights stop rising (at most {o.reach_max_s:g} s)")  # fmt: skip
            return
        self._map()
        self._on.clear()
        self._enter("final", now, "every heater off, waiting for every pouch to cool")

    def _watch(self, pulse: _Pulse, now: float) -> None:
        """Which pouches moved since the pulse began (held for ``hold_s`` on one side).

        A pouch that answered an earlier pulse counts only on the side it inflated to then:
        moving the other way is it cooling down from that pulse, not an answer; one seen
        cooling at the start counts only against the way it deflated."""
        o = self.options
        known = {p: -side for p, side in self.deflates.items()}
        known.update({p: side for pl in self.pulses[:-1] for p, (side, _) in pl.answers.items()})
        for p in self.present:
            if p in pulse.answers:
                continue
            level, n = self.tracks[p].level(now, o.window_s)
            d = level - pulse.base.get(p, math.nan)
            side = 0
            if math.isfinite(d) and abs(d) > self._threshold(p, n):
                side = 1 if d > 0 else -1
            if p in known and side != known[p]:
                side = 0
            run_side, since = pulse.runs.get(p, (0, now))
            if side == 0 or side != run_side:
                pulse.runs[p] = (side, now)
            elif now - since >= o.hold_s:
                pulse.answers[p] = (side, now)

    def _down(self, pulse: _Pulse, now: float) -> bool:
        """The pouches that answered are back near their level before the pulse."""
        o = self.options
        for p in pulse.answers:
            level, n = self.tracks[p].level(now, o.window_s)
            if self._live(p, now) and not abs(level - pulse.base[p]) <= self._threshold(p, n):
                return False
        return True

    def _map(self) -> dict[str, tuple[str, int]]:
        """pouch → (the key that moves it soonest, the side it moves to)."""
        best: dict[str, tuple[float, str, int]] = {}
        for pulse in self.pulses:
            for p, (side, at) in pulse.answers.items():
                if p not in best or at - pulse.on_at < best[p][0]:
                    best[p] = (at - pulse.on_at, pulse.key, side)
        self._mapped = {p: (k, side) for p, (_, k, side) in best.items()}
        return self._mapped

    def _watch_reach(self, now: float) -> None:
        o = self.options
        for p, r in self._reach.items():
            if r["done"]:
                continue
            level, n = self.tracks[p].level(now, o.window_s)
            h = r["side"] * (level - r["base"])
            if math.isfinite(h):
                r["hist"].append((now, h))
                r["peak"] = max(r["peak"], h)
            past = [x for t, x in r["hist"] if t <= now - o.plateau_s]
            started = r["peak"] > self._threshold(p, max(n, 1)) * 3
            flat = False
            if past and math.isfinite(h):
                rise = h - past[-1]
                r["rise"] = max(r.get("rise", 0.0), rise)
                # Stopped rising: by little, and by little beside how fast it rose (a slow
                # pouch rising steadily is not at its plateau).
                flat = started and rise < o.plateau_mm and rise < 0.25 * r["rise"]
            high = o.max_height_mm is not None and h >= o.max_height_mm
            if flat or high or now - self._since >= o.reach_max_s or not self._live(p, now):
                r["done"] = True
        for key, (on, off) in list(self.reach_pulse.items()):
            if off is None and all(r["done"] for r in self._reach.values() if r["key"] == key):
                self._off(key)
                self.reach_pulse[key] = (on, now)
        if all(off is not None for _, off in self.reach_pulse.values()):
            self._on.clear()
            self._enter("final", now, "reach done: every heater off, waiting for every pouch "
                        "to cool")  # fmt: skip

    # ---- the findings

    def _finish(self, now: float) -> None:
        self._on.clear()
        mapped = self._map()
        pulsed = [pl.key for pl in self.pulses]
        anyone = any(pl.answers for pl in self.pulses)
        moves = {pl.key: sorted(pl.answers) for pl in self.pulses}
        for p in self.listed or self.present:
            self.reports[p] = self._report(p, now, mapped, pulsed, anyone, moves)
        self._enter("done", now, "done")

    def _report(self, p, now, mapped, pulsed, anyone, moves) -> PouchReport:
        o, tr = self.options, self.tracks.get(p)
        rep = PouchReport(pouch=p, verdict="ok", frames=tr.n if tr else 0)
        if tr is None or tr.n < o.min_frames:
            rep.verdict = "no_frames"
            if self.listed:
                rep.notes.append("not pulsed: a pouch that cannot be watched is not heated")
            return _fixed(rep)
        t, n = tr.t[: tr.n], tr.n
        if n > 1 and t[-1] > t[0]:
            rep.capture_hz = (n - 1) / float(t[-1] - t[0])
        rep.occluded_fraction = float(np.mean(~np.isfinite(tr.m[:n]).all(axis=(1, 2))))
        if p not in self.present:
            rep.verdict = "occluded"
            rep.notes.append("a marker was never seen while listening: nothing measured")
            return _fixed(rep)
        if not self._live(p, now):
            rep.notes.append(f"its frames stopped {now - t[-1]:.0f} s before the end")
        rep.waited_s = self.waited.get(p, math.inf)
        if rep.waited_s > o.still_s:
            waited = "never" if math.isinf(rep.waited_s) else f"for {rep.waited_s:.0f} s"
            rep.notes.append(f"it kept moving with every heater off at the start ({waited} "
                             "before it was still): it was warm")  # fmt: skip
        key, side = mapped.get(p, (None, None))
        rep.heater, rep.orientation = key, side
        heard = self.heard.get(p)
        if key is None:
            if heard is False:
                rep.verdict = "unplugged_heater"
            elif not anyone:
                rep.verdict = "no_response"
            else:
                rep.verdict = "dead_heater"
            if moves.get(p):
                rep.notes.append(f"lpm/{p}/heater moves {', '.join(moves[p])}")
        elif key != p:
            rep.verdict = "swapped_heater"
        others = [pl.key for pl in self.pulses if p in pl.answers and pl.key != key]
        if others:
            rep.notes.append(f"also moved by lpm/{others[0]}/heater (heat reaching it from a "
                             "neighbour, or a second wire)")  # fmt: skip
        if p not in pulsed and p in (self.listed or ()):
            rep.notes.append("its own key was not pulsed")
        self._measure(rep, tr, side or 1, key)
        if rep.verdict == "ok":
            if rep.occluded_fraction > o.occluded_max:
                rep.verdict = "occluded"
            elif rep.noise_mm is not None and rep.noise_mm > o.noisy_mm:
                rep.verdict = "noisy"
        return _fixed(rep)

    def _measure(self, rep: PouchReport, tr: _Track, side: int, key: str | None) -> None:
        """Rest, noise, delay, gain and largest height of a pouch (sign ``side``)."""
        o, n = self.options, tr.n
        t = tr.t[:n]
        windows = self.still.get(rep.pouch) or [(float(t[0]), float(t[0]) + o.listen_s)]
        levels = []  # each still stretch's median lift, on the inflating side
        for a, b in windows:
            x = tr.lift[tr.window(a, b)]
            x = x[np.isfinite(x)]
            levels.append(side * float(np.median(x)) if x.size else math.inf)
        best = int(np.argmin(levels))
        w = tr.window(*windows[best])
        thr = self._threshold(rep.pouch, w.stop - w.start)
        # The coolest stretch, pooled with every other as cool within the noise: the lowest
        # of several noisy medians alone would sit below the rest by about one of their σ.
        rows = np.concatenate(
            [
                np.arange(tr.n)[tr.window(*windows[i])]
                for i in range(len(windows))
                if levels[i] - levels[best] <= thr
            ]
        )
        if levels[0] - levels[best] > thr:
            rep.notes.append(
                f"rest taken {windows[best][0] - windows[0][0]:.0f} s after the "
                f"start, {levels[0] - levels[best]:.2f} mm below where it started"
            )
        rep.noise_mm = robust_sigma(tr.lift[w])
        rest = _nanmedian(tr.m[rows], axis=0)
        rest_level = side * float(np.nanmedian(tr.lift[rows]))
        if key is None:
            return
        width = _odd(0.5 * (rep.capture_hz or 120.0))
        h = side * running_median(tr.lift[:n], width) - rest_level  # height above rest
        thr = level_threshold(tr.sigma, width, 4.0, o.min_mm)
        first = next(pl for pl in self.pulses if pl.key == key and rep.pouch in pl.answers)
        i0, i1 = np.searchsorted(t, [first.on_at, first.answers[rep.pouch][1]])
        before = side * first.base[rep.pouch] - rest_level
        below = np.flatnonzero(~(h[i0:i1] - before > thr))
        onset = min(i0 + (int(below[-1]) + 1 if below.size else 0), n - 1)
        rep.delay_s = max(0.0, float(t[onset] - first.on_at))
        on, off = self.reach_pulse.get(key, (first.on_at, first.off_at))
        seg = slice(*np.searchsorted(t, [on, (off if off is not None else t[-1]) + 5.0]))
        start = h[seg][np.isfinite(h[seg])]
        rise = reaction(t[seg], h[seg] - start[0]) if start.size else None
        if rise is not None and rise[0] > 2 * thr:
            rep.gain_mm_per_s = rise[1]
        if not o.reach:
            rep.notes.append("no reach pulse: the largest height and the gain are a short "
                             "pulse's, below what the pouch can do")  # fmt: skip
        if np.isfinite(h).any():
            rep.max_height_mm = max(0.0, float(np.nanmax(h)))
            rep.max_volume_ul = rep.max_height_mm * volume_per_mm(PAPER_POUCH)
        try:
            cal = calibrate(rest, side)
        except ValueError as exc:
            rep.notes.append(f"no rest pose: {exc}")
            return
        rep.rest_height_mm = cal.rest_height_mm
        rep.calibration = PouchCalibration(
            orientation=side,
            decided_by="commission",
            rest_markers=[tuple(map(float, m)) for m in rest],
            rest_height_mm=cal.rest_height_mm,
            noise_mm=_finite(rep.noise_mm),
            heater=None if key == rep.pouch else key,
            delay_s=rep.delay_s,
            gain_mm_per_s=rep.gain_mm_per_s,
            max_height_mm=rep.max_height_mm,
            max_volume_ul=rep.max_volume_ul,
            capture_hz=rep.capture_hz,
            occluded_fraction=rep.occluded_fraction,
            updated_ns=time.time_ns(),
        )

    def calibration(self, name: str, base: RigCalibration | None = None) -> RigCalibration:
        """The rig's calibration: ``base``'s pouches, with every commissioned one replaced by
        what was learnt now (or dropped, if nothing may be kept: no sign was decided)."""
        pouches = dict(base.pouches) if base is not None else {}
        for p, rep in self.reports.items():
            pouches.pop(p, None)
            if rep.calibration is not None:
                pouches[p] = msgspec.structs.replace(
                    rep.calibration, verdict=rep.verdict,
                    note="; ".join(rep.notes)[:1000] or None)  # fmt: skip
        return RigCalibration(name=name, written_by="commission", pouches=pouches)


class _KeySource:
    """One key's wish in a :class:`Commissioning`, as an actuator's decision source. Its
    decisions change whenever the protocol steps, so it is to be polled every step."""

    def __init__(self, proto: Commissioning, key: str) -> None:
        self.proto, self.key = proto, key

    def decide(self, t_s: float) -> Decision | None:
        if self.proto.done:
            return None
        on = self.proto.duty(self.key) > 0
        return Decision(on, 1.0 if on else 0.0, "explicit")

    def next_change(self, t_s: float) -> float:
        return t_s


def _odd(x: float) -> int:
    n = max(1, round(x))
    return n if n % 2 else n + 1


def _finite(x: float | None) -> float | None:
    return x if x is not None and math.isfinite(x) else None


def _fixed(rep: PouchReport) -> PouchReport:
    rep.fix = FIXES[rep.verdict].format(pouch=rep.pouch, heater=rep.heater)
    return rep


# ---------------------------------------------------------------- offline, on variant twins


def commission_twins(
    pouches: Sequence[str],
    variants: Variant | str | Mapping[str, Variant | str] = "twin",
    *,
    wiring: Wiring | None = None,
    missing: Sequence[str] = (),
    seed: int = 0,
    capture: CaptureParams | None = None,
    options: CommissionOptions | None = None,
    max_on_s: float = MAX_ON_S["schedule"],
    preheat_s: Mapping[str, float] | None = None,
    limit_s: float = 1800.0,
) -> Commissioning:
    """Commission a rig of variant twins offline, frame by frame, as fast as the CPU allows.

    The protocol, the actuators (safety, heartbeats) and the wiring are the live ones; only
    the bus is missing. ``missing``: pouches listed but never captured; ``preheat_s``: pouches
    heated at full duty for that long before the first frame (they start warm). Stops after
    ``limit_s`` simulated seconds at the latest (RuntimeError: the protocol did not end).
    """
    wiring = wiring or Wiring()
    wiring.check(list(pouches))
    twins = {
        p: VariantTwin(variants if isinstance(variants, Variant | str) else variants[p], capture,
                       seed=seed, pouch=p)
        for p in pouches
    }  # fmt: skip
    options = (options or CommissionOptions()).within(max_on_s)
    for p, seconds in (preheat_s or {}).items():
        twin = twins[p]
        for _ in range(round(seconds * twin.capture.rate_hz)):
            twin.heat(1.0)
    proto = Commissioning([*pouches, *missing], options, heard=wiring.heard)
    rate = (capture or CaptureParams()).rate_hz
    every = max(1, round(proto.options.step_s * rate))
    actuators: dict[str, Actuator] = {}
    duty: dict[str, float] = {}
    drivers = {p: wiring.driver(p) for p in pouches}
    frame = 0
    while not proto.done:
        t = frame / rate
        if t > limit_s:
            raise RuntimeError(f"commissioning did not end within {limit_s:g} s ({proto.phase})")
        for p, twin in twins.items():
            twin.capture_now()
            if twin.delivered:
                proto.observe(p, t + twin.jitter_ns * 1e-9, twin.markers.copy())
        if frame % every == 0:
            proto.step(t)
            for k in proto.keys:
                if k not in actuators:
                    actuators[k] = Actuator(k, proto.source(k), max_on_s=max_on_s)
                for cmd in actuators[k].poll(t):
                    duty[k] = cmd.level
        for p, twin in twins.items():
            twin.heat(duty.get(drivers[p], 0.0) if drivers[p] else 0.0)
        frame += 1
    for a in actuators.values():
        a.stop(frame / rate)
    return proto
