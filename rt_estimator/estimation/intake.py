"""Frame hygiene and calibration: what arrives, made clean, or a reason — one frame or a rig's tick.

A capture system misbehaves in known ways (malformed, duplicated, reordered or missing
frames, occlusions, swapped corner labels, a restarted source, a wrong clock) and a
neighbour on the bus can misbehave on purpose: each case has one defined answer,
counted by reason (the table is in ``docs/intake.md``). Each pouch is also calibrated
here — its local frame, rest pose and rest height — so the live estimator and the
offline reader share one definition of both. Per-pouch frames and rig frames go
through the same kernel (:func:`_judge`); nothing here does I/O.
"""

from __future__ import annotations

import math
from collections import Counter, OrderedDict, deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import msgspec
import numba as nb
import numpy as np

from ..bus.keys import parse_key, parse_rig_key
from ..bus.messages import CENTRE, CORNERS, MarkerFrame, MessageError, decode
from ..bus.rigframe import RigColumns, RigRows, decode_rig, rig_rows
from ..core import orientation as ori
from ..core.geometry import Calibration, calibrate, height, pouch_frame, to_global
from ..core.orientation import BLOCK_MAX, RING, WATCH, OrientationOptions, flip, lift, watch_step
from .calibration import PouchCalibration
from .heater import HeaterTrack

__all__ = [
    "GAP",
    "REJECTIONS",
    "RELABELLED",
    "REPAIRS",
    "RESET",
    "SOURCES",
    "UNSETTLED",
    "Accepted",
    "Batch",
    "Intake",
    "IntakeOptions",
    "Rejected",
    "repair_markers",
]

REJECTIONS = (
    "malformed",
    "bad_key",
    "unknown_pouch",
    "capacity",
    "duplicate",
    "out_of_order",
    "restart_pending",
    "inconsistent",
    "backwards",
    "future",
    "stale",
    "occluded_start",
    "occluded",
    "degenerate",
    "admission_rate",
)
"""Reasons a frame gets no estimate."""
REPAIRS = ("filled", "relabelled", "gap", "restart", "clock_jump", "reoriented")
"""Things put right on frames that still get an estimate."""
SOURCES = ("winding", "rest", "heating", "departure", "config", "file", "kept")
"""Where a pouch's height sign comes from: the first two are priors (the sign is pending,
heights and volumes are not published), the others decide it."""
_WINDING, _REST_PRIOR, _HEATING, _DEPARTURE, _CONFIG, _FILE, _KEPT = range(len(SOURCES))

_CORNERS = np.array(CORNERS)
_NAN3 = (math.nan, math.nan, math.nan)
COUNTED = (*REJECTIONS, *REPAIRS, "accepted", "missing")
"""Everything the intake counts; a rejection's code is its index + 1 (0: accepted)."""
(
    _DUPLICATE,
    _OUT_OF_ORDER,
    _RESTART_PENDING,
    _INCONSISTENT,
    _BACKWARDS,
    _FUTURE,
    _STALE,
    _OCCLUDED_START,
    _OCCLUDED,
    _DEGENERATE,
) = (REJECTIONS.index(r) + 1 for r in REJECTIONS[4:14])
(_N_FILLED, _N_RELABELLED, _N_GAP, _N_RESTART, _N_CLOCK_JUMP, _N_REORIENTED, _N_ACCEPTED,
 _N_MISSING) = range(len(REJECTIONS), len(COUNTED))  # fmt: skip
# Flags of an accepted frame.
_RESET, _GAP, _RESTART, _RELABELLED, _CLOCK_JUMP, _CALIBRATE, _UNSETTLED, _WATCHED, _UNFIT = (
    1 << i for i in range(9)
)
RESET, GAP, RELABELLED, UNSETTLED = _RESET, _GAP, _RELABELLED, _UNSETTLED
_MALFORMED, _UNKNOWN_POUCH, _CAPACITY, _ADMISSION_RATE = (
    REJECTIONS.index(r) + 1 for r in ("malformed", "unknown_pouch", "capacity", "admission_rate")
)
_WORDS = {"capacity": "no slot free, nor one silent long enough to give",
          "unknown_pouch": "not served here",
          "admission_rate": "more new pouches than the admission rate lets in; a pouch that "
                            "keeps coming goes first on a later frame"}  # fmt: skip
_KEYS = 4096
"""Key expressions remembered by :meth:`Intake.decode_frame` (then it starts afresh)."""


@dataclass(frozen=True)
class IntakeOptions:
    gap_frames: int = 12
    """More missing frames than this in a row (0.1 s at 120 Hz) restart the pouch's state."""
    restart_after_s: float = 1.0
    """A sequence number that goes back, on a frame this much newer, may be a source restart."""
    restart_frames: int = 3
    """Consecutive frames of the new sequence it takes to believe a restart (one frame's word
    is not enough: a spoofed frame must not restart a pouch)."""
    clock_jump_s: float = 1.0
    """A timestamp this far from what the sequence implies is counted as a clock jump."""
    fps: float = 120.0
    max_pouches: int = 1024
    allow: frozenset[str] = frozenset()
    """Pouches to serve; empty means any valid id (up to ``max_pouches``)."""
    swap_margin_mm: float = 1.0
    """A relabelling must explain the frame better than the labels by this much (summed)."""
    fill_frames: int = 60
    """A marker occluded longer than this (0.5 s at 120 Hz) is no longer filled: rejected."""
    pose_frames: int = 24
    """Frames averaged to calibrate a pouch (local frame, rest pose) when it first appears."""
    moved_mm: float = 3.0
    """After a restart, corners this far from their calibrated places mean: calibrate again."""
    rest_height_mm: Mapping[str, float] = field(default_factory=dict)
    """Per-pouch rest height of the centre marker, instead of the calibrated one."""
    future_s: float | None = None
    """Frames stamped more than this ahead of the receiver's clock are refused (None: no check;
    the estimator sets it, offline readers do not)."""
    stale_s: float | None = None
    """Frames stamped more than this behind the receiver's clock are refused (None: no check)."""
    orientation: str = "auto"
    """The height sign: learnt from each pouch's first inflation ("auto"), or fixed ("+1":
    the paper's corner winding, "-1": its mirror image); :mod:`..core.orientation`."""
    orientation_by_pouch: Mapping[str, str] = field(default_factory=dict)
    calibration: Mapping[str, PouchCalibration] = field(default_factory=dict)
    """What a calibration file knows of pouches (sign, rest pose, heater): served from their
    first frame, unless their markers no longer fit it (moved: then learnt again)."""
    heater_of: Mapping[str, str] = field(default_factory=dict)
    """The pouch whose heater commands move this one, where it is not its own (wiring)."""
    orientation_options: OrientationOptions | None = None
    """The sign's and the rest's thresholds (None: the defaults at ``fps``)."""
    idle_s: float = 2.0
    """A pouch silent this long gives its slot to a new one when all slots are taken."""
    expire_s: float = 60.0
    """A pouch silent this long is forgotten (its next frame starts it again)."""
    max_source_pouches: int | None = None
    """Slots one source may hold: a rig (by name), or the per-pouch frames together. None:
    ``max_pouches`` less a sixteenth, so a flood from one source leaves room for the others
    (a NatNet rig is ≤ 870 pouches: DESIGN.md §14)."""
    max_rigs: int = 256
    """Rig names remembered (least recently heard forgotten first: a rig's entry is only
    what its last tick taught, its pouches keep their slots)."""
    admit_burst: int = 64
    """New pouches one source may be given slots for at once (a rig of up to 64 starts
    whole); then ``admit_rate_hz``."""
    admit_rate_hz: float = 480.0
    """New pouches one source may be given slots for per second, sustained. Each costs
    about 0.3 ms (a calibration, a reservoir reset), so this bounds what a flood of new
    ids costs, however many a tick it lists: four a tick at 120 Hz."""
    shared_admit_rate_hz: float = 120.0
    """What sources serving no settled pouch yet (a rig name never heard before) share, on
    top of their own budget (``admit_burst`` at once): a new name a tick buys nothing, and
    such a source's ticks are read only for the rows it can be served for."""
    total_admit_rate_hz: float = 960.0
    """What every source shares (``admit_burst`` at once): however many sources there are,
    new pouches cost at most 8 × 0.3 ms a tick. Five rigs of 200 are served in full
    1.3 s after their first tick, a rig of 100 in 0.2 s."""
    newcomer_cpu: float = 0.2
    """The share of a core a rig serving no settled pouch yet may spend on refusals (live,
    as the daemon measures its ticks, :meth:`Intake.charge_rig`); beyond it its ticks are
    refused unread (``admission_rate``). A tick of 4096 junk ids costs 2–5 ms in the daemon,
    a third of a core or more at 120 Hz; a rig given every pouch it lists spends nothing."""
    shared_newcomer_cpu: float = 0.3
    """What all such rigs share (a new rig name's first tick draws on this only): whatever
    a flood sends, under however many names, it costs at most this, and a rig that serves a
    settled pouch is never refused for it."""
    newcomer_cpu_burst_s: float = 0.03
    """What may be spent at once before those shares apply: a larger burst lets a flood's
    first ticks delay a served rig's (bench_flood)."""

    @property
    def source_pouches(self) -> int:
        if self.max_source_pouches is not None:
            return max(1, min(self.max_source_pouches, self.max_pouches))
        return max(1, self.max_pouches - self.max_pouches // 16)


@dataclass(slots=True)
class Accepted:
    """A clean frame, ready to step the reservoir."""

    pouch: str
    seq: int
    t_ns: int
    slot: int
    markers: np.ndarray
    """(5, 3) float64 capture coordinates, occlusions filled and labels repaired."""
    reset: bool
    """The pouch's reservoir must start again on this frame: its first frame, a new
    calibration, a gap or a source restart."""
    calibration: Calibration
    """The pouch's calibration as of this frame (provisional until ``settled``)."""
    settled: bool
    """The calibration has its ``pose_frames``: estimates before that are warming up."""
    gap: bool
    filled: list[int]
    relabelled: bool
    height_mm: float
    """Measured centre height above the corner plane (rest value not yet subtracted)."""
    known: bool = True
    """The pouch's height sign and rest are decided (else its estimates carry no height)."""
    heater: float = 0.0
    """The heater level in force (0 when no command is known)."""


@dataclass(slots=True)
class Rejected:
    reason: str
    detail: str
    pouch: str | None = None


@dataclass(slots=True)
class Batch:
    """Frames judged together (a rig's tick, or per-pouch frames drained at once), as arrays.

    Column i is ``pouches[i]``; ``code[i] == 0`` means accepted, else it is the index + 1 in
    :data:`REJECTIONS` of the reason. Only the accepted rows are in :attr:`accepted`.
    """

    pouches: list[str]
    """Each row's pouch ("" for a rig frame's pouch without a valid id)."""
    ints: np.ndarray
    """(6, P) int64, a column per frame: slot, seq, t_ns, code, flags, filled markers (bits)
    — one array, so a batch of one frame costs as few array operations as a large one."""
    markers: np.ndarray
    """(P, 5, 3) as repaired (rows of rejected frames are left as they came)."""
    height_mm: np.ndarray
    events: int
    """Rows that are not plain accepted frames (a rejection, a reset, a calibration): when
    0, every row is accepted and none needs a reset, the common case of a rig's tick."""
    heater: np.ndarray | None = None
    """(P,) the heater level in force for each frame (NaN: no command known; None: none is
    known for any pouch)."""
    details: dict[int, str] = field(default_factory=dict)
    """Words for refused rows, where the code alone does not say it (a bad pouch's)."""
    tick: tuple[int, int] | None = None
    """A rig frame's (seq, t_ns): its answer's, even when it lists no pouch."""
    left_out: int = 0
    """A rig frame's rows refused unread (``admission_rate``): not among ``pouches``."""
    left_out_pouches: list[str] = field(default_factory=list)
    """Their pouches, each once, as far as they were read (the first rows of the tick)."""

    slots = property(lambda self: self.ints[0])
    seq = property(lambda self: self.ints[1])
    t_ns = property(lambda self: self.ints[2])
    code = property(lambda self: self.ints[3])
    flags = property(lambda self: self.ints[4])
    filled = property(lambda self: self.ints[5])

    @property
    def accepted(self) -> np.ndarray:
        if not self.events:
            return _every_row(len(self.pouches))
        return (self.ints[3] == 0).nonzero()[0]

    @property
    def rejected(self) -> list[Rejected]:
        """The refused rows, in order, as :class:`Rejected` (made when asked: a flood's tick
        has thousands, and what they cost is counted already)."""
        if not self.events:
            return []
        return [self._rejected_row(i) for i in np.flatnonzero(self.ints[3]).tolist()]

    def refused(self) -> dict[str, list[str]]:
        """The refused pouches by reason (a pouch without a valid id is counted, not named)."""
        if not self.events and not self.left_out:
            return {}
        code, out = self.ints[3], {}
        for c in np.unique(code[code > 0]).tolist():
            names = [self.pouches[i] for i in np.flatnonzero(code == c).tolist()]
            if named := [n for n in names if n]:
                out[REJECTIONS[c - 1]] = named
        if self.left_out_pouches:
            out.setdefault("admission_rate", []).extend(self.left_out_pouches)
        return out

    def first_refusals(self) -> list[Rejected]:
        """One refused row per reason (what a rate-limited log needs of a flood's tick)."""
        if not self.events and not self.left_out:
            return []
        code = self.ints[3]
        reasons, first = np.unique(code, return_index=True)
        out = [self._rejected_row(int(i)) for c, i in zip(reasons.tolist(), first.tolist(),
                                                         strict=True) if c]  # fmt: skip
        if self.left_out and _ADMISSION_RATE not in reasons:
            pouch = self.left_out_pouches[0] if self.left_out_pouches else None
            out.append(Rejected("admission_rate", _WORDS["admission_rate"], pouch))
        return out

    def _rejected_row(self, i: int) -> Rejected:
        seq, t_ns, reason = self.ints[1, i], self.ints[2, i], REJECTIONS[self.ints[3, i] - 1]
        pouch = self.pouches[i] or None
        detail = self.details.get(i)
        if detail is None:
            words = _WORDS.get(reason)
            detail = f"{pouch!r}: {words}" if words else f"seq {seq} at {t_ns} ns"
        return Rejected(reason, detail, pouch)

    def has(self, flag: int) -> np.ndarray:
        """Rows with ``flag`` (:data:`RESET`, :data:`GAP`, :data:`RELABELLED`,
        :data:`UNSETTLED`) set."""
        return (self.ints[4] & flag) != 0

    def reset(self, i: int) -> bool:
        return bool(self.ints[4, i] & _RESET)

    def gap(self, i: int) -> bool:
        return bool(self.ints[4, i] & _GAP)

    def relabelled(self, i: int) -> bool:
        return bool(self.ints[4, i] & _RELABELLED)

    def filled_markers(self, i: int) -> list[int]:
        bits = int(self.ints[5, i])
        return [k for k in range(5) if bits >> k & 1] if bits else []


_ROWS: dict[int, np.ndarray] = {}


def _every_row(n: int) -> np.ndarray:
    """``arange(n)``, read-only and made once per size (a batch of one needs it 120 times a
    second per pouch)."""
    rows = _ROWS.get(n)
    if rows is None:
        if len(_ROWS) > 4096:
            _ROWS.clear()
        rows = _ROWS[n] = np.arange(n)
        rows.flags.writeable = False
    return rows


class Intake:
    """Judges frames pouch by pouch, each pouch in a slot; counts every decision by reason.

    It also learns each pouch's calibration — its height sign, rest pose and rest height
    (:mod:`..core.orientation`) — for which it needs the heater commands: set
    :attr:`heater` to the track they go into.
    """

    def __init__(self, options: IntakeOptions | None = None) -> None:
        self.options = opts = options or IntakeOptions()
        self.heater: HeaterTrack | None = None
        """The heater commands heard (the estimator's or the offline reader's track)."""
        self._tally = np.zeros(len(COUNTED) + 1, dtype=np.int64)
        """Counts by :data:`COUNTED` (shifted by one: index 0 is unused), kept by the kernel."""
        self._other: Counter = Counter()
        n = opts.max_pouches
        self._slot_of: dict[str, int] = {}
        self._pouch_of: list[str | None] = [None] * n
        self._free = list(range(n - 1, -1, -1))
        # Per-slot state the kernel reads and writes (int64: seq, t_ns, seen_ns, …).
        self._ints = np.zeros((n, _NINT), dtype=np.int64)
        self._last = np.zeros((n, 5, 3))
        self._fill_age = np.zeros((n, 5), dtype=np.int64)
        self._cal_sum = np.zeros((n, 5, 3))
        self._cal_frames = np.zeros((n, opts.pose_frames, 5, 3))
        """The calibration's rest frames, then (settled) a ring of the latest frames: a rest
        taken again is their mean."""
        self._sign = np.ones(n)
        """Each slot's height sign (+1, −1): the winding's heights times this."""
        self._pending = np.zeros(n, dtype=bool)
        """The sign still rests on a prior (no heating from rest has decided it)."""
        self._rest_pending = np.zeros(n, dtype=bool)
        """The pouch sank below its rest with the heater off: it started warm, and its rest
        is taken again once it has cooled."""
        self._pending_view = self._pending.view()
        self._pending_view.flags.writeable = False
        self._rest_pending_view = self._rest_pending.view()
        self._rest_pending_view.flags.writeable = False
        self._source = np.zeros(n, dtype=np.int8)
        """Where each slot's sign comes from (:data:`SOURCES`)."""
        self._watching = np.zeros(n, dtype=bool)
        """Slots whose calibration has settled: the kernel watches their sign and rest."""
        self._wst = np.zeros((n, WATCH))
        self._wblk = np.zeros((n, BLOCK_MAX))
        self._wring = np.zeros((n, RING, 2))
        self.orientation_options = (opts.orientation_options
                                    or OrientationOptions(fps=opts.fps))  # fmt: skip
        self._wparams = self.orientation_options.vector()
        self._decided: OrderedDict[str, int] = OrderedDict()
        """Signs learnt of pouches no longer in a slot (bounded: ``max_pouches``)."""
        self._known: OrderedDict[str, tuple[PouchCalibration, int]] = OrderedDict(
            (p, (c, _FILE)) for p, c in opts.calibration.items()
        )
        """Calibrations to serve pouches with from their first frame: the file's (until one
        no longer fits its markers), and those learnt of pouches that left their slots (a
        reload, a long silence), with where they came from (:data:`SOURCES`)."""
        self.dirty: set[str] = set()
        """Pouches whose learnt calibration changed since :meth:`learnt` was last called."""
        self.notices: deque[tuple[str, str, str]] = deque(maxlen=256)
        """(what, pouch, detail) worth a log line: a sign decided or doubted, a warm start,
        a rest taken again, a calibration that no longer fits (the daemon logs them)."""
        self._rest = np.full((n, 5, 3), np.nan)
        """Each slot's calibrated markers at rest, in capture coordinates (the moved test)."""
        self._calibration: list[Calibration | None] = [None] * n
        self._params = np.array(
            [opts.gap_frames, opts.restart_after_s * 1e9, opts.restart_frames,
             opts.clock_jump_s * 1e9, opts.fps, opts.swap_margin_mm, opts.fill_frames,
             opts.pose_frames, opts.moved_mm,
             -1.0 if opts.future_s is None else opts.future_s * 1e9,
             -1.0 if opts.stale_s is None else opts.stale_s * 1e9],
            dtype=np.float64,
        )  # fmt: skip
        self._sweep_ns = 0
        self._key_pouch: dict[str, str | None] = {}
        """Key expression → the pouch whose markers it carries (None: not a markers key)."""
        self._no_heat: dict[int, np.ndarray] = {}
        self._source_of: list[str | None] = [None] * n
        """Each slot's source: its rig's name, or "" for per-pouch frames."""
        self._held: Counter = Counter()
        """Slots held, by source (bounded: ``options.source_pouches`` each)."""
        self._frames_budget = _Budget()
        """The per-pouch frames' admission budget (a rig's is its own)."""
        self._shared_budget = _Budget()
        """What sources with no settled pouch yet draw on too."""
        self._total_budget = _Budget()
        """What every source draws on too."""
        self._shared_cpu = _CpuShare()
        """The CPU rigs with no settled pouch yet share (their own shares are their _Rig's)."""
        self._rigs: OrderedDict[str, _Rig] = OrderedDict()
        """What each rig's last tick taught (bounded: ``options.max_rigs``)."""
        self._rig_keys: dict[str, str | None] = {}
        """Key expression → the rig whose frames it carries (None: not a rig markers key)."""
        self._generation = 0
        """Moves on whenever a slot is given or taken back: a rig's cached slots hold while
        it stays the same."""

    @property
    def pouches(self) -> list[str]:
        return list(self._slot_of)

    @property
    def counts(self) -> Counter:
        """Every decision so far, by reason (a snapshot: :data:`COUNTED` and slot events)."""
        out = Counter({name: int(n) for name, n in zip(COUNTED, self._tally[1:], strict=True) if n})
        out.update(self._other)
        return out

    def refuse(self, reason: str, detail: str, pouch: str | None = None) -> Rejected:
        """A frame the caller refuses for one of :data:`REJECTIONS` (counted as any)."""
        return self._reject(reason, detail, pouch)

    def count(self, name: str, n: int = 1) -> None:
        """Count something the caller saw (e.g. ``internal_error``)."""
        self._other[name] += n

    def slot(self, pouch: str) -> int | None:
        return self._slot_of.get(pouch)

    def slot_accounting(self) -> dict[str, int]:
        """How the slots stand: ``held`` (by a pouch), ``active`` (held by a pouch that has
        had a frame accepted), ``free``, ``by_source`` (the most one source holds). A slot is
        held exactly when it is active, and held + free is every slot: no slot leaks."""
        return {"held": len(self._slot_of), "free": len(self._free),
                "active": int(np.count_nonzero(self._ints[:, _ACTIVE])),
                "by_source": max(self._held.values(), default=0),
                "sources": sum(self._held.values()),
                "consistent": int(all(self._pouch_of[s] == p and self._ints[s, _ACTIVE]
                                      for p, s in self._slot_of.items())),
                "rigs": len(self._rigs)}  # fmt: skip

    def forget(self) -> None:
        """Drop every pouch's history (after a model reload, say): next frames restart."""
        for pouch in list(self._slot_of):
            self._release(pouch)

    # ---- one frame -------------------------------------------------------------------------

    def judge(self, key_expr: str, payload: bytes, now_ns: int = 0) -> Accepted | Rejected:
        """Decode, validate, repair and calibrate one frame that arrived on ``key_expr``.

        ``now_ns`` is the receiver's clock (for ``future_s`` / ``stale_s``; 0: no check).
        """
        batch = self.judge_one(key_expr, payload, now_ns)
        if isinstance(batch, Rejected):
            return batch
        return batch.rejected[0] if batch.rejected else self.accepted(batch)[0]

    def judge_one(self, key_expr: str, payload: bytes, now_ns: int = 0) -> Batch | Rejected:
        """:meth:`judge` as a batch of one (what the estimator steps)."""
        frame = self.decode_frame(key_expr, payload)
        if isinstance(frame, Rejected):
            return frame
        return self.judge_many((frame,), now_ns)

    def decode_frame(self, key_expr: str, payload: bytes) -> MarkerFrame | Rejected:
        """A per-pouch frame decoded and its key checked, or why not (counted)."""
        try:
            frame = decode(MarkerFrame, payload)
        except MessageError as exc:
            return self._reject("malformed", str(exc))
        keys = self._key_pouch
        pouch = keys.get(key_expr, keys)  # the same few keys, 120 times a second each
        if pouch is keys:
            if len(keys) >= _KEYS:
                keys.clear()
            parsed = parse_key(key_expr)
            pouch = keys[key_expr] = parsed[0] if parsed and parsed[1] == "markers" else None
        if pouch != frame.pouch:
            return self._reject("bad_key", f"frame of {frame.pouch!r} on {key_expr!r}", frame.pouch)
        return frame

    # ---- many frames at once ---------------------------------------------------------------

    def judge_rig(
        self, key_expr: str, payload: bytes, now_ns: int = 0, rows: RigRows | None = None
    ) -> Batch | Rejected:
        """One rig frame (``lpm/rig/<rig>/markers``): every pouch of the tick, as a batch.

        Each pouch is judged on its own: a pouch that is not valid, or listed twice, is
        refused (``malformed``, ``duplicate``) and touches no slot; the others go on. The
        tick's stamp gets the per-pouch frames' checks (``future``, ``stale``; an empty
        tick also ``duplicate``, ``out_of_order``, ``backwards`` against the rig's last).
        ``rows``: the tick's first rows scanned already (:meth:`rows_to_read`), if it is
        one of a rig that serves no settled pouch yet.
        """
        rig = self._rig_of(key_expr)
        if rig is None:
            return self._reject("bad_key", f"a rig frame on {key_expr!r}")
        if shed := self.sheds(key_expr, now_ns):
            return shed
        left, left_out = 0, []
        known = self._rigs.get(rig)
        if now_ns and (known is None or not known.budget.established):
            payload, left, left_out = self._leave_out(rig, payload, now_ns, rows)
        try:
            cols = decode_rig(payload)
        except MessageError as exc:
            return self._reject("malformed", str(exc))
        if cols.rig != rig:
            return self._reject("bad_key", f"frame of rig {cols.rig!r} on {key_expr!r}")
        stamp = _stamp(self._params, cols.t_ns, now_ns)
        if stamp:
            return self._reject(REJECTIONS[stamp - 1], f"rig {rig!r} tick {cols.seq} at "
                                f"{cols.t_ns} ns, the receiver's clock {now_ns} ns")  # fmt: skip
        self._sweep(now_ns)
        src = self._rig(rig)
        batch = (
            self._empty_tick(src, cols) if not cols.pouches else self._judge_rig(src, cols, now_ns)
        )
        if left and isinstance(batch, Batch):
            batch.left_out, batch.left_out_pouches = left, left_out
            src.waiting.update(left_out)
        if isinstance(batch, Batch) and not src.budget.established:
            rows = len(batch.pouches) + left
            refused = left + (int(np.count_nonzero(batch.code)) if batch.events else 0)
            src.refused_share = refused / rows if rows else 1.0
        return batch

    def sheds(self, key_expr: str, now_ns: int) -> Rejected | None:
        """A rig frame's refusal before it is read (``admission_rate``), if its rig serves
        no settled pouch yet and is over its CPU share (live only): the daemon asks before
        it copies the frame out of the bus, :meth:`judge_rig` again."""
        rig = self._rig_of(key_expr)
        known = None if rig is None else self._rigs.get(rig)
        if not now_ns or rig is None or (known is not None and known.budget.established):
            return None
        if self._cpu_allows(known, now_ns):
            return None
        why = "a tick refused unread (no settled pouch yet, over its CPU share)"
        return self._reject("admission_rate", f"rig {rig!r}: {why}")

    def _rig_of(self, key_expr: str) -> str | None:
        rig = self._rig_keys.get(key_expr, self._rig_keys)
        if rig is self._rig_keys:
            if len(self._rig_keys) >= _KEYS:
                self._rig_keys.clear()
            parsed = parse_rig_key(key_expr)
            rig = parsed[0] if parsed and parsed[1] == "markers" else None
            self._rig_keys[key_expr] = rig
        return rig

    def charge_rig(self, key_expr: str, seconds: float) -> None:
        """What a rig's tick cost to serve (the daemon's measure, decode to publish): a rig
        that serves no settled pouch yet spends from its CPU share (``newcomer_cpu``) the
        part of it its refused rows stand for. A rig starting whole is given every pouch
        it lists and spends nothing; a flood's tick, nearly all refused, spends all of it."""
        src = self._rigs.get(self._rig_keys.get(key_expr) or "")
        if src is not None and not src.budget.established:
            spent = seconds * src.refused_share
            src.cpu.tokens -= spent
            self._shared_cpu.tokens -= spent

    def _cpu_allows(self, src: _Rig | None, now_ns: int) -> bool:
        """May a tick of ``src`` (None: a rig never heard of), serving no settled pouch, be
        read? Both its own CPU share and the one such rigs share have some left."""
        opts = self.options
        burst = opts.newcomer_cpu_burst_s
        shared = self._shared_cpu.allows(now_ns, opts.shared_newcomer_cpu, burst)
        return shared and (src is None or src.cpu.allows(now_ns, opts.newcomer_cpu, burst))

    def rows_to_read(self, key_expr: str, now_ns: int) -> int | None:
        """How many first rows of a rig's tick :meth:`judge_rig` would read now, if its rig
        serves no settled pouch yet (None: it reads the whole tick). The daemon scans them
        (:func:`rig_rows`, without the GIL) outside its lock, so that a flood's tick, read
        on a thread of its own, holds up no served rig's."""
        rig = self._rig_of(key_expr)
        if not now_ns or rig is None or self.serves_settled(key_expr):
            return None
        src = self._rig(rig)
        return self._first_rows(src, self._grant(src.budget, rig, now_ns))

    def _first_rows(self, src: _Rig, grant: int) -> int:
        """How many first rows of ``src``'s tick to read: as far as its last tick's rows that
        hold slots or were given them (a rig lists its pouches in one order; a flood's ids,
        never listed again, then cost nothing), its budget and a few more."""
        held = self._held[src.name]
        return (held if src.rows_held < 0 else min(src.rows_held, held + grant)) + grant + 8

    def serves_settled(self, key_expr: str) -> bool:
        """Does this rig serve a settled pouch (its ticks are read whole, never shed)?"""
        known = self._rigs.get(self._rig_of(key_expr) or "")
        return known is not None and known.budget.established

    def _leave_out(
        self, rig: str, payload: bytes, now_ns: int, rows: RigRows | None = None
    ) -> tuple[bytes, int, list[str]]:
        """A tick of a rig that serves no settled pouch yet, with only the rows it can be
        served for now: of its first rows (:meth:`_first_rows`), its pouches and new ones up
        to its admission budget, those waiting first. The rest are refused (``admission_rate``)
        unread: a tick of 4096 new ids costs a skim of its bytes, not 4096 frames. Returns
        the tick to read, the rows left out and the pouches of those read (each once)."""
        src = self._rig(rig)
        src.refused_share = 1.0  # until the tick is judged: a frame refused whole is all refusal
        grant = self._grant(src.budget, rig, now_ns)
        if rows is None:
            rows = rig_rows(payload, self._first_rows(src, grant))
        if rows is None or rows.rig != rig or _stamp(self._params, rows.t_ns, now_ns):
            return payload, 0, []  # read whole: the frame's own answer says what is wrong
        ids = rows.ids
        listed = set(ids)
        listed.discard("")
        held = listed.intersection(self._slot_of)
        new = listed - held
        if len(new) <= grant and not rows.unread:
            src.rows_held = len(ids)
            return payload, 0, []
        chosen = _in_line(ids, new & src.waiting, grant)  # first in line, as _admit_many
        chosen += _in_line(ids, new.difference(chosen), grant - len(chosen))
        # Kept: the pouches it holds and those chosen. A row without a valid id is left out
        # too: under a flood it is read for nothing.
        kept = held.union(chosen)
        keep = [i for i, p in enumerate(ids) if p in kept]
        src.rows_held = keep[-1] + 1 if keep else 0
        left = len(ids) - len(keep) + rows.unread
        self._tally[_ADMISSION_RATE] += left
        rest = new.difference(chosen)
        return rows.subset(keep), left, _in_line(ids, rest, len(rest))

    def _rig(self, rig: str) -> _Rig:
        rigs = self._rigs
        src = rigs.get(rig)
        if src is None:
            while len(rigs) >= self.options.max_rigs:
                rigs.popitem(last=False)  # only a cache: its pouches keep their slots
            src = rigs[rig] = _Rig(rig)
        else:
            rigs.move_to_end(rig)
        return src

    def _empty_tick(self, src: _Rig, cols: RigColumns) -> Batch | Rejected:
        """A tick that lists no pouch: judged against the rig's last tick, as a frame is."""
        seq, t_ns = cols.seq, cols.t_ns
        if src.seq >= 0:
            why = ("duplicate" if seq == src.seq else
                   "out_of_order" if seq < src.seq and t_ns - src.t_ns < self._params[1] else
                   "backwards" if seq > src.seq and t_ns <= src.t_ns else "")  # fmt: skip
            if why:
                return self._reject(why, f"rig {src.name!r} tick {seq} at {t_ns} ns after "
                                    f"tick {src.seq} at {src.t_ns} ns")  # fmt: skip
        src.seq, src.t_ns = seq, t_ns
        ints = np.zeros((6, 0), dtype=np.int64)
        return Batch([], ints, cols.markers, np.empty(0), 0, tick=(seq, t_ns))

    def _judge_rig(self, src: _Rig, cols: RigColumns, now_ns: int) -> Batch:
        pouches, n = cols.pouches, len(cols.pouches)
        ints = np.zeros((6, n), dtype=np.int64)
        ints[1], ints[2] = cols.seq, cols.t_ns
        bad = cols.bad.any()
        if cols.ids == src.ids and src.generation == self._generation and not bad:
            ints[0], ints[3] = src.slots, src.codes  # the same pouches, the same slots
            events, details, admitted = src.events, src.details, []
            if events:  # pouches listed twice, again
                np.add.at(self._tally, src.codes[src.codes > 0], 1)
        else:
            slots, codes = ints[0], ints[3]
            details = {}
            if bad:
                rows = np.flatnonzero(cols.bad).tolist()
                codes[rows] = _MALFORMED
                details = {i: f"rig {src.name!r} pouch {i}: {cols.detail(i)}" for i in rows}
            if len(set(pouches)) < n:  # listed twice: which one is the pouch's? Neither.
                seen = Counter(pouches)
                for i in (i for i, p in enumerate(pouches) if p and seen[p] > 1):
                    codes[i] = _DUPLICATE
                    details[i] = f"{pouches[i]!r} is listed {seen[pouches[i]]} times in the tick"
            get = self._slot_of.get
            slots[:] = [get(p, -1) for p in pouches]
            new = np.flatnonzero((slots < 0) & (codes == 0)).tolist()
            admitted = self._admit_many(src, [pouches[i] for i in new], new, slots, codes,
                                        now_ns) if new else []  # fmt: skip
            refused = codes != 0
            events = int(np.count_nonzero(refused))
            if events:
                slots[refused] = -1
                np.add.at(self._tally, codes[refused], 1)
            if not (admitted or new or bad):  # refusals for room may end, bad rows vary
                src.ids, src.generation = cols.ids, self._generation
                src.slots, src.codes = slots.copy(), codes.copy()
                src.events, src.details = events, details
            else:
                src.ids = b"\1"  # what no tick's ids are
        src.seq, src.t_ns = cols.seq, cols.t_ns
        return self._judge_arrays(pouches, ints, cols.markers, now_ns, events, admitted,
                                  details, (cols.seq, cols.t_ns))  # fmt: skip

    def judge_many(self, frames: Sequence[MarkerFrame], now_ns: int = 0) -> Batch:
        """Decoded per-pouch frames (keys checked) in one kernel call: row i is ``frames[i]``."""
        return self.judge_frames([f.pouch for f in frames], [f.seq for f in frames],
                                 [f.t_ns for f in frames], [f.markers for f in frames],
                                 now_ns)  # fmt: skip

    def judge_frames(
        self,
        pouches: Sequence[str],
        seq: Sequence[int],
        t_ns: Sequence[int],
        markers: Sequence[Sequence[tuple[float, float, float] | None]],
        now_ns: int = 0,
    ) -> Batch:
        """Judge decoded frames (row i: ``pouches[i]``'s frame ``seq[i]``) in one kernel call."""
        self._sweep(now_ns)
        pouches, get = list(pouches), self._slot_of.get
        known = [get(p, -1) for p in pouches]
        ints = _int_columns(known, list(seq), list(t_ns))
        events, admitted = 0, []
        if -1 in known:  # new pouches (in order: one may come twice in drained frames)
            slots, codes = ints[0], ints[3]
            first: dict[str, int] = {}
            for i in np.flatnonzero(slots < 0).tolist():
                first.setdefault(pouches[i], i)
            new = list(first.values())
            admitted = self._admit_many(None, list(first), new, slots, codes, now_ns)
            for i in np.flatnonzero(slots < 0).tolist():  # a pouch's later frames in the batch
                s = get(pouches[i])
                slots[i] = -1 if s is None else s
                if s is None and not codes[i]:
                    codes[i] = codes[first[pouches[i]]]
            refused = codes != 0
            events = int(np.count_nonzero(refused))
            np.add.at(self._tally, codes[refused], 1)
        return self._judge_arrays(pouches, ints, _marker_array(markers), now_ns, events,
                                  admitted, {})  # fmt: skip

    def _judge_arrays(self, pouches: list[str], ints: np.ndarray, m: np.ndarray, now_ns: int,
                      events: int, admitted: list[int], details: dict[int, str],
                      tick: tuple[int, int] | None = None) -> Batch:  # fmt: skip
        """Frames on arrays, their slots given (−1: refused already, ``events`` of them): the
        kernel, then what is rare. A slot given for this batch whose pouch was refused on
        its first frame is taken back: a slot is held only by a pouch it has accepted.
        """
        heater = self._heater_states(pouches, ints[2])
        heights = np.empty(len(pouches))
        wev = np.zeros(len(pouches), dtype=np.int64)
        judged = _judge(self._params, self._ints, self._last, self._fill_age, self._cal_sum,
                        self._cal_frames, self._rest, ints, m, now_ns, heights, self._tally,
                        self._watching, heater, self._wst, self._wblk, self._wring,
                        self._wparams, wev)  # fmt: skip
        events += judged
        batch = Batch(pouches, ints, m, heights, events, heater[0], details, tick)
        if judged:  # calibrations to compute, rejections to describe, signs decided: rare
            slots, flags = ints[0], ints[4]
            for i in np.flatnonzero(flags & _UNFIT).tolist():
                self._unfit(pouches[i], int(slots[i]))
            for i in np.flatnonzero(flags & _CALIBRATE).tolist():
                self._calibrate(int(slots[i]), heater[0, i])
            for i in np.flatnonzero(flags & _WATCHED).tolist():
                self._watched(i, int(slots[i]), int(wev[i]), flags)
        for s in admitted:
            if self._ints[s, _ACTIVE] == 0:  # refused on its first frame: no slot kept
                self._release(self._pouch_of[s])
        heights *= self._sign[np.maximum(ints[0], 0)]  # the winding's, turned by each sign
        return batch

    def accepted(self, batch: Batch) -> list[Accepted]:
        """The accepted rows of a batch as :class:`Accepted` (for one frame, and offline)."""
        out = []
        levels = batch.heater
        for i in batch.accepted:
            s = int(batch.slots[i])
            level = 0.0 if levels is None or not levels[i] > 0 else float(levels[i])
            out.append(Accepted(batch.pouches[i], int(batch.seq[i]), int(batch.t_ns[i]), s,
                                batch.markers[i], batch.reset(i), self._calibration[s],
                                not batch.flags[i] & _UNSETTLED, batch.gap(i),
                                batch.filled_markers(i),
                                batch.relabelled(i), float(batch.height_mm[i]),
                                not (self._pending[s] or self._rest_pending[s]),
                                level))  # fmt: skip
        return out

    def calibration(self, slot: int) -> Calibration:
        return self._calibration[slot]

    def settled(self, slot: int) -> bool:
        return bool(self._ints[slot, _CAL_N] >= self.options.pose_frames)

    @property
    def orientation_pending(self) -> np.ndarray:
        """Each slot's: its height sign still rests on a prior (read-only view)."""
        return self._pending_view

    @property
    def rest_pending(self) -> np.ndarray:
        """Each slot's: it sank below its rest, which is taken again once it cools (view)."""
        return self._rest_pending_view

    def orientation_pending_many(self, slots: np.ndarray) -> np.ndarray:
        """Slots whose height sign still rests on a prior (the pouch has not inflated yet)."""
        return self._pending[slots]

    def source(self, pouch: str) -> str | None:
        """Where ``pouch``'s height sign comes from (:data:`SOURCES`), None if not served."""
        s = self._slot_of.get(pouch)
        return None if s is None else SOURCES[self._source[s]]

    def pending_pouches(self) -> list[str]:
        """Pouches served whose height sign or rest is not decided (their heights are null)."""
        return [p for p, s in self._slot_of.items() if self._pending[s] or self._rest_pending[s]]

    def sources(self) -> Counter:
        """Pouches served, by where their height sign comes from (:data:`SOURCES`)."""
        return Counter(SOURCES[self._source[s]] for s in self._slot_of.values())

    def state(self, pouch: str) -> dict | None:
        """What is known of ``pouch`` now (for ``status``): sign, where from, pending flags."""
        s = self._slot_of.get(pouch)
        if s is None:
            return None
        return {"sign": int(self._sign[s]), "by": SOURCES[self._source[s]],
                "orientation_pending": bool(self._pending[s]),
                "rest_pending": bool(self._rest_pending[s]),
                "settled": self.settled(s)}  # fmt: skip

    def learnt(self) -> dict[str, PouchCalibration]:
        """What the pouches' calibrations are now, for the calibration file: every pouch
        whose sign is decided and whose rest is not in doubt (and those remembered after
        they left their slots). Clears :attr:`dirty`."""
        self.dirty.clear()
        out = {p: e for p, (e, src) in self._known.items() if src == _KEPT}
        for pouch, s in self._slot_of.items():
            entry = self._entry(s)
            if entry is not None:
                out[pouch] = entry
        return out

    def _entry(self, s: int) -> PouchCalibration | None:
        """Slot ``s``'s calibration as a file entry, or None while its sign or rest is not
        decided (or the config fixes the sign: that is the config's, not the rig's)."""
        cal, pouch = self._calibration[s], self._pouch_of[s]
        if (cal is None or self._pending[s] or self._rest_pending[s] or not self.settled(s)
                or self._source[s] == _CONFIG):  # fmt: skip
            return None
        rest = to_global(cal.rest_local, cal.rot, cal.origin)
        old = self._known.get(pouch, (None, 0))[0] or self.options.calibration.get(pouch)
        by = SOURCES[self._source[s]]
        entry = PouchCalibration(
            orientation=int(self._sign[s]),
            decided_by=old.decided_by if by in ("file", "kept") and old else by,
            rest_markers=[tuple(map(float, r)) for r in rest],
            rest_height_mm=float(cal.rest_height_mm),
            noise_mm=(ori.noise_mm(self._wst[s], self.orientation_options)
                      if self._watching[s] else None),
            heater=self.options.heater_of.get(pouch),
        )  # fmt: skip
        if old is None:
            return entry
        return msgspec.structs.replace(  # what commissioning measured stays
            old, orientation=entry.orientation, decided_by=entry.decided_by,
            rest_markers=entry.rest_markers, rest_height_mm=entry.rest_height_mm,
            noise_mm=entry.noise_mm or old.noise_mm)  # fmt: skip

    # ---- the sign and the rest -------------------------------------------------------------

    def _heater_states(self, pouches: list[str], t_ns: np.ndarray) -> np.ndarray:
        """(3, P): each frame's heater level, phase and quiet time (:meth:`HeaterTrack.states`;
        NaN for pouches without commands)."""
        track = self.heater
        if track is None or not len(track):
            n = len(pouches)
            out = self._no_heat.get(n)
            if out is None:
                if len(self._no_heat) > 64:
                    self._no_heat.clear()
                out = self._no_heat[n] = np.full((3, n), np.nan)
                out.flags.writeable = False
            return out
        of = self.options.heater_of
        out = track.states([of.get(p, p) for p in pouches] if of else pouches, t_ns)
        # Read-only as the array above: one type for _judge, else its second compile runs on
        # the frames thread when the first heater command comes (2 s on a fresh machine).
        out.flags.writeable = False
        return out

    def _watched(self, i: int, s: int, ev: int, flags: np.ndarray) -> None:
        """Row ``i``'s frame made slot ``s``'s watch report ``ev``; each change of what is
        known restarts the reservoir (a segment offline), so live and offline agree."""
        pouch, mode = self._pouch_of[s], self._mode(self._pouch_of[s])
        flags[i] |= _RESET
        if ev & ori.DECIDED:
            self._other["decided"] += 1
            side = 1 if ev & ori.UP else -1
            self._source[s] = _DEPARTURE if ev & ori.BY_DEPARTURE else _HEATING
            self._pending[s] = False
            if side != self._sign[s]:
                self._turn(s)
            self.dirty.add(pouch)
            self.notices.append(("decided", pouch, f"height sign {side:+d} by the "
                                                   f"{SOURCES[self._source[s]]}"))  # fmt: skip
            if ev & ori.REST_AT_BASE:
                self._rest_at_base(s)
                self.notices.append(("rest", pouch, "rested below its first frames before "
                                     "that heating (started warm): rest taken there"))  # fmt: skip
        if ev & ori.CONTRADICTED:
            self._other["contradicted"] += 1
            if mode == "auto":
                self._pending[s], self._source[s] = True, _WINDING
                self.notices.append(("contradicted", pouch, "a heating from rest moved it the "
                                     "other way: its sign is learnt again (check the heater "
                                     "wiring: `rt-estimator commission`)"))  # fmt: skip
            else:
                ori.set_side(self._wst[s], int(self._sign[s]))
                self.notices.append(("contradicted", pouch, f"a heating from rest moved it "
                                     f"against its configured sign ({mode}): check the "
                                     "config and the heater wiring"))  # fmt: skip
        if ev & ori.REST_OK:
            self._rest_pending[s] = False
        if ev & ori.REST_LOW:
            self._rest_pending[s] = True
            self._other["rest_low"] += 1
            self.notices.append(
                (
                    "rest_low",
                    pouch,
                    "sinks below its rest with the heater off: "
                    "it started warm; its rest is taken again once it cools",
                )
            )
        if ev & ori.RECALIBRATE:
            self._other["rest_recalibrated"] += 1
            self._rest_again(s)
            self.dirty.add(pouch)
            self.notices.append(("rest", pouch, "rest taken again, cooled"))

    def _turn(self, s: int) -> None:
        """The sign turned: the calibration flips (the slot restarts)."""
        self._sign[s] = -self._sign[s]
        self._set_calibration(s, flip(self._calibration[s]))
        self._tally[_N_REORIENTED + 1] += 1

    def _rest_at_base(self, s: int) -> None:
        """The rest moves to where the pouch rested before the heating that decided (lower
        than its first frames): only the centre's height changes, along the local z."""
        st = self._wst[s]
        shift = int(self._sign[s]) * (ori.base(st) - ori.d_rest(st))
        cal = self._calibration[s]
        local = cal.rest_local.copy()
        local[CENTRE, 2] += shift
        self._set_calibration(
            s, cal._replace(rest_local=local, rest_height_mm=cal.rest_height_mm + shift)
        )
        ori.rest_moved(st, ori.base(st))
        self._rest_pending[s] = False

    def _rest_again(self, s: int) -> None:
        """Calibrate slot ``s`` again from its latest frames (it has cooled to rest)."""
        frames = self._cal_frames[s]
        mean = frames.mean(axis=0)
        self._cal_sum[s] = mean * self.options.pose_frames
        self._set_calibration(s, calibrate(mean, int(self._sign[s])))
        ori.rest_moved(self._wst[s], float(np.mean([lift(f, self._wst[s, :3]) for f in frames])))
        self._rest_pending[s] = False

    def _mode(self, pouch: str) -> str:
        opts = self.options
        return opts.orientation_by_pouch.get(pouch, opts.orientation)

    # ---- slots -----------------------------------------------------------------------------

    def _admit_many(self, src: _Rig | None, names: list[str], rows: list[int],
                    slots: np.ndarray, codes: np.ndarray, now_ns: int) -> list[int]:  # fmt: skip
        """Slots for new pouches ``names`` (rows ``rows`` of the batch; each once), in
        ``slots``, or why not in ``codes``. Returns the slots given.

        A source (a rig, or the per-pouch frames) holds at most ``source_pouches`` slots;
        when none is free, a newcomer takes the slot of a pouch silent for ``idle_s``, or of
        one silent for longer than a gap before it ever settled (a flood of new ids each
        tick): never a pouch being served. Pouches refused for room last tick go first, so a
        real pouch that keeps coming gets a slot before a flood's ids that come once. At
        most the source's admission budget is given (``admit_burst``, ``admit_rate_hz``;
        offline, without a clock, no limit): the rest are refused (``admission_rate``) and
        wait, first in line, too. The Python runs per slot given; the refused cost one
        array operation.
        """
        opts = self.options
        source = "" if src is None else src.name
        order = list(range(len(names)))
        if opts.allow:
            for k in (k for k in order if names[k] not in opts.allow):
                codes[rows[k]] = _UNKNOWN_POUCH
            order = [k for k in order if names[k] in opts.allow]
        if src is not None and src.waiting:
            first = [k for k in order if names[k] in src.waiting]
            if first:
                order = first + [k for k in order if names[k] not in src.waiting]
        budget = self._frames_budget if src is None else src.budget
        grant = self._grant(budget, source, now_ns) if now_ns else len(order)
        free, held, limit = self._free, self._held, opts.source_pouches
        victims: list | None = None  # evictable slots, the longest silent first
        own: list | None = None  # the source's own
        admitted: list[int] = []
        given = set()
        refused = len(order)
        for j, k in enumerate(order):
            if j >= grant:
                refused = j
                break
            if held[source] >= limit:
                if own is None:
                    own = self._evictable(now_ns, source)
                s = self._evict(own, given)
            elif free:
                s = free[-1]
            else:
                if victims is None:
                    victims = self._evictable(now_ns, None)
                s = self._evict(victims, given)
            if s is None:
                refused = j
                break
            s = self._occupy(names[k], source, now_ns)
            given.add(s)
            admitted.append(s)
            slots[rows[k]] = s
        if now_ns:
            self._spend(budget, len(admitted))
        if refused < len(order):
            rest = [rows[k] for k in order[refused:]]
            codes[rest] = _ADMISSION_RATE if refused >= grant else _CAPACITY
            if src is not None:
                src.waiting = {names[k] for k in order[refused:]}
        elif src is not None:
            src.waiting = set()
        return admitted

    def _grant(self, budget: _Budget, source: str, now_ns: int) -> int:
        """How many new pouches ``source`` may be given slots for now: its own budget's,
        and the shared budget's too until it serves a settled pouch."""
        opts = self.options
        if not budget.established:
            settled = self._ints[:, _CAL_N] >= opts.pose_frames
            by = self._source_of
            budget.established = any(by[s] == source for s in np.flatnonzero(settled).tolist())
        burst = opts.admit_burst
        grant = min(
            budget.available(now_ns, burst, opts.admit_rate_hz),
            self._total_budget.available(now_ns, burst, opts.total_admit_rate_hz),
        )
        if budget.established:
            return grant
        return min(grant, self._shared_budget.available(now_ns, burst, opts.shared_admit_rate_hz))

    def _spend(self, budget: _Budget, n: int) -> None:
        budget.tokens -= n
        self._total_budget.tokens -= n
        if not budget.established:
            self._shared_budget.tokens -= n

    def _evictable(self, now_ns: int, source: str | None) -> list[tuple[int, str]]:
        """(slot, pouch) of the slots a newcomer may take (of ``source`` only, unless None),
        the longest silent first: silent for ``idle_s``, or unsettled and silent longer
        than a gap. Offline (no clock) nothing is."""
        if not now_ns:
            return []
        st, opts = self._ints, self.options
        silent = now_ns - st[:, _SEEN]
        probation = (opts.gap_frames + 1) / opts.fps * 1e9
        ok = (st[:, _ACTIVE] > 0) & ((silent > opts.idle_s * 1e9) | (
            (st[:, _CAL_N] < opts.pose_frames) & (silent > probation)))  # fmt: skip
        cand = np.flatnonzero(ok)
        cand = cand[np.argsort(st[cand, _SEEN], kind="stable")].tolist()
        of, by = self._pouch_of, self._source_of
        return [(s, of[s]) for s in reversed(cand) if source is None or by[s] == source]

    def _evict(self, victims: list[tuple[int, str]], given: set[int]) -> int | None:
        """Free the next of ``victims`` still held as it was; its slot, or None if none is."""
        while victims:
            s, pouch = victims.pop()
            if s not in given and self._pouch_of[s] == pouch:
                self._other["evicted"] += 1
                self._release(pouch)
                return s
        return None

    def _occupy(self, pouch: str, source: str, now_ns: int) -> int:
        """A free slot for ``pouch``, from ``source``."""
        s = self._free.pop()
        self._slot_of[pouch] = s
        self._pouch_of[s] = pouch
        self._source_of[s] = source
        self._held[source] += 1
        self._generation += 1
        self._ints[s] = 0
        self._ints[s, _SEEN] = now_ns
        self._watching[s] = self._rest_pending[s] = False
        mode = self._mode(pouch)
        entry, whence = self._known.get(pouch, (None, 0)) if mode == "auto" else (None, 0)
        kept = self._decided.pop(pouch, None) if mode == "auto" else None
        if mode != "auto":
            self._sign[s], self._source[s], self._pending[s] = int(mode), _CONFIG, False
        elif entry is not None:
            self._sign[s], self._source[s], self._pending[s] = entry.orientation, whence, False
            self._from_file(s, entry)
        elif kept is not None:
            self._sign[s], self._source[s], self._pending[s] = kept, _KEPT, False
        else:
            self._sign[s], self._source[s], self._pending[s] = 1, _WINDING, True
        return s

    def _from_file(self, s: int, entry: PouchCalibration) -> None:
        """Serve slot ``s`` from its calibration file entry from the first frame on (the
        kernel checks that frame fits it)."""
        rest = np.array(entry.rest_markers, dtype=np.float64)
        k = self.options.pose_frames
        self._ints[s, _CAL_N], self._ints[s, _KNOWN] = k, 1
        self._cal_frames[s] = rest
        self._cal_sum[s] = rest * k
        self._set_calibration(s, entry.calibration())
        normal = np.ascontiguousarray(pouch_frame(rest)[0][2])
        ori.watch_start(self._wst[s], normal, rest[None], int(self._sign[s]), True,
                        self.orientation_options, sigma=entry.noise_mm)  # fmt: skip
        self._wblk[s], self._wring[s] = 0.0, 0.0
        self._watching[s] = True

    def _unfit(self, pouch: str, s: int) -> None:
        """The first frame does not fit the file's rest pose: learn the rest again (the sign
        is the labelling's, which moving a pouch does not change)."""
        self._other["unfit"] += 1
        self._known.pop(pouch, None)
        self._watching[s] = False
        self.dirty.add(pouch)
        self.notices.append(("unfit", pouch, "its markers no longer fit the calibration file "
                             f"(moved more than {self.options.moved_mm:g} mm?): calibrating "
                             "it again"))  # fmt: skip

    def _release(self, pouch: str) -> None:
        s = self._slot_of[pouch]
        entry = self._entry(s) if self._mode(pouch) == "auto" else None
        if entry is not None:  # served again from its first frame, if it still fits
            self._known[pouch] = (entry, _KEPT)
            self._known.move_to_end(pouch)
            while len(self._known) > self.options.max_pouches + len(self.options.calibration):
                self._known.popitem(last=False)
        elif self._mode(pouch) == "auto" and not self._pending[s] and self._source[s] != _CONFIG:
            self._decided[pouch] = int(self._sign[s])  # the sign is the labelling's
            while len(self._decided) > self.options.max_pouches:
                self._decided.popitem(last=False)
        del self._slot_of[pouch]
        source = self._source_of[s]
        self._held[source] -= 1
        if not self._held[source]:
            del self._held[source]
        self._generation += 1
        self._pouch_of[s] = None
        self._source_of[s] = None
        self._ints[s] = 0
        self._calibration[s] = None
        self._watching[s] = False
        self._pending[s] = self._rest_pending[s] = False
        self._free.append(s)

    def _sweep(self, now_ns: int) -> None:
        if now_ns and now_ns >= self._sweep_ns:
            self._expire(now_ns)

    def _expire(self, now_ns: int) -> None:
        """Forget pouches silent for ``expire_s`` (checked about once a second)."""
        self._sweep_ns = now_ns + 1_000_000_000
        limit = now_ns - self.options.expire_s * 1e9
        active = self._ints[:, _ACTIVE] > 0
        for s in np.flatnonzero(active & (self._ints[:, _SEEN] < limit)):
            self._other["expired"] += 1
            self._release(self._pouch_of[s])

    def _calibrate(self, s: int, level: float) -> None:
        """The calibration from the frames summed so far (the kernel asked for it): once
        settled, the rest-height prior and the watch of the sign and the rest begin."""
        n = int(self._ints[s, _CAL_N])
        pouch = self._pouch_of[s]
        frames = self._cal_frames[s, :n]
        if n >= self.options.pose_frames:
            normal = np.ascontiguousarray(pouch_frame(frames)[0][2])
            decided = 0 if self._pending[s] else int(self._sign[s])
            heard = not np.isnan(level)
            d_rest, sigma = ori.watch_start(self._wst[s], normal, frames, decided, heard,
                                            self.orientation_options)  # fmt: skip
            self._wblk[s], self._wring[s] = 0.0, 0.0
            o = self.orientation_options
            if self._pending[s]:  # the prior: a provisional frame for the reservoir only
                clear = abs(d_rest) >= max(o.prior_k * sigma, o.prior_min_mm)
                self._sign[s] = (1 if d_rest > 0 else -1) if clear else 1
                self._source[s] = _REST_PRIOR if clear else _WINDING
            self._watching[s] = True
        else:
            self._watching[s] = False  # until it settles again
        self._set_calibration(s, calibrate(self._cal_sum[s] / n, int(self._sign[s])))
        if n >= self.options.pose_frames and pouch is not None:
            self.dirty.add(pouch)

    def _set_calibration(self, s: int, cal: Calibration) -> None:
        rest = self.options.rest_height_mm.get(self._pouch_of[s])
        self._calibration[s] = cal if rest is None else cal._replace(rest_height_mm=rest)
        self._rest[s] = to_global(cal.rest_local, cal.rot, cal.origin)

    def _reject(self, reason: str, detail: str, pouch: str | None = None) -> Rejected:
        self._tally[COUNTED.index(reason) + 1] += 1
        return Rejected(reason, detail, pouch)


def _in_line(ids: list[str], among: set[str], n: int) -> list[str]:
    """The first ``n`` of ``among`` in the order ``ids`` lists them, each once (``ids`` are a
    tick's first rows only: a pass over them is cheap)."""
    return list(dict.fromkeys(p for p in ids if p in among))[: max(n, 0)]


@dataclass(slots=True)
class _Budget:
    """A source's admission budget (a token bucket): new pouches it may still be given
    slots for, as of ``at_ns``."""

    tokens: float = math.inf
    at_ns: int = 0
    established: bool = False
    """It has served a settled pouch: it draws on its own budget only, not the shared one."""

    def available(self, now_ns: int, burst: int, rate_hz: float) -> int:
        refill = (now_ns - self.at_ns) * 1e-9 * rate_hz
        self.tokens = min(float(burst), self.tokens + max(refill, 0.0))
        self.at_ns = now_ns
        return int(self.tokens)


@dataclass(slots=True)
class _CpuShare:
    """A CPU budget for rigs serving no settled pouch yet: seconds that may still be spent."""

    tokens: float = math.inf
    at_ns: int = 0

    def allows(self, now_ns: int, share: float, burst_s: float) -> bool:
        refill = (now_ns - self.at_ns) * 1e-9 * share
        self.tokens = min(burst_s, self.tokens + max(refill, 0.0))
        self.at_ns = now_ns
        return self.tokens > 0.0


@dataclass(slots=True, eq=False)
class _Rig:
    """What a rig's last tick taught the intake: its clock, and its pouches' slots (reused
    while the tick lists the same pouches and no slot changed hands)."""

    name: str
    seq: int = -1
    t_ns: int = 0
    cpu: _CpuShare = field(default_factory=_CpuShare)
    refused_share: float = 1.0
    """Of its last tick's rows, the part refused (what :meth:`Intake.charge_rig` charges)."""
    ids: bytes = b"\1"
    generation: int = -1
    slots: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    codes: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    events: int = 0
    details: dict[int, str] = field(default_factory=dict)
    waiting: set[str] = field(default_factory=set)
    """Pouches refused for room on the last tick: first in line on this one."""
    budget: _Budget = field(default_factory=_Budget)
    rows_held: int = -1
    """Of its last tick read in part, the rows up to the last one holding a slot or given one
    (−1: none read yet: as many as it holds slots)."""


def _stamp(params: np.ndarray, t_ns: int, now_ns: int) -> int:
    """A stamp's code against the receiver's clock (0, ``future``, ``stale``): the rule of
    :func:`_judge_one`, for a whole tick."""
    if now_ns > 0:
        future, stale = params[9], params[10]
        if future >= 0.0 and t_ns - now_ns > future:
            return _FUTURE
        if stale >= 0.0 and now_ns - t_ns > stale:
            return _STALE
    return 0


def _int_columns(slots: list[int], seq: list[int], t_ns: list[int]) -> np.ndarray:
    """:attr:`Batch.ints` of frames: slots, sequence numbers and times, the rest 0."""
    z = [0] * len(slots)
    return np.array((slots, seq, t_ns, z, z, z), dtype=np.int64)


def _marker_array(markers: Sequence[Sequence[tuple[float, float, float] | None]]) -> np.ndarray:
    """Frames' markers (5 rows each, None = occluded) as a (P, 5, 3) array, NaN where occluded.

    One list of every coordinate, then one conversion: measured here the cheapest way
    from decoded JSON to an array (itertools and ``np.fromiter`` on the rows are slower).
    """
    flat = [c for rows in markers for row in rows for c in (_NAN3 if row is None else row)]
    return np.array(flat, dtype=np.float64).reshape(len(markers), 5, 3)


# ---- the kernel ------------------------------------------------------------------------------

_ACTIVE, _SEQ, _T, _SEEN, _CAND_SEQ, _CAND_T, _CAND_N, _CAL_N, _KNOWN, _RING_I = range(10)
_NINT = 10
"""Columns of the per-slot int64 state."""


@nb.njit(cache=True)
def _judge(p, ints, last, fill_age, cal_sum, cal_frames, rest, frames, m, now_ns, heights, tally,
           watching, heater, wst, wblk, wring, wp, wev):  # fmt: skip
    """Judge frame i of pouch slot ``frames[0, i]`` for every i, in order, and watch the
    settled pouches' height signs and rests (:func:`..core.orientation.watch_step`).

    ``frames`` is :attr:`Batch.ints` (slot, seq, t_ns; code, flags and filled bits are
    written here, code 0 = accepted), ``heights`` gets the winding's measured heights (NaN
    unless accepted); ``m`` is repaired in place, each slot's state moved on, counts go into
    ``tally``, what a watch reports into ``wev``. A slot of −1 (a frame already refused) is
    skipped. Frames of one slot in one batch are judged in order. Returns how many frames
    need Python afterwards (a calibration to compute, a rejection to describe, a slot to
    reset, a watch's report).
    """
    events = 0
    for i in range(frames.shape[1]):
        s = frames[0, i]
        if s < 0:
            heights[i] = np.nan
            continue
        c, f, bits, h, missing = _judge_one(p, ints[s], last[s], fill_age[s], cal_sum[s],
                                            cal_frames[s], rest[s], frames[1, i], frames[2, i],
                                            m[i], now_ns)  # fmt: skip
        tally[_N_MISSING + 1] += missing
        if c:
            frames[3, i], frames[4, i], frames[5, i], heights[i] = c, f, bits, h
            tally[c] += 1
            events += 1
            continue
        tally[_N_ACCEPTED + 1] += 1
        tally[_N_FILLED + 1] += bits != 0
        tally[_N_GAP + 1] += (f & _GAP) != 0
        tally[_N_RESTART + 1] += (f & _RESTART) != 0
        tally[_N_RELABELLED + 1] += (f & _RELABELLED) != 0
        tally[_N_CLOCK_JUMP + 1] += (f & _CLOCK_JUMP) != 0
        if watching[s] and not f & _CALIBRATE:
            ev = watch_step(m[i], heater[0, i], heater[1, i], heater[2, i], frames[2, i] * 1e-9,
                            wst[s], wblk[s], wring[s], wp)  # fmt: skip
            if ev:
                wev[i] = ev
                f |= _WATCHED
        frames[3, i], frames[4, i], frames[5, i], heights[i] = c, f, bits, h
        events += (f & (_CALIBRATE | _RESET | _WATCHED | _UNFIT)) != 0
    return events


@nb.njit(cache=True)
def _judge_one(p, st, last, fill_age, cal_sum, cal_frames, rest, seq, t_ns, m, now_ns):
    """One frame of one slot (its state ``st``): (code, flags, filled bits, height, missing)."""
    gap_frames, restart_after, restart_frames, clock_jump = p[0], p[1], p[2], p[3]
    fps, margin, fill_frames, pose_frames, moved, future, stale = p[4:11]
    nan = np.nan
    if now_ns > 0:
        if future >= 0.0 and t_ns - now_ns > future:
            return _FUTURE, 0, 0, nan, 0
        if stale >= 0.0 and now_ns - t_ns > stale:
            return _STALE, 0, 0, nan, 0
    f, bits, missing = 0, 0, 0
    first = st[_ACTIVE] == 0
    if first:
        for k in range(5):
            if np.isnan(m[k, 0]) or np.isnan(m[k, 1]) or np.isnan(m[k, 2]):
                return _OCCLUDED_START, 0, 0, nan, 0
        f |= _RESET
    else:
        step, dt = seq - st[_SEQ], t_ns - st[_T]
        if step == 0:
            return _DUPLICATE, 0, 0, nan, 0
        if step < 0:
            if dt < restart_after:
                return _OUT_OF_ORDER, 0, 0, nan, 0
            # A newer frame with an older sequence: believed after restart_frames in a row.
            n = st[_CAND_N] + 1 if st[_CAND_N] and seq == st[_CAND_SEQ] + 1 else 1
            st[_CAND_SEQ], st[_CAND_T], st[_CAND_N] = seq, t_ns, n
            if n < restart_frames:
                return _RESTART_PENDING, 0, 0, nan, 0
            f |= _RESTART | _RESET
        else:
            if dt <= 0:
                return _BACKWARDS, 0, 0, nan, 0
            if step - 1 > gap_frames:
                if dt * fps * 2.0 < step * 1e9:  # the sequence ran ahead of the clock
                    return _INCONSISTENT, 0, 0, nan, 0
                f |= _GAP | _RESET
            elif abs(dt / 1e9 - step / fps) > clock_jump / 1e9:
                f |= _CLOCK_JUMP
            missing = step - 1
        # Fill occluded markers from the last frame (for a while), undo a corner swap.
        for k in range(5):
            seen = not (np.isnan(m[k, 0]) or np.isnan(m[k, 1]) or np.isnan(m[k, 2]))
            if not seen and fill_age[k] >= fill_frames:
                return _OCCLUDED, 0, 0, nan, missing
        bits, swapped = repair_markers(m, last, margin)
        if swapped:
            f |= _RELABELLED
    h = height(m, 0.0)
    if not np.isfinite(h):
        return _DEGENERATE, 0, 0, nan, missing
    # Accepted: move the slot on, and calibrate.
    for k in range(5):
        fill_age[k] = fill_age[k] + 1 if bits >> k & 1 else 0
    st[_ACTIVE], st[_SEQ], st[_T], st[_SEEN], st[_CAND_N] = 1, seq, t_ns, max(now_ns, t_ns), 0
    last[:] = m
    if first and st[_KNOWN] and _moved(m, rest, moved):
        st[_KNOWN] = 0  # a calibration file's rest that this pouch no longer fits
        f |= _UNFIT
    if (first and not st[_KNOWN]) or (f & (_RESTART | _GAP) and _moved(m, rest, moved)):
        st[_CAL_N] = 0
        st[_RING_I] = 0
        cal_sum[:] = 0.0
    if st[_CAL_N] < pose_frames:
        cal_sum += m
        cal_frames[st[_CAL_N]] = m
        st[_CAL_N] += 1
        if st[_CAL_N] == 1 or st[_CAL_N] == pose_frames:
            f |= _CALIBRATE | _RESET
    else:  # settled: the ring of the latest frames, for a rest taken again
        cal_frames[st[_RING_I] % int(pose_frames)] = m
        st[_RING_I] += 1
    if st[_CAL_N] < pose_frames:
        f |= _UNSETTLED
    return 0, f, bits, h, missing


@nb.njit(cache=True)
def _moved(m, rest, limit) -> bool:
    """Have the corners left their calibrated places (by more than the corners' play)?"""
    for k in _CORNERS:
        for c in range(3):
            if abs(m[k, c] - rest[k, c]) > limit:
                return True
    return False


@nb.njit(cache=True)
def repair_markers(m: np.ndarray, last: np.ndarray, margin: float) -> tuple[int, bool]:
    """Fill occluded markers from ``last`` and undo one swap of two corner labels, in place.

    A swap is undone only when it explains the frame better than the labels do by
    more than ``margin`` mm (summed over the two corners). Returns the filled
    markers as bits and whether labels were swapped back.
    """
    filled = 0
    for i in range(5):
        if np.isnan(m[i, 0]) or np.isnan(m[i, 1]) or np.isnan(m[i, 2]):
            m[i, :] = last[i, :]
            filled |= 1 << i
    d = np.empty((4, 4))
    for i in range(4):
        for j in range(4):
            a, b = _CORNERS[i], _CORNERS[j]
            d[i, j] = math.sqrt(
                (m[a, 0] - last[b, 0]) ** 2
                + (m[a, 1] - last[b, 1]) ** 2
                + (m[a, 2] - last[b, 2]) ** 2
            )
    best_i = best_j = -1
    best_gain = margin
    for i in range(4):
        for j in range(i + 1, 4):
            gain = d[i, i] + d[j, j] - d[i, j] - d[j, i]
            if gain > best_gain:
                best_i, best_j, best_gain = i, j, gain
    if best_i < 0:
        return filled, False
    a, b = _CORNERS[best_i], _CORNERS[best_j]
    for k in range(3):
        m[a, k], m[b, k] = m[b, k], m[a, k]
    return filled, True
