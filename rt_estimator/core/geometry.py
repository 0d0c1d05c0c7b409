"""Centre height and inflated volume of a pouch from its five markers (paper Eq. 6–8).

The height is the signed distance of the centre marker from the least-squares plane
of the four corners, minus its rest value; the volume is twice a rounded-square
frustum, ΔV = (2h/3)(b² + bt + t² + 6rb + 6rt + 3πr²). Models work in each pouch's own
local frame (:func:`pouch_frame`), so they do not depend on where it sits. One Numba
implementation serves single frames and whole arrays alike.
"""

from __future__ import annotations

import math
from typing import Annotated, NamedTuple

import msgspec
import numba as nb
import numpy as np

from ..bus.messages import CENTRE, CORNERS

__all__ = [
    "PAPER_POUCH",
    "Calibration",
    "PouchGeometry",
    "calibrate",
    "height",
    "heights",
    "pouch_frame",
    "to_global",
    "to_local",
    "volume",
    "volume_per_mm",
]

_C0, _C1, _C2, _C3 = CORNERS  # 1, 0, 3, 4


class PouchGeometry(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """Frustum dimensions of one pouch, in mm (paper Eq. 7; defaults give Eq. 8)."""

    b_mm: Annotated[float, msgspec.Meta(gt=0, le=1000)] = 20.0
    t_mm: Annotated[float, msgspec.Meta(gt=0, le=1000)] = 15.0
    r_mm: Annotated[float, msgspec.Meta(ge=0, le=1000)] = 2.0


PAPER_POUCH = PouchGeometry()


def volume_per_mm(g: PouchGeometry = PAPER_POUCH) -> float:
    """dV/dh in µL per mm of centre height (Eq. 7 is linear in h)."""
    b, t, r = g.b_mm, g.t_mm, g.r_mm
    return (2.0 / 3.0) * (b * b + b * t + t * t + 6 * r * b + 6 * r * t + 3 * math.pi * r * r)


def volume(h: np.ndarray | float, g: PouchGeometry = PAPER_POUCH) -> np.ndarray | float:
    """Inflated volume in µL for centre height(s) ``h`` in mm."""
    return volume_per_mm(g) * h


@nb.njit(cache=True)
def _corner_plane(markers: np.ndarray) -> tuple[float, float, float, float, float, float]:
    """Centroid and upward unit normal of the corners' least-squares plane (NaN normal if none)."""
    cx = cy = cz = 0.0
    for k in (_C0, _C1, _C2, _C3):
        cx += markers[k, 0]
        cy += markers[k, 1]
        cz += markers[k, 2]
    cx *= 0.25
    cy *= 0.25
    cz *= 0.25
    a00 = a01 = a02 = a11 = a12 = a22 = 0.0
    for k in (_C0, _C1, _C2, _C3):
        dx = markers[k, 0] - cx
        dy = markers[k, 1] - cy
        dz = markers[k, 2] - cz
        a00 += dx * dx
        a01 += dx * dy
        a02 += dx * dz
        a11 += dy * dy
        a12 += dy * dz
        a22 += dz * dz
    nan = np.nan
    # Smallest eigenvalue of the symmetric 3x3 scatter matrix (trigonometric method).
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    p2 = (a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1
    if not p2 > 0.0:
        return cx, cy, cz, nan, nan, nan
    p = math.sqrt(p2 / 6.0)
    b00, b11, b22 = (a00 - q) / p, (a11 - q) / p, (a22 - q) / p
    b01, b02, b12 = a01 / p, a02 / p, a12 / p
    det = (
        b00 * (b11 * b22 - b12 * b12)
        - b01 * (b01 * b22 - b12 * b02)
        + b02 * (b01 * b12 - b11 * b02)
    )
    r = min(1.0, max(-1.0, 0.5 * det))
    lam = q + 2.0 * p * math.cos(math.acos(r) / 3.0 + 2.0 * math.pi / 3.0)
    # Its eigenvector: the largest cross product of two rows of (A - lam I).
    r0 = (a00 - lam, a01, a02)
    r1 = (a01, a11 - lam, a12)
    r2 = (a02, a12, a22 - lam)
    best = -1.0
    nx = ny = nz = 0.0
    for u, v in ((r0, r1), (r0, r2), (r1, r2)):
        x = u[1] * v[2] - u[2] * v[1]
        y = u[2] * v[0] - u[0] * v[2]
        z = u[0] * v[1] - u[1] * v[0]
        s = x * x + y * y + z * z
        if s > best:
            best, nx, ny, nz = s, x, y, z
    if not best > 0.0:
        return cx, cy, cz, nan, nan, nan
    inv = 1.0 / math.sqrt(best)
    nx, ny, nz = nx * inv, ny * inv, nz * inv
    # Orient "up" by the clockwise corner order: diagonals (p0 - p4) x (p1 - p3).
    ux, uy, uz = (
        markers[0, 0] - markers[4, 0],
        markers[0, 1] - markers[4, 1],
        markers[0, 2] - markers[4, 2],
    )
    vx, vy, vz = (
        markers[1, 0] - markers[3, 0],
        markers[1, 1] - markers[3, 1],
        markers[1, 2] - markers[3, 2],
    )
    if nx * (uy * vz - uz * vy) + ny * (uz * vx - ux * vz) + nz * (ux * vy - uy * vx) < 0.0:
        nx, ny, nz = -nx, -ny, -nz
    return cx, cy, cz, nx, ny, nz


@nb.njit(cache=True)
def height(markers: np.ndarray, rest: float = 0.0) -> float:
    """Centre height (mm) of one frame: ``markers`` is (5, 3); NaN if corners are degenerate."""
    cx, cy, cz, nx, ny, nz = _corner_plane(markers)
    c = markers[CENTRE]
    return (c[0] - cx) * nx + (c[1] - cy) * ny + (c[2] - cz) * nz - rest


@nb.njit(cache=True)
def _heights(frames: np.ndarray, rest: float, out: np.ndarray) -> None:
    for i in range(frames.shape[0]):
        out[i] = height(frames[i], rest)


def heights(frames: np.ndarray, rest: float = 0.0) -> np.ndarray:
    """Centre heights (mm) of many frames: ``frames`` is (..., 5, 3) or (..., 15)."""
    a = np.ascontiguousarray(frames, dtype=np.float64)
    lead = a.shape[:-2] if a.shape[-2:] == (5, 3) else a.shape[:-1]
    flat = a.reshape(-1, 5, 3)
    out = np.empty(flat.shape[0])
    _heights(flat, float(rest), out)
    return out.reshape(lead)


def pouch_frame(frames: np.ndarray, orientation: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The pouch's local frame ``(R, origin)`` from one (5, 3) frame or the mean of many.

    Rows of ``R`` are the local x, y, z axes in capture coordinates, so
    ``local = (p - origin) @ R.T``. Average several rest frames (NaN-free) for a
    frame that does not wobble with the capture noise. ``orientation`` −1 flips z: the
    corners' winding is a labelling convention, and with the mirror-image labelling it
    points into the pouch (:mod:`.orientation` decides from how the pouch inflates); z
    is then the inflation side while x and y still follow the labels, so a mirrored
    pouch has a paper-labelled one's local coordinates (the frame is then a reflection).
    """
    if orientation not in (1, -1):
        raise ValueError(f"orientation must be +1 or -1, got {orientation!r}")
    m = np.asarray(frames, dtype=np.float64).reshape(-1, 5, 3).mean(axis=0)
    cx, cy, cz, nx, ny, nz = _corner_plane(m)
    z = np.array([nx, ny, nz])
    if not np.all(np.isfinite(z)):
        raise ValueError("corner markers are degenerate: no plane through them")
    x = (m[0] + m[3]) / 2 - (m[1] + m[4]) / 2  # left edge → right edge
    x -= (x @ z) * z
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), orientation * z]), np.array([cx, cy, cz])


def to_local(frames: np.ndarray, rot: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Capture coordinates (..., 5, 3) → the pouch's local frame."""
    return (np.asarray(frames, dtype=np.float64) - origin) @ rot.T


def to_global(local: np.ndarray, rot: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """The pouch's local frame (..., 5, 3) → capture coordinates."""
    return np.asarray(local, dtype=np.float64) @ rot + origin


class Calibration(NamedTuple):
    """What a pouch looks like at rest: its local frame, its markers there, its centre height."""

    rot: np.ndarray
    """(3, 3) rows: the local axes in capture coordinates."""
    origin: np.ndarray
    """(3,) the corners' centroid."""
    rest_local: np.ndarray
    """(5, 3) the markers at rest, in the local frame: inputs are measured from here."""
    rest_height_mm: float
    """Centre height above the corner plane at rest: heights are measured from here."""


def calibrate(frames: np.ndarray, orientation: int = 1) -> Calibration:
    """Calibrate a pouch from frames taken at rest (..., 5, 3), occluded (NaN) values ignored.

    The estimator and the trainer both calibrate each pouch this way, from the first
    frames they see of it, so a model never depends on where a pouch sits in the
    capture volume, or on where exactly its markers were stuck. ``orientation``: see
    :func:`pouch_frame`; the rest height is then measured along the flipped z too.
    """
    mean = np.nanmean(np.asarray(frames, dtype=np.float64).reshape(-1, 5, 3), axis=0)
    if not np.all(np.isfinite(mean)):
        raise ValueError("every marker must be seen at least once to calibrate")
    rot, origin = pouch_frame(mean, orientation)
    rest_h = orientation * float(height(mean, 0.0))
    return Calibration(rot, origin, to_local(mean, rot, origin), rest_h)
