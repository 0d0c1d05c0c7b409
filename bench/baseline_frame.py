"""The frame path before batching, kept as a baseline for ``bench_step.py`` (not in the package).

One Numba call per pouch-frame (``_update``), its own pass over W_out each time
(``_readout``, four outputs per pass, fastmath): what the daemon ran until the batched
kernel (``rt_estimator/core/streaming.py``) replaced it.
"""

from __future__ import annotations

import functools

import numba as nb
import numpy as np

from rt_estimator.core.geometry import height
from rt_estimator.core.model import Model
from rt_estimator.core.readout import N_COORDS
from rt_estimator.core.reservoir import advance, copy_into
from rt_estimator.core.streaming import DEFAULT_TOLERANCE_MM, Precision, readout_bounds_mm

__all__ = ["PerFrameEstimator", "_update"]


@nb.njit(cache=True, error_model="numpy", fastmath=True)
def _readout(x, u, w_t, y):
    """y ← [x, u, 1] · W_out, W_out given transposed (K, F); u may be empty.

    Sums are in the dtype of x (pass float32 x and W for the fast path); four outputs
    per pass over x, so x is read K/4 times from L1 and W_out once.
    """
    n, nu, k = x.shape[0], w_t.shape[1] - x.shape[0] - 1, w_t.shape[0]
    for c in range(0, k, 4):
        last = k - 1
        r0, r1, r2, r3 = w_t[c], w_t[min(c + 1, last)], w_t[min(c + 2, last)], w_t[min(c + 3, last)]
        s0 = s1 = s2 = s3 = x.dtype.type(0)
        for j in range(n):
            xj = x[j]
            s0 += xj * r0[j]
            s1 += xj * r1[j]
            s2 += xj * r2[j]
            s3 += xj * r3[j]
        for d in range(nu):
            ud = u[d]
            s0 += ud * r0[n + d]
            s1 += ud * r1[n + d]
            s2 += ud * r2[n + d]
            s3 += ud * r3[n + d]
        for i, s in enumerate((s0 + r0[-1], s1 + r1[-1], s2 + r2[-1], s3 + r3[-1])):
            if c + i < k:
                y[c + i] = s


_DTYPES = {"float32": (np.float32, np.float32), "mixed": (np.float32, np.float64),
           "float64": (np.float64, np.float64)}  # fmt: skip
"""W_out storage and readout arithmetic of each precision, fastest first."""


@nb.njit(cache=True, error_model="numpy")
def _update(
    kind, w_in, aux, params, w_out_t, scale, ring, t, pose, rest_l, rest_h, work, feat, slot,
    markers, heater,
):  # fmt: skip
    """One frame of one pouch; False (and nothing changed) if a coordinate is not finite.

    scale (16,) of the encoding, the heater's last; pose[slot] = (R rows, origin) (4, 3);
    rest_l[slot] (15,) the pouch's local rest pose and rest_h[slot] its rest height;
    work = (z (N), u (D), y (K), predicted markers (K = n_h·15), their heights (n_h));
    feat: the readout's features (N + D) in the dtype of its sums. Every array is an
    argument, preallocated: the frame allocates nothing.
    """
    for i in range(5):
        for c in range(3):
            if not np.isfinite(markers[i, c]):
                return False
    if not np.isfinite(heater):
        return False
    n, dim, k = ring.shape[2], w_in.shape[0], w_out_t.shape[0]
    n_h = k // N_COORDS
    z, u, y = work[:n], work[n : n + dim], work[n + dim : n + dim + k]
    out_m = work[n + dim + k : n + dim + 2 * k].reshape(n_h, 5, 3)
    out_h = work[n + dim + 2 * k : n + dim + 2 * k + n_h]
    rot, org = pose[slot, :3], pose[slot, 3]
    for i in range(5):
        for a in range(3):
            s = 0.0
            for c in range(3):
                s += (markers[i, c] - org[c]) * rot[a, c]
            u[3 * i + a] = (s - rest_l[slot, 3 * i + a]) / scale[3 * i + a]
    if dim > N_COORDS:
        u[N_COORDS] = heater / scale[N_COORDS]
    r = advance(kind, w_in, aux, params, u, ring, t, slot, z)
    nu = w_out_t.shape[1] - n - 1
    copy_into(ring[slot, r], feat[:n])
    copy_into(u[:nu], feat[n : n + nu])
    _readout(feat[:n], feat[n : n + nu], w_out_t, y)
    for h in range(n_h):
        p = out_m[h]
        for i in range(5):
            for c in range(3):
                s = org[c]
                for a in range(3):
                    m = 3 * i + a
                    s += (y[N_COORDS * h + m] * scale[m] + rest_l[slot, m]) * rot[a, c]
                p[i, c] = s
        out_h[h] = height(p, rest_h[slot])
    return True


class PerFrameEstimator:
    """Per-frame predictions for up to ``capacity`` pouches, one slot each (filterpy-style).

    ``reset(slot, rot, origin, rest_height_mm)`` starts a pouch at its pose;
    ``update(slot, markers, heater)`` consumes one frame and returns the predictions.
    The returned arrays are this estimator's output buffers: read (or copy) them
    before the next update.

    ``precision``: all of W_out is read from memory every frame, so its bytes set
    the speed. "float32" stores it and sums in float32, "mixed" stores float32 and
    sums in float64, "float64" is exact. "auto" takes the fastest whose rigorous
    worst-case error bound (:func:`readout_bounds_mm`) is within ``tolerance_mm``.
    """

    def __init__(
        self,
        model: Model,
        capacity: int,
        precision: Precision = "auto",
        tolerance_mm: float = DEFAULT_TOLERANCE_MM,
    ) -> None:
        res = model.reservoir
        self.model = model
        self.capacity = capacity
        self.states = res.new_states(capacity)
        self.poses = np.zeros((capacity, 4, 3))
        self.poses[:, :3] = np.eye(3)
        self.rest_heights = np.full(capacity, float(model.rest_height_mm))
        self.rest_locals = np.tile(np.asarray(model.encoding.rest, dtype=np.float64), (capacity, 1))
        self.bounds_mm = readout_bounds_mm(model)
        if precision == "auto":
            precision = next(p for p, b in self.bounds_mm.items() if b <= tolerance_mm)
        self.precision = precision
        store, arith = _DTYPES[precision]
        w_t = np.ascontiguousarray(model.w_out.T, dtype=store)
        enc = model.encoding
        self._scale = np.asarray([*enc.scale[:N_COORDS], enc.heater_scale], dtype=np.float64)
        k, n_h = w_t.shape[0], len(model.horizons)
        self._work = np.zeros(res.n_units + res.n_inputs + 2 * k + n_h)
        outputs = self._work[res.n_units + res.n_inputs + k :]
        self.markers = outputs[:k].reshape(n_h, 5, 3)
        """Predicted markers (n_h, 5, 3) in capture coordinates, per horizon (a view)."""
        self.heights = outputs[k:]
        """Predicted centre heights above the slot's rest height (n_h,), mm (a view)."""
        self._feat = np.empty(res.n_units + res.n_inputs, dtype=arith)
        self.weight_bytes = res.w_kernel.nbytes + w_t.nbytes
        """Bytes of W_in and W_out read per frame (the rest of the frame stays in L1)."""
        self._model_args = (*res.kernel_args, w_t, self._scale)
        # Everything but (slot, markers, heater) is bound once: the frame pays for no lookups.
        self._step = functools.partial(
            _update,
            *self._model_args,
            self.states.ring,
            self.states.t,
            self.poses,
            self.rest_locals,
            self.rest_heights,
            self._work,
            self._feat,
        )

    def reset(
        self,
        slot: int,
        rot: np.ndarray | None = None,
        origin: np.ndarray | None = None,
        rest_height_mm: float | None = None,
        rest_local: np.ndarray | None = None,
    ) -> None:
        """Start ``slot`` afresh (x0) for a pouch with its local frame and rest pose.

        All four come from :func:`rt_estimator.geometry.calibrate` on the pouch's rest
        frames: (rot, origin) its local frame, its rest height, and its markers at rest
        in the local frame (5, 3), from which inputs are measured. Defaults: the
        capture frame itself, and the model's rest height and rest pose.
        """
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

    def update(
        self, slot: int, markers: np.ndarray, heater: float = 0.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """Consume one frame (5, 3) float64 of capture coordinates; return (markers, heights).

        A frame of another shape, or with NaN or inf (or such a heater value), is
        refused with ``ValueError`` and changes nothing. Another dtype or memory
        layout works, but costs one compilation the first time.
        """
        if markers.shape != (5, 3):
            raise ValueError(f"markers must be (5, 3), got {markers.shape}")
        if not 0 <= slot < self.capacity:
            raise IndexError(f"slot {slot} out of range for {self.capacity} slots")
        if not self._step(slot, markers, heater):
            raise ValueError("markers and heater must be finite (fill occluded markers first)")
        return self.markers, self.heights

    def warm(self) -> None:
        """Compile (or load) and run every kernel once, on scratch state."""
        res = self.model.reservoir
        states = res.new_states(1)
        poses = np.zeros((1, 4, 3))
        poses[0, :3] = np.eye(3)
        rest = np.asarray(self.model.encoding.rest).reshape(5, 3)
        scratch = (np.empty_like(a) for a in (self._work, self._feat))
        args = (*self._model_args, states.ring, states.t, poses, self.rest_locals[:1],
                self.rest_heights[:1], *scratch)  # fmt: skip
        for _ in range(res.spec.tau + 1):
            _update(*args, 0, rest, 0.0)
