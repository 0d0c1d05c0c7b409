"""The per-frame path: frames of many pouches in, predictions out, in one Numba call per batch.

:class:`StreamingModel` keeps every pouch's reservoir state and pose in preallocated
arrays, LANES pouches to a tile (slot s is lane s mod LANES of tile s // LANES, so a rig's
pouches share tiles), and for a batch of P frames (a rig's tick, or frames that arrived
together; one frame is a batch of one) runs, tile by tile: to the local frame and encode;
one step of all its lanes at once (:func:`.reservoir.step_lanes`: a vector instruction does
one unit of 8 pouches, so the sparse ESN's gather is a plain load); the readout of the
tile's lanes (:func:`.fma.lane_readout`); decode back to capture coordinates and heights.
Lanes without a frame are computed and thrown away: a pouch's estimate does not depend on
the batch it is in, nor on its neighbours, bit for bit, so live, replay and offline agree.

Precision (docs/model.md "Precision"): the state and the readout run in float32 where the
model says the data allows it (:func:`choose_precision`, measured on its validation
recordings when it was trained), and :class:`PrecisionCheck` keeps checking it against
float64 while it serves.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any, Literal, NamedTuple

import numba as nb
import numpy as np

from .fma import LANE_COLUMNS, lane_readout
from .geometry import height
from .model import Model, check_capacity
from .readout import N_COORDS
from .reservoir import step_lanes
from .simd import LANES, load, splat, store

__all__ = [
    "DEFAULT_TOLERANCE_MM",
    "PRECISIONS",
    "PRECISION_TOLERANCE_MM",
    "Precision",
    "PrecisionCheck",
    "Stream",
    "StreamingModel",
    "choose_precision",
    "precision_deviations",
    "readout_bounds_mm",
    "serving_cost_us",
]

DEFAULT_TOLERANCE_MM = 0.05
"""Worst-case error a reduced-precision readout may add by :func:`readout_bounds_mm`, mm: what
"auto" allows for a model that records no measured precision (files before it did)."""


PRECISION_TOLERANCE_MM = 0.01
"""The largest deviation from float64 a served precision may show, mm, on any predicted
coordinate or height of any horizon: measured on the validation recordings when a model is
trained (:func:`choose_precision`), checked while it serves (:class:`PrecisionCheck`)."""


Precision = Literal["auto", "float32", "mixed", "float64"]


PRECISIONS = ("float32", "mixed", "float64")
"""The precisions that serve, fastest first."""


_DTYPES = {"float32": (np.float32, np.float32), "mixed": (np.float32, np.float64),
           "float64": (np.float64, np.float64)}  # fmt: skip
"""W_out's storage and the arithmetic (the reservoir's state and step, the readout's sums)
of each precision: float32 throughout; float64 sums of float32 weights; float64."""


def readout_bounds_mm(model: Model) -> dict[str, float]:
    """Worst-case error (mm) each precision's readout can add to any predicted coordinate.

    Rigorous for states in [-1, 1] (every variant's are) and any summation order:
    per output, Σ|w − w̃| from rounding W_out to w̃ plus (u + γ_F) Σ|w̃| from rounding
    the states and summing F terms (γ_F = F·u / (1 − F·u), u the unit roundoff),
    times the output's scale, times √3 for the rotation back to capture coordinates.
    A reduced-rank readout's two products: :func:`_factored_errors`.
    A direct-input readout's inputs are unbounded, so only "float64" is safe for it.
    The float32 step's own rounding is not in it: that is measured (:func:`choose_precision`).
    """
    scale = np.tile(model.encoding.scale[:N_COORDS], len(model.horizons))
    bounds = {}
    for name, (store_t, arith) in _DTYPES.items():
        if name == "float64":
            bounds[name] = 0.0  # the reference itself
            continue
        if model.direct_input:
            bounds[name] = float("inf")
            continue
        u = np.finfo(arith).eps / 2
        if model.readout_rank:
            err = _factored_errors(*model.readout_factors, store_t, u)
        else:
            err = _product_errors(model.w_out, store_t, u)
        bounds[name] = float(np.sqrt(3.0) * np.max(err * scale))
    return bounds


def _product_errors(w: np.ndarray, store_t: type, u: float) -> np.ndarray:
    """Error bound per column of features (|f| ≤ 1) · w, w stored in ``store_t``, roundoff u."""
    gamma = len(w) * u / (1 - len(w) * u)
    w_t = w.astype(store_t).astype(np.float64)
    return np.abs(w - w_t).sum(axis=0) + (u + gamma) * np.abs(w_t).sum(axis=0)


def _factored_errors(left: np.ndarray, right: np.ndarray, store_t: type, u: float) -> np.ndarray:
    """The bound of :func:`readout_bounds_mm` through the modes: h = f · left, y = h · right.

    |h_k| ≤ a_k = Σ|left_k| with error e_k (:func:`_product_errors`); then per output
    Σ e_k |r̃_k| + Σ a_k |r_k − r̃_k| + γ_m Σ (a_k + e_k) |r̃_k| over the m rows of right
    (h is already in the arithmetic's precision: nothing more to round).
    """
    e = _product_errors(left, store_t, u)
    a = np.abs(left).sum(axis=0)
    m = len(right)
    gamma = m * u / (1 - m * u)
    r_t = right.astype(store_t).astype(np.float64)
    return e @ np.abs(r_t) + a @ np.abs(right - r_t) + gamma * (a + e) @ np.abs(r_t)


def served_precision(model: Model, precision: Precision = "auto") -> str:
    """The precision "auto" serves ``model`` in: the one its file records (measured on its
    validation recordings), else — a file from before — the fastest whose rigorous readout
    bound is within :data:`DEFAULT_TOLERANCE_MM` (float32's step is not bounded: never)."""
    if precision != "auto":
        if precision not in _DTYPES:
            raise ValueError(f"precision must be auto, float32, mixed or float64, not {precision}")
        return precision
    if model.precision != "auto":
        return model.precision
    bounds = readout_bounds_mm(model)
    return "mixed" if bounds["mixed"] <= DEFAULT_TOLERANCE_MM else "float64"


_PARALLEL_FROM = 32
"""Smaller batches run on one thread even when more are allowed: less than a parallel
region's start-up to share."""


# --- kernels -------------------------------------------------------------------------------


@nb.njit(cache=True, error_model="numpy")
def _first_bad_slot(slots, capacity):
    for p in range(slots.shape[0]):
        if not 0 <= slots[p] < capacity:
            return p
    return -1


@nb.njit(cache=True, error_model="numpy")
def _admit(markers, heater, ok, out_m, out_h, rows):
    """ok[p] ← frame p is finite (else NaN outputs); rows[:q] ← the q admitted, in order."""
    q = 0
    for p in range(heater.shape[0]):
        good = np.isfinite(heater[p])
        for i in range(5):
            for c in range(3):
                good = good and np.isfinite(markers[p, i, c])
        ok[p] = good
        if good:
            rows[q] = p
            q += 1
        else:
            out_m[p] = np.nan
            out_h[p] = np.nan
    return q


@nb.njit(cache=True, error_model="numpy")
def _waves(slots, rows, q, wave, count):
    """wave[i] ← which frame of its slot admitted row i is in this batch (0, 1, …): frames of
    one wave have distinct slots, and a slot's frames go in order. Returns the waves."""
    most = 0
    for i in range(q):
        s = slots[rows[i]]
        wave[i] = count[s]
        count[s] += 1
        most = max(most, wave[i])
    for i in range(q):
        count[slots[rows[i]]] = 0
    return most + 1


@nb.njit(cache=True, error_model="numpy")
def _tiles_of(slots, rows, q, wave, w, lane_frame, tiles):
    """tiles[:n] ← the tiles with a frame in wave ``w``, in order; lane_frame[tile, lane] ← the
    batch row of that lane's frame (−1: none; the last column marks a listed tile)."""
    n = 0
    for i in range(q):
        if wave[i] == w:
            p = rows[i]
            tile, lane = slots[p] // LANES, slots[p] % LANES
            if lane_frame[tile, LANES] < 0:
                lane_frame[tile, LANES] = 1
                tiles[n] = tile
                n += 1
            lane_frame[tile, lane] = p
    return n


@nb.njit(cache=True, error_model="numpy")
def _encode(markers, heater, scale, pose, rest_l, slot, u, lane):
    """One frame into the pouch's local frame, encoded: column ``lane`` of u (D, LANES)."""
    rot, org = pose[slot, :3], pose[slot, 3]
    for i in range(5):
        for a in range(3):
            s = 0.0
            for c in range(3):
                s += (markers[i, c] - org[c]) * rot[a, c]
            u[3 * i + a, lane] = (s - rest_l[slot, 3 * i + a]) / scale[3 * i + a]
    if u.shape[0] > N_COORDS:
        u[N_COORDS, lane] = heater / scale[N_COORDS]


@nb.njit(cache=True, error_model="numpy")
def _readout(x, u, w_out, right, h, y):
    """y (K, LANES) ← every lane's outputs: [x, (u,) 1] · w_out, through the modes when
    ``right`` has rows (a reduced-rank readout: h ← [x, (u,) 1] · w_out, y ← h · right).

    The bias row is added last, as fma(1, w, acc): each output is the one chain of
    :func:`.fma.readout_rows` over the features in order."""
    n, n_f = x.shape[0], w_out.shape[0]
    target = h if right.shape[0] else y
    lane_readout(x, n, w_out, 0, target, True)
    if n_f - n - 1 > 0:
        lane_readout(u, n_f - n - 1, w_out, n, target, False)
    for k in range(w_out.shape[1]):
        store(target, k * LANES, load(target, k * LANES) + splat(w_out[n_f - 1, k], target))
    if right.shape[0]:
        lane_readout(h, h.shape[0], right, 0, y, True)


@nb.njit(cache=True, error_model="numpy")
def _decode(y, lane, scale, pose, rest_l, rest_h, slot, out_m, out_h):
    """Lane ``lane`` of the outputs y (n_h · 15, LANES) → markers (n_h, 5, 3) in capture
    coordinates and their heights."""
    rot, org = pose[slot, :3], pose[slot, 3]
    for h in range(out_h.shape[0]):
        m = out_m[h]
        for k in range(5):
            for a in range(3):
                e = 3 * k + a
                m[k, a] = y[N_COORDS * h + e, lane] * scale[e] + rest_l[slot, e]
        # The height in the local frame, whose z is the inflation side whatever the corners'
        # winding (a mirrored pouch's frame is a reflection): its sign follows the pouch.
        out_h[h] = height(m, rest_h[slot])
        for k in range(5):
            l0, l1, l2 = m[k, 0], m[k, 1], m[k, 2]
            for c in range(3):
                m[k, c] = org[c] + l0 * rot[0, c] + l1 * rot[1, c] + l2 * rot[2, c]


@nb.njit(cache=True, error_model="numpy")
def _tile(
    kind, w_in, aux, params, w_out, right, scale, ring, t, pose, rest_l, rest_h, tile, frames,
    markers, heater, out_m, out_h, u, x, z, work, act, h, y,
):  # fmt: skip
    """The frames of one tile (frames[lane]: batch row, or −1): encode, step, read out, decode.

    A lane steps when it has a frame and its slot has taken τ frames since its reset (until
    then x(t) is x0). With τ = 1 the tile steps in place; otherwise each lane's x(t − τ) is
    copied into x (N, LANES), stepped there and copied back to its ring row.
    """
    tau, n = ring.shape[1], ring.shape[2]
    for lane in range(LANES):
        p = frames[lane]
        act[lane] = 0.0
        if p < 0:
            for d in range(u.shape[0]):
                u[d, lane] = 0.0
            continue
        slot = tile * LANES + lane
        _encode(markers[p], heater[p], scale, pose, rest_l, slot, u, lane)
        if t[slot] >= tau:
            act[lane] = 1.0
    if tau == 1:
        state = ring[tile, 0]
        step_lanes(kind, w_in, aux, params, u, state, z, act, work)
    else:
        state = x
        for lane in range(LANES):
            if frames[lane] >= 0:
                r = t[tile * LANES + lane] % tau
                for j in range(n):
                    x[j, lane] = ring[tile, r, j, lane]
        step_lanes(kind, w_in, aux, params, u, x, z, act, work)
        for lane in range(LANES):
            if frames[lane] >= 0:
                r = t[tile * LANES + lane] % tau
                for j in range(n):
                    ring[tile, r, j, lane] = x[j, lane]
    for lane in range(LANES):
        if frames[lane] >= 0:
            t[tile * LANES + lane] += 1
    _readout(state, u, w_out, right, h, y)
    for lane in range(LANES):
        p = frames[lane]
        if p >= 0:
            _decode(y, lane, scale, pose, rest_l, rest_h, tile * LANES + lane, out_m[p], out_h[p])


@nb.njit(cache=True, error_model="numpy", parallel=True)
def _tiles_parallel(
    kind, w_in, aux, params, w_out, right, scale, ring, t, pose, rest_l, rest_h, tiles, n,
    lane_frame, markers, heater, out_m, out_h, u, x, z, work, act, h, y,
):  # fmt: skip
    """:func:`_tile` for tiles[:n], thread k taking every k-th (its own scratch, u[k] …): a
    tile's arithmetic is the single thread's whatever thread runs it."""
    threads = u.shape[0]
    for k in nb.prange(threads):
        for i in range(k, n, threads):
            tile = tiles[i]
            _tile(kind, w_in, aux, params, w_out, right, scale, ring, t, pose, rest_l, rest_h,
                  tile, lane_frame[tile], markers, heater, out_m, out_h, u[k], x[k], z[k],
                  work[k], act[k], h[k], y[k])  # fmt: skip


@nb.njit(cache=True, error_model="numpy")
def _update_many(
    kind, w_in, aux, params, w_out, right, scale, ring, t, pose, rest_l, rest_h, rows, wave,
    count, tiles, lane_frame, u, x, z, work, act, h, y, parallel, slots, markers, heater, ok,
    out_m, out_h,
):  # fmt: skip
    """P = len(slots) frames, one per slot (a slot twice: two frames, in order).

    Return −1, or the index of the first slot out of range (and then nothing changed).
    Refused frames (a coordinate or the heater not finite) get ok False and NaN outputs
    and leave their slot as it was. Scratch (per thread: the first axis of u … y): u (D,
    LANES), x and z (N, LANES), work (5, LANES), act (LANES,), h (modes, LANES), y (K,
    LANES) in the arithmetic's dtype; rows, wave, tiles (≥ P,) int64; count (capacity,)
    and lane_frame (tiles, LANES + 1) int64 at 0 and −1, as they are left.
    """
    bad = _first_bad_slot(slots, t.shape[0])
    if bad >= 0:
        return bad
    q = _admit(markers, heater, ok, out_m, out_h, rows)
    for w in range(_waves(slots, rows, q, wave, count) if q else 0):
        n = _tiles_of(slots, rows, q, wave, w, lane_frame, tiles)
        if parallel:
            _tiles_parallel(kind, w_in, aux, params, w_out, right, scale, ring, t, pose,
                            rest_l, rest_h, tiles, n, lane_frame, markers, heater, out_m,
                            out_h, u, x, z, work, act, h, y)  # fmt: skip
        else:
            for i in range(n):
                _tile(kind, w_in, aux, params, w_out, right, scale, ring, t, pose, rest_l,
                      rest_h, tiles[i], lane_frame[tiles[i]], markers, heater, out_m, out_h,
                      u[0], x[0], z[0], work[0], act[0], h[0], y[0])  # fmt: skip
        for i in range(n):
            lane_frame[tiles[i]] = -1
    return -1


def _aligned(shape: tuple[int, ...], dtype: type, fill: float = 0.0) -> np.ndarray:
    """A C-contiguous array whose data starts on a 64-byte cache line (vector loads split none)."""
    dtype = np.dtype(dtype)
    count = int(np.prod(shape))
    raw = np.empty(count * dtype.itemsize + 64, dtype=np.uint8)
    start = -raw.ctypes.data % 64
    a = raw[start : start + count * dtype.itemsize].view(dtype).reshape(shape)
    a[...] = fill
    return a


def _padded(k: int) -> int:
    return -(-k // LANE_COLUMNS) * LANE_COLUMNS


def _readout_arrays(model: Model, store_t: type) -> tuple[np.ndarray, np.ndarray]:
    """(W_out, right) as the kernels read them, columns padded to the lane tiles: a
    reduced-rank readout's left factor in W_out's place, then [modes, 1] · right."""
    n_f, k = model.w_out.shape
    kp = _padded(k)
    if model.readout_rank:
        left, right = model.readout_factors
        mp = _padded(len(right))
        w_out = _aligned((n_f, mp), store_t)
        w_out[:, : len(right)] = left
        right_t = _aligned((mp, kp), store_t)
        right_t[: len(right), :k] = right
        return w_out, right_t
    w_out = _aligned((n_f, kp), store_t)
    w_out[:, :k] = model.w_out
    return w_out, _aligned((0, kp), store_t)


class StreamingModel:
    """Per-frame predictions for up to ``capacity`` pouches, one slot each, any number per call.

    ``reset(slot, rot, origin, rest_height_mm, rest_local)`` starts a pouch at its pose;
    ``update_many(slots, markers, heater)`` consumes a batch of frames, ``update`` one (a
    batch of one: the same code). The returned arrays are views of this model's output
    buffers: read (or copy) them before the next call.

    ``precision``: "float32" holds the reservoir's state, steps it and sums the readout in
    float32; "mixed" does all that in float64 with W_out stored in float32; "float64"
    is the reference. "auto" takes what the model records (:func:`served_precision`).
    ``use_precision`` switches while serving (the states are converted, so each pouch goes on).

    ``threads`` > 1 shares a batch's tiles out among that many Numba threads, with the same
    bits as one thread (a tile is one thread's from start to end). Slots that are close
    share tiles: a batch costs what its tiles cost, so a rig's pouches should hold
    consecutive slots.
    """

    def __init__(
        self,
        model: Model,
        capacity: int,
        precision: Precision = "auto",
        tolerance_mm: float = DEFAULT_TOLERANCE_MM,
        max_batch: int | None = None,
        threads: int = 1,
        check: bool = True,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be ≥ 1, got {capacity}")
        if not 1 <= threads <= nb.config.NUMBA_NUM_THREADS:
            raise ValueError(f"threads must be in [1, {nb.config.NUMBA_NUM_THREADS}]")
        check_capacity(model.spec, capacity)
        self.threads = threads
        self.model = model
        self.capacity = capacity
        self.max_batch = capacity if max_batch is None else max_batch
        """Frames per ``update_many`` call at most (the scratch is sized for it)."""
        self.bounds_mm = readout_bounds_mm(model)
        if precision == "auto" and model.precision == "auto":
            bounds = self.bounds_mm
            precision = "mixed" if bounds["mixed"] <= tolerance_mm else "float64"
        precision = served_precision(model, precision)
        res = model.reservoir
        n_tiles = -(-capacity // LANES)
        self.t = np.zeros(capacity, dtype=np.int64)
        """Frames each slot has taken since its reset."""
        self.resets = np.zeros(capacity, dtype=np.int64)
        """Resets of each slot so far (who follows a slot sees when it starts again)."""
        self.ring = _aligned((n_tiles, res.spec.tau, res.n_units, LANES), np.float64, res.spec.x0)
        """The states: lane s % LANES of ring[s // LANES, t % τ] is slot s's x(t − τ) (before
        its step t; see :meth:`state`)."""
        self.poses = np.zeros((capacity, 4, 3))
        self.poses[:, :3] = np.eye(3)
        self.rest_heights = np.full(capacity, float(model.rest_height_mm))
        self.rest_locals = np.tile(np.asarray(model.encoding.rest, dtype=np.float64), (capacity, 1))
        enc = model.encoding
        self._scale = np.asarray([*enc.scale[:N_COORDS], enc.heater_scale], dtype=np.float64)
        n_h = len(model.horizons)
        self._outputs = (np.zeros(self.max_batch, dtype=bool),
                         np.full((self.max_batch, n_h, 5, 3), np.nan),
                         np.full((self.max_batch, n_h), np.nan))  # fmt: skip
        """ok, predicted markers in capture coordinates, heights above the rest height."""
        self._views: dict[int, tuple[np.ndarray, ...]] = {}
        rows = max(self.max_batch, 1)
        self._plan = (np.zeros(rows, dtype=np.int64), np.zeros(rows, dtype=np.int64),
                      np.zeros(capacity, dtype=np.int64), np.zeros(rows, dtype=np.int64),
                      np.full((n_tiles, LANES + 1), -1, dtype=np.int64))  # fmt: skip
        """Scratch of the batch's plan: rows, wave, count, tiles, lane_frame."""
        self._one = (np.zeros(1, dtype=np.int64), np.zeros((1, 5, 3)), np.zeros(1))
        self.precision = ""
        self.use_precision(precision)
        self.check: PrecisionCheck | None = None
        """The running check of a reduced precision against float64 (None: float64 served)."""
        if check and precision != "float64":
            self.check = PrecisionCheck(self)

    def use_precision(self, precision: str) -> None:
        """Serve in ``precision`` from the next frame on; every slot keeps its state (converted
        to the new arithmetic: exactly, from float32 to float64)."""
        if precision not in _DTYPES:
            raise ValueError(f"precision must be float32, mixed or float64, not {precision}")
        store_t, arith = _DTYPES[precision]
        self.precision = precision
        self.dtype = np.dtype(arith)
        """The arithmetic: the state's, the step's and the readout sums' dtype."""
        if self.ring.dtype != arith:
            ring = _aligned(self.ring.shape, arith)
            ring[...] = self.ring
            self.ring = ring
        res = self.model.reservoir
        self._w_out, self._right = _readout_arrays(self.model, store_t)
        kind, w_in, aux, params = res.kernel_args_for(arith)
        self.weight_bytes = (w_in.nbytes + sum(a.nbytes for a in aux) + self._w_out.nbytes
                             + self._right.nbytes)  # fmt: skip
        """Bytes of the weights a batch reads from memory, whatever its size."""
        self._model_args = (kind, w_in, aux, params, self._w_out, self._right, self._scale)
        self._scratch = {th: self._new_scratch(th) for th in {1, self.threads}}

    def prepare_readout(self, model: Model) -> tuple[np.ndarray, np.ndarray]:
        """``model``'s readout as this stream serves it, for :meth:`use_readout` (the
        allocations and copies happen here, off the frame path).

        ``model`` must be a readout of this stream's reservoir: same reservoir, input
        weights, encoding, horizons and direct input (learning while serving,
        :mod:`..estimation.adapt`); else ValueError.
        """
        old = self.model
        same = (model.spec == old.spec and model.encoding == old.encoding
                and model.horizons == old.horizons and model.direct_input == old.direct_input
                and model.w_out.shape == old.w_out.shape
                and np.array_equal(model.w_in, old.w_in))  # fmt: skip
        if not same:
            raise ValueError("a new readout must be of the served reservoir, encoding and "
                             "horizons")  # fmt: skip
        model.__dict__.setdefault("reservoir", old.reservoir)  # the same one: not built again
        return _readout_arrays(model, _DTYPES[self.precision][0])

    def use_readout(
        self, model: Model, prepared: tuple[np.ndarray, np.ndarray] | None = None
    ) -> None:
        """Serve ``model``'s readout from the next frame on, every slot's state kept (no
        reset, no washout): ``prepared`` is :meth:`prepare_readout`'s (made again here if
        the precision changed since, or if it is None). The running precision check
        follows the new readout."""
        store_t = _DTYPES[self.precision][0]
        if prepared is None or prepared[0].dtype != store_t:
            prepared = self.prepare_readout(model)
        rebuild = len(prepared[1]) != len(self._right)
        self.model = model
        self._w_out, self._right = prepared
        kind, w_in, aux, params = self._model_args[:4]
        self._model_args = (kind, w_in, aux, params, self._w_out, self._right, self._scale)
        self.bounds_mm = readout_bounds_mm(model)
        if rebuild:  # another rank: the modes' scratch has another size
            self._scratch = {th: self._new_scratch(th) for th in {1, self.threads}}
        check = self.check
        if check is not None and check._shadow is not None:
            check._shadow.use_readout(model)

    def _new_scratch(self, threads: int) -> tuple[np.ndarray, ...]:
        """Per thread: u (D, LANES), x and z (N, LANES), work (5, LANES), act (LANES,),
        modes (rows, LANES), outputs (K padded, LANES), in the arithmetic's dtype."""
        res, arith = self.model.reservoir, self.dtype
        n, d, modes, kp = res.n_units, res.n_inputs, len(self._right), self._right.shape[1]
        shapes = ((d, LANES), (n, LANES), (n, LANES), (5, LANES), (LANES,), (modes, LANES),
                  (kp, LANES))  # fmt: skip
        return tuple(_aligned((threads, *s), arith) for s in shapes)

    def _run(self, ring, t, poses, rest_l, rest_h, plan, slots, markers, heater, outputs) -> int:
        """The kernel for this batch: on ``threads`` threads when it is large enough."""
        parallel = self.threads > 1 and len(slots) >= _PARALLEL_FROM
        if parallel:
            nb.set_num_threads(self.threads)  # a per-thread setting: the caller's
        scratch = self._scratch[self.threads if parallel else 1]
        return _update_many(*self._model_args, ring, t, poses, rest_l, rest_h, *plan, *scratch,
                            parallel, slots, markers, heater, *outputs)  # fmt: skip

    def reset(
        self,
        slot: int,
        rot: np.ndarray | None = None,
        origin: np.ndarray | None = None,
        rest_height_mm: float | None = None,
        rest_local: np.ndarray | None = None,
    ) -> None:
        """Start ``slot`` afresh (x0) for a pouch with its local frame and rest pose.

        (rot, origin), rest height and rest markers (5, 3)
        come from ``geometry.calibrate``; defaults: the capture frame, the model's rest.
        """
        if not 0 <= slot < self.capacity:
            raise IndexError(f"slot {slot} out of range for {self.capacity} slots")
        rot = np.eye(3) if rot is None else np.asarray(rot, dtype=np.float64)
        origin = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
        if rot.shape != (3, 3) or not np.allclose(rot @ rot.T, np.eye(3), atol=1e-9):
            raise ValueError("rot must be a 3 × 3 rotation (rows: the local axes)")
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise ValueError("origin must be 3 finite coordinates")
        rest = self.model.rest_height_mm if rest_height_mm is None else float(rest_height_mm)
        if not np.isfinite(rest):
            raise ValueError("rest_height_mm must be finite")
        local = (
            np.asarray(self.model.encoding.rest, dtype=np.float64)
            if rest_local is None
            else np.asarray(rest_local, dtype=np.float64).reshape(-1)
        )
        if local.shape != (N_COORDS,) or not np.all(np.isfinite(local)):
            raise ValueError("rest_local must be 5 × 3 finite coordinates")
        self.ring[slot // LANES, :, :, slot % LANES] = self.model.reservoir.spec.x0
        self.t[slot] = 0
        self.resets[slot] += 1
        self.poses[slot, :3] = rot
        self.poses[slot, 3] = origin
        self.rest_heights[slot] = rest
        self.rest_locals[slot] = local

    def frames(self, slot: int) -> int:
        """Frames consumed by ``slot`` since its reset (for a warming-up flag)."""
        return int(self.t[slot])

    def state(self, slot: int) -> np.ndarray:
        """x(t) of ``slot`` after its last frame (x0 before one): a view (N,) into the tiles."""
        tau = self.ring.shape[1]
        return self.ring[slot // LANES, (max(self.t[slot], 1) - 1) % tau, :, slot % LANES]

    def ring_of(self, slot: int) -> np.ndarray:
        """A float64 copy (τ, N) of ``slot``'s ring out of its tile (row t % τ holds x(t − τ)):
        the state a model-predictive controller rolls forward (:mod:`..plant.planner`)."""
        return np.array(self.ring[slot // LANES, :, :, slot % LANES], dtype=np.float64)

    def copy_slot(self, other: StreamingModel, slot: int, into: int = 0) -> None:
        """Slot ``into`` ← ``other``'s slot ``slot``: state (converted), frames, pose and rest."""
        tile, lane = into // LANES, into % LANES
        self.ring[tile, :, :, lane] = other.ring[slot // LANES, :, :, slot % LANES]
        self.t[into] = other.t[slot]
        self.poses[into] = other.poses[slot]
        self.rest_heights[into] = other.rest_heights[slot]
        self.rest_locals[into] = other.rest_locals[slot]

    def update_many(
        self, slots: np.ndarray, markers: np.ndarray, heater: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One frame each for P pouches: slots (P,) int64, markers (P, 5, 3), heater (P,).

        Return (ok (P,), markers (P, n_h, 5, 3), heights (P, n_h)). A frame with NaN or
        inf (coordinates or heater) gets ok False and NaN outputs, and leaves its slot as
        it was; the other frames are not affected. A slot listed twice takes its frames in
        order. Shapes that do not fit raise ValueError and a slot out of range IndexError,
        both before anything changes. Sequences are converted; arrays of other dtypes or
        layouts work, but cost one compilation the first time.
        """
        if type(slots) is not np.ndarray:
            slots = np.asarray(slots, dtype=np.int64)
        if type(markers) is not np.ndarray:
            markers = np.asarray(markers, dtype=np.float64)
        if type(heater) is not np.ndarray:
            heater = np.asarray(heater, dtype=np.float64)
        n = len(slots)
        if markers.shape != (n, 5, 3) or heater.shape != (n,) or slots.ndim != 1:
            raise ValueError(
                f"need slots (P,), markers (P, 5, 3), heater (P,); got {np.shape(slots)}, "
                f"{markers.shape}, {heater.shape}"
            )
        if n > self.max_batch:
            raise ValueError(f"{n} frames in one call; this estimator takes {self.max_batch}")
        bad = self._run(self.ring, self.t, self.poses, self.rest_locals, self.rest_heights,
                        self._plan, slots, markers, heater, self._outputs)  # fmt: skip
        if bad >= 0:
            raise IndexError(f"slot {slots[bad]} out of range for {self.capacity} slots")
        views = self._views.get(n)
        if views is None:
            views = self._views[n] = tuple(a[:n] for a in self._outputs)
        if self.check is not None and self.check.record(slots, markers, heater, *views):
            self.check.run()
        return views

    def update(
        self, slot: int, markers: np.ndarray, heater: float = 0.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """One frame of one pouch (a batch of one): (markers (n_h, 5, 3), heights (n_h,)).

        A frame with NaN or inf raises ValueError and
        changes nothing.
        """
        if np.shape(markers) != (5, 3):
            raise ValueError(f"markers must be (5, 3), got {np.shape(markers)}")
        s, m, h = self._one
        s[0], m[0], h[0] = slot, markers, heater
        ok, out_m, out_h = self.update_many(s, m, h)
        if not ok[0]:
            raise ValueError("markers and heater must be finite (fill occluded markers first)")
        return out_m[0], out_h[0]

    def warm(self) -> None:
        """Compile (or load) and run the kernel on scratch state: every slot is left alone.

        A tile of one frame, and two tiles with a frame twice and a refused one, for τ + 1
        steps (past the ring's first lap); in parallel too when there are threads.
        """
        res = self.model.reservoir
        n = 2 * LANES if self.threads == 1 else max(2 * LANES, _PARALLEL_FROM)
        tiles = -(-n // LANES)
        ring = _aligned((tiles, *self.ring.shape[1:]), self.ring.dtype, res.spec.x0)
        t = np.zeros(n, dtype=np.int64)
        poses = np.zeros((n, 4, 3))
        poses[:, :3] = np.eye(3)
        rest = np.asarray(self.model.encoding.rest).reshape(5, 3)
        rest_l, rest_h = np.tile(rest.reshape(-1), (n, 1)), np.zeros(n)
        plan = (np.zeros(n + 1, dtype=np.int64), np.zeros(n + 1, dtype=np.int64),
                np.zeros(n, dtype=np.int64), np.zeros(n + 1, dtype=np.int64),
                np.full((tiles, LANES + 1), -1, dtype=np.int64))  # fmt: skip
        slots = np.r_[np.arange(n), 0].astype(np.int64)
        markers = np.broadcast_to(rest, (n + 1, 5, 3)).copy()
        markers[-2, 0, 0] = np.nan
        n_h = len(self.model.horizons)
        outs = (np.zeros(n + 1, dtype=bool), np.zeros((n + 1, n_h, 5, 3)), np.zeros((n + 1, n_h)))
        for _ in range(res.spec.tau + 1):
            one = tuple(o[:1] for o in outs)
            self._run(ring, t, poses, rest_l, rest_h, plan, slots[:1], markers[:1], np.zeros(1),
                      one)  # fmt: skip
            self._run(ring, t, poses, rest_l, rest_h, plan, slots, markers, np.zeros(n + 1), outs)
        if self.check is not None:
            self.check.warm()


# --- how precise the served arithmetic is ------------------------------------------------------


class Stream(NamedTuple):
    """One pouch's frames as the daemon serves them: its calibration, then its frames."""

    rot: np.ndarray
    origin: np.ndarray
    rest_height_mm: float
    rest_local: np.ndarray
    markers: np.ndarray
    """(T, 5, 3) capture coordinates, every one finite."""
    heater: np.ndarray
    """(T,) heater level in force at each frame."""


def precision_deviations(
    model: Model, streams: Sequence[Stream], precisions: Sequence[str] = ("float32", "mixed")
) -> dict[str, float]:
    """The largest |served − float64| (mm) per precision over every predicted coordinate and
    height of every horizon of every frame of ``streams``, each from x0, all in one batch."""
    if not streams:
        raise ValueError("no streams to measure the precision on")
    models = {p: StreamingModel(model, len(streams), p) for p in ("float64", *precisions)}
    for est in models.values():
        for s, st in enumerate(streams):
            est.reset(s, st.rot, st.origin, st.rest_height_mm, st.rest_local)
    worst = dict.fromkeys(precisions, 0.0)
    lengths = np.array([len(st.heater) for st in streams])
    for k in range(int(lengths.max())):
        live = np.flatnonzero(lengths > k)
        markers = np.stack([streams[s].markers[k] for s in live])
        heater = np.array([streams[s].heater[k] for s in live])
        _, m64, h64 = (a.copy() for a in models["float64"].update_many(live, markers, heater))
        for p in precisions:
            _, m, h = models[p].update_many(live, markers, heater)
            worst[p] = max(worst[p], float(np.max(np.abs(m - m64))),
                           float(np.max(np.abs(h - h64))))  # fmt: skip
    return worst


def choose_precision(
    model: Model, streams: Sequence[Stream], tolerance_mm: float = PRECISION_TOLERANCE_MM
) -> tuple[str, dict[str, Any]]:
    """The fastest precision whose largest deviation from float64 on ``streams`` (a model's
    validation recordings) is within ``tolerance_mm``, and what was measured: what a model
    file records (``precision``, and ``provenance["precision"]``)."""
    worst = precision_deviations(model, streams)
    chosen = next(p for p in PRECISIONS if p == "float64" or worst[p] <= tolerance_mm)
    frames = int(sum(len(s.heater) for s in streams))
    report = {"tolerance_mm": tolerance_mm, "worst_mm": worst, "chosen": chosen,
              "streams": len(streams), "frames": frames}  # fmt: skip
    return chosen, report


class PrecisionCheck:
    """The served precision checked against float64 while it serves, one pouch at a time.

    It follows one slot for ``window`` of its frames: a float64 copy of that pouch, started
    from its served state (converted exactly), steps the same frames, and every predicted
    coordinate and height of every horizon is compared with what was served. Then the next
    slot seen, round robin. A deviation beyond ``tolerance_mm`` switches the served model
    to float64 for good (:meth:`StreamingModel.use_precision`: each pouch goes on from its
    state). :meth:`record` (after each served batch) only keeps the followed pouch's frame;
    :meth:`run` does the float64 work, once the answers are out.
    """

    def __init__(
        self,
        stream: StreamingModel,
        tolerance_mm: float = PRECISION_TOLERANCE_MM,
        window: int = 600,
    ) -> None:
        if not (tolerance_mm >= 0 and window >= 1):
            raise ValueError("tolerance_mm must be ≥ 0 and window ≥ 1")
        self.stream = stream
        self.tolerance_mm = tolerance_mm
        self.window = window
        self.checks = 0
        """Frames compared with float64."""
        self.worst_mm = 0.0
        """The largest deviation seen."""
        self.fallbacks = 0
        self._shadow: StreamingModel | None = None
        if stream.precision != "float64":
            self._shadow = StreamingModel(stream.model, 1, "float64", max_batch=1)
        self._slot = -1  # the slot followed, or −1
        self._last_followed = -1
        self._resets = 0  # its reset count when the following started
        self._left = 0
        self._pending: list[tuple[np.ndarray, ...]] = []

    @property
    def served(self) -> str:
        return self.stream.precision

    def warm(self) -> None:
        """Compile the float64 kernels a check and a fallback run: ready before serving."""
        if self._shadow is not None:
            self._shadow.warm()
            fallback = StreamingModel(self.stream.model, 1, "float64", threads=self.stream.threads)
            fallback.warm()

    def record(self, slots, markers, heater, ok, out_m, out_h) -> bool:
        """After a served batch: keep the followed pouch's frames and answers (copies);
        True when there are some to :meth:`run`."""
        if self._shadow is None:
            return False
        slot = self._slot
        if slot >= 0 and self.stream.resets[slot] != self._resets:
            slot = self._slot = -1  # it started again: follow it (or another) anew
        if slot < 0:
            good = slots[ok]
            if len(good):  # round robin: the next slot above the last one followed
                later = good[good > self._last_followed]
                self._follow(int((later if len(later) else good).min()))
            return False
        for i in np.flatnonzero(slots == slot).tolist():
            if ok[i]:
                self._pending.append((markers[i].copy(), heater[i : i + 1].copy(),
                                      out_m[i].copy(), out_h[i].copy()))  # fmt: skip
        return bool(self._pending)

    def _follow(self, slot: int) -> None:
        self._slot = self._last_followed = slot
        self._resets = int(self.stream.resets[slot])
        self._left = self.window
        self._pending.clear()
        self._shadow.copy_slot(self.stream, slot)

    def run(self) -> bool:
        """Check the kept frames in float64; True if the served model fell back just now."""
        if self._shadow is None or not self._pending:
            return False
        zero = np.zeros(1, dtype=np.int64)
        worst = 0.0
        for markers, heater, m, h in self._pending:
            _, m64, h64 = self._shadow.update_many(zero, markers[None], heater)
            worst = max(worst, float(np.max(np.abs(m - m64[0]))), float(np.max(np.abs(h - h64[0]))))
            self.checks += 1
            self._left -= 1
        self._pending.clear()
        self.worst_mm = max(self.worst_mm, worst)
        if worst > self.tolerance_mm:
            self.stream.use_precision("float64")
            self.fallbacks += 1
            self._shadow = None
            return True
        if self._left <= 0:
            self._slot = -1
        return False


def serving_cost_us(model: Model, pouches: int = 200, threads: int = 1, frames: int = 2000,
                    precision: Precision = "auto") -> float:  # fmt: skip
    """Median µs per pouch-frame of :meth:`StreamingModel.update_many` at P = ``pouches``
    (one rig's tick per call, consecutive slots) on ``threads`` threads: what a model costs
    to serve on this machine, the kernel alone (no decoding or encoding of messages).

    Pouches at rest with a little noise; at least ``frames`` pouch-frames, in 5 rounds.
    """
    est = StreamingModel(model, pouches, precision, threads=threads)
    est.warm()
    rng = np.random.default_rng(0)
    rest = np.asarray(model.encoding.rest).reshape(5, 3)
    calls = max(5, -(-frames // pouches))
    markers = rest + rng.normal(0, 0.2, (calls, pouches, 5, 3))
    heater = np.zeros(pouches)
    slots = np.arange(pouches, dtype=np.int64)

    rounds = []
    for _ in range(5):
        t0 = time.perf_counter_ns()
        for i in range(calls):
            est.update_many(slots, markers[i], heater)
        rounds.append((time.perf_counter_ns() - t0) / (calls * pouches) / 1e3)
    return float(np.median(rounds))
