"""A stream of frames with every fault the intake handles, as the estimator receives them.

Shared by ``test_estimator.py`` (frames drained in batches give the estimates they get one
by one) and ``bench/bench_frame_path.py`` (this tree gives main's estimates, bit for bit,
and costs less per frame). Items are ``(key, payload, now_ns)`` in arrival order: marker
frames of several pouches at 120 Hz (noise, jitter, occlusions long and short, corner
label swaps), heater commands, and injected faults: gaps short and long, a source
restart, a pouch that moved, duplicates, out-of-order and backwards frames, frames from
the future and the past, malformed payloads, frames on the wrong key, a pouch whose
first frame is occluded, a degenerate frame, a pouch that appears midway; or, with
``rig``, the same as one RigFrame per tick (pouches missing from ticks, a restarted rig).
"""

from __future__ import annotations

import msgspec
import numpy as np

from rt_estimator.bus.messages import HeaterCommand, RigFrame, RigPouch, encode
from rt_estimator.plant.capture_model import CaptureParams, marker_frame
from rt_estimator.plant.twin import Twin, draw_pouch

T0 = 1_700_000_000_000_000_000
DT = 1_000_000_000 // 120

HARSH = CaptureParams(occlusion_rate_hz=0.15, occlusion_frames=(2, 75), swap_rate_hz=0.5,
                      swap_frames=(3, 30))  # fmt: skip
"""An occlusion every 7 s per marker (some longer than the fill limit), a swap every 2 s."""

Item = tuple[str, bytes, int]


def _pouch_frames(pouch: str, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(markers (n, 5, 3) with NaN where occluded, capture jitter (n,) ns) of a twin pouch
    heated in pulses."""
    twin = Twin(draw_pouch(seed, pouch), HARSH, seed=seed, pouch=pouch)
    heater = (np.arange(n) // 240) % 2 == 1  # 2 s off, 2 s on
    run = twin.run(heater.astype(np.float64))
    nominal = np.round(np.arange(n) * (1e9 / 120)).astype(np.int64)
    return run.markers, run.t_ns - nominal


def faulty_stream(pouches: int = 4, frames: int = 900, seed: int = 0, rig: bool = False
                  ) -> list[Item]:  # fmt: skip
    """``frames`` ticks of ``pouches`` pouches (``p0`` …), faults included (see the module)."""
    rng = np.random.default_rng(seed)
    names = [f"p{i}" for i in range(pouches)]
    data = {p: _pouch_frames(p, frames, seed) for p in names}
    late = names[-1]  # appears midway, its first frame occluded
    start = {p: (frames // 3 if p == late else 0) for p in names}
    seq = dict.fromkeys(names, 0)
    events: list[tuple[int, int, Item]] = []  # (time, order, item): sorted into arrival order

    def emit(t_arrive: int, item: Item) -> None:
        events.append((t_arrive, len(events), item))

    shift = np.zeros(3)
    gap, quiet = frames // 3, 5 * frames // 9
    for k in range(frames):
        t_tick = T0 + k * DT
        now = t_tick + 300_000  # arrival: 0.3 ms after capture
        if k % 120 == 7:  # heater commands for everyone, now and then
            for p in names:
                cmd = HeaterCommand(pouch=p, seq=k, t_ns=t_tick, on=bool(k // 240 % 2))
                emit(now - 1, (f"lpm/{p}/heater", encode(cmd), now - 1))
        ticks = []
        for p in names:
            if k < start[p]:
                continue
            if p == names[0] and gap <= k < gap + 20:  # a long gap: the state restarts
                continue
            if p == names[1] and k in (frames // 9, frames // 9 + 1):  # a short gap: flagged
                continue
            if p == names[1] and quiet <= k < quiet + 150:  # silent 1.25 s, then a restart
                seq[p] = 0
                continue
            markers, jitter = data[p]
            m = markers[k].copy()
            if p == late and k == start[p]:
                m[0] = np.nan  # its first frame occluded: refused, the next one starts it
            if p == names[2] and k == 2 * frames // 3:  # moved 5 mm during a gap: calibrated
                shift[:], seq[p] = (5.0, 0.0, 0.0), seq[p] + 30  # again
            m += shift
            if p == names[0] and k == 7 * frames // 9:
                m[:] = m[2]  # every marker at the centre: degenerate
            t_ns = t_tick + int(jitter[k])
            ticks.append((p, m))
            if not rig:
                payload = encode(marker_frame(p, seq[p], t_ns, m))
                emit(now + int(rng.integers(0, 200_000)), (f"lpm/{p}/markers", payload, now))
            seq[p] += 1
        if rig and ticks:
            rig_seq = k if k < frames // 2 else k - frames // 2  # the rig restarts midway
            rows = [RigPouch(pouch=p, markers=marker_frame(p, 0, 0, m).markers) for p, m in ticks]
            frame = RigFrame(rig="r", seq=rig_seq, t_ns=t_tick, pouches=rows)
            if not (frames // 2 - 150 <= k < frames // 2):  # a 1.25 s pause before the restart
                emit(now, ("lpm/rig/r/markers", encode(frame), now))
    events.sort()
    items = [item for _, _, item in events]
    return _garbage(items, rng) if not rig else _rig_garbage(items, rng)


def _garbage(items: list[Item], rng: np.random.Generator) -> list[Item]:
    """Faults between the frames: resends, swapped pairs, backwards and far-off stamps, junk."""
    out: list[Item] = []
    frames = [i for i, (key, _, _) in enumerate(items) if key.endswith("/markers")]
    chosen = set(rng.choice(frames, size=len(frames) // 25, replace=False).tolist())
    swap = False
    for i, (key, payload, now) in enumerate(items):
        if swap:
            swap = False
            out.insert(len(out) - 1, (key, payload, now))  # this frame overtakes the last
            continue
        out.append((key, payload, now))
        if i not in chosen:
            continue
        pouch = key.split("/")[1]
        kind = int(rng.integers(0, 8))
        if kind == 0:
            out.append((key, payload, now))  # duplicate
        elif kind == 1:
            swap = True  # the next item arrives first: one of the two is out of order
        elif kind == 2:  # the next frame, its clock gone backwards
            out.append((key, _edit(payload, seq=1, t_ns=-(10**9)), now))
        elif kind == 3:  # far in the future, then far in the past, of the receiver's clock
            out.append((key, _edit(payload, t_ns=30 * 10**9), now))
            out.append((key, _edit(payload, t_ns=-30 * 10**9), now))
        elif kind == 4:
            out.append((key, payload[: len(payload) // 2], now))  # cut short
        elif kind == 5:
            out.append((f"lpm/{pouch}x/markers", payload, now))  # on another pouch's key
        elif kind == 6:
            out.append((key, payload.replace(b"[", b'"', 1), now))  # not a frame
        else:
            out.append(("lpm/@estimator/x/markers", payload, now))  # not a pouch's key
    return out


def _rig_garbage(items: list[Item], rng: np.random.Generator) -> list[Item]:
    """Rig frames: resends, a cut one, one on the wrong key."""
    out: list[Item] = []
    for key, payload, now in items:
        out.append((key, payload, now))
        r = rng.random()
        if r < 0.02:
            out.append((key, payload, now))
        elif r < 0.03:
            out.append((key, payload[:-10], now))
        elif r < 0.04:
            out.append(("lpm/rig/other/markers", payload, now))
    return out


def _edit(payload: bytes, **add: int) -> bytes:
    """The frame with ``add`` added to its fields (``seq=1``: the next one's number)."""
    doc = msgspec.json.decode(payload)
    for name, delta in add.items():
        doc[name] += delta
    return msgspec.json.encode(doc)


def flipping_stream(seconds: float = 14.0, seed: int = 3) -> list[Item]:
    """Pouches whose height sign the first inflation decides, interleaved tick by tick with
    their heater commands: two mirrored ones level with their corners at rest (no prior:
    the decision flips the sign and restarts them), a paper-labelled one of the same kind
    (decided, not flipped) and two of any pose (a prior from the rest height), one of
    which is silent for a second at 10 s and comes back moved 5 mm (calibrated again while
    the others are watched)."""
    from rt_estimator.plant.schedule import Schedule
    from rt_estimator.plant.variants import Variant, simulate_variant

    heater = Schedule(pairs=((22.0, 8.0),), repeats=1, pause_s=2.0).heater(120.0)
    kinds = [("mirrored", "on-side", (0.0, 0.0)), ("paper", "on-side", (0.0, 0.0)),
             ("mirrored", "upside-down", (0.0, 0.0)), ("mirrored", "random", None),
             ("paper", "random", None)]  # fmt: skip
    busy = CaptureParams(occlusion_rate_hz=0.3, swap_rate_hz=0.05)
    runs = {}
    for j, (labels, pose, rest) in enumerate(kinds):
        v = Variant(name=f"{labels}-{pose}", labels=labels, pose=pose,
                    **({} if rest is None else {"rest_mm": rest}))  # fmt: skip
        runs[f"f{j}"] = simulate_variant(v, heater, seed=seed + j, pouch=f"f{j}", capture=busy)
    n = min(round(seconds * 120), *(len(r.delivered) for r in runs.values()))
    items: list[Item] = []
    on: dict[str, float] = {}
    for i in range(n):
        t = T0 + i * DT
        for p, r in runs.items():
            if r.heater[i] != on.get(p):
                on[p] = r.heater[i]
                cmd = HeaterCommand(pouch=p, seq=i, t_ns=t - 30_000_000, on=bool(on[p]))
                items.append((f"lpm/{p}/heater", encode(cmd), t))
            moved = p == "f3" and i >= 1200
            if r.delivered[i] and not (moved and i < 1320):
                frame = marker_frame(p, i, t, r.markers[i] + (5.0 if moved else 0.0))
                items.append((f"lpm/{p}/markers", encode(frame), t + 300_000))
    return items
