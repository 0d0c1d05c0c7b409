"""The bridge's per-marker work, compiled: no Python object per marker on the hot path.

A frame comes every 8 ms, and on a busy machine its code runs with cold caches: then
every numpy call costs several µs, so the per-frame work is a few compiled calls rather
than many small array operations. All are free of I/O and warmed at start-up (:func:`warm`):

- :func:`take_points` checks a frame's marker-set layout against the cached one and
  gathers its marker positions out of the packet;
- :func:`zeros_to_nan` marks Motive's unseen markers (sent as 0, 0, 0);
- :func:`count_unknown` counts identified markers that no asset owns and no pouch names;

- :func:`finish` turns the gathered markers into the project's frame and decides, per
  marker, whether it is published: not seen (NaN), not usable (not finite, or beyond
  ±1e6 mm), or mislabelled (far from most of its pouch's other markers).
- :func:`write_markers` writes the pouches' ``{"pouch": …, "markers": [[x, y, z], null,
  …]}`` JSON text straight into a byte buffer, each coordinate rounded to 0.1 µm, as
  ``np.round(x, 4)`` would and a JSON parser reads back exactly.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

__all__ = [
    "INVALID",
    "MAX_MM",
    "MISLABELLED",
    "OCCLUDED",
    "count_unknown",
    "finish",
    "json_capacity",
    "take_points",
    "warm",
    "write_markers",
    "zeros_to_nan",
]

MAX_MM = 1e6
"""The largest coordinate a MarkerFrame accepts (``messages.Coord``)."""
OCCLUDED, INVALID, MISLABELLED = 0, 1, 2
"""Indices of the counts :func:`finish` returns."""
_SCALE = 10_000.0
_MAX_MARKER = 40
"""Longest marker text: ``[-999999.9999,-999999.9999,-999999.9999]``."""


@nb.njit(cache=True)
def finish(
    points: np.ndarray,
    rows: np.ndarray,
    raw: np.ndarray,
    r: np.ndarray,
    resolved: np.ndarray,
    spread2: float,
    pos: np.ndarray,
    unseen: np.ndarray,
    present: np.ndarray,
    counts: np.ndarray,
) -> None:
    """The pouches' markers → ``pos`` (P, 5, 3) in the project's frame, NaN where unpublished.

    Marker slot s (pouch s // 5, paper marker s % 5) is ``points[rows[s]]``, or
    ``raw[s]`` where ``rows[s] < 0`` (identified markers, NaN if none), turned by ``r``.
    ``unseen`` (P, 5) and ``present`` (P,) say what is published; ``counts`` gets the
    markers not seen in resolved pouches, the invalid and the mislabelled ones.
    """
    n_pouch = pos.shape[0]
    counts[:] = 0
    for p in range(n_pouch):
        n_seen = 0
        for k in range(5):
            s = 5 * p + k
            if rows[s] >= 0:
                a, b, c = points[rows[s], 0], points[rows[s], 1], points[rows[s], 2]
            else:
                a, b, c = raw[s, 0], raw[s, 1], raw[s, 2]
            ok = False
            if math.isnan(a) and math.isnan(b) and math.isnan(c):
                if resolved[p]:
                    counts[OCCLUDED] += 1
            else:
                ok = True
                for j in range(3):
                    v = r[j, 0] * a + r[j, 1] * b + r[j, 2] * c
                    if not (abs(v) <= MAX_MM):  # NaN and inf fail this too
                        ok = False
                    pos[p, k, j] = v
                if not ok:
                    counts[INVALID] += 1
            unseen[p, k] = not ok
            if not ok:
                pos[p, k, 0] = pos[p, k, 1] = pos[p, k, 2] = np.nan
            else:
                n_seen += 1
        if spread2 > 0.0 and n_seen > 1:
            bad = np.zeros(5, np.bool_)
            for i in range(5):
                if unseen[p, i]:
                    continue
                near = 0
                for j in range(5):
                    if not unseen[p, j]:
                        d = 0.0
                        for q in range(3):
                            e = pos[p, i, q] - pos[p, j, q]
                            d += e * e
                        if d <= spread2:
                            near += 1
                bad[i] = 2 * near <= n_seen
            for i in range(5):
                if bad[i]:
                    unseen[p, i] = True
                    pos[p, i, 0] = pos[p, i, 1] = pos[p, i, 2] = np.nan
                    counts[MISLABELLED] += 1
                    n_seen -= 1
        present[p] = n_seen > 0


@nb.njit(cache=True)
def take_points(
    u8: np.ndarray, sig_idx: np.ndarray, sig_val: np.ndarray, pos_idx: np.ndarray, out: np.ndarray
) -> bool:
    """If ``u8[sig_idx] == sig_val``, copy ``u8[pos_idx]`` into ``out`` (bytes) and say so.

    The caller guarantees every index is inside ``u8``.
    """
    for i in range(sig_idx.size):
        if u8[sig_idx[i]] != sig_val[i]:
            return False
    for i in range(pos_idx.size):
        out[i] = u8[pos_idx[i]]
    return True


@nb.njit(cache=True)
def zeros_to_nan(points: np.ndarray) -> None:
    """Rows that are exactly (0, 0, 0) become NaN."""
    for i in range(points.shape[0]):
        if points[i, 0] == 0.0 and points[i, 1] == 0.0 and points[i, 2] == 0.0:
            points[i, 0] = points[i, 1] = points[i, 2] = np.nan


@nb.njit(cache=True)
def count_unknown(ids: np.ndarray, flags: np.ndarray, wanted: np.ndarray, unlabeled: int) -> int:
    """Markers flagged ``unlabeled`` or of no asset (id < 2¹⁶) that ``wanted`` (sorted) lacks."""
    n = 0
    for i in range(ids.size):
        if (flags[i] & unlabeled) or (ids[i] >> 16) == 0:
            j = np.searchsorted(wanted, ids[i])
            if j >= wanted.size or wanted[j] != ids[i]:
                n += 1
    return n


def json_capacity(heads: np.ndarray, n_pouch: int) -> int:
    """Bytes :func:`write_markers` may need: every head, five longest markers per pouch."""
    return int(heads.size) + n_pouch * (5 * (_MAX_MARKER + 1) + 4) + 2


@nb.njit(cache=True)
def _number(buf: np.ndarray, at: int, v: float) -> int:
    n = np.int64(np.rint(v * _SCALE))
    if n < 0:
        buf[at] = 45  # -
        at += 1
        n = -n
    whole, frac = n // 10_000, n % 10_000
    width, rest = 1, whole // 10
    while rest:
        width += 1
        rest //= 10
    for i in range(width - 1, -1, -1):  # the integer part, last digit first, in place
        buf[at + i] = 48 + whole % 10
        whole //= 10
    at += width
    buf[at] = 46  # .
    at += 1
    if frac == 0:
        buf[at] = 48
        return at + 1
    scale = 1000
    while frac:
        buf[at] = 48 + frac // scale
        at += 1
        frac %= scale
        scale //= 10
    return at


@nb.njit(cache=True)
def write_markers(
    pos: np.ndarray,
    unseen: np.ndarray,
    present: np.ndarray,
    heads: np.ndarray,
    head_at: np.ndarray,
    buf: np.ndarray,
    spans: np.ndarray,
) -> int:
    """Write ``[{head_0 markers_0},{head_1 markers_1}, …]`` for the present pouches into ``buf``.

    ``heads[head_at[p]:head_at[p + 1]]`` is pouch p's ``{"pouch":"<id>","markers":``;
    ``spans[p]`` gets where its markers array is in ``buf`` (for per-pouch frames).
    Returns the length written.
    """
    at = 0
    buf[at] = 91  # [
    at += 1
    first = True
    for p in range(pos.shape[0]):
        if not present[p]:
            spans[p, 0] = spans[p, 1] = 0
            continue
        if not first:
            buf[at] = 44  # ,
            at += 1
        first = False
        for i in range(head_at[p], head_at[p + 1]):
            buf[at] = heads[i]
            at += 1
        spans[p, 0] = at
        buf[at] = 91
        at += 1
        for k in range(5):
            if k:
                buf[at] = 44
                at += 1
            if unseen[p, k]:
                buf[at], buf[at + 1], buf[at + 2], buf[at + 3] = 110, 117, 108, 108  # null
                at += 4
                continue
            buf[at] = 91
            at += 1
            for j in range(3):
                if j:
                    buf[at] = 44
                    at += 1
                at = _number(buf, at, pos[p, k, j])
            buf[at] = 93  # ]
            at += 1
        buf[at] = 93
        at += 1
        spans[p, 1] = at
        buf[at] = 125  # }
        at += 1
    buf[at] = 93
    return at + 1


def warm() -> None:
    """Compile (or load from cache) both kernels before the first frame needs them."""
    points = np.zeros((5, 3), np.float32)
    raw = np.zeros((5, 3))
    pos = np.empty((1, 5, 3))
    unseen = np.zeros((1, 5), np.bool_)
    present = np.zeros(1, np.bool_)
    rows = np.arange(5, dtype=np.int64)
    one = np.ones(1, np.bool_)
    finish(points, rows, raw, np.eye(3), one, 1.0, pos, unseen, present, np.zeros(3, np.int64))
    heads = np.frombuffer(b'{"pouch":"w","markers":', np.uint8)
    buf = np.empty(json_capacity(heads, 1), np.uint8)
    spans = np.zeros((1, 2), np.int64)
    write_markers(pos, unseen, present, heads, np.array([0, heads.size]), buf, spans)
    u8 = np.zeros(16, np.uint8)
    idx = np.arange(12, dtype=np.intp)
    take_points(u8, idx, u8[idx], idx, np.empty(12, np.uint8))
    zeros_to_nan(points)
    count_unknown(np.zeros(2, np.int64), np.zeros(2, np.int64), np.zeros(1, np.int64), 0x10)
