"""The per-frame path: frames of many pouches in, predictions out, in one Numba call per batch.

:class:`StreamingModel` keeps every pouch's reservoir state and pose in preallocated
arrays and, for a batch of P frames (a rig's tick, or frames that arrived together; one
frame is a batch of one), runs three phases: per pouch, to its local frame, encode and
step the reservoir with the very kernel ``Reservoir.run`` uses (so the states are bit for
bit the batch path's); the readout of the whole batch (:mod:`.fma`: W_out read once per
tile of pouches, each output the same chain of operations whatever the batch; a
reduced-rank readout is two such products, through its modes); per pouch,
decode back to capture coordinates and heights. A pouch's estimate does not depend on the
batch it is in, bit for bit, so live, replay and offline agree.
"""

from __future__ import annotations

from typing import Literal

import numba as nb
import numpy as np

from .fma import TILE_ROWS, readout_rows, readout_rows_parallel, tile_width
from .geometry import height
from .model import Model
from .readout import N_COORDS
from .reservoir import advance

__all__ = ["DEFAULT_TOLERANCE_MM", "Precision", "StreamingModel", "readout_bounds_mm"]

DEFAULT_TOLERANCE_MM = 0.05
"""Worst-case error a reduced-precision readout may add, mm: a quarter of the capture noise.

The bound assumes every rounding error lines up; measured errors are ~10⁴ times smaller.
"""


Precision = Literal["auto", "float32", "mixed", "float64"]


_DTYPES = {"float32": (np.float32, np.float32), "mixed": (np.float32, np.float64),
           "float64": (np.float64, np.float64)}  # fmt: skip
"""W_out storage and readout arithmetic of each precision, fastest first."""


def readout_bounds_mm(model: Model) -> dict[str, float]:
    """Worst-case error (mm) each precision can add to any predicted coordinate.

    Rigorous for states in [-1, 1] (every variant's are) and any summation order:
    per output, Σ|w − w̃| from rounding W_out to w̃ plus (u + γ_F) Σ|w̃| from rounding
    the states and summing F terms (γ_F = F·u / (1 − F·u), u the unit roundoff),
    times the output's scale, times √3 for the rotation back to capture coordinates.
    A reduced-rank readout's two products: :func:`_factored_errors`.
    A direct-input readout's inputs are unbounded, so only "float64" is safe for it.
    """
    scale = np.tile(model.encoding.scale[:N_COORDS], len(model.horizons))
    bounds = {}
    for name, (store, arith) in _DTYPES.items():
        if name == "float64":
            bounds[name] = 0.0  # the reference itself
            continue
        if model.direct_input:
            bounds[name] = float("inf")
            continue
        u = np.finfo(arith).eps / 2
        if model.readout_rank:
            err = _factored_errors(*model.readout_factors, store, u)
        else:
            err = _product_errors(model.w_out, store, u)
        bounds[name] = float(np.sqrt(3.0) * np.max(err * scale))
    return bounds


def _product_errors(w: np.ndarray, store: type, u: float) -> np.ndarray:
    """Error bound per column of features (|f| ≤ 1) · w, w stored in ``store``, roundoff u."""
    gamma = len(w) * u / (1 - len(w) * u)
    w_t = w.astype(store).astype(np.float64)
    return np.abs(w - w_t).sum(axis=0) + (u + gamma) * np.abs(w_t).sum(axis=0)


def _factored_errors(left: np.ndarray, right: np.ndarray, store: type, u: float) -> np.ndarray:
    """The bound of :func:`readout_bounds_mm` through the modes: h = f · left, y = h · right.

    |h_k| ≤ a_k = Σ|left_k| with error e_k (:func:`_product_errors`); then per output
    Σ e_k |r̃_k| + Σ a_k |r_k − r̃_k| + γ_m Σ (a_k + e_k) |r̃_k| over the m rows of right
    (h is already in the arithmetic's precision: nothing more to round).
    """
    e = _product_errors(left, store, u)
    a = np.abs(left).sum(axis=0)
    m = len(right)
    gamma = m * u / (1 - m * u)
    r_t = right.astype(store).astype(np.float64)
    return e @ np.abs(r_t) + a @ np.abs(right - r_t) + gamma * (a + e) @ np.abs(r_t)


_PARALLEL_FROM = 32
"""Smaller batches run on one thread even when more are allowed: less than a parallel
region's start-up to share."""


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
def _step_one(
    kind, w_in, aux, params, scale, ring, t, pose, rest_l, slot, markers, heater, u, z, feat
):  # fmt: skip
    """Encode one frame into the local frame, step its slot, gather [x, (u,) 1] into feat."""
    n, n_f = ring.shape[2], feat.shape[0]
    rot, org = pose[slot, :3], pose[slot, 3]
    for i in range(5):
        for a in range(3):
            s = 0.0
            for c in range(3):
                s += (markers[i, c] - org[c]) * rot[a, c]
            u[3 * i + a] = (s - rest_l[slot, 3 * i + a]) / scale[3 * i + a]
    if w_in.shape[0] > N_COORDS:
        u[N_COORDS] = heater / scale[N_COORDS]
    state = ring[slot, advance(kind, w_in, aux, params, u, ring, t, slot, z)]
    for j in range(n):
        feat[j] = state[j]
    for d in range(n_f - n - 1):
        feat[n + d] = u[d]
    feat[n_f - 1] = 1.0


@nb.njit(cache=True, error_model="numpy")
def _decode_one(y, scale, pose, rest_l, rest_h, slot, out_m, out_h):
    """Outputs y (n_h · 15) → markers (n_h, 5, 3) in capture coordinates and their heights."""
    rot, org = pose[slot, :3], pose[slot, 3]
    for h in range(out_h.shape[0]):
        m = out_m[h]
        for k in range(5):
            for a in range(3):
                e = 3 * k + a
                m[k, a] = y[N_COORDS * h + e] * scale[e] + rest_l[slot, e]
        # The height in the local frame, whose z is the inflation side whatever the corners'
        # winding (a mirrored pouch's frame is a reflection): its sign follows the pouch.
        out_h[h] = height(m, rest_h[slot])
        for k in range(5):
            l0, l1, l2 = m[k, 0], m[k, 1], m[k, 2]
            for c in range(3):
                m[k, c] = org[c] + l0 * rot[0, c] + l1 * rot[1, c] + l2 * rot[2, c]


@nb.njit(cache=True)
def _readout(x, w_out, right, h, y, n):
    """y[:n] ← x[:n] · w_out; through the modes when ``right`` has rows (a reduced-rank
    readout: w_out is its left factor, h ← x · w_out, y ← h · right)."""
    if right.shape[0] == 0:
        readout_rows(x, w_out, y, n)
    else:
        readout_rows(x, w_out, h, n)
        readout_rows(h, right, y, n)


@nb.njit(cache=True)
def _readout_parallel(x, w_out, right, h, y, n):
    """:func:`_readout` on the threads."""
    if right.shape[0] == 0:
        readout_rows_parallel(x, w_out, y, n)
    else:
        readout_rows_parallel(x, w_out, h, n)
        readout_rows_parallel(h, right, y, n)


@nb.njit(cache=True, error_model="numpy")
def _update_many(
    kind, w_in, aux, params, w_out, right, scale, ring, t, pose, rest_l, rest_h, z, u, x, h, y,
    rows, slots, markers, heater, ok, out_m, out_h,
):  # fmt: skip
    """P = len(slots) frames, one per slot (a slot twice: two frames, in order).

    Return −1, or the index of the first slot out of range (and then nothing changed).
    Refused frames (a coordinate or the heater not finite) get ok False and NaN outputs
    and leave their slot as it was. Per pouch the same arithmetic whatever the batch, for
    the readout's summation order (:func:`_fma_tile`). Scratch: z (N,), u (D,), x (≥ P, F)
    features in the readout's dtype, h (≥ P, modes padded; no columns for a full
    readout), y (≥ P, K padded), rows (≥ P,) int64.
    """
    bad = _first_bad_slot(slots, t.shape[0])
    if bad >= 0:
        return bad
    q = _admit(markers, heater, ok, out_m, out_h, rows)
    for i in range(q):
        p = rows[i]
        _step_one(kind, w_in, aux, params, scale, ring, t, pose, rest_l, slots[p], markers[p],
                  heater[p], u, z, x[i])  # fmt: skip
    _readout(x, w_out, right, h, y, q)
    for i in range(q):
        p = rows[i]
        _decode_one(y[i], scale, pose, rest_l, rest_h, slots[p], out_m[p], out_h[p])
    return -1


@nb.njit(cache=True, error_model="numpy", parallel=True)
def _update_many_parallel(
    kind, w_in, aux, params, w_out, right, scale, ring, t, pose, rest_l, rest_h, z, u, x, h, y,
    rows, slots, markers, heater, ok, out_m, out_h,
):  # fmt: skip
    """:func:`_update_many` on len(z) threads; z (threads, N) and u (threads, D).

    Thread k steps the slots ≡ k (mod threads), each slot's frames in order, so the
    arithmetic, and every bit of the result, is the single thread's.
    """
    bad = _first_bad_slot(slots, t.shape[0])
    if bad >= 0:
        return bad
    q = _admit(markers, heater, ok, out_m, out_h, rows)
    lanes = z.shape[0]
    for lane in nb.prange(lanes):
        for i in range(q):
            p = rows[i]
            if slots[p] % lanes == lane:
                _step_one(kind, w_in, aux, params, scale, ring, t, pose, rest_l, slots[p],
                          markers[p], heater[p], u[lane], z[lane], x[i])  # fmt: skip
    _readout_parallel(x, w_out, right, h, y, q)
    for i in nb.prange(q):
        p = rows[i]
        _decode_one(y[i], scale, pose, rest_l, rest_h, slots[p], out_m[p], out_h[p])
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


class StreamingModel:
    """Per-frame predictions for up to ``capacity`` pouches, one slot each, any number per call.

    ``reset(slot, rot, origin, rest_height_mm, rest_local)`` starts a pouch at its pose;
    ``update_many(slots, markers, heater)`` consumes a batch of frames, ``update`` one (a
    batch of one: the same code). The returned arrays are views of this model's output
    buffers: read (or copy) them before the next call.

    ``precision``: "float32" stores W_out and sums in float32, "mixed" stores float32 and
    sums in float64, "float64" is exact; "auto" takes the fastest whose rigorous bound
    (:func:`readout_bounds_mm`) is within ``tolerance_mm``.
    Batched, W_out's bytes are shared by the batch, so the arithmetic sets the speed:
    float32 does twice the multiply-adds per instruction, mixed no faster than float64.

    ``threads`` > 1 steps, reads out and decodes on that many Numba threads, with the
    same bits as one thread (a slot's frames stay on one thread, in order).
    """

    def __init__(
        self,
        model: Model,
        capacity: int,
        precision: Precision = "auto",
        tolerance_mm: float = DEFAULT_TOLERANCE_MM,
        max_batch: int | None = None,
        threads: int = 1,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be ≥ 1, got {capacity}")
        if not 1 <= threads <= nb.config.NUMBA_NUM_THREADS:
            raise ValueError(f"threads must be in [1, {nb.config.NUMBA_NUM_THREADS}]")
        self.threads = threads
        res = model.reservoir
        self.model = model
        self.capacity = capacity
        self.max_batch = capacity if max_batch is None else max_batch
        """Frames per ``update_many`` call at most (the scratch is sized for it)."""
        self.states = res.new_states(capacity)
        self.poses = np.zeros((capacity, 4, 3))
        self.poses[:, :3] = np.eye(3)
        self.rest_heights = np.full(capacity, float(model.rest_height_mm))
        self.rest_locals = np.tile(np.asarray(model.encoding.rest, dtype=np.float64), (capacity, 1))
        self.bounds_mm = readout_bounds_mm(model)
        if precision == "auto":
            precision = next(p for p, b in self.bounds_mm.items() if b <= tolerance_mm)
        if precision not in _DTYPES:
            raise ValueError(f"precision must be auto, float32, mixed or float64, not {precision}")
        self.precision = precision
        store, arith = _DTYPES[precision]
        n_f, k = model.w_out.shape
        width = tile_width(arith)
        kp = -(-k // width) * width
        if model.readout_rank:  # the left factor in W_out's place, then [modes, 1] · right
            left, right = model.readout_factors
            mp = -(-len(right) // width) * width
            self._w_out = _aligned((n_f, mp), store)
            self._w_out[:, : len(right)] = left
            self._right = _aligned((mp, kp), store)
            self._right[: len(right), :k] = right
        else:
            self._w_out = _aligned((n_f, kp), store)
            self._w_out[:, :k] = model.w_out
            self._right = _aligned((0, kp), store)
        enc = model.encoding
        self._scale = np.asarray([*enc.scale[:N_COORDS], enc.heater_scale], dtype=np.float64)
        n_h = len(model.horizons)
        self._outputs = (np.zeros(self.max_batch, dtype=bool),
                         np.full((self.max_batch, n_h, 5, 3), np.nan),
                         np.full((self.max_batch, n_h), np.nan))  # fmt: skip
        """ok, predicted markers in capture coordinates, heights above the rest height."""
        self._views: dict[int, tuple[np.ndarray, ...]] = {}
        self.weight_bytes = res.w_kernel.nbytes + self._w_out.nbytes + self._right.nbytes
        """Bytes of W_in and W_out (padded) a batch reads from memory, whatever its size."""
        self._model_args = (*res.kernel_args, self._w_out, self._right, self._scale)
        self._serial, self._parallel = self._bind(
            self.states, self.poses, self.rest_locals, self.rest_heights, self.max_batch
        )
        self._one = (np.zeros(1, dtype=np.int64), np.zeros((1, 5, 3)), np.zeros(1))

    def _bind(self, states, poses, rest_l, rest_h, rows: int) -> tuple[tuple, tuple]:
        """The kernels' arguments but the frames: for one thread, and for ``threads``.

        Scratch: z (N,) and u (D,) per thread, features (rows, F), modes (rows, modes
        padded), outputs (rows, K padded), row map (rows,).
        """
        res, n_f, (modes, kp) = self.model.reservoir, len(self._w_out), self._right.shape
        arith = _DTYPES[self.precision][1]
        z, u = np.zeros((self.threads, res.n_units)), np.zeros((self.threads, res.n_inputs))
        rest = (_aligned((rows, n_f), arith), _aligned((rows, modes), arith),
                _aligned((rows, kp), arith), np.zeros(rows, dtype=np.int64))  # fmt: skip
        bound = (*self._model_args, states.ring, states.t, poses, rest_l, rest_h)
        return (*bound, z[0], u[0], *rest), (*bound, z, u, *rest)

    def _run(self, args: tuple, parallel: tuple, slots, markers, heater, outputs) -> int:
        """The kernel for this batch: on ``threads`` threads when it is large enough."""
        if self.threads > 1 and len(slots) >= _PARALLEL_FROM:
            nb.set_num_threads(self.threads)  # a per-thread setting: the caller's
            return _update_many_parallel(*parallel, slots, markers, heater, *outputs)
        return _update_many(*args, slots, markers, heater, *outputs)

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
        self.model.reservoir.reset(self.states, slot)
        self.poses[slot, :3] = rot
        self.poses[slot, 3] = origin
        self.rest_heights[slot] = rest
        self.rest_locals[slot] = local

    def frames(self, slot: int) -> int:
        """Frames consumed by ``slot`` since its reset (for a warming-up flag)."""
        return int(self.states.t[slot])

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
        bad = self._run(self._serial, self._parallel, slots, markers, heater, self._outputs)
        if bad >= 0:
            raise IndexError(f"slot {slots[bad]} out of range for {self.capacity} slots")
        views = self._views.get(n)
        if views is None:
            views = self._views[n] = tuple(a[:n] for a in self._outputs)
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

        A batch of one and one that fills a register tile and leaves a remainder, with a
        refused frame, for τ + 1 steps (past the ring's first lap).
        """
        res = self.model.reservoir
        n = TILE_ROWS + 1 if self.threads == 1 else _PARALLEL_FROM + 1
        states = res.new_states(n)
        poses = np.zeros((n, 4, 3))
        poses[:, :3] = np.eye(3)
        rest = np.asarray(self.model.encoding.rest).reshape(5, 3)
        markers = np.broadcast_to(rest, (n, 5, 3)).copy()
        markers[-1, 0, 0] = np.nan
        n_h = len(self.model.horizons)
        outs = (np.zeros(n, dtype=bool), np.zeros((n, n_h, 5, 3)), np.zeros((n, n_h)))
        args = self._bind(states, poses, np.tile(rest.reshape(-1), (n, 1)), np.zeros(n), n)
        slots = np.arange(n, dtype=np.int64)
        for _ in range(res.spec.tau + 1):
            self._run(*args, slots[:1], markers[:1], np.zeros(1), tuple(o[:1] for o in outs))
            self._run(*args, slots, markers, np.zeros(n), outs)

    # ---- learning while serving (estimation/adapt.py) ---------------------------------------

    def features(self) -> tuple[np.ndarray, np.ndarray]:
        """The last call's features [x, (u,) 1] (rows, F) and, for a reduced-rank readout, its
        modes [h, 1] (rows, modes padded; no columns otherwise), in the readout's dtype: row i
        is the i-th frame the call admitted. Views of scratch, overwritten by the next call."""
        x, h = self._serial[-4], self._serial[-3]
        return x, h

    def with_readout(self, model: Model) -> StreamingModel:
        """A stream serving ``model``'s readout over this stream's pouches, their state shared
        (not copied, not restarted): swap it in for this one between two calls.

        ``model`` must have this model's reservoir, encoding and horizons (a readout adapted
        to it); the precision stays this stream's.
        """
        old = self.model
        if (model.spec != old.spec or model.encoding != old.encoding
                or model.horizons != old.horizons or model.direct_input != old.direct_input
                or not np.array_equal(model.w_in, old.w_in)):  # fmt: skip
            raise ValueError("with_readout takes a model of the same reservoir, encoding and "
                             "horizons")  # fmt: skip
        new = StreamingModel(model, self.capacity, self.precision, max_batch=self.max_batch,
                             threads=self.threads)  # fmt: skip
        new.states, new.poses = self.states, self.poses
        new.rest_heights, new.rest_locals = self.rest_heights, self.rest_locals
        new._serial, new._parallel = new._bind(
            new.states, new.poses, new.rest_locals, new.rest_heights, new.max_batch
        )
        return new
