"""The estimator's configuration: a TOML file decoded into typed Structs.

Everything has a safe default, so a daemon runs with no file at all; command-line
flags win over the file. An example with every key is in
``examples/estimator.toml``. Unknown keys are errors: a typo should not silently
fall back to a default on a rig.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import msgspec

from ..bus.session import DEFAULT_HUB, BusOptions
from ..core.geometry import PouchGeometry
from .intake import IntakeOptions

__all__ = ["BusConfig", "ConfigError", "EstimatorConfig", "RecordingConfig", "load_config"]


class ConfigError(ValueError):
    """A configuration file that cannot be used; the text says which key and why."""


class _Section(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    pass


class BusConfig(_Section):
    mode: str = "peer"
    connect: list[str] = msgspec.field(default_factory=lambda: [DEFAULT_HUB])
    listen: list[str] = []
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
            explicit=frozenset(),
        )


class RecordingConfig(_Section):
    dir: str | None = None
    """Record every topic on ``key`` into this directory; None turns recording off."""
    key: str = "lpm/**"
    prefix: str = "estimator"
    max_mb: float = 512.0
    max_minutes: float = 30.0
    keep_gb: float | None = None
    """Retention: delete the oldest closed files to stay under this many GiB (None: no limit)."""
    keep_days: float | None = None
    """Retention: delete closed files older than this many days (None: no limit)."""
    foxglove: bool = True
    """Add the Foxglove 3D channels (scenes, pouch frames, log lines) to every file."""


class EstimatorConfig(_Section):
    name: str = "estimator"
    key: str = "lpm/*/markers"
    """Per-pouch marker frames to serve; shard with narrower keys (``lpm/L-$*/markers``)."""
    rig_key: str = "lpm/rig/*/markers"
    """Rig frames to serve (one message per capture tick for a whole rig); "" for none."""
    small_rig_pouches: int = 32
    """Rigs up to this size also get a per-pouch Estimate per pouch and frame, and predicted
    markers in their RigEstimate; larger rigs get one RigEstimate per tick with heights and
    volumes (1000 pouches at 120 Hz would otherwise cost 120,000 puts a second)."""
    estimate_pouches: list[str] = []
    """Pouches of large rigs that get per-pouch Estimates anyway (a controller's, say)."""
    model: str | None = None
    pouches: list[str] = []
    """Serve only these pouches (empty: any valid id, up to ``max_pouches``)."""
    max_pouches: int = 1024
    gap_frames: int = 12
    """More missing frames than this in a row restart a pouch's state with a washout."""
    pose_frames: int = 24
    """Frames averaged to calibrate a pouch (local frame, rest pose) when it first appears."""
    moved_mm: float = 3.0
    """After a restart, corners this far from their calibrated places mean: calibrate again."""
    fill_frames: int = 60
    """An occluded marker is filled from its last good value for at most this many frames."""
    future_s: float = 1.0
    """Frames stamped more than this ahead of this machine's clock are refused (``future``)."""
    stale_s: float = 10.0
    """Frames stamped more than this behind this machine's clock are refused (``stale``)."""
    latency_budget_ms: float = 5.0
    """Estimates later than this after capture are counted as late."""
    health_period_s: float = 1.0
    queue: int = 4096
    """Frames buffered between Zenoh and the estimating thread."""
    metrics: str | None = None
    """Serve Prometheus metrics on this IP:PORT (e.g. ``127.0.0.1:9464``); None: off."""
    geometry: PouchGeometry = PouchGeometry()
    geometry_by_pouch: dict[str, PouchGeometry] = {}
    rest_height_mm: dict[str, float] = {}
    """Per-pouch rest height of the centre marker; default: the model's."""
    bus: BusConfig = msgspec.field(default_factory=BusConfig)
    recording: RecordingConfig = msgspec.field(default_factory=RecordingConfig)

    def geometry_of(self, pouch: str) -> PouchGeometry:
        return self.geometry_by_pouch.get(pouch, self.geometry)

    def intake_options(self, fps: float) -> IntakeOptions:
        """How frames are judged and pouches calibrated, live and offline alike."""
        return IntakeOptions(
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
    try:
        return msgspec.convert(data, EstimatorConfig)
    except msgspec.ValidationError as exc:
        raise ConfigError(f"{path}: {exc}") from None
