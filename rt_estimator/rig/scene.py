"""What every capture system delivers, in one shape: a scene model and scene frames.

A capture system (OptiTrack Motive over NatNet, Qualisys QTM, Vicon) streams one frame
per capture tick with every marker of the scene, and describes the scene's assets
(marker sets, rigid bodies) in a model. A :class:`CaptureSource` turns its protocol
into these types; the generic bridge (:mod:`.bridge`) maps them to pouches by a rig
file and publishes. A new capture system is one module that implements the protocol.

Positions stay in the source's own units and axes here (Motive: metres, Y up): the
rig file says how to convert, so the conversion is explicit and in one place.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

__all__ = [
    "OCCLUDED",
    "UNLABELED",
    "CaptureSource",
    "RigidBodyModel",
    "SceneFrame",
    "SceneModel",
    "SetLayout",
]

OCCLUDED = 0x01
"""Flag of an identified marker the source did not see this tick (its position is solved)."""
UNLABELED = 0x10
"""Flag of a marker the source could not attribute to any asset (a point-cloud id)."""


@dataclass(frozen=True)
class RigidBodyModel:
    """A rigid body as the model describes it: its streaming id and its markers in order."""

    id: int
    marker_names: tuple[str, ...] = ()
    """Names of its markers in the source's order (empty when the source gives none)."""
    n_markers: int = 0


@dataclass(frozen=True)
class SceneModel:
    """The scene's assets: what names and ids in a frame refer to."""

    marker_sets: dict[str, tuple[str, ...]] = field(default_factory=dict)
    """Marker set name → its marker names, in the order the frames carry them."""
    rigid_bodies: dict[str, RigidBodyModel] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class SetLayout:
    """Which marker sets a frame carries and where their markers are in ``SceneFrame.points``.

    A source hands out the *same* object for as long as the layout does not change, so
    a consumer can cache whatever it derives from it with an identity check.
    """

    names: tuple[str, ...]
    counts: tuple[int, ...]
    starts: tuple[int, ...]
    """Row in ``points`` of each set's first marker."""


@dataclass(slots=True)
class SceneFrame:
    """One capture tick of the whole scene.

    ``points`` holds every marker of every marker set (rows as ``layout`` says), NaN
    where the source reports no position. Identified markers (labelled markers, the
    markers of rigid bodies) come as ``ids`` with their positions and flags
    (:data:`OCCLUDED`, :data:`UNLABELED`).
    """

    number: int
    """The source's frame number (consecutive ticks differ by one)."""
    t_ns: int
    """Capture time (mid-exposure where the source says when that was), wall clock, ns."""
    rx_ns: int
    """When the packet arrived (kernel receive time where available), wall clock, ns."""
    stamp: str
    """How ``t_ns`` was found: ``mid_exposure`` or ``receive`` (see the source's docs)."""
    layout: SetLayout
    points: np.ndarray
    """(M, 3) float32, source units and axes."""
    ids: np.ndarray
    """(K,) int64 identities of identified markers."""
    id_points: np.ndarray
    """(K, 3) float32."""
    id_flags: np.ndarray
    """(K,) int64."""
    models_changed: bool = False
    """The source says its model changed: the bridge should expect a new :class:`SceneModel`."""
    latency_ns: int | None = None
    """The source's own measure of mid-exposure → transmit, when it has one."""
    epoch: int = 0
    """Which connection to the server this frame came on; a new one may number frames anew."""


class CaptureSource(Protocol):
    """A capture system's stream as scene frames.

    ``poll`` does the protocol's housekeeping (connecting, keep-alives, asking for
    the model) and returns the next frame or None after ``timeout_s``; it never
    raises for bad input from the network: it counts it in ``dropped`` by reason.
    """

    kind: str
    dropped: Counter[str]
    """Packets (or frames) not turned into scene frames, by reason."""
    last_error: str | None
    model: SceneModel | None
    model_version: int
    """Incremented whenever ``model`` changes."""

    def open(self) -> None: ...

    def close(self) -> None: ...

    def poll(self, timeout_s: float) -> SceneFrame | None: ...

    def request_model(self) -> None:
        """Ask the source for its model again (the bridge saw something it does not know)."""
        ...

    def info(self) -> dict[str, Any]:
        """What the status should say about the source (server, version, connection)."""
        ...

    @property
    def connected(self) -> bool: ...
