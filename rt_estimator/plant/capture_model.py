"""The twin's motion-capture model: what an OptiTrack-like system does to true markers.

Per frame, in this order: occasional label swaps of two corners, Gaussian noise on
every axis, occlusions (NaN in arrays, ``null`` in a MarkerFrame), timestamp jitter.
Randomness is a small counter-based generator (SplitMix64) whose state is one array
element, so parallel kernels are deterministic under a seed and the live twin and the
offline fast path share one implementation.
"""

from __future__ import annotations

import math

import msgspec
import numba as nb
import numpy as np

from ..bus.messages import CORNERS, MarkerFrame

__all__ = [
    "CLEAN",
    "CaptureParams",
    "marker_frame",
    "new_rng",
]

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_TO_UNIT = 1.0 / 9007199254740992.0  # 2**-53
_CORNER_ARR = np.array(CORNERS, dtype=np.int64)

# Capture-state layout: remaining occluded frames of markers 0-4, then the swap.
_SWAP_LEFT, _SWAP_A, _SWAP_B = 5, 6, 7
STATE_SIZE = 8


class CaptureParams(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """How imperfect the capture is. Rates are events per second; durations in frames."""

    rate_hz: float = 120.0
    noise_mm: float = 0.2
    jitter_ms: float = 0.25
    occlusion_rate_hz: float = 0.02
    """Per marker: one occlusion every 50 s on average."""
    occlusion_frames: tuple[int, int] = (2, 12)
    swap_rate_hz: float = 0.005
    """Per pouch: one label swap every 200 s on average."""
    swap_frames: tuple[int, int] = (3, 30)

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise ValueError(f"capture rate must be > 0 Hz, got {self.rate_hz}")
        for name in ("noise_mm", "jitter_ms", "occlusion_rate_hz", "swap_rate_hz"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("occlusion_frames", "swap_frames"):
            lo, hi = getattr(self, name)
            if not 1 <= lo <= hi:
                raise ValueError(f"{name} must be (min, max) with 1 <= min <= max, got {lo, hi}")

    def vector(self) -> np.ndarray:
        """The parameters as the kernels take them (per-frame probabilities, ns)."""
        return np.array(
            [
                self.noise_mm,
                self.jitter_ms * 1e6,
                0.25e9 / self.rate_hz,
                self.occlusion_rate_hz / self.rate_hz,
                *self.occlusion_frames,
                self.swap_rate_hz / self.rate_hz,
                *self.swap_frames,
            ],
            dtype=np.float64,
        )


CLEAN = CaptureParams(noise_mm=0.0, jitter_ms=0.0, occlusion_rate_hz=0.0, swap_rate_hz=0.0)
"""A perfect capture: the frames are the true markers, on the nominal clock."""


def new_rng(seed: int, *keys: int) -> np.ndarray:
    """A generator state for the kernels, derived from ``seed`` and integer ``keys``."""
    return np.random.SeedSequence([seed, *keys]).generate_state(1, np.uint64)


@nb.njit(cache=True)
def _next_u64(rng: np.ndarray) -> np.uint64:
    rng[0] += _GOLDEN
    z = rng[0]
    z = (z ^ (z >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    return z ^ (z >> _S31)


@nb.njit(cache=True)
def uniform(rng: np.ndarray) -> float:
    """A float in [0, 1)."""
    return float(_next_u64(rng) >> _S11) * _TO_UNIT


@nb.njit(cache=True)
def normal(rng: np.ndarray) -> float:
    """A standard normal sample (Box-Muller)."""
    u1 = 1.0 - uniform(rng)  # (0, 1]: the log is finite
    u2 = uniform(rng)
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


@nb.njit(cache=True)
def _duration(rng: np.ndarray, lo: float, hi: float) -> int:
    return int(lo) + int(uniform(rng) * (int(hi) - int(lo) + 1))


@nb.njit(cache=True)
def capture(
    true: np.ndarray, c: np.ndarray, state: np.ndarray, rng: np.ndarray, out: np.ndarray
) -> int:
    """One frame: ``true`` (5, 3) → ``out`` (5, 3, NaN = occluded); returns the jitter in ns."""
    noise, jitter, max_jitter, p_occ, occ_lo, occ_hi, p_swap, swap_lo, swap_hi = (
        c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8],
    )  # fmt: skip
    out[:, :] = true
    if state[_SWAP_LEFT] == 0 and p_swap > 0.0 and uniform(rng) < p_swap:
        a = int(uniform(rng) * 4)
        b = (a + 1 + int(uniform(rng) * 3)) % 4
        state[_SWAP_A], state[_SWAP_B] = _CORNER_ARR[a], _CORNER_ARR[b]
        state[_SWAP_LEFT] = _duration(rng, swap_lo, swap_hi)
    if state[_SWAP_LEFT] > 0:
        a, b = state[_SWAP_A], state[_SWAP_B]
        for j in range(3):
            out[a, j], out[b, j] = true[b, j], true[a, j]
        state[_SWAP_LEFT] -= 1
    if noise > 0.0:
        for i in range(5):
            for j in range(3):
                out[i, j] += noise * normal(rng)
    for i in range(5):
        if state[i] == 0 and p_occ > 0.0 and uniform(rng) < p_occ:
            state[i] = _duration(rng, occ_lo, occ_hi)
        if state[i] > 0:
            out[i, :] = np.nan
            state[i] -= 1
    if jitter > 0.0:
        return round(min(max_jitter, max(-max_jitter, jitter * normal(rng))))
    return 0


def marker_frame(pouch: str, seq: int, t_ns: int, markers: np.ndarray) -> MarkerFrame:
    """A :class:`MarkerFrame` from a (5, 3) array whose NaN rows are occluded markers."""
    rows = markers.tolist()
    return MarkerFrame(
        pouch=pouch,
        seq=seq,
        t_ns=t_ns,
        markers=[None if math.isnan(r[0]) else tuple(r) for r in rows],
    )
