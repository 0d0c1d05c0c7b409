"""The rig file: which markers of the capture scene are which pouch, in the paper's order.

A TOML file (commented example: ``examples/rig.toml``). Per pouch, one source:

- ``marker_set = "name"``: a Motive marker set; ``markers`` picks its markers,
- ``rigid_body = "name"`` (or ``rigid_body_id = 7``): a rigid body's markers, as Motive
  streams them among the labelled markers (id = body id << 16 | member number),
- ``labeled = [id, id, id, id, id]``: five labelled-marker ids, in the paper's order.

``markers`` lists, for paper markers 0 … 4 (2 the centre; 1, 0, 3, 4 the corners
clockwise seen from above), which marker of the asset each one is: a marker name
from Motive's model, or its 0-based position in the asset's marker list (for a rigid
body, position i is Motive's member i + 1). The default is the asset's own order.

Axes and units are explicit: ``up_axis`` is the Up Axis Motive streams with ("y", its
default, or "z") and ``units`` what it streams in ("m"). Positions are published in mm,
Z up, right-handed: a Y-up stream is turned by +90° about x, (x, y, z) → (x, −z, y),
which keeps the corners' winding, so "clockwise from above" still holds.

Unknown keys are errors: a typo must not silently become a default on a rig.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Literal

import msgspec
import numpy as np

from ..bus.messages import MAX_RIG_POUCHES, N_MARKERS

__all__ = ["NatNetSettings", "PouchSpec", "RigConfig", "RigError", "load_rig", "parse_rig"]

PouchId = Annotated[str, msgspec.Meta(pattern=r"^[A-Za-z0-9_-]+$", min_length=1, max_length=64)]
Port = Annotated[int, msgspec.Meta(ge=0, le=65535)]


class RigError(ValueError):
    """A rig file that cannot be used; the text says where and why."""


class _Section(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    pass


class NatNetSettings(_Section):
    """How to reach Motive (command-line flags win over these)."""

    server: str = "127.0.0.1"
    """Motive's address (its Local Interface)."""
    local: str = "0.0.0.0"
    """This machine's interface towards Motive (joins the multicast group there)."""
    transmission: Literal["multicast", "unicast"] = "multicast"
    """Motive's Transmission Type (Motive's default is multicast)."""
    multicast_group: str = "239.255.42.99"
    command_port: Port = 1510
    data_port: Port = 1511
    bitstream: str | None = None
    """Ask a NatNet 4 server for this bitstream version ("3.1", "4.0", …); unicast only."""


class PouchSpec(_Section):
    id: PouchId
    marker_set: str | None = None
    rigid_body: str | None = None
    rigid_body_id: int | None = None
    labeled: list[int] | None = None
    markers: list[int | str] = msgspec.field(default_factory=lambda: [0, 1, 2, 3, 4])

    def __post_init__(self) -> None:
        sources = [
            k
            for k in ("marker_set", "rigid_body", "rigid_body_id", "labeled")
            if getattr(self, k) is not None
        ]
        if len(sources) != 1:
            raise ValueError(
                f"pouch {self.id!r}: give exactly one of marker_set, rigid_body, rigid_body_id, "
                f"labeled (got {', '.join(sources) or 'none'})"
            )
        if self.labeled is not None:
            _five(self.id, "labeled", self.labeled)
        else:
            _five(self.id, "markers", self.markers)
            bad = [m for m in self.markers if isinstance(m, int) and m < 0]
            if bad:
                raise ValueError(f"pouch {self.id!r}: marker positions start at 0, got {bad[0]}")

    @property
    def source(self) -> str:
        for k in ("marker_set", "rigid_body", "rigid_body_id", "labeled"):
            if getattr(self, k) is not None:
                return k
        raise AssertionError("validated in __post_init__")


def _five(pouch: str, key: str, values: list) -> None:
    if len(values) != N_MARKERS:
        raise ValueError(f"pouch {pouch!r}: {key} needs {N_MARKERS} entries, got {len(values)}")
    if len(set(values)) != N_MARKERS:
        raise ValueError(f"pouch {pouch!r}: {key} names the same marker twice")


class RigConfig(_Section, kw_only=True):
    rig: PouchId = "rig"
    """The rig's name: its frames are published on ``lpm/rig/<rig>/markers``."""
    publish: Literal["rig", "pouches", "both"] = "rig"
    """Rig frames (one message per tick, what the estimator batches), per-pouch MarkerFrames
    on ``lpm/<pouch>/markers`` (for consumers that read one pouch), or both (an estimator
    then sees every pouch-frame twice and counts the second as a duplicate)."""
    up_axis: Literal["y", "z"] = "y"
    """Motive's streaming Up Axis. "y" (Motive's default) is turned to Z up."""
    units: Literal["m", "mm"] = "m"
    """What the stream carries: Motive streams metres."""
    occluded: Literal["null", "solved"] = "null"
    """A labelled marker Motive flags as occluded (not seen, position solved from its asset):
    published as null, or with Motive's solved position. A pouch deforms, so a rigid body's
    solve is not where its marker is: null is the default."""
    max_spread_mm: Annotated[float, msgspec.Meta(ge=0.0)] = 40.0
    """A marker farther than this from most of its pouch's other markers is mislabelled:
    published as null and counted. A 20 mm pouch spans 28 mm corner to corner; 0 disables."""
    max_latency_ms: Annotated[float, msgspec.Meta(gt=0.0)] = 500.0
    """A server-reported latency above this (e.g. a take played back) is not trusted: the
    receive time stands in for the capture time."""
    natnet: NatNetSettings = msgspec.field(default_factory=NatNetSettings)
    pouch: Annotated[list[PouchSpec], msgspec.Meta(min_length=1, max_length=MAX_RIG_POUCHES)]

    def __post_init__(self) -> None:
        seen: set[str] = set()
        for p in self.pouch:
            if p.id in seen:
                raise ValueError(f"pouch {p.id!r} is listed twice")
            seen.add(p.id)
        ids = [i for p in self.pouch if p.labeled for i in p.labeled]
        if len(ids) != len(set(ids)):
            raise ValueError("a labelled marker id is given to two pouches")

    def transform(self) -> np.ndarray:
        """The 3×3 matrix from stream coordinates to the project's (mm, Z up)."""
        scale = 1000.0 if self.units == "m" else 1.0
        axes = np.eye(3) if self.up_axis == "z" else np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]])
        return (scale * axes).astype(np.float64)


def parse_rig(text: str, source: str = "<rig>") -> RigConfig:
    """A rig file's text → :class:`RigConfig`; raises :class:`RigError`."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RigError(f"{source}: not valid TOML: {exc}") from None
    try:
        return msgspec.convert(data, RigConfig)
    except msgspec.ValidationError as exc:
        raise RigError(f"{source}: {exc}") from None


def load_rig(path: str | Path) -> RigConfig:
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise RigError(f"{path}: cannot read: {exc.strerror}") from None
    return parse_rig(text, str(path))
