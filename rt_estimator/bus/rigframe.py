"""A :class:`~.messages.RigFrame` decoded into columns: arrays, and no object per pouch.

A rig's tick is one JSON document of up to 4096 pouches. ``decode(RigFrame, …)`` builds a
Struct, a list, five tuples and fifteen floats per pouch, and one bad pouch fails the whole
tick. :func:`decode_rig` reads the same bytes in two passes of a Numba scanner (the JSON
grammar, then the fields) straight into a (P, 5, 3) array, and judges each pouch on its
own: a pouch that is not a valid :class:`~.messages.RigPouch` is marked bad, the others
are kept.

What it decides is what msgspec decides, by construction: whatever the scanner does not
read plainly (a byte outside ASCII, an escape, a number it cannot round exactly, a repeated
key, a frame-level error) it hands back, and :func:`decode_rig_reference` — msgspec on
the frame, then on each pouch — answers instead (for that pouch, or for the whole frame).
Numbers are rounded the way msgspec and Python round them (correctly: the Eisel–Lemire
algorithm, as Go's ``strconv`` has it, and Clinger's exact fast path), so the arrays hold
the very floats ``decode`` gives (tests/test_rigframe.py checks both on random input).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import msgspec
import numba as nb
import numpy as np

from .messages import (
    MAX_RIG_BYTES,
    MAX_RIG_POUCHES,
    MessageError,
    PouchId,
    RigPouch,
    Seq,
    TimeNs,
)

__all__ = ["BAD_POUCH", "RigColumns", "RigRows", "decode_rig", "decode_rig_reference", "rig_rows"]

BAD_POUCH = (
    "",
    "not an object",
    "no valid pouch id",
    "markers is not a list of 5 markers",
    "a marker is not null or 3 numbers",
    "a coordinate is beyond ±1e6 mm",
    "a required field is missing",
)
"""Why a pouch of a rig frame is not valid, by :attr:`RigColumns.bad` code (0: valid).
A pouch msgspec refused (see :func:`decode_rig_reference`) has code :data:`_MSGSPEC`."""
_NOT_OBJECT, _BAD_ID, _BAD_MARKERS, _BAD_MARKER, _BAD_COORD, _MISSING = range(1, 7)
_MSGSPEC = 7
_DEFER = 255
"""A pouch the scanner leaves to msgspec (an exotic number)."""


@dataclass(slots=True)
class RigColumns:
    """One rig frame as columns: row i is the i-th pouch listed."""

    rig: str
    seq: int
    t_ns: int
    pouches: list[str]
    """Each row's pouch id ("" where the pouch has no valid id)."""
    markers: np.ndarray
    """(P, 5, 3) float64 capture coordinates, NaN where occluded (and on a bad pouch's row)."""
    bad: np.ndarray
    """(P,) uint8: 0 for a valid pouch, else why not (:data:`BAD_POUCH`)."""
    ids: bytes
    """The ids, joined by NUL: equal for two frames exactly when their pouch lists are."""
    errors: dict[int, str]
    """msgspec's words for the rows it refused (code :data:`_MSGSPEC`)."""

    def detail(self, i: int) -> str:
        """What was wrong with row ``i``'s pouch, in words."""
        code = int(self.bad[i])
        return self.errors.get(i, "") if code == _MSGSPEC else BAD_POUCH[code]


class _Envelope(msgspec.Struct):
    rig: PouchId
    seq: Seq
    t_ns: TimeNs
    pouches: list[msgspec.Raw]


_envelope = msgspec.json.Decoder(_Envelope)


class _IdOnly(msgspec.Struct, gc=False):  # a flood's tick makes thousands: no GC passes for them
    pouch: str = ""


class _Ids(msgspec.Struct, gc=False):
    pouches: list[_IdOnly]


_ids = msgspec.json.Decoder(_Ids)


class _Head(msgspec.Struct, gc=False):
    rig: PouchId
    seq: Seq
    t_ns: TimeNs


_head = msgspec.json.Decoder(_Head)


@dataclass(slots=True)
class RigRows:
    """A rig frame's envelope and the pouch ids of its first rows, their markers not read:
    what deciding which rows to read costs."""

    rig: str
    seq: int
    t_ns: int
    rows: Sequence[bytes | memoryview]
    """Each row read's JSON."""
    ids: list[str]
    """Each row read's ``pouch`` ("" where the row has none that is a string)."""
    unread: int = 0
    """Rows after those, not read at all."""

    def subset(self, keep: list[int]) -> bytes:
        """The frame with only rows ``keep``, for :func:`decode_rig`."""
        head = b'{"rig":"%s","seq":%d,"t_ns":%d,"pouches":[' % (
            self.rig.encode(), self.seq, self.t_ns)  # fmt: skip
        return head + b",".join(self.rows[i] for i in keep) + b"]}"


class _Spans(Sequence):
    """Rows as slices of the frame, made when asked (a flood's tick reads a few)."""

    __slots__ = ("spans", "view")

    def __init__(self, payload: bytes, spans: np.ndarray):
        self.view, self.spans = memoryview(payload), spans

    def __getitem__(self, i):
        return self.view[self.spans[i, 0] : self.spans[i, 1]]

    def __len__(self) -> int:
        return len(self.spans)


def rig_rows(payload: bytes, limit: int = MAX_RIG_POUCHES) -> RigRows | None:
    """The envelope and the ids of the first ``limit`` rows of a rig frame, or None where
    the frame is not one to read this way (:func:`decode_rig` then reads it all, and says
    what is wrong).

    The scanner (:func:`_shallow`) finds the envelope, each row and its id, and skips the
    rest: the rows after ``limit`` and every row's markers cost a compare or four a byte. What
    it reads is checked when it is decoded (the envelope here, by msgspec; the rows chosen by
    :func:`decode_rig`); what it skips is never judged, which only a tick's refused rows
    are. A frame it leaves (an escape in a key or an id, a key twice) msgspec reads.
    """
    if len(payload) > MAX_RIG_BYTES:
        return None
    buf = np.frombuffer(payload, dtype=np.uint8)
    head = np.zeros(6, dtype=np.int64)
    status, n, spans, idbuf, unread = _shallow(buf, head, _RIG, _SEQ, _T_NS, _POUCHES, _POUCH,
                                               max(0, limit))  # fmt: skip
    if status == _TOO_MANY:
        return None
    errors = (msgspec.ValidationError, msgspec.DecodeError, RecursionError)
    if status == 0:
        b = payload
        env = b'{"rig":%s,"seq":%s,"t_ns":%s}' % (
            b[head[0] : head[1]], b[head[2] : head[3]], b[head[4] : head[5]])  # fmt: skip
        try:
            h = _head.decode(env)
        except errors:
            return None
        ids = idbuf.tobytes().decode("ascii").split("\0") if n else []
        return RigRows(h.rig, h.seq, h.t_ns, _Spans(payload, spans), ids, unread)
    try:  # exotic: msgspec reads it all
        env = _envelope.decode(payload)
    except errors:
        return None
    if len(env.pouches) > MAX_RIG_POUCHES:
        return None
    try:
        ids = [r.pouch for r in _ids.decode(payload).pouches]
    except errors:  # a row that is not an object, or an id not a string: row by row, then
        ids = [_id_of(raw) for raw in env.pouches]
    return RigRows(env.rig, env.seq, env.t_ns, env.pouches, ids)


_id_row = msgspec.json.Decoder(_IdOnly)


def _id_of(raw: msgspec.Raw) -> str:
    try:
        return _id_row.decode(raw).pouch
    except (msgspec.ValidationError, msgspec.DecodeError, RecursionError):
        return ""


_pouch = msgspec.json.Decoder(RigPouch)


def decode_rig(payload: bytes | bytearray | memoryview) -> RigColumns:
    """A rig frame as columns, each pouch judged alone; :class:`MessageError` if the frame
    itself is not one (not JSON, a bad rig name, seq or t_ns, over 4096 pouches or
    :data:`~.messages.MAX_RIG_BYTES`)."""
    if len(payload) > MAX_RIG_BYTES:
        raise MessageError(f"invalid RigFrame: {len(payload)} bytes, over {MAX_RIG_BYTES}")
    buf = np.frombuffer(payload, dtype=np.uint8)
    head = np.zeros(4, dtype=np.int64)
    status, n, markers, bad, spans, idbuf = _scan(buf, head)
    if status:
        return decode_rig_reference(payload)
    ids = idbuf.tobytes()
    pouches = ids.decode("ascii").split("\0") if n else []
    errors: dict[int, str] = {}
    if n and bad.any():
        view = memoryview(payload)
        deferred = np.flatnonzero(bad == _DEFER).tolist()
        for i in deferred:
            _one_pouch(bytes(view[spans[i, 0] : spans[i, 1]]), i, pouches, markers, bad, errors)
        if deferred:  # the scanner left their ids out too: the ids are the pouches' again
            ids = "\0".join(pouches).encode("ascii")
    rig = bytes(payload[head[2] : head[3]]).decode("ascii")
    return RigColumns(rig, int(head[0]), int(head[1]), pouches, markers, bad, ids, errors)


def decode_rig_reference(payload: bytes | bytearray | memoryview) -> RigColumns:
    """:func:`decode_rig` by msgspec alone: the frame's fields, then each pouch on its own.

    The definition :func:`decode_rig` keeps to, and what it falls back on.
    """
    if len(payload) > MAX_RIG_BYTES:
        raise MessageError(f"invalid RigFrame: {len(payload)} bytes, over {MAX_RIG_BYTES}")
    try:
        env = _envelope.decode(payload)
    except (msgspec.ValidationError, msgspec.DecodeError) as exc:
        raise MessageError(f"invalid RigFrame: {exc}") from None
    except RecursionError:
        raise MessageError("invalid RigFrame: JSON nested too deeply") from None
    n = len(env.pouches)
    if n > MAX_RIG_POUCHES:
        raise MessageError(
            f"invalid RigFrame: Expected `array` of length <= {MAX_RIG_POUCHES} - at `$.pouches`"
        )
    pouches, errors = [""] * n, {}
    markers = np.full((n, 5, 3), np.nan)
    bad = np.zeros(n, dtype=np.uint8)
    for i, raw in enumerate(env.pouches):
        _one_pouch(bytes(raw), i, pouches, markers, bad, errors)
    ids = "\0".join(pouches).encode("ascii")
    return RigColumns(env.rig, env.seq, env.t_ns, pouches, markers, bad, ids, errors)


def _one_pouch(raw: bytes, i: int, pouches, markers, bad, errors) -> None:
    """Row ``i`` from one pouch's JSON, by msgspec: filled in, or marked bad with its words."""
    try:
        p = _pouch.decode(raw)
    except (msgspec.ValidationError, msgspec.DecodeError, RecursionError) as exc:
        pouches[i], bad[i], errors[i] = "", _MSGSPEC, str(exc).replace("`$", f"`$.pouches[{i}]")
        markers[i] = np.nan
        return
    pouches[i], bad[i] = p.pouch, 0
    for k, m in enumerate(p.markers):
        markers[i, k] = np.nan if m is None else m


# ---- the scanner ------------------------------------------------------------------------------

_MAX_DEPTH = 32
"""Deeper JSON is left to msgspec (which refuses it past its own limit)."""


def _powers_of_ten() -> np.ndarray:
    """(696, 2) uint64: 10^q for q in [-348, 347] as 128-bit mantissas rounded down, (hi, lo)
    — Eisel–Lemire's table, made exactly from Python's integers."""
    rows = []
    for q in range(-348, 348):
        if q >= 0:
            v = 10**q
            b = v.bit_length()
            v = v >> (b - 128) if b > 128 else v << (128 - b)
        else:
            d = 10**-q
            v = (1 << (d.bit_length() + 127)) // d
        rows.append((v >> 64, v & ((1 << 64) - 1)))
    return np.array(rows, dtype=np.uint64)


_POW10 = _powers_of_ten()
_EXACT = np.array([10.0**k for k in range(23)])
"""Powers of ten a float64 holds exactly (Clinger's fast path)."""

_TWO53 = np.uint64(1 << 53)
_U32 = np.uint64(0xFFFFFFFF)
_U9 = np.uint64(0x1FF)


@nb.njit(cache=True, nogil=True, inline="always")
def _mul64(a, b):
    """The 128-bit product of two uint64, as (hi, lo)."""
    s32 = np.uint64(32)
    a0, a1 = a & _U32, a >> s32
    b0, b1 = b & _U32, b >> s32
    w0 = a0 * b0
    t = a1 * b0 + (w0 >> s32)
    w1 = (t & _U32) + a0 * b1
    hi = a1 * b1 + (t >> s32) + (w1 >> s32)
    lo = a * b
    return hi, lo


@nb.njit(cache=True, nogil=True, inline="always")
def _to_float(w, q, neg):
    """w × 10^q (w ≤ 19 digits) rounded to the nearest float64, and whether it could be
    done exactly here (else the caller asks msgspec)."""
    zero = np.uint64(0)
    one = np.uint64(1)
    if w == zero:
        return (-0.0 if neg else 0.0), True
    if w <= _TWO53 and -22 <= q <= 22:  # both exact: one rounding, the right one
        x = float(w)
        x = x * _EXACT[q] if q >= 0 else x / _EXACT[-q]
        return (-x if neg else x), True
    if q < -348 or q > 347:
        return 0.0, False
    clz = 0
    while (w << np.uint64(clz)) >> np.uint64(63) == zero:
        clz += 1
    man = w << np.uint64(clz)
    exp2 = ((217706 * q) >> 16) + 64 + 1023 - clz
    row = q + 348
    x_hi, x_lo = _mul64(man, _POW10[row, 0])
    if (x_hi & _U9) == _U9 and x_lo + man < man:
        y_hi, y_lo = _mul64(man, _POW10[row, 1])
        m_hi, m_lo = x_hi, x_lo + y_hi
        if m_lo < x_lo:
            m_hi += one
        if (m_hi & _U9) == _U9 and m_lo + one == zero and y_lo + man < man:
            return 0.0, False
        x_hi, x_lo = m_hi, m_lo
    msb = x_hi >> np.uint64(63)
    mant = x_hi >> (msb + np.uint64(9))
    exp2 -= 1 - int(msb)
    if x_lo == zero and (x_hi & _U9) == zero and (mant & np.uint64(3)) == one:
        return 0.0, False
    mant += mant & one
    mant >>= one
    if (mant >> np.uint64(53)) > zero:
        mant >>= one
        exp2 += 1
    if exp2 <= 0 or exp2 >= 0x7FF:
        return 0.0, False
    x = math.ldexp(float(mant), exp2 - 1075)  # mant < 2^53 with its leading bit: exact
    return (-x if neg else x), True


@nb.njit(cache=True, nogil=True, inline="always")
def _ws(buf, i):
    n = buf.shape[0]
    while i < n and (buf[i] == 32 or buf[i] == 10 or buf[i] == 13 or buf[i] == 9):
        i += 1
    return i


@nb.njit(cache=True, nogil=True, inline="always")
def _digit(c):
    return 48 <= c <= 57


@nb.njit(cache=True, nogil=True, inline="always")
def _number_end(buf, i):
    """The end of the JSON number at ``i``, or −1 if none is there (the JSON grammar)."""
    n = buf.shape[0]
    if i < n and buf[i] == 45:  # -
        i += 1
    if i >= n or not _digit(buf[i]):
        return -1
    if buf[i] == 48:  # 0: no more integer digits
        i += 1
    else:
        while i < n and _digit(buf[i]):
            i += 1
    if i < n and buf[i] == 46:  # .
        i += 1
        if i >= n or not _digit(buf[i]):
            return -1
        while i < n and _digit(buf[i]):
            i += 1
    if i < n and (buf[i] == 101 or buf[i] == 69):  # e E
        i += 1
        if i < n and (buf[i] == 43 or buf[i] == 45):
            i += 1
        if i >= n or not _digit(buf[i]):
            return -1
        while i < n and _digit(buf[i]):
            i += 1
    return i


@nb.njit(cache=True, nogil=True, inline="always")
def _literal(buf, i, word):
    n = buf.shape[0]
    if i + len(word) > n:
        return -1
    for k in range(len(word)):
        if buf[i + k] != word[k]:
            return -1
    return i + len(word)


_TRUE = np.frombuffer(b"true", dtype=np.uint8)
_FALSE = np.frombuffer(b"false", dtype=np.uint8)
_NULL = np.frombuffer(b"null", dtype=np.uint8)


@nb.njit(cache=True, nogil=True)
def _valid(buf, true_, false_, null_):
    """Is ``buf`` one JSON value that this scanner reads plainly: ASCII, no escapes, no
    control characters in strings, at most :data:`_MAX_DEPTH` deep? (Else msgspec decides.)"""
    n = buf.shape[0]
    stack = np.empty(_MAX_DEPTH, dtype=np.uint8)  # 1: object, 2: array
    sp = 0
    i = _ws(buf, 0)
    while True:
        # a value at i
        if i >= n:
            return False
        c = buf[i]
        if c == 123 or c == 91:  # { [
            if sp == _MAX_DEPTH:
                return False
            stack[sp] = 1 if c == 123 else 2
            sp += 1
            i = _ws(buf, i + 1)
            if i < n and buf[i] == (125 if c == 123 else 93):
                sp -= 1
                i += 1
            elif c == 123:  # a key, then the value
                i = _string_end(buf, i)
                if i < 0:
                    return False
                i = _ws(buf, i)
                if i >= n or buf[i] != 58:  # :
                    return False
                i = _ws(buf, i + 1)
                continue
            else:
                continue
        elif c == 34:
            i = _string_end(buf, i)
        elif c == 116:
            i = _literal(buf, i, true_)
        elif c == 102:
            i = _literal(buf, i, false_)
        elif c == 110:
            i = _literal(buf, i, null_)
        else:
            i = _number_end(buf, i)
        if i < 0:
            return False
        # after a value
        while True:
            i = _ws(buf, i)
            if sp == 0:
                return i == n
            if i >= n:
                return False
            c, top = buf[i], stack[sp - 1]
            if c == 44:  # ,
                i = _ws(buf, i + 1)
                if top == 1:
                    i = _string_end(buf, i)
                    if i < 0:
                        return False
                    i = _ws(buf, i)
                    if i >= n or buf[i] != 58:
                        return False
                    i = _ws(buf, i + 1)
                break
            if (c == 125 and top == 1) or (c == 93 and top == 2):
                sp -= 1
                i += 1
                continue
            return False


@nb.njit(cache=True, nogil=True, inline="always")
def _string_end(buf, i):
    """The end of the plain string at ``i`` (just past its closing quote), or −1."""
    n = buf.shape[0]
    if i >= n or buf[i] != 34:
        return -1
    i += 1
    while i < n:
        c = buf[i]
        if c == 34:
            return i + 1
        if c < 32 or c == 92 or c >= 128:  # control, backslash, not ASCII: msgspec's to read
            return -1
        i += 1
    return -1


@nb.njit(cache=True, nogil=True)
def _skip(buf, i):
    """Past the (valid) JSON value at ``i``."""
    c = buf[i]
    if c == 34:
        return _string_end(buf, i)
    if c == 123 or c == 91:
        depth = 0
        n = buf.shape[0]
        while i < n:
            c = buf[i]
            if c == 34:
                i = _string_end(buf, i)
                continue
            if c == 123 or c == 91:
                depth += 1
            elif c == 125 or c == 93:
                depth -= 1
                if depth == 0:
                    return i + 1
            i += 1
        return n
    if c == 116 or c == 110:
        return i + 4
    if c == 102:
        return i + 5
    return _number_end(buf, i)


@nb.njit(cache=True, nogil=True, inline="always")
def _is(buf, a, b, word):
    """Is ``buf[a:b]`` the bytes of ``word``?"""
    if b - a != len(word):
        return False
    for k in range(len(word)):  # noqa: SIM110 (Numba)
        if buf[a + k] != word[k]:
            return False
    return True


@nb.njit(cache=True, nogil=True, inline="always")
def _name_ok(buf, a, b):
    """Does ``buf[a:b]`` match :data:`~.messages.NAME_PATTERN`, 1–64 characters?"""
    if b - a < 1 or b - a > 64:
        return False
    for k in range(a, b):
        c = buf[k]
        if not (_digit(c) or 65 <= c <= 90 or 97 <= c <= 122 or c == 95 or c == 45):
            return False
    return True


@nb.njit(cache=True, nogil=True, inline="always")
def _uint(buf, a, b):
    """The plain unsigned integer ``buf[a:b]`` if it fits an int64, else −1."""
    if b - a < 1 or b - a > 19:
        return -1
    v = 0
    for k in range(a, b):
        if not _digit(buf[k]):
            return -1
        v = v * 10 + (buf[k] - 48)
    return v  # 19 digits fit an int64 up to 9.2e18, the rest would wrap negative


@nb.njit(cache=True, nogil=True, inline="always")
def _parse_number(buf, i):
    """The number at ``i`` (its grammar already checked): (value, end, exact)."""
    n = buf.shape[0]
    neg = buf[i] == 45
    if neg:
        i += 1
    w = np.uint64(0)
    digits, q, exact_ok = 0, 0, True
    ten = np.uint64(10)
    while i < n and _digit(buf[i]):
        if digits or buf[i] != 48:
            if digits < 19:
                w = w * ten + np.uint64(buf[i] - 48)
                digits += 1
            else:
                exact_ok = False
        i += 1
    integer = True  # msgspec reads "-0" as the integer 0: +0.0
    if i < n and buf[i] == 46:
        integer = False
        i += 1
        while i < n and _digit(buf[i]):
            if digits or buf[i] != 48:
                if digits < 19:
                    w = w * ten + np.uint64(buf[i] - 48)
                    digits += 1
                    q -= 1
                else:
                    exact_ok = False
            else:
                q -= 1
            i += 1
    if i < n and (buf[i] == 101 or buf[i] == 69):
        integer = False
        i += 1
        eneg = buf[i] == 45
        if buf[i] == 45 or buf[i] == 43:
            i += 1
        e = 0
        while i < n and _digit(buf[i]):
            if e < 100000:
                e = e * 10 + (buf[i] - 48)
            i += 1
        q += -e if eneg else e
    if not exact_ok:
        return 0.0, i, False
    x, ok = _to_float(w, q, neg and not integer)
    if integer and neg:
        x = -x if w != np.uint64(0) else x
    return x, i, ok


@nb.njit(cache=True, nogil=True)
def _markers(buf, i, out):
    """The markers value at ``i`` into ``out`` (5, 3): (code, end)."""
    if buf[i] != 91:
        return _BAD_MARKERS, _skip(buf, i)
    start = i
    i = _ws(buf, i + 1)
    k = 0
    code = 0
    if buf[i] == 93:
        return _BAD_MARKERS, i + 1
    while True:
        c = buf[i]
        if k >= 5:
            return _BAD_MARKERS, _skip(buf, start)
        if c == 110:  # null
            out[k, 0] = out[k, 1] = out[k, 2] = np.nan
            i += 4
        elif c == 91:
            j = _ws(buf, i + 1)
            for d in range(3):
                c = buf[j]
                if not (c == 45 or _digit(c)):
                    return _BAD_MARKER, _skip(buf, start)
                x, j, ok = _parse_number(buf, j)
                if not ok:
                    return _DEFER, _skip(buf, start)
                if not -1e6 <= x <= 1e6:
                    code = _BAD_COORD
                out[k, d] = x
                j = _ws(buf, j)
                if d < 2:
                    if buf[j] != 44:
                        return _BAD_MARKER, _skip(buf, start)
                    j = _ws(buf, j + 1)
            if buf[j] != 93:
                return _BAD_MARKER, _skip(buf, start)
            i = j + 1
        else:
            return _BAD_MARKER, _skip(buf, start)
        k += 1
        i = _ws(buf, i)
        if buf[i] == 93:
            i += 1
            break
        i = _ws(buf, i + 1)  # the comma
    if k != 5:
        return _BAD_MARKERS, i
    return code, i


_RIG, _SEQ, _T_NS, _POUCHES = (np.frombuffer(w, dtype=np.uint8)
                               for w in (b"rig", b"seq", b"t_ns", b"pouches"))  # fmt: skip
_POUCH, _MARKERS = (np.frombuffer(w, dtype=np.uint8) for w in (b"pouch", b"markers"))


def _scan(buf: np.ndarray, head: np.ndarray):
    return _scan_kernel(buf, head, _TRUE, _FALSE, _NULL, _RIG, _SEQ, _T_NS,
                        _POUCHES, _POUCH, _MARKERS)  # fmt: skip


@nb.njit(cache=True, nogil=True)
def _scan_kernel(buf, head, true_, false_, null_, k_rig, k_seq, k_t, k_pouches,
                 k_pouch, k_markers):  # fmt: skip
    """(status, n, markers (n, 5, 3), bad (n,), spans (n, 2), ids): status 0 when read here,
    1 when msgspec must read the frame; ``head`` gets seq, t_ns and the rig name's span."""
    cap = min(MAX_RIG_POUCHES + 1, buf.shape[0] // 2 + 2)  # an element takes ≥ 2 bytes
    markers = np.empty((cap, 5, 3))
    bad = np.zeros(cap, dtype=np.uint8)
    spans = np.empty((cap, 2), dtype=np.int64)
    idbuf = np.empty(buf.shape[0], dtype=np.uint8)
    if not _valid(buf, true_, false_, null_):
        return 1, 0, markers[:0], bad[:0], spans[:0], idbuf[:0]
    i = _ws(buf, 0)
    if buf[i] != 123:
        return 1, 0, markers[:0], bad[:0], spans[:0], idbuf[:0]
    i = _ws(buf, i + 1)
    seen = 0
    n, idlen = 0, 0
    while buf[i] != 125:
        a = i + 1
        i = _string_end(buf, i)
        b = i - 1
        i = _ws(buf, _ws(buf, i) + 1)  # past the colon
        field = 1 if _is(buf, a, b, k_rig) else 2 if _is(buf, a, b, k_seq) else 0
        if not field:
            field = 4 if _is(buf, a, b, k_t) else 8 if _is(buf, a, b, k_pouches) else 0
        if field & seen:
            return 1, 0, markers[:0], bad[:0], spans[:0], idbuf[:0]  # a repeated key
        seen |= field
        if field == 1:
            end = _string_end(buf, i)
            if end < 0 or not _name_ok(buf, i + 1, end - 1):
                return 1, 0, markers[:0], bad[:0], spans[:0], idbuf[:0]
            head[2], head[3] = i + 1, end - 1
            i = end
        elif field == 2 or field == 4:
            end = _number_end(buf, i)
            v = _uint(buf, i, end)
            if v < 0:
                return 1, 0, markers[:0], bad[:0], spans[:0], idbuf[:0]
            head[0 if field == 2 else 1] = v
            i = end
        elif field == 8:
            if buf[i] != 91:
                return 1, 0, markers[:0], bad[:0], spans[:0], idbuf[:0]
            i = _ws(buf, i + 1)
            while buf[i] != 93:
                if n == MAX_RIG_POUCHES:
                    return 1, 0, markers[:0], bad[:0], spans[:0], idbuf[:0]
                if n:
                    idbuf[idlen] = 0
                    idlen += 1
                spans[n, 0] = i
                code, i, idlen = _pouch_row(buf, i, markers[n], idbuf, idlen, k_pouch, k_markers)
                if code == 254:
                    return 1, 0, markers[:0], bad[:0], spans[:0], idbuf[:0]
                spans[n, 1] = i
                bad[n] = code
                n += 1
                i = _ws(buf, i)
                if buf[i] == 44:
                    i = _ws(buf, i + 1)
            i += 1
        else:
            i = _skip(buf, i)
        i = _ws(buf, i)
        if buf[i] == 44:
            i = _ws(buf, i + 1)
    if seen != 15:
        return 1, 0, markers[:0], bad[:0], spans[:0], idbuf[:0]
    return 0, n, markers[:n], bad[:n], spans[:n], idbuf[:idlen]


@nb.njit(cache=True, nogil=True)
def _pouch_row(buf, i, m, idbuf, idlen, k_pouch, k_markers):
    """One pouch at ``i`` into ``m`` and its id onto ``idbuf``: (code, end, idlen); code 254:
    a repeated key (msgspec reads the frame)."""
    if buf[i] != 123:
        m[:] = np.nan
        return _NOT_OBJECT, _skip(buf, i), idlen
    i = _ws(buf, i + 1)
    seen, code, id_a, id_b = 0, 0, 0, 0
    while buf[i] != 125:
        a = i + 1
        i = _string_end(buf, i)
        b = i - 1
        i = _ws(buf, _ws(buf, i) + 1)
        field = 1 if _is(buf, a, b, k_pouch) else 2 if _is(buf, a, b, k_markers) else 0
        if field & seen:
            return 254, i, idlen
        seen |= field
        if field == 1:
            end = _string_end(buf, i) if buf[i] == 34 else -1
            if end > 0 and _name_ok(buf, i + 1, end - 1):
                id_a, id_b = i + 1, end - 1
            elif code == 0 or code == _DEFER:
                code = _BAD_ID
            i = _skip(buf, i)
        elif field == 2:
            c, i = _markers(buf, i, m)
            if c and (code == 0 or c < code):
                code = c
        else:
            i = _skip(buf, i)
        i = _ws(buf, i)
        if buf[i] == 44:
            i = _ws(buf, i + 1)
    if seen != 3 and code == 0:
        code = _MISSING
    if code:
        m[:] = np.nan
        return code, i + 1, idlen
    for k in range(id_a, id_b):
        idbuf[idlen] = buf[k]
        idlen += 1
    return 0, i + 1, idlen


# ---- the shallow scanner (what deciding which rows to read needs) ----------------------------

_TOO_MANY = 2


@nb.njit(cache=True, nogil=True, inline="always")
def _quote_end(buf, i):
    """(just past the string at ``i``, plain: no escape and ASCII), bounded by the buffer."""
    n, j, plain = buf.shape[0], i + 1, True
    while j < n and buf[j] != 34:
        if buf[j] == 92:
            plain = False
            j += 2
        else:
            plain = plain and buf[j] < 128
            j += 1
    return min(j, n - 1) + 1, plain and j < n


@nb.njit(cache=True, nogil=True)
def _skim(buf, i, count):
    """Past the value at ``i`` (a bracket's, up to its match; a string; a token), and, with
    ``count``, how many elements the list that ``i`` is inside has from ``i`` on (then it
    returns just past that list's closing bracket). -1 where the bytes end first. A compare
    or four a byte: the markers are most of a frame."""
    n, depth, items = buf.shape[0], 0, 1
    c = buf[i]
    if not count and c != 123 and c != 91:  # a scalar
        if c == 34:
            return _quote_end(buf, i)[0], 0
        while i < n and not _token_end(buf[i]):
            i += 1
        return i, 0
    while i < n:
        c = buf[i]
        if c == 123 or c == 91:
            depth += 1
        elif c == 125 or c == 93:
            depth -= 1
            if depth == 0 and not count:
                return i + 1, 0
            if depth < 0:
                return i + 1, items
        elif c == 44:
            items += depth == 0
        elif c == 34:
            i = _quote_end(buf, i)[0] - 1
        i += 1
    return -1, 0


@nb.njit(cache=True, nogil=True, inline="always")
def _token_end(c):
    return (c == 44 or c == 93 or c == 125 or c == 32 or c == 10 or c == 13 or c == 9
            or c == 58)  # fmt: skip


@nb.njit(cache=True, nogil=True)
def _shallow(buf, head, k_rig, k_seq, k_t, k_pouches, k_pouch, limit):
    """A rig frame's envelope spans (into ``head``: rig, seq, t_ns values, [a, b) each) and
    its first ``limit`` rows: (status, n, spans (n, 2), ids joined by NUL, rows unread).
    Status 1: not read here (not an object; a key or an id with an escape or twice;
    ``pouches`` not a list; bytes that end too soon); :data:`_TOO_MANY`: over
    :data:`MAX_RIG_POUCHES` rows."""
    n = buf.shape[0]
    cap = min(MAX_RIG_POUCHES, limit, n // 2 + 1)
    spans = np.empty((cap, 2), dtype=np.int64)
    idbuf = np.empty(n, dtype=np.uint8)
    bad = (1, 0, spans[:0], idbuf[:0], 0)
    count, idlen, unread, seen = 0, 0, 0, 0
    i = _ws(buf, 0)
    if i >= n or buf[i] != 123:
        return bad
    i = _ws(buf, i + 1)
    while True:
        if i >= n or buf[i] != 34:
            return bad
        a = i + 1
        i, plain = _quote_end(buf, i)
        if not plain:
            return bad
        b = i - 1
        i = _ws(buf, i)
        if i >= n or buf[i] != 58:
            return bad
        i = _ws(buf, i + 1)
        if i >= n:
            return bad
        field = 1 if _is(buf, a, b, k_rig) else 2 if _is(buf, a, b, k_seq) else 0
        if not field:
            field = 4 if _is(buf, a, b, k_t) else 8 if _is(buf, a, b, k_pouches) else 0
        if field & seen:
            return bad
        seen |= field
        if field == 8:
            if buf[i] != 91:
                return bad
            i = _ws(buf, i + 1)
            empty = i < n and buf[i] == 93
            if empty:
                i += 1
            while not empty:  # the rows, until the list's end
                if i >= n:
                    return bad
                if count == limit:
                    i, unread = _skim(buf, i, True)
                    if i < 0:
                        return bad
                    break
                if count == MAX_RIG_POUCHES:
                    return _TOO_MANY, 0, spans[:0], idbuf[:0], 0
                if count:
                    idbuf[idlen] = 0
                    idlen += 1
                spans[count, 0] = i
                if buf[i] == 123:  # an object: its keys, for a "pouch" string
                    i = _ws(buf, i + 1)
                    has_id = False
                    while i < n and buf[i] != 125:
                        if buf[i] != 34:
                            return bad
                        a = i + 1
                        i, plain = _quote_end(buf, i)
                        b = i - 1
                        i = _ws(buf, i)
                        if not plain or i >= n or buf[i] != 58:
                            return bad
                        i = _ws(buf, i + 1)
                        if i >= n:
                            return bad
                        if _is(buf, a, b, k_pouch):
                            if has_id:
                                return bad
                            has_id = True
                            if buf[i] == 34:
                                e, plain = _quote_end(buf, i)
                                if not plain:
                                    return bad
                                for k in range(i + 1, e - 1):
                                    idbuf[idlen] = buf[k]
                                    idlen += 1
                        i, _ = _skim(buf, i, False)
                        if i < 0:
                            return bad
                        i = _ws(buf, i)
                        if i < n and buf[i] == 44:
                            i = _ws(buf, i + 1)
                    i += 1
                else:
                    i, _ = _skim(buf, i, False)
                    if i < 0:
                        return bad
                spans[count, 1] = min(i, n)
                count += 1
                i = _ws(buf, i)
                if i < n and buf[i] == 44:
                    i = _ws(buf, i + 1)
                elif i < n and buf[i] == 93:
                    i += 1
                    break
                else:
                    return bad
            if count + unread > MAX_RIG_POUCHES:
                return _TOO_MANY, 0, spans[:0], idbuf[:0], 0
        else:
            j, _ = _skim(buf, i, False)
            if j < 0 or j == i:
                return bad
            if field:
                k = 0 if field == 1 else 1 if field == 2 else 2
                head[2 * k], head[2 * k + 1] = i, j
            i = j
        i = _ws(buf, i)
        if i < n and buf[i] == 44:
            i = _ws(buf, i + 1)
            continue
        if i < n and buf[i] == 125 and _ws(buf, i + 1) == n and seen == 15:
            return 0, count, spans[:count], idbuf[:idlen], unread
        return bad
