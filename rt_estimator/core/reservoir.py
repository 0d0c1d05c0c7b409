"""The reservoir: PhysRes (Caremel, Kawahara, Nakajima 2024) and its variants, one frame at a time.

One step of the published hysteretic reservoir, for input u(t) and state x::

    z    = u(t) · W_in + x(t − τ)                 (+ sin φ in "sinewave" mode)
    z    = 2 (z − min z) / (max z − min z) − 1    ("minmax" mode only)
    x(t) = [0]*λ ++ sigmoid(α z)[0 : N − λ]

plus a leaky ESN (the baseline) and leaky-physres (PhysRes with a leak), all behind one
step kernel. The streaming step, the batch ``run`` and the parallel ``run_many`` call
the same inner kernel, so they give bit-for-bit the same states. Why the variants and
the vectorising sigmoid: ``docs/model.md``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Literal, NamedTuple

import msgspec
import numba as nb
import numpy as np

from .simd import (
    LANES,
    fma,
    gather,
    hmax,
    hmin,
    lane,
    load,
    load_as,
    select_lt,
    shift_exponent,
    splat,
    store,
    vmax,
    vmin,
)

__all__ = [
    "DTYPES",
    "Reservoir",
    "ReservoirSpec",
    "States",
    "advance",
    "copy_into",
    "input_weights",
    "leak_for",
    "step_lanes",
]


class ReservoirSpec(msgspec.Struct, kw_only=True, frozen=True):
    """Hyper-parameters of a reservoir (defaults: paper Table II, reference W_in range).

    Stored (:meth:`to_dict`) without the fields left at their defaults, so adding a
    field with a default leaves existing files, and model ids, as they were: the
    defaults are part of the file format, never change one.
    """

    variant: Literal["physres", "esn", "leaky-physres"] = "physres"
    n_units: int = 1000
    alpha: float = 1.0
    lam: int = 1
    """Latency λ: the state is shifted by λ units, zeros in front (0 = no shift)."""
    tau: int = 1
    """State delay τ: x(t) depends on x(t − τ)."""
    x0: float = 0.0
    normalization: Literal["minmax", "sinewave"] = "minmax"
    seed: int = 0
    """Seed of W_in (:func:`input_weights`) and of the ESN's W and b."""
    # --- "esn" and "leaky-physres"
    leak: float = 0.02
    """Leak rate a ∈ (0, 1]: the fraction of the state renewed per step."""
    # --- "esn" only
    spectral_radius: float = 0.9
    input_scaling: float = 0.1
    """W_in ~ Uniform(−s, s)."""
    degree: int = 10
    """Recurrent inputs per unit (sparse W)."""
    bias: float = 0.2
    """b ~ Uniform(−bias, bias)."""

    def to_dict(self) -> dict[str, object]:
        """The fields that differ from their defaults, by value (the stored form)."""
        return {f: getattr(self, f) for f in self.__struct_fields__
                if getattr(self, f) != getattr(_DEFAULT_SPEC, f)}  # fmt: skip

    def __post_init__(self) -> None:
        if self.n_units < 1:
            raise ValueError(f"n_units must be ≥ 1, got {self.n_units}")
        if not 0 <= self.lam < self.n_units:
            raise ValueError(f"lam must be in [0, n_units), got {self.lam}")
        if self.tau < 1:
            raise ValueError(f"tau must be ≥ 1, got {self.tau}")
        if not (np.isfinite(self.alpha) and np.isfinite(self.x0)):
            raise ValueError("alpha and x0 must be finite")
        if not 0 < self.leak <= 1:
            raise ValueError(f"leak must be in (0, 1], got {self.leak}")
        if not 1 <= self.degree <= self.n_units:
            raise ValueError(f"degree must be in [1, n_units], got {self.degree}")
        if not (0 <= self.spectral_radius < np.inf and 0 < self.input_scaling < np.inf
                and 0 <= self.bias < np.inf):  # fmt: skip
            raise ValueError("spectral_radius and bias must be ≥ 0, input_scaling > 0, finite")


_DEFAULT_SPEC = ReservoirSpec()


def leak_for(memory_s: float, fps: float) -> float:
    """The leak rate whose low-pass memory is ``memory_s`` seconds at ``fps`` frames per second.

    A leak a keeps exp(−1) of a unit's state after 1 / −ln(1 − a) frames, so a memory
    chosen in seconds gives the same dynamics at any capture rate: the spec's default
    leak 0.02 is 0.41 s at 120 Hz, but 4.1 s at 12 Hz (1 − exp(−1 / (memory · fps))).
    """
    if not (memory_s > 0 and fps > 0 and np.isfinite(memory_s * fps)):
        raise ValueError(f"memory and frame rate must be finite and > 0, got {memory_s}, {fps}")
    return float(-np.expm1(-1.0 / (memory_s * fps)))


def input_weights(spec: ReservoirSpec, n_inputs: int) -> np.ndarray:
    """W_in of shape (D, N), seeded by ``spec.seed``: Uniform(0, 0.5) as in the reference
    for PhysRes, the variant's own range otherwise.

    The draws are rounded to float32 (and returned as float64): the step then
    streams W_in at half the bytes with exactly the same values.
    """
    rng = np.random.default_rng(spec.seed)
    lo, hi = _VARIANTS[spec.variant].input_range(spec)
    w = rng.uniform(lo, hi, size=(n_inputs, spec.n_units))
    return w.astype(np.float32).astype(np.float64)


class States(NamedTuple):
    """Per-slot reservoir state: ``ring[slot, t % τ]`` holds x(t − τ) before step t."""

    ring: np.ndarray  # (capacity, τ, N), float64 or float32
    t: np.ndarray  # (capacity,) int64: steps taken since reset


# --- kernels -------------------------------------------------------------------------------
#
# Two layouts run the same arithmetic. One slot, its units in vectors (``advance``, ``run``,
# ``run_many``): the batch paths. A tile of LANES slots, one lane each (``step_lanes``): the
# streaming path, where the sparse ESN's gather becomes one vector load per weight. Every
# unit of every pouch gets the same chain of operations in either (explicit fused
# multiply-adds in the same order, no fast-math), so the states agree bit for bit.

_PHYSRES, _ESN, _LEAKY_PHYSRES = 0, 1, 2
_SINE = 1.0


def _exp_constants(dtype: type, degree: int, limit: float, width: int, bias: int) -> np.ndarray:
    """[log2 e, 1.5·2^width, ln 2 (high, low), 2^width + bias, limit, 1/k! for k = degree … 0],
    rounded to ``dtype`` and held as float64 (one array type for both)."""
    if dtype == np.float32:
        hi = float(np.float32(np.log(2.0)))
        lo = np.log(2.0) - hi  # rounded to float32 below: ln 2 to 48 bits
    else:  # fdlibm's: hi has 32 bits (k · hi is exact), lo the next 53
        hi, lo = 6.93147180369123816490e-01, 1.90821492927058770002e-10
    taylor = [1.0 / math.factorial(k) for k in range(degree, -1, -1)]
    head = [1.0 / np.log(2.0), 1.5 * 2.0**width, hi, lo, 2.0**width + bias, limit]
    return np.array(head + taylor, dtype=dtype).astype(np.float64)


_EXP32 = _exp_constants(np.float32, 7, 87.0, 23, 127)
"""exp in float32: |r| ≤ ln 2 / 2 and 0.35⁸/8! < 2⁻²⁴; |x| ≤ 87 keeps 2^k normal."""
_EXP64 = _exp_constants(np.float64, 13, 708.0, 52, 1023)
"""… in float64: 0.35¹⁴/14! < 2⁻⁵³."""


@nb.njit(cache=True, error_model="numpy")
def _exp_of(a):
    """The constants of :func:`_exp` for the arithmetic of ``a`` (an array)."""
    return _EXP32 if a.itemsize == 4 else _EXP64


@nb.njit(inline="always", error_model="numpy")
def _exp(x, e):
    """exp(x) in x's type (a vector or a scalar), from the constants ``e`` of its dtype.

    x clamped to ±limit (the sigmoid and tanh of anything beyond are their limits in every
    bit); k = round(x / ln 2) by the 1.5·2^width trick; r = x − k ln 2 in two parts;
    exp(r) by its Taylor polynomial; 2^k built in the exponent bits. Plain arithmetic and
    a shift, the same op count for every x: it vectorises and does not wait on data.
    """
    x = vmin(vmax(x, splat(-e[5], x)), splat(e[5], x))
    shifter = splat(e[1], x)
    k = fma(x, splat(e[0], x), shifter) - shifter
    r = fma(k, splat(-e[2], x), x)
    r = fma(k, splat(-e[3], x), r)
    p = splat(e[6], x)
    for q in range(7, e.shape[0]):
        p = fma(p, r, splat(e[q], x))
    return p * shift_exponent(k + splat(e[4], x))


@nb.njit(inline="always", error_model="numpy")
def _leaky_tanh(z, x, e, leak):
    """x + a (tanh(z) − x), tanh(z) = 2 / (1 + exp(−2z)) − 1."""
    one = splat(1.0, z)
    t = splat(2.0, z) / (one + _exp(z * splat(-2.0, z), e)) - one
    return fma(leak, t - x, x)


@nb.njit(inline="always", error_model="numpy")
def _sigmoid(z, lo, gain, offset, alpha, e):
    """sigmoid(α v) for v = (z − lo)·gain + offset; ``alpha`` holds −α."""
    one = splat(1.0, z)
    return one / (one + _exp(fma(z - lo, gain, offset) * alpha, e))


@nb.njit(cache=True, error_model="numpy")
def _normalization(lo, hi, params):
    """(lo, gain, offset) of PhysRes's operand z: v = (z − lo)·gain + offset."""
    if params[2] == _SINE:  # no min-max: v = z itself
        return 0.0, 1.0, 0.0
    span = float(hi) - float(lo)
    # A constant operand (span 0, where the reference gives NaN) maps to the midpoint 0.
    if span > 0.0:
        return float(lo), 2.0 / span, -1.0
    return float(lo), 0.0, 0.0


@nb.njit(cache=True, error_model="numpy")
def _min_max(z):
    """(min z, max z) of a contiguous array without NaN, exactly."""
    n = z.shape[0]
    main = n - n % LANES
    if main:
        lo = hi = load(z, 0)
        for j in range(LANES, main, LANES):
            v = load(z, j)
            lo, hi = vmin(lo, v), vmax(hi, v)
        a, b = hmin(lo), hmax(hi)
    else:
        a = b = z[0]
    for j in range(main, n):
        a, b = min(a, z[j]), max(b, z[j])
    return a, b


@nb.njit(cache=True, error_model="numpy")
def copy_into(src, dst):
    """dst ← src as a plain loop (it vectorises; Numba's slice assignment does not)."""
    for j in range(src.shape[0]):
        dst[j] = src[j]


# --- one slot: units in vectors


@nb.njit(cache=True, error_model="numpy")
def _esn_step(w_in, aux, params, u, x, z):
    """x ← x + a (tanh(b + W x + u · W_in) − x), in place; z is scratch (N,)."""
    b, w, src, e = aux[0], aux[1], aux[2], _exp_of(z)
    n, k, dim = z.shape[0], w.shape[0], w_in.shape[0]
    main = n - n % LANES
    for i in range(0, main, LANES):
        acc = load(b, i)
        for c in range(k):
            acc = fma(load(w, c * n + i), gather(x, src, c * n + i), acc)
        for d in range(dim):
            acc = fma(load_as(w_in, d * n + i, acc), splat(u[d], acc), acc)
        store(z, i, acc)
    for i in range(main, n):
        acc = b[i]
        for c in range(k):
            acc = fma(w[c, i], x[src[c, i]], acc)
        for d in range(dim):
            acc = fma(splat(w_in[d, i], acc), u[d], acc)
        z[i] = acc
    leak = splat(params[3], z)
    for i in range(0, main, LANES):
        store(x, i, _leaky_tanh(load(z, i), load(x, i), e, leak))
    for i in range(main, n):
        x[i] = _leaky_tanh(z[i], x[i], e, splat(params[3], z[i]))


@nb.njit(cache=True, error_model="numpy")
def _physres_step(kind, w_in, aux, params, u, x, z):
    """PhysRes (x ← [0]*λ ++ sigmoid(α v)[: N − λ]) or, for leaky-physres, x blended towards
    it by the leak a (units below λ only decay); in place, z scratch (N,)."""
    sine, e = aux[3], _exp_of(z)
    n, dim, lam = z.shape[0], w_in.shape[0], int(params[1])
    main = n - n % LANES
    for j in range(0, main, LANES):
        acc = load(x, j)
        for d in range(dim):
            acc = fma(load_as(w_in, d * n + j, acc), splat(u[d], acc), acc)
        if sine.shape[0]:
            acc = acc + load(sine, j)
        store(z, j, acc)
    for j in range(main, n):
        acc = x[j]
        for d in range(dim):
            acc = fma(splat(w_in[d, j], acc), u[d], acc)
        if sine.shape[0]:
            acc = acc + sine[j]
        z[j] = acc
    lo, gain, offset = _normalization(*_min_max(z), params)
    lo_v, gain_v, offset_v = splat(lo, z), splat(gain, z), splat(offset, z)
    alpha, leaky, leak = splat(-params[0], z), kind == _LEAKY_PHYSRES, splat(params[3], z)
    shifted = n - lam
    main = shifted - shifted % LANES
    for j in range(0, main, LANES):
        s = _sigmoid(load(z, j), lo_v, gain_v, offset_v, alpha, e)
        if leaky:
            old = load(x, j + lam)
            s = fma(leak, s - old, old)
        store(x, j + lam, s)
    for j in range(main, shifted):
        one = z[j]
        s = _sigmoid(one, splat(lo, one), splat(gain, one), splat(offset, one),
                     splat(-params[0], one), e)  # fmt: skip
        if leaky:
            s = fma(splat(params[3], one), s - x[j + lam], x[j + lam])
        x[j + lam] = s
    for j in range(lam):
        x[j] = x[j] - splat(params[3], x[j]) * x[j] if leaky else 0.0


@nb.njit(cache=True, error_model="numpy")
def _step(kind, w_in, aux, params, u, x, z):
    """One step of the variant ``kind`` on x = x(t − τ), in place. New variants go here."""
    if kind == _ESN:
        _esn_step(w_in, aux, params, u, x, z)
    else:
        _physres_step(kind, w_in, aux, params, u, x, z)


@nb.njit(cache=True, error_model="numpy")
def advance(kind, w_in, aux, params, u, ring, t, slot, z):
    """Step ``slot`` once (u (D,) and z scratch (N,) in the ring's dtype); return the ring row
    that now holds x(t)."""
    tau = ring.shape[1]
    r = t[slot] % tau
    if t[slot] >= tau:
        _step(kind, w_in, aux, params, u, ring[slot, r], z)
    t[slot] += 1
    return r


@nb.njit(cache=True, error_model="numpy", nogil=True)
def _run(kind, w_in, aux, params, ring, t, slot, u, out):
    n = ring.shape[2]
    z, v = np.empty(n, ring.dtype), np.empty(u.shape[1], ring.dtype)
    for i in range(u.shape[0]):
        for d in range(v.shape[0]):
            v[d] = u[i, d]
        r = advance(kind, w_in, aux, params, v, ring, t, slot, z)
        copy_into(ring[slot, r], out[i, :n])


@nb.njit(cache=True, error_model="numpy", nogil=True, parallel=True)
def _run_many(kind, w_in, aux, params, ring, t, u, offsets, out):
    n = ring.shape[2]
    for s in nb.prange(offsets.shape[0] - 1):
        z, v = np.empty(n, ring.dtype), np.empty(u.shape[1], ring.dtype)
        for i in range(offsets[s], offsets[s + 1]):
            for d in range(v.shape[0]):
                v[d] = u[i, d]
            r = advance(kind, w_in, aux, params, v, ring, t, s, z)
            copy_into(ring[s, r], out[i, :n])


# --- a tile of LANES slots: x (N, LANES), one pouch per lane

_GROUP = 4
"""Units whose chains of multiply-adds run side by side: enough to hide the FMA latency."""


@nb.njit(cache=True, error_model="numpy")
def _esn_lanes(w_in, aux, params, u, x, z, act, work):
    """:func:`_esn_step` for every lane of x (N, LANES) whose ``act`` is 1 (the others keep
    their state); u (D, LANES), z scratch like x, work scratch (3, LANES)."""
    b, w, src, e = aux[0], aux[1], aux[2], _exp_of(z)
    n, k, dim, L = z.shape[0], w.shape[0], w_in.shape[0], LANES
    main = n - n % _GROUP
    for i in range(0, main, _GROUP):
        a0, a1, a2, a3 = splat(b[i], z), splat(b[i + 1], z), splat(b[i + 2], z), splat(b[i + 3], z)
        for c in range(k):
            a0 = fma(splat(w[c, i], z), load(x, src[c, i] * L), a0)
            a1 = fma(splat(w[c, i + 1], z), load(x, src[c, i + 1] * L), a1)
            a2 = fma(splat(w[c, i + 2], z), load(x, src[c, i + 2] * L), a2)
            a3 = fma(splat(w[c, i + 3], z), load(x, src[c, i + 3] * L), a3)
        for d in range(dim):
            ud = load(u, d * L)
            a0 = fma(splat(w_in[d, i], z), ud, a0)
            a1 = fma(splat(w_in[d, i + 1], z), ud, a1)
            a2 = fma(splat(w_in[d, i + 2], z), ud, a2)
            a3 = fma(splat(w_in[d, i + 3], z), ud, a3)
        store(z, i * L, a0)
        store(z, (i + 1) * L, a1)
        store(z, (i + 2) * L, a2)
        store(z, (i + 3) * L, a3)
    for i in range(main, n):
        acc = splat(b[i], z)
        for c in range(k):
            acc = fma(splat(w[c, i], z), load(x, src[c, i] * L), acc)
        for d in range(dim):
            acc = fma(splat(w_in[d, i], z), load(u, d * L), acc)
        store(z, i * L, acc)
    active, leak, zero = load(act, 0), splat(params[3], z), splat(0.0, z)
    for i in range(n):
        old = load(x, i * L)
        new = _leaky_tanh(load(z, i * L), old, e, leak)
        store(x, i * L, select_lt(zero, active, new, old))


@nb.njit(cache=True, error_model="numpy")
def _physres_lanes(kind, w_in, aux, params, u, x, z, act, work):
    """:func:`_physres_step` for every active lane of x (N, LANES) (see :func:`_esn_lanes`);
    work scratch (3, LANES)."""
    sine, e = aux[3], _exp_of(z)
    n, dim, lam, L = z.shape[0], w_in.shape[0], int(params[1]), LANES
    main = n - n % _GROUP
    for j in range(0, main, _GROUP):
        a0, a1 = load(x, j * L), load(x, (j + 1) * L)
        a2, a3 = load(x, (j + 2) * L), load(x, (j + 3) * L)
        for d in range(dim):
            ud = load(u, d * L)
            a0 = fma(splat(w_in[d, j], z), ud, a0)
            a1 = fma(splat(w_in[d, j + 1], z), ud, a1)
            a2 = fma(splat(w_in[d, j + 2], z), ud, a2)
            a3 = fma(splat(w_in[d, j + 3], z), ud, a3)
        if sine.shape[0]:
            a0, a1 = a0 + splat(sine[j], z), a1 + splat(sine[j + 1], z)
            a2, a3 = a2 + splat(sine[j + 2], z), a3 + splat(sine[j + 3], z)
        store(z, j * L, a0)
        store(z, (j + 1) * L, a1)
        store(z, (j + 2) * L, a2)
        store(z, (j + 3) * L, a3)
    for j in range(main, n):
        acc = load(x, j * L)
        for d in range(dim):
            acc = fma(splat(w_in[d, j], z), load(u, d * L), acc)
        if sine.shape[0]:
            acc = acc + splat(sine[j], z)
        store(z, j * L, acc)
    lo, hi = _lane_min_max(z)
    for j in range(L):
        work[0, j], work[1, j], work[2, j] = _normalization(lane(lo, j), lane(hi, j), params)
    lo_v, gain_v, offset_v = load(work, 0), load(work, L), load(work, 2 * L)
    alpha, active, zero = splat(-params[0], z), load(act, 0), splat(0.0, z)
    leaky, leak = kind == _LEAKY_PHYSRES, splat(params[3], z)
    for j in range(n - lam):
        old = load(x, (j + lam) * L)
        s = _sigmoid(load(z, j * L), lo_v, gain_v, offset_v, alpha, e)
        if leaky:
            s = fma(leak, s - old, old)
        store(x, (j + lam) * L, select_lt(zero, active, s, old))
    for j in range(lam):
        old = load(x, j * L)
        store(x, j * L, select_lt(zero, active, old - leak * old if leaky else zero, old))


@nb.njit(cache=True, error_model="numpy")
def _lane_min_max(z):
    """Per lane, (min, max) over the units of z (N, LANES)."""
    lo = hi = load(z, 0)
    for i in range(1, z.shape[0]):
        v = load(z, i * LANES)
        lo, hi = vmin(lo, v), vmax(hi, v)
    return lo, hi


@nb.njit(cache=True, error_model="numpy")
def step_lanes(kind, w_in, aux, params, u, x, z, act, work):
    """One step of every lane of a tile whose ``act`` is 1, in place: x (N, LANES) holds
    x(t − τ), u (D, LANES) the inputs, both in the arithmetic's dtype; z (N, LANES) and
    work (3, LANES) are scratch. Each lane gets :func:`advance`'s arithmetic exactly."""
    if kind == _ESN:
        _esn_lanes(w_in, aux, params, u, x, z, act, work)
    else:
        _physres_lanes(kind, w_in, aux, params, u, x, z, act, work)


# --- variants: how a spec becomes kernel arguments ------------------------------------------


class _Variant(NamedTuple):
    kind: int
    aux: Callable[[ReservoirSpec], np.ndarray]
    input_range: Callable[[ReservoirSpec], tuple[float, float]]


def _params(spec: ReservoirSpec) -> np.ndarray:
    """(α, λ, mode, a): what a variant does not use is there all the same (one kernel type)."""
    mode = _SINE if spec.normalization == "sinewave" else 0.0
    return np.array([spec.alpha, spec.lam, mode, spec.leak])


def _physres_aux(spec: ReservoirSpec) -> np.ndarray:
    if spec.normalization == "sinewave":
        return np.sin(np.linspace(0.0, 2.0 * np.pi, spec.n_units))[None, :]
    return np.zeros((0, spec.n_units))


def _esn_aux(spec: ReservoirSpec) -> np.ndarray:
    """Rows: b (1), W's weights into each unit (k), their source units (k, as int64 bits)."""
    n, k = spec.n_units, spec.degree
    rng = np.random.default_rng([spec.seed, 1])  # another stream than W_in's
    bias = rng.uniform(-spec.bias, spec.bias, n)
    src = np.stack([rng.choice(n, k, replace=False) for _ in range(n)], axis=1)
    # Uniform(−1, 1) has variance 1/3: ρ ≈ √(k/3) · gain by the circular law.
    w = rng.uniform(-1.0, 1.0, (k, n)) * (spec.spectral_radius * np.sqrt(3.0 / k))
    return np.vstack([bias[None], w, src.astype(np.int64).view(np.float64)])


_VARIANTS = {
    "physres": _Variant(_PHYSRES, _physres_aux, lambda spec: (0.0, 0.5)),
    "esn": _Variant(_ESN, _esn_aux, lambda spec: (-spec.input_scaling, spec.input_scaling)),
    "leaky-physres": _Variant(_LEAKY_PHYSRES, _physres_aux, lambda spec: (0.0, 0.5)),
}


def _kernel_aux(kind: int, aux: np.ndarray, n: int, dtype: type) -> tuple:
    """The packed rows as the kernels take them, in ``dtype``: (b, W's weights, their
    sources, the sine), each variant's unused ones empty (so every variant has one type)."""
    empty = np.zeros(0, dtype)
    if kind == _ESN:
        k = (len(aux) - 1) // 2
        src = np.ascontiguousarray(aux[1 + k :]).view(np.int64)
        return (np.ascontiguousarray(aux[0], dtype), np.ascontiguousarray(aux[1 : 1 + k], dtype),
                src, empty)  # fmt: skip
    sine = np.ascontiguousarray(aux[0], dtype) if len(aux) else empty
    return empty, np.zeros((0, n), dtype), np.zeros((0, n), np.int64), sine


DTYPES = (np.float32, np.float64)
"""The arithmetic a reservoir's state can run in."""


class Reservoir:
    """A reservoir with fixed weights: reservoirpy-like ``step`` / ``run`` / ``run_many``.

    ``step`` advances one slot of a :class:`States` by one input; ``run`` feeds a
    whole sequence through one slot; ``run_many`` runs independent sequences from
    x0 in parallel. All three call the same kernel, in the dtype of the states
    (float64 unless :meth:`new_states` is asked for float32).
    """

    def __init__(self, spec: ReservoirSpec, w_in: np.ndarray) -> None:
        w_in = np.ascontiguousarray(w_in, dtype=np.float64)
        if w_in.ndim != 2 or w_in.shape[1] != spec.n_units:
            raise ValueError(f"W_in must be (D, {spec.n_units}), got {w_in.shape}")
        if not np.all(np.isfinite(w_in)):
            raise ValueError("W_in has non-finite values")
        narrow = w_in.astype(np.float32)
        variant = _VARIANTS[spec.variant]
        self.spec = spec
        self.w_in = w_in
        # The kernels read the narrowest copy that holds W_in exactly (same values, half the bytes).
        self.w_kernel = narrow if np.array_equal(narrow, w_in) else w_in
        self.kind = variant.kind
        self.params = _params(spec)
        self.aux = variant.aux(spec)
        self._args = {np.dtype(d): self._kernel_args(d) for d in DTYPES}

    def _kernel_args(self, dtype: type) -> tuple:
        w_in = self.w_kernel if dtype == np.float64 else self.w_kernel.astype(dtype)
        return self.kind, w_in, _kernel_aux(self.kind, self.aux, self.n_units, dtype), self.params

    @property
    def n_inputs(self) -> int:
        return self.w_in.shape[0]

    @property
    def n_units(self) -> int:
        return self.spec.n_units

    @property
    def kernel_args(self) -> tuple:
        """The variant's weights as the float64 kernels take them: (kind, W_in, aux, params)."""
        return self._args[np.dtype(np.float64)]

    def kernel_args_for(self, dtype: type) -> tuple:
        """:attr:`kernel_args` for arithmetic in ``dtype`` (float32: the weights rounded to it)."""
        return self._args[np.dtype(dtype)]

    def new_states(self, capacity: int = 1, dtype: type = np.float64) -> States:
        """States for ``capacity`` slots, all at x0, held and stepped in ``dtype``."""
        shape = (capacity, self.spec.tau, self.spec.n_units)
        return States(np.full(shape, self.spec.x0, dtype=dtype), np.zeros(capacity, dtype=np.int64))

    def reset(self, states: States, slot: int) -> None:
        """Put one slot back to x0 at t = 0."""
        states.ring[slot] = self.spec.x0
        states.t[slot] = 0

    def step(self, states: States, slot: int, u: np.ndarray) -> np.ndarray:
        """Advance ``slot`` by one input u (D,); return x(t), a view valid until its next step."""
        self._check(states, slot)
        dtype = states.ring.dtype
        u = self._inputs(u, 1).astype(dtype)
        r = advance(*self.kernel_args_for(dtype), u, states.ring, states.t, slot,
                    np.empty(self.n_units, dtype))  # fmt: skip
        return states.ring[slot, r]

    def run(
        self,
        u: np.ndarray,
        states: States | None = None,
        slot: int = 0,
        out: np.ndarray | None = None,
    ) -> np.ndarray:
        """States (T, N) for inputs (T, D), continuing ``slot`` of ``states`` (fresh if None).

        ``out`` may be wider than N (a C-contiguous (T, F ≥ N) feature buffer of the
        states' dtype): the states fill its first N columns and the rest is left alone.
        """
        u = self._inputs(u, 2)
        if states is None:
            states = self.new_states(1)
        self._check(states, slot)
        out = self._out(out, u.shape[0], states.ring.dtype)
        _run(*self.kernel_args_for(states.ring.dtype), states.ring, states.t, slot, u, out)
        return out

    def run_many(self, seqs: Sequence[np.ndarray], dtype: type = np.float64) -> list[np.ndarray]:
        """States of several independent sequences, each from x0, in parallel."""
        us = [self._inputs(u, 2) for u in seqs]
        if not us:
            return []
        offsets = np.cumsum([0] + [len(u) for u in us]).astype(np.int64)
        out = np.empty((offsets[-1], self.n_units), dtype)
        states = self.new_states(len(us), dtype)
        _run_many(*self.kernel_args_for(dtype), states.ring, states.t, np.concatenate(us),
                  offsets, out)  # fmt: skip
        return np.split(out, offsets[1:-1])

    def _inputs(self, u: np.ndarray, ndim: int) -> np.ndarray:
        u = np.ascontiguousarray(u, dtype=np.float64)
        if u.ndim != ndim or u.shape[-1] != self.n_inputs:
            want = "(D,)" if ndim == 1 else "(T, D)"
            raise ValueError(f"inputs must be {want} with D = {self.n_inputs}, got {u.shape}")
        if not np.all(np.isfinite(u)):
            raise ValueError("inputs must be finite")
        return u

    def _check(self, states: States, slot: int) -> None:
        """The kernels do not bounds-check: refuse a foreign state or a slot out of range."""
        if (
            states.ring.shape[1:] != (self.spec.tau, self.n_units)
            or states.ring.dtype not in DTYPES
            or not states.ring.flags.c_contiguous
        ):
            raise ValueError(f"states are not of this reservoir: ring {states.ring.shape}")
        if not 0 <= slot < len(states.t):
            raise IndexError(f"slot {slot} out of range for {len(states.t)} slots")

    def _out(self, out: np.ndarray | None, n_rows: int, dtype: np.dtype) -> np.ndarray:
        if out is None:
            return np.empty((n_rows, self.n_units), dtype)
        if (
            out.dtype != dtype
            or out.ndim != 2
            or out.shape[0] != n_rows
            or out.shape[1] < self.n_units
            or not out.flags.c_contiguous
        ):
            raise ValueError(
                f"out must be C-contiguous {dtype} ({n_rows}, ≥ {self.n_units}), "
                f"got {out.dtype} {out.shape}"
            )
        return out
