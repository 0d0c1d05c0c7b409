"""Segments: recordings read as the daemon reads the bus, cut where its reservoir restarts.

A **segment** is a stretch of one pouch's frames over which a reservoir runs without a
restart. Every frame goes through the estimator's own intake (hygiene, calibration)
and heater lookup; a segment starts when the pouch's calibration settles and ends at a
gap or a source restart. For training, segments are also cut where the heater
schedule starts a new cycle (so whole cycles can be held out; ``cut="heating"``: at every
repeat of one too, for recordings of too few cycles to split) and after
:data:`MAX_SEGMENT_S`. Paper-shaped ``.npy`` data sets read as one segment per experiment.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import msgspec
import numba as nb
import numpy as np

from ..bus.messages import HeaterCommand, MessageError, Truth, decode
from ..core.geometry import Calibration, calibrate, heights, to_local
from ..core.readout import N_COORDS, InputEncoding
from ..estimation.config import EstimatorConfig
from ..estimation.estimator import intake_for
from ..estimation.heater import HeaterTrack
from ..estimation.intake import Accepted, IntakeOptions, Rejected, repair_markers
from ..plant.dataset import load_paper_data
from ..recording.reader import read_raw, recording_files

__all__ = ["CUTS", "END", "MAX_SEGMENT_S", "Cut", "Segment", "encode_segment",
           "pouch_encoding", "read_segments"]  # fmt: skip

Cut = Literal["none", "cycle", "heating"]
CUTS: tuple[str, ...] = ("none", "cycle", "heating")
"""Where segments end besides gaps: nowhere else (as the daemon's reservoir runs), at each
new heater cycle (training), or at each heating, a cycle's repeats too (few cycles)."""

END = 2**63 - 1
"""A position after every message of a recording."""

MAX_SEGMENT_S = 600.0
"""Training segments are also cut after this long: a recording without heater cycles
(a rig driven by hand) still streams in bounded pieces."""


@dataclass
class Segment:
    """One pouch's frames between two reservoir restarts, as the daemon sees them."""

    source: str
    """The recording (file, directory or .npy) it came from."""
    pouch: str
    index: int
    """Its number among this pouch's segments in this source (0, 1, …)."""
    cycle: int | None
    """Heater-schedule cycle in force at its first frame (None: not known)."""
    repeat: int | None
    """Which repeat of that cycle, where segments are cut at every heating (else None)."""
    calibration: Calibration
    seq: np.ndarray
    """(T,) sequence numbers."""
    t_ns: np.ndarray
    """(T,) capture times."""
    local: np.ndarray
    """(T, 5, 3) markers in the pouch's local frame, occlusions filled, labels repaired."""
    height_mm: np.ndarray
    """(T,) measured centre height above the pouch's rest height."""
    heater: np.ndarray
    """(T,) heater level in force at each frame (0–1)."""
    true_local: np.ndarray | None = None
    """(T, 5, 3) the twin's noise-free markers in the same local frame (NaN where missing)."""
    true_height_mm: np.ndarray | None = None
    """(T,) the twin's true centre height (NaN where missing)."""
    opened_at: int = 0
    """Where it starts in its source: the log time (ns) of the message that opened it; for
    a .npy, the experiment. Training's shards are ranges of this (:mod:`.shards`)."""
    complete_before: int = END
    """When this segment is yielded, every segment of its source that opened before this
    position has been yielded already (END: every segment)."""

    def __len__(self) -> int:
        return len(self.seq)

    @property
    def name(self) -> str:
        return f"{Path(self.source).name}:{self.pouch}#{self.index}"


def encode_segment(segment: Segment, encoding: InputEncoding) -> tuple[np.ndarray, np.ndarray]:
    """Reservoir inputs u (T, D) and targets z (T, 15) of a segment, in encoded units.

    As in the daemon, coordinates are measured from the pouch's own rest pose, not
    from the encoding's default one.
    """
    enc = pouch_encoding(encoding, segment.calibration)
    u = enc.encode(segment.local, segment.heater if enc.heater else None)
    return u, u[:, :N_COORDS]


def pouch_encoding(encoding: InputEncoding, calibration: Calibration) -> InputEncoding:
    """``encoding`` measured from one pouch's rest pose."""
    return msgspec.structs.replace(encoding, rest=tuple(map(float, calibration.rest_local.ravel())))


def read_segments(
    source: str | Path,
    *,
    config: EstimatorConfig | None = None,
    fps: float = 120.0,
    cut: Cut = "cycle",
    counts: Counter | None = None,
    truth: bool = True,
    window: tuple[int, int] | None = None,
) -> Iterator[Segment]:
    """The segments of one recording: an MCAP file, a directory of them, or a paper-shaped .npy.

    Segments are yielded as they end, so memory holds only the open segment of each
    pouch. ``cut`` (:data:`CUTS`): ``"cycle"`` also cuts at heater-cycle boundaries and
    after :data:`MAX_SEGMENT_S` (training), ``"heating"`` at every heating too; with
    ``"none"`` a segment runs until a gap, as the daemon's reservoir does (evaluation).
    ``counts`` receives what the intake rejected or repaired. ``truth=False`` leaves
    the twin's truth out (training never looks at it, and decoding it is a third of
    the reading). ``window = (lo, hi)`` yields only the segments that open in it
    (:attr:`Segment.opened_at`), each exactly as a whole read gives it: a recording is read
    from its start (the intake's state there is what the daemon's would be) and no
    further than the window's last segment; a .npy skips the experiments outside it.
    """
    config = config or EstimatorConfig()
    counts = Counter() if counts is None else counts
    path = Path(source)
    if not path.exists():
        raise ValueError(f"{path}: no such recording")
    if path.suffix == ".npy":
        yield from _npy_segments(path, config, fps, window)
        return
    if not recording_files(path):
        raise ValueError(f"{path}: no MCAP recording there")
    if cut not in CUTS:
        raise ValueError(f"cut must be one of {', '.join(CUTS)}, got {cut!r}")
    reader = _Reader(str(source), config, fps, cut, counts)
    if window is None:
        yield from reader.segments(truth)
        return
    lo, hi = window
    for seg in reader.segments(truth, skip_before=lo):
        if seg.opened_at < hi:
            yield seg
        if seg.complete_before >= hi and hi != END:
            return  # the rest of the recording opens no segment of the window


class _Open:
    """The frames of a segment still being read, in arrays that grow by doubling."""

    def __init__(
        self,
        index: int,
        heating: tuple[int | None, int | None],
        calibration: Calibration,
        opened_at: int,
    ) -> None:
        self.index, self.heating, self.calibration, self.n = index, heating, calibration, 0
        self.opened_at = opened_at
        self.seq = np.empty(0, dtype=np.int64)
        self.t_ns = np.empty(0, dtype=np.int64)
        self.markers = np.empty((0, 5, 3))
        self.height = np.empty(0)
        self.heater = np.empty(0)
        self.true = np.empty((0, 5, 3))
        self.true_h = np.empty(0)
        self.has_truth = False

    def append(
        self, a: Accepted, height: float, heater: float, truth: tuple[np.ndarray, float] | None
    ) -> None:
        if self.n == len(self.seq):
            size = max(1024, 2 * self.n)
            for name in ("seq", "t_ns", "markers", "height", "heater", "true", "true_h"):
                old = getattr(self, name)
                grown = np.full((size, *old.shape[1:]), np.nan if old.dtype.kind == "f" else 0,
                                dtype=old.dtype)  # fmt: skip
                grown[: self.n] = old[: self.n]
                setattr(self, name, grown)
        i = self.n
        self.seq[i], self.t_ns[i], self.markers[i] = a.seq, a.t_ns, a.markers
        self.height[i], self.heater[i] = height, heater
        self.n += 1
        if truth is not None:
            self.set_truth(i, *truth)

    def find(self, seq: int) -> int | None:
        """Row of a frame already read (sequence numbers rise within a segment)."""
        i = int(np.searchsorted(self.seq[: self.n], seq))
        return i if i < self.n and self.seq[i] == seq else None

    def set_truth(self, i: int, markers: np.ndarray, height: float) -> None:
        self.true[i], self.true_h[i], self.has_truth = markers, height, True


@dataclass
class _Pouch:
    segment: _Open | None = None
    next_index: int = 0
    early_truth: dict[int, tuple[np.ndarray, float]] = field(default_factory=dict)
    """Truth that came before its frame, by sequence number."""


class _Reader:
    """One recording's messages → segments, pouch by pouch, in log-time order.

    The frames go through the estimator's own intake (hygiene and calibration) and
    heater track, in the order they were recorded, so a segment holds exactly the
    frames the daemon estimates after a reservoir start, with the same inputs.
    """

    def __init__(
        self, source: str, config: EstimatorConfig, fps: float, cut: Cut, counts: Counter
    ) -> None:
        self.source, self.cut, self.counts = source, cut, counts
        self.max_frames = round(MAX_SEGMENT_S * fps)
        self.intake = intake_for(config, fps)
        self.heater = self.intake.heater = HeaterTrack()
        self.pouches: dict[str, _Pouch] = {}
        self.now = 0
        """Log time of the message being read."""
        self.skip_before = 0

    def segments(self, truth: bool = True, skip_before: int = 0) -> Iterator[Segment]:
        """Every segment as it ends; those opened before ``skip_before`` are read (the
        intake and the segment numbering need them) but not built or yielded."""
        self.skip_before = skip_before
        topics = ["lpm/*/markers", "lpm/rig/*/markers", "lpm/*/heater"]
        topics += ["lpm/*/truth"] if truth else []
        for topic, payload, now, _ in read_raw(self.source, topics):
            self.now = now
            kind = topic.rsplit("/", 1)[-1]
            if kind == "markers":
                if topic.startswith("lpm/rig/"):
                    batch = self.intake.judge_rig(topic, payload)
                    accepted = [] if isinstance(batch, Rejected) else self.intake.accepted(batch)
                else:
                    judged = self.intake.judge(topic, payload)
                    accepted = [judged] if isinstance(judged, Accepted) else []
                for a in accepted:
                    yield from self._frame(a)
                continue
            try:
                msg = decode(HeaterCommand if kind == "heater" else Truth, payload)
            except MessageError:
                self.counts[f"invalid_{kind}"] += 1
                continue
            if kind == "heater":
                self.heater.add(
                    msg.pouch,
                    msg.t_ns,
                    msg.level,
                    (msg.cycle, msg.repeat),
                    heartbeat=msg.reason == "heartbeat",
                )
            else:
                self._truth(self.pouches.setdefault(msg.pouch, _Pouch()), msg)
        self.now = END
        for name, p in self.pouches.items():
            if p.segment is not None:
                yield from self._close(name, p)
        self.counts.update(self.intake.counts)

    @staticmethod
    def _truth(p: _Pouch, msg: Truth) -> None:
        row = (np.array(msg.markers, dtype=np.float64), msg.height_mm)
        s = p.segment
        i = s.find(msg.seq) if s is not None else None
        if i is not None:
            s.set_truth(i, *row)
        elif s is None or msg.seq > s.seq[s.n - 1]:
            p.early_truth[msg.seq] = row

    def _frame(self, a: Accepted) -> Iterator[Segment]:
        p = self.pouches.setdefault(a.pouch, _Pouch())
        truth = p.early_truth.pop(a.seq, None)
        if p.early_truth:  # what is older than this frame never gets one
            p.early_truth = {q: r for q, r in p.early_truth.items() if q > a.seq}
        if a.reset and p.segment is not None:
            yield from self._close(a.pouch, p)
        if not (a.settled and a.known):
            if a.settled:
                self.counts["sign_pending"] += 1  # no height sign known yet: nothing to learn
            return  # the daemon's estimates of these frames are warming up, or carry no height
        cmd = self.heater.command_at(a.pouch, a.t_ns)
        level, heating = (0.0, (None, None)) if cmd is None else (cmd[1], cmd[2])
        if self.cut == "cycle":
            heating = (heating[0], None)  # the repeats of one cycle stay together
        s = p.segment
        if (s is not None and self.cut != "none"
                and (heating != s.heating or s.n >= self.max_frames)):  # fmt: skip
            yield from self._close(a.pouch, p)
        if p.segment is None:
            p.segment = _Open(p.next_index, heating, a.calibration, self.now)
            p.next_index += 1
        p.segment.append(a, a.height_mm - a.calibration.rest_height_mm, level, truth)

    def _close(self, pouch: str, p: _Pouch) -> Iterator[Segment]:
        s, n = p.segment, p.segment.n
        cal = s.calibration
        p.segment = None
        if s.opened_at < self.skip_before:
            return
        still_open = (q.segment.opened_at for q in self.pouches.values() if q.segment is not None)
        seg = Segment(
            source=self.source,
            pouch=pouch,
            index=s.index,
            cycle=s.heating[0],
            repeat=s.heating[1],
            calibration=cal,
            seq=s.seq[:n].copy(),
            t_ns=s.t_ns[:n].copy(),
            local=to_local(s.markers[:n], cal.rot, cal.origin),
            height_mm=s.height[:n].copy(),
            heater=s.heater[:n].copy(),
            opened_at=s.opened_at,
            complete_before=min((*still_open, self.now)),
        )
        if s.has_truth:
            seg.true_local = to_local(s.true[:n], cal.rot, cal.origin)
            seg.true_height_mm = s.true_h[:n].copy()
        yield seg


@nb.njit(cache=True)
def _repair_series(m: np.ndarray, margin: float) -> int:
    """The intake's repairs (:func:`repair_markers`) over a series (T, 5, 3), in place.

    Returns the first frame with every marker seen (the intake rejects frames before
    it as ``occluded_start``), or T if there is none.
    """
    first = m.shape[0]
    for i in range(m.shape[0]):
        if first == m.shape[0]:
            if not np.any(np.isnan(m[i])):
                first = i
            continue
        repair_markers(m[i], m[i - 1], margin)
    return first


def _npy_segments(
    path: Path, config: EstimatorConfig, fps: float, window: tuple[int, int] | None = None
) -> Iterator[Segment]:
    """One segment per experiment of a paper-shaped array (E, F, 16): coordinates, heater.

    The mislabelled experiments are left out (:func:`load_paper_data`). Frames carry
    no sequence numbers or clocks, so of the intake only its marker repairs apply,
    by the same kernel. True heights come with the twin's truth file, if any.
    """
    data, dropped, truth = load_paper_data(path)
    dropped = set(dropped)
    n_frames = data.shape[1]
    seq = np.arange(n_frames, dtype=np.int64)
    t_ns = np.round(seq * (1e9 / fps)).astype(np.int64)
    lo, hi = window or (0, len(data))
    for e in range(max(lo, 0), min(hi, len(data))):
        if e in dropped:
            continue
        m = np.array(data[e, :, :N_COORDS], dtype=np.float64).reshape(n_frames, 5, 3)
        first = _repair_series(m, IntakeOptions().swap_margin_mm)
        start = first + config.pose_frames - 1
        if start >= n_frames:
            continue
        cal = calibrate(m[first : start + 1])
        rest = slice(start, None)
        seg = Segment(
            source=str(path),
            pouch=f"experiment-{e}",
            index=e,
            cycle=e,
            repeat=None,
            calibration=cal,
            seq=seq[rest],
            t_ns=t_ns[rest],
            local=to_local(m[rest], cal.rot, cal.origin),
            height_mm=heights(m[rest]) - cal.rest_height_mm,
            heater=np.array(data[e, rest, N_COORDS], dtype=np.float64),
            opened_at=e,
            complete_before=e + 1,
        )
        if truth is not None:
            seg.true_height_mm = np.array(truth[e, rest], dtype=np.float64)
        yield seg
