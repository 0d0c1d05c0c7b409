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

Unknown keys are errors: a typo must not silently become a default on a rig. What is
valid but surely a mistake is a warning naming the thing (:func:`lint_rig`): a key that
does not apply (``markers`` with ``labeled``, ``multicast_group`` with unicast), or two
pouches given the same marker of one asset. (Labelled ids that never appear in the
stream are the bridge's to say: only the stream knows.)
"""

from __future__ import annotations

import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Literal

import msgspec
import numpy as np

from ..bus.messages import MAX_RIG_POUCHES, N_MARKERS

__all__ = [
    "NatNetSettings",
    "PouchSpec",
    "RigConfig",
    "RigError",
    "lint_rig",
    "load_rig",
    "parse_rig",
]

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
    twice = [v for i, v in enumerate(values) if v in values[:i]]
    if twice:
        raise ValueError(f"pouch {pouch!r}: {key} names {twice[0]!r} twice")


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
        owner: dict[int, str] = {}
        for p in self.pouch:
            for i in p.labeled or ():
                if i in owner:
                    raise ValueError(
                        f"labelled marker id {i} is given to two pouches, {owner[i]!r} and {p.id!r}"
                    )
                owner[i] = p.id

    def transform(self) -> np.ndarray:
        """The 3×3 matrix from stream coordinates to the project's (mm, Z up)."""
        scale = 1000.0 if self.units == "m" else 1.0
        axes = np.eye(3) if self.up_axis == "z" else np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]])
        return (scale * axes).astype(np.float64)


def parse_rig(
    text: str, source: str = "<rig>", warn: Callable[[str], object] | None = None
) -> RigConfig:
    """A rig file's text → :class:`RigConfig`; raises :class:`RigError`. ``warn`` is called
    with each of :func:`lint_rig`'s warnings, prefixed with ``source``."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RigError(f"{source}: not valid TOML: {exc}") from None
    try:
        rig = msgspec.convert(data, RigConfig)
    except msgspec.ValidationError as exc:
        raise RigError(f"{source}: {exc}") from None
    for text in lint_rig(data) if warn is not None else ():
        warn(f"{source}: {text}")
    return rig


def load_rig(path: str | Path, warn: Callable[[str], object] | None = None) -> RigConfig:
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise RigError(f"{path}: cannot read: {exc.strerror}") from None
    return parse_rig(text, str(path), warn)


def lint_rig(data: dict) -> list[str]:
    """What a valid rig file (as TOML data) says that is surely a mistake, one text each."""
    out = []
    natnet = data.get("natnet", {})
    unicast = natnet.get("transmission") == "unicast"
    if unicast and "multicast_group" in natnet:
        out.append("[natnet] multicast_group does not apply with transmission = \"unicast\": "
                   "ignored")  # fmt: skip
    if not unicast and "bitstream" in natnet:
        out.append("[natnet] bitstream is asked of Motive by unicast clients only: ignored with "
                   "multicast (Motive streams the bitstream set in its own settings)")  # fmt: skip
    assets: dict[tuple[str, object], list[tuple[str, list]]] = {}
    for p in data.get("pouch", []):
        if "labeled" in p and "markers" in p:
            out.append(f"pouch {p['id']!r}: `markers` does not apply with `labeled` (its five ids "
                       "are already in the paper's order): ignored")  # fmt: skip
        kind = next((k for k in ("marker_set", "rigid_body", "rigid_body_id") if k in p), None)
        if kind is not None:
            refs = p.get("markers", list(range(N_MARKERS)))
            assets.setdefault((kind, p[kind]), []).append((p["id"], refs))
    for (kind, asset), takers in assets.items():
        for i, (a, refs_a) in enumerate(takers):
            for b, refs_b in takers[:i]:
                shared = [r for r in refs_a if r in refs_b]
                if shared:
                    what = ", ".join(f"position {r}" if isinstance(r, int) else repr(r)
                                     for r in shared)  # fmt: skip
                    out.append(f"pouches {b!r} and {a!r} both take {what} of "
                               f"{kind.replace('_', ' ')} {asset!r}: two pouches on one asset "
                               "must take different markers")  # fmt: skip
    return out
