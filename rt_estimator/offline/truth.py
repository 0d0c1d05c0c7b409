"""An independent truth for ``evaluate --truth``: a laser displacement sensor, a syringe, a scale.

A table of rows (t_ns, pouch, height_mm and/or volume_ul), as CSV, a structured ``.npy``
or an ``.npz`` of 1-D columns (docs/training.md, "Scoring against your own truth"):

- ``t_ns``: integer nanoseconds on the capture's clock (the markers' ``t_ns``);
  strictly increasing within each pouch;
- ``pouch``: the pouch id, as in the recordings;
- ``height_mm``: the centre's height above the pouch's rest (inflated > 0), or
  ``volume_ul``: its inflated volume (converted to a height by the model's geometry,
  Eq. 7 being linear in the height); with both, a row's height is used where it has one.

A value that is empty, ``None``, ``null`` or ``nan`` (a NaN in ``.npy``/``.npz``) is
missing: that row is not used, and the rows either side of it are not joined across it.

Alignment (:func:`align`): a frame between two rows of its pouch at most ``max_gap``
apart takes the linear interpolation of their heights (a frame on a row's time takes
that row's value exactly); a frame within ``edge`` (default half a frame) of a row but
not between two such rows takes that row's value; any other frame has no truth, and is
left out of every score (the measured ones too, so that every predictor and the noise
floor are scored on the same frames). Pouches of the recordings the file does not name
are left out; a name the recordings never show is an error.
"""

from __future__ import annotations

import csv
import dataclasses
import zipfile
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from ..core.geometry import PAPER_POUCH, PouchGeometry, volume_per_mm
from .segments import Segment

__all__ = ["COLUMNS", "MISSING", "Truth", "TruthError", "align", "load_truth"]

COLUMNS = ("t_ns", "pouch", "height_mm", "volume_ul")
"""The columns a truth file may have: t_ns, pouch, and height_mm or volume_ul (or both)."""


MISSING = ("", "none", "null", "nan")
"""CSV cells (any case) that mean "no value in this row"."""


class TruthError(ValueError):
    """A truth file that cannot be used: the message names the file, the row or column, why."""


@dataclasses.dataclass
class Truth:
    """Per pouch, its truth's times (sorted) and heights (mm), and what was matched."""

    path: str
    pouches: dict[str, tuple[np.ndarray, np.ndarray]]
    source: str
    """Which column the heights came from: height_mm, or volume_ul through the geometry."""
    missing: int = 0
    """Rows without a value (left out)."""
    frames: int = 0
    """Frames of the truth's pouches seen by :meth:`attach`."""
    matched: int = 0
    """… of which had a row within the tolerance."""
    frames_ns: tuple[int, int] | None = None
    """The first and last t_ns of those frames."""
    seen: set[str] = dataclasses.field(default_factory=set)
    left_out: set[str] = dataclasses.field(default_factory=set)
    """Pouches of the recordings this truth does not name."""

    def attach(
        self, segments: Iterable[Segment], max_gap_ns: int, edge_ns: int
    ) -> Iterator[Segment]:
        """Each segment of a pouch this truth names, with its true heights from here
        (:func:`align`; NaN where none) and no true markers; others are left out."""
        for seg in segments:
            if seg.pouch not in self.pouches:
                self.left_out.add(seg.pouch)
                continue
            self.seen.add(seg.pouch)
            t, h = self.pouches[seg.pouch]
            seg.true_height_mm = align(t, h, seg.t_ns, max_gap_ns, edge_ns)
            seg.true_local = None
            self.frames += len(seg)
            if len(seg):
                lo, hi = int(seg.t_ns[0]), int(seg.t_ns[-1])
                old = self.frames_ns or (lo, hi)
                self.frames_ns = (min(old[0], lo), max(old[1], hi))
            self.matched += int(np.isfinite(seg.true_height_mm).sum())
            yield seg

    def check_named(self) -> None:
        """After :meth:`attach`: a pouch named here but never in the recordings is an error."""
        unknown = sorted(set(self.pouches) - self.seen)
        if unknown:
            have = ", ".join(sorted(self.seen | self.left_out)) or "none"
            raise TruthError(
                f"{self.path}: pouch {', '.join(map(repr, unknown))} is not in the recordings "
                f"(they have {have})"
            )

    def span_ns(self) -> tuple[int, int]:
        """The first and last t_ns of any pouch's rows."""
        return (min(int(t[0]) for t, _ in self.pouches.values()),
                max(int(t[-1]) for t, _ in self.pouches.values()))  # fmt: skip

    def describe(self) -> str:
        share = self.matched / self.frames if self.frames else 0.0
        rows = sum(len(t) for t, _ in self.pouches.values())
        out = (
            f"truth: {self.path} ({self.source}), {rows} rows"
            f"{f' ({self.missing} without a value, left out)' if self.missing else ''}; "
            f"{self.matched} of {self.frames} frames ({share:.1%}) aligned; frames without "
            f"truth are left out of every score"
        )
        if self.left_out:
            out += f"; pouches without truth left out: {', '.join(sorted(self.left_out))}"
        return out


def align(
    t: np.ndarray, h: np.ndarray, at: np.ndarray, max_gap_ns: int, edge_ns: int
) -> np.ndarray:
    """The truth at each of ``at`` from rows (``t`` sorted, ``h``), NaN where there is none.

    Between two rows at most ``max_gap_ns`` apart: their linear interpolation (on a row:
    its value, exactly). Otherwise, within ``edge_ns`` of a row: that row's value.
    """
    at = np.asarray(at, dtype=np.int64)
    out = np.full(len(at), np.nan)
    if not len(t):
        return out
    i = np.searchsorted(t, at, side="right")  # t[i - 1] <= at < t[i]
    inside = (i > 0) & (i < len(t))
    lo, hi = np.maximum(i - 1, 0), np.minimum(i, len(t) - 1)
    gap = t[hi] - t[lo]
    near_lo = (i > 0) & (at - t[lo] <= edge_ns)
    near_hi = (i < len(t)) & (t[hi] - at <= edge_ns)
    ok = np.isfinite(h)  # a row without a value: no truth from it, nor across it
    near_hi &= ok[hi]
    near_lo &= ok[lo]
    out[near_hi] = h[hi[near_hi]]
    out[near_lo] = h[lo[near_lo]]  # the earlier row where both are as near: on a row, it
    both = inside & (gap <= max_gap_ns) & ok[lo] & ok[hi]
    w = (at[both] - t[lo[both]]) / gap[both].astype(np.float64)
    out[both] = h[lo[both]] + w * (h[hi[both]] - h[lo[both]])
    return out


def load_truth(path: str | Path, geometry: PouchGeometry = PAPER_POUCH) -> Truth:
    """Read and check a truth file (see the module); :class:`TruthError` says what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise TruthError(f"{path}: no such truth file")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        cols, row_of = _read_csv(path)
    elif suffix in (".npz", ".npy"):
        cols = _read_numpy(path)
        row_of = None
    else:
        raise TruthError(f"{path}: a truth file is .csv, .npy or .npz, not {suffix or 'none'}")
    return _check(path, cols, row_of, geometry)


def _read_csv(path: Path) -> tuple[dict[str, list[str]], list[int]]:
    """Columns as text, and the file's line number of each row ('#' lines are comments)."""
    try:
        with open(path, newline="", encoding="utf-8") as f:
            lines = [(n, line) for n, line in enumerate(f, 1)
                     if line.strip() and not line.lstrip().startswith("#")]  # fmt: skip
    except (OSError, UnicodeDecodeError) as e:
        raise TruthError(f"{path}: cannot read it as text ({e})") from e
    if not lines:
        raise TruthError(f"{path}: empty: need a header line {','.join(COLUMNS[:3])}")
    rows = list(csv.reader(line for _, line in lines))
    header = [h.strip() for h in rows[0]]
    _need(path, header)
    cols: dict[str, list[str]] = {h: [] for h in header}
    for (n, _), row in zip(lines[1:], rows[1:], strict=True):
        if len(row) != len(header):
            raise TruthError(f"{path}: line {n} has {len(row)} fields, the header {len(header)}")
        for h, v in zip(header, row, strict=True):
            cols[h].append(v.strip())
    return cols, [n for n, _ in lines[1:]]


def _read_numpy(path: Path) -> dict[str, np.ndarray]:
    try:
        data = np.load(path, allow_pickle=False)
        if isinstance(data, np.ndarray):  # .npy: a structured array
            if data.dtype.names is None:
                raise TruthError(
                    f"{path}: a .npy truth is a structured array with fields "
                    f"{', '.join(COLUMNS[:2])} and height_mm or volume_ul"
                )
            cols = {k: np.asarray(data[k]) for k in data.dtype.names}
        else:
            with data:
                cols = {k: np.asarray(data[k]) for k in data.files}
    except TruthError:
        raise
    except ValueError as e:
        if "allow_pickle" in str(e) or "Object arrays" in str(e):
            raise TruthError(
                f"{path}: holds Python objects (pouch names must be a string array, "
                f"e.g. np.array(names, dtype=str))"
            ) from e
        raise TruthError(f"{path}: not a readable .npy/.npz ({e})") from e
    except (OSError, EOFError, zipfile.BadZipFile) as e:
        raise TruthError(f"{path}: not a readable .npy/.npz ({e})") from e
    _need(path, list(cols))
    lengths = {k: v.shape for k, v in cols.items() if k in COLUMNS}
    if any(len(s) != 1 for s in lengths.values()) or len({s[0] for s in lengths.values()}) > 1:
        raise TruthError(f"{path}: columns must be 1-D and of one length, got {lengths}")
    return cols


def _need(path: Path, header: list[str]) -> None:
    missing = [c for c in ("t_ns", "pouch") if c not in header]
    if not ({"height_mm", "volume_ul"} & set(header)):
        missing.append("height_mm or volume_ul")
    if missing:
        raise TruthError(
            f"{path}: missing column {', '.join(missing)} (has {', '.join(header) or 'none'}; "
            f"needs t_ns, pouch and height_mm or volume_ul)"
        )


def _check(path: Path, cols: dict, line_of: list[int] | None, geometry: PouchGeometry) -> Truth:
    """Typed, sorted-per-pouch columns; the first bad row is the error. Missing values
    (:data:`MISSING`, NaN) stay as NaN rows, so that :func:`align` joins nothing across
    them."""

    def where(i: int) -> str:
        return f"line {line_of[i]}" if line_of is not None else f"row {i}"

    n = len(cols["t_ns"])
    if not n:
        raise TruthError(f"{path}: no rows")
    raw_t = cols["t_ns"]
    if isinstance(raw_t, np.ndarray) and raw_t.dtype.kind not in "iu":
        raise TruthError(
            f"{path}: t_ns is {raw_t.dtype}: it must be integers, int64 nanoseconds (a float64 "
            f"cannot hold nanoseconds since 1970 exactly)"
        )
    try:
        t = np.asarray(raw_t, dtype=np.int64)
    except (TypeError, ValueError, OverflowError):
        i = next(i for i in range(n) if not _is_int(raw_t[i]))
        raise TruthError(
            f"{path}: {where(i)}: t_ns {str(raw_t[i])!r} must be an integer (nanoseconds)"
        ) from None
    values = {c: _numbers(path, cols[c], c, where) for c in ("height_mm", "volume_ul") if c in cols}
    h = values.get("height_mm", np.full(n, np.nan))
    if "volume_ul" in values:
        h = np.where(np.isfinite(h), h, values["volume_ul"] / volume_per_mm(geometry))
    bad = np.flatnonzero(np.isinf(h))
    if len(bad):
        raise TruthError(f"{path}: {where(int(bad[0]))}: the value is infinite")
    names = np.asarray(cols["pouch"]).astype(str)
    out = {}
    for name in dict.fromkeys(names.tolist()):
        if not name.strip():
            raise TruthError(f"{path}: {where(int(np.flatnonzero(names == name)[0]))}: no pouch")
        rows = np.flatnonzero(names == name)
        step = np.diff(t[rows])
        if np.any(step <= 0):
            k = int(np.flatnonzero(step <= 0)[0])
            what = "repeats" if step[k] == 0 else "goes back from"
            raise TruthError(
                f"{path}: {where(int(rows[k + 1]))}: t_ns {t[rows[k + 1]]} of pouch {name!r} "
                f"{what} {t[rows[k]]}: each pouch's t_ns must increase strictly"
            )
        out[name] = (t[rows], h[rows])
    missing = int(np.isnan(h).sum())
    if missing == n:
        raise TruthError(f"{path}: no row has a value ({', '.join(values)} all missing)")
    source = {("height_mm",): "height_mm", ("volume_ul",): "volume_ul, as a height by Eq. 7",
              ("height_mm", "volume_ul"): "height_mm, else volume_ul as a height by Eq. 7"}[
        tuple(values)
    ]  # fmt: skip
    return Truth(str(path), out, source, missing)


def _is_int(v) -> bool:
    try:
        int(v)
    except (TypeError, ValueError, OverflowError):
        return False
    return True


def _numbers(path: Path, raw, column: str, where) -> np.ndarray:
    """A value column as float64, its missing values NaN; a value that is neither a number
    nor missing is the error."""
    if isinstance(raw, np.ndarray) and raw.dtype.kind in "fiub":
        return raw.astype(np.float64)
    out = np.empty(len(raw))
    for i, v in enumerate(raw):
        text = str(v).strip()
        if text.lower() in MISSING:
            out[i] = np.nan
            continue
        try:
            out[i] = float(text)
        except ValueError:
            raise TruthError(
                f"{path}: {where(i)}: {column} {text!r} is not a number (leave it empty "
                f"where there is no value)"
            ) from None
    return out
