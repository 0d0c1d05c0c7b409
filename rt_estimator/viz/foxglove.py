"""Our bus messages as Foxglove 3D: scenes, pouch frames and log lines.

The bus and the recordings speak JSON (:mod:`..messages`), which Foxglove shows as tables
and plots. To *see* the pouches, this module turns those messages into Foxglove's own
schemas, encoded as protobuf by ``foxglove-sdk`` with the official descriptors, for two
users: the recorder, which adds them to every MCAP file next to the JSON channels
(:meth:`Converter.attach`), and the live view (:mod:`.live`).

Topics. They exist only in recordings and in the live view, never on Zenoh: a Zenoh key
cannot start with ``/``, so none of them can ever collide with a key (MCAP topic = key).

- ``/foxglove/<pouch>/scene`` (``foxglove.SceneUpdate``): markers, truth, predicted shapes;
- ``/foxglove/tf`` (``foxglove.FrameTransform``): ``capture`` → ``pouch/<pouch>``, 1 Hz;
- ``/foxglove/log`` (``foxglove.Log``): bus events and the process's own log lines.

Entities of a pouch's scene, in the ``capture`` frame (the capture system's, in metres):
``<p>/measured`` (white, 3 mm spheres like the real markers, the outline), ``<p>/truth``
(the twin's, green), ``<p>/predicted +0.25 s (30 fr)`` per horizon (coloured from blue,
near, to red, far; the markers, the outline and the height and volume as metadata) and
``<p>/path`` (the centre's predicted path over the horizons, labelled). The outline is
the corner loop 1 → 0 → 3 → 4 (clockwise seen from above) and a spoke from each corner
to the centre 2, so the bulge of a predicted shape shows from any side.

The pouch frame is derived here, from the measured markers, as the estimator derives it
(:func:`.geometry.pouch_frame` over the first ``pose_frames`` frames; :func:`local_frame`
is the same computation in NumPy, tested equal, so the recorder never loads Numba). It
works on any recording, with or without an estimator, and changes nothing on the bus.
A pouch whose corners stay more than ``moved_mm`` away for a second is calibrated again.

Scenes are written at most ``scene_hz`` times a second per pouch and source (by capture
time, so a replay gives the same file): 30 Hz is smooth for a pouch that inflates over
seconds, and costs the recorder about a third of drawing every 120 Hz frame
(``bench/bench_foxglove.py``). The JSON channels keep every message.
"""

from __future__ import annotations

import colorsys
import functools
import itertools
import logging
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import msgspec
import numpy as np
from foxglove import Schema
from foxglove.messages import (
    Color,
    Duration,
    FrameTransform,
    KeyValuePair,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)
from mcap.writer import Writer

from ..bus.keys import message_type
from ..bus.messages import (
    CENTRE,
    CORNERS,
    MAX_RIG_POUCHES,
    ControlState,
    Estimate,
    Health,
    HeaterCommand,
    MarkerFrame,
    MessageError,
    RecorderStatus,
    RigFrame,
    Truth,
    decode,
)

__all__ = [
    "LOG_TOPIC",
    "ROOT_FRAME",
    "SCHEMAS",
    "TF_TOPIC",
    "Converter",
    "LogQueue",
    "McapScene",
    "Out",
    "estimate_scene",
    "local_frame",
    "log_line",
    "log_record",
    "markers_scene",
    "pouch_frame_id",
    "pouch_transform",
    "scene_topic",
    "truth_scene",
]

log = logging.getLogger(__name__)

PREFIX = "/foxglove"
TF_TOPIC = f"{PREFIX}/tf"
LOG_TOPIC = f"{PREFIX}/log"
ROOT_FRAME = "capture"
"""The capture system's frame: every scene entity is drawn in it."""
MM = 1e-3
"""Foxglove works in metres; our coordinates are mm."""
ENCODING = "protobuf"
SCHEMAS: dict[str, Schema] = {
    s.name: s for s in (SceneUpdate.get_schema(), FrameTransform.get_schema(), Log.get_schema())
}
"""The official schemas (protobuf FileDescriptorSets, as foxglove-sdk ships them), by name."""
SCENE, TF, LOG = "foxglove.SceneUpdate", "foxglove.FrameTransform", "foxglove.Log"

# The outline as index pairs into the 5 markers: the corner loop, then corner → centre.
_LOOP = (*CORNERS, CORNERS[0])
OUTLINE = (*(i for pair in itertools.pairwise(_LOOP) for i in pair),
           *(i for c in CORNERS for i in (c, CENTRE)))  # fmt: skip
_IDENTITY = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
_ORIGIN = Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=_IDENTITY)
_LIFETIME = Duration(1, 0)
"""Entities vanish a second after their source stops (an estimator that died, a pouch gone)."""
MEASURED = Color(r=0.95, g=0.95, b=0.95, a=1.0)
TRUTH = Color(r=0.3, g=0.85, b=0.4, a=0.9)
_MARKER_M = 3.0 * MM  # the rig's markers are 3 mm hemispheres
_PREDICTED_M = 2.0 * MM
_TRUTH_M = 1.5 * MM
_LINE_PX = 2.0
_LABEL_PX = 12.0
_LABEL_UP_M = 4.0 * MM


class Out(NamedTuple):
    """One Foxglove message: where it goes, its schema's name, its protobuf bytes."""

    topic: str
    schema: str
    data: bytes


def scene_topic(pouch: str) -> str:
    return f"{PREFIX}/{pouch}/scene"


def pouch_frame_id(pouch: str) -> str:
    """The pouch's local frame, a child of :data:`ROOT_FRAME`."""
    return f"pouch/{pouch}"


def _stamp(t_ns: int) -> Timestamp:
    return Timestamp(t_ns // 1_000_000_000, t_ns % 1_000_000_000)


def horizon_rgba(k: int, n: int, alpha: float = 0.75) -> tuple[float, float, float, float]:
    """Horizon ``k`` of ``n``: blue for the nearest, through magenta, to red for the farthest."""
    hue = 0.62 + 0.38 * (k / (n - 1) if n > 1 else 0.0)
    return (*colorsys.hsv_to_rgb(hue % 1.0, 0.8, 1.0), alpha)


@functools.cache
def horizon_colour(k: int, n: int) -> Color:
    r, g, b, a = horizon_rgba(k, n)
    return Color(r=r, g=g, b=b, a=a)


@functools.cache
def _size(m: float) -> Vector3:
    return Vector3(x=m, y=m, z=m)


def _shape(
    markers: Sequence[Sequence[float] | None], colour: Color, size_m: float
) -> tuple[list[SpherePrimitive], list[LinePrimitive]]:
    """Spheres at the markers and the outline between them; occluded (None) ones are left out."""
    size = _size(size_m)
    spheres, points, index = [], [], {}
    for i, m in enumerate(markers):
        if m is None:
            continue
        x, y, z = m[0] * MM, m[1] * MM, m[2] * MM
        pose = Pose(position=Vector3(x=x, y=y, z=z), orientation=_IDENTITY)
        spheres.append(SpherePrimitive(pose=pose, size=size, color=colour))
        index[i] = len(points)
        points.append(Point3(x=x, y=y, z=z))
    pairs = [
        (index[a], index[b])
        for a, b in zip(OUTLINE[::2], OUTLINE[1::2], strict=True)
        if a in index and b in index
    ]
    if not pairs:
        return spheres, []
    line = LinePrimitive(
        type=LinePrimitiveLineType.LineList,
        pose=_ORIGIN,
        thickness=_LINE_PX,
        scale_invariant=True,
        points=points,
        color=colour,
        indices=[i for pair in pairs for i in pair],
    )
    return spheres, [line]


def _entity(
    pouch: str,
    what: str,
    t_ns: int,
    spheres: list[SpherePrimitive] | None = None,
    lines: list[LinePrimitive] | None = None,
    texts: list[TextPrimitive] | None = None,
    metadata: dict[str, str] | None = None,
) -> SceneEntity:
    return SceneEntity(
        timestamp=_stamp(t_ns),
        frame_id=ROOT_FRAME,
        id=f"{pouch}/{what}",
        lifetime=_LIFETIME,
        metadata=[KeyValuePair(key=k, value=v) for k, v in metadata.items()] if metadata else None,
        spheres=spheres,
        lines=lines,
        texts=texts,
    )


def markers_scene(pouch: str, t_ns: int, markers: Sequence[Sequence[float] | None]) -> SceneUpdate:
    """The measured markers of one frame (a MarkerFrame, or one pouch of a RigFrame).

    Metadata (shown when an entity is clicked) is kept to what the JSON channel beside
    it does not say at a glance: each field is a fraction of a µs more per scene.
    """
    spheres, lines = _shape(markers, MEASURED, _MARKER_M)
    occluded = [str(i) for i, m in enumerate(markers) if m is None]
    meta = {"occluded": ",".join(occluded)} if occluded else None
    return SceneUpdate(entities=[_entity(pouch, "measured", t_ns, spheres, lines, None, meta)])


def truth_scene(truth: Truth) -> SceneUpdate:
    """The twin's noise-free markers: what the measured and predicted ones should be."""
    spheres, lines = _shape(truth.markers, TRUTH, _TRUTH_M)
    return SceneUpdate(entities=[_entity(truth.pouch, "truth", truth.t_ns, spheres, lines)])


def horizon_name(horizon_frames: int, horizon_s: float) -> str:
    """``+0.25 s (30 fr)``: how a horizon is named in entity ids and labels."""
    return f"+{horizon_s:.2f} s ({horizon_frames} fr)"


def _ul(volume_ul: float | None) -> str:
    """A volume for a label; "? µL" while the pouch's sign or rest is pending (null)."""
    return "? µL" if volume_ul is None else f"{volume_ul:.0f} µL"


def _label(p: Sequence[float], text: str, colour: Color) -> TextPrimitive:
    pose = Pose(
        position=Vector3(x=p[0] * MM, y=p[1] * MM, z=p[2] * MM + _LABEL_UP_M), orientation=_IDENTITY
    )
    return TextPrimitive(
        pose=pose,
        billboard=True,
        font_size=_LABEL_PX,
        scale_invariant=True,
        color=colour,
        text=text,
    )


def estimate_scene(est: Estimate, centre: Sequence[float] | None = None) -> SceneUpdate:
    """The predicted shape at every horizon, and the centre's path through them.

    ``centre`` is the measured centre of the frame the estimate answers, where the path
    starts (None: it starts at the first horizon).
    """
    n = len(est.predictions)
    entities = []
    path, colours, labels = [], [], []
    if centre is not None:
        path.append(Point3(x=centre[0] * MM, y=centre[1] * MM, z=centre[2] * MM))
        colours.append(MEASURED)
        labels.append(_label(centre, f"{est.pouch} {_ul(est.volume_ul)}", MEASURED))
    for k, p in enumerate(est.predictions):
        colour = horizon_colour(k, n)
        name = horizon_name(p.horizon_frames, p.horizon_s)
        spheres, lines = _shape(p.markers, colour, _PREDICTED_M)
        meta = {
            "height_mm": "unknown" if p.height_mm is None else f"{p.height_mm:.3f}",
            "volume_ul": "unknown" if p.volume_ul is None else f"{p.volume_ul:.1f}",
        }
        entities.append(
            _entity(est.pouch, f"predicted {name}", est.t_ns, spheres, lines, None, meta)
        )
        c = p.markers[CENTRE]
        path.append(Point3(x=c[0] * MM, y=c[1] * MM, z=c[2] * MM))
        colours.append(colour)
        if k == n - 1:  # one label per end of the path: a label costs as much as a sphere
            labels.append(_label(c, f"+{p.horizon_s:.2f} s {_ul(p.volume_ul)}", colour))
    if len(path) > 1:
        line = LinePrimitive(
            type=LinePrimitiveLineType.LineStrip,
            pose=_ORIGIN,
            thickness=_LINE_PX,
            scale_invariant=True,
            points=path,
            colors=colours,
        )
        meta = {"warming_up": "true"} if est.flags.warming_up else None
        entities.append(_entity(est.pouch, "path", est.t_ns, None, [line], labels, meta))
    return SceneUpdate(entities=entities)


# ---- the pouch frame ------------------------------------------------------------------------


def local_frame(markers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`.geometry.pouch_frame` of one (5, 3) frame, in NumPy: ``(R, origin)``.

    Rows of ``R`` are the local x, y, z axes in capture coordinates: z up through the
    corners' least-squares plane (its sign from their clockwise order), x from the left
    edge (1, 4) to the right (0, 3), origin at the corners' centroid. Raises ValueError
    if the corners do not span a plane.
    """
    m = np.asarray(markers, dtype=np.float64).reshape(5, 3)
    corners = m[list(CORNERS)]
    origin = corners.mean(axis=0)
    d = corners - origin
    values, vectors = np.linalg.eigh(d.T @ d)
    if not (np.all(np.isfinite(values)) and values[1] > 1e-9 * max(values[2], 1e-300)):
        raise ValueError("corner markers are degenerate: no plane through them")
    z = vectors[:, 0]
    if z @ np.cross(m[0] - m[4], m[1] - m[3]) < 0.0:
        z = -z
    x = (m[0] + m[3]) / 2 - (m[1] + m[4]) / 2
    x = x - (x @ z) * z
    norm = float(np.linalg.norm(x))
    if not norm > 0.0:
        raise ValueError("corner markers are degenerate: no left-to-right edge")
    x /= norm
    return np.stack([x, np.cross(z, x), z]), origin


def _quaternion(rot: np.ndarray) -> Quaternion:
    """The rotation local → capture (the matrix ``rot.T``) as a unit quaternion.

    Bar-Itzhack's method: the eigenvector of the largest eigenvalue of a symmetric 4 × 4
    matrix built from the rotation matrix; no branches, no division by a small number.
    """
    (a, b, c), (d, e, f), (g, h, i) = rot.T
    k = np.array(
        [
            [a - e - i, b + d, c + g, h - f],
            [b + d, e - a - i, f + h, c - g],
            [c + g, f + h, i - a - e, d - b],
            [h - f, c - g, d - b, a + e + i],
        ]
    )
    x, y, z, w = np.linalg.eigh(k)[1][:, -1]
    return Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))


def pouch_transform(pouch: str, t_ns: int, rot: np.ndarray, origin: np.ndarray) -> FrameTransform:
    """``capture`` → ``pouch/<pouch>``: where the pouch's local frame sits in the capture volume."""
    o = np.asarray(origin, dtype=np.float64) * MM
    return FrameTransform(
        timestamp=_stamp(t_ns),
        parent_frame_id=ROOT_FRAME,
        child_frame_id=pouch_frame_id(pouch),
        translation=Vector3(x=float(o[0]), y=float(o[1]), z=float(o[2])),
        rotation=_quaternion(np.asarray(rot, dtype=np.float64)),
    )


# ---- log lines ------------------------------------------------------------------------------

_LEVELS = (
    (logging.CRITICAL, LogLevel.Fatal),
    (logging.ERROR, LogLevel.Error),
    (logging.WARNING, LogLevel.Warning),
    (logging.INFO, LogLevel.Info),
)


def log_line(
    t_ns: int, level: LogLevel, name: str, message: str, file: str = "", line: int = 0
) -> Log:
    return Log(
        timestamp=_stamp(t_ns), level=level, message=message, name=name, file=file, line=line
    )


def log_record(record: logging.LogRecord) -> Log:
    """A Python log record as a Foxglove log line (name = logger, file and line kept)."""
    level = next((fl for py, fl in _LEVELS if record.levelno >= py), LogLevel.Debug)
    return log_line(
        int(record.created * 1e9),
        level,
        record.name,
        record.getMessage(),
        record.pathname,
        record.lineno,
    )


class LogQueue(logging.Handler):
    """A logging handler that queues the process's log lines as Foxglove messages.

    Logging may happen on any thread; whoever writes the Foxglove channels drains
    :attr:`pending` (a bounded deque: appending is thread-safe and never blocks).
    """

    def __init__(self, level: int = logging.INFO, maxlen: int = 1024) -> None:
        super().__init__(level)
        self.pending: deque[Out] = deque(maxlen=maxlen)

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.pending.append(Out(LOG_TOPIC, LOG, log_record(record).encode()))
        except Exception:  # a handler must never raise into the code that logs
            self.handleError(record)


# ---- the stateful converter -----------------------------------------------------------------


@dataclass
class _Pouch:
    """What the converter remembers about one pouch."""

    sums: np.ndarray = field(default_factory=lambda: np.zeros((5, 3)))
    counts: np.ndarray = field(default_factory=lambda: np.zeros(5))
    frames: int = 0
    frame: FrameTransform | None = None
    rot: np.ndarray | None = None
    origin: np.ndarray | None = None
    rest_corners: list[tuple[float, float, float]] | None = None
    moved_since_ns: int | None = None
    tf_at_ns: int = -(1 << 62)
    centre: tuple[float, float, float] | None = None
    centre_ns: int = 0
    shown_ns: dict[str, int] = field(default_factory=dict)
    """Capture time of the last scene written, per source (measured, truth, estimate)."""


Want = Callable[[str], bool]
Markers = Sequence[Sequence[float] | None]


class Converter:
    """Bus messages (topic, JSON payload) → Foxglove messages, with the state that needs.

    One converter serves a whole run (every file of a rotated recording, or the live
    view), so the pouch frames it has found carry over. ``convert`` never raises for
    bad input: a payload that does not decode is counted in :attr:`rejected` (it is
    still recorded on its JSON channel) and logged at most every 10 s.
    """

    def __init__(
        self,
        *,
        scene_hz: float = 30.0,
        pose_frames: int = 24,
        moved_mm: float = 3.0,
        tf_period_s: float = 1.0,
        max_pouches: int = MAX_RIG_POUCHES,
    ) -> None:
        self.period_ns = int(1e9 / scene_hz) if scene_hz > 0 else 0
        """Least capture time between two scenes of one pouch and source (0: every message)."""
        self.pose_frames = pose_frames
        self.moved_mm = moved_mm
        self.tf_period_ns = int(tf_period_s * 1e9)
        self.max_pouches = max_pouches
        """Pouches remembered; messages of more are not drawn (a flood of ids stays bounded)."""
        self.rejected: Counter[str] = Counter()
        self.logs = LogQueue()
        """The process's own log lines, once installed: ``logging.getLogger(…).addHandler``."""
        self.converted = 0
        """Foxglove messages produced."""
        self._pouches: dict[str, _Pouch] = {}
        self._health: dict[str, Health] = {}
        self._recorders: dict[str, bool] = {}
        self._control: dict[str, str] = {}
        self._logged_at = -1e9
        self._handlers: dict[type, Callable[[str, msgspec.Struct, Want | None], list[Out]]] = {
            MarkerFrame: self._markers,
            RigFrame: self._rig,
            Estimate: self._estimate,
            Truth: self._truth,
            Health: self._on_health,
            RecorderStatus: self._on_recorder,
            HeaterCommand: self._on_heater,
            ControlState: self._on_control,
        }

    def convert(self, topic: str, payload: bytes, want: Want | None = None) -> list[Out]:
        """The Foxglove messages one bus message makes (often none).

        ``want(topic)`` (the live view: is anyone subscribed?) is asked before a scene is
        built; the state (pouch frames) is kept up to date either way.
        """
        kind = message_type(topic)
        handler = self._handlers.get(kind) if kind is not None else None
        if handler is None:
            return []
        try:
            msg = decode(kind, payload)
        except MessageError as exc:
            self._reject("invalid", f"{topic}: {exc}")
            return []
        outs = handler(topic, msg, want)
        self.converted += len(outs)
        return outs

    def state(self) -> list[Out]:
        """What a new file (or client) needs first: every pouch frame known so far."""
        return [Out(TF_TOPIC, TF, p.frame.encode()) for p in self._pouches.values() if p.frame]

    def attach(self, writer: Writer) -> McapScene:
        """The Foxglove channels of one more MCAP file, fed by this converter."""
        return McapScene(writer, self)

    # -- per message kind

    def _markers(self, topic: str, f: MarkerFrame, want: Want | None) -> list[Out]:
        return self._measured(f.pouch, f.t_ns, f.markers, want)

    def _rig(self, topic: str, f: RigFrame, want: Want | None) -> list[Out]:
        outs: list[Out] = []
        for p in f.pouches:
            outs += self._measured(p.pouch, f.t_ns, p.markers, want)
        return outs

    def _pouch(self, pouch: str) -> _Pouch | None:
        p = self._pouches.get(pouch)
        if p is None:
            if len(self._pouches) >= self.max_pouches:
                self._reject("too_many_pouches", f"{pouch}: over {self.max_pouches} pouches")
                return None
            p = self._pouches[pouch] = _Pouch()
        return p

    def _measured(self, pouch: str, t_ns: int, markers: Markers, want: Want | None) -> list[Out]:
        p = self._pouch(pouch)
        if p is None:
            return []
        c = markers[CENTRE]
        if c is not None:
            p.centre, p.centre_ns = c, t_ns
        due = self._due(p, "measured", t_ns)
        outs = self._calibrate(pouch, p, t_ns, markers, due)
        topic = scene_topic(pouch)
        if due and (want is None or want(topic)):
            outs.append(Out(topic, SCENE, markers_scene(pouch, t_ns, markers).encode()))
        return outs

    def _estimate(self, topic: str, e: Estimate, want: Want | None) -> list[Out]:
        p = self._pouch(e.pouch)
        out = scene_topic(e.pouch)
        if p is None or not e.predictions or not self._due(p, "estimate", e.t_ns):
            return []
        if want is not None and not want(out):
            return []
        centre = (
            p.centre if p.centre is not None and abs(p.centre_ns - e.t_ns) <= 100_000_000 else None
        )
        return [Out(out, SCENE, estimate_scene(e, centre).encode())]

    def _truth(self, topic: str, t: Truth, want: Want | None) -> list[Out]:
        p = self._pouch(t.pouch)
        out = scene_topic(t.pouch)
        if p is None or not self._due(p, "truth", t.t_ns) or (want is not None and not want(out)):
            return []
        return [Out(out, SCENE, truth_scene(t).encode())]

    def _due(self, p: _Pouch, source: str, t_ns: int) -> bool:
        """At most one scene per period and source; a clock that went back starts afresh."""
        last = p.shown_ns.get(source)
        # 90 % of the period: capture jitter must not make a 120 Hz stream skip a beat at 30 Hz.
        if last is not None and 0 <= t_ns - last < self.period_ns * 9 // 10:
            return False
        p.shown_ns[source] = t_ns
        return True

    def _calibrate(
        self, pouch: str, p: _Pouch, t_ns: int, markers: Markers, due: bool
    ) -> list[Out]:
        """Average the first frames into the pouch frame; publish it, then once a period.

        Whether the pouch moved is checked on the frames whose scene is ``due`` only: a
        move lasts, and the check is the dearest part of a frame that shows nothing.
        """
        if p.frame is None:
            for i, m in enumerate(markers):
                if m is not None:
                    p.sums[i] += m
                    p.counts[i] += 1
            p.frames += 1
            if p.frames < self.pose_frames or not np.all(p.counts[list(CORNERS)] > 0):
                return []
            counts = np.where(p.counts > 0, p.counts, 1.0)[:, None]
            mean = p.sums / counts
            try:
                rot, origin = local_frame(mean)
            except ValueError as exc:
                self._reject("degenerate", f"{pouch}: {exc}")
                p.sums[:], p.counts[:], p.frames = 0.0, 0.0, 0
                return []
            p.rot, p.origin = rot, origin
            p.rest_corners = [tuple(mean[c].tolist()) for c in CORNERS]
            p.frame = pouch_transform(pouch, t_ns, rot, origin)
            p.tf_at_ns = t_ns
            return [Out(TF_TOPIC, TF, p.frame.encode())]
        if due and self._moved(p, t_ns, markers):
            log.info("%s: the corners moved: finding its frame again", pouch)
            p.frame, p.frames, p.moved_since_ns = None, 0, None
            p.sums[:], p.counts[:] = 0.0, 0.0
            return []
        if t_ns - p.tf_at_ns >= self.tf_period_ns:
            p.tf_at_ns = t_ns
            p.frame = pouch_transform(pouch, t_ns, p.rot, p.origin)
            return [Out(TF_TOPIC, TF, p.frame.encode())]
        return []

    def _moved(self, p: _Pouch, t_ns: int, markers: Markers) -> bool:
        """Corners away from their calibrated places for a second (not a label swap, a move)."""
        if p.rest_corners is None or any(markers[c] is None for c in CORNERS):
            return False
        far = max(
            abs(a - b)
            for c, rest in zip(CORNERS, p.rest_corners, strict=True)
            for a, b in zip(markers[c], rest, strict=True)
        )
        if far <= self.moved_mm:
            p.moved_since_ns = None
            return False
        if p.moved_since_ns is None or t_ns < p.moved_since_ns:
            p.moved_since_ns = t_ns
        return t_ns - p.moved_since_ns >= 1_000_000_000

    # -- log lines from the bus

    def _line(self, t_ns: int, level: LogLevel, name: str, text: str) -> Out:
        return Out(LOG_TOPIC, LOG, log_line(t_ns, level, name, text).encode())

    def _on_health(self, topic: str, h: Health, want: Want | None) -> list[Out]:
        prev = self._health.get(h.name)
        self._health[h.name] = h
        if prev is None or h.uptime_s < prev.uptime_s:
            text = f"estimator {h.name} up: model {h.model_id}, {h.pouches} pouches"
            return [self._line(h.t_ns, LogLevel.Info, topic, text)]
        lines = []
        if h.model_id != prev.model_id:
            lines.append((LogLevel.Info, f"model {prev.model_id} → {h.model_id}"))
        rejected = {k: n - prev.rejected.get(k, 0) for k, n in h.rejected.items()}
        rejected = {k: n for k, n in rejected.items() if n > 0}
        if rejected:
            why = ", ".join(f"{k} {n}" for k, n in sorted(rejected.items()))
            lines.append((LogLevel.Warning, f"{sum(rejected.values())} frames rejected ({why})"))
        for what, n in (("missing", h.missing - prev.missing), ("late", h.late - prev.late)):
            if n > 0:
                lines.append(
                    (
                        LogLevel.Warning,
                        f"{n} {'frames' if what == 'missing' else 'estimates'} {what}",
                    )
                )
        return [self._line(h.t_ns, level, topic, text) for level, text in lines]

    def _on_recorder(self, topic: str, s: RecorderStatus, want: Want | None) -> list[Out]:
        was_ok = self._recorders.get(topic, True)
        self._recorders[topic] = s.ok
        if was_ok and not s.ok:
            return [
                self._line(time.time_ns(), LogLevel.Error, topic, f"recording failed: {s.error}")
            ]
        if s.ok and not was_ok:
            text = f"recording resumed into {s.file} ({s.lost} messages lost so far)"
            return [self._line(time.time_ns(), LogLevel.Info, topic, text)]
        return []

    def _on_heater(self, topic: str, c: HeaterCommand, want: Want | None) -> list[Out]:
        if c.reason not in ("max_on_time", "deadman"):
            return []
        text = f"{c.pouch}: heater off by the {c.reason.replace('_', ' ')} safety"
        return [self._line(c.t_ns, LogLevel.Warning, topic, text)]

    def _on_control(self, topic: str, c: ControlState, want: Want | None) -> list[Out]:
        prev = self._control.get(c.pouch)
        self._control[c.pouch] = c.status
        if prev is None or prev == c.status:
            return []
        level = LogLevel.Info if c.status in ("tracking", "released") else LogLevel.Warning
        note = f": {c.note}" if c.note else ""
        return [self._line(c.t_ns, level, topic, f"{c.pouch}: control {prev} → {c.status}{note}")]

    def _reject(self, reason: str, detail: str) -> None:
        self.rejected[reason] += 1
        now = time.monotonic()
        if now - self._logged_at >= 10.0:
            self._logged_at = now
            log.warning("not shown in 3D (%s so far): %s", dict(self.rejected), detail)


class McapScene:
    """The Foxglove channels of one MCAP file, registered as their topics first appear.

    The recorder calls :meth:`write` after each message it records, with the same log
    time, so the 3D messages sit beside their source. The file starts with the pouch
    frames known so far (:meth:`Converter.state`), so each rotated file stands alone,
    and with the tf and log channels, so a layout finds them even in a quiet file.
    A converter bug must not cost the recording: it is logged and the message skipped;
    OSError (the disk) propagates as for the JSON channels.
    """

    def __init__(self, writer: Writer, converter: Converter) -> None:
        self.converter = converter
        self.messages = 0
        self.errors = 0
        self._w = writer
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._started = False

    def write(self, topic: str, payload: bytes, log_time_ns: int) -> None:
        outs: list[Out] = []
        if not self._started:
            self._started = True
            self._channel(TF_TOPIC, TF)
            self._channel(LOG_TOPIC, LOG)
            outs += self.converter.state()
        try:
            outs += self.converter.convert(topic, payload)
        except Exception:
            self.errors += 1
            if self.errors == 1:
                log.exception(
                    "Foxglove conversion failed on %s (logged once; recording goes on)", topic
                )
        pending = self.converter.logs.pending
        while pending:
            outs.append(pending.popleft())
        for out in outs:
            channel = self._channels.get(out.topic) or self._channel(out.topic, out.schema)
            self._w.add_message(channel, log_time_ns, out.data, log_time_ns)
            self.messages += 1

    def _channel(self, topic: str, schema_name: str) -> int:
        schema = self._schemas.get(schema_name)
        if schema is None:
            s = SCHEMAS[schema_name]
            schema = self._schemas[schema_name] = self._w.register_schema(
                s.name, s.encoding, s.data
            )
        channel = self._channels[topic] = self._w.register_channel(topic, ENCODING, schema)
        return channel
