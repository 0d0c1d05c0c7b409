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

from collections.abc import Callable, Sequence
from typing import Literal, NamedTuple

import msgspec
import numba as nb
import numpy as np

__all__ = [
    "Reservoir",
    "ReservoirSpec",
    "States",
    "advance",
    "copy_into",
    "input_weights",
    "leak_for",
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

    ring: np.ndarray  # (capacity, τ, N) float64
    t: np.ndarray  # (capacity,) int64: steps taken since reset


# --- kernels -------------------------------------------------------------------------------

_PHYSRES, _ESN, _LEAKY_PHYSRES = 0, 1, 2
_SINE = 1.0
_MAGNITUDE = np.int64(0x7FFFFFFFFFFFFFFF)
_EXP_REDUCED = 0.25  # |y| bound of the Taylor polynomial: 0.25¹²/12! < 2⁻⁵²


@nb.njit(cache=True, error_model="numpy")
def _order_key(bits):
    """An involution of the int64 image of a double, monotone for non-NaN values."""
    return bits ^ ((bits >> 63) & _MAGNITUDE)


@nb.njit(cache=True, error_model="numpy")
def _min_max(z):
    """(min z, max z) of a contiguous array without NaN, exactly.

    Float min/max reductions do not vectorise (NaN rules); integer ones do, so this
    runs on the doubles' order-preserving integer image: 2.3× faster here.
    """
    zi = z.view(np.int64)
    lo = hi = _order_key(zi[0])
    for j in range(zi.shape[0]):
        k = _order_key(zi[j])
        lo = min(lo, k)
        hi = max(hi, k)
    return np.int64(_order_key(lo)).view(np.float64), np.int64(_order_key(hi)).view(np.float64)


@nb.njit(cache=True, error_model="numpy")
def copy_into(src, dst):
    """dst ← src as a plain loop (it vectorises; Numba's slice assignment does not)."""
    for j in range(src.shape[0]):
        dst[j] = src[j]


@nb.njit(cache=True, error_model="numpy", fastmath={"contract"})
def _drive(w_in, u, x, z):
    """z ← x + u · W_in: one pass over z per 16 input rows, then per 4, then per row.

    Within a pass, four independent chains of products and a small tree: the pass is
    bound by reading W_in, not by the latency of one long chain (D = 16 is one pass).
    """
    n, dim = x.shape[0], w_in.shape[0]
    if dim < 16:
        copy_into(x, z)
    b = 0
    while b + 16 <= dim:
        a0, a1, a2, a3, a4, a5, a6, a7 = u[b : b + 8]
        a8, a9, a10, a11, a12, a13, a14, a15 = u[b + 8 : b + 16]
        r0, r1, r2, r3 = w_in[b], w_in[b + 1], w_in[b + 2], w_in[b + 3]
        r4, r5, r6, r7 = w_in[b + 4], w_in[b + 5], w_in[b + 6], w_in[b + 7]
        r8, r9, r10, r11 = w_in[b + 8], w_in[b + 9], w_in[b + 10], w_in[b + 11]
        r12, r13, r14, r15 = w_in[b + 12], w_in[b + 13], w_in[b + 14], w_in[b + 15]
        src = x if b == 0 else z  # the first pass starts from x itself
        for j in range(n):
            p0 = a0 * r0[j] + a4 * r4[j] + a8 * r8[j] + a12 * r12[j]
            p1 = a1 * r1[j] + a5 * r5[j] + a9 * r9[j] + a13 * r13[j]
            p2 = a2 * r2[j] + a6 * r6[j] + a10 * r10[j] + a14 * r14[j]
            p3 = a3 * r3[j] + a7 * r7[j] + a11 * r11[j] + a15 * r15[j]
            z[j] = src[j] + ((p0 + p1) + (p2 + p3))
        b += 16
    while b + 4 <= dim:
        a0, a1, a2, a3 = u[b : b + 4]
        r0, r1, r2, r3 = w_in[b], w_in[b + 1], w_in[b + 2], w_in[b + 3]
        for j in range(n):
            z[j] += (a0 * r0[j] + a1 * r1[j]) + (a2 * r2[j] + a3 * r3[j])
        b += 4
    for e in range(b, dim):
        a, r = u[e], w_in[e]
        for j in range(n):
            z[j] += a * r[j]


@nb.njit(cache=True, error_model="numpy", fastmath={"contract"})
def _exp_neg(z, lo, gain, offset, alpha, bound):
    """z ← exp(−α v) for v = (z − lo)·gain + offset, |α v| ≤ bound.

    exp(−α v) = p(y)^(2^m) with y = −α v / 2^m, |y| ≤ 0.25, p the degree-11 Taylor
    polynomial: plain arithmetic, so every loop here vectorises.
    """
    c, m = -alpha, 0
    while bound > _EXP_REDUCED:
        bound *= 0.5
        c *= 0.5
        m += 1
    n = z.shape[0]
    for j in range(n):
        y = c * ((z[j] - lo) * gain + offset)
        p = 1.0 / 39916800.0
        p = p * y + 1.0 / 3628800.0
        p = p * y + 1.0 / 362880.0
        p = p * y + 1.0 / 40320.0
        p = p * y + 1.0 / 5040.0
        p = p * y + 1.0 / 720.0
        p = p * y + 1.0 / 120.0
        p = p * y + 1.0 / 24.0
        p = p * y + 1.0 / 6.0
        p = p * y + 0.5
        p = p * y + 1.0
        z[j] = p * y + 1.0
    for _ in range(m):
        for j in range(n):
            z[j] *= z[j]


@nb.njit(cache=True, error_model="numpy", fastmath={"contract"})
def _sigmoid_shifted(z, lo, gain, offset, alpha, bound, lam, x):
    """x[λ:] ← sigmoid(α v)[: N − λ], x[:λ] ← 0, for v = (z − lo)·gain + offset, |α v| ≤ bound."""
    _exp_neg(z, lo, gain, offset, alpha, bound)
    n = z.shape[0]
    for j in range(n - lam):
        x[j + lam] = 1.0 / (1.0 + z[j])
    for j in range(lam):
        x[j] = 0.0


@nb.njit(cache=True, error_model="numpy")
def _physres_step(w_in, aux, params, u, x, z):
    """x ← x(t) from x = x(t − τ), in place; z is scratch (N,). params = (α, λ, mode)."""
    alpha, lam = params[0], int(params[1])
    _drive(w_in, u, x, z)
    if params[2] == _SINE:
        s = aux[0]
        for j in range(z.shape[0]):
            z[j] += s[j]
        lo, hi = _min_max(z)
        # No min-max: v = z itself.
        _sigmoid_shifted(z, 0.0, 1.0, 0.0, alpha, abs(alpha) * max(-lo, hi), lam, x)
    else:
        lo, hi = _min_max(z)
        span = hi - lo
        # A constant operand (span 0, where the reference gives NaN) maps to the midpoint 0.
        gain = 2.0 / span if span > 0.0 else 0.0
        _sigmoid_shifted(z, lo, gain, -1.0 if span > 0.0 else 0.0, alpha, abs(alpha), lam, x)


@nb.njit(cache=True, error_model="numpy")
def _leaky_physres_step(w_in, aux, params, u, x, z):
    """x ← (1 − a) x + a · PhysRes(x), in place; params = (α, λ, mode, a).

    The sigmoid is the one of :func:`_physres_step`; it is blended into x, shifted by
    λ, instead of overwriting it (units below λ only decay: they get a zero).
    """
    alpha, lam, leak = params[0], int(params[1]), params[3]
    _drive(w_in, u, x, z)
    if params[2] == _SINE:
        s = aux[0]
        for j in range(z.shape[0]):
            z[j] += s[j]
        lo, hi = _min_max(z)
        _exp_neg(z, 0.0, 1.0, 0.0, alpha, abs(alpha) * max(-lo, hi))
    else:
        lo, hi = _min_max(z)
        span = hi - lo
        gain = 2.0 / span if span > 0.0 else 0.0
        _exp_neg(z, lo, gain, -1.0 if span > 0.0 else 0.0, alpha, abs(alpha))
    n = z.shape[0]
    for j in range(n - lam):
        x[j + lam] += leak * (1.0 / (1.0 + z[j]) - x[j + lam])
    for j in range(lam):
        x[j] -= leak * x[j]


@nb.njit(cache=True, error_model="numpy")
def _esn_step(w_in, aux, params, u, x, z):
    """x ← (1 − a) x + a tanh(u · W_in + W x + b), in place; params = (a,).

    aux rows: b, then the k weights of W into each unit, then their source units
    (int64 bit patterns: no conversion in the gather, 30 % faster). tanh(v) =
    2 / (1 + exp(−2v)) − 1, with the vectorising exp of PhysRes.
    """
    k = (aux.shape[0] - 1) // 2
    copy_into(aux[0], z)
    for c in range(k):
        w, src = aux[1 + c], aux[1 + k + c].view(np.int64)
        for i in range(z.shape[0]):
            z[i] += w[i] * x[src[i]]
    _drive(w_in, u, z, z)
    lo, hi = _min_max(z)
    _exp_neg(z, 0.0, 1.0, 0.0, 2.0, 2.0 * max(-lo, hi))
    leak = params[0]
    for i in range(z.shape[0]):
        x[i] += leak * ((2.0 / (1.0 + z[i]) - 1.0) - x[i])


@nb.njit(cache=True, error_model="numpy")
def _step(kind, w_in, aux, params, u, x, z):
    """One step of the variant ``kind`` on x = x(t − τ), in place. New variants go here."""
    if kind == _PHYSRES:
        _physres_step(w_in, aux, params, u, x, z)
    elif kind == _ESN:
        _esn_step(w_in, aux, params, u, x, z)
    elif kind == _LEAKY_PHYSRES:
        _leaky_physres_step(w_in, aux, params, u, x, z)


@nb.njit(cache=True, error_model="numpy")
def advance(kind, w_in, aux, params, u, ring, t, slot, z):
    """Step ``slot`` once (z: scratch (N,)); return the ring row that now holds x(t)."""
    tau = ring.shape[1]
    r = t[slot] % tau
    if t[slot] >= tau:
        _step(kind, w_in, aux, params, u, ring[slot, r], z)
    t[slot] += 1
    return r


@nb.njit(cache=True, error_model="numpy", nogil=True)
def _run(kind, w_in, aux, params, ring, t, slot, u, out):
    n = ring.shape[2]
    z = np.empty(n)
    for i in range(u.shape[0]):
        r = advance(kind, w_in, aux, params, u[i], ring, t, slot, z)
        copy_into(ring[slot, r], out[i, :n])


@nb.njit(cache=True, error_model="numpy", nogil=True, parallel=True)
def _run_many(kind, w_in, aux, params, ring, t, u, offsets, out):
    n = ring.shape[2]
    for s in nb.prange(offsets.shape[0] - 1):
        z = np.empty(n)
        for i in range(offsets[s], offsets[s + 1]):
            r = advance(kind, w_in, aux, params, u[i], ring, t, s, z)
            copy_into(ring[s, r], out[i, :n])


# --- variants: how a spec becomes kernel arguments ------------------------------------------


class _Variant(NamedTuple):
    kind: int
    params: Callable[[ReservoirSpec], np.ndarray]
    aux: Callable[[ReservoirSpec], np.ndarray]
    input_range: Callable[[ReservoirSpec], tuple[float, float]]


def _physres_params(spec: ReservoirSpec) -> np.ndarray:
    return np.array([spec.alpha, spec.lam, _SINE if spec.normalization == "sinewave" else 0.0])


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
    "physres": _Variant(_PHYSRES, _physres_params, _physres_aux, lambda spec: (0.0, 0.5)),
    "esn": _Variant(
        _ESN,
        lambda spec: np.array([spec.leak]),
        _esn_aux,
        lambda spec: (-spec.input_scaling, spec.input_scaling),
    ),
    "leaky-physres": _Variant(
        _LEAKY_PHYSRES,
        lambda spec: np.append(_physres_params(spec), spec.leak),
        _physres_aux,
        lambda spec: (0.0, 0.5),
    ),
}


class Reservoir:
    """A reservoir with fixed weights: reservoirpy-like ``step`` / ``run`` / ``run_many``.

    ``step`` advances one slot of a :class:`States` by one input; ``run`` feeds a
    whole sequence through one slot; ``run_many`` runs independent sequences from
    x0 in parallel. All three call the same kernel.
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
        self.params = variant.params(spec)
        self.aux = variant.aux(spec)

    @property
    def n_inputs(self) -> int:
        return self.w_in.shape[0]

    @property
    def n_units(self) -> int:
        return self.spec.n_units

    @property
    def kernel_args(self) -> tuple:
        """The variant's weights as the kernels take them: (kind, W_in, aux, params)."""
        return self.kind, self.w_kernel, self.aux, self.params

    def new_states(self, capacity: int = 1) -> States:
        """States for ``capacity`` slots, all at x0."""
        shape = (capacity, self.spec.tau, self.spec.n_units)
        return States(np.full(shape, self.spec.x0), np.zeros(capacity, dtype=np.int64))

    def reset(self, states: States, slot: int) -> None:
        """Put one slot back to x0 at t = 0."""
        states.ring[slot] = self.spec.x0
        states.t[slot] = 0

    def step(self, states: States, slot: int, u: np.ndarray) -> np.ndarray:
        """Advance ``slot`` by one input u (D,); return x(t), a view valid until its next step."""
        u = self._inputs(u, 1)
        self._check(states, slot)
        r = advance(*self.kernel_args, u, states.ring, states.t, slot, np.empty(self.n_units))
        return states.ring[slot, r]

    def run(
        self,
        u: np.ndarray,
        states: States | None = None,
        slot: int = 0,
        out: np.ndarray | None = None,
    ) -> np.ndarray:
        """States (T, N) for inputs (T, D), continuing ``slot`` of ``states`` (fresh if None).

        ``out`` may be wider than N (a C-contiguous (T, F ≥ N) feature buffer): the
        states fill its first N columns and the rest is left alone.
        """
        u = self._inputs(u, 2)
        if states is None:
            states = self.new_states(1)
        self._check(states, slot)
        out = self._out(out, u.shape[0])
        _run(*self.kernel_args, states.ring, states.t, slot, u, out)
        return out

    def run_many(self, seqs: Sequence[np.ndarray]) -> list[np.ndarray]:
        """States of several independent sequences, each from x0, in parallel."""
        us = [self._inputs(u, 2) for u in seqs]
        if not us:
            return []
        offsets = np.cumsum([0] + [len(u) for u in us]).astype(np.int64)
        out = np.empty((offsets[-1], self.n_units))
        states = self.new_states(len(us))
        _run_many(*self.kernel_args, states.ring, states.t, np.concatenate(us), offsets, out)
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
            or states.ring.dtype != np.float64
        ):
            raise ValueError(f"states are not of this reservoir: ring {states.ring.shape}")
        if not 0 <= slot < len(states.t):
            raise IndexError(f"slot {slot} out of range for {len(states.t)} slots")

    def _out(self, out: np.ndarray | None, n_rows: int) -> np.ndarray:
        if out is None:
            return np.empty((n_rows, self.n_units))
        if (
            out.dtype != np.float64
            or out.ndim != 2
            or out.shape[0] != n_rows
            or out.shape[1] < self.n_units
            or not out.flags.c_contiguous
        ):
            raise ValueError(
                f"out must be C-contiguous float64 ({n_rows}, ≥ {self.n_units}), "
                f"got {out.dtype} {out.shape}"
            )
        return out
