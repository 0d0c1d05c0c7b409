"""Which way is up, and where rest is: a pouch's height sign from its response to heating.

The corner winding that orients :func:`.geometry.height` is a labelling convention, and
the rest height is a guess (markers on a flat pouch are coplanar at rest). The one
physical relation every pouch obeys is that heating inflates it, and the heater commands
are on the bus: so the sign is the direction the centre moves, along the winding normal,
when a heating starts from rest. The rest itself is the pouch's coolest sustained state:
a pouch that keeps deflating below its "rest" with the heater off started warm, and is
calibrated again once it has cooled.

Everything is measured on d(t) = (centre − mean of the corners) · n₀, the centre's lift
along the winding normal of the calibration: it needs no plane fit and does not depend
on the corners' labels, so a swap, an occlusion or an outlier on one corner cannot tip
it. Frames are taken in blocks of ``block_s`` whose medians (robust to the capture's
spikes) feed a ring; the decision compares the last second's mean of block medians with
a reference taken while the pouch rested. The rules and the reasons: docs/intake.md,
"Which way is up". Arithmetic on arrays handed in only (:func:`watch_step` is a Numba
kernel the intake runs for every pouch of a batch), so the live estimator and the
offline reader decide on the same frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from ..bus.messages import CENTRE, CORNERS
from .geometry import Calibration

__all__ = [
    "BLOCK_MAX",
    "BY_DEPARTURE",
    "CONTRADICTED",
    "DECIDED",
    "DOWN",
    "RECALIBRATE",
    "REST_AT_BASE",
    "REST_LOW",
    "REST_OK",
    "RING",
    "UP",
    "WATCH",
    "OrientationOptions",
    "flip",
    "lift",
    "watch_start",
    "watch_step",
]

_C = np.array(CORNERS, dtype=np.int64)

# What :func:`watch_step` reports (bits).
UP, DOWN, CONTRADICTED, REST_LOW, REST_OK, RECALIBRATE, BY_DEPARTURE, REST_AT_BASE = (
    1 << i for i in range(8)
)
DECIDED = UP | DOWN

# The per-pouch state (floats): the winding normal, the rest lift, the noise, the block
# being filled, the ring of block medians, the heating window, the rest watch.
(_N0, _N1, _N2, _D_REST, _SIGMA, _NBLK, _BT, _HEAD, _COUNT, _SIDE, _WIN, _WT0, _WEND, _WBASE,
 _WSB, _HOLD, _HSIDE, _PREV, _EDGE, _EDGE_T, _FIRST_T, _REST_PENDING, _LOW, _OFF_S,
 _LAST_T, _ONSET, _WTREND, _WCOLD, _COFF, _CEND, _PRIOR) = range(31)  # fmt: skip
WATCH = 31
"""Floats of one pouch's watch state."""
BLOCK_MAX = 64
"""Frames of one block at most (0.1 s at up to 640 Hz)."""
RING = 100
"""Block medians kept (10 s at 10 blocks a second)."""
_HEATING, _DEPARTURE, _CONFIRM = 1.0, 2.0, 3.0
_UNKNOWN_NOISE_MM = 0.3
"""The noise assumed until it is measured (a calibration file without it): cautious."""
_MEDIAN_EFFICIENCY = 1.2533
"""σ of the median of n Gaussian samples ≈ 1.2533 σ / √n."""


@dataclass(frozen=True)
class OrientationOptions:
    """Thresholds of the decisions (defaults: 120 Hz capture, ≈ 0.2 mm noise, mm heights).

    A heating decides the sign only when it starts from rest: the heater known off for
    ``quiet_s`` and the centre still (no trend, no jump) over the ``reference_s`` before
    it. Then the last ``average_s`` of block medians must stay ``k_sigma`` standard errors
    (at least ``min_mm``) to one side of that reference for ``hold_s``, within
    ``window_s`` of the heater turning on.
    """

    fps: float = 120.0
    block_s: float = 0.1
    average_s: float = 2.0
    hold_s: float = 0.5
    quiet_s: float = 8.0
    """The heater off this long before a heating that decides (the pouch has cooled: a
    pouch still saturated from the last heating could only sink)."""
    reference_s: float = 3.0
    window_s: float = 30.0
    """The twin responds 5–12 s after the heater turns on; a rig may be slower."""
    k_sigma: float = 4.5
    min_mm: float = 0.05
    slope_mm_s: float = 0.01
    """A reference drifting faster than this (beyond its noise) is not rest."""
    prior_k: float = 6.0
    """The rest height is a prior (only for the provisional local frame) when it is this
    many per-frame noise σ from zero …"""
    prior_min_mm: float = 0.3
    """… and at least this large."""
    rest_min_mm: float = 0.1
    """A pouch this far (and ``k_sigma`` standard errors) below its rest, heated or not, for
    ``rest_hold_s``, started warm: its rest is taken again once it has cooled."""
    rest_hold_s: float = 0.3
    low_s: float = 1.0
    """… the mean over this long (short: a warm pouch sinks 0.1–0.3 mm/s, and the lag of
    the mean is what is published below its rest before it is caught)."""
    cool_s: float = 8.0
    """… cooled: the heater off this long and the centre no longer sinking."""
    cold_delay_s: float = 2.0
    """A pouch seen first less than this after its heater was first turned on (an actuator
    that just started) is taken to rest for ``average_s`` (a cold pouch answers its heater
    after seconds: the twin after 5–12 s)."""
    noise_floor_mm: float = 0.005
    """σ never below this (a clean capture has σ = 0)."""

    def __post_init__(self) -> None:
        values = (self.fps, self.block_s, self.average_s, self.hold_s, self.quiet_s,
                  self.reference_s, self.window_s, self.k_sigma, self.min_mm, self.prior_min_mm,
                  self.rest_min_mm, self.rest_hold_s, self.low_s, self.cool_s,
                  self.noise_floor_mm)  # fmt: skip
        if not all(v > 0 for v in values) or self.slope_mm_s < 0 or self.prior_k < 0:
            raise ValueError("orientation thresholds must be > 0")

    @property
    def block_frames(self) -> int:
        return min(BLOCK_MAX, max(1, round(self.block_s * self.fps)))

    def vector(self) -> np.ndarray:
        """The parameters as :func:`watch_step` takes them (times in s, counts in blocks)."""
        block = self.block_frames / self.fps
        blocks = lambda s: max(1, round(s / block))  # noqa: E731
        return np.array([
            self.block_frames, min(RING // 4, blocks(self.average_s)), blocks(self.hold_s),
            self.quiet_s, self.reference_s, self.window_s, self.k_sigma, self.min_mm,
            self.slope_mm_s, self.rest_min_mm, blocks(self.rest_hold_s), self.cool_s,
            self.noise_floor_mm, block, min(RING // 2, blocks(2.0)), self.cold_delay_s,
            min(RING // 4, blocks(self.low_s)),
        ], dtype=np.float64)  # fmt: skip


(_P_B, _P_A, _P_HOLD, _P_QUIET, _P_REF, _P_WINDOW, _P_K, _P_MIN, _P_SLOPE, _P_REST_MIN,
 _P_REST_HOLD, _P_COOL, _P_FLOOR, _P_BLOCK_S, _P_BACK, _P_COLD, _P_LOW) = range(17)  # fmt: skip


@nb.njit(cache=True)
def lift(markers: np.ndarray, normal: np.ndarray) -> float:
    """(centre − mean of the corners) · normal, for one (5, 3) frame."""
    s = 0.0
    for j in range(3):
        mean = 0.0
        for k in _C:
            mean += markers[k, j]
        s += (markers[CENTRE, j] - 0.25 * mean) * normal[j]
    return s


def flip(cal: Calibration) -> Calibration:
    """The same calibration with local z the other way (what orientation −1 gives)."""
    rot = cal.rot.copy()
    rot[2] = -rot[2]
    rest = cal.rest_local.copy()
    rest[:, 2] = -rest[:, 2]
    return Calibration(rot, cal.origin.copy(), rest, -cal.rest_height_mm)


def watch_start(st: np.ndarray, normal: np.ndarray, rest_frames: np.ndarray, side: int,
                heater_known: bool, options: OrientationOptions,
                sigma: float | None = None) -> tuple[float, float]:  # fmt: skip
    """Start a pouch's watch from its calibration's rest frames (k, 5, 3), occlusions filled.

    ``side``: the sign if already decided (±1), else 0. ``heater_known``: commands for it
    have been heard; a pouch without any is decided by its first sustained departure
    from rest instead (a weaker witness: it cannot tell a warm pouch cooling from one
    heated by hand). ``sigma``: the noise if known (a calibration file's), else measured on
    the frames. Returns (d_rest, σ per frame) for the rest-height prior.
    """
    frames = np.asarray(rest_frames, dtype=np.float64).reshape(-1, 5, 3)
    d = np.array([lift(f, normal) for f in frames])
    d_rest = float(np.mean(d))
    if sigma is None and len(d) > 2:
        diff = np.diff(d)
        sigma = 1.4826 * float(np.median(np.abs(diff - np.median(diff)))) / math.sqrt(2.0)
    elif sigma is None:
        sigma = _UNKNOWN_NOISE_MM
    sigma = max(sigma, options.noise_floor_mm)
    st[:] = 0.0
    st[_N0 : _N2 + 1] = normal
    st[_D_REST], st[_SIDE] = d_rest, float(side)
    if abs(d_rest) >= max(options.prior_k * sigma, options.prior_min_mm):
        st[_PRIOR] = 1.0 if d_rest > 0 else -1.0  # where the first frames' centre sits
    st[_SIGMA] = _MEDIAN_EFFICIENCY * sigma / math.sqrt(options.block_frames)
    st[_PREV] = st[_EDGE_T] = st[_FIRST_T] = st[_LAST_T] = np.nan
    st[_OFF_S] = np.nan
    if side == 0 and not heater_known:  # the departure from rest decides, as before heaters
        st[_WIN], st[_WBASE] = _DEPARTURE, d_rest
        st[_WSB] = sigma / math.sqrt(max(1, len(d)))
    return d_rest, sigma


@nb.njit(cache=True)
def _ring_mean(ring, st, back, n):
    """Mean of ``n`` block medians ending ``back`` blocks before the newest."""
    head, s = int(st[_HEAD]), 0.0
    for j in range(n):
        s += ring[(head - 1 - back - j) % RING, 0]
    return s / n


@nb.njit(cache=True)
def watch_step(markers: np.ndarray, level: float, phase_s: float, quiet_s: float,
               t_s: float, st: np.ndarray, blk: np.ndarray, ring: np.ndarray,
               p: np.ndarray) -> int:  # fmt: skip
    """One accepted frame of one pouch: returns what it decided (:data:`UP`, :data:`DOWN`,
    :data:`CONTRADICTED`, :data:`REST_LOW`, :data:`REST_OK`, :data:`RECALIBRATE` bits).

    The heater, as :meth:`.HeaterTrack.states` gives it: ``level`` in force (NaN: no command
    known for this pouch), ``phase_s`` since it last turned on (heated) or off (not),
    ``quiet_s`` how long it had been off before this heating (inf: the first command heard
    turned it on, the pouch taken as cold; NaN: not known). ``t_s``: the capture time.
    """
    if level > 0.0 and not st[_PREV] > 0.0:  # the heater is on, and was not (or not known)
        st[_ONSET] = 2.0 if quiet_s >= p[_P_COOL] else 1.0  # 2: after it had cooled
        if quiet_s >= p[_P_QUIET]:
            st[_EDGE], st[_EDGE_T] = 1.0, t_s - phase_s
            st[_WCOLD] = 1.0 if math.isinf(quiet_s) else 0.0  # assumed, not seen
    if not np.isnan(level) and st[_WIN] == _DEPARTURE:
        st[_WIN] = 0.0  # heaters are heard now: heatings decide
    st[_PREV] = level
    st[_OFF_S] = np.inf if np.isnan(level) else 0.0 if level > 0.0 else phase_s
    n = int(st[_NBLK])
    blk[n] = lift(markers, st[_N0 : _N2 + 1])
    st[_BT] += t_s
    st[_NBLK] = n + 1
    if n + 1 < int(p[_P_B]):
        return 0
    return _block(st, blk, ring, p, level)


@nb.njit(cache=True)
def _block(st, blk, ring, p, level):
    """A block is complete: its median joins the ring; windows and the rest watch move on."""
    b, a = int(p[_P_B]), int(p[_P_A])
    vals = np.sort(blk[:b])
    med = 0.5 * (vals[(b - 1) // 2] + vals[b // 2])
    bt = st[_BT] / b
    st[_NBLK], st[_BT] = 0.0, 0.0
    head = int(st[_HEAD])
    ring[head, 0], ring[head, 1] = med, bt
    st[_HEAD] = (head + 1) % RING
    st[_COUNT] = min(RING, st[_COUNT] + 1.0)
    if st[_COUNT] >= 3:  # the block medians' noise, from second differences (a trend cancels)
        d2 = med - 2.0 * ring[(head - 1) % RING, 0] + ring[(head - 2) % RING, 0]
        st[_SIGMA] += 0.02 * (abs(d2) / 1.954 - st[_SIGMA])
    if np.isnan(st[_FIRST_T]):
        st[_FIRST_T] = bt
    st[_LAST_T] = bt
    count = int(st[_COUNT])
    if count < a:
        return 0
    sig_bm = max(st[_SIGMA], p[_P_FLOOR])
    sig_avg = sig_bm / math.sqrt(a)
    m1 = _ring_mean(ring, st, 0, a)
    ev = 0
    onset, st[_ONSET] = st[_ONSET] == 2.0, 0.0
    if st[_EDGE] != 0.0:
        ev |= _open_window(st, ring, p, sig_bm, count)
    if st[_WIN] != 0.0:
        ev |= _window(st, p, m1, sig_avg, bt, level)
    if st[_SIDE] != 0.0:
        ev |= _rest_watch(st, ring, p, level, m1, sig_avg, count, onset)
    return ev


@nb.njit(cache=True)
def _open_window(st, ring, p, sig_bm, count):
    """A heating began at EDGE_T after the heater was off long enough: open its window if
    the pouch rested before it. The reference is the block medians of ``reference_s`` before
    the edge — or, for a pouch first seen within ``cold_delay_s`` of a first heating (an
    actuator just started), its first ``average_s``, a cold pouch answering later."""
    t_edge, block_s, a = st[_EDGE_T], p[_P_BLOCK_S], int(p[_P_A])
    lo, hi = t_edge - p[_P_REF], t_edge
    first = st[_FIRST_T]
    if t_edge - a * block_s < first:
        if first > t_edge + p[_P_COLD]:
            st[_EDGE] = 0.0
            return 0  # first seen well into a heating: nothing known of before it
        lo, hi = first - 0.5 * block_s, first + a * block_s
        if st[_LAST_T] < hi:
            return 0  # wait for the reference to fill
    st[_EDGE] = 0.0
    head = int(st[_HEAD])
    n, sx, sy, sxx, sxy = 0, 0.0, 0.0, 0.0, 0.0
    for j in range(count):
        k = (head - 1 - j) % RING
        t = ring[k, 1]
        if t < lo:
            break
        if t <= hi:
            x = t - t_edge
            n += 1
            sx += x
            sy += ring[k, 0]
            sxx += x * x
            sxy += x * ring[k, 0]
    if n < a:
        return 0
    mx, my = sx / n, sy / n
    stt = sxx - n * mx * mx
    slope = (sxy - n * mx * my) / stt if stt > 0 else 0.0
    worst = 0.0
    for j in range(count):
        k = (head - 1 - j) % RING
        t = ring[k, 1]
        if t < lo:
            break
        if t <= hi:
            worst = max(worst, abs(ring[k, 0] - my - slope * (t - t_edge - mx)))
    sig_slope = sig_bm / math.sqrt(stt) if stt > 0 else math.inf
    if abs(slope) > 4.0 * sig_slope + p[_P_SLOPE] or worst > 5.0 * sig_bm:
        return 0  # moving, or jumping: not rest
    # A trend too small to refuse the reference may still carry it away: only a departure
    # against it can decide (a pouch still sinking from an earlier heating never says DOWN).
    st[_WTREND] = np.sign(slope) if abs(slope) > 3.0 * sig_slope + p[_P_SLOPE] else 0.0
    st[_WIN], st[_WT0], st[_WEND] = _HEATING, t_edge, t_edge + p[_P_WINDOW]
    st[_WBASE], st[_WSB] = my, sig_bm / math.sqrt(n)
    st[_HOLD], st[_HSIDE] = 0.0, 0.0
    return 0


@nb.njit(cache=True)
def _window(st, p, m1, sig_avg, bt, level):
    """A heating (or, without heaters, the rest) is being watched: does the centre leave
    the reference, to one side, for long enough?"""
    if st[_WIN] == _HEATING and bt > st[_WEND]:
        st[_WIN] = 0.0
        return 0
    r = m1 - st[_WBASE]
    thr = max(p[_P_K] * math.sqrt(sig_avg * sig_avg + st[_WSB] * st[_WSB]), p[_P_MIN])
    if st[_WIN] == _CONFIRM:
        return _confirm(st, p, r, thr, bt, level, sig_avg)
    side = 1.0 if r > thr else -1.0 if r < -thr else 0.0
    if side == 0.0 or side != st[_HSIDE]:
        st[_HSIDE], st[_HOLD] = side, 1.0 if side != 0.0 else 0.0
        return 0
    st[_HOLD] += 1.0
    if st[_HOLD] < p[_P_HOLD]:
        return 0
    by = BY_DEPARTURE if st[_WIN] == _DEPARTURE else 0
    st[_WIN] = 0.0
    if by == 0 and side == st[_WTREND]:
        return 0  # the reference's own trend, continued
    if by == 0 and st[_WCOLD] != 0.0 and side == -st[_PRIOR]:
        # Cold only by assumption (the first command heard turned the heater on), and moving
        # towards the corner plane from a centre well off it: a pouch still warm from before
        # does that as it cools. Only one that comes back once the heater is off answered.
        st[_WIN], st[_HSIDE], st[_COFF], st[_CEND] = _CONFIRM, side, np.nan, np.inf
        return 0
    return _decide(st, p, side, by, sig_avg)


@nb.njit(cache=True)
def _confirm(st, p, r, thr, bt, level, sig_avg):
    """The departure of a heating assumed cold: still there when the heater turns off, and a
    quarter of the way back within ``window_s`` after (a paper pause may be 5 s), it decides;
    otherwise this heating decides nothing."""
    side, off = st[_HSIDE], not level > 0.0
    away = side * r
    if np.isnan(st[_COFF]):
        if not off:
            return 0
        if away <= thr:
            st[_WIN] = 0.0  # it had come back while heated: not the heater's doing
            return 0
        st[_COFF], st[_CEND] = away, bt + p[_P_WINDOW]
        return 0
    if not off or bt > st[_CEND]:
        st[_WIN] = 0.0  # heated again, or it never came back
        return 0
    if away > 0.75 * st[_COFF]:
        return 0
    st[_WIN] = 0.0
    return _decide(st, p, side, 0, sig_avg)


@nb.njit(cache=True)
def _decide(st, p, side, by, sig_avg):
    """A witness says ``side``: the first decides, a later one that disagrees undoes it."""
    if st[_SIDE] == 0.0:
        st[_SIDE] = side
        ev = (UP if side > 0 else DOWN) | by
        if by == 0 and side * (st[_WBASE] - st[_D_REST]) < -_rest_threshold(p, sig_avg):
            ev |= REST_AT_BASE  # it rested below its "rest" (started warm): the caller moves it
        return ev
    if side != st[_SIDE]:
        st[_SIDE] = 0.0  # undecided again: the next heating from rest decides
        return CONTRADICTED
    return 0


@nb.njit(cache=True)
def _rest_threshold(p, sig_avg):
    """How far below its rest a 2 s mean must sit to say the rest is wrong."""
    return max(p[_P_K] * sig_avg * 1.4142, p[_P_REST_MIN])


@nb.njit(cache=True)
def _rest_watch(st, ring, p, level, m1, sig_avg, count, onset):
    """The sign is known: is the pouch below its rest (it started warm), and has it cooled?"""
    h = st[_SIDE] * (m1 - st[_D_REST])
    thr = _rest_threshold(p, sig_avg)
    off = not level > 0.0
    if st[_REST_PENDING] == 0.0:  # heated or not, a pouch never sits below its rest
        n = int(p[_P_LOW])
        short = st[_SIDE] * (_ring_mean(ring, st, 0, n) - st[_D_REST])
        low = short < -_rest_threshold(p, sig_avg * math.sqrt(int(p[_P_A]) / n))
        st[_LOW] = st[_LOW] + 1.0 if low else 0.0
        if st[_LOW] >= p[_P_REST_HOLD]:
            st[_REST_PENDING], st[_LOW] = 1.0, 0.0
            return REST_LOW
        return 0
    a, back = int(p[_P_A]), int(p[_P_BACK])
    if count < a + back:
        return 0
    still = abs(m1 - _ring_mean(ring, st, back, a)) < 0.5 * thr
    if not (onset or (off and st[_OFF_S] >= p[_P_COOL] and still)):
        return 0
    if h < -0.5 * thr:
        return RECALIBRATE  # the caller sets the new rest (rest_moved) and clears the flag
    st[_REST_PENDING] = 0.0
    return REST_OK


def rest_moved(st: np.ndarray, d_rest: float) -> None:
    """The pouch was calibrated again at rest (``d_rest``: its lift there)."""
    st[_D_REST], st[_REST_PENDING], st[_LOW] = d_rest, 0.0, 0.0


def side(st: np.ndarray) -> int:
    """The sign the watch has decided (±1), or 0."""
    return int(st[_SIDE])


def set_side(st: np.ndarray, s: int) -> None:
    """Tell the watch a sign decided elsewhere (the config, the calibration file)."""
    st[_SIDE] = float(s)
    if s and st[_WIN] == _DEPARTURE:
        st[_WIN] = 0.0


def noise_mm(st: np.ndarray, options: OrientationOptions) -> float:
    """The watch's estimate of the per-frame noise of the centre's lift."""
    return float(st[_SIGMA]) * math.sqrt(options.block_frames) / _MEDIAN_EFFICIENCY


def d_rest(st: np.ndarray) -> float:
    return float(st[_D_REST])


def base(st: np.ndarray) -> float:
    """The lift of the rest before the heating last watched (its reference)."""
    return float(st[_WBASE])
