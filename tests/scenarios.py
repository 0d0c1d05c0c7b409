"""Reliability scenarios: fuzzing strategies, garbage on the bus, crashes, restarts, a full disk,
the soak. The tests run them at CI size; ``bench/bench_fuzz.py``, ``bench_faults.py`` and
``bench_soak.py`` run the same functions for longer (the figures in RELIABILITY.md).
"""

from __future__ import annotations

import copy
import functools
import math
import os
import re
import signal
import subprocess
import threading
import time
from collections import Counter
from pathlib import Path

import msgspec
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rt_estimator.bus.messages import (
    MESSAGE_TYPES,
    BridgeStatus,
    ControlState,
    Estimate,
    Flags,
    Health,
    HeaterBridgeStatus,
    HeaterChannel,
    HeaterCommand,
    Latency,
    MarkerFrame,
    MessageError,
    Prediction,
    RecorderStatus,
    RigEstimate,
    RigFrame,
    RigPouch,
    Status,
    Target,
    Truth,
    decode,
    encode,
)
from rt_estimator.estimation.config import EstimatorConfig
from rt_estimator.estimation.estimator import Estimator
from rt_estimator.estimation.intake import REJECTIONS, Rejected
from rt_estimator.plant.twin import Twin, draw_pouch

from .harness import (
    T0,
    Paced,
    Pouch,
    Tap,
    children,
    drain,
    estimates,
    fill,
    free_port,
    health_where,
    listens,
    rss_mib,
    start_daemon,
    twin_payloads,
    wait_alive,
    wait_for,
)

FUZZ_EXAMPLES = int(os.environ.get("RT_FUZZ_EXAMPLES", "300"))
"""Generated cases per property: a few hundred in CI, ``bench_fuzz.py`` asks for 10,000+."""


OUTCOMES: Counter = Counter()
"""What the fuzzing properties saw, by outcome (``bench_fuzz.py`` reports it)."""


fuzz = settings(
    max_examples=FUZZ_EXAMPLES,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


def sample_messages() -> dict[type, msgspec.Struct]:
    """One valid message of every type on the bus: the seeds the mutations start from."""
    twin = Twin(draw_pouch(1, "p1"), seed=1, pouch="p1")
    twin.step(1.0)
    xyz = [(1.5, -2.0, 30.25)] * 5
    rec = RecorderStatus(ok=False, file="rec_3.mcap", messages=9, lost=2, error="disk full")
    frame = decode(MarkerFrame, twin_payloads()[7])
    return {
        MarkerFrame: decode(MarkerFrame, twin_payloads()[7]),
        HeaterCommand: HeaterCommand(
            pouch="p1",
            seq=3,
            t_ns=T0,
            on=True,
            duty=0.5,
            cycle=1,
            repeat=2,
            t_on_s=10.0,
            t_off_s=5.0,
        ),
        Estimate: Estimate(
            pouch="p1",
            seq=8,
            t_ns=T0,
            publish_ns=T0 + 1,
            model_id="abc",
            height_mm=0.5,
            volume_ul=3.0,
            predictions=[
                Prediction(
                    horizon_frames=30, horizon_s=0.25, markers=xyz, height_mm=0.7, volume_ul=4.0
                )
            ],
            flags=Flags(filled=[1], gap=True),
        ),
        Truth: twin.truth("p1", 1, T0, 1.0),
        BridgeStatus: BridgeStatus(
            name="natnet",
            source="natnet",
            rig="bench",
            t_ns=T0,
            uptime_s=3.5,
            connected=True,
            server={"address": "127.0.0.1", "bitstream": [4, 1]},
            pouches=2,
            resolved=2,
            frames_in=400,
            frames_out=399,
            pouch_frames_out=798,
            dropped={"malformed": 1},
            markers={"occluded": 3},
            stamps={"mid_exposure": 400},
        ),
        HeaterBridgeStatus: HeaterBridgeStatus(
            name="heater",
            t_ns=T0,
            uptime_s=2.0,
            port="/dev/ttyACM0",
            connected=True,
            firmware="lpm-heater-1.0.0",
            protocol=1,
            device_channels=2,
            watchdog_ms=1000,
            device_state="RUN",
            channels=[
                HeaterChannel(
                    pouch="p1", channel=0, duty=0.5, device_duty=0.5, last_command_age_s=0.1
                )
            ],
            counts={"crc": 1},
        ),
        RigEstimate: RigEstimate(
            rig="rig-1",
            seq=4,
            t_ns=T0,
            publish_ns=T0 + 5,
            model_id="abc",
            horizons_frames=[1, 30],
            horizons_s=[1 / 120, 0.25],
            pouches=["p1", "p2"],
            height_mm=[0.5, 0.25],
            volume_ul=[3.0, 1.5],
            predicted_height_mm=[[0.5, 0.7], [0.2, 0.1]],
            predicted_volume_ul=[[3.0, 4.0], [1.2, 0.6]],
            predicted_markers=[[xyz, xyz], [xyz, xyz]],
            warming_up=[1],
            filled=[0],
            refused={"capacity": ["p3"]},
        ),
        RigFrame: RigFrame(
            rig="rig-1",
            seq=4,
            t_ns=T0,
            pouches=[
                RigPouch(pouch="p1", markers=frame.markers),
                RigPouch(pouch="p2", markers=[None, *frame.markers[1:]]),
            ],
        ),
        Target: Target(pouch="p1", t_ns=T0, volume_ul=20.0),
        ControlState: ControlState(
            pouch="p1",
            t_ns=T0,
            controller="predictive",
            status="tracking",
            target_ul=20.0,
            reference_ul=10.0,
            measured_ul=3.0,
            predicted_ul=5.0,
            horizon_s=0.5,
            error_ul=15.0,
            duty=0.5,
            heater_on=True,
        ),
        Health: Health(
            name="est",
            t_ns=T0,
            uptime_s=3.0,
            model_id="abc",
            pouches=2,
            frames_in=10,
            estimates_out=8,
            rejected={"duplicate": 2},
            latency=Latency(n=8, p50_us=90.0),
            recording=rec,
        ),
        RecorderStatus: rec,
        Status: Status(
            name="est",
            version="0",
            t_ns=T0,
            uptime_s=1.0,
            key="lpm/*/markers",
            model_id="abc",
            model_path="m.npz",
            variant="physres",
            horizons=[1, 30],
            pouches=["p1"],
            frames_in=1,
            estimates_out=1,
            rejected={},
            reloads=0,
        ),
    }


SAMPLES = {kind: msgspec.to_builtins(msg) for kind, msg in sample_messages().items()}


json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=12),
    lambda inner: (
        st.lists(inner, max_size=6) | st.dictionaries(st.text(max_size=8), inner, max_size=6)
    ),
    max_leaves=24,
)


NON_FINITE = (b"NaN", b"-NaN", b"Infinity", b"-Infinity", b"1e999", b"-1e999", b"inf", b"1e309")


NUMBER = re.compile(rb"-?\d+(\.\d+)?([eE][-+]?\d+)?")


OVERSIZED = (
    b"[" * 100_000,
    b'{"pouch":' * 20_000,
    b"[" * 5_000 + b"]" * 5_000,
    b"",
    b"null",
    b"\xef\xbb\xbf{}",
    b'"\xff\xfe"',
    b'"\\ud800"',
    b'{"pouch": "p1", "seq": 100000000000000000000000000000000, "t_ns": 1, "markers": []}',
    b'{"pouch": "' + b"a" * 1_000_000 + b'"}',
    b'{"markers": [' + b"[0.0, 0.0, 0.0]," * 100_000 + b"null]}",
)
"""Deep nesting, empty input, a BOM, invalid UTF-8, a lone surrogate, huge ints, strings, arrays."""


def _slots(doc, path=()):
    """Every place in a JSON document: (path to its container, key or index)."""
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield path, k
            yield from _slots(v, (*path, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield path, i
            yield from _slots(v, (*path, i))


@st.composite
def mutated(draw, doc) -> bytes:
    """``doc`` with one field replaced, deleted, added or grown, anywhere in the tree."""
    doc = copy.deepcopy(doc)
    path, k = draw(st.sampled_from(list(_slots(doc))))
    parent = functools.reduce(lambda node, step: node[step], path, doc)
    how = draw(st.sampled_from(("replace", "delete", "add", "grow")))
    if how == "replace":
        parent[k] = draw(json_values)
    elif how == "delete":
        del parent[k]
    elif how == "add" and isinstance(parent, dict):
        parent[draw(st.text(max_size=8))] = draw(json_values)
    else:  # "grow": the list holding it made much longer, or the value made a long list
        copies = [parent[k]] * draw(st.integers(1, 3000))
        if isinstance(parent, list):
            parent.extend(copies)
        else:
            parent[k] = copies
    return msgspec.json.encode(doc)


@st.composite
def non_finite(draw, payload: bytes) -> bytes:
    """``payload`` with one of its numbers written as NaN, ±Infinity or an overflowing literal."""
    spans = [m.span() for m in NUMBER.finditer(payload)]
    if not spans:
        return payload
    a, b = draw(st.sampled_from(spans))
    return payload[:a] + draw(st.sampled_from(NON_FINITE)) + payload[b:]


@st.composite
def damaged(draw, payload: bytes) -> bytes:
    """``payload`` truncated, or with a few bytes overwritten."""
    if draw(st.booleans()):
        return payload[: draw(st.integers(0, len(payload) - 1))]
    out = bytearray(payload)
    for _ in range(draw(st.integers(1, 4))):
        out[draw(st.integers(0, len(out) - 1))] = draw(st.integers(0, 255))
    return bytes(out)


@functools.cache
def payloads(kind: type) -> st.SearchStrategy[bytes]:
    """Bad (and occasionally good) payloads for ``kind``, from raw bytes to a one-field change."""
    doc = SAMPLES[kind]
    valid = msgspec.json.encode(doc)
    return st.one_of(
        st.binary(max_size=200),
        json_values.map(msgspec.json.encode),
        mutated(doc),
        non_finite(valid),
        damaged(valid),
        st.sampled_from(OVERSIZED),
        st.just(valid),
    )


RIG_IDS = ("a", "b", "c", "p-1", "x_2", "", "no id", "é")
_COORD = (st.floats(-1e6, 1e6) | st.integers(-(10**6), 10**6)
          | st.floats(allow_nan=False, allow_infinity=False))  # fmt: skip
_MARKER = st.none() | st.lists(_COORD, min_size=3, max_size=3) | json_values
RIG_POUCH = st.fixed_dictionaries(
    {"pouch": st.sampled_from(RIG_IDS) | json_values,
     "markers": st.lists(_MARKER, min_size=5, max_size=5)
     | st.lists(_MARKER, min_size=0, max_size=7)},
) | json_values  # fmt: skip


@st.composite
def respelled(draw, payload: bytes) -> bytes:
    """``payload`` with its numbers spelt otherwise (exponents, zeros) and spaces between."""

    def spell(m: re.Match) -> bytes:
        x = float(m.group())
        how = draw(st.integers(0, 3))
        return (m.group() if how == 0 else f"{x:e}".encode() if how == 1
                else f"{x:.17g}".encode() if how == 2 else f"{x!r}".encode().upper())  # fmt: skip

    out = NUMBER.sub(spell, payload)
    return out.replace(b",", draw(st.sampled_from((b",", b" ,\n", b"\t,\r "))))


@st.composite
def rig_payloads(draw) -> bytes:
    """Rig frames, valid and not: pouches good and bad, listed twice, respelt, mutated."""
    doc = {"rig": draw(st.sampled_from(("r", "r-2", "bad name"))),
           "seq": draw(st.integers(0, 2**63 - 1) | st.integers(-5, 5)),
           "t_ns": draw(st.integers(0, 2**64)),
           "pouches": draw(st.lists(RIG_POUCH, max_size=6))}  # fmt: skip
    if draw(st.booleans()):
        doc[draw(st.text(max_size=4))] = draw(json_values)
    payload = msgspec.json.encode(doc)
    how = draw(st.integers(0, 4))
    if how == 1:
        return draw(respelled(payload))
    if how == 2:
        return draw(mutated(doc))
    if how == 3:
        return draw(damaged(payload) | non_finite(payload))
    return payload


def judge_payload(kind: type, payload: bytes) -> str:
    """``decoded`` or ``rejected``; any exception other than MessageError is a bug and escapes."""
    try:
        msg = decode(kind, payload)
    except MessageError as exc:
        assert str(exc).startswith(f"invalid {kind.__name__}: ")
        return "rejected"
    again = encode(msg)  # whatever decodes can be encoded again
    assert decode(kind, again) == msg
    return "decoded"


@fuzz
@given(kind=st.sampled_from(MESSAGE_TYPES), data=st.data())
def test_every_decoder_returns_a_message_or_raises_message_error(kind, data):
    """Any bytes, for every message type: a valid message or one clear MessageError."""
    outcome = judge_payload(kind, data.draw(payloads(kind), label="payload"))
    OUTCOMES[f"decode {kind.__name__}: {outcome}"] += 1


G_DOC = {**SAMPLES[MarkerFrame], "pouch": "g"}


WRONG_KEYS = ("lpm/g/markers", "lpm/x y/markers", "lpm/*/markers", "lpm/p1/markers/x", "lpm/p1")


GARBAGE = st.one_of(
    st.tuples(st.just("lpm/p1/markers"), st.binary(max_size=200)),
    st.tuples(st.just("lpm/p1/markers"), json_values.map(msgspec.json.encode)),
    st.tuples(st.just("lpm/p1/markers"), st.sampled_from(OVERSIZED)),
    st.tuples(st.just("lpm/g/markers"), mutated(G_DOC) | damaged(msgspec.json.encode(G_DOC))),
    st.tuples(st.just("non-finite"), st.tuples(st.integers(0, 99), st.sampled_from(NON_FINITE))),
    st.tuples(st.just("resend"), st.floats(0, 1)),
    st.tuples(st.sampled_from(WRONG_KEYS), st.none()),
)
"""What may arrive on the markers keys besides p1's frames, none of it a p1 frame.

Damaged or mutated frames go to pouch ``g`` (whatever of them happens to be valid
concerns ``g`` only); p1 gets non-frames, NaN/inf in its last frame, exact resends of
frames it already had (duplicates or out of order), and its last frame on other keys.
"""


def materialize(item: tuple, frames: tuple[bytes, ...], seq: int) -> tuple[str, bytes]:
    """A :data:`GARBAGE` item as (key, payload), now that p1 has sent ``frames[: seq + 1]``."""
    key_expr, what = item
    if key_expr == "non-finite":
        spans = [m.span() for m in NUMBER.finditer(frames[seq])]
        a, b = spans[what[0] % len(spans)]
        return "lpm/p1/markers", frames[seq][:a] + what[1] + frames[seq][b:]
    if key_expr == "resend":
        return "lpm/p1/markers", frames[int(what * seq)]
    return key_expr, frames[seq] if what is None else what


@fuzz
@given(data=st.data())
def test_garbage_between_frames_changes_nothing_and_is_counted(model, data):
    """Frames of p1 with garbage in between get exactly the estimates they get alone.

    Whatever arrives is answered or rejected (never an exception), every payload is
    counted once by reason, every estimate is finite (or null, flagged, while its pouch's
    height sign is undecided), and p1's state is not touched by
    anything that was not a p1 frame: estimate for estimate, p1 matches an estimator that
    only ever saw p1's frames.
    """
    frames = twin_payloads()
    config = EstimatorConfig(max_pouches=4)  # small: fast to create, capacity still ample
    est, ref = Estimator(model, config), Estimator(model, config)
    seq, n_sent = -1, 0
    for step in data.draw(st.lists(st.integers(1, 20), min_size=1, max_size=40), label="steps"):
        seq += step
        if seq >= len(frames):
            break
        a = est.process("lpm/p1/markers", frames[seq])
        b = ref.process("lpm/p1/markers", frames[seq])
        n_sent += 1
        same = isinstance(a, Rejected) and isinstance(b, Rejected) and a.reason == b.reason
        assert same or msgspec.structs.replace(a, publish_ns=0) == msgspec.structs.replace(
            b, publish_ns=0
        )
        for item in data.draw(st.lists(GARBAGE, max_size=4), label="garbage"):
            out = est.process(*materialize(item, frames, seq))
            n_sent += 1
            if isinstance(out, Rejected):
                OUTCOMES[f"frame path: rejected {out.reason}"] += 1
                continue
            OUTCOMES["frame path: estimated (pouch g)"] += 1
            assert out.pouch == "g"
            # Finite numbers, or null (and flagged) while g's height sign is undecided.
            pending = out.flags.orientation_pending or out.flags.rest_pending
            values = [out.height_mm, out.volume_ul]
            values += [v for p in out.predictions for v in (p.height_mm, p.volume_ul)]
            assert all((v is None) == pending for v in values)
            assert all(v is None or math.isfinite(v) for v in values)
    counts = est.intake.counts
    assert sum(counts[r] for r in REJECTIONS) + counts["accepted"] == n_sent


BAD_KEYS = (
    "lpm/p2/markers",
    "lpm/x y/markers",
    "lpm/p.1/markers",
    "lpm/é/markers",
    "lpm/*/markers",
    "lpm/a$*/markers",
)
"""Keys the daemon receives on ``lpm/*/markers`` that cannot carry a p1 frame: ``bad_key``.
(``lpm/**/markers`` is not among them: it reaches the rig subscription as well.)"""


REFUSED_KEYS = ("lpm//markers", "lpm/#/markers", "lpm/a*/markers", "/lpm/p1/markers", "lpm/p1/")
"""Not key expressions at all: Zenoh refuses them at the publisher, nothing reaches the bus."""


UNROUTED_KEYS = ("lpm/p1/markers/x", "lpm/p1/marker", "lpm/@x/markers", "lab/p1/markers")
"""Valid keys outside ``lpm/*/markers``: the daemon never sees them."""


WRONG_TYPES = {
    "pouch": (5, "", "a/b", "x" * 65, None, ["p1"]),
    "seq": ("7", -1, 1.5, None, [], True),
    "t_ns": ("1", -5, 2.5, {}, None),
    "markers": ({}, [[0, 0]] * 5, [[0, 0, 0]] * 4, [[0, 0, 0]] * 6, [["a", 0, 0]] * 5, "x"),
}


CASES = (
    "bytes",
    "json",
    "wrong_type",
    "huge",
    "non_finite",
    "deep",
    "bad_key",
    "refused",
    "unrouted",
    "duplicate",
    "out_of_order",
    "capacity",
)


def random_json(rng: np.random.Generator, depth: int = 0):
    """A random JSON value (never a MarkerFrame)."""
    kind = rng.integers(0, 7 if depth < 4 else 5)
    if kind == 0:
        return None
    if kind == 1:
        return bool(rng.integers(2))
    if kind == 2:
        return int(rng.integers(-(2**62), 2**62))
    if kind == 3:
        return float(rng.normal() * 10.0 ** rng.integers(-5, 300))
    if kind == 4:
        return "".join(chr(c) for c in rng.integers(32, 0x2FF, rng.integers(0, 12)))
    if kind == 5:
        return [random_json(rng, depth + 1) for _ in range(rng.integers(0, 6))]
    return {str(random_json(rng, 4)): random_json(rng, depth + 1) for _ in range(6)}


def garbage_case(rng: np.random.Generator, p1, huge_rows: int = 100_000) -> tuple[str, bytes, str]:
    """One bad message for a daemon serving pouches p1 and p2 only (``max_pouches = 2``).

    Returns (key, payload, what the daemon must make of it): a rejection reason, or
    ``refused`` (the publisher raises) or ``unrouted`` (the daemon never receives it).
    Nothing here changes p1's state: its frames are only resent, never advanced.
    """
    case = CASES[rng.integers(len(CASES))]
    last = p1.sent[-1]
    doc = msgspec.json.decode(last)
    pick = lambda seq: seq[rng.integers(len(seq))]  # noqa: E731
    if case == "bytes":
        return "lpm/p1/markers", rng.bytes(int(rng.integers(0, 2000))), "malformed"
    if case == "json":
        return "lpm/p1/markers", msgspec.json.encode(random_json(rng)), "malformed"
    if case == "wrong_type":
        field = pick(list(WRONG_TYPES))
        bad = {**doc, field: pick(WRONG_TYPES[field])}
        return "lpm/p1/markers", msgspec.json.encode(bad), "malformed"
    if case == "huge":
        rows = [[0.0, 0.0, 0.0]] * int(rng.integers(6, huge_rows))
        return "lpm/p1/markers", msgspec.json.encode({**doc, "markers": rows}), "malformed"
    if case == "non_finite":
        start = last.index(b'"markers"')  # a coordinate, not seq or t_ns
        a, b = pick([m.span() for m in NUMBER.finditer(last, start)])
        return "lpm/p1/markers", last[:a] + pick(NON_FINITE) + last[b:], "malformed"
    if case == "deep":
        return "lpm/p1/markers", b'{"x": ' + b"[" * int(rng.integers(1000, 200_000)), "malformed"
    if case in ("bad_key", "refused", "unrouted"):
        keys = {"bad_key": BAD_KEYS, "refused": REFUSED_KEYS, "unrouted": UNROUTED_KEYS}[case]
        return pick(keys), last, "bad_key" if case == "bad_key" else case
    if case == "duplicate":
        return "lpm/p1/markers", last, "duplicate"
    if case == "out_of_order":  # a recent one: a frame over 10 s old is `stale` first
        return "lpm/p1/markers", pick(p1.sent[-30:-1]), "out_of_order"
    pouch = f"c{rng.integers(1000)}"
    return f"lpm/{pouch}/markers", last.replace(b'"p1"', f'"{pouch}"'.encode()), "capacity"


def publish_garbage(session, rng, p1, others, n: int, every: int = 4, **kw) -> Counter:
    """Publish ``n`` garbage cases, with a frame of p1 and of each of ``others`` every ``every``.

    Returns what was sent, by what the daemon must make of it.
    """
    import zenoh

    sent: Counter = Counter()
    block = zenoh.CongestionControl.BLOCK
    for i in range(n):
        key_expr, payload, reason = garbage_case(rng, p1, **kw)
        try:
            session.put(key_expr, payload, congestion_control=block)
        except zenoh.ZError:
            assert reason == "refused", key_expr
        sent[reason] += 1
        if i % every == every - 1:
            for p in (p1, *others):
                p.send(1, pace_s=0.0)
    return sent


def recording_into(sub, other_than: str | None = None) -> str | None:
    """The file of the newest RecorderStatus on ``sub`` (a RingChannel) if it says it is
    recording, has messages on disk, and writes another file than ``other_than``."""
    sample = sub.try_recv()
    st_ = decode(RecorderStatus, sample.payload.to_bytes()) if sample else None
    ok = st_ is not None and st_.ok and st_.messages > 0 and st_.file != other_than
    return st_.file if ok else None


def recorder_kills(bus, procs, hub, model_file, directory: Path, rounds: int, seed: int = 0):
    """Serve a 120 Hz pouch with ``--record``; kill -9 the recorder child ``rounds`` times.

    Each kill comes at a random moment 0.5–2.5 s after the recorder (the first, or the
    one the daemon started again) reported its first messages on disk (its chunks close
    every second, so that is any phase of the flush cycle). Afterwards every crashed file is
    recovered. Returns, per kill, how much was lost and how long recording stopped:
    ``lost_s`` — messages sent before the kill that are in no file (what the crash cost:
    the unflushed chunk), and ``gap_s`` — from the kill to the first message the next
    recorder kept (the crash plus the restart). Also returns the sequence numbers that got
    an estimate, and the sender.
    """
    import zenoh

    from rt_estimator.recording.reader import read_messages
    from rt_estimator.recording.recover import is_complete, recover

    rng = np.random.default_rng(seed)
    est_sub = bus.declare_subscriber("lpm/*/estimate", zenoh.handlers.FifoChannel(100_000))
    d = start_daemon(procs, hub, model_file, "--record", str(directory))
    assert wait_alive(bus)
    status = bus.declare_subscriber("lpm/@recorder/*/status", zenoh.handlers.RingChannel(1))
    sender = Paced(Pouch(bus, "p1"))
    kills, file = [], None
    for _ in range(rounds):
        (rec,) = wait_for(lambda: children(d.pid), 20)
        file = wait_for(lambda f=file: recording_into(status, f), 20)
        assert file, "the recorder never reported"
        time.sleep(rng.uniform(0.5, 2.5))
        os.kill(rec, signal.SIGKILL)
        kills.append(time.monotonic())
        assert wait_for(lambda old=[rec]: children(d.pid) not in ([], old), 20), "no new recorder"
    assert wait_for(lambda f=file: recording_into(status, f), 20)
    time.sleep(1.0)
    sender.stop()
    time.sleep(0.5)
    assert procs.stop(d, signal.SIGTERM) == 0

    files = sorted(directory.glob("*.mcap"), key=lambda p: int(p.stem.rsplit("_", 1)[1]))
    assert len(files) == rounds + 1
    rounds_out = []
    for i, (path, t_kill) in enumerate(zip(files, kills, strict=False)):
        assert not is_complete(path)
        recover(path)
        seqs = [m.seq for _, m, _ in read_messages(path, "lpm/p1/markers")]
        after = [m.seq for _, m, _ in read_messages(files[i + 1], "lpm/p1/markers")]
        assert seqs == list(range(seqs[0], seqs[-1] + 1))  # no hole inside a file
        sent_at = sender.sent_at
        rounds_out.append(
            {"lost_s": t_kill - sent_at[seqs[-1] + 1], "gap_s": sent_at[after[0]] - t_kill}
        )
    assert all(is_complete(p) for p in files)
    answered = [e.seq for e in estimates(drain(est_sub))]
    return rounds_out, answered, sender


class Rig:
    """Twin, actuator and estimator (and a router) as real processes on loopback.

    ``mode="peer"``: this process listens on the hub and the others are peers connecting
    to it. ``mode="router"``: an ``rt-estimator router`` and clients. Any process can be
    killed with SIGKILL and started again while the others keep running; :class:`Tap`
    sees what the bus carries meanwhile.
    """

    POUCHES = ("r1", "r2")

    def __init__(self, procs, model_file, mode: str = "peer", lowlatency: bool = False) -> None:
        from rt_estimator.bus.session import BusOptions, open_session

        self.procs, self.mode = procs, mode
        port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.port = port
        low = ["--lowlatency"] if lowlatency else []
        bus = ["--connect", self.endpoint, *low]
        if mode == "router":
            bus = ["--mode", "client", *bus]
            opts = BusOptions(mode="client", connect=(self.endpoint,), lowlatency=lowlatency)
        else:
            opts = BusOptions(listen=(self.endpoint,), explicit=frozenset({"listen"}),
                              lowlatency=lowlatency)  # fmt: skip
        pouches = [a for p in self.POUCHES for a in ("--pouch", p)]
        self.argv = {
            "router": ["router", "--listen", self.endpoint, *low],
            "twin": ["simulate", *pouches, "--truth", *bus],
            "actuator": ["actuate", *pouches, "--schedule", "40:5", *bus],
            "estimator": ["run", "--model", str(model_file), "--name", "est", *bus],
        }
        self.running: dict[str, object] = {}
        if mode == "router":
            self.start("router")
        self.session = open_session(opts)
        self.tap = Tap(self.session)
        for role in ("estimator", "twin", "actuator"):
            self.start(role)

    def start(self, role: str) -> float:
        self.running[role] = self.procs.start(*self.argv[role], stdout=subprocess.DEVNULL)
        t = time.monotonic()
        if role == "router":
            assert wait_for(lambda: listens(self.port), 20, 0.01), "the router did not start"
        return t

    def kill(self, role: str) -> float:
        p = self.running.pop(role)
        p.kill()
        p.wait(10)
        return time.monotonic()

    def restart(self, role: str, down_s: float = 0.5) -> dict[str, float]:
        """Kill ``role``, leave it dead ``down_s``, start it again; how the bus fared.

        ``resume_s``: from the restarted process being ready (the router accepting
        connections, the twin's first frame, the estimator's liveliness token, the
        actuator's first command) to the next estimate; ``outage_s``: the longest time
        without an estimate, kill to recovery; ``heater_off_s`` (actuator): from the kill
        to the twin's Truth showing the heater off (its dead-man).
        """
        tap = self.tap
        tap.forget(time.monotonic() - 1.0)
        assert tap.first("/estimate", time.monotonic() - 0.5, 60), "no estimates before"
        out = {}
        if role == "actuator":
            assert wait_for(lambda: self.heating(time.monotonic() - 0.1), 20), "heater not on"
        t_kill = self.kill(role)
        time.sleep(down_s)
        if role == "actuator":  # gone for good as far as the twin knows: its dead-man trips
            off = [wait_for(lambda p=p: self.heater_off(p, t_kill), 10, 0.05) for p in self.POUCHES]
            out["heater_off_s"] = max(t or math.inf for t in off)
        t_start = self.start(role)
        ready = {
            "router": lambda: time.monotonic() if listens(self.port) else None,
            "twin": lambda: tap.first("/markers", t_start),
            "estimator": lambda: next((t for t, up in tap.alive if up and t > t_start), None),
            "actuator": lambda: tap.first("/heater", t_start),
        }[role]
        t_ready = wait_for(ready, 60, 0.01)
        t_next = tap.first("/estimate", t_ready or t_start, 60)
        assert t_ready and t_next, f"no estimates after restarting the {role}"
        around = [t_kill - 0.5, *tap.times("/estimate", t_kill - 0.5, t_next + 1e-6)]
        out |= {
            "resume_s": t_next - t_ready,
            "since_spawn_s": t_next - t_start,
            "outage_s": float(np.max(np.diff(around))),
        }
        if role == "actuator":
            on = wait_for(lambda: self.heating(t_start), 10, 0.05)
            out["heater_back_s"] = on - t_start if on else math.inf
        return out

    def heating(self, since: float) -> float | None:
        """When every pouch's Truth first showed its heater on, since ``since`` (or None)."""
        firsts = [next((t for t, pouch, duty in self.tap.heater(since) if pouch == p and duty > 0),
                       None) for p in self.POUCHES]  # fmt: skip
        return None if None in firsts else max(firsts)

    def heater_off(self, pouch: str, since: float) -> float | None:
        """Seconds from ``since`` to the first Truth of ``pouch`` with its heater off."""
        off = [t for t, p, duty in self.tap.heater(since) if p == pouch and duty == 0.0]
        return off[0] - since if off else None

    def close(self) -> None:
        self.session.close()


def disk_full(bus, procs, hub, model_file, disk: Path, out_dir: Path) -> dict:
    """``run --record`` on the small file system ``disk``; fill it up, then free it.

    Checks that the daemon keeps answering every frame, reports the failure in Health
    and in its log, and records again once there is room; that every file reads back
    (the one the disk filled up after ``recover`` into ``out_dir``). Returns how long the
    failure and the recovery took to show in Health, and what was lost.
    """
    import zenoh

    from rt_estimator.recording.reader import read_messages
    from rt_estimator.recording.recover import is_complete, recover

    est_sub = bus.declare_subscriber("lpm/*/estimate", zenoh.handlers.FifoChannel(100_000))
    health = bus.declare_subscriber("lpm/@estimator/est/health", zenoh.handlers.RingChannel(1))
    rec = disk / "rec"
    d = start_daemon(procs, hub, model_file, "--record", str(rec))
    assert wait_alive(bus)
    sender = Paced(Pouch(bus, "p1"))
    assert health_where(health, lambda h: h.recording and h.recording.ok and h.recording.messages)

    t_fill = time.monotonic()
    filler = fill(disk)
    full = health_where(health, lambda h: h.recording and not h.recording.ok)
    t_full = time.monotonic()
    assert full and "No space left" in full.recording.error and full.recording.lost > 0

    filler.unlink()
    t_free = time.monotonic()
    back = health_where(health, lambda h: h.recording.ok and h.recording.error is None, 20)
    t_back = time.monotonic()
    assert back and back.estimates_out > full.estimates_out  # it never stopped estimating
    time.sleep(0.5)
    sender.stop()
    time.sleep(0.5)
    assert procs.stop(d, signal.SIGTERM) == 0
    log = d.stdout.read()
    assert "recording failed" in log and "No space left" in log and "recording resumed" in log

    answered = [e.seq for e in estimates(drain(est_sub))]
    assert answered == list(range(len(sender.sent_at)))
    files = [p if is_complete(p) else recover(p, out_dir / p.name).output
             for p in sorted(rec.glob("*.mcap"))]  # fmt: skip
    assert len(files) == 2  # the one the disk filled up, and the one after
    recorded = [m.seq for _, m, _ in read_messages(files, "lpm/p1/markers")]
    assert recorded == sorted(set(recorded)) and recorded[-1] == answered[-1]
    return {
        "reported_s": t_full - t_fill,
        "resumed_s": t_back - t_free,
        "lost_messages": back.recording.lost,
        "frames": len(answered),
        "frames_recorded": len(recorded),
        "error": full.recording.error,
    }


class _RigStamp(msgspec.Struct):
    """What the soak reads of a RigEstimate (the rest is skipped unparsed)."""

    seq: int
    t_ns: int
    pouches: list[str]


def _after(before: dict[str, int], now: dict[str, int]) -> dict[str, int]:
    """Counts by reason since ``before``."""
    return {r: n - before.get(r, 0) for r, n in now.items() if n > before.get(r, 0)}


def soak(procs, model_file, seconds: float, pouches: int, warmup_s: float) -> dict:
    """One twin process with ``pouches`` pouches at 120 Hz (one RigFrame a tick) into one
    daemon for ``seconds``.

    Samples the daemon's RSS every second and keeps every Health. A separate subscriber
    (this process) takes in every RigEstimate — one a tick whatever the rig's size; rigs
    over 32 pouches get no per-pouch Estimates — and times capture → arrival of each.
    Returns the counts (frames sent by the twin, received, answered, missing, rejected;
    pouch-estimates seen in RigEstimates, ticks never seen), RSS and latency over the first
    and the last minute after ``warmup_s``, and both per minute.
    """
    import zenoh

    from rt_estimator.bus.session import BusOptions, open_session

    hub = f"tcp/127.0.0.1:{free_port()}"
    seen = {"estimates": 0, "ticks": 0, "holes": 0, "last": -1}
    arrivals: list[tuple[int, int]] = []  # (arrival ns, capture ns), one per RigEstimate
    lock = threading.Lock()
    dec = msgspec.json.Decoder(_RigStamp)

    def count(sample) -> None:
        t = time.time_ns()
        e = dec.decode(sample.payload.to_bytes())
        with lock:  # uncontended: one link, one receiving thread
            seen["estimates"] += len(e.pouches)
            seen["ticks"] += 1
            if seen["last"] >= 0:
                seen["holes"] += max(0, e.seq - seen["last"] - 1)
            seen["last"] = e.seq
            arrivals.append((t, e.t_ns))

    names = [f"s{i:03d}" for i in range(pouches)]
    with open_session(BusOptions(listen=(hub,), explicit=frozenset({"listen"}))) as bus:
        bus.declare_subscriber("lpm/rig/*/estimate", count)
        health = bus.declare_subscriber("lpm/@estimator/soak/health",
                                        zenoh.handlers.FifoChannel(100_000))  # fmt: skip
        d = start_daemon(procs, hub, model_file, name="soak")
        assert wait_alive(bus, "soak"), "the daemon did not start"
        twin = procs.start("simulate", *(a for p in names for a in ("--pouch", p)), "-v",
                           "--connect", hub)  # fmt: skip
        lines: list[str] = []
        reader = threading.Thread(target=lambda: lines.extend(twin.stdout), daemon=True)
        reader.start()
        # The clock starts when the twin streams: a cold Numba cache (a fresh clone) can
        # keep a loaded machine compiling for longer than the soak itself.
        assert wait_for(lambda: any("publishing" in x for x in lines), 180, 0.1), (
            f"the twin never started streaming: {''.join(lines)[-3000:]}"
        )
        t0, wall0 = time.monotonic(), time.time_ns()
        rss = []
        while (t := time.monotonic() - t0) < seconds:
            rss.append((t, rss_mib(d.pid)))
            time.sleep(1.0 - (time.monotonic() - t0) % 1.0)
        assert procs.stop(twin) == 0
        reader.join(10)
        out = "".join(lines)
        assert "stopped: " in out, f"the twin did not report its frames: {out[-3000:]}"
        stats = msgspec.json.decode(out.rsplit("stopped: ", 1)[1].splitlines()[0])
        reports: list[tuple[float, Health]] = []

        def drained() -> bool:
            while (s := health.try_recv()) is not None:
                h = decode(Health, s.payload.to_bytes())
                reports.append(((h.t_ns - wall0) / 1e9, h))
            return len(reports) > 2 and reports[-1][1].frames_in == reports[-3][1].frames_in

        assert wait_for(drained, 30, 0.2), "the daemon never caught up"
        assert procs.stop(d) == 0
    last = reports[-1][1]
    with lock:
        got = np.array(arrivals, dtype=np.int64).reshape(-1, 2)
    at_s, lat_us = (got[:, 0] - wall0) / 1e9, (got[:, 0] - got[:, 1]) / 1e3

    def window(a: float, b: float) -> dict:
        lat = [h.latency for t, h in reports if a <= t < b and h.latency.n]
        mem = [m for t, m in rss if a <= t < b]
        e2e = lat_us[(at_s >= a) & (at_s < b)]
        return {
            "p50_us": float(np.median([x.p50_us for x in lat])),
            "p99_us": float(np.median([x.p99_us for x in lat])),
            "max_us": float(max(x.max_us for x in lat)),
            "rss_mib": float(np.median(mem)),
            "ticks_seen": int(e2e.size),
            "e2e_p50_us": float(np.percentile(e2e, 50)) if e2e.size else math.nan,
            "e2e_p99_us": float(np.percentile(e2e, 99)) if e2e.size else math.nan,
        }

    span = min(60.0, (seconds - warmup_s) / 3)
    first, final = window(warmup_s, warmup_s + span), window(seconds - span, seconds)
    # A rig of over admit_burst pouches comes in at the admission rate (docs/intake.md).
    warm = next((h for t, h in reports if t >= warmup_s), last)
    minutes = [window(a, min(a + 60.0, seconds)) | {"from_s": a}
               for a in np.arange(warmup_s, seconds - 1.0, 60.0).tolist()]  # fmt: skip
    return {
        "seconds": seconds,
        "pouches": pouches,
        "frames_sent": stats["frames"] * pouches,
        "skipped_by_twin": stats["skipped"] * pouches,
        "frames_in": last.frames_in,
        "estimates_out": last.estimates_out,
        "estimates_seen": seen["estimates"],
        "estimates_sent_to_seen": last.estimates_out,
        "ticks_seen": seen["ticks"],
        "tick_holes_seen": seen["holes"],
        "missing": last.missing,
        "rejected": last.rejected,
        "rejected_after_warmup": _after(warm.rejected, last.rejected),
        "answered_after_warmup": last.estimates_out - warm.estimates_out
        == last.frames_in - warm.frames_in,
        "late": last.late,
        "window_s": span,
        "first": first,
        "last": final,
        "minutes": minutes,
        "rss_growth_pct": 100 * (final["rss_mib"] / first["rss_mib"] - 1),
        "rss_mib": [round(m, 2) for _, m in rss],
        "latency": [(round(t, 1), h.latency.p50_us, h.latency.p99_us) for t, h in reports],
    }
