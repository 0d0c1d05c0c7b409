"""A reservoir model of any inputs and any outputs: plain arrays in, predictions out, per frame.

The pouch model (:mod:`.model`, :mod:`.streaming`) is one use of the pieces this module
puts together: the reservoir kernels (:mod:`.reservoir`), the ridge accumulators and the
β selection (:mod:`.readout`), the readout kernel that makes every output one chain of
FMAs whatever the batch (:mod:`.fma`), and the model file family (:mod:`.model`). Here the
encoding is an affine map per input, u = (x − offset) / scale, and per output, y · scale +
offset, both learned from the training arrays; so 3 pressures in and a tip's (x, y) out
work as a pouch's 15 coordinates and heater do (:meth:`GenericModel.from_pouch` is the
pouch model seen this way, bit for bit).

Defaults scale with the frame rate: the reservoir's memory and the washout are set in
seconds (:func:`default_spec`), since a leak tuned at 120 Hz remembers ten times longer
at 12 Hz. ``run`` (offline) and :class:`GenericStreaming` (per frame, many streams) give
the same bits.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import os
from collections.abc import Callable, Sequence
from functools import cached_property
from pathlib import Path
from typing import Any, NamedTuple

import msgspec
import numba as nb
import numpy as np

from .fma import TILE_ROWS, readout_rows, tile_width
from .metrics import nrmse
from .model import (
    FORMAT,
    VERSION,
    Model,
    ModelArchive,
    ModelError,
    check_capacity,
    check_spec,
    content_id,
    header_type,
    write_archive,
)
from .readout import DEFAULT_BETAS, N_COORDS, RidgeAccumulator, select_beta, targets
from .readout import readout_rows as feature_rows
from .reservoir import Reservoir, ReservoirSpec, advance, input_weights, leak_for

__all__ = [
    "DEFAULT_MEMORY_S",
    "DEFAULT_WASHOUT_S",
    "KIND",
    "Evaluation",
    "GenericModel",
    "GenericStreaming",
    "default_spec",
    "evaluate",
    "fit",
    "load_generic",
    "save_generic",
]

log = logging.getLogger(__name__)

KIND = "generic"
"""The ``kind`` in a generic model file's header (pouch model files have none)."""

DEFAULT_MEMORY_S = 0.1
"""Memory of the default reservoir's leak, in seconds (:func:`default_spec`)."""

DEFAULT_WASHOUT_S = 1.0
"""Seconds after a reset before the outputs count, in training and in a stream's warm-up."""

_CHUNK = 4096
"""Frames run through the reservoir and the readout at a time, offline."""


def default_spec(
    fps: float, *, memory_s: float = DEFAULT_MEMORY_S, n_units: int = 1000, seed: int = 0
) -> ReservoirSpec:
    """The default reservoir at ``fps``: a leaky ESN whose leak keeps ``memory_s`` seconds.

    Measured on three soft arms (:mod:`..plant.soft_arm`) at 12 Hz and at 120 Hz
    (``bench/bench_generic.py``): a memory of 0.1 s is within 7 % of the best reservoir
    of each, where a leak fixed in frames is not: 1.0 is ×4.5 the best's error on one
    at 120 Hz, the spec's 0.02 (tuned at 120 Hz, 4 s at 12 Hz) ×2.8 on one at 12 Hz.
    A plant with slower dynamics or longer horizons may want more: ``fit(spec=[...])``
    tries several, e.g. ``default_spec(fps, memory_s=m)`` for m in (0.1, 0.3, 1.0).
    """
    return ReservoirSpec(variant="esn", n_units=n_units, seed=seed, leak=leak_for(memory_s, fps))


@dataclasses.dataclass(frozen=True, eq=False)
class GenericModel:
    """A trained reservoir model of D inputs and K outputs at each of its horizons.

    The readout sees [x, (u,) 1] and predicts every output H frames ahead for each H
    of ``horizons`` (0: the outputs now), in units scaled by ``output_scale``.
    Dimensions are checked on construction (:class:`..model.ModelError`).
    """

    spec: ReservoirSpec
    w_in: np.ndarray
    """(D, N) input weights."""
    w_out: np.ndarray
    """(F, K·n_h) readout of features [x, (u,) 1], one K-block per horizon."""
    input_offset: tuple[float, ...]
    input_scale: tuple[float, ...]
    """u = (x − input_offset) / input_scale, per input."""
    output_offset: tuple[float, ...]
    output_scale: tuple[float, ...]
    """outputs = readout · output_scale + output_offset, per output."""
    fps: float
    horizons: tuple[int, ...] = (0,)
    """Prediction horizons in frames."""
    washout: int = 0
    """Frames after a reset before the outputs count (as in training)."""
    direct_input: bool = False
    input_names: tuple[str, ...] = ()
    output_names: tuple[str, ...] = ()
    provenance: dict[str, Any] = dataclasses.field(default_factory=dict)
    metrics: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        check_spec(self.spec, len(self.horizons))
        for name in ARRAYS:
            try:
                a = np.array(getattr(self, name), dtype=np.float64)
            except (TypeError, ValueError) as e:
                raise ModelError(f"{name} is not a numeric array ({e})") from e
            if a.ndim != 2 or not np.all(np.isfinite(a)):
                raise ModelError(f"{name} must be a finite 2-D array, got shape {a.shape}")
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        # The header holds these as JSON: the types they load as, so the id survives a save.
        for name in ("input_offset", "input_scale", "output_offset", "output_scale"):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))
        for name in ("input_names", "output_names"):
            object.__setattr__(self, name, tuple(str(v) for v in getattr(self, name)))
        if self.washout != int(self.washout):
            raise ModelError(f"washout must be whole frames, got {self.washout}")
        object.__setattr__(self, "fps", float(self.fps))
        object.__setattr__(self, "washout", int(self.washout))
        object.__setattr__(self, "direct_input", bool(self.direct_input))
        if any(h != int(h) for h in self.horizons) or not self.horizons or min(self.horizons) < 0:
            raise ModelError(f"horizons must be whole frames ≥ 0, got {self.horizons}")
        object.__setattr__(self, "horizons", tuple(int(h) for h in self.horizons))
        d, k, n = len(self.input_offset), len(self.output_offset), self.spec.n_units
        if len(self.input_scale) != d or len(self.output_scale) != k or not d or not k:
            raise ModelError(
                f"need one offset and one scale per input and per output, got "
                f"{d}/{len(self.input_scale)} inputs, {k}/{len(self.output_scale)} outputs"
            )
        scales = self.input_scale + self.output_scale
        if not all(np.isfinite(self.input_offset + self.output_offset)) or not all(
            np.isfinite(s) and s > 0 for s in scales
        ):
            raise ModelError("offsets must be finite and scales finite and > 0")
        if self.w_in.shape != (d, n):
            raise ModelError(
                f"W_in is {self.w_in.shape}, expected {(d, n)} for {d} inputs and {n} units"
            )
        want = (feature_rows(n, d, self.direct_input), k * len(self.horizons))
        if self.w_out.shape != want:
            raise ModelError(
                f"W_out is {self.w_out.shape}, expected {want} for {n} units"
                f"{f' + {d} direct inputs' if self.direct_input else ''} + bias and "
                f"{len(self.horizons)} horizons × {k} outputs"
            )
        if len(self.input_names) not in (0, d) or len(self.output_names) not in (0, k):
            raise ModelError(f"names: none, or one per input ({d}) and per output ({k})")
        if not (0 < self.fps < np.inf and self.washout >= 0):
            raise ModelError("fps must be finite and > 0, washout ≥ 0 frames")

    @property
    def n_inputs(self) -> int:
        return len(self.input_offset)

    @property
    def n_outputs(self) -> int:
        return len(self.output_offset)

    @property
    def horizons_s(self) -> tuple[float, ...]:
        return tuple(h / self.fps for h in self.horizons)

    @cached_property
    def model_id(self) -> str:
        """Short hash of the values that determine the outputs (not provenance, metrics)."""
        predictor = {**_preamble(""), **self.header(), "provenance": {}, "metrics": {}}
        return content_id(predictor, (self.w_in, self.w_out))

    @cached_property
    def reservoir(self) -> Reservoir:
        return Reservoir(self.spec, self.w_in)

    @cached_property
    def readout_weights(self) -> np.ndarray:
        """W_out padded to whole register tiles (:mod:`.fma`), read-only."""
        n_f, k = self.w_out.shape
        width = tile_width(np.float64)
        w = np.zeros((n_f, -(-k // width) * width))
        w[:, :k] = self.w_out
        w.setflags(write=False)
        return w

    def replace(self, **changes: Any) -> GenericModel:
        """A copy with some fields changed (e.g. ``metrics`` after an evaluation)."""
        return dataclasses.replace(self, **changes)

    def header(self) -> dict[str, Any]:
        """Everything but the arrays, as the file's JSON header stores it (values only)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
               if f.name not in ARRAYS}  # fmt: skip
        out["spec"] = self.spec.to_dict()
        return out

    def encode(self, x: np.ndarray) -> np.ndarray:
        """Inputs (..., D) → the reservoir's u (..., D)."""
        x = np.asarray(x, dtype=np.float64)
        if x.shape[-1:] != (self.n_inputs,):
            raise ValueError(f"inputs must be (..., {self.n_inputs}), got {x.shape}")
        return (x - np.asarray(self.input_offset)) / np.asarray(self.input_scale)

    def decode(self, y: np.ndarray) -> np.ndarray:
        """Readout values (..., K·n_h) → outputs (..., n_h, K)."""
        y = np.asarray(y, dtype=np.float64)
        blocks = y.reshape(*y.shape[:-1], len(self.horizons), self.n_outputs)
        return blocks * np.asarray(self.output_scale) + np.asarray(self.output_offset)

    def run(self, inputs: np.ndarray) -> np.ndarray:
        """Outputs (T, n_h, K) of inputs (T, D), from x0: what a stream gives, bit for bit.

        The first ``washout`` rows are the reservoir warming up (they do not count).
        """
        u = np.ascontiguousarray(self.encode(inputs))
        if u.ndim != 2:
            raise ValueError(f"inputs must be (T, {self.n_inputs}), got {np.shape(inputs)}")
        res, w = self.reservoir, self.readout_weights
        n, d, k = res.n_units, self.n_inputs, self.w_out.shape[1]
        states = res.new_states(1)
        rows = max(min(len(u), _CHUNK), 1)
        feat, y = np.empty((rows, w.shape[0])), np.empty((rows, w.shape[1]))
        out = np.empty((len(u), k))
        for a in range(0, len(u), _CHUNK):
            b = min(a + _CHUNK, len(u))
            f = feat[: b - a]
            res.run(u[a:b], states, 0, out=f)
            if self.direct_input:
                f[:, n : n + d] = u[a:b]
            f[:, -1] = 1.0
            readout_rows(f, w, y, b - a)
            out[a:b] = y[: b - a, :k]
        return self.decode(out)

    def stream(self, capacity: int = 1, max_batch: int | None = None) -> GenericStreaming:
        """Per-frame outputs for ``capacity`` independent streams (:class:`GenericStreaming`)."""
        return GenericStreaming(self, capacity, max_batch)

    @classmethod
    def from_pouch(cls, model: Model) -> GenericModel:
        """The pouch model as a generic one: local coordinates (15) and heater in, local
        coordinates out; its stream gives the pouch stream's outputs (float64, a pouch at
        the capture frame's origin) bit for bit."""
        enc = model.encoding
        axes = [f"m{i}{a}" for i in range(5) for a in "xyz"]
        heater = ("heater",) if enc.heater else ()
        return cls(
            spec=model.spec,
            w_in=model.w_in,
            w_out=model.w_out,
            input_offset=enc.rest + (0.0,) * len(heater),
            input_scale=enc.scale[:N_COORDS] + (enc.heater_scale,) * len(heater),
            output_offset=enc.rest,
            output_scale=enc.scale[:N_COORDS],
            fps=model.fps,
            horizons=model.horizons,
            washout=model.washout,
            direct_input=model.direct_input,
            input_names=(*axes, *heater),
            output_names=tuple(axes),
            provenance={"pouch_model": model.model_id},
        )


ARRAYS = ("w_in", "w_out")
"""The fields stored as arrays; every other field of :class:`GenericModel` is in the header."""


def _preamble(model_id: str) -> dict[str, Any]:
    return {"format": FORMAT, "version": VERSION, "kind": KIND, "model_id": model_id}


@functools.cache
def _header_type() -> type[msgspec.Struct]:
    return header_type("GenericModelHeader", GenericModel, _preamble(""), ARRAYS)


def save_generic(path: str | os.PathLike, model: GenericModel) -> Path:
    """Write ``model`` to ``path`` (a ``.npz`` of the pouch model's family), atomically."""
    header = {**_preamble(model.model_id), **model.header()}
    return write_archive(path, header, {name: getattr(model, name) for name in ARRAYS})


def load_generic(path: str | os.PathLike) -> GenericModel:
    """Read a generic model file; :class:`..model.ModelError` says what is wrong if it cannot
    be used (a pouch model file included: :func:`..model.load_model` reads those). The header
    is checked before any array is read, as for a pouch model (:class:`..model.ModelArchive`)."""
    with ModelArchive(path) as archive:
        raw = archive.check(KIND)
        try:
            hdr = msgspec.convert(raw, _header_type())
        except (msgspec.ValidationError, ValueError) as e:
            raise ModelError(f"{path}: invalid header ({e})") from e
        try:
            check_spec(hdr.spec, len(hdr.horizons))
        except ModelError as e:
            raise ModelError(f"{path}: {e}") from e
        d, k, n = len(hdr.input_offset), len(hdr.output_offset), hdr.spec.n_units
        w_out = (feature_rows(n, d, hdr.direct_input), k * len(hdr.horizons))
        arrays = archive.arrays(ARRAYS, shapes={"w_in": (d, n), "w_out": w_out})
    fields = {f.name: getattr(hdr, f.name) for f in dataclasses.fields(GenericModel)
              if f.name not in ARRAYS}  # fmt: skip
    try:
        model = GenericModel(**fields, **arrays)
    except ModelError as e:
        raise ModelError(f"{path}: {e}") from e
    if hdr.model_id != model.model_id:
        raise ModelError(
            f"{path}: content does not match its model_id {hdr.model_id} (edited or corrupted)"
        )
    return model


# --- training -------------------------------------------------------------------------------


def fit(
    inputs: np.ndarray | Sequence[np.ndarray],
    outputs: np.ndarray | Sequence[np.ndarray],
    *,
    fps: float,
    horizons: Sequence[int] = (0,),
    spec: ReservoirSpec | Sequence[ReservoirSpec] | None = None,
    washout: int | None = None,
    validation: tuple[Any, Any] | None = None,
    val_fraction: float = 0.2,
    betas: Sequence[float] = DEFAULT_BETAS,
    score: Callable[[np.ndarray], float] = np.mean,
    refit: bool = True,
    direct_input: bool = False,
    input_scale: float | Sequence[float] | None = None,
    input_names: Sequence[str] = (),
    output_names: Sequence[str] = (),
) -> GenericModel:
    """Train a model of ``outputs`` (T, K) from ``inputs`` (T, D): one array each, or lists.

    Each array pair is a segment, run from x0; its first ``washout`` frames (default
    :data:`DEFAULT_WASHOUT_S`) do not count. Inputs are scaled to zero mean and unit
    standard deviation (or by ``input_scale``), outputs likewise. Each output keeps the
    ridge β with the least error on ``validation`` (arrays like the training ones) or,
    without it, on the last ``val_fraction`` of every segment; with several ``spec``
    candidates the one whose validation NRMSE (n_h, K) ``score`` ranks lowest wins.
    ``refit`` then solves on training and validation rows together (merged sums, no
    further pass). The validation NRMSE is in ``metrics["validation"]``.
    """
    if not 0 < fps < np.inf:
        raise ValueError(f"fps must be finite and > 0, got {fps}")
    train = _segments(inputs, outputs, "")
    val = None if validation is None else _segments(*validation, "validation ")
    d, k = train[0][0].shape[1], train[0][1].shape[1]
    if val is not None and (val[0][0].shape[1], val[0][1].shape[1]) != (d, k):
        raise ValueError(f"validation must have {d} inputs and {k} outputs, like the training")
    if not 0 < val_fraction < 1:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
    horizons = tuple(int(h) for h in horizons)
    if not horizons or min(horizons) < 0:
        raise ValueError(f"horizons must be whole frames ≥ 0, got {horizons}")
    washout = round(DEFAULT_WASHOUT_S * fps) if washout is None else int(washout)
    specs = [default_spec(fps)] if spec is None else [spec] if isinstance(spec, ReservoirSpec) \
        else list(spec)  # fmt: skip
    if not specs:
        raise ValueError("no reservoir spec to train")
    x_all, y_all = np.concatenate([x for x, _ in train]), np.concatenate([y for _, y in train])
    in_off, in_scale = _standard(x_all, input_scale)
    out_off, out_scale = _standard(y_all, None)

    def norm(segs):
        return [((x - in_off) / in_scale, (y - out_off) / out_scale) for x, y in segs]

    train_n, val_n = norm(train), None if val is None else norm(val)
    best, search = None, []
    for s in specs:
        w_in = input_weights(s, d)
        res = Reservoir(s, w_in)
        width = feature_rows(s.n_units, d, direct_input) - 1
        acc = {r: RidgeAccumulator(width, k * len(horizons)) for r in ("train", "val")}
        run = (res, horizons, washout, direct_input, s is specs[0])  # warn once, not per spec
        if val_n is None:
            for u, y in train_n:
                _feed(*run, u, y, acc["train"], acc["val"], val_fraction)
        else:
            for u, y in train_n:
                _feed(*run, u, y, acc["train"])
            for u, y in val_n:
                _feed(*run, u, y, acc["val"])
        for r in ("train", "val"):
            if not acc[r].n_rows:
                raise ValueError(
                    f"no {r} rows: every segment needs more than washout {washout} + "
                    f"{max(horizons)} frames{'' if r == 'train' else ' (and a validation tail)'}"
                )
        choice = select_beta(acc["train"], acc["val"], betas)
        val_nrmse = choice.nrmse.reshape(len(horizons), k)
        rank = float(score(val_nrmse))
        search.append({**msgspec.to_builtins(s), "val_nrmse": val_nrmse.tolist(), "score": rank})
        if best is None or rank < best[0]:
            best = (rank, s, w_in, acc, choice, val_nrmse)
    _, s, w_in, acc, choice, val_nrmse = best
    w_out = (acc["train"] + acc["val"]).solve_each(choice.beta) if refit else choice.w_out
    return GenericModel(
        spec=s, w_in=w_in, w_out=w_out, input_offset=in_off, input_scale=in_scale,
        output_offset=out_off, output_scale=out_scale, fps=fps, horizons=horizons,
        washout=washout, direct_input=direct_input, input_names=tuple(input_names),
        output_names=tuple(output_names),
        provenance={
            "segments": len(train), "frames": len(x_all),
            "rows": {r: acc[r].n_rows for r in acc},
            "skipped_segments": acc["train"].skipped + acc["val"].skipped,
            "validation": "given" if val is not None else f"last {val_fraction:g} of each segment",
            "refit": refit, "beta_per_output": choice.beta.tolist(), "search": search,
        },
        metrics={"validation": {"nrmse": val_nrmse.tolist(), "score": best[0]}},
    )  # fmt: skip


def _segments(inputs: Any, outputs: Any, what: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """Pairs of finite (T, D), (T, K) float64 arrays; a single array is one segment."""
    xs = [inputs] if isinstance(inputs, np.ndarray) else list(inputs)
    ys = [outputs] if isinstance(outputs, np.ndarray) else list(outputs)
    if len(xs) != len(ys) or not xs:
        raise ValueError(f"{what}inputs and outputs: as many segments of each, at least one; "
                         f"got {len(xs)} and {len(ys)}")  # fmt: skip
    out = []
    for i, (x, y) in enumerate(zip(xs, ys, strict=True)):
        x, y = (np.asarray(a, dtype=np.float64) for a in (x, y))
        x, y = (a[:, None] if a.ndim == 1 else a for a in (x, y))
        if x.ndim != 2 or y.ndim != 2 or len(x) != len(y):
            raise ValueError(f"{what}segment {i}: inputs {x.shape} and outputs {y.shape} must "
                             f"be (T, D) and (T, K) of the same T")  # fmt: skip
        dims = (x.shape[1], y.shape[1])
        if out and dims != (out[0][0].shape[1], out[0][1].shape[1]):
            raise ValueError(f"{what}segment {i}: {dims[0]} inputs and {dims[1]} outputs, unlike "
                             f"segment 0")  # fmt: skip
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise ValueError(f"{what}segment {i}: inputs and outputs must be finite")
        out.append((x, y))
    return out


def _standard(a: np.ndarray, scale: float | Sequence[float] | None) -> tuple[tuple, tuple]:
    """(mean, std) per column, std 1 for a constant column; or (mean, the given scale)."""
    mean = a.mean(axis=0)
    if scale is None:
        std = a.std(axis=0)
        std = np.where(std > 1e-12 * np.maximum(np.abs(mean), 1.0), std, 1.0)
    else:
        try:
            std = np.broadcast_to(np.asarray(scale, dtype=np.float64), mean.shape)
        except ValueError as e:
            raise ValueError(f"input_scale: one value or one per input ({len(mean)})") from e
        if not np.all((std > 0) & np.isfinite(std)):
            raise ValueError(f"input_scale must be finite and > 0, got {scale}")
    return tuple(map(float, mean)), tuple(map(float, std))


def _feed(res, horizons, washout, direct_input, warn, u, y, train, val=None, val_fraction=0.0):
    """One segment from x0 into the accumulators: rows washout … T − max(H), the last
    ``val_fraction`` of them into ``val`` (after a gap of max(H) rows, whose targets
    would be validation frames)."""
    n, d, h = res.n_units, res.n_inputs, max(horizons)
    stop = len(u) - h
    train.n_segments += 1
    if stop <= washout:
        train.skipped += 1
        if warn:
            log.warning("segment %d skipped: %d frames, fewer than washout %d + horizon %d "
                        "+ 1", train.n_segments - 1, len(u), washout, h)  # fmt: skip
        return
    cut = stop if val is None else washout + int((stop - washout) * (1.0 - val_fraction))
    parts = [(train, washout, cut - (0 if val is None else h))]
    if val is not None:
        parts.append((val, cut, stop))
    states = res.new_states(1)
    feat = np.empty((min(_CHUNK, stop), feature_rows(n, d, direct_input) - 1))
    for a in range(0, stop, _CHUNK):
        b = min(a + _CHUNK, stop)
        f = feat[: b - a]
        res.run(u[a:b], states, 0, out=f)
        if direct_input:
            f[:, n : n + d] = u[a:b]
        for acc, lo, hi in parts:
            lo, hi = max(lo, a), min(hi, b)
            if lo < hi:
                acc.add(f[lo - a : hi - a], targets(y, horizons, lo, hi))


class Evaluation(NamedTuple):
    """Scores of a model on held-out arrays, per horizon and output (n_h, K)."""

    nrmse: np.ndarray
    persistence: np.ndarray
    """NRMSE of y(t + H) ≈ y(t) (NaN for H = 0, where it is the truth itself)."""
    rows: int


def evaluate(
    model: GenericModel, inputs: np.ndarray | Sequence[np.ndarray],
    outputs: np.ndarray | Sequence[np.ndarray],
) -> Evaluation:  # fmt: skip
    """NRMSE of the model's outputs and of persistence, on every segment's rows from the
    washout to the last with a target at every horizon (each segment from x0)."""
    preds, truth, last = [], [], []
    hs = model.horizons
    for x, y in _segments(inputs, outputs, ""):
        stop = len(y) - max(hs)
        if stop <= model.washout:
            continue
        preds.append(model.run(x)[model.washout : stop])
        truth.append(np.stack([y[model.washout + h : stop + h] for h in hs], axis=1))
        last.append(y[model.washout : stop])
    if not preds:
        raise ValueError(f"no segment longer than washout {model.washout} + {max(hs)} frames")
    p, t, now = np.concatenate(preds), np.concatenate(truth), np.concatenate(last)
    persist = np.stack([nrmse(t[:, i], now) if h else np.full(now.shape[1], np.nan)
                        for i, h in enumerate(hs)])  # fmt: skip
    return Evaluation(nrmse(t, p), persist, len(p))


# --- per frame ------------------------------------------------------------------------------


@nb.njit(cache=True, error_model="numpy")
def _update_many(
    kind, w_in, aux, params, w_out, offset, scale, out_offset, out_scale, ring, t, z, u, feat,
    y, rows, slots, x, ok, out,
):  # fmt: skip
    """P = len(slots) frames x (P, D), one per slot, in order; outputs into out (P, n_h, K).

    Return −1, or the index of the first slot out of range (and then nothing changed). A
    frame with a non-finite input gets ok False and NaN outputs and leaves its slot alone.
    """
    for p in range(slots.shape[0]):
        if not 0 <= slots[p] < t.shape[0]:
            return p
    q, n, n_f, d = 0, ring.shape[2], feat.shape[1], x.shape[1]
    for p in range(slots.shape[0]):
        good = True
        for j in range(d):
            good = good and np.isfinite(x[p, j])
        ok[p] = good
        if good:
            rows[q] = p
            q += 1
        else:
            out[p] = np.nan
    for i in range(q):
        p = rows[i]
        for j in range(d):
            u[j] = (x[p, j] - offset[j]) / scale[j]
        state = ring[slots[p], advance(kind, w_in, aux, params, u, ring, t, slots[p], z)]
        f = feat[i]
        for j in range(n):
            f[j] = state[j]
        for j in range(n_f - n - 1):
            f[n + j] = u[j]
        f[n_f - 1] = 1.0
    readout_rows(feat, w_out, y, q)
    n_h, k = out.shape[1], out.shape[2]
    for i in range(q):
        p = rows[i]
        for h in range(n_h):
            for c in range(k):
                out[p, h, c] = y[i, h * k + c] * out_scale[c] + out_offset[c]
    return -1


class GenericStreaming:
    """Per-frame outputs of a :class:`GenericModel` for ``capacity`` streams, one slot each.

    ``update_many(slots, x)`` consumes one frame (D,) per listed slot, ``update(x, slot)``
    one frame (a batch of one: the same kernel). Each slot's outputs are
    :meth:`GenericModel.run`'s bit for bit, whatever the batch it is in. The returned
    arrays are views of this object's buffers: read (or copy) them before the next call.
    """

    def __init__(self, model: GenericModel, capacity: int = 1, max_batch: int | None = None):
        if capacity < 1:
            raise ValueError(f"capacity must be ≥ 1, got {capacity}")
        check_capacity(model.spec, capacity)
        self.model, self.capacity = model, capacity
        self.max_batch = capacity if max_batch is None else max_batch
        res = model.reservoir
        self.states = res.new_states(capacity)
        self._args = self._bind(self.states, self.max_batch)
        shape = (len(model.horizons), model.n_outputs)
        self._outputs = (np.zeros(self.max_batch, dtype=bool), np.full((self.max_batch, *shape),
                                                                         np.nan))  # fmt: skip
        self._one = (np.zeros(1, dtype=np.int64), np.zeros((1, model.n_inputs)))

    def _bind(self, states, rows: int) -> tuple:
        m, res = self.model, self.model.reservoir
        w = m.readout_weights
        return (*res.kernel_args, w, *(np.asarray(v, dtype=np.float64) for v in (
            m.input_offset, m.input_scale, m.output_offset, m.output_scale)),
            states.ring, states.t, np.zeros(res.n_units), np.zeros(m.n_inputs),
            np.zeros((rows, w.shape[0])), np.zeros((rows, w.shape[1])),
            np.zeros(rows, dtype=np.int64))  # fmt: skip

    def reset(self, slot: int) -> None:
        """Start ``slot`` afresh (x0): a new stream, or one after a gap."""
        if not 0 <= slot < self.capacity:
            raise IndexError(f"slot {slot} out of range for {self.capacity} slots")
        self.model.reservoir.reset(self.states, slot)

    def frames(self, slot: int) -> int:
        """Frames consumed by ``slot`` since its reset (below the washout: warming up)."""
        return int(self.states.t[slot])

    def update_many(self, slots: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One frame each for P slots: slots (P,), inputs (P, D) → (ok (P,), outputs (P, n_h, K)).

        A frame with NaN or inf gets ok False and NaN outputs and leaves its slot as it
        was. Shapes that do not fit raise ValueError, a slot out of range IndexError,
        both before anything changes.
        """
        slots = np.ascontiguousarray(slots, dtype=np.int64)
        x = np.ascontiguousarray(x, dtype=np.float64)
        n = len(slots)
        if slots.ndim != 1 or x.shape != (n, self.model.n_inputs):
            raise ValueError(f"need slots (P,) and inputs (P, {self.model.n_inputs}); got "
                             f"{slots.shape} and {x.shape}")  # fmt: skip
        if n > self.max_batch:
            raise ValueError(f"{n} frames in one call; this stream takes {self.max_batch}")
        ok, out = self._outputs
        bad = _update_many(*self._args, slots, x, ok, out)
        if bad >= 0:
            raise IndexError(f"slot {slots[bad]} out of range for {self.capacity} slots")
        return ok[:n], out[:n]

    def update(self, x: np.ndarray, slot: int = 0) -> np.ndarray:
        """One frame (D,) of one slot → outputs (n_h, K); a non-finite input raises ValueError
        and changes nothing."""
        s, xs = self._one
        if np.shape(x) != (self.model.n_inputs,):
            raise ValueError(f"inputs must be ({self.model.n_inputs},), got {np.shape(x)}")
        s[0], xs[0] = slot, x
        ok, out = self.update_many(s, xs)
        if not ok[0]:
            raise ValueError("inputs must be finite")
        return out[0]

    def warm(self) -> None:
        """Compile (or load) and run the kernel on scratch state: every slot is left alone."""
        res, m = self.model.reservoir, self.model
        n = TILE_ROWS + 1
        states = res.new_states(n)
        args = self._bind(states, n)
        x = np.broadcast_to(np.asarray(m.input_offset), (n, m.n_inputs)).copy()
        x[-1, 0] = np.nan
        ok, out = np.zeros(n, dtype=bool), np.zeros((n, len(m.horizons), m.n_outputs))
        slots = np.arange(n, dtype=np.int64)
        for _ in range(res.spec.tau + 1):
            _update_many(*args, slots[:1], x[:1], ok[:1], out[:1])
            _update_many(*args, slots, x, ok, out)
