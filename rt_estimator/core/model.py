"""The model file, and the per-frame estimator that serves it.

A :class:`Model` is everything needed to turn marker frames into predictions: the
reservoir (spec and W_in), the input encoding, the horizons, the readout W_out,
the pouch's rest height and geometry, plus where it came from and how well it did.

On disk it is a ``.npz`` archive: the arrays stored plainly, and one ``header``
entry holding JSON (format name, version and everything that is not an array).
It loads with ``allow_pickle=False``; a file that is not a readable archive, has
no valid header, is of another format version or whose arrays do not fit the
header raises :class:`ModelError`, which says which. Files are written to a
temporary name and renamed, so a reader never sees half a model.

:class:`StreamingEstimator` keeps per-pouch reservoir state and pouch poses in
preallocated arrays and does the whole per-frame path — to the local frame,
encode, reservoir step, readout, decode, back to capture coordinates, heights —
in one Numba call (:func:`_update`). It is the latency path of the daemon. Predicted
heights are above each slot's rest height, which ``reset`` sets per pouch.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import os
import zipfile
from functools import cached_property
from pathlib import Path
from typing import Any, Literal

import msgspec
import numba as nb
import numpy as np

from .geometry import PAPER_POUCH, PouchGeometry, height
from .readout import N_COORDS, InputEncoding, _readout, readout_rows
from .reservoir import Reservoir, ReservoirSpec, _advance, _copy

__all__ = [
    "DEFAULT_TOLERANCE_MM",
    "FORMAT",
    "VERSION",
    "Model",
    "ModelError",
    "Precision",
    "StreamingEstimator",
    "load_model",
    "readout_bounds_mm",
    "save_model",
]

FORMAT = "rt-estimator-model"
VERSION = 1

DEFAULT_TOLERANCE_MM = 0.05
"""Worst-case error a reduced-precision readout may add, mm: a quarter of the capture noise.

The bound assumes every rounding error lines up; measured errors are ~10⁴ times smaller.
"""

Precision = Literal["auto", "float32", "mixed", "float64"]
_DTYPES = {"float32": (np.float32, np.float32), "mixed": (np.float32, np.float64),
           "float64": (np.float64, np.float64)}  # fmt: skip
"""W_out storage and readout arithmetic of each precision, fastest first."""


class ModelError(ValueError):
    """A model that cannot be used: the message says which file and what is wrong."""


class _Header(msgspec.Struct, kw_only=True, frozen=True):
    format: str
    version: int
    model_id: str
    spec: ReservoirSpec
    encoding: InputEncoding
    horizons: tuple[int, ...]
    fps: float
    washout: int
    direct_input: bool
    rest_height_mm: float
    geometry: PouchGeometry
    provenance: dict[str, Any]
    metrics: dict[str, Any]


@dataclasses.dataclass(frozen=True, eq=False)
class Model:
    """A trained estimator. Dimensions are checked on construction (:class:`ModelError`)."""

    spec: ReservoirSpec
    w_in: np.ndarray
    """(D, N) input weights."""
    encoding: InputEncoding
    horizons: tuple[int, ...]
    """Prediction horizons in frames."""
    w_out: np.ndarray
    """(F, 15·n_h) readout of features [x, (u,) 1]: F = N (+ D with ``direct_input``) + 1."""
    fps: float = 120.0
    washout: int = 100
    """Frames after a reset before the estimates count (as in training)."""
    direct_input: bool = False
    rest_height_mm: float = 0.0
    geometry: PouchGeometry = PAPER_POUCH
    provenance: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Recordings, frame counts, date: where the training data came from."""
    metrics: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        # A model is immutable: keep read-only float64 copies of the weights.
        for name in ("w_in", "w_out"):
            try:
                a = np.array(getattr(self, name), dtype=np.float64)
            except (TypeError, ValueError) as e:
                raise ModelError(f"{name} is not a numeric array ({e})") from e
            if not np.all(np.isfinite(a)):
                raise ModelError(f"{name} has non-finite values")
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        if any(h != int(h) for h in self.horizons):
            raise ModelError(f"horizons must be whole frames, got {self.horizons}")
        object.__setattr__(self, "horizons", tuple(int(h) for h in self.horizons))
        d, n = self.encoding.n_inputs, self.spec.n_units
        w_in, w_out = self.w_in, self.w_out
        if w_in.shape != (d, n):
            raise ModelError(
                f"W_in is {w_in.shape}, but the encoding has {d} inputs and the "
                f"reservoir {n} units: expected {(d, n)}"
            )
        want = (readout_rows(n, d, self.direct_input), N_COORDS * len(self.horizons))
        if w_out.shape != want:
            raise ModelError(
                f"W_out is {w_out.shape}, expected {want} for {n} units"
                f"{f' + {d} direct inputs' if self.direct_input else ''} + bias and "
                f"{len(self.horizons)} horizons × {N_COORDS} coordinates"
            )
        if not self.horizons or min(self.horizons) < 0:
            raise ModelError(f"horizons must be ≥ 0 frames, got {self.horizons}")
        if not (self.fps > 0 and self.washout >= 0 and np.isfinite(self.rest_height_mm)):
            raise ModelError("fps must be > 0, washout ≥ 0 and rest_height_mm finite")

    @cached_property
    def model_id(self) -> str:
        """Short hash of everything that determines the estimates (not provenance, metrics)."""
        predictor = msgspec.structs.replace(self._header(""), provenance={}, metrics={})
        h = hashlib.sha256(msgspec.json.encode(predictor))
        for a in (self.w_in, self.w_out):
            h.update(a.tobytes())
        return h.hexdigest()[:12]

    @property
    def horizons_s(self) -> tuple[float, ...]:
        return tuple(h / self.fps for h in self.horizons)

    @cached_property
    def reservoir(self) -> Reservoir:
        return Reservoir(self.spec, self.w_in)

    def replace(self, **changes: Any) -> Model:
        """A copy with some fields changed (e.g. ``metrics`` after an evaluation)."""
        return dataclasses.replace(self, **changes)

    def streaming(self, capacity: int, precision: Precision = "auto") -> StreamingEstimator:
        """A per-frame estimator for up to ``capacity`` pouches (:class:`StreamingEstimator`)."""
        return StreamingEstimator(self, capacity, precision)

    def _header(self, model_id: str) -> _Header:
        return _Header(
            format=FORMAT,
            version=VERSION,
            model_id=model_id,
            spec=self.spec,
            encoding=self.encoding,
            horizons=self.horizons,
            fps=self.fps,
            washout=self.washout,
            direct_input=self.direct_input,
            rest_height_mm=self.rest_height_mm,
            geometry=self.geometry,
            provenance=self.provenance,
            metrics=self.metrics,
        )


def save_model(path: str | os.PathLike, model: Model) -> Path:
    """Write ``model`` to ``path`` (a ``.npz``), atomically; return the path."""
    path = Path(path)
    header = msgspec.json.encode(model._header(model.model_id)).decode()
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, header=np.array(header), w_in=model.w_in, w_out=model.w_out)
    os.replace(tmp, path)
    return path


def load_model(path: str | os.PathLike) -> Model:
    """Read a model file; raise :class:`ModelError` saying what is wrong if it cannot be used."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: not a file")
    try:
        with np.load(path, allow_pickle=False) as z:
            entries = {k: z[k] for k in ("header", "w_in", "w_out") if k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as e:
        raise ModelError(f"{path}: not a readable model archive ({e})") from e
    missing = {"header", "w_in", "w_out"} - entries.keys()
    if missing:
        raise ModelError(f"{path}: missing {', '.join(sorted(missing))}")
    try:
        raw = msgspec.json.decode(str(entries["header"]))
    except (msgspec.DecodeError, ValueError, RecursionError) as e:
        raise ModelError(f"{path}: header is not JSON ({e})") from e
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise ModelError(f"{path}: not an {FORMAT} file")
    if raw.get("version") != VERSION:
        raise ModelError(
            f"{path}: model format version {raw.get('version')!r}; this rt_estimator reads "
            f"version {VERSION}"
        )
    try:
        hdr = msgspec.convert(raw, _Header)
    except (msgspec.ValidationError, ValueError) as e:
        raise ModelError(f"{path}: invalid header ({e})") from e
    try:
        model = Model(
            spec=hdr.spec,
            w_in=entries["w_in"],
            encoding=hdr.encoding,
            horizons=hdr.horizons,
            w_out=entries["w_out"],
            fps=hdr.fps,
            washout=hdr.washout,
            direct_input=hdr.direct_input,
            rest_height_mm=hdr.rest_height_mm,
            geometry=hdr.geometry,
            provenance=hdr.provenance,
            metrics=hdr.metrics,
        )
    except ModelError as e:
        raise ModelError(f"{path}: {e}") from e
    if model.model_id != hdr.model_id:
        raise ModelError(
            f"{path}: content does not match its model_id {hdr.model_id} (edited or corrupted)"
        )
    return model


# --- the per-frame path ---------------------------------------------------------------------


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
    r = _advance(kind, w_in, aux, params, u, ring, t, slot, z)
    nu = w_out_t.shape[1] - n - 1
    _copy(ring[slot, r], feat[:n])
    _copy(u[:nu], feat[n : n + nu])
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


class StreamingEstimator:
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


def readout_bounds_mm(model: Model) -> dict[str, float]:
    """Worst-case error (mm) each precision can add to any predicted coordinate.

    Rigorous for states in [-1, 1] (every variant's are) and any summation order:
    per output, Σ|w − w̃| from rounding W_out to w̃ plus (u + γ_F) Σ|w̃| from rounding
    the states and summing F terms (γ_F = F·u / (1 − F·u), u the unit roundoff),
    times the output's scale, times √3 for the rotation back to capture coordinates.
    A direct-input readout's inputs are unbounded, so only "float64" is safe for it.
    """
    w = model.w_out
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
        gamma = len(w) * u / (1 - len(w) * u)
        w_t = w.astype(store).astype(np.float64)
        err = np.abs(w - w_t).sum(axis=0) + (u + gamma) * np.abs(w_t).sum(axis=0)
        bounds[name] = float(np.sqrt(3.0) * np.max(err * scale))
    return bounds
