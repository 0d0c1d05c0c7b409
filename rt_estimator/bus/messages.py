"""The messages on the bus, as msgspec Structs: the single source of truth.

Every message travels as JSON, on Zenoh and in MCAP alike, and one ``decode`` call
both parses and validates it (the ``Meta`` constraints): a bad payload raises
:class:`MessageError`. Units are in the field names (``_mm``, ``_ul`` = mm³, ``_s``,
``_ns``); timestamps are integer nanoseconds of the wall clock. The JSON Schemas under
``schemas/`` are generated from these Structs (``rt-estimator schemas``).
"""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal, TypeVar

import msgspec

__all__ = [
    "AdaptState",
    "BridgeStatus",
    "CalibrationState",
    "ControlState",
    "Estimate",
    "Flags",
    "Health",
    "HeaterBridgeStatus",
    "HeaterChannel",
    "HeaterCommand",
    "Latency",
    "MarkerFrame",
    "MessageError",
    "Prediction",
    "RecorderStatus",
    "RigEstimate",
    "RigFrame",
    "RigPouch",
    "Status",
    "Target",
    "Truth",
    "decode",
    "encode",
    "json_schema",
]

N_MARKERS = 5
CENTRE = 2
"""Index of the centre marker. Markers 1, 0, 3, 4 are the corners, clockwise seen from above."""
CORNERS = (1, 0, 3, 4)

NAME_PATTERN = r"^[A-Za-z0-9_-]+$"
"""Pouch ids, rig, estimator, recorder and bridge names: one chunk of a key expression."""
PouchId = Annotated[str, msgspec.Meta(pattern=NAME_PATTERN, min_length=1, max_length=64)]
Coord = Annotated[float, msgspec.Meta(ge=-1e6, le=1e6, description="mm")]
Marker = tuple[Coord, Coord, Coord]
_INT64_MAX = (1 << 63) - 1  # what a sequence number or timestamp must fit (int64 arrays)
Seq = Annotated[int, msgspec.Meta(ge=0, le=_INT64_MAX)]
TimeNs = Annotated[
    int, msgspec.Meta(ge=0, le=_INT64_MAX, description="wall-clock time, integer ns")
]
Duty = Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]
Finite = Annotated[float, msgspec.Meta(ge=-1e12, le=1e12)]


class MessageError(ValueError):
    """A payload that is not a valid message. The text says what was wrong and where."""


class _Message(msgspec.Struct, kw_only=True, omit_defaults=False):
    pass


class MarkerFrame(_Message):
    """One motion-capture frame of one pouch (``lpm/<pouch>/markers``, 120 Hz).

    ``markers`` holds 5 markers in the paper's order; an occluded marker is
    ``null``.
    """

    pouch: PouchId
    seq: Seq
    t_ns: TimeNs
    markers: Annotated[list[Marker | None], msgspec.Meta(min_length=5, max_length=5)]


class RigPouch(_Message):
    """One pouch within a :class:`RigFrame`: its id and its 5 markers (``null`` = occluded)."""

    pouch: PouchId
    markers: Annotated[list[Marker | None], msgspec.Meta(min_length=5, max_length=5)]


MAX_RIG_POUCHES = 4096


class RigFrame(_Message):
    """One capture tick of a whole rig (``lpm/rig/<rig>/markers``).

    Motion-capture systems deliver one frame per tick for the whole scene; so does
    this message. ``seq`` counts the rig's ticks and ``t_ns`` is the tick's capture
    time: both hold for every pouch in it. A pouch may be missing from a tick (it is
    then a missing frame of that pouch), never listed twice.
    """

    rig: PouchId
    seq: Seq
    t_ns: TimeNs
    pouches: Annotated[list[RigPouch], msgspec.Meta(max_length=MAX_RIG_POUCHES)]


class HeaterCommand(_Message):
    """Heater state for one pouch (``lpm/<pouch>/heater``).

    Sent on every transition and as a heartbeat; a twin or rig that stops
    hearing heartbeats turns its heater off by itself.
    """

    pouch: PouchId
    seq: Seq
    t_ns: TimeNs
    on: bool
    duty: Duty = 0.0
    reason: Literal["transition", "heartbeat", "max_on_time", "stop", "control", "deadman"] = (
        "transition"
    )
    source: Literal["schedule", "explicit", "control", "manual", "excitation"] = "schedule"
    """What decided it: the paper's ``schedule``, an ``explicit`` one, a volume ``control``ler,
    an ``excitation`` for a control model's training data (random duty, PRBS, chirp)."""
    cycle: int | None = None
    """Index of the (t_on, t_off) pair in the schedule (an excitation's: of its cycle)."""
    repeat: int | None = None
    """Repetition of the pair within its cycle (0 … m−1)."""
    t_on_s: float | None = None
    t_off_s: float | None = None
    schedule: Annotated[str, msgspec.Meta(max_length=32)] | None = None
    """The named schedule that decided it (``paper``, ``random-duty``, ``prbs``, ``chirp``;
    None: an explicit schedule or a controller): ``train`` records which it learnt from."""

    @property
    def level(self) -> float:
        """The heater power this command asks for, 0–1: ``duty`` when on (full if it is 0)."""
        return (self.duty if self.duty > 0 else 1.0) if self.on else 0.0


class Flags(_Message):
    """Quality of an estimate."""

    warming_up: bool = False
    """The reservoir has seen fewer frames than its washout since it (re)started."""
    gap: bool = False
    """The state was restarted because frames were missing for too long."""
    filled: list[int] = []
    """Markers that were occluded and filled from their last good value."""
    relabelled: bool = False
    """Corner labels were swapped by the capture system and put back in order."""
    orientation_pending: bool = False
    """The height sign is not decided yet (no heating from rest has moved the pouch since it
    was first seen, and no calibration file knew it): heights and volumes are null
    (docs/intake.md, "Which way is up")."""
    rest_pending: bool = False
    """The pouch sank below its rest with the heater off (it started warm): heights and
    volumes are null until it has cooled and its rest is taken again."""


class Prediction(_Message):
    """The predicted state H frames after the frame an estimate answers."""

    horizon_frames: int
    horizon_s: float
    markers: list[Marker]
    height_mm: float | None
    """Null while the pouch's sign or rest is pending (see :class:`Flags`)."""
    volume_ul: float | None


class Estimate(_Message):
    """The estimator's answer to one accepted frame (``lpm/<pouch>/estimate``)."""

    pouch: PouchId
    seq: Seq
    t_ns: TimeNs
    """Capture time of the frame this answers."""
    publish_ns: TimeNs
    model_id: str
    height_mm: float | None
    """Measured centre height of that frame, above its rest value; null while the pouch's
    height sign or rest is pending (``flags.orientation_pending``, ``flags.rest_pending``):
    unknown is not a number."""
    volume_ul: float | None
    """Measured inflated volume of that frame (Eq. 8); null likewise."""
    predictions: list[Prediction]
    flags: Flags = msgspec.field(default_factory=Flags)


class RigEstimate(_Message):
    """The estimator's answer to one rig frame (``lpm/rig/<rig>/estimate``): one message a tick.

    Columns, pouch by pouch: ``pouches[i]``'s measured height is ``height_mm[i]`` and its
    prediction for ``horizons_s[k]`` ahead is ``predicted_height_mm[i][k]``. Predicted
    markers are included for small rigs only (``predicted_markers[i][k]``: 5 markers), so a
    large rig costs one small message per tick. Pouches of the tick that got no estimate
    are in ``refused``, by reason.
    """

    rig: PouchId
    seq: Seq
    t_ns: TimeNs
    """Capture time of the rig frame this answers."""
    publish_ns: TimeNs
    model_id: str
    horizons_frames: list[int]
    horizons_s: list[float]
    pouches: list[PouchId]
    height_mm: list[float | None]
    """Measured centre height of each pouch in that frame, above its rest value (null for the
    pouches listed in ``orientation_pending`` or ``rest_pending``, as in :class:`Estimate`)."""
    volume_ul: list[float | None]
    predicted_height_mm: list[list[float | None]]
    predicted_volume_ul: list[list[float | None]]
    predicted_markers: list[list[list[Marker]]] | None = None
    warming_up: list[int] = []
    """Indices (into ``pouches``) of estimates still warming up."""
    gap: list[int] = []
    filled: list[int] = []
    """Indices of pouches with occluded markers filled from their last good value."""
    relabelled: list[int] = []
    orientation_pending: list[int] = []
    """Indices of pouches whose height sign is not decided yet (see ``Flags``)."""
    rest_pending: list[int] = []
    """Indices of pouches whose rest is taken again once they cool (see ``Flags``)."""
    refused: dict[str, list[PouchId]] = {}


class Truth(_Message):
    """The twin's noise-free state (``lpm/<pouch>/truth``), for evaluation only."""

    pouch: PouchId
    seq: Seq
    t_ns: TimeNs
    markers: Annotated[list[Marker], msgspec.Meta(min_length=5, max_length=5)]
    height_mm: float
    volume_ul: float
    heater: Duty
    plate_c: float
    liquid_c: float
    vapour_ul: float


class Target(_Message):
    """A target volume for closed-loop control (``lpm/<pouch>/target``); null releases."""

    pouch: PouchId
    t_ns: TimeNs
    volume_ul: Annotated[float, msgspec.Meta(ge=0.0, le=1e6)] | None


class ControlState(_Message):
    """What a volume controller saw and decided (``lpm/<pouch>/control``), one per estimate."""

    pouch: PouchId
    t_ns: TimeNs
    """Capture time of the estimate this answers (or the time of a refused target)."""
    controller: Literal["predictive", "thermostat", "mpc"]
    status: Literal[
        "tracking", "released", "invalid", "over_volume", "refused", "undecided", "no_response"
    ]
    """``invalid``: the estimate was flagged (warming up, gap), heater off; ``undecided``: the
    pouch's orientation or rest is pending, so its volume is unknown: heater off (or the
    bounded exploratory pulse); ``refused``: the last target was not taken (``note`` says
    why); ``over_volume``: above the cut-off; ``no_response``: heated without the volume
    rising, heater off until a new target."""
    target_ul: float | None
    reference_ul: float | None
    """Where the controller steers now (a ramp towards the target)."""
    measured_ul: float | None
    """None while the estimate's volume is unknown (``undecided``)."""
    predicted_ul: float | None
    """The volume the decision rests on: the filtered prediction ``horizon_s`` ahead."""
    horizon_s: float
    """0 for a controller on the measured volume."""
    error_ul: float
    """target − predicted (0 when released or unknown)."""
    duty: Duty
    """The heater duty the controller asks for (the actuator's safety may still cut it)."""
    heater_on: bool
    note: str | None = None
    off_reason: (
        Literal["released", "invalid", "undecided", "over_volume", "timeout", "no_response",
                "at_target", "refused"] | None
    ) = None  # fmt: skip
    """Why the heater is off when it is (None while it heats): ``at_target`` when the
    controller itself chose duty 0, the status otherwise, ``timeout`` without estimates."""
    plan: list[Duty] = []
    """The MPC's chosen duty plan, one duty per step of ``plan_step_s`` (empty for others)."""
    plan_step_s: float = 0.0
    plan_volume_ul: list[float] = []
    """The volume the model predicts under that plan at each of ``plan_horizons_s``."""
    plan_horizons_s: list[float] = []
    undecided_count: int = 0
    """Estimates of this pouch refused so far because its orientation or rest was pending."""
    explore_count: int = 0
    """Exploratory pulses the controller gave this pouch so far while its sign was undecided
    (a heating from rest decides it: without one an uncommissioned pouch is never heated)."""


class Latency(_Message):
    """Percentiles of a latency over a reporting window, in µs."""

    n: int = 0
    p50_us: float = 0.0
    p90_us: float = 0.0
    p99_us: float = 0.0
    max_us: float = 0.0


class RecorderStatus(_Message):
    """A recorder's state (``lpm/@recorder/<name>/status``, 1 Hz), folded into Health."""

    ok: bool
    """Recording now: the last write to the current file succeeded."""
    file: str | None = None
    """The file being written (None while no file could be opened)."""
    messages: int = 0
    """Messages safely in files (flushed), since the recorder started."""
    lost: int = 0
    """Messages received but not in any file: the disk was full or unwritable."""
    rejected: int = 0
    """Payloads that were not JSON, not recorded (every channel's encoding is json)."""
    error: str | None = None
    """The last failure, kept until recording resumes."""
    deleted_files: int = 0
    """Files deleted by the retention budget (``--keep-gb``, ``--keep-days``), since start."""
    deleted_bytes: int = 0
    kept_bytes: int = 0
    """Bytes of recordings in the directory (the open file included) after the last check."""


class AdaptState(_Message):
    """Learning while serving (``run --adapt``), folded into Health and Status: what the
    readout has learnt from the live frames, and what was decided with it."""

    space: str
    """What is re-fitted: ``full`` (the readout from the reservoir's states) or ``modes``."""
    root_model_id: str
    """The model the adaptation started from (every adopted readout descends from it)."""
    pairs: int = 0
    """(features at t, measured target at t + H) pairs accumulated since start."""
    dropped: int = 0
    """Pairs the background did not take in time (it fell behind the frames)."""
    train_weight: float = 0.0
    """The training sums' rows, weighted by the forgetting."""
    held_weight: float = 0.0
    """The held-back window's rows, weighted likewise."""
    solves: int = 0
    last_solve_t_ns: int = 0
    """Capture time of the newest frame the last solve used (0: none yet)."""
    last_outcome: str | None = None
    """``adopted: …`` or ``kept: …`` and why, of the last solve."""
    swaps: int = 0
    last_swap_t_ns: int = 0
    last_swap_reason: str | None = None
    last_swap_model_id: str | None = None
    last_swap_file: str | None = None
    """The adopted readout's model file (its name only)."""
    nrmse_serving: list[float] = []
    """Per horizon, on the held-back window at the last solve: the centre height coordinate's
    NRMSE of the serving readout, of the candidate, of persistence."""
    nrmse_candidate: list[float] = []
    nrmse_persistence: list[float] = []


class BridgeStatus(_Message):
    """A bridge's state (``lpm/@bridge/<name>/status``, 1 Hz, JSON). Counters are since start."""

    name: str
    source: str
    """The capture system (``natnet``)."""
    rig: str
    t_ns: int
    uptime_s: float
    connected: bool
    """Frames are arriving from the source."""
    server: dict[str, Any] = {}
    """What the source says about the server: address, application, bitstream version, clock."""
    pouches: int = 0
    resolved: int = 0
    """Pouches of the rig file the current model and frames let the bridge map."""
    frames_in: int = 0
    """Scene frames decoded."""
    frames_out: int = 0
    """Ticks published (rig frames, or sets of per-pouch frames)."""
    pouch_frames_out: int = 0
    dropped: dict[str, int] = {}
    """Packets or frames not published, by reason."""
    markers: dict[str, int] = {}
    """Markers published as null, by reason (``occluded``, ``mislabelled``), and ``unknown``."""
    missing_frames: int = 0
    restarts: int = 0
    model_changes: int = 0
    stamps: dict[str, int] = {}
    """Frames by how their capture time was found (``mid_exposure``, ``receive``)."""
    latency: Latency = msgspec.field(default_factory=Latency)
    """Packet received (kernel time) → published, over the last status period."""
    server_latency: Latency = msgspec.field(default_factory=Latency)
    """The server's own mid-exposure → transmit, over the last status period."""
    unresolved: dict[str, str] = {}
    """Pouches that cannot be mapped now, and why."""
    last_error: str | None = None


class HeaterChannel(_Message):
    """One channel of the board, as the bridge drives it."""

    pouch: str
    channel: int
    duty: float
    """What the bridge drives now, 0–1 (0 after the dead-man)."""
    device_duty: float | None
    """What the board last reported for it, 0–1 (None while unknown or disconnected)."""
    last_command_age_s: float | None
    """Seconds since the last command for this pouch (None: none yet)."""
    deadman: bool = False
    """Turned off because its commands stopped; cleared by the next one."""


class HeaterBridgeStatus(_Message):
    """A heater bridge's state (``lpm/@heater/<name>/status``, 1 Hz). Counters since start."""

    name: str
    t_ns: int
    uptime_s: float
    port: str
    connected: bool
    """The board is identified and driven now."""
    firmware: str | None = None
    protocol: int | None = None
    device_channels: int | None = None
    watchdog_ms: int | None = None
    device_state: str | None = None
    """``IDLE``, ``RUN`` or ``TRIP`` (its watchdog turned everything off), as last reported."""
    device_faults: list[str] = []
    """The board's fault bits, in words."""
    device_trips: int | None = None
    channels: list[HeaterChannel] = []
    counts: dict[str, int] = {}
    """By reason; see docs/real-rig.md."""
    latency: Latency = msgspec.field(default_factory=Latency)
    """Command received → its line written to the port, since the last status, µs."""
    last_error: str | None = None


class Health(_Message):
    """Estimator health (``lpm/@estimator/<name>/health``, 1 Hz). Counters are since start."""

    name: str
    t_ns: TimeNs
    uptime_s: float
    model_id: str
    pouches: int
    frames_in: int
    estimates_out: int
    rejected: dict[str, int]
    """Frames not estimated, by reason (``malformed``, ``duplicate``, ``out_of_order``, …)."""
    repaired: dict[str, int] = {}
    """Frames estimated after a repair, by kind (``filled``, ``relabelled``, ``gap``, …)."""
    heater_refused: dict[str, int] = {}
    """Heater commands not taken, by reason (``malformed``, ``bad_key``, ``unknown_pouch``)."""
    heater_evicted: int = 0
    """Pouches whose heater commands were forgotten to keep ``max_pouches`` (least recent first)."""
    evicted: int = 0
    """Pouches that gave their slot to a new one (silent, and every slot taken)."""
    expired: int = 0
    """Pouches forgotten after a long silence (``expire_s``)."""
    missing: int = 0
    """Frames never received: holes in the pouches' sequence numbers."""
    late: int = 0
    """Estimates published later than the latency budget after their frame was received
    (``receive_latency``: what the estimator costs; the capture system's own delay is not
    held against it)."""
    latency: Latency = msgspec.field(default_factory=Latency)
    """Capture → publish over the last reporting window: what the rig and the estimator
    cost together (a real rig's capture stamp is mid-exposure: its own delay is in it)."""
    receive_latency: Latency = msgspec.field(default_factory=Latency)
    """Receive → publish over the last reporting window: what the estimator costs."""
    calibration: dict[str, int] = {}
    """Since start: signs ``decided`` and ``contradicted`` (a heating moved the pouch the
    other way), pouches found below their rest (``rest_low``: started warm) and calibrated
    again once cooled (``rest_recalibrated``), calibrations that no longer fit (``unfit``);
    and ``pending`` now: pouches whose height sign or rest is not decided."""
    recording: RecorderStatus | None = None
    adapt: AdaptState | None = None
    """Learning while serving (``run --adapt``); None when off."""
    precision: str = "float64"
    """The arithmetic served (float32, mixed, float64: docs/model.md "Precision")."""
    precision_checks: int = 0
    """Served frames re-computed in float64 by the running check (one pouch at a time)."""
    precision_worst_mm: float = 0.0
    """The largest deviation from float64 the check has seen, mm."""
    precision_fallbacks: int = 0
    """Times the check saw more than the tolerance and switched the model to float64."""


class CalibrationState(_Message):
    """What an estimator knows of its pouches' calibration (in :class:`Status`)."""

    file: str | None = None
    """The calibration file's name (None: the estimator keeps none)."""
    pouches: int = 0
    """Pouches in it (as read at start, or as last written)."""
    error: str | None = None
    """Why the file could not be read or written (the estimator then learns every pouch)."""
    written_ns: int = 0
    """When it was last written (0: not yet)."""
    pending: list[PouchId] = []
    """Pouches served whose height sign or rest is not decided yet (their heights are null)."""
    sources: dict[str, int] = {}
    """Pouches served, by where their height sign comes from (``heating``, ``file``, …)."""


class Status(_Message):
    """Reply of the ``lpm/@estimator/<name>/status`` queryable."""

    name: str
    version: str
    t_ns: TimeNs
    uptime_s: float
    key: str
    model_id: str
    model_path: str
    """The model's file name only: where it lives on the estimator's machine stays there."""
    variant: str
    horizons: list[int]
    pouches: list[str]
    frames_in: int
    estimates_out: int
    rejected: dict[str, int]
    reloads: int
    last_reload_error: str | None = None
    calibration: CalibrationState = msgspec.field(default_factory=CalibrationState)
    late: int = 0
    """As in :class:`Health`."""
    latency: Latency = msgspec.field(default_factory=Latency)
    """Capture → publish over the last Health window."""
    receive_latency: Latency = msgspec.field(default_factory=Latency)
    """Receive → publish over the last Health window."""
    bus: str = ""
    """The name (Zenoh namespace) of the bus the estimator serves on."""
    adapt: AdaptState | None = None


MESSAGE_TYPES: tuple[type[msgspec.Struct], ...] = (
    MarkerFrame,
    RigFrame,
    HeaterCommand,
    Estimate,
    RigEstimate,
    Truth,
    Target,
    ControlState,
    Health,
    RecorderStatus,
    BridgeStatus,
    HeaterBridgeStatus,
    Status,
)

T = TypeVar("T", bound=msgspec.Struct)

_encoder = msgspec.json.Encoder()
_decoders: dict[type, msgspec.json.Decoder] = {t: msgspec.json.Decoder(t) for t in MESSAGE_TYPES}
MAX_INPUT_BYTES = 1 << 14
"""Inputs larger than this are refused unread (a MarkerFrame is ≈ 300 bytes). msgspec reads
a whole array before checking its length, ≈ 50 ms for 3 MB of markers: a flood of such
garbage would starve the estimator of the good frames queued behind it."""
_SMALL = (MarkerFrame, HeaterCommand, Target)
MAX_RIG_BYTES = 1 << 22
"""A rig frame of 4096 pouches is ≈ 1.3 MB of JSON: larger ones are refused unread."""


def encode(msg: msgspec.Struct) -> bytes:
    """Serialise a message to JSON bytes."""
    return _encoder.encode(msg)


def decode(kind: type[T], payload: bytes | bytearray | memoryview) -> T:
    """Parse and validate ``payload`` as a ``kind``; raise :class:`MessageError` if it is not."""
    if len(payload) > MAX_INPUT_BYTES and kind in _SMALL:
        raise MessageError(f"invalid {kind.__name__}: {len(payload)} bytes, over {MAX_INPUT_BYTES}")
    if kind is RigFrame and len(payload) > MAX_RIG_BYTES:
        raise MessageError(f"invalid RigFrame: {len(payload)} bytes, over {MAX_RIG_BYTES}")
    try:
        return _decoders[kind].decode(payload)
    except (msgspec.ValidationError, msgspec.DecodeError) as exc:
        raise MessageError(f"invalid {kind.__name__}: {exc}") from None
    except RecursionError:  # msgspec skips unknown fields recursively: {"x": [[[[… is one
        raise MessageError(f"invalid {kind.__name__}: JSON nested too deeply") from None


def json_schema(kind: type[msgspec.Struct]) -> dict[str, Any]:
    """The JSON Schema of a message, with the object at its root (Foxglove requires it).

    msgspec puts a ``$ref`` at the root; we lift the referenced definition up and
    keep the others (nested Structs) in ``$defs``.
    """
    raw = msgspec.json.schema(kind)
    defs = dict(raw.get("$defs", {}))
    root = defs.pop(kind.__name__)
    schema: dict[str, Any] = {"$schema": "https://json-schema.org/draft/2020-12/schema", **root}
    if defs:
        schema["$defs"] = defs
    return schema


def schema_text(kind: type[msgspec.Struct]) -> str:
    """The schema as committed under ``schemas/``: stable key order, trailing newline."""
    return json.dumps(json_schema(kind), indent=2, sort_keys=True) + "\n"
