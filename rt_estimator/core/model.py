"""The model file: everything needed to turn marker frames into predictions, on disk.

A ``.npz`` archive holding the arrays plainly and one ``header`` entry of JSON (format,
version, model id and every other field of :class:`Model`). It loads with
``allow_pickle=False``; anything that cannot be used raises :class:`ModelError` saying
which file and why. Files are written to a temporary name and renamed, so a reader
never sees half a model. :func:`write_archive`, :func:`read_archive` and
:func:`content_id` are the file family's common part: a generic model
(:mod:`.generic`) is stored the same way, with its ``kind`` in the header.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import os
import typing
import zipfile
from functools import cached_property
from pathlib import Path
from typing import Any, Literal

import msgspec
import numpy as np

from .geometry import PAPER_POUCH, PouchGeometry
from .lowrank import factors
from .readout import N_COORDS, InputEncoding, predict, readout_rows
from .reservoir import Reservoir, ReservoirSpec

__all__ = [
    "FORMAT",
    "VERSION",
    "Model",
    "ModelError",
    "content_id",
    "header_type",
    "load_model",
    "model_id_of",
    "read_archive",
    "save_model",
    "write_archive",
]

FORMAT = "rt-estimator-model"


VERSION = 1


class ModelError(ValueError):
    """A model that cannot be used: the message says which file and what is wrong."""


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
    readout_rank: int = 0
    """0, or the rank r of the readout (:mod:`.lowrank`): it is then served as its two thin
    factors, [x, 1] into r modes and [modes, 1] into the outputs."""
    rest_height_mm: float = 0.0
    precision: Literal["auto", "float32", "mixed", "float64"] = "auto"
    """The arithmetic it is served in (:mod:`.streaming`): chosen when it was trained, as the
    fastest whose largest deviation from float64 on its validation recordings stayed within
    tolerance (``provenance["precision"]`` has what was measured); "auto": not measured
    (files from before), the rigorous readout bound decides."""
    geometry: PouchGeometry = PAPER_POUCH
    provenance: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Recordings, frame counts, date: where the training data came from."""
    metrics: dict[str, Any] = dataclasses.field(default_factory=dict)
    readout_factors: tuple[np.ndarray, np.ndarray] | None = dataclasses.field(
        default=None, repr=False
    )
    """With a rank: (left (F, r + 1), right (r + 1, 15·n_h)), what is stored and served;
    ``w_out`` is then their product. None: factorised from ``w_out`` (:func:`.lowrank.factors`)."""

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
        if not (self.readout_rank == int(self.readout_rank) and self.readout_rank >= 0):
            raise ModelError(f"readout_rank must be a whole number ≥ 0, got {self.readout_rank}")
        object.__setattr__(self, "readout_rank", int(self.readout_rank))
        if self.precision not in typing.get_args(typing.get_type_hints(Model)["precision"]):
            raise ModelError(f"precision must be auto, float32, mixed or float64, not "
                             f"{self.precision!r}")  # fmt: skip
        if not self.readout_rank:
            object.__setattr__(self, "readout_factors", None)
            return
        pair = self.readout_factors
        try:
            if pair is None:
                pair = factors(self.w_out, self.readout_rank)
            left, right = (np.array(a, dtype=np.float64) for a in pair)
        except (TypeError, ValueError) as e:
            raise ModelError(f"readout factors: {e}") from e
        r1 = self.readout_rank + 1
        if left.shape != (len(w_out), r1) or right.shape != (r1, w_out.shape[1]):
            raise ModelError(
                f"readout factors are {left.shape} and {right.shape}, expected "
                f"{(len(w_out), r1)} and {(r1, w_out.shape[1])} for rank {r1 - 1}"
            )
        if not (np.all(np.isfinite(left)) and np.all(np.isfinite(right))):
            raise ModelError("readout factors have non-finite values")
        if not np.array_equal(left[:, -1], np.eye(len(left))[-1]):
            raise ModelError("the left readout factor's last column must carry the constant 1")
        for a in (left, right):
            a.setflags(write=False)
        w = left @ right
        w.setflags(write=False)
        object.__setattr__(self, "readout_factors", (left, right))
        object.__setattr__(self, "w_out", w)

    @cached_property
    def model_id(self) -> str:
        """Short hash of the values that determine the estimates (not provenance, metrics):
        a reduced-rank readout by its factors, as it is stored and served."""
        return _model_id(self.header(), self.w_in, *self._readout_arrays().values())

    def _readout_arrays(self) -> dict[str, np.ndarray]:
        if self.readout_factors is None:
            return {"w_out": self.w_out}
        return dict(zip(FACTORS, self.readout_factors, strict=True))

    def predict(self, states: np.ndarray, u: np.ndarray | None = None) -> np.ndarray:
        """Outputs (T, 15·n_h) of reservoir states (T, N) (and inputs u with ``direct_input``)
        in encoded units, through the readout as it is served: a reduced-rank one through its
        modes, so the offline path scores what the daemon serves (to rounding)."""
        if self.readout_factors is None:
            return predict(states, self.w_out, u)
        left, right = self.readout_factors
        return predict(states, left, u) @ right  # its last column is the constant 1

    @property
    def horizons_s(self) -> tuple[float, ...]:
        return tuple(h / self.fps for h in self.horizons)

    @cached_property
    def reservoir(self) -> Reservoir:
        return Reservoir(self.spec, self.w_in)

    def replace(self, **changes: Any) -> Model:
        """A copy with some fields changed (e.g. ``metrics`` after an evaluation); a new
        ``w_out`` or ``readout_rank`` is factorised anew."""
        if changes.keys() & {"w_out", "readout_rank"}:
            changes.setdefault("readout_factors", None)
        return dataclasses.replace(self, **changes)

    def header(self) -> dict[str, Any]:
        """Everything but the arrays, as the file's JSON header stores it (values only)."""
        out = {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if f.name not in NOT_IN_HEADER
            and not (f.name in LATER and getattr(self, f.name) == f.default)
        }
        out["spec"] = self.spec.to_dict()
        return out


def save_model(path: str | os.PathLike, model: Model) -> Path:
    """Write ``model`` to ``path`` (a ``.npz``), atomically; return the path."""
    header = {**_preamble(model.model_id), **model.header()}
    return write_archive(path, header, {"w_in": model.w_in, **model._readout_arrays()})


def write_archive(path: str | os.PathLike, header: dict[str, Any], arrays: dict) -> Path:
    """An ``.npz`` of the arrays and the JSON ``header``, written atomically; return the path."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, header=np.array(msgspec.json.encode(header).decode()), **arrays)
    os.replace(tmp, path)
    return path


def read_archive(
    path: str | os.PathLike,
    arrays: tuple[str, ...],
    kind: str = "pouch",
    optional: tuple[str, ...] = (),
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(header as JSON, arrays) of a model file of ``kind``, or :class:`ModelError` saying why.

    Checks what every model file shares: a readable archive without pickles, the
    entries, the format, the version and the kind (files without one are pouch models).
    """
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: not a file")
    names = ("header", *arrays)
    try:
        with np.load(path, allow_pickle=False) as z:
            entries = {k: z[k] for k in (*names, *optional) if k in z.files}
    except ValueError as e:  # numpy's texts suggest allow_pickle=True: never passed on
        if "Object arrays" in str(e):
            raise ModelError(f"{path}: holds Python objects, which a model file never does") from e
        why = "not a zip of arrays" if "pickle" in str(e) else str(e)
        raise ModelError(f"{path}: not a readable model archive ({why})") from e
    except (OSError, EOFError, zipfile.BadZipFile, KeyError) as e:
        raise ModelError(f"{path}: not a readable model archive ({e})") from e
    missing = set(names) - entries.keys()
    if missing:
        raise ModelError(f"{path}: missing {', '.join(sorted(missing))}")
    try:
        raw = msgspec.json.decode(str(entries.pop("header")))
    except (msgspec.DecodeError, ValueError, RecursionError) as e:
        raise ModelError(f"{path}: header is not JSON ({e})") from e
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise ModelError(f"{path}: not an {FORMAT} file")
    if raw.get("version") != VERSION:
        raise ModelError(
            f"{path}: model format version {raw.get('version')!r}; this rt_estimator reads "
            f"version {VERSION}"
        )
    found = raw.get("kind", "pouch")
    if found != kind:
        raise ModelError(f"{path}: a {found!r} model, not a {kind!r} one")
    return raw, entries


def load_model(path: str | os.PathLike) -> Model:
    """Read a model file; raise :class:`ModelError` saying what is wrong if it cannot be used."""
    path = Path(path)
    raw, entries = read_archive(path, ("w_in",), optional=("w_out", *FACTORS))
    try:
        hdr = msgspec.convert(raw, _header_type())
    except (msgspec.ValidationError, ValueError) as e:
        raise ModelError(f"{path}: invalid header ({e})") from e
    want = FACTORS if hdr.readout_rank else ("w_out",)
    missing = [k for k in want if k not in entries]
    if missing:
        raise ModelError(f"{path}: missing {', '.join(missing)}")
    try:
        fields = {name: getattr(hdr, name) for name in _header_fields()}
        if hdr.readout_rank:  # w_out is the factors' product
            fields["readout_factors"] = pair = (entries["w_left"], entries["w_right"])
            try:
                w_out = np.matmul(*pair)
            except (TypeError, ValueError) as e:
                raise ModelError(f"readout factors do not multiply ({e})") from e
        else:
            w_out = entries["w_out"]
        model = Model(**fields, w_in=entries["w_in"], w_out=w_out)
    except ModelError as e:
        raise ModelError(f"{path}: {e}") from e
    # Files written before 0.2 may list spec fields at their default values: same model.
    legacy = {k: raw[k] for k in _header_fields() if k in raw}
    arrays = model._readout_arrays().values()
    if hdr.model_id not in (model.model_id, _model_id(legacy, model.w_in, *arrays)):
        raise ModelError(
            f"{path}: content does not match its model_id {hdr.model_id} (edited or corrupted)"
        )
    return model


def model_id_of(path: str | os.PathLike) -> str | None:
    """The model id a model file's header states (unchecked: :func:`load_model` checks), or None.

    Reads the header only, so a directory of models is searched by id cheaply.
    """
    try:
        with np.load(path, allow_pickle=False) as z:
            header = msgspec.json.decode(str(z["header"])) if "header" in z.files else None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError, RecursionError):
        return None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        return None
    model_id = header.get("model_id")
    return model_id if isinstance(model_id, str) else None


ARRAYS = ("w_in", "w_out")
"""The fields stored as arrays (a reduced-rank readout: w_in and its :data:`FACTORS`)."""


FACTORS = ("w_left", "w_right")
"""A reduced-rank readout's arrays in the file, in place of ``w_out``."""


NOT_IN_HEADER = (*ARRAYS, "readout_factors")
"""Every other field of :class:`Model` is in the header."""


LATER = ("readout_rank", "precision")
"""Fields added since version 1: in the header only when not at their default, so a file
written before them reads back with the same model id."""


def _preamble(model_id: str) -> dict[str, Any]:
    return {"format": FORMAT, "version": VERSION, "model_id": model_id}


def _model_id(header: dict[str, Any], *arrays: np.ndarray) -> str:
    return content_id({**_preamble(""), **header, "provenance": {}, "metrics": {}}, arrays)


def content_id(predictor: dict[str, Any], arrays: tuple[np.ndarray, ...]) -> str:
    """Short hash of a model's values: its header as JSON (notes left out by the caller), then
    the arrays' bytes. Value-based, so the same model saved twice has the same id."""
    h = hashlib.sha256(msgspec.json.encode(predictor))
    for a in arrays:
        h.update(a.tobytes())
    return h.hexdigest()[:12]


def _header_fields() -> list[str]:
    return [f.name for f in dataclasses.fields(Model) if f.name not in NOT_IN_HEADER]


@functools.cache
def _header_type() -> type[msgspec.Struct]:
    """The header's Struct, derived from :class:`Model`'s fields, so each is written once."""
    return header_type("ModelHeader", Model, _preamble(""), NOT_IN_HEADER, LATER)


def header_type(
    name: str,
    cls: type,
    preamble: dict[str, Any],
    arrays: tuple[str, ...],
    later: tuple[str, ...] = (),
) -> type[msgspec.Struct]:
    """A Struct of the preamble's fields and every field of the dataclass ``cls`` but its arrays.

    Fields in ``later`` (added since a format's first files) take their defaults when absent.
    """
    hints = typing.get_type_hints(cls)
    fields: list[tuple] = [(k, type(v)) for k, v in preamble.items()]
    for f in dataclasses.fields(cls):
        if f.name not in arrays:
            fields.append((f.name, hints[f.name], f.default) if f.name in later
                          else (f.name, hints[f.name]))  # fmt: skip
    return msgspec.defstruct(name, fields, kw_only=True, frozen=True)
