"""The calibration file: what was learnt about each pouch of a rig, kept across restarts.

A pouch's height sign, its rest pose and which heater moves it are physical facts of the
rig, not of one run: an estimator that relearns them after every restart publishes
nothing (or, before, a wrong sign) until the pouch next inflates, and takes a warm pouch
for a resting one. So they live in one JSON file per rig, written by
``rt-estimator commission`` and by ``run`` as it learns, read by ``run``, ``train``,
``evaluate`` and the controller. The format is :class:`RigCalibration` (a msgspec
Struct: the schema is ``schemas/RigCalibration.json``); docs/commissioning.md says what
each field means. Writes are atomic (a temporary file, fsync, rename), so a crash leaves
the old file or the new one, never half of one.

A file that cannot be used — missing, not JSON, another format or version, written for
another rig, or edited to nonsense (a degenerate rest pose, a sign of 2) — raises
:class:`CalibrationError` with one line that says why; callers then learn every pouch
afresh, never fall back to a guessed sign.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import tempfile
import time
from pathlib import Path
from typing import Annotated, Literal

import msgspec
import numpy as np

from ..bus.messages import NAME_PATTERN, Marker, PouchId
from ..core.geometry import Calibration, calibrate

__all__ = [
    "FORMAT",
    "VERSION",
    "CalibrationError",
    "PouchCalibration",
    "RigCalibration",
    "default_calibration_path",
    "load_calibration",
    "save_calibration",
]

FORMAT = "rt-estimator calibration"
VERSION = 1
MAX_BYTES = 16 << 20
"""A calibration of 20,000 pouches is ≈ 10 MB: anything larger is refused unread."""

DecidedBy = Literal["heating", "cooling", "departure", "rest", "config", "commission", "file"]
Verdict = Literal[
    "ok", "no_frames", "noisy", "occluded", "dead_heater", "swapped_heater", "no_response",
    "over_limit",
]  # fmt: skip
NonNegative = Annotated[float, msgspec.Meta(ge=0.0, le=1e9)]


class CalibrationError(ValueError):
    """A calibration file that cannot be used; the text is one line saying why."""


class PouchCalibration(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """What is known of one pouch. Only ``orientation`` and ``rest_markers`` are needed to
    serve it; the rest is what commissioning measured (None: not measured)."""

    orientation: Literal[1, -1]
    """The height sign relative to the corner winding: +1 if the winding's normal points
    out of the inflating side (the paper's labelling), −1 if into the pouch."""
    decided_by: DecidedBy = "file"
    """What decided the sign: the response to ``heating``, a ``cooling`` pouch, a
    ``departure`` from rest, the ``config``, or ``commission``."""
    rest_markers: Annotated[list[Marker], msgspec.Meta(min_length=5, max_length=5)]
    """The five markers at rest (the coolest sustained state), capture coordinates, mm,
    in the paper's order."""
    rest_height_mm: float | None = None
    """The centre's height above the corner plane at rest, on the inflating side (for the
    record: it is recomputed from ``rest_markers``)."""
    noise_mm: NonNegative | None = None
    """Robust σ of the centre's lift at rest, per frame."""
    heater: PouchId | None = None
    """The pouch id on whose heater key the commands that move this pouch are sent (None:
    its own). Commissioning finds it; a swapped wiring shows here."""
    delay_s: NonNegative | None = None
    """Heater on (full duty) → the centre moves beyond the noise."""
    gain_mm_per_s: NonNegative | None = None
    """Rise rate of the centre height at full duty, once it responds."""
    max_height_mm: NonNegative | None = None
    """The largest centre height reached within the actuator's safety limits."""
    max_volume_ul: NonNegative | None = None
    """… and its volume (Eq. 8 with the pouch's geometry)."""
    capture_hz: NonNegative | None = None
    occluded_fraction: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] | None = None
    verdict: Verdict | None = None
    """Commissioning's verdict for this pouch (None: not commissioned)."""
    note: Annotated[str, msgspec.Meta(max_length=1000)] | None = None
    updated_ns: int = 0

    def calibration(self) -> Calibration:
        """The estimator's calibration of this pouch (its local frame, rest pose and height)."""
        return calibrate(np.array(self.rest_markers, dtype=np.float64), self.orientation)


class RigCalibration(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """One rig's calibration file."""

    format: Literal["rt-estimator calibration"] = FORMAT
    version: int = VERSION
    name: Annotated[str, msgspec.Meta(pattern=NAME_PATTERN, min_length=1, max_length=64)]
    """The rig (or estimator) it was written for: a file of another rig is refused."""
    written_ns: int = 0
    written_by: Literal["commission", "run", "hand"] = "run"
    pouches: dict[PouchId, PouchCalibration] = {}


def default_calibration_path(name: str) -> Path:
    """Where ``run``, ``commission`` and the controller keep a rig's calibration when no
    path is given: ``$XDG_STATE_HOME/rt-estimator/calibration/<name>.json`` (XDG's default
    ``~/.local/state``), like ROS keeps ``~/.ros/camera_info/<camera>.yaml``."""
    if not re.match(NAME_PATTERN, name):
        raise ValueError(f"not a valid rig name: {name!r}")
    state = os.environ.get("XDG_STATE_HOME") or os.path.join(Path.home(), ".local", "state")
    return Path(state) / "rt-estimator" / "calibration" / f"{name}.json"


_decoder = msgspec.json.Decoder(RigCalibration)
_encoder = msgspec.json.Encoder()


def load_calibration(path: str | Path, name: str | None = None) -> RigCalibration:
    """Read and check a calibration file; ``name``: the rig it must have been written for.

    Raises :class:`CalibrationError` (one line) for a missing, unreadable, malformed or
    foreign file, or one whose values make no sense.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_BYTES:
            raise CalibrationError(f"{path}: {size} bytes, over the {MAX_BYTES} a file may have")
        data = path.read_bytes()
    except FileNotFoundError:
        raise CalibrationError(f"{path}: no calibration file there") from None
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read: {exc.strerror}") from None
    try:
        cal = _decoder.decode(data)
    except msgspec.ValidationError as exc:
        raise CalibrationError(f"{path}: not a calibration file: {exc}") from None
    except msgspec.DecodeError as exc:
        raise CalibrationError(f"{path}: not JSON: {exc}") from None
    if cal.version != VERSION:
        raise CalibrationError(f"{path}: version {cal.version}, this reads version {VERSION}")
    if name is not None and cal.name != name:
        raise CalibrationError(f"{path}: written for rig {cal.name!r}, not {name!r}")
    for pouch, pc in cal.pouches.items():
        problem = _nonsense(pc)
        if problem:
            raise CalibrationError(f"{path}: pouch {pouch!r}: {problem}")
    return cal


def _nonsense(pc: PouchCalibration) -> str | None:
    """What makes a pouch's entry unusable, or None."""
    m = np.array(pc.rest_markers, dtype=np.float64)
    if not np.all(np.isfinite(m)):
        return "rest_markers are not finite"
    try:
        cal = pc.calibration()
    except ValueError as exc:
        return f"rest_markers: {exc}"
    span = float(np.max(np.linalg.norm(cal.rest_local[[0, 1, 3, 4], :2], axis=1)))
    if not 0.5 <= span <= 500.0:
        return f"rest_markers: the corners span {span:.3g} mm from their centre (0.5–500 allowed)"
    if abs(cal.rest_height_mm) > span:
        return f"rest_markers: the centre sits {cal.rest_height_mm:.3g} mm off the corner plane"
    for field in ("rest_height_mm", "noise_mm", "delay_s", "gain_mm_per_s", "max_height_mm",
                  "max_volume_ul", "capture_hz"):  # fmt: skip
        v = getattr(pc, field)
        if v is not None and not math.isfinite(v):
            return f"{field} = {v!r} is not finite"
    return None


def save_calibration(path: str | Path, cal: RigCalibration) -> None:
    """Write ``cal`` to ``path`` atomically (parent directories made as needed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cal = msgspec.structs.replace(cal, written_ns=time.time_ns())
    text = msgspec.json.format(_encoder.encode(cal), indent=2) + b"\n"
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
