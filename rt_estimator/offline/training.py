"""Training: recordings → segments → streaming ridge readout → a model file.

A **segment** is a stretch of one pouch's frames over which a reservoir runs
without a restart. Recordings are read as the daemon reads the bus: every
marker frame is judged by the same :class:`.intake.Intake` (occlusions filled,
corner label swaps undone, duplicates dropped, gaps found); each pouch is
calibrated (:func:`.geometry.calibrate`) from its first ``pose_frames`` frames,
and its segment starts on the frame where the calibration settles, as
:class:`.estimator.Estimator` restarts the reservoir there; a gap or a source
restart ends a segment (and recalibrates if the corners moved). The heater state
of a frame is :func:`.estimator.heater_at` of the recorded commands, exactly the
daemon's lookup. For training, segments are also cut where the heater schedule
starts a new cycle (``HeaterCommand.cycle``), so whole cycles can be held out, and
after :data:`MAX_SEGMENT_S`.

The **split** is by segment, never by frame: within each (recording, pouch),
every block of ten consecutive segments is shuffled by the seed and dealt out as
test, validation and training segments in the requested proportions.

**Training** is one pass over the recordings. Each segment runs through the
reservoir of every *candidate* (a reservoir spec with an input encoding), and its
features are summed into that candidate's training or validation ridge
accumulator: memory is constant in the recording length. Then, per candidate,
every ridge β is solved from one eigendecomposition, each output keeps the β with
the least validation error (outputs are independent columns of a ridge
readout), and the candidate with the lowest validation NRMSE of the centre
marker's height coordinate wins. The test segments are never looked at here:
``rt-estimator train`` scores the model on them afterwards
(:func:`.evaluation.evaluate`) and stores the numbers in the model file.
"""

from __future__ import annotations

import argparse
import datetime
import itertools
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import msgspec
import numba as nb
import numpy as np
from tqdm import tqdm

from .actuator import derive_rng
from .config import EstimatorConfig
from .estimator import HEATER_LAG_NS, heater_at
from .geometry import Calibration, calibrate, heights, to_global, to_local
from .intake import Accepted, Intake, IntakeOptions, _repair
from .messages import CENTRE, CORNERS, HeaterCommand, MessageError, Truth, decode
from .model import Model
from .readout import (
    DEFAULT_HORIZONS,
    N_COORDS,
    InputEncoding,
    RidgeAccumulator,
    accumulate,
)
from .replay import read_raw, recording_files
from .reservoir import Reservoir, ReservoirSpec, input_weights

__all__ = [
    "DEFAULT_BETAS",
    "Candidate",
    "Segment",
    "Split",
    "TrainResult",
    "encode_segment",
    "load_paper_data",
    "read_segments",
    "train",
]

DEFAULT_BETAS = (0.0, *np.logspace(-8, 4, 13).tolist())
"""Ridge parameters tried on validation (β = 0 is the reference's pinv)."""

ROLES = ("train", "val", "test")
_BLOCK = 10
"""Segments dealt out per shuffled block of the split."""
_CENTRE_Z = 3 * CENTRE + 2
"""Index of the centre marker's local z, the height coordinate, in a 15-block."""
MAX_SEGMENT_S = 600.0
"""Training segments are also cut after this long: a recording without heater cycles
(a rig driven by hand) still streams in bounded pieces."""


# --- segments -----------------------------------------------------------------------------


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
    split_cycles: bool = True,
    counts: Counter | None = None,
) -> Iterator[Segment]:
    """The segments of one recording: an MCAP file, a directory of them, or a paper-shaped .npy.

    Segments are yielded as they end, so memory holds only the open segment of each
    pouch. ``split_cycles`` also cuts at heater-cycle boundaries and after
    :data:`MAX_SEGMENT_S` (training); without it a segment runs until a gap, as the
    daemon's reservoir does (evaluation). ``counts`` receives what the intake
    rejected or repaired.
    """
    config = config or EstimatorConfig()
    counts = Counter() if counts is None else counts
    path = Path(source)
    if not path.exists():
        raise ValueError(f"{path}: no such recording")
    if path.suffix == ".npy":
        yield from _npy_segments(path, config, fps)
        return
    if not recording_files(path):
        raise ValueError(f"{path}: no MCAP recording there")
    yield from _Reader(str(source), config, fps, split_cycles, counts).segments()


class _Open:
    """The frames of a segment still being read, in arrays that grow by doubling."""

    def __init__(self, index: int, cycle: int | None) -> None:
        self.index, self.cycle, self.n = index, cycle, 0
        self.seq = np.empty(0, dtype=np.int64)
        self.t_ns = np.empty(0, dtype=np.int64)
        self.markers = np.empty((0, 5, 3))
        self.height = np.empty(0)
        self.true = np.empty((0, 5, 3))
        self.true_h = np.empty(0)
        self.has_truth = False

    def append(self, a: Accepted, height: float, truth: tuple[np.ndarray, float] | None) -> None:
        if self.n == len(self.seq):
            size = max(1024, 2 * self.n)
            for name in ("seq", "t_ns", "markers", "height", "true", "true_h"):
                old = getattr(self, name)
                grown = np.full((size, *old.shape[1:]), np.nan if old.dtype.kind == "f" else 0,
                                dtype=old.dtype)  # fmt: skip
                grown[: self.n] = old[: self.n]
                setattr(self, name, grown)
        i = self.n
        self.seq[i], self.t_ns[i], self.markers[i], self.height[i] = (
            a.frame.seq, a.frame.t_ns, a.markers, height,
        )  # fmt: skip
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
    calibration: Calibration | None = None
    rest_sum: np.ndarray | None = None
    """Sum of the frames of a calibration in progress (None: settled)."""
    rest_n: int = 0
    segment: _Open | None = None
    next_index: int = 0
    cmd_t: list[int] = field(default_factory=list)
    cmd_level: list[float] = field(default_factory=list)
    cmd_cycle: list[int | None] = field(default_factory=list)
    early_truth: dict[int, tuple[np.ndarray, float]] = field(default_factory=dict)
    """Truth that came before its frame, by sequence number."""


class _Reader:
    """Turns one recording's messages into segments, pouch by pouch, in log-time order."""

    def __init__(
        self, source: str, config: EstimatorConfig, fps: float, split: bool, counts: Counter
    ) -> None:
        self.source, self.config, self.split, self.counts = source, config, split, counts
        self.max_frames = round(MAX_SEGMENT_S * fps)
        self.intake = Intake(
            IntakeOptions(
                gap_frames=config.gap_frames,
                fps=fps,
                max_pouches=config.max_pouches,
                allow=frozenset(config.pouches),
            )
        )
        self.pouches: dict[str, _Pouch] = {}

    def segments(self) -> Iterator[Segment]:
        topics = ["lpm/*/markers", "lpm/*/heater", "lpm/*/truth"]
        for topic, payload, _, _ in read_raw(self.source, topics):
            kind = topic.rsplit("/", 1)[-1]
            if kind == "markers":
                judged = self.intake.judge(topic, payload)
                if isinstance(judged, Accepted):
                    yield from self._frame(judged)
                continue
            try:
                msg = decode(HeaterCommand if kind == "heater" else Truth, payload)
            except MessageError:
                self.counts[f"invalid_{kind}"] += 1
                continue
            p = self.pouches.setdefault(msg.pouch, _Pouch())
            if kind == "heater":
                p.cmd_t.append(msg.t_ns)
                p.cmd_level.append(msg.level)
                p.cmd_cycle.append(msg.cycle)
            else:
                self._truth(p, msg)
        for name, p in self.pouches.items():
            if p.segment is not None:
                yield self._close(name, p)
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
        truth = p.early_truth.pop(a.frame.seq, None)
        if p.early_truth:  # what is older than this frame never gets one
            p.early_truth = {q: r for q, r in p.early_truth.items() if q > a.frame.seq}
        if p.calibration is None:
            self._start_calibration(p)
        elif a.restart:
            if p.segment is not None:
                yield self._close(a.pouch, p)
            if self._moved(p, a.markers):
                self._start_calibration(p)
        if p.rest_sum is not None:
            p.rest_sum += a.markers
            p.rest_n += 1
            if p.rest_n == 1 or p.rest_n >= self.config.pose_frames:
                p.calibration = calibrate(p.rest_sum / p.rest_n)
            if p.rest_n < self.config.pose_frames:
                return  # the daemon's estimates of these frames are all warming up
            p.rest_sum = None
        cycle = self._cycle_at(p, a.frame.t_ns)
        if (
            p.segment is not None
            and self.split
            and (cycle != p.segment.cycle or p.segment.n >= self.max_frames)
        ):
            yield self._close(a.pouch, p)
        if p.segment is None:
            p.segment = _Open(p.next_index, cycle)
            p.next_index += 1
        p.segment.append(a, a.height_mm - p.calibration.rest_height_mm, truth)

    def _start_calibration(self, p: _Pouch) -> None:
        p.rest_sum, p.rest_n = np.zeros((5, 3)), 0

    def _moved(self, p: _Pouch, markers: np.ndarray) -> bool:
        """The daemon's test: have the corners left their calibrated places?"""
        cal = p.calibration
        rest = to_global(cal.rest_local, cal.rot, cal.origin)
        corners = list(CORNERS)
        return bool(np.max(np.abs(markers[corners] - rest[corners])) > self.config.moved_mm)

    @staticmethod
    def _cycle_at(p: _Pouch, t_ns: int) -> int | None:
        """The cycle of the command in force at a frame (the heater's own lookup rule)."""
        i = int(np.searchsorted(p.cmd_t, t_ns - HEATER_LAG_NS, "right"))
        return p.cmd_cycle[i - 1] if i else None

    def _close(self, pouch: str, p: _Pouch) -> Segment:
        s, cal, n = p.segment, p.calibration, p.segment.n
        p.segment = None
        seg = Segment(
            source=self.source,
            pouch=pouch,
            index=s.index,
            cycle=s.cycle,
            calibration=cal,
            seq=s.seq[:n].copy(),
            t_ns=s.t_ns[:n].copy(),
            local=to_local(s.markers[:n], cal.rot, cal.origin),
            height_mm=s.height[:n].copy(),
            heater=heater_at(p.cmd_t, p.cmd_level, s.t_ns[:n]),
        )
        if s.has_truth:
            seg.true_local = to_local(s.true[:n], cal.rot, cal.origin)
            seg.true_height_mm = s.true_h[:n].copy()
        # Commands before this segment's end are no longer needed, but the one in force.
        keep = max(0, int(np.searchsorted(p.cmd_t, s.t_ns[n - 1] - HEATER_LAG_NS, "right")) - 1)
        del p.cmd_t[:keep], p.cmd_level[:keep], p.cmd_cycle[:keep]
        return seg


@nb.njit(cache=True)
def _repair_series(m: np.ndarray, margin: float) -> int:
    """The intake's repairs (:func:`.intake._repair`) over a series (T, 5, 3), in place.

    Returns the first frame with every marker seen (the intake rejects frames before
    it as ``occluded_start``), or T if there is none.
    """
    first = m.shape[0]
    for i in range(m.shape[0]):
        if first == m.shape[0]:
            if not np.any(np.isnan(m[i])):
                first = i
            continue
        _repair(m[i], m[i - 1], margin)
    return first


def load_paper_data(path: str | Path) -> tuple[np.ndarray, list[int], np.ndarray | None]:
    """A paper-shaped data set (E, F, 16) (memory-mapped), the experiments to leave out, and
    the twin's true heights (E, F) if its sidecar names a truth file.

    Left out: the mislabelled experiments of the sidecar (``<name>.json``), or
    without one the published 17 of a 416-experiment set.
    """
    from .twin import PAPER_DROPPED, DatasetInfo

    path = Path(path)
    data = np.load(path, mmap_mode="r", allow_pickle=False)
    if data.ndim != 3 or data.shape[2] != N_COORDS + 1:
        raise ValueError(f"{path}: expected (experiments, frames, 16), got {data.shape}")
    sidecar = path.with_suffix(".json")
    info = msgspec.json.decode(sidecar.read_bytes(), type=DatasetInfo) if sidecar.exists() else None
    if info is not None:
        dropped = list(info.mislabelled)
    else:
        dropped = list(PAPER_DROPPED) if len(data) == len(PAPER_DROPPED) + 399 else []
    truth = None
    if info is not None and info.truth:
        # As written (relative to where `dataset` ran), else beside the data set.
        found = [p for p in (Path(info.truth), path.parent / Path(info.truth).name) if p.exists()]
        if found:
            truth = np.load(found[0], mmap_mode="r", allow_pickle=False)
    return data, dropped, truth


def _npy_segments(path: Path, config: EstimatorConfig, fps: float) -> Iterator[Segment]:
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
    for e in range(len(data)):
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
            calibration=cal,
            seq=seq[rest],
            t_ns=t_ns[rest],
            local=to_local(m[rest], cal.rot, cal.origin),
            height_mm=heights(m[rest]) - cal.rest_height_mm,
            heater=np.array(data[e, rest, N_COORDS], dtype=np.float64),
        )
        if truth is not None:
            seg.true_height_mm = np.array(truth[e, rest], dtype=np.float64)
        yield seg


# --- the split ----------------------------------------------------------------------------


class Split(msgspec.Struct, kw_only=True, frozen=True):
    """Which segments are held out: by a seeded deal of each block of ten segments."""

    seed: int = 0
    test: float = 0.2
    val: float = 0.1

    def __post_init__(self) -> None:
        n_test, n_val = round(_BLOCK * self.test), round(_BLOCK * self.val)
        if not (n_test >= 0 and n_val > 0 and n_test + n_val < _BLOCK):
            raise ValueError(
                f"test and validation fractions {self.test}, {self.val} must leave both "
                f"validation and training segments (in tenths)"
            )

    def role(self, segment: Segment) -> str:
        """``train``, ``val`` or ``test``: the same for a segment in every pass and process."""
        block, slot = divmod(segment.index, _BLOCK)
        order = derive_rng(self.seed, "split", Path(segment.source).name, segment.pouch, block)
        rank = int(np.argsort(order.permutation(_BLOCK))[slot])
        n_test, n_val = round(_BLOCK * self.test), round(_BLOCK * self.val)
        return "test" if rank < n_test else "val" if rank < n_test + n_val else "train"


# --- training -----------------------------------------------------------------------------


class Candidate(NamedTuple):
    """One choice of reservoir and input encoding, scored on validation."""

    spec: ReservoirSpec
    scale_mm: float = 1.0
    heater: bool = True
    direct_input: bool = False
    heater_scale: float = 1.0
    """The heater level is divided by this before it enters the reservoir."""

    def encoding(self) -> InputEncoding:
        """The encoding, with the default rest pose (each pouch brings its own)."""
        scale = (self.scale_mm,) * N_COORDS
        if self.heater and self.heater_scale != 1.0:
            scale += (self.heater_scale,)
        return InputEncoding(rest=(0.0,) * N_COORDS, scale=scale, heater=self.heater)

    def describe(self) -> dict[str, Any]:
        return {"variant": self.spec.variant, **msgspec.to_builtins(self.spec),
                "scale_mm": self.scale_mm,
                "heater": self.heater, "heater_scale": self.heater_scale,
                "direct_input": self.direct_input}  # fmt: skip


@dataclass
class _Fit:
    candidate: Candidate
    reservoir: Reservoir
    encoding: InputEncoding
    acc: dict[str, RidgeAccumulator | None]


@dataclass
class TrainResult:
    model: Model
    """The best candidate's model (its metrics are filled in by the evaluation)."""
    search: list[dict[str, Any]]
    """Every candidate with its validation NRMSE of the centre height coordinate, per horizon."""
    segments: list[dict[str, Any]]
    """Every segment read: source, pouch, index, cycle, frames, role."""


def train(
    sources: Sequence[str | Path],
    candidates: Sequence[Candidate],
    *,
    horizons: Sequence[int] = DEFAULT_HORIZONS,
    washout: int = 100,
    betas: Sequence[float] = DEFAULT_BETAS,
    split: Split | None = None,
    config: EstimatorConfig | None = None,
    fps: float = 120.0,
    progress: bool = True,
    role: Callable[[Segment], str] | None = None,
    budget_s: float | None = None,
    observe: Callable[[Segment, str], None] | None = None,
) -> TrainResult:
    """Fit the readout of every candidate on the training segments; keep the best on validation.

    ``role`` overrides the split (``paper-eval`` uses the paper's own). Without a
    ``budget_s`` every candidate runs in one pass over the recordings. With one, the
    search is bounded: a first pass tries the first round of candidates (one per
    variant, as :func:`candidates_from_args` orders them), and each further pass takes
    as many of the next ones as the time left allows, by the cost per candidate and
    of reading measured so far. At least one candidate is always tried; the ones left
    are recorded as skipped. Only training and validation segments are run.
    ``observe(segment, role)`` sees every segment of the first pass (the ARX baseline
    fits on the same frames this way).
    """
    if not candidates:
        raise ValueError("no candidates to train")
    if budget_s is not None and not budget_s > 0:
        raise ValueError(f"budget must be > 0 seconds, got {budget_s}")
    split = split or Split()
    role = role or split.role
    horizons = tuple(int(h) for h in horizons)
    started = time.monotonic()
    n_variants = len({c.spec.variant for c in candidates})
    batch = len(candidates) if budget_s is None else n_variants
    done, passes, search, best, first = 0, [], [], None, None
    while done < len(candidates) and batch > 0:
        t_pass = time.monotonic()
        fits = [_new_fit(c) for c in candidates[done : done + batch]]
        seen, rests, rest_heights, counts, cost = _pass(sources, fits, horizons, washout,
                                                        config, fps, role, progress,
                                                        observe if first is None else None,
                                                        f"pass {len(passes) + 1}: "
                                                        f"{done + 1}–{done + len(fits)} of "
                                                        f"{len(candidates)}")  # fmt: skip
        if first is None:
            first = (seen, rests, rest_heights, counts)
        for fit, seconds in zip(fits, cost, strict=True):
            w_out, beta, score = _choose_beta(fit.acc["train"], fit.acc["val"], betas,
                                              len(horizons))  # fmt: skip
            search.append({**fit.candidate.describe(), "val_nrmse_centre_z": score.tolist(),
                           "score": float(score.mean()), "pass": len(passes) + 1,
                           "seconds": round(seconds, 3)})  # fmt: skip
            if best is None or score.mean() < best[0]:
                rows = {r: fit.acc[r].n_rows for r in ("train", "val")}
                best = (score.mean(), fit, w_out, beta, rows)
            fit.acc = {}  # the next pass needs the memory, not these sums
        elapsed = time.monotonic() - t_pass
        passes.append({"candidates": len(fits), "seconds": round(elapsed, 3)})
        done += len(fits)
        if budget_s is not None:
            per_candidate = sum(cost) / len(cost)
            reading = max(elapsed - sum(cost), 0.0)
            left = budget_s - (time.monotonic() - started) - reading
            batch = int(left // per_candidate) if per_candidate > 0 else len(candidates)
    for c in candidates[done:]:
        search.append({**c.describe(), "skipped": "budget"})
    seen, rests, rest_heights, counts = first
    _, fit, w_out, beta, rows = best
    c = fit.candidate
    enc = msgspec.structs.replace(
        fit.encoding, rest=tuple(map(float, np.mean(rests, axis=0).ravel()))
    )
    frames = Counter()
    for s in seen:
        frames[s["role"]] += s["frames"]
    model = Model(
        spec=c.spec,
        w_in=fit.reservoir.w_in,
        encoding=enc,
        horizons=horizons,
        w_out=w_out,
        fps=fps,
        washout=washout,
        direct_input=c.direct_input,
        rest_height_mm=float(np.mean(rest_heights)),
        provenance={
            "recordings": [str(s) for s in sources],
            "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "frames": dict(frames),
            "rows": rows,
            "split": {**msgspec.to_builtins(split), "by": "segment (heater cycle)"}
            if role == split.role
            else {"by": "caller"},
            "segments": seen,
            "intake": dict(counts),
            "beta_per_output": beta.tolist(),
            "search": search,
            "search_info": {
                "chosen_on": "validation segments (mean centre-height NRMSE over horizons)",
                "candidates": len(candidates),
                "tried": done,
                "budget_s": budget_s,
                "seconds": round(time.monotonic() - started, 3),
                "passes": passes,
            },
        },
    )
    return TrainResult(model, search, seen)


def _new_fit(c: Candidate) -> _Fit:
    enc = c.encoding()
    res = Reservoir(c.spec, input_weights(c.spec, enc.n_inputs))
    return _Fit(c, res, enc, {"train": None, "val": None})


def _pass(sources, fits, horizons, washout, config, fps, role, progress, observe, desc):
    """One pass over the recordings: every training and validation segment through ``fits``.

    Returns the segments seen, the training pouches' rest poses and heights, the
    intake counts and the seconds spent on each fit (the rest of the pass is reading).
    """
    seen: list[dict[str, Any]] = []
    rests: list[np.ndarray] = []
    rest_heights: list[float] = []
    counts: Counter = Counter()
    cost = [0.0] * len(fits)
    with tqdm(unit="frame", unit_scale=True, disable=not progress, desc=desc) as bar:
        for src in sources:
            for seg in read_segments(src, config=config, fps=fps, counts=counts):
                r = role(seg)
                seen.append({"source": str(src), "pouch": seg.pouch, "index": seg.index,
                             "cycle": seg.cycle, "frames": len(seg), "role": r})  # fmt: skip
                if observe is not None:
                    observe(seg, r)
                if r == "train":
                    rests.append(seg.calibration.rest_local)
                    rest_heights.append(seg.calibration.rest_height_mm)
                if r in ("train", "val"):  # test segments are never run here
                    for i, fit in enumerate(fits):
                        t0 = time.monotonic()
                        u, z = encode_segment(seg, fit.encoding)
                        fit.acc[r] = accumulate(fit.reservoir, [(u, z)], horizons,
                                                washout=washout,
                                                direct_input=fit.candidate.direct_input,
                                                progress=False, into=fit.acc[r])  # fmt: skip
                        cost[i] += time.monotonic() - t0
                bar.update(len(seg))
    for r in ("train", "val"):
        if not any(fit.acc[r] is not None and fit.acc[r].n_rows for fit in fits):
            raise ValueError(
                f"no {r} frames: {len(seen)} segments read "
                f"({dict(Counter(s['role'] for s in seen))}); "
                f"record longer, add recordings or change the split"
            )
    return seen, rests, rest_heights, counts, cost


def _choose_beta(
    train_acc: RidgeAccumulator, val_acc: RidgeAccumulator, betas: Sequence[float], n_h: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """W_out with each output's β chosen on validation, those β, and the validation NRMSE of
    the centre marker's height coordinate per horizon."""
    ws = train_acc.solve_many(betas)
    sse = np.stack([val_acc.errors(w) for w in ws])  # (n_β, K)
    pick = np.argmin(sse, axis=0)
    cols = np.arange(ws.shape[2])
    w_out = ws[pick, :, cols].T
    nrmse = np.sqrt(sse[pick, cols] / val_acc.n_rows / np.maximum(val_acc.target_var, 1e-300))
    centre = nrmse.reshape(n_h, N_COORDS)[:, _CENTRE_Z]
    return w_out, np.asarray(betas)[pick], centre


# --- the command --------------------------------------------------------------------------


VARIANTS = ("physres", "esn", "leaky-physres")
"""Every reservoir variant, in the order ``--variant all`` tries them."""
VARIANT_FIELDS = {
    "physres": ("alpha", "lam"),
    "esn": ("leak", "spectral_radius", "input_scaling", "degree", "bias"),
    "leaky-physres": ("alpha", "lam", "leak"),
}
"""The spec fields each variant reads (besides n_units and tau): only these multiply its grid."""
_ENCODING = ("scale_mm", "heater", "heater_scale", "direct_input")
MAX_CANDIDATES, MAX_BUDGETED = 32, 512
"""Grid sizes allowed without a time budget (each costs a training pass) and with one."""


def candidates_from_args(args: argparse.Namespace) -> list[Candidate]:
    """Every combination of the comma-separated hyper-parameter flags, per variant.

    ``--variant`` is one variant, a comma list or ``all``; each variant's grid covers
    its own fields only. A flag's value may differ per variant: ``esn:1/300`` is 1 for
    the ESN and 300 for the others. Order: the first combination of each variant (all
    first values), then the rest of each grid in a seeded shuffle, the variants taking
    turns, so that a time budget (``--budget``) samples every variant's grid evenly.
    """
    names = VARIANTS if args.variant.strip() == "all" else [
        v.strip() for v in args.variant.split(",")
    ]  # fmt: skip
    for v in names:
        if v not in VARIANTS:
            raise ValueError(f"unknown variant {v!r}: one of {', '.join(VARIANTS)} or all")
    names = list(dict.fromkeys(names))
    flags = {"n_units": (args.units, int), "tau": (args.tau, int),
             "alpha": (args.alpha, float), "lam": (args.lam, int), "leak": (args.leak, float),
             "spectral_radius": (args.spectral_radius, float),
             "input_scaling": (args.input_scaling, float), "degree": (args.degree, int),
             "bias": (args.bias, float), "scale_mm": (args.scale, float),
             "heater": (args.heater, bool), "heater_scale": (args.heater_scale, float),
             "direct_input": (args.direct_input, bool)}  # fmt: skip
    per_variant = []
    for v in names:
        keys = ["n_units", "tau", *VARIANT_FIELDS[v], *_ENCODING]
        grid = {k: _values(flags[k][0], flags[k][1], v) for k in keys}
        combos = list(itertools.product(*grid.values()))
        order = [0, *(1 + np.random.default_rng([args.seed, len(per_variant)])
                      .permutation(len(combos) - 1))]  # fmt: skip
        out = []
        for i in order:
            kw = dict(zip(grid, combos[i], strict=True))
            enc = {k: kw.pop(k) for k in _ENCODING}
            out.append(Candidate(ReservoirSpec(variant=v, seed=args.seed, **kw), **enc))
        per_variant.append(out)
    cands = [c for row in itertools.zip_longest(*per_variant) for c in row if c is not None]
    limit = MAX_CANDIDATES if getattr(args, "budget", None) is None else MAX_BUDGETED
    if len(cands) > limit:
        raise ValueError(
            f"{len(cands)} candidates: at most {MAX_CANDIDATES} (each costs a training pass), "
            f"or {MAX_BUDGETED} with --budget"
        )
    return cands


def _values(text: str, kind: type, variant: str) -> list:
    """The values of a flag for ``variant``: ``a,b`` for all, or ``esn:a,b/c`` per variant."""
    chosen = None
    for group in str(text).split("/"):
        name, sep, vals = group.rpartition(":")
        if sep and name.strip() == variant:
            chosen = vals
            break
        if not sep and chosen is None:
            chosen = group
    if chosen is None:
        raise ValueError(f"{text!r} gives no value for {variant}")
    out = []
    for v in chosen.split(","):
        v = v.strip().lower()
        out.append({"on": True, "off": False}[v] if kind is bool else kind(v))
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The flags of ``rt-estimator train``."""
    p.add_argument("files", nargs="+", type=Path, help="MCAP recordings, directories, or data.npy")
    p.add_argument("-o", "--output", type=Path, required=True, help="model file to write (.npz)")
    p.add_argument("--horizons", default="1,30,60,120", help="frames ahead (default 1,30,60,120)")
    p.add_argument(
        "--variant",
        default="physres",
        help=f"{', '.join(VARIANTS)}, a comma list of them, or all (physres)",
    )
    p.add_argument(
        "--budget",
        type=float,
        default=None,
        metavar="SECONDS",
        help="bound the search: try candidates in passes while time is left "
        "(default: try every candidate in one pass)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the reservoir weights (0)")
    p.add_argument("--washout", type=int, default=100, help="frames left out after a restart")
    g = p.add_argument_group(
        "hyper-parameters (a comma-separated list tries each; the best on validation wins; "
        "'esn:1/300' gives the ESN 1 and the other variants 300)"
    )
    g.add_argument("--units", default="1000", help="reservoir size N (1000)")
    g.add_argument("--scale", default="1", help="input scale, mm per unit of input (1)")
    g.add_argument("--heater", default="on", help="heater state as an input: on, off (on)")
    g.add_argument("--heater-scale", default="1", help="the heater input is level / this (1)")
    g.add_argument("--direct-input", default="off", help="readout of [x, u, 1]: on, off (off)")
    g.add_argument("--alpha", default="1", help="physres, leaky-physres: sigmoid scaling α (1)")
    g.add_argument("--lam", default="1", help="physres, leaky-physres: latency λ (1)")
    g.add_argument("--tau", default="1", help="state delay τ (1)")
    d = ReservoirSpec()
    g.add_argument("--leak", default=str(d.leak), help=f"esn, leaky-physres: leak rate ({d.leak})")
    g.add_argument("--spectral-radius", default=str(d.spectral_radius),
                   help=f"esn: ρ of W ({d.spectral_radius})")  # fmt: skip
    g.add_argument("--input-scaling", default=str(d.input_scaling),
                   help=f"esn: W_in range ±s ({d.input_scaling})")  # fmt: skip
    g.add_argument(
        "--degree",
        default=str(d.degree),
        help=f"esn: inputs per unit, = units for a dense W ({d.degree})",
    )
    g.add_argument("--bias", default=str(d.bias), help=f"esn: bias range ±b ({d.bias})")
    s = p.add_argument_group("split (by segment: heater cycles, cut at gaps)")
    s.add_argument("--test-fraction", type=float, default=0.2, help="held out for the test (0.2)")
    s.add_argument("--val-fraction", type=float, default=0.1, help="to choose β and more (0.1)")
    s.add_argument("--split-seed", type=int, default=0)
    p.add_argument("--config", type=Path, help="estimator TOML (pose_frames, gap_frames, …)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")


def main(args: argparse.Namespace) -> int:
    """``rt-estimator train``: fit, score on the held-out segments, write the model."""
    from .config import load_config
    from .evaluation import ArxFit, evaluate, format_table
    from .model import save_model

    horizons = [int(h) for h in args.horizons.split(",")]
    config = load_config(args.config)
    split = Split(seed=args.split_seed, test=args.test_fraction, val=args.val_fraction)
    arx = ArxFit(horizons, args.washout)
    result = train(
        args.files,
        candidates_from_args(args),
        horizons=horizons,
        washout=args.washout,
        split=split,
        config=config,
        progress=not args.quiet,
        budget_s=args.budget,
        observe=arx.add,
    )
    model = result.model
    if len(result.search) > 1:
        print("candidates (validation NRMSE of the centre marker's height coordinate):")
        info = model.provenance["search_info"]
        print(f"{info['tried']} of {info['candidates']} tried in {info['seconds']:.0f} s")
        for row in sorted(result.search, key=lambda r: r.get("score", np.inf)):
            if "score" not in row:
                continue
            keys = ("variant", "n_units", "scale_mm", "heater", "heater_scale", "direct_input",
                    "leak", "spectral_radius", "input_scaling", "degree", "alpha", "lam",
                    "tau")  # fmt: skip
            desc = " ".join(f"{k}={row[k]}" for k in keys if k in row)
            print(f"  {row['score']:.4f}  {desc}")
    tests = (
        seg
        for src in args.files
        for seg in read_segments(src, config=config, fps=model.fps)
        if split.role(seg) == "test"
    )
    report = evaluate(
        {model.spec.variant: model},
        tests,
        progress=not args.quiet,
        arx=arx.result(fitted_on="the model's training and validation segments")
        if all(arx.frames.values())
        else None,  # segments too short for its washout and horizons: no ARX column
    )
    model = model.replace(metrics={"test": msgspec.to_builtins(report)})
    save_model(args.output, model)
    print(format_table(report, title=f"held-out segments ({report.frames} frames)"))
    print(f"{args.output}: model {model.model_id}, {model.spec.variant} N={model.spec.n_units}, "
          f"trained on {model.provenance['frames'].get('train', 0)} frames")  # fmt: skip
    return 0
