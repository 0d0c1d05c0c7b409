"""The model file: everything needed to turn marker frames into predictions, on disk.

A ``.npz`` archive holding the arrays plainly and one ``header`` entry of JSON (format,
version, model id and every other field of :class:`Model`). It is read
without pickle; anything that cannot be used raises :class:`ModelError` saying which
file and why. Files are written to a temporary name and renamed, so a reader
never sees half a model.

A model file may come from anyone who can write to a reload directory, so it is read
as hostile (:class:`ModelArchive`): the zip directory, the JSON header and each array's
``.npy`` header are checked against :data:`LIMITS` and against each other *before* any
array's data is read, so a header claiming a huge shape, a reservoir too large to serve
or a zip bomb costs a few kilobytes and one :class:`ModelError`, never the memory.

:func:`write_archive`, :class:`ModelArchive` and :func:`content_id` are the file family's
common part: a generic model (:mod:`.generic`) is stored the same way, with its ``kind``
in the header.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import math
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
    "LIMITS",
    "VERSION",
    "Limits",
    "Model",
    "ModelArchive",
    "ModelError",
    "check_capacity",
    "check_spec",
    "content_id",
    "header_type",
    "load_model",
    "model_id_of",
    "save_model",
    "write_archive",
]

FORMAT = "rt-estimator-model"


VERSION = 1


class ModelError(ValueError):
    """A model that cannot be used: the message says which file and what is wrong."""


@dataclasses.dataclass(frozen=True)
class Limits:
    """The largest model this rt_estimator trains, loads and serves.

    Each bounds memory that a model's header alone would make a process allocate, so a
    file is refused on its header, before that memory is spent. At the limits, a model
    holds 64 MiB of arrays, its reservoir (an ESN's W) 64 MiB, and each pouch 8 MiB of
    state; the paper's model (N = 1000, τ = 1) uses 0.5 MiB, 0 and 8 KiB.
    """

    n_units: int = 4096
    """Reservoir units N (the paper's: 1000)."""
    state: int = 1 << 20
    """τ × N: the values of one pouch's reservoir state (a τ-deep ring of N units), 8 MiB."""
    recurrent: int = 1 << 22
    """degree × N: an ESN's recurrent weights, built from the seed at load (64 MiB)."""
    horizons: int = 64
    array_bytes: int = 64 << 20
    """All the arrays of a file together, as stored (uncompressed)."""
    header_bytes: int = 8 << 20
    """The JSON header's entry: a numpy string, 4 bytes a character (a trained model's
    provenance and metrics are ≈ 0.2 MiB)."""
    served_state_bytes: int = 512 << 20
    """The reservoir state of every stream one process serves: capacity × τ × N × 8 bytes
    (the paper's model at the default 1024 pouches: 8 MiB)."""

    @property
    def file_bytes(self) -> int:
        """The largest model file: its header, its arrays and the zip's own records."""
        return self.header_bytes + self.array_bytes + (1 << 20)


LIMITS = Limits()


def check_spec(spec: ReservoirSpec, n_horizons: int = 1, limits: Limits = LIMITS) -> None:
    """Refuse (:class:`ModelError`) a reservoir or a horizon count beyond ``limits``."""
    n = spec.n_units
    if n > limits.n_units:
        raise ModelError(f"spec.n_units = {n}: at most {limits.n_units} units")
    if spec.tau * n > limits.state:
        raise ModelError(
            f"spec.tau = {spec.tau} with {n} units: τ × N = {spec.tau * n} state values per "
            f"pouch, at most {limits.state} (τ ≤ {limits.state // n} at this N)"
        )
    if spec.variant == "esn" and spec.degree * n > limits.recurrent:
        raise ModelError(
            f"spec.degree = {spec.degree} with {n} units: {spec.degree * n} recurrent "
            f"weights, at most {limits.recurrent}"
        )
    if n_horizons > limits.horizons:
        raise ModelError(f"{n_horizons} horizons: at most {limits.horizons}")


def check_capacity(spec: ReservoirSpec, capacity: int, limits: Limits = LIMITS) -> None:
    """Refuse (:class:`ModelError`) serving ``capacity`` streams whose state would not fit
    ``limits.served_state_bytes``: said before the state is allocated."""
    need = 8 * capacity * spec.tau * spec.n_units
    if need > limits.served_state_bytes:
        raise ModelError(
            f"{capacity} pouches of a reservoir of τ {spec.tau} × {spec.n_units} units need "
            f"{_mib(need)} of state, more than the {_mib(limits.served_state_bytes)} one "
            f"process serves: lower max_pouches (≤ "
            f"{limits.served_state_bytes // (8 * spec.tau * spec.n_units)}) or use a model with "
            "a smaller τ × N"
        )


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
        check_spec(self.spec, len(self.horizons))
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


class ModelArchive:
    """A model file opened for reading, checked before anything large is read.

    Opening reads the zip's directory and the JSON header (at most
    ``LIMITS.header_bytes``) and checks the format; :meth:`check` the version and kind;
    :meth:`arrays` reads arrays, each only after its zip entry and its ``.npy`` header
    (dtype, shape, size) agree with each other, with the sizes the header's model
    implies, and with :data:`LIMITS`. Only stored and deflated entries are read: the
    zip's declared sizes then bound what decompression produces.
    """

    def __init__(self, path: str | os.PathLike, limits: Limits = LIMITS) -> None:
        self.path = path = Path(path)
        self.limits = limits
        if not path.is_file():
            raise ModelError(f"{path}: not a file")
        size = path.stat().st_size
        if size > limits.file_bytes:
            raise ModelError(f"{path}: {_mib(size)}, larger than any model file "
                             f"(at most {_mib(limits.file_bytes)})")  # fmt: skip
        try:
            self._zip = zipfile.ZipFile(path)
        except (OSError, EOFError, zipfile.BadZipFile, ValueError) as e:
            raise ModelError(f"{path}: not a readable model archive ({e})") from e
        try:
            self._entries = self._directory()
            self.header = self._read_header()
        except BaseException:
            self.close()
            raise

    def __enter__(self) -> ModelArchive:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._zip.close()

    @property
    def names(self) -> set[str]:
        """The entries' names (``w_in`` for ``w_in.npy``)."""
        return set(self._entries)

    def check(self, kind: str = "pouch") -> dict[str, Any]:
        """The header, if its version is this rt_estimator's and its kind is ``kind``."""
        raw, path = self.header, self.path
        if raw.get("version") != VERSION:
            raise ModelError(
                f"{path}: model format version {raw.get('version')!r}; this rt_estimator reads "
                f"version {VERSION}"
            )
        found = raw.get("kind", "pouch")
        if found != kind:
            raise ModelError(f"{path}: a {found!r} model, not a {kind!r} one")
        return raw

    def arrays(
        self,
        names: tuple[str, ...],
        optional: tuple[str, ...] = (),
        shapes: dict[str, tuple[int, ...]] | None = None,
    ) -> dict[str, np.ndarray]:
        """The arrays ``names`` (all needed) and ``optional`` (if present), float64.

        ``shapes``: what the header's model implies for each. An entry that declares
        more bytes than that is refused unread; one that declares as many or fewer is
        read, and the model's own checks say what is wrong with its shape.
        """
        path, shapes = self.path, shapes or {}
        missing = [k for k in names if k not in self._entries]
        if missing:
            raise ModelError(f"{path}: missing {', '.join(missing)}")
        wanted = [k for k in (*names, *optional) if k in self._entries]
        implied = sum(8 * math.prod(shapes[k]) for k in wanted if k in shapes)
        if implied > self.limits.array_bytes:
            raise ModelError(f"{path}: its header describes {_mib(implied)} of arrays; a model "
                             f"holds at most {_mib(self.limits.array_bytes)}")  # fmt: skip
        for k in wanted:
            self._check_entry(k)
        stored = sum(self._entries[k].file_size for k in wanted)
        if stored > self.limits.array_bytes + len(wanted) * _NPY_HEADER_MAX:
            raise ModelError(f"{path}: its arrays take {_mib(stored)} unpacked; a model "
                             f"holds at most {_mib(self.limits.array_bytes)}")  # fmt: skip
        out = {}
        for k in wanted:
            with self._open(k) as f:
                dtype, shape, order = self._npy_header(k, f)
                if dtype.kind != "f" or dtype.itemsize != 8:
                    raise ModelError(f"{path}: {k} holds {dtype}, not float64 numbers")
                if len(shape) != 2:
                    raise ModelError(f"{path}: {k} has shape {shape}, not a 2-D array")
                if k in shapes and math.prod(shape) > math.prod(shapes[k]):
                    raise ModelError(f"{path}: {k} declares shape {shape}, but the header's "
                                     f"model has {shapes[k]}")  # fmt: skip
                out[k] = self._data(k, f, dtype, shape, order)
        return out

    # ---- the checks ------------------------------------------------------------------------

    def _directory(self) -> dict[str, zipfile.ZipInfo]:
        entries: dict[str, zipfile.ZipInfo] = {}
        for info in self._zip.infolist():
            if not info.filename.endswith(".npy"):
                continue  # notes and the like: never read
            name = info.filename[:-4]
            if name in entries:
                raise ModelError(f"{self.path}: holds two {name} entries")
            entries[name] = info
        return entries

    def _read_header(self) -> dict[str, Any]:
        path = self.path
        if "header" not in self._entries:
            raise ModelError(f"{path}: missing header")
        with self._open("header") as f:
            dtype, shape, _ = self._npy_header("header", f)
            if dtype.kind != "U" or shape != ():
                raise ModelError(f"{path}: header is not a JSON text")
            text = self._data("header", f, dtype, shape, "C")
        try:
            raw = msgspec.json.decode(str(text))
        except (msgspec.DecodeError, ValueError, RecursionError) as e:
            raise ModelError(f"{path}: header is not JSON ({e})") from e
        if not isinstance(raw, dict) or raw.get("format") != FORMAT:
            raise ModelError(f"{path}: not an {FORMAT} file")
        return raw

    def _check_entry(self, name: str) -> zipfile.ZipInfo:
        """The entry ``name``, if the zip's directory says it is one a model file may hold."""
        info = self._entries[name]
        limit = self.limits.header_bytes if name == "header" else self.limits.array_bytes
        if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
            raise ModelError(f"{self.path}: {name} is compressed with method {info.compress_type}; "
                             "model files are stored or deflated")  # fmt: skip
        if info.file_size > limit + _NPY_HEADER_MAX:
            raise ModelError(f"{self.path}: {name} unpacks to {_mib(info.file_size)}, more than "
                             f"a model file holds (at most {_mib(limit)})")  # fmt: skip
        return info

    def _open(self, name: str) -> typing.IO[bytes]:
        info = self._check_entry(name)
        try:
            return self._zip.open(info)
        except (OSError, EOFError, zipfile.BadZipFile, ValueError, NotImplementedError) as e:
            raise ModelError(f"{self.path}: not a readable model archive ({e})") from e

    def _npy_header(self, name: str, f: typing.IO[bytes]) -> tuple[np.dtype, tuple, str]:
        """dtype, shape and order of an entry's ``.npy`` header, read without its data."""
        from numpy.lib import format as npy

        try:
            version = npy.read_magic(f)
            read = {(1, 0): npy.read_array_header_1_0, (2, 0): npy.read_array_header_2_0}
            if version not in read:
                raise ValueError(f".npy version {version}")
            shape, fortran, dtype = read[version](f, max_header_size=_NPY_HEADER_MAX)
        except (ValueError, TypeError, SyntaxError, OSError, EOFError, zipfile.BadZipFile) as e:
            raise ModelError(f"{self.path}: {name} is not a readable array ({e})") from e
        if dtype.hasobject:
            raise ModelError(f"{self.path}: holds Python objects, which a model file never does")
        n = math.prod(shape) * dtype.itemsize
        if f.tell() + n != self._entries[name].file_size:
            raise ModelError(
                f"{self.path}: {name} declares shape {shape} ({_mib(n)}), but its entry holds "
                f"{_mib(self._entries[name].file_size - f.tell())} of data"
            )
        return dtype, shape, "F" if fortran else "C"

    def _data(
        self, name: str, f: typing.IO[bytes], dtype: np.dtype, shape: tuple, order: str
    ) -> np.ndarray:
        """The entry's data, checked by the zip's CRC (its size is already known to fit)."""
        flat = np.empty(math.prod(shape), dtype=dtype)
        view, got = memoryview(flat.view(np.uint8)), 0
        try:
            while got < len(view):
                k = f.readinto(view[got : got + _CHUNK])  # type: ignore[attr-defined]
                if not k:
                    break
                got += k
            f.read(1)  # the end of the entry: where the zip checks its CRC
        except (OSError, EOFError, zipfile.BadZipFile, ValueError) as e:
            raise ModelError(f"{self.path}: not a readable model archive ({name}: {e})") from e
        if got != len(view):
            raise ModelError(f"{self.path}: not a readable model archive ({name} is cut short)")
        out = flat.reshape(shape, order=order)  # type: ignore[call-overload]
        return out.astype(np.float64, copy=False) if dtype.kind == "f" else out


_NPY_HEADER_MAX = 10_000
"""numpy's own bound on a ``.npy`` header (its ``max_header_size``)."""
_CHUNK = 1 << 20
"""Bytes read at a time: the zip's reader copies each read once."""


def _mib(n: int) -> str:
    """A size in bytes as people read it."""
    for unit, shift in (("GiB", 30), ("MiB", 20), ("KiB", 10)):
        if n >= 1 << shift:
            return f"{n / (1 << shift):.1f} {unit}"
    return f"{n} bytes"


def load_model(path: str | os.PathLike) -> Model:
    """Read a model file; raise :class:`ModelError` saying what is wrong if it cannot be used.

    The header is checked first (:func:`check_spec`, the arrays' sizes): a file that
    describes a model too large to serve costs no more than its header to refuse.
    """
    path = Path(path)
    with ModelArchive(path) as archive:
        raw = archive.check("pouch")
        try:
            hdr = msgspec.convert(raw, _header_type())
        except (msgspec.ValidationError, ValueError) as e:
            raise ModelError(f"{path}: invalid header ({e})") from e
        try:
            check_spec(hdr.spec, len(hdr.horizons))
        except ModelError as e:
            raise ModelError(f"{path}: {e}") from e
        want = FACTORS if hdr.readout_rank else ("w_out",)
        entries = archive.arrays(("w_in", *want), shapes=_shapes(hdr))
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


def _shapes(hdr: Any) -> dict[str, tuple[int, ...]]:
    """The arrays' shapes the header's model implies (the file's may differ: then refused)."""
    d, n = hdr.encoding.n_inputs, hdr.spec.n_units
    f, k = readout_rows(n, d, hdr.direct_input), N_COORDS * len(hdr.horizons)
    r1 = max(int(hdr.readout_rank), 0) + 1
    return {"w_in": (d, n), "w_out": (f, k), "w_left": (f, r1), "w_right": (r1, k)}


def model_id_of(path: str | os.PathLike) -> str | None:
    """The model id a model file's header states (unchecked: :func:`load_model` checks), or None.

    Reads the header only, so a directory of models is searched by id cheaply.
    """
    try:
        with ModelArchive(path) as archive:
            model_id = archive.header.get("model_id")
    except (ModelError, OSError):
        return None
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
