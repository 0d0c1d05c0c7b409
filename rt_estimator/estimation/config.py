"""The estimator's configuration: a TOML file decoded into typed Structs.

Everything has a safe default, so a daemon runs with no file at all; command-line
flags win over the file. An example with every key is in
``examples/estimator.toml``. Unknown keys are errors: a typo should not silently
fall back to a default on a rig. So are values out of range: each field carries its
range (msgspec ``Meta``), and rules between fields are checked after decoding; the
error names the key, the value and what is allowed.
"""

from __future__ import annotations

import copy
import os
import re
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

import msgspec

from ..bus.messages import NAME_PATTERN, PouchId
from ..bus.session import DEFAULT_HUB, MODES, BusOptions, check_endpoint
from ..core.geometry import PouchGeometry
from .calibration import RigCalibration, default_calibration_path
from .intake import IntakeOptions

__all__ = [
    "AdaptConfig",
    "BusConfig",
    "ConfigError",
    "EstimatorConfig",
    "RecordingConfig",
    "check_config",
    "load_config",
]


class ConfigError(ValueError):
    """A configuration file that cannot be used; the text says which key and why."""


Positive = Annotated[float, msgspec.Meta(gt=0)]
Endpoint = Annotated[str, msgspec.Meta(min_length=1, max_length=1024)]


class _Section(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    pass


class BusConfig(_Section):
    name: Annotated[str, msgspec.Meta(pattern=r"^[A-Za-z0-9_.-]{1,64}$")] | None = None
    """The bus's name, its Zenoh namespace (None: ``$RT_ESTIMATOR_BUS``, else the login name)."""
    mode: Literal["peer", "client", "router"] = "peer"
    connect: list[Endpoint] = msgspec.field(default_factory=lambda: [DEFAULT_HUB])
    listen: list[Endpoint] = []
    zenoh_config: str | None = None
    """Path of a Zenoh JSON5 config (routers, TLS, access control), used as is."""
    lowlatency: bool = False

    def options(self) -> BusOptions:
        return BusOptions(
            mode=self.mode,
            connect=tuple(self.connect),
            listen=tuple(self.listen),
            config_file=self.zenoh_config,
            lowlatency=self.lowlatency,
            explicit=frozenset({"name"} if self.name else ()),
            **({"name": self.name} if self.name else {}),
        )


class RecordingConfig(_Section):
    dir: str | None = None
    """Record every topic on ``key`` into this directory; None turns recording off."""
    key: str = "lpm/**"
    prefix: Annotated[str, msgspec.Meta(pattern=r"^[A-Za-z0-9_.-]+$", max_length=128)] = "estimator"
    max_mb: Positive = 512.0
    max_minutes: Positive = 30.0
    keep_gb: Positive | None = None
    """Retention: delete the oldest closed files to stay under this many GiB (None: no limit)."""
    keep_days: Positive | None = None
    """Retention: delete closed files older than this many days (None: no limit)."""
    foxglove: bool = True
    """Add the Foxglove 3D channels (scenes, pouch frames, log lines) to every file."""


class AdaptConfig(_Section):
    """Learning while serving (``run --adapt``, docs/adapt.md): the readout follows the rig."""

    enabled: bool = False
    space: Literal["auto", "full", "modes"] = "auto"
    """What is re-fitted: "full", the whole readout from the reservoir's states (then reduced
    to the served rank); "modes", only the map from a reduced-rank readout's r modes to the
    outputs (r + 1 features: tiny, but it cannot leave the served modes); "auto": modes for
    a reduced-rank readout, else full (bench/results/adapt.md)."""
    every: Annotated[int, msgspec.Meta(ge=0, le=1200)] = 0
    """Frames between two rows a pouch adds (0: 16): 120 Hz frames a few ms apart are nearly
    the same row, and a row reads the pouch's whole state (a full one also costs O(N²))."""
    forget_s: Annotated[float, msgspec.Meta(ge=10, le=1e7)] = 3600.0
    """Time constant of the forgetting: a row this old weighs 1/e of a new one."""
    window_s: Annotated[float, msgspec.Meta(ge=10, le=1e7)] = 900.0
    """Time constant of the held-back window a new readout is judged on."""
    solve_s: Annotated[float, msgspec.Meta(ge=1, le=1e6)] = 60.0
    """Seconds of frames between two solves (in the background, off the frame path)."""
    block_s: Annotated[float, msgspec.Meta(ge=0.5, le=3600)] = 10.0
    """Frames are dealt out in blocks this long, per pouch, in turn: 4 to train, 1 to
    choose β on, 1 held back to judge on (a frame never serves two of them)."""
    min_held_s: Annotated[float, msgspec.Meta(ge=1, le=1e6)] = 60.0
    """Held-back frames (seconds' worth, all pouches) needed before a first judgement."""
    min_gain: Annotated[float, msgspec.Meta(ge=0, lt=1)] = 0.01
    """A new readout must beat the serving one by this much (relative RMSE of the centre
    height coordinate over the horizons) on the held-back window."""
    dir: str | None = None
    """Where every adopted readout is kept as a model file (None: ``adapted/`` beside the
    model); a restart serves the latest one adapted from the same model."""


Orientation = Literal["auto", "+1", "-1"]


AUTO_THREADS_MAX = 4
"""Where "auto" stops: a parallel region waits for its slowest thread, and a tick of 1000
pouches is 1 ms of kernel on one core."""


def kernel_threads(setting: int | str, cores: int | None = None) -> int:
    """The kernel's threads for ``threads = setting``: "auto" is the cores this process may
    run on less two, 1 to :data:`AUTO_THREADS_MAX`. The two are for the bus (Zenoh's
    receive and transmit threads) and the estimating thread's own work between kernel
    calls: on a 2-core machine, 2 threads lost to 1 at 200 and 400 pouches (BENCHMARKS.md,
    capacity), and larger machines have not been measured."""
    if setting != "auto":
        return int(setting)
    if cores is None:
        affinity = getattr(os, "sched_getaffinity", None)
        cores = len(affinity(0)) if affinity else os.cpu_count() or 1
    return max(1, min(cores - 2, AUTO_THREADS_MAX))


class EstimatorConfig(_Section):
    name: PouchId = "estimator"
    key: str = "lpm/*/markers"
    """Per-pouch marker frames to serve; shard with narrower keys (``lpm/L-$*/markers``)."""
    rig_key: str = "lpm/rig/*/markers"
    """Rig frames to serve (one message per capture tick for a whole rig); "" for none."""
    small_rig_pouches: Annotated[int, msgspec.Meta(ge=0, le=1 << 20)] = 32
    """Rigs up to this size also get a per-pouch Estimate per pouch and frame, and predicted
    markers in their RigEstimate; larger rigs get one RigEstimate per tick with heights and
    volumes (1000 pouches at 120 Hz would otherwise cost 120,000 puts a second)."""
    estimate_pouches: list[PouchId] = []
    """Pouches of large rigs that get per-pouch Estimates anyway (a controller's, say)."""
    model: str | None = None
    reload_dirs: list[str] = []
    """Directories a reload asked for on the bus may load from, by file name or model id
    (empty: the served model's directory). SIGHUP reloads ``model`` itself."""
    pouches: list[PouchId] = []
    """Serve only these pouches (empty: any valid id, up to ``max_pouches``)."""
    max_pouches: Annotated[int, msgspec.Meta(ge=1, le=1 << 20)] = 1024
    gap_frames: Annotated[int, msgspec.Meta(ge=0, le=1 << 20)] = 12
    """More missing frames than this in a row restart a pouch's state with a washout."""
    pose_frames: Annotated[int, msgspec.Meta(ge=1, le=1 << 16)] = 24
    """Frames averaged to calibrate a pouch (local frame, rest pose) when it first appears."""
    moved_mm: Positive = 3.0
    """After a restart, corners this far from their calibrated places mean: calibrate again."""
    fill_frames: Annotated[int, msgspec.Meta(ge=0, le=1 << 20)] = 60
    """An occluded marker is filled from its last good value for at most this many frames."""
    future_s: Positive = 1.0
    """Frames stamped more than this ahead of this machine's clock are refused (``future``)."""
    stale_s: Positive = 10.0
    """Frames stamped more than this behind this machine's clock are refused (``stale``)."""
    latency_budget_ms: Positive = 5.0
    """Estimates later than this after capture are counted as late."""
    health_period_s: Annotated[float, msgspec.Meta(ge=0.05, le=3600)] = 1.0
    queue: Annotated[int, msgspec.Meta(ge=1, le=1 << 20)] = 4096
    """Frames buffered between Zenoh and the estimating thread."""
    threads: Annotated[int, msgspec.Meta(ge=1, le=256)] | Literal["auto"] = "auto"
    """Numba threads stepping a batch of 32 pouches or more (a large rig's tick); the same
    numbers whatever the count. "auto": :func:`kernel_threads`."""
    metrics: str | None = None
    """Serve Prometheus metrics on this IP:PORT (e.g. ``127.0.0.1:9464``); None: off."""
    geometry: PouchGeometry = PouchGeometry()
    geometry_by_pouch: dict[PouchId, PouchGeometry] = {}
    rest_height_mm: dict[PouchId, Annotated[float, msgspec.Meta(ge=-1000, le=1000)]] = {}
    """Per-pouch rest height of the centre marker; default: the model's."""
    orientation: Orientation = "auto"
    """The height sign: learnt from each pouch's first inflation ("auto"), or fixed: "+1" the
    paper's corner winding (clockwise seen from the inflated side), "-1" its mirror image."""
    orientation_by_pouch: dict[PouchId, Orientation] = {}
    calibration: str | None = None
    """The rig's calibration file (each pouch's height sign, rest pose and heater; written by
    ``rt-estimator commission`` and kept up to date as pouches are learnt), read at start so
    a restarted estimator serves the right signs from its first frame. None: the default
    place for this estimator's name (``$XDG_STATE_HOME/rt-estimator/calibration/<name>.json``);
    "none": neither read nor write one."""
    bus: BusConfig = msgspec.field(default_factory=BusConfig)
    recording: RecordingConfig = msgspec.field(default_factory=RecordingConfig)
    adapt: AdaptConfig = msgspec.field(default_factory=AdaptConfig)

    def geometry_of(self, pouch: str) -> PouchGeometry:
        return self.geometry_by_pouch.get(pouch, self.geometry)

    def calibration_path(self) -> Path | None:
        """Where this estimator's calibration file is (None: it keeps none)."""
        if self.calibration == "none":
            return None
        return Path(self.calibration) if self.calibration else default_calibration_path(self.name)

    def intake_options(
        self, fps: float, calibration: RigCalibration | None = None
    ) -> IntakeOptions:
        """How frames are judged and pouches calibrated, live and offline alike
        (``calibration``: what a calibration file knows of the pouches)."""
        known = calibration.pouches if calibration is not None else {}
        return IntakeOptions(
            calibration=dict(known),
            heater_of={p: c.heater for p, c in known.items() if c.heater and c.heater != p},
            gap_frames=self.gap_frames,
            fps=fps,
            max_pouches=self.max_pouches,
            allow=frozenset(self.pouches),
            pose_frames=self.pose_frames,
            moved_mm=self.moved_mm,
            rest_height_mm=dict(self.rest_height_mm),
            fill_frames=self.fill_frames,
            future_s=self.future_s,
            stale_s=self.stale_s,
            orientation=self.orientation,
            orientation_by_pouch=dict(self.orientation_by_pouch),
        )


def load_config(path: str | Path | None) -> EstimatorConfig:
    """Read a TOML config (None: all defaults). Raises :class:`ConfigError`."""
    if path is None:
        return EstimatorConfig()
    try:
        data = tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    return _checked(data, str(path))


def check_config(config: EstimatorConfig, source: str = "config") -> EstimatorConfig:
    """``config`` again, every range and rule checked (after flags replaced some values)."""
    return _checked(msgspec.to_builtins(config), source)


def _checked(data: Any, source: str) -> EstimatorConfig:
    try:
        config = msgspec.convert(data, EstimatorConfig)
    except msgspec.ValidationError as exc:
        raise ConfigError(f"{source}: {_explain(str(exc), data)}") from None
    for problem in _rules(config):
        raise ConfigError(f"{source}: {problem}")
    return config


def _rules(c: EstimatorConfig) -> list[str]:
    """What no single field's range can say."""
    problems = []
    if not (c.key or c.rig_key):
        problems.append("`key` and `rig_key` are both empty: there is nothing to serve")
    if len(c.pouches) > c.max_pouches:
        problems.append(f"`pouches` lists {len(c.pouches)} ids but `max_pouches` = "
                        f"{c.max_pouches}: raise max_pouches or list fewer")  # fmt: skip
    if dup := sorted({p for p in c.pouches if c.pouches.count(p) > 1}):
        problems.append(f"`pouches` lists {', '.join(dup)} more than once")
    for table in ("geometry_by_pouch", "rest_height_mm"):
        stray = sorted(set(getattr(c, table)) - set(c.pouches)) if c.pouches else []
        if stray:
            problems.append(f"`{table}` names {', '.join(stray)}, not in `pouches`")
    for what in ("connect", "listen"):
        for i, endpoint in enumerate(getattr(c.bus, what)):
            try:
                check_endpoint(endpoint, listen=what == "listen")
            except ValueError as exc:
                problems.append(f"`bus.{what}[{i}]`: {exc}")
    if c.bus.zenoh_config and not Path(c.bus.zenoh_config).is_file():
        problems.append(f"`bus.zenoh_config` = {c.bus.zenoh_config!r}: no such file")
    for what, value in (
        ("model", c.model),
        ("metrics", c.metrics),
        ("recording.dir", c.recording.dir),
        ("adapt.dir", c.adapt.dir),
        ("calibration", c.calibration),
    ):
        if value is not None and not value.strip():
            problems.append(f"`{what}` is empty: leave it out instead")
    return problems


def _explain(message: str, data: Any) -> str:
    """msgspec's ``Expected `int` >= 1 - at `$.queue``` as ``queue = -1: expected `int` >= 1``.

    msgspec writes a table's entry as ``[...]``; the entry is found by trying each alone.
    """
    what, sep, where = message.rpartition(" - at `")
    if not sep:
        return message
    what = what[0].lower() + what[1:]
    path = where.rstrip("`")
    key_error = path.startswith("key` in `")  # a table's key, not its value
    parts = re.findall(r"[^.\[\]]+|\[\d+\]|\[\.\.\.\]", path.split("`")[-1].removeprefix("$"))
    value, shown, found = data, [], True
    for part in parts:
        if part == "[...]" and isinstance(value, dict):
            part = _culprit(data, shown, value) or part
        shown.append(part)
        try:
            value = value[int(part[1:-1])] if part[0] == "[" else value[part]
        except (KeyError, IndexError, TypeError, ValueError):
            found = False
    dotted = ".".join(shown).replace(".[", "[")
    if key_error:
        bad = [k for k in value if not re.match(NAME_PATTERN, k)] if found else []
        return f"`{dotted}`: key {', '.join(map(repr, bad)) or ''} {what}".replace("  ", " ")
    shown_value = f" = {value!r}" if found and not isinstance(value, dict | list) else ""
    if dotted == "bus.mode":
        what = f"expected one of {', '.join(MODES)}"
    return f"`{dotted}`{shown_value}: {what}"


def _culprit(data: Any, parts: list[str], table: dict) -> str | None:
    """The entry of ``table`` (at ``parts`` in ``data``) that fails alone."""
    for key in table:
        trial = copy.deepcopy(data)
        node = trial
        for part in parts:
            node = node[int(part[1:-1])] if part[0] == "[" else node[part]
        node.clear()
        node[key] = table[key]
        try:
            msgspec.convert(trial, EstimatorConfig)
        except msgspec.ValidationError:
            return key
    return None
